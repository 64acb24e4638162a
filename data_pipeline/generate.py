"""Sharded, resumable generation of preference groups (`rmjax prefs generate`).

Work is split twice, both deterministically: processes read disjoint slices of the split (the
reader's `process_index`/`process_count`), and each process cuts its seeded tuple stream into
shards of `groups_per_shard` tuples. Shard `j` of process `p` uses the random key
`fold_in(fold_in(fold_in(key(seed), p), j), batch)` for its batches, so it can be made again, alone,
with the same bytes. A re-run after an interruption therefore keeps the shards its manifest
lists (checksums verified), skips their tuples in the stream, and makes only the rest; the result
is byte-identical to an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
import tempfile
from typing import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from rmjax.actions import ActionStats
from rmjax.errors import ConfigError, DataError, UserError
from rmjax.fileio import atomic_write_json, read_config, read_json, require_folder, set_file_mode
from rmjax.instructions import DEFAULT_MAX_LEN, encode_instructions
from rmjax.samplers import Sampler
from data_pipeline import shards
from data_pipeline.images import decode_images
from data_pipeline.preferences import comparison_counts, make_clusterer
from data_pipeline.rlds import (ReaderConfig, SkipCounter, StepTuple, iter_tuples, open_builder, require_split,
                                 validate_schema)
from data_pipeline.stats import dataset_identity, load_or_compute_stats

SAMPLER_CHOICES = ("policy", "gaussian", "random")


@dataclasses.dataclass(frozen=True)
class PrefsConfig:
    """Everything that determines the bytes of the output. Saved as OUT/config.json."""

    data_dir: str
    policy: str  # a policy run directory, or "random" for the policy-free sampler
    # The policy run's checkpoint step. None: its latest, pinned by `pin_policy_step` when the folder is
    # started and recorded in config.json, so a resume samples the same policy though training went on.
    policy_step: int | None = None
    split: str = "train"
    # Actions of every split are normalized (NRMSE labels, k-means, the random box) with the
    # training split's statistics, as OpenVLA's are: a held-out set labelled with its own would
    # rank some pairs the other way.
    stats_split: str = "train"
    image_key: str = "image_0"
    on_bad: str = "error"
    sampler: str = "policy"  # policy samples | Gaussian fitted on gaussian_base policy samples | random
    n: int = 64
    k: int = 8
    temperature: float = 1.0
    gaussian_base: int = 4
    seed: int = 0
    groups_per_shard: int = 1024
    batch_size: int = 64
    kmeans_iters: int = 20
    num_processes: int = 1

    def __post_init__(self):
        if self.sampler not in SAMPLER_CHOICES:
            raise ConfigError(f"sampler must be one of {SAMPLER_CHOICES}, got {self.sampler!r}")
        if self.policy == "random":  # no policy: the only sampler there is, recorded as such
            if self.sampler == "gaussian":
                raise ConfigError("the gaussian sampler needs a policy run to fit on; --policy random has none")
            object.__setattr__(self, "sampler", "random")
            if self.policy_step is not None:
                raise ConfigError("policy_step is for a policy run; --policy random has no checkpoints")
        if self.n < 2:
            raise ConfigError(f"n must be at least 2 (N policy samples are clustered to K >= 2), got {self.n}")
        if self.k < 2:
            raise ConfigError(f"k must be at least 2 (a group needs a pair), got {self.k}")
        if self.k > self.n:
            raise ConfigError(f"k ({self.k}) cannot exceed n ({self.n}): K representatives come from N samples")
        for name in ("groups_per_shard", "batch_size", "kmeans_iters", "num_processes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.temperature < 0:
            raise ConfigError(f"temperature must be >= 0, got {self.temperature}")
        if self.sampler == "gaussian" and self.gaussian_base < 2:
            raise ConfigError(f"gaussian_base must be >= 2 for a covariance, got {self.gaussian_base}")
        object.__setattr__(self, "data_dir", os.path.abspath(self.data_dir))
        if self.policy != "random":
            object.__setattr__(self, "policy", os.path.abspath(self.policy))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def reader(self, process_index: int) -> ReaderConfig:
        return ReaderConfig(data_dir=self.data_dir, split=self.split, image_key=self.image_key, on_bad=self.on_bad,
                            seed=self.seed, process_index=process_index, process_count=self.num_processes)


# What OUT/config.json may hold: the config, and what experiments.data_scaling adds to a subset's.
PREFS_KEYS = frozenset(f.name for f in dataclasses.fields(PrefsConfig)) | {"subset_of", "records_sha256",
                                                                            "comparison_budget"}
POLICY_PIN_FILE = "policy_pin.json"  # the policy step the first process to start claimed (pin_policy_step)
DATASET_FILE = "dataset.json"  # the input's identity (data_pipeline.stats.dataset_identity), checked on resume


def pin_policy_step(cfg: PrefsConfig, out: str) -> PrefsConfig:
    """`cfg` with `policy_step` set: the one OUT/config.json records when resuming, else the policy
    run's latest checkpoint (unchanged for --policy random or a step given explicitly)."""
    if cfg.policy == "random" or cfg.policy_step is not None:
        return cfg
    path = os.path.join(out, "config.json")
    if os.path.exists(path):
        recorded = read_config(path, PREFS_KEYS, "use a new --out")
        if "policy_step" not in recorded:  # started before steps were pinned: resumes on the latest
            return cfg
        if recorded["policy_step"] is not None:
            return dataclasses.replace(cfg, policy_step=int(recorded["policy_step"]))
    from rmjax.policy_io import latest_policy_step

    # Processes started together all find no config.json yet (it is written once the policy has
    # loaded): the first to claim OUT/policy_pin.json decides for all, or a checkpoint saved between
    # their starts would have them sample two policies into one folder.
    require_folder(out, "--out")
    os.makedirs(out, exist_ok=True)
    pin = os.path.join(out, POLICY_PIN_FILE)
    claim = {"policy": cfg.policy, "policy_step": latest_policy_step(cfg.policy)}
    fd, tmp = tempfile.mkstemp(dir=out, prefix=f".{POLICY_PIN_FILE}.")
    set_file_mode(fd)
    with os.fdopen(fd, "w") as f:
        json.dump(claim, f)
    try:
        os.link(tmp, pin)  # atomic, and fails where the file exists: the claim is whole or absent
    except FileExistsError:
        claimed = read_json(pin, "delete it and rerun")
        if claimed.get("policy") != cfg.policy:  # left by an earlier start on another policy: no shards yet
            os.replace(tmp, pin)
        else:
            claim = claimed
    except OSError:  # a filesystem without hard links: the claim is still atomic, not exclusive
        os.replace(tmp, pin)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return dataclasses.replace(cfg, policy_step=int(claim["policy_step"]))


