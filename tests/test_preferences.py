"""Clustering, groups, sharded resumable generation and the grouped loader."""

import collections
import glob
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipeline import preferences, shards
from data_pipeline.generate import PrefsConfig, generate, summarize_prefs
from data_pipeline.loader import LoaderConfig, make_loader
from data_pipeline.rlds_writer import bridge_features, make_episode, write_rlds
from experiments import cli
from rmjax.actions import BRIDGE_V2_STATS
from rmjax.errors import ConfigError, DataError
from rmjax.samplers import RandomSampler

V = 32000


def test_kmeans_recovers_separated_clusters_with_real_samples():
    rng = np.random.default_rng(0)
    centers = np.array([[0.02 * i, -0.03 + 0.01 * i, 0.0, 0.0, 0.0, 0.0, float(i % 2)] for i in range(4)])
    samples = np.concatenate([c + rng.normal(0, 1e-4, size=(16, 7)) * [1, 1, 1, 1, 1, 1, 0] for c in centers])
    samples = samples[rng.permutation(len(samples))].astype(np.float32)
    cluster = preferences.make_clusterer(BRIDGE_V2_STATS, k=4)
    chosen, err, valid = cluster(jax.random.key(1), jnp.asarray(samples[None]), jnp.zeros((1, 7)))
    chosen = np.asarray(chosen[0])
    assert valid.all()
    for a in chosen:  # every representative is one of the samples ...
        assert np.any(np.all(samples == a, axis=-1))
    owner = np.argmin(((chosen[:, None] - centers[None]) ** 2).sum(-1), axis=1)
    assert sorted(owner) == [0, 1, 2, 3]  # ... and each true cluster gives exactly one
    np.testing.assert_allclose(np.asarray(err[0]), _nrmse(chosen, np.zeros(7)), rtol=1e-5)


def _nrmse(a, ref, stats=BRIDGE_V2_STATS):
    scale = np.concatenate([(stats.q99 - stats.q01)[:6], [1.0]])
    return np.sqrt((((a - ref) / scale) ** 2).mean(-1))


def test_duplicates_never_twice_and_invalid_slots_masked():
    rng = np.random.default_rng(1)
    distinct = rng.uniform(-0.01, 0.01, size=(3, 7)).astype(np.float32)
    samples = distinct[rng.integers(0, 3, size=40)]  # 40 samples, 3 distinct values
    cluster = preferences.make_clusterer(BRIDGE_V2_STATS, k=8)
    chosen, err, valid = cluster(jax.random.key(2), jnp.asarray(samples[None]), jnp.zeros((1, 7)))
    valid = np.asarray(valid[0])
    assert valid.sum() == 3
    kept = np.asarray(chosen[0])[valid]
    assert len({tuple(a) for a in kept}) == 3
    assert np.all(np.asarray(err[0])[~valid] == 0)


def test_comparisons_ties_and_pairs_by_hand():
    nrmse = np.array([0.3, 0.1, 0.3, 0.2, 0.9], np.float32)
    valid = np.array([True, True, True, True, False])
    # 4 valid -> 6 pairs; (0, 2) tie at 0.3 -> 5 comparisons.
    assert preferences.comparison_counts(nrmse, valid) == (5, 1)
    win, lose, delta = preferences.pairs(nrmse, valid)
    got = sorted(zip(win.tolist(), lose.tolist(), np.round(delta, 6).tolist()))
    assert got == sorted([(1, 0, 0.2), (3, 0, 0.1), (1, 2, 0.2), (1, 3, 0.1), (3, 2, 0.1)])


def test_group_record_round_trip_is_deterministic():
    g = {"actions": np.arange(14, dtype=np.float32).reshape(2, 7), "nrmse": np.array([0.1, 0.2], np.float32),
         "valid": np.array([True, False]), "a_star": np.zeros(7, np.float32), "state": np.ones(7, np.float32),
         "image": b"\xff\xd8jpeg", "instruction": "put carrot on plate", "episode": 3, "step": 4}
    blob = shards.encode_group(g)
    assert blob == shards.encode_group(dict(g))
    back = shards.decode_group(blob)
    for name, value in g.items():
        np.testing.assert_array_equal(back[name], value)


