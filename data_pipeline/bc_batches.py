"""Behavior-cloning batches for the base policy: an endless, seeded stream of numpy batches.

    batch = {"image": uint8 [B, H, W, 3], "state": float32 [B, 7],
             "instruction": int32 [B, L], "action_bins": int32 [B, 7] in 1..256}

Tuples come from `rlds.iter_tuples` (this process's slice, validated, actions normalized with the
given statistics), epoch after epoch; each epoch reshuffles the episodes with its own seed, and a
seeded shuffle buffer of tuples mixes steps across episodes (neighbouring steps of one demo are
nearly identical, so unmixed batches would be). Images stay encoded in the buffer and are
decoded at the reader's `image_size` only when a batch is assembled. Bins use the shared
tokenizer of `rmjax.actions`, so they equal the verifier's action tokens bin for bin.
"""

from __future__ import annotations

import dataclasses
from typing import Iterator

import numpy as np

from rmjax import actions, instructions as instr_lib
from rmjax.actions import ActionStats
from rmjax.errors import ConfigError, DataError
from data_pipeline.images import decode_images
from data_pipeline.rlds import ReaderConfig, SkipCounter, StepTuple, iter_tuples, seeded_shuffle

# Any vocabulary larger than the 256 action tokens gives the same bins: d = V - token(V).
_NOMINAL_VOCAB = actions.NUM_BINS + 1


def action_bins(normalized: np.ndarray) -> np.ndarray:
    """Normalized actions `[..., 7]` -> int32 bins `[..., 7]` in 1..256 (via `actions.tokenize`)."""
    return (_NOMINAL_VOCAB - actions.tokenize(normalized, _NOMINAL_VOCAB)).astype(np.int32)


def _endless_tuples(cfg: ReaderConfig, stats: ActionStats, skips: SkipCounter | None) -> Iterator[StepTuple]:
    epoch = 0
    while True:
        # A new episode order each epoch, still a function of the seed alone.
        epoch_cfg = dataclasses.replace(cfg, seed=cfg.seed + 1_000_003 * epoch)
        count = 0
        for tup in iter_tuples(epoch_cfg, stats, skips if epoch == 0 else None):
            count += 1
            yield tup
        if count == 0:
            raise DataError("no valid tuples to train on (the split is empty or every episode was skipped)",
                            source=cfg.data_dir, split=cfg.split)
        epoch += 1


def bc_batches(cfg: ReaderConfig, stats: ActionStats, batch_size: int,
               max_instruction_len: int = instr_lib.DEFAULT_MAX_LEN, shuffle_buffer: int = 1024,
               skips: SkipCounter | None = None) -> Iterator[dict[str, np.ndarray]]:
    """Endless batches of `batch_size` tuples (see the module docstring for the keys and shapes).

    The order depends on `cfg.seed` alone. With `cfg.shuffle=False` tuples come in file order and
    no buffer is used (for inspection). Raises `DataError` when the split yields no tuple at all.
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
    if shuffle_buffer < 1:
        raise ConfigError(f"shuffle_buffer must be >= 1, got {shuffle_buffer}")
    stream = _endless_tuples(cfg, stats, skips)
    if cfg.shuffle:
        stream = seeded_shuffle(stream, shuffle_buffer, [cfg.seed, 0xBC])
    while True:
        chunk = [next(stream) for _ in range(batch_size)]
        yield {
            "image": decode_images([t.image for t in chunk], cfg.image_size),
            "state": np.stack([t.state for t in chunk]).astype(np.float32),
            "instruction": instr_lib.encode_instructions([t.instruction for t in chunk], max_instruction_len),
            "action_bins": action_bins(np.stack([t.action_norm for t in chunk])),
        }