def check_config(cfg: PrefsConfig, out: str) -> bool:
    """True if OUT/config.json exists and equals `cfg`, False if absent; a different one is an error
    (no silent mixing of two configs in one folder)."""
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        return False
    existing = read_config(path, PREFS_KEYS, "use a new --out")
    wanted = cfg.to_dict()
    # A key absent there reads as None: folders from before a field existed resume at its default.
    diff = sorted(k for k in set(existing) | set(wanted) if existing.get(k) != wanted.get(k))
    if diff:
        detail = ", ".join(f"{k}: {existing.get(k)!r} there vs {wanted.get(k)!r} now" for k in diff)
        raise ConfigError(f"{out} holds preferences of another config ({detail}); use a new --out "
                          f"or the same flags to resume")
    return True


def _chunks(items: Iterator, size: int) -> Iterator[list]:
    while True:
        chunk = list(itertools.islice(items, size))
        if not chunk:
            return
        yield chunk


def sampler_inputs(sampler: Sampler) -> tuple[tuple[int, int] | None, int]:
    """(image size the sampler wants or None, instruction length) from the sampler or its base."""
    inner = getattr(sampler, "base", sampler)
    return getattr(inner, "image_size", None), getattr(inner, "instruction_len", DEFAULT_MAX_LEN)


