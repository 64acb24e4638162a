"""Action statistics of a dataset split: computed in one pass, cached by the dataset's identity.

The cache file sits next to the run's outputs (`cache_dir`) and holds the identity it was made
from; a second run over the same dataset loads it instead of reading the split again. Identity is
content, not location: the dataset's name, version, split, file names and sizes, its
dataset_info.json, and the bad-record policy (skipping changes which actions count).
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from rmjax.actions import ActionStats
from rmjax.errors import DataError
from rmjax.fileio import atomic_write_json
from data_pipeline.rlds import ReaderConfig, iter_episodes, open_builder, require_split, whole_split

CACHE_PREFIX = "action_stats-"


_WINDOW, _WINDOWS = 1 << 16, 9  # bytes per sampled window, windows per file


def sampled_sha256(path: str) -> str:
    """sha256 of `_WINDOWS` evenly spaced 64 KiB windows of a file (all of it when small): a
    re-export changes the bytes of every record, so this tells one from the other without
    reading a multi-GB shard whole."""
    size = os.path.getsize(path)
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as f:
        if size <= _WINDOW * _WINDOWS:
            h.update(f.read())
        else:
            for i in range(_WINDOWS):
                f.seek((size - _WINDOW) * i // (_WINDOWS - 1))
                h.update(f.read(_WINDOW))
    return h.hexdigest()


def dataset_identity(cfg: ReaderConfig) -> dict:
    """What makes two datasets the same for statistics (and a resumed run's input the same): a
    JSON-able dict of the dataset's name, version, split, files with their sizes and sampled
    content hashes, its dataset_info.json, and the bad-record policy."""
    builder = open_builder(cfg.data_dir)
    folder = str(builder.data_dir)
    require_split(builder, cfg.split, cfg.data_dir)
    split = builder.info.splits[cfg.split]
    files = []
    for name in split.filenames:
        path = os.path.join(folder, os.path.basename(name))
        if not os.path.isfile(path):
            raise DataError(f"file {os.path.basename(name)} listed in dataset_info.json is missing",
                            source=cfg.data_dir, split=cfg.split)
        files.append([os.path.basename(name), os.path.getsize(path), sampled_sha256(path)])
    with open(os.path.join(folder, "dataset_info.json"), "rb") as f:
        info_sha = hashlib.sha256(f.read()).hexdigest()
    return {"name": builder.info.name, "version": str(builder.info.version), "split": cfg.split,
            "num_episodes": split.num_examples, "files": files, "dataset_info_sha256": info_sha,
            "on_bad": cfg.on_bad}


def identity_key(identity: dict) -> str:
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def compute_action_stats(cfg: ReaderConfig) -> ActionStats:
    """One pass over the whole split (all processes' slices), then `ActionStats.from_actions`."""
    actions = [ep.actions for ep in iter_episodes(whole_split(cfg))]
    if not actions:
        raise DataError("no valid episodes to compute action statistics from",
                        source=cfg.data_dir, split=cfg.split)
    return ActionStats.from_actions(np.concatenate(actions))


def load_or_compute_stats(cfg: ReaderConfig, cache_dir: str, identity: dict | None = None) -> ActionStats:
    """Cached `compute_action_stats`: reuses `cache_dir/action_stats-<key>.json` when its identity
    matches (`identity`: `dataset_identity(cfg)`, when the caller has it already)."""
    identity = identity or dataset_identity(cfg)
    path = os.path.join(cache_dir, f"{CACHE_PREFIX}{identity_key(identity)}.json")
    try:
        with open(path) as f:
            cached = json.load(f)
        if cached.get("identity") == identity:
            return ActionStats.from_dict(cached["stats"])
    except (OSError, ValueError, KeyError, TypeError):  # absent or damaged: a cache miss, rewritten below
        pass
    stats = compute_action_stats(cfg)
    atomic_write_json(path, {"identity": identity, "stats": stats.to_dict()})
    return stats
