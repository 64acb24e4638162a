"""Preference shards on disk: ArrayRecord files of msgpack-encoded groups, plus manifests.

Layout of a preference folder `OUT/`:

    OUT/config.json                         the full generation config (identical for every process)
    OUT/stats.json                          the dataset's action statistics
    OUT/manifest-p00000-of-00002.json       one manifest per process: its shards, counts, checksums
    OUT/groups-p00000-of-00002-s00000.array_record
    ...

A shard is written to a temporary name and renamed when complete, then recorded in its process's
manifest (also written atomically); so after any interruption, a file with a final name is whole
and a manifest never names a missing shard. Records are deterministic bytes (msgpack with fixed
key order), so the same inputs give byte-identical shards.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
from typing import Any, Iterable

import msgpack
import numpy as np
from array_record.python import array_record_module

from rmjax.errors import ConfigError, DataError
from rmjax.fileio import atomic_write_json, read_json

STATS_FILE = "stats.json"  # the dataset's action statistics, for tokenizing actions without the dataset
GROUP_FIELDS = ("actions", "nrmse", "valid", "a_star", "state", "image", "instruction", "episode", "step")
_ARRAY_FIELDS = {"actions": np.float32, "nrmse": np.float32, "valid": np.bool_, "a_star": np.float32,
                 "state": np.float32}
_WRITER_OPTIONS = "group_size:1"  # one record per chunk: random access for the loader's shuffle


def encode_group(group: dict[str, Any]) -> bytes:
    """A group dict (fields `GROUP_FIELDS`) -> bytes. Arrays keep dtype and shape."""
    out = {}
    for name in GROUP_FIELDS:
        value = group[name]
        if name in _ARRAY_FIELDS:
            arr = np.ascontiguousarray(value, dtype=_ARRAY_FIELDS[name])
            out[name] = [list(arr.shape), arr.tobytes()]
        elif name in ("episode", "step"):
            out[name] = int(value)
        else:
            out[name] = value
    return msgpack.packb(out, use_bin_type=True)


def decode_group(record: bytes) -> dict[str, Any]:
    """Inverse of `encode_group`; arrays come back read-only."""
    raw = msgpack.unpackb(record, raw=False)
    group = {}
    for name in GROUP_FIELDS:
        value = raw[name]
        if name in _ARRAY_FIELDS:
            shape, data = value
            group[name] = np.frombuffer(data, dtype=_ARRAY_FIELDS[name]).reshape(shape)
        else:
            group[name] = value
    return group


def process_tag(process_index: int, process_count: int) -> str:
    return f"p{process_index:05d}-of-{process_count:05d}"


def shard_name(process_index: int, process_count: int, shard_index: int) -> str:
    return f"groups-{process_tag(process_index, process_count)}-s{shard_index:05d}.array_record"


def manifest_path(out: str, process_index: int, process_count: int) -> str:
    return os.path.join(out, f"manifest-{process_tag(process_index, process_count)}.json")


def stray_temporaries(out: str, process_index: int, process_count: int) -> list[str]:
    """Temporaries a killed run of this process left: half-written shards and manifest rewrites."""
    tag = process_tag(process_index, process_count)
    return sorted(glob.glob(os.path.join(out, f"groups-{tag}-*.tmp"))
                  + glob.glob(os.path.join(out, f".manifest-{tag}.json.*.tmp")))


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(path: str, records: Iterable[bytes]) -> tuple[int, str]:
    """Write records to `path` via a temporary name; returns (count, sha256 of the file)."""
    tmp = f"{path}.tmp"
    writer = array_record_module.ArrayRecordWriter(tmp, _WRITER_OPTIONS)
    count = 0
    try:
        for rec in records:
            writer.write(rec)
            count += 1
    finally:
        writer.close()
    digest = file_sha256(tmp)
    os.replace(tmp, path)
    return count, digest


def read_records(path: str) -> list[bytes]:
    reader = array_record_module.ArrayRecordReader(path)
    try:
        return reader.read(list(range(reader.num_records())))
    finally:
        reader.close()


def load_manifest(path: str) -> dict | None:
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(f"manifest {path} is not valid JSON: {e}") from e


def save_manifest(path: str, manifest: dict) -> None:
    atomic_write_json(path, manifest)


def all_manifests(out: str) -> list[dict]:
    """Every process manifest under `out`, in process order."""
    manifests = []
    for path in sorted(glob.glob(os.path.join(out, "manifest-p*-of-*.json"))):
        manifest = load_manifest(path)
        manifest["path"] = path
        manifests.append(manifest)
    return manifests


def shard_paths(out: str) -> list[str]:
    """The complete shards recorded in the manifests under `out`, in (process, shard) order."""
    return [os.path.join(out, s["file"]) for m in all_manifests(out) for s in m["shards"]]


def loadable_shard_paths(out: str) -> list[str]:
    """`shard_paths` of a finished folder, each checked to exist at its recorded size.

    Refused up front rather than met mid-run: a folder whose generation has not finished (training
    would quietly use part of it) and a shard that is gone or cut short (a partial copy), which the
    ArrayRecord reader would only report as a bare RuntimeError somewhere in an epoch.
    """
    manifests = all_manifests(out)
    unfinished = unfinished_processes(manifests, manifests[0]["num_processes"]) if manifests else []
    if unfinished:
        raise ConfigError(f"{out!r} is unfinished: process(es) {', '.join(map(str, unfinished))} of "
                          f"{manifests[0]['num_processes']} have not completed generation; rerun 'rmjax prefs "
                          f"generate' with the same flags to finish it")
    paths = []
    for m in manifests:
        for entry in m["shards"]:
            path = os.path.join(out, entry["file"])
            size = os.path.getsize(path) if os.path.exists(path) else None
            if size is None or size != entry.get("bytes", size):
                problem = ("is missing" if size is None else
                           f"has {size} bytes, {entry['bytes']} were written (cut short or replaced)")
                raise DataError(f"preference shard {path} {problem}; copy the folder again or regenerate it "
                                f"(rerun 'rmjax prefs generate' with the same flags)")
            paths.append(path)
    return paths


def verified_prefix(out: str, manifest: dict) -> list[dict]:
    """The manifest's shards that still exist with their recorded checksum, up to the first that does not."""
    kept = []
    for entry in manifest["shards"]:
        path = os.path.join(out, entry["file"])
        if not os.path.exists(path) or file_sha256(path) != entry["sha256"]:
            break
        kept.append(entry)
    return kept