class _BatchRunner:
    """Sampling + clustering of one padded batch, jitted once, batch sharded over local devices."""

    def __init__(self, cfg: PrefsConfig, sampler: Sampler, stats: ActionStats):
        self.cfg = cfg
        self.image_size, self.instruction_len = sampler_inputs(sampler)
        devices = jax.local_devices()
        # The batch splits evenly over as many local devices as divide it.
        count = max(d for d in range(1, len(devices) + 1) if cfg.batch_size % d == 0)
        self.mesh = Mesh(np.array(devices[:count]), ("data",))
        self.sharding = NamedSharding(self.mesh, PartitionSpec("data"))
        cluster = make_clusterer(stats, cfg.k, cfg.kmeans_iters)
        n, temperature = cfg.n, cfg.temperature

        @jax.jit
        def run(rng, obs, instructions, a_star):
            sample_rng, cluster_rng = jax.random.split(rng)
            samples = sampler.sample(sample_rng, obs, instructions, n, temperature).astype(jnp.float32)
            # A NaN sample would win every argmin in k-means and its label's comparisons, so a row
            # with one is refused (on the host, where the shard and step can be named).
            finite = jnp.all(jnp.isfinite(samples), axis=(1, 2))
            return (*cluster(cluster_rng, samples, a_star), finite)

        self.run = run

    def launch(self, rng, batch: list[StepTuple]):
        """Decode and send one batch and start its device work; returns without waiting for it."""
        b = self.cfg.batch_size
        rows = batch + [batch[-1]] * (b - len(batch))  # pad to one shape: one compilation
        obs = {"state": np.stack([t.state for t in rows])}
        if self.image_size is not None:
            obs["image"] = decode_images([t.image for t in rows], self.image_size)
        put = lambda x: jax.device_put(x, self.sharding)
        obs = {k: put(v) for k, v in obs.items()}
        instructions = put(encode_instructions([t.instruction for t in rows], self.instruction_len))
        a_star = put(np.stack([t.action for t in rows]))
        return self.run(rng, obs, instructions, a_star)

    @staticmethod
    def fetch(launched, n: int):
        """The first `n` rows of a launched batch's (actions, nrmse, valid, finite), on the host."""
        return tuple(np.asarray(x)[:n] for x in launched)


def _shard_groups(runner: _BatchRunner, key, tuples: list[StepTuple], name: str = ""):
    """Groups of one shard (file `name`), plus its summary counts."""
    groups, comparisons, ties, errs = [], 0, 0, []
    size = runner.cfg.batch_size
    batches = [tuples[start:start + size] for start in range(0, len(tuples), size)]

    def launched():
        # One batch ahead: the next batch's images decode on the host while the device works on
        # this one (jax dispatch is asynchronous; `fetch` is where the host waits).
        ahead = None
        for b, batch in enumerate(batches):
            now = (batch, runner.launch(jax.random.fold_in(key, b), batch))
            if ahead is not None:
                yield ahead
            ahead = now
        if ahead is not None:
            yield ahead

    for batch, pending in launched():
        chosen, err, valid, finite = runner.fetch(pending, len(batch))
        if not finite.all():
            t = batch[int(np.argmin(finite))]
            raise DataError(f"the {runner.cfg.sampler} sampler returned a non-finite action (NaN or inf) among "
                            f"its {runner.cfg.n} samples for this step, making {name}: its labels would be "
                            f"arbitrary; check the policy checkpoint or server", source=runner.cfg.data_dir,
                            split=runner.cfg.split, episode=t.episode_index, step=t.step)
        for t, a, e, v in zip(batch, chosen, err, valid):
            c, tie = comparison_counts(e, v)
            comparisons += c
            ties += tie
            errs.append(e[v])
            groups.append({"actions": a, "nrmse": e, "valid": v, "a_star": t.action, "state": t.state,
                           "image": t.image, "instruction": t.instruction, "episode": t.episode_index,
                           "step": t.step})
    e = np.concatenate(errs) if errs else np.zeros(0)
    summary = {"groups": len(groups), "comparisons": comparisons, "ties": ties, "valid_actions": int(e.size),
               "nrmse_sum": float(e.sum()), "nrmse_min": float(e.min()) if e.size else None,
               "nrmse_max": float(e.max()) if e.size else None}
    return groups, summary


