"""Grouped batches for verifier training, read from preference shards with grain (no TensorFlow).

Each batch holds G groups (one state each, K candidate actions) as numpy arrays:

    image         uint8   [G, H, W, 3]   decoded and resized
    action_tokens int32   [G, K, 7]      the candidates as tokens in the last 256 ids of vocab V
    actions       float32 [G, K, 7]      the candidates, raw
    nrmse         float32 [G, K]         label: NRMSE to a*
    valid         bool    [G, K]         False for slots without a distinct sample
    a_star        float32 [G, 7], state float32 [G, 7]
    instruction   str     [G],   episode int [G],   step int [G]

Records are split per process (grain `ShardByJaxProcess`, or explicit shard options), shuffled
with a seed, and the iterator's state can be saved and restored, so training resumes at exactly
the next batch.
"""

from __future__ import annotations

import dataclasses
import os

import grain
import numpy as np

from rmjax import actions
from rmjax.actions import ActionStats
from rmjax.errors import ConfigError
from rmjax.fileio import read_json
from data_pipeline import shards
from data_pipeline.images import decode_image


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    prefs_dir: str
    groups_per_batch: int = 8
    image_size: tuple[int, int] = (224, 224)
    vocab_size: int = 32000
    seed: int = 0
    shuffle: bool = True
    num_epochs: int | None = 1  # None: repeat forever
    drop_remainder: bool = True
    worker_count: int = 0  # grain worker processes; 0 decodes in the calling process
    process_index: int | None = None  # None: grain's ShardByJaxProcess
    process_count: int | None = None
    # Where the action statistics for tokens come from (default: prefs_dir). A held-out set must be
    # tokenized like the training set, so its loader points here at the training preferences.
    stats_dir: str | None = None

    def __post_init__(self):
        if self.groups_per_batch < 1:
            raise ConfigError(f"groups_per_batch must be >= 1, got {self.groups_per_batch}")
        if (self.process_index is None) != (self.process_count is None):
            raise ConfigError("process_index and process_count must be given together")
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))


class ParseGroup(grain.transforms.Map):
    """Shard record bytes -> one group's arrays (see the module docstring, without the G axis)."""

    def __init__(self, image_size: tuple[int, int], stats: ActionStats, vocab_size: int):
        self.image_size, self.stats, self.vocab_size = image_size, stats, vocab_size

    def map(self, record: bytes) -> dict:
        g = shards.decode_group(record)
        return {
            "image": decode_image(g["image"], self.image_size),
            "action_tokens": actions.encode(g["actions"], self.vocab_size, self.stats),
            "actions": g["actions"], "nrmse": g["nrmse"], "valid": g["valid"],
            "a_star": g["a_star"], "state": g["state"],
            "instruction": np.asarray(g["instruction"]), "episode": np.int64(g["episode"]),
            "step": np.int64(g["step"]),
        }


def load_stats(prefs_dir: str) -> ActionStats:
    path = os.path.join(prefs_dir, shards.STATS_FILE)
    if not os.path.exists(path):
        raise ConfigError(f"{prefs_dir!r} has no {shards.STATS_FILE}; is it a folder written by 'rmjax prefs generate'?")
    return ActionStats.from_dict(read_json(path, "written by 'rmjax prefs generate'; regenerate the folder"))


def make_loader(cfg: LoaderConfig) -> grain.DataLoader:
    """A grain DataLoader over every complete shard in `cfg.prefs_dir`."""
    paths = shards.shard_paths(cfg.prefs_dir)
    if not paths:
        raise ConfigError(f"{cfg.prefs_dir!r} holds no complete preference shards")
    source = grain.sources.ArrayRecordDataSource(paths)
    if cfg.process_index is None:
        shard_options = grain.sharding.ShardByJaxProcess(drop_remainder=False)
    else:
        shard_options = grain.sharding.ShardOptions(cfg.process_index, cfg.process_count, drop_remainder=False)
    sampler = grain.samplers.IndexSampler(len(source), shard_options=shard_options, shuffle=cfg.shuffle,
                                          num_epochs=cfg.num_epochs, seed=cfg.seed)
    ops = [ParseGroup(cfg.image_size, load_stats(cfg.stats_dir or cfg.prefs_dir), cfg.vocab_size),
           grain.transforms.Batch(cfg.groups_per_batch, drop_remainder=cfg.drop_remainder)]
    return grain.DataLoader(data_source=source, sampler=sampler, operations=ops, worker_count=cfg.worker_count)
