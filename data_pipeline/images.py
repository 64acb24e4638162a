"""Decoding and resizing of encoded camera images, without TensorFlow.

Images travel encoded (JPEG/PNG bytes) until a consumer needs pixels; this is where they become
pixels, both for the TensorFlow-side reader and for the accelerator-side loader.
"""

from __future__ import annotations

import concurrent.futures
import io
import os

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


_POOL: concurrent.futures.ThreadPoolExecutor | None = None


def _pool() -> concurrent.futures.ThreadPoolExecutor:
    # PIL releases the GIL while it decodes and resizes, so threads use every core; one pool for
    # the process (made on first use) rather than one per batch.
    global _POOL
    if _POOL is None:
        _POOL = concurrent.futures.ThreadPoolExecutor(max_workers=min(16, os.cpu_count() or 1),
                                                      thread_name_prefix="decode")
    return _POOL


def decode_images(encoded: list[bytes], size: tuple[int, int]) -> np.ndarray:
    """A list of B encoded images -> uint8 `[B, H, W, 3]` at `size = (H, W)`, decoded on a thread
    pool (the first undecodable image's DataError is raised)."""
    out = np.empty((len(encoded), size[0], size[1], 3), dtype=np.uint8)

    def one(i):
        out[i] = decode_image(encoded[i], size)

    if len(encoded) < 4 or (os.cpu_count() or 1) == 1:
        for i in range(len(encoded)):
            one(i)
    else:
        list(_pool().map(one, range(len(encoded))))  # iterating re-raises a worker's error
    return out
