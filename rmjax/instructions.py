"""Instruction text as fixed-length int32 tokens for jitted policies: UTF-8 bytes, 0 = padding.

Byte tokens need no vocabulary file, so the base policy ships with nothing to download. (The
verifier uses the LLaMA-style tokenizer of `rmjax.tokenizer`, built in the verifier issue.)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

PAD = 0
VOCAB_SIZE = 257  # 256 byte values shifted by one, plus padding
DEFAULT_MAX_LEN = 64


def encode_instructions(texts: Sequence[str], max_len: int = DEFAULT_MAX_LEN) -> np.ndarray:
    """Instructions -> int32 `[B, max_len]`: byte + 1 per position, cut at `max_len`, 0-padded.

    Text is stripped and lower-cased first: Bridge's instructions vary in case for the same task."""
    out = np.zeros((len(texts), max_len), dtype=np.int32)
    for i, text in enumerate(texts):
        raw = np.frombuffer(text.strip().lower().encode("utf-8")[:max_len], dtype=np.uint8)
        out[i, :len(raw)] = raw.astype(np.int32) + 1
    return out


def decode_instructions(tokens: np.ndarray) -> list[str]:
    """int32 `[B, L]` -> strings (inverse of `encode_instructions` up to the cut)."""
    return [bytes((row[row > 0] - 1).astype(np.uint8).tolist()).decode("utf-8", errors="replace")
            for row in np.asarray(tokens)]
