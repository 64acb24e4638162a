"""Decoding and resizing of encoded camera images, without TensorFlow.

Images travel encoded (JPEG/PNG bytes) until a consumer needs pixels; this is where they become
pixels, both for the TensorFlow-side reader and for the accelerator-side loader.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from rmjax.errors import DataError


def decode_image(encoded: bytes, size: tuple[int, int] | None = None) -> np.ndarray:
    """JPEG/PNG bytes -> uint8 `[H, W, 3]`, resized to `size = (H, W)` when given.

    Lanczos resampling with antialiasing, as OpenVLA's tf.image.resize(method="lanczos3") does.
    """
    try:
        with Image.open(io.BytesIO(encoded)) as img:
            img = img.convert("RGB")
            if size is not None and img.size != (size[1], size[0]):
                img = img.resize((size[1], size[0]), Image.Resampling.LANCZOS)
            return np.asarray(img, dtype=np.uint8)
    except (OSError, ValueError) as e:  # PIL raises these for truncated or non-image bytes
        raise DataError(f"cannot decode image ({len(encoded)} bytes): {e}") from e


def decode_images(encoded: list[bytes], size: tuple[int, int]) -> np.ndarray:
    """A list of B encoded images -> uint8 `[B, H, W, 3]` at `size = (H, W)`."""
    out = np.empty((len(encoded), size[0], size[1], 3), dtype=np.uint8)
    for i, blob in enumerate(encoded):
        out[i] = decode_image(blob, size)
    return out