def _prefs_cfg(data_dir, **kw):
    base = dict(data_dir=data_dir, policy="random", n=16, k=4, seed=3, groups_per_shard=40, batch_size=16,
                kmeans_iters=5)
    base.update(kw)
    return PrefsConfig(**base)


def _random(stats):
    return RandomSampler(stats)


def _digests(out):
    return {os.path.basename(p): hashlib.sha256(open(p, "rb").read()).hexdigest()
            for p in sorted(shards.shard_paths(out))}


@pytest.fixture(scope="module")
def debug_prefs(bridge_debug_dir, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("prefs"))
    generate(_prefs_cfg(bridge_debug_dir), out, 0, _random)
    return out


def test_counts_equal_groups_times_pairs_minus_ties(debug_prefs):
    summary = summarize_prefs(debug_prefs)
    assert summary["complete"] and summary["groups"] == 250 and summary["shards"] == 7  # ceil(250 / 40)
    groups = [shards.decode_group(r) for p in shards.shard_paths(debug_prefs) for r in shards.read_records(p)]
    assert len(groups) == 250
    # Ties counted apart from the code under test: c equal values make c (c - 1) / 2 tied pairs.
    ties = sum(c * (c - 1) // 2 for g in groups
               for c in collections.Counter(g["nrmse"][g["valid"]].tolist()).values())
    pairs = sum(int(g["valid"].sum()) * (int(g["valid"].sum()) - 1) // 2 for g in groups)
    assert summary["comparisons"] == pairs - ties and summary["ties"] == ties
    assert pairs > 250 * 5  # nearly every group keeps its K = 4 distinct representatives
    # Labels are NRMSE of real samples to the tuple's own expert action, in the dataset's ranges.
    from data_pipeline.loader import load_stats

    stats = load_stats(debug_prefs)
    for g in groups[:20]:
        v = g["valid"]
        np.testing.assert_allclose(g["nrmse"][v], _nrmse(g["actions"][v], g["a_star"], stats), rtol=1e-5)
    assert {(g["episode"], g["step"]) for g in groups} == {(e, s) for e in range(25) for s in range(10)}


@pytest.fixture(scope="module")
def many_tuples(tmp_path_factory):
    """1,200 tuples (120 episodes x 10 steps): long enough a run to kill in the middle."""
    rng = np.random.default_rng(7)
    eps = [make_episode(images={"image_0": rng.integers(0, 255, (10, 8, 8, 3), dtype=np.uint8)},
                        states=rng.normal(size=(10, 7)),
                        actions=np.c_[rng.normal(0, 0.01, size=(10, 6)), rng.integers(0, 2, (10, 1))],
                        instruction=f"task {i % 4}") for i in range(120)]
    return write_rlds(str(tmp_path_factory.mktemp("many")), {"train": eps}, bridge_features((8, 8)))


def test_kill_9_then_resume_is_byte_identical(many_tuples, tmp_path):
    flags = dict(n=64, k=8, seed=11, groups_per_shard=16, batch_size=16, kmeans_iters=10)
    reference = str(tmp_path / "reference")
    generate(_prefs_cfg(many_tuples, **flags), reference, 0, _random)
    out = str(tmp_path / "killed")
    cmd = [os.path.join(os.path.dirname(sys.executable), "rmjax"), "prefs", "generate", "--data-dir", many_tuples,
           "--policy", "random", "--out", out, "--no-progress"]
    for name, value in flags.items():
        cmd += [f"--{name.replace('_', '-')}", str(value)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    manifest = shards.manifest_path(out, 0, 1)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        m = shards.load_manifest(manifest) if os.path.exists(manifest) else None
        if m and len(m["shards"]) >= 3:
            break
        time.sleep(0.01)
    assert proc.poll() is None, f"generation ended before it could be killed: {proc.stderr.read()}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = shards.load_manifest(manifest)
    assert not partial["complete"] and 3 <= len(partial["shards"]) < 75
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert len(_digests(out)) == 75
    assert _digests(out) == _digests(reference)
    assert summarize_prefs(out) == summarize_prefs(reference)
    assert not [f for f in os.listdir(out) if f.endswith(".tmp")]


def test_resume_removes_what_a_killed_write_left(bridge_debug_dir, debug_prefs, tmp_path):
    """A kill can land inside any atomic write: a shard's or the manifest's temporary stays behind."""
    out = str(tmp_path / "copy")
    shutil.copytree(debug_prefs, out)
    mpath = shards.manifest_path(out, 0, 1)
    manifest = shards.load_manifest(mpath)
    manifest["shards"], manifest["complete"] = manifest["shards"][:4], False
    shards.save_manifest(mpath, manifest)
    leftovers = [os.path.join(out, ".manifest-p00000-of-00001.json.x1y2.tmp"),
                 os.path.join(out, shards.shard_name(0, 1, 4) + ".tmp")]
    for path in leftovers:
        with open(path, "wb") as f:
            f.write(b"half")
    assert sorted(shards.stray_temporaries(out, 0, 1)) == sorted(leftovers)
    generate(_prefs_cfg(bridge_debug_dir), out, 0, _random)
    assert not [f for f in os.listdir(out) if f.endswith(".tmp")]
    assert _digests(out) == _digests(debug_prefs)


def test_two_processes_cover_every_tuple_once(bridge_debug_dir, tmp_path):
    out = str(tmp_path / "two")
    cfg = _prefs_cfg(bridge_debug_dir, num_processes=2)
    for p in (0, 1):
        generate(cfg, out, p, _random)
    summary = summarize_prefs(out)
    assert summary["complete"] and summary["processes"] == 2 and summary["groups"] == 250
    seen = [(g["episode"], g["step"]) for p in shards.shard_paths(out)
            for g in map(shards.decode_group, shards.read_records(p))]
    assert sorted(seen) == sorted({(e, s) for e in range(25) for s in range(10)})


def test_loader_every_group_once_per_epoch_across_two_processes(debug_prefs):
    seen = []
    for p in (0, 1):
        cfg = LoaderConfig(debug_prefs, groups_per_batch=8, image_size=(16, 16), seed=5, drop_remainder=False,
                           process_index=p, process_count=2)
        for batch in make_loader(cfg):
            assert batch["image"].shape[1:] == (16, 16, 3) and batch["action_tokens"].shape[1:] == (4, 7)
            assert batch["action_tokens"].min() >= V - 256 and batch["action_tokens"].max() <= V - 1
            seen += list(zip(batch["episode"].tolist(), batch["step"].tolist()))
    assert len(seen) == 250 and len(set(seen)) == 250


def test_loader_finite_passes_give_every_process_the_same_batch_count(debug_prefs):
    """250 groups over 4 processes are slices of 62, 63, 62, 63; at 21 a batch with the partial
    batch dropped those would be 2 and 3 batches, and a process with one more batch than its peers
    waits forever in that step's collective (at 31 a batch with it kept: 2 and 3 as well). Every
    process gets the same count, the records of each still its own."""
    for epochs, per_batch, drop, want in ((1, 21, True, 2), (2, 21, True, 5), (1, 31, False, 2)):
        counts, seen = [], []
        for p in range(4):
            cfg = LoaderConfig(debug_prefs, groups_per_batch=per_batch, image_size=(8, 8), seed=2, num_epochs=epochs,
                               drop_remainder=drop, process_index=p, process_count=4)
            batches = list(make_loader(cfg))
            counts.append(len(batches))
            seen.append({(e, s) for b in batches for e, s in zip(b["episode"].tolist(), b["step"].tolist())})
        assert counts == [want] * 4, (epochs, counts)
        assert all(not (a & b) for i, a in enumerate(seen) for b in seen[i + 1:])


def test_loader_resumes_at_the_exact_next_batch(debug_prefs):
    cfg = LoaderConfig(debug_prefs, groups_per_batch=4, image_size=(8, 8), seed=1, num_epochs=None,
                       process_index=0, process_count=1)
    it = iter(make_loader(cfg))
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(2)]
    resumed = iter(make_loader(cfg))
    resumed.set_state(state)
    for want in expected:
        got = next(resumed)
        for key in want:
            np.testing.assert_array_equal(got[key], want[key])


def test_loader_tokens_match_the_action_vocabulary(debug_prefs):
    from rmjax.actions import encode
    from data_pipeline.loader import load_stats

    batch = next(iter(make_loader(LoaderConfig(debug_prefs, groups_per_batch=2, image_size=(8, 8),
                                               process_index=0, process_count=1))))
    np.testing.assert_array_equal(batch["action_tokens"], encode(batch["actions"], V, load_stats(debug_prefs)))


# ---- bad input -------------------------------------------------------------------------------------

def _loader_on(out):
    return make_loader(LoaderConfig(out, groups_per_batch=2, image_size=(8, 8), process_index=0, process_count=1))


@pytest.mark.parametrize("damage, error, message", [
    ("unfinished", ConfigError, r"is unfinished: process\(es\) 0 of 1 have not completed"),
    ("missing", DataError, r"preference shard \S+s00001.array_record is missing"),
    ("cut short", DataError, r"preference shard \S+s00001.array_record has \d+ bytes, \d+ were written")])
def test_loader_refuses_an_unfinished_folder_and_damaged_shards_up_front(tmp_path, damage, error, message):
    """Caught when the loader is made, not as a bare RuntimeError from the ArrayRecord reader an
    epoch later (or, for an unfinished folder, never: training would use part of the data)."""
    out = str(tmp_path / "prefs")
    generate(_prefs_cfg(_small_dataset(str(tmp_path / "d")), groups_per_shard=8), out, 0, _random)
    assert len(list(_loader_on(out))) == 12  # 24 groups, whole
    mpath = shards.manifest_path(out, 0, 1)
    second = os.path.join(out, shards.shard_name(0, 1, 1))
    if damage == "unfinished":
        shards.save_manifest(mpath, dict(shards.load_manifest(mpath), complete=False))
    elif damage == "missing":
        os.unlink(second)
    else:
        with open(second, "r+b") as f:
            f.truncate(os.path.getsize(second) // 2)
    with pytest.raises(error, match=message):
        _loader_on(out)



@pytest.mark.parametrize("flags, message", [(["--k", "1"], "k must be at least 2"),
                                            (["--k", "20", "--n", "16"], "cannot exceed n")])
def test_bad_k_is_exit_2(bridge_debug_dir, tmp_path, capsys, flags, message):
    out = tmp_path / "o"
    args = ["prefs", "generate", "--data-dir", bridge_debug_dir, "--policy", "random", "--out", str(out)] + flags
    assert cli.main(args) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing written


def test_mismatched_config_in_existing_out_is_exit_2_and_changes_nothing(bridge_debug_dir, debug_prefs, capsys):
    before = {f: os.path.getmtime(os.path.join(debug_prefs, f)) for f in os.listdir(debug_prefs)}
    args = ["prefs", "generate", "--data-dir", bridge_debug_dir, "--policy", "random", "--n", "16", "--k", "5",
            "--seed", "3", "--groups-per-shard", "40", "--batch-size", "16", "--kmeans-iters", "5",
            "--out", debug_prefs]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "another config" in err and "k: 4 there vs 5 now" in err
    assert {f: os.path.getmtime(os.path.join(debug_prefs, f)) for f in os.listdir(debug_prefs)} == before


def test_split_without_valid_episodes_is_exit_2(tmp_path, capsys):
    # tfds cannot write a split of zero episodes, so "empty" here is one whose only episode is skipped.
    bad = np.zeros((2, 7))
    bad[0, 0] = np.nan
    ep = make_episode(images={"image_0": np.zeros((2, 16, 16, 3), np.uint8)}, states=np.zeros((2, 7)), actions=bad,
                      instruction="x")
    data = write_rlds(str(tmp_path / "d"), {"train": [ep]}, bridge_features((16, 16)))
    assert cli.main(["prefs", "generate", "--data-dir", data, "--policy", "random", "--on-bad", "skip",
                     "--out", str(tmp_path / "o")]) == 2
    assert "no valid episodes" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_missing_policy_run_is_exit_2(bridge_debug_dir, tmp_path, capsys):
    assert cli.main(["prefs", "generate", "--data-dir", bridge_debug_dir, "--policy", str(tmp_path / "none"),
                     "--out", str(tmp_path / "o")]) == 2
    assert "rmjax: error:" in capsys.readouterr().err


def test_generation_with_a_trained_base_policy(bridge_debug_dir, tmp_path, capsys):
    """A tiny base policy trains on the debug set, then samples the candidates of every group."""
    run = str(tmp_path / "policy")
    assert cli.main(["policy", "train", "--data-dir", bridge_debug_dir, "--out", run, "--config", "tiny",
                     "--steps", "30", "--checkpoint-every", "15", "--batch-size", "16", "--lr", "1e-3"]) == 0
    trained = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert trained["final_loss"] < trained["initial_loss"]
    # Generation starts while the run's newest checkpoint is step 15...
    later = os.path.join(run, "checkpoints", "30")
    os.rename(later, later + ".aside")
    # (Processes that start together pin one step: the first to claim it decides, though step 30
    # is saved before the second asks; a new folder pins the newest.)
    from data_pipeline.generate import pin_policy_step

    together = str(tmp_path / "together")
    assert pin_policy_step(PrefsConfig(data_dir=bridge_debug_dir, policy=run), together).policy_step == 15
    os.rename(later + ".aside", later)
    assert pin_policy_step(PrefsConfig(data_dir=bridge_debug_dir, policy=run), together).policy_step == 15
    assert pin_policy_step(PrefsConfig(data_dir=bridge_debug_dir, policy=run), str(tmp_path / "new")).policy_step == 30
    os.rename(later, later + ".aside")
    out = str(tmp_path / "prefs")
    argv = ["prefs", "generate", "--data-dir", bridge_debug_dir, "--policy", run, "--n", "24", "--k", "6",
            "--temperature", "0.7", "--batch-size", "32", "--out", out, "--no-progress"]
    assert cli.main(argv) == 0
    capsys.readouterr()
    first = _digests(out)
    assert json.load(open(os.path.join(out, "config.json")))["policy_step"] == 15
    # ...and is interrupted; training writes step 30 before the resume, which still samples step 15.
    os.rename(later + ".aside", later)
    mpath = shards.manifest_path(out, 0, 1)
    shards.save_manifest(mpath, dict(shards.load_manifest(mpath), shards=[], complete=False))
    for path in glob.glob(os.path.join(out, "groups-*")):
        os.unlink(path)
    assert cli.main(argv) == 0
    capsys.readouterr()
    assert _digests(out) == first
    summary = summarize_prefs(out)
    groups = [shards.decode_group(r) for p in shards.shard_paths(out) for r in shards.read_records(p)]
    assert summary["complete"] and summary["groups"] == len(groups) == 250
    ties = sum(preferences.comparison_counts(g["nrmse"], g["valid"])[1] for g in groups)
    pairs = sum(int(g["valid"].sum()) * (int(g["valid"].sum()) - 1) // 2 for g in groups)
    assert summary["comparisons"] == pairs - ties
    for g in groups:  # no exact duplicate kept twice, whatever the policy repeats
        kept = g["actions"][g["valid"]]
        assert len({tuple(a) for a in kept}) == len(kept)
    # Bad input into a new folder names what to fix and leaves no pin or config behind (a pin left
    # by a refused --policy-step would have held the corrected rerun to the wrong step).
    for extra, message in ((["--stats-split", "nope"], "no split 'nope'"), (["--image-key", "image_9"], "image_9"),
                           (["--policy-step", "99"], "pass --policy-step one of those"),
                           (["--process-id", "5", "--num-processes", "2"], "5 (--process-id) is outside 0..1")):
        bad = tmp_path / "bad"
        assert cli.main(["prefs", "generate", "--data-dir", bridge_debug_dir, "--policy", run, "--no-progress",
                         "--out", str(bad), *extra]) == 2
        assert message in capsys.readouterr().err
        assert not (bad / "policy_pin.json").exists() and not (bad / "config.json").exists()
    # One that fails after the latest step was pinned: the policy's newest checkpoint is damaged.
    damaged = tmp_path / "damaged_policy"
    shutil.copytree(run, damaged)
    for meta in glob.glob(str(damaged / "checkpoints" / "30" / "meta" / "*")):
        with open(meta, "w") as f:
            f.write("garbage")
    assert cli.main(["prefs", "generate", "--data-dir", bridge_debug_dir, "--policy", str(damaged), "--no-progress",
                     "--out", str(bad)]) == 2
    assert "the checkpoint is damaged" in capsys.readouterr().err and not (bad / "policy_pin.json").exists()


def test_loader_under_jax_distributed_shards_by_process(debug_prefs, tmp_path):
    """Two real jax.distributed processes: grain's ShardByJaxProcess gives each a disjoint half."""
    from processes import run_distributed

    script = os.path.join(os.path.dirname(__file__), "distributed_loader.py")
    run_distributed(script, [[str(i), "{port}", debug_prefs, str(tmp_path / f"{i}.json")] for i in range(2)])
    parts = [json.load(open(tmp_path / f"{i}.json")) for i in range(2)]
    assert [p["process"] for p in parts] == [0, 1] and all(p["count"] == 2 for p in parts)
    a, b = ({tuple(x) for x in p["seen"]} for p in parts)
    assert not a & b and len(a) + len(b) == 250
    assert a | b == {(e, s) for e in range(25) for s in range(10)}


def test_held_out_loader_tokenizes_with_the_training_statistics(debug_prefs, tmp_path):
    """A held-out folder has its own stats.json; its loader must use the training set's instead."""
    from rmjax.actions import ActionStats, encode

    other = tmp_path / "other"
    shutil.copytree(debug_prefs, other)
    q01, q99 = np.full(7, -1.0), np.full(7, 1.0)
    shifted = ActionStats(mean=np.zeros(7), std=np.ones(7), min=q01, max=q99, q01=q01, q99=q99)
    (other / shards.STATS_FILE).write_text(json.dumps(shifted.to_dict()))
    base = dict(groups_per_batch=2, image_size=(8, 8), shuffle=False, process_index=0, process_count=1)
    own = next(iter(make_loader(LoaderConfig(str(other), **base))))
    np.testing.assert_array_equal(own["action_tokens"], encode(own["actions"], V, shifted))
    from data_pipeline.loader import load_stats

    trained = next(iter(make_loader(LoaderConfig(str(other), stats_dir=debug_prefs, **base))))
    np.testing.assert_array_equal(trained["action_tokens"], encode(trained["actions"], V, load_stats(debug_prefs)))


def _small_dataset(path, scale=1.0, seed=0, splits=("train",)):
    rng = np.random.default_rng(seed)
    out = {}
    for j, split in enumerate(splits):
        out[split] = [make_episode(images={"image_0": rng.integers(0, 255, (4, 8, 8, 3), dtype=np.uint8)},
                                   states=rng.normal(size=(4, 7)),
                                   actions=np.c_[rng.normal(0, 0.01 * scale * (1 + j), size=(4, 6)), np.ones(4)],
                                   instruction="task") for _ in range(6)]
    return write_rlds(path, out, bridge_features((8, 8)), overwrite=True)


def test_resume_after_the_dataset_changed_is_refused(tmp_path):
    # Same files, same sizes, other actions: once resumed silently, with stale statistics, old
    # shards next to new ones.
    data = _small_dataset(str(tmp_path / "d"))
    out = str(tmp_path / "prefs")
    cfg = _prefs_cfg(data, groups_per_shard=8)
    generate(cfg, out, 0, _random)
    mpath = shards.manifest_path(out, 0, 1)
    manifest = shards.load_manifest(mpath)
    manifest["shards"], manifest["complete"] = manifest["shards"][:1], False
    shards.save_manifest(mpath, manifest)
    _small_dataset(str(tmp_path / "d"), scale=2.0)
    with pytest.raises(ConfigError, match="changed since"):
        generate(cfg, out, 0, _random)
    # A new folder over the changed data computes fresh statistics (no stale cache under the same name).
    from data_pipeline.stats import compute_action_stats, load_or_compute_stats
    reader = cfg.reader(0)
    assert load_or_compute_stats(reader, out).to_dict() == compute_action_stats(reader).to_dict()


def test_held_out_split_is_labelled_with_the_training_statistics(tmp_path):
    data = _small_dataset(str(tmp_path / "d"), splits=("train", "val"))  # val's actions spread twice as wide
    out = str(tmp_path / "prefs_val")
    generate(_prefs_cfg(data, split="val", groups_per_shard=8), out, 0, _random)
    from data_pipeline.stats import compute_action_stats
    train = compute_action_stats(_prefs_cfg(data).reader(0)).to_dict()
    val = compute_action_stats(_prefs_cfg(data, split="val").reader(0)).to_dict()
    assert train != val
    assert json.load(open(os.path.join(out, shards.STATS_FILE))) == json.loads(json.dumps(train))


def test_unknown_split_is_exit_2(tmp_path, capsys):
    data = _small_dataset(str(tmp_path / "d"))
    assert cli.main(["prefs", "generate", "--data-dir", data, "--policy", "random", "--split", "nope",
                     "--out", str(tmp_path / "o")]) == 2
    assert "no split 'nope'" in capsys.readouterr().err
    assert cli.main(["prefs", "generate", "--data-dir", data, "--policy", "random", "--stats-split", "nope",
                     "--out", str(tmp_path / "o")]) == 2
    assert "no split 'nope'" in capsys.readouterr().err
    from data_pipeline.rlds import ReaderConfig
    from data_pipeline.stats import load_or_compute_stats
    with pytest.raises(ConfigError, match="no split 'nope'"):  # the path `policy train` and sweeps take
        load_or_compute_stats(ReaderConfig(data, split="nope"), str(tmp_path / "c"))


def test_corrupt_config_is_exit_2(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "config.json").write_text("{")
    data = _small_dataset(str(tmp_path / "d"))
    assert cli.main(["prefs", "generate", "--data-dir", data, "--policy", "random", "--out", str(out)]) == 2
    assert "cannot be read as JSON" in capsys.readouterr().err
    assert cli.main(["prefs", "inspect", str(out)]) == 2
    (tmp_path / "f").write_text("")
    assert cli.main(["prefs", "generate", "--data-dir", data, "--policy", "random", "--out", str(tmp_path / "f")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_held_out_loader_scores_every_group_once_with_equal_batch_counts(tmp_path):
    # 24 groups; a held-out loader once dropped the last partial batch (and grain's sharding dropped
    # records), so a held-out set smaller than a batch was never scored.
    out = str(tmp_path / "prefs")
    generate(_prefs_cfg(_small_dataset(str(tmp_path / "d")), groups_per_shard=8), out, 0, _random)
    for processes, groups, batches in [(1, 32, 1), (4, 5, 2), (5, 4, 2)]:
        seen, counts = [], []
        for p in range(processes):
            cfg = LoaderConfig(out, groups_per_batch=groups, image_size=(8, 8), shuffle=False, num_epochs=1,
                               drop_remainder=False, pad_last=True, process_index=p, process_count=processes)
            got = list(make_loader(cfg))
            counts.append(len(got))
            for b in got:
                assert len(b["valid"]) == groups
                seen += [(int(e), int(s)) for e, s, v in zip(b["episode"], b["step"], b["valid"]) if v.any()]
        assert counts == [batches] * processes
        assert sorted(seen) == sorted({(e, s) for e in range(6) for s in range(4)})
    with pytest.raises(ConfigError, match="pad_last"):
        LoaderConfig(out, pad_last=True, drop_remainder=True)
    # More processes than groups: some would read nothing (0 of 24 * 1 // 30), held-out or training alike.
    for pad_last in (True, False):
        cfg = LoaderConfig(out, groups_per_batch=1, image_size=(8, 8), num_epochs=1 if pad_last else None,
                           drop_remainder=not pad_last, pad_last=pad_last, process_index=0, process_count=30)
        with pytest.raises(ConfigError, match="24 groups, fewer than the 30 processes: process 0 would read none"):
            make_loader(cfg)


def test_skipped_episodes_are_counted_in_the_manifest(tmp_path, capsys):
    rng = np.random.default_rng(1)
    eps = [make_episode(images={"image_0": rng.integers(0, 255, (3, 8, 8, 3), dtype=np.uint8)},
                        states=np.zeros((3, 7)), actions=np.c_[rng.normal(0, 0.01, (3, 6)), np.ones(3)],
                        instruction="task") for _ in range(4)]
    eps[2]["steps"][1]["action"][0] = np.nan
    data = write_rlds(str(tmp_path / "d"), {"train": eps}, bridge_features((8, 8)))
    out = str(tmp_path / "o")
    assert cli.main(["prefs", "generate", "--data-dir", data, "--policy", "random", "--n", "8", "--k", "4",
                     "--on-bad", "skip", "--out", out, "--no-progress"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["groups"] == 9 and printed["skipped_episodes"] == 1
    assert list(printed["skipped_reasons"]) == ["action: non-finite value"]
    assert summarize_prefs(out)["skipped_episodes"] == 1


def test_resume_on_another_device_count_is_refused(tmp_path):
    out = str(tmp_path / "prefs")
    cfg = _prefs_cfg(_small_dataset(str(tmp_path / "d")), groups_per_shard=8)
    generate(cfg, out, 0, _random)
    mpath = shards.manifest_path(out, 0, 1)
    manifest = shards.load_manifest(mpath)
    used = manifest["devices"]
    manifest.update(shards=manifest["shards"][:1], complete=False, devices=used + 1)  # as if begun elsewhere
    shards.save_manifest(mpath, manifest)
    with pytest.raises(ConfigError, match=f"generated on {used + 1} local devices"):
        generate(cfg, out, 0, _random)


class _NanOnce:
    """RandomSampler's draws, with one sample of the batch's third row NaN (a policy server's bad
    reply)."""

    def __init__(self, stats):
        self.inner = RandomSampler(stats)

    def sample(self, rng, observations, instructions, n, temperature=1.0):
        return self.inner.sample(rng, observations, instructions, n).at[2, n - 1, 3].set(jnp.nan)


def test_a_non_finite_sample_is_refused_naming_its_step_and_nothing_is_written(tmp_path):
    out = str(tmp_path / "prefs")
    cfg = _prefs_cfg(_small_dataset(str(tmp_path / "d")), groups_per_shard=8, batch_size=8)
    with pytest.raises(DataError, match=r"episode=\d+ step=\d+: the random sampler returned a non-finite "
                                        r"action .* making groups-p00000-of-00001-s00000"):
        generate(cfg, out, 0, _NanOnce)
    assert shards.shard_paths(out) == []


def test_training_overlap_finds_the_folder_its_copies_and_what_a_subset_was_drawn_from(debug_prefs, tmp_path):
    copy, subset, other = (str(tmp_path / n) for n in ("copy", "subset", "other"))
    shutil.copytree(debug_prefs, copy)
    os.makedirs(subset)
    with open(os.path.join(subset, "config.json"), "w") as f:
        json.dump({"subset_of": debug_prefs}, f)
    generate(_prefs_cfg(_small_dataset(str(tmp_path / "d")), groups_per_shard=8), other, 0, _random)
    assert shards.training_overlap(debug_prefs, debug_prefs) == "is the training folder itself"
    assert shards.training_overlap(copy, debug_prefs).startswith("shares 7 shard(s)")
    assert shards.training_overlap(subset, debug_prefs).startswith("holds the groups the training folder")
    assert shards.training_overlap(other, debug_prefs) is None and shards.training_overlap(debug_prefs, other) is None


def test_rlds_writer_refuses_a_folder_that_holds_a_dataset_before_any_work(tmp_path):
    """A second dataset into the same folder, or into a dataset's own folder (a reader would then
    find two), is refused by `check_target`, which `sim demos` calls before simulating."""
    from data_pipeline.rlds_writer import check_target

    version = _small_dataset(str(tmp_path / "d"))
    with pytest.raises(ConfigError, match="already exists"):
        check_target(str(tmp_path / "d"))
    with pytest.raises(ConfigError, match="already holds a dataset"):
        check_target(os.path.dirname(version))  # d/bridge_dataset: its 1.0.0 holds dataset_info.json
    check_target(str(tmp_path / "new" / "deeper"))  # a new folder is fine
    # ...and so are outputs that could never be written, which write_rlds would meet only at the end.
    (tmp_path / "plain").write_text("not a folder")
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        check_target(str(tmp_path / "plain"))
    with pytest.raises(ConfigError, match=r"cannot be made: .*plain' is a file"):
        check_target(str(tmp_path / "plain" / "below"))
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(ConfigError, match="is not writable"):
            check_target(str(locked / "out"))
