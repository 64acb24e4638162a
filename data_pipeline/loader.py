"""Grouped batches for verifier training, read from preference shards with grain (no TensorFlow).

Each batch holds G groups (one state each, K candidate actions) as numpy arrays:

    image         uint8   [G, H, W, 3]   decoded and resized
    action_tokens int32   [G, K, 7]      the candidates as tokens in the last 256 ids of vocab V
    actions       float32 [G, K, 7]      the candidates, raw
    nrmse         float32 [G, K]         label: NRMSE to a*
    valid         bool    [G, K]         False for slots without a distinct sample
    a_star        float32 [G, 7], state float32 [G, 7]
    instruction   str     [G],   episode int [G],   step int [G]

Records are split per process (contiguous slices: `jax.process_index()`, or explicit options), shuffled
with a seed, and the iterator's state can be saved and restored, so training resumes at exactly
the next batch.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterator

import grain
import numpy as np

from rmjax import actions
from rmjax.actions import ActionStats
from rmjax.errors import ConfigError, DataError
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
    # With a finite num_epochs, every process then reads len // processes records (see make_loader).
    drop_remainder: bool = True
    # Held-out evaluation: every process yields the same number of batches, ceil(ceil(N / P) / G),
    # the last ones padded with groups whose slots are all invalid (no pairs), so each group is
    # scored exactly once and every process runs the same number of (collective) eval steps.
    pad_last: bool = False
    worker_count: int = 0  # grain worker processes; 0 decodes in the calling process
    process_index: int | None = None  # None: jax.process_index() of jax.process_count()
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
        if self.pad_last and (self.num_epochs != 1 or self.drop_remainder):
            raise ConfigError("pad_last is for one pass (num_epochs=1) without drop_remainder")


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


def make_loader(cfg: LoaderConfig) -> grain.DataLoader | Iterator[dict]:
    """A grain DataLoader over every complete shard in `cfg.prefs_dir` (with `pad_last`, a plain
    iterator over its padded batches: one pass needs no saved position)."""
    if not os.path.isdir(cfg.prefs_dir):
        raise ConfigError(f"preference folder {cfg.prefs_dir!r} does not exist (or is not a folder); make it "
                          f"with 'rmjax prefs generate'")
    paths = shards.loadable_shard_paths(cfg.prefs_dir)
    if not paths:
        raise ConfigError(f"{cfg.prefs_dir!r} holds no complete preference shards")
    source = grain.sources.ArrayRecordDataSource(paths)
    if cfg.process_index is None:
        import jax

        index, count = jax.process_index(), jax.process_count()
    else:
        index, count = cfg.process_index, cfg.process_count
    # Our own contiguous slice rather than grain's shard options: those cut every shard to the
    # shortest one's length, leaving records unread (2 of 250 over 4 processes).
    lo, hi = shards.slice_bounds(len(source), index, count)
    if cfg.num_epochs is not None and not cfg.pad_last:
        # Finite passes: slices that differ by a record can give processes batch counts that differ
        # by one (62 and 63 records at 21 a batch: 2 and 3 with the partial batch dropped, 2 and 3
        # at 31 a batch with it kept), and the process with more would wait forever in a
        # collective its peers never join. Every process reads the smallest slice's length (at most
        # one record each left unread). `pad_last` evens the counts out by padding instead.
        hi = lo + len(source) // count
    if hi == lo:
        raise ConfigError(f"{cfg.prefs_dir!r} has {len(source)} groups, fewer than the {count} processes: "
                          f"process {index} would read none")
    sampler = grain.samplers.IndexSampler(hi - lo, shard_options=grain.sharding.NoSharding(), shuffle=cfg.shuffle,
                                          num_epochs=cfg.num_epochs, seed=cfg.seed)
    ops = [ParseGroup(cfg.image_size, load_stats(cfg.stats_dir or cfg.prefs_dir), cfg.vocab_size),
           grain.transforms.Batch(cfg.groups_per_batch, drop_remainder=cfg.drop_remainder)]
    loader = grain.DataLoader(data_source=_Slice(source, lo, hi, cfg.prefs_dir), sampler=sampler, operations=ops,
                              worker_count=cfg.worker_count)
    if not cfg.pad_last:
        return loader
    per_process = -(-len(source) // count)
    return _padded(loader, cfg.groups_per_batch, -(-per_process // cfg.groups_per_batch))


class _Slice:
    """Records [lo, hi) of a random-access source, indexed from 0; a record that cannot be read is a
    DataError naming its shard (`prefs_dir`'s), not the ArrayRecord reader's bare RuntimeError."""

    def __init__(self, source, lo: int, hi: int, prefs_dir: str):
        self.source, self.lo, self.hi, self.prefs_dir = source, lo, hi, prefs_dir

    def __len__(self):
        return self.hi - self.lo

    def __getitem__(self, i):
        try:
            return self.source[self.lo + i]
        except (RuntimeError, OSError) as e:  # a damaged chunk: the size check cannot see an edit in place
            raise DataError(f"preference shard {shards.locate_record(self.prefs_dir, self.lo + i)} cannot be read "
                            f"({e}); rerun the command that wrote it ('rmjax prefs generate' with the flags in its "
                            f"config.json, or experiments.data_scaling for a subset: both check every shard's "
                            f"checksum and write a damaged one again), or copy the folder again") from None

    def __repr__(self):  # grain checks a restored iterator's source by its repr
        return f"_Slice({self.source!r}, lo={self.lo}, hi={self.hi})"


def _padded(batches, groups: int, count: int):
    """Exactly `count` batches of `groups` groups: short or missing ones filled with copies of a
    real group whose slots are all invalid (they add no pairs, so no metric counts them)."""
    template = None
    it = iter(batches)
    for _ in range(count):
        batch = next(it, None)
        if template is None:  # the process's first batch; every process has at least one group
            template = {k: v[:1] for k, v in batch.items()}
        n = 0 if batch is None else len(batch["valid"])
        if n == groups:
            yield batch
            continue
        fill = {k: np.repeat(v, groups - n, axis=0) for k, v in template.items()}
        fill["valid"] = np.zeros_like(fill["valid"])
        yield fill if batch is None else {k: np.concatenate([batch[k], fill[k]]) for k in batch}