def locate_record(out: str, index: int) -> str:
    """Which shard of `out` holds record `index` of `loadable_shard_paths(out)` in order, and where:
    "FILE, record J" (the folder alone where a manifest does not count its groups)."""
    start = 0
    for m in all_manifests(out):
        for entry in m["shards"]:
            if "groups" not in entry:
                return out
            if index < start + entry["groups"]:
                return f"{os.path.join(out, entry['file'])}, record {index - start}"
            start += entry["groups"]
    return out


def unfinished_processes(manifests: list[dict], count: int) -> list[int]:
    """The processes of a `count`-process generation without a complete manifest among `manifests`."""
    done = {m["process_index"] for m in manifests if m["complete"] and m["num_processes"] == count}
    return sorted(set(range(count)) - done)


def training_overlap(train_dir: str, heldout_dir: str) -> str | None:
    """How the held-out preference folder overlaps the training one, or None: the same folder, shards
    in common (a copy), or a training folder that is a subset of it (`subset_of`, as data_scaling
    writes). Held-out accuracy on such groups is training accuracy."""
    if os.path.realpath(train_dir) == os.path.realpath(heldout_dir):
        return "is the training folder itself"
    digests = lambda d: {e["sha256"] for m in all_manifests(d) for e in m["shards"]}
    shared = digests(train_dir) & digests(heldout_dir)
    if shared:
        return f"shares {len(shared)} shard(s) with the training folder {train_dir!r}"
    config = os.path.join(train_dir, "config.json")
    subset_of = read_json(config).get("subset_of") if os.path.isfile(config) else None
    if subset_of and os.path.realpath(subset_of) == os.path.realpath(heldout_dir):
        return f"holds the groups the training folder {train_dir!r} was drawn from"
    return None


def slice_bounds(num_items: int, index: int, count: int) -> tuple[int, int]:
    """Items [start, stop) of process `index` of `count`: contiguous, near-equal, covering all
    (episodes of a split, records of a preference folder)."""
    return num_items * index // count, num_items * (index + 1) // count