def generate(cfg: PrefsConfig, out: str, process_index: int, make_sampler: Callable[[ActionStats], Sampler],
             progress: bool = False) -> dict:
    """Generate (or resume) this process's shards under `out`; returns its manifest.

    `make_sampler` must sample the policy checkpoint `pin_policy_step(cfg, out).policy_step`: generate
    has pinned it before it calls `make_sampler`, so asking there gives the same step."""
    if not 0 <= process_index < cfg.num_processes:
        raise ConfigError(f"process index {process_index} (--process-id) is outside 0..{cfg.num_processes - 1} "
                          f"(--num-processes {cfg.num_processes})")
    require_folder(out, "--out")
    builder = open_builder(cfg.data_dir)  # fail on a bad path before writing anything
    require_split(builder, cfg.split, cfg.data_dir)
    require_split(builder, cfg.stats_split, cfg.data_dir)
    validate_schema(builder, cfg.image_key)
    if builder.info.splits[cfg.split].num_examples == 0:
        raise DataError("the split has no episodes to generate preferences from", source=cfg.data_dir,
                        split=cfg.split)
    if cfg.policy != "random" and not os.path.isdir(cfg.policy):
        raise ConfigError(f"policy run {cfg.policy!r} does not exist (train one with 'rmjax policy train')")
    pin = os.path.join(out, POLICY_PIN_FILE)
    pinned_here = not os.path.exists(pin)
    cfg = pin_policy_step(cfg, out)
    try:
        resuming = check_config(cfg, out)
        reader = cfg.reader(process_index)
        stats_reader = dataclasses.replace(reader, split=cfg.stats_split)
        identity = {"split": dataset_identity(reader), "stats_split": dataset_identity(stats_reader)}
        identity_path = os.path.join(out, DATASET_FILE)
        if resuming and os.path.exists(identity_path) and read_json(identity_path, "use a new --out") != identity:
            raise ConfigError(f"the dataset at {cfg.data_dir} changed since {out} was started (files, sizes or "
                              f"contents differ from {identity_path}); its shards would mix two datasets: "
                              f"use a new --out")
        # (A failure past here leaves the statistics' cache, named by the split's contents: reused.)
        stats = load_or_compute_stats(stats_reader, out, identity["stats_split"])
        sampler = make_sampler(stats)  # a bad checkpoint fails here, before config or shards are written
    except UserError:
        # Bad input in a new folder: the pin this call made goes too, so a corrected rerun (say,
        # another --policy-step) is not held to it. Once config.json exists the config pins the step.
        # One process only: of several, one that lost the claim to a peer would remove the peer's pin.
        if (pinned_here and cfg.num_processes == 1 and not os.path.exists(os.path.join(out, "config.json"))
                and os.path.exists(pin)):
            os.unlink(pin)
        raise
    if not resuming:
        atomic_write_json(os.path.join(out, "config.json"), cfg.to_dict())
    if not os.path.exists(identity_path):
        atomic_write_json(identity_path, identity)
    # The loader tokenizes actions with the dataset's statistics; it reads them from here.
    atomic_write_json(os.path.join(out, shards.STATS_FILE), stats.to_dict())
    mpath = shards.manifest_path(out, process_index, cfg.num_processes)
    manifest = shards.load_manifest(mpath) or {"process_index": process_index, "num_processes": cfg.num_processes,
                                               "shards": [], "complete": False}
    intact = shards.verified_prefix(out, manifest)  # every shard read and hashed: once
    if manifest["complete"] and intact == manifest["shards"]:
        return manifest
    manifest["shards"] = intact
    manifest["complete"] = False
    for stray in shards.stray_temporaries(out, process_index, cfg.num_processes):
        os.unlink(stray)

    runner = _BatchRunner(cfg, sampler, stats)
    # k-means under vmap rounds differently at another per-device batch, and a few of a shard's
    # representatives change: a resume on another device count would mix two outputs.
    if manifest["shards"] and manifest.get("devices", runner.mesh.size) != runner.mesh.size:
        raise ConfigError(f"{out} was generated on {manifest['devices']} local devices, this process has "
                          f"{runner.mesh.size}; resume with the same device count or use a new --out")
    manifest["devices"] = runner.mesh.size
    base_key = jax.random.fold_in(jax.random.key(cfg.seed), process_index)
    done = len(manifest["shards"])
    total = stats.num_transitions // cfg.num_processes if stats.num_transitions else None
    bar = tqdm(total=total, unit="tuple", file=sys.stderr, disable=not progress, desc=f"prefs p{process_index}")
    skips = SkipCounter()  # over the whole slice: a resume re-reads the episodes of finished shards
    for j, chunk in enumerate(_chunks(iter_tuples(reader, stats, skips), cfg.groups_per_shard)):
        bar.update(len(chunk))
        if j < done:
            continue  # made before the interruption; its tuples are read to keep the stream aligned
        name = shards.shard_name(process_index, cfg.num_processes, j)
        groups, summary = _shard_groups(runner, jax.random.fold_in(base_key, j), chunk, name)
        path = os.path.join(out, name)
        count, digest = shards.write_shard(path, (shards.encode_group(g) for g in groups))
        manifest["shards"].append({"file": name, "index": j, "sha256": digest, "bytes": os.path.getsize(path),
                                   **summary})
        shards.save_manifest(mpath, manifest)
    bar.close()
    manifest.update(complete=True, skipped_episodes=skips.episodes, skipped_reasons=dict(skips.reasons))
    shards.save_manifest(mpath, manifest)
    return manifest


def summarize_prefs(out: str) -> dict:
    """What `rmjax prefs inspect` prints: counts over every process's manifest."""
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        raise ConfigError(f"{out!r} is not a preference folder (no config.json)")
    cfg = read_config(path, PREFS_KEYS, f"{out!r} is not a preference folder written by 'rmjax prefs generate'")
    manifests = shards.all_manifests(out)
    entries = [s for m in manifests for s in m["shards"]]
    valid = sum(s["valid_actions"] for s in entries)
    mins = [s["nrmse_min"] for s in entries if s["nrmse_min"] is not None]
    maxs = [s["nrmse_max"] for s in entries if s["nrmse_max"] is not None]
    return {
        "groups": sum(s["groups"] for s in entries),
        "comparisons": sum(s["comparisons"] for s in entries),
        "skipped_episodes": sum(m.get("skipped_episodes", 0) for m in manifests),
        "ties": sum(s["ties"] for s in entries),
        "k": cfg["k"], "n": cfg["n"], "sampler": cfg["sampler"], "policy": cfg["policy"],
        "shards": len(entries),
        "processes": cfg["num_processes"],
        "complete": not shards.unfinished_processes(manifests, cfg["num_processes"]),
        "nrmse": {"mean": sum(s["nrmse_sum"] for s in entries) / valid if valid else None,
                  "min": min(mins) if mins else None, "max": max(maxs) if maxs else None},
    }
