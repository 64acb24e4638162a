"""Behavior cloning of the base policy on the real Bridge debug set: batches, loss, checkpoints, resume."""

import argparse
import contextlib
import dataclasses
import io
import itertools
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from damage import truncate_files
from data_pipeline.bc_batches import action_bins, bc_batches
from data_pipeline.rlds import ReaderConfig
from experiments.policy_cli import register
from rmjax import actions
from rmjax.actions import BRIDGE_V2_STATS
from rmjax.checkpoint import Checkpointer
from rmjax.errors import ConfigError, DataError
from rmjax.models import policy as P
from rmjax.policy_io import load_policy
from rmjax import policy_train as T

# One training configuration for the CLI run and the resume test, so they share the compiled step.
STEPS, BATCH, EVERY = 60, 16, 30
TRAIN_CFG = T.TrainConfig(steps=STEPS, batch_size=BATCH, lr=1e-3, seed=0, checkpoint_every=EVERY, log_every=10)


def cli(*argv):
    parser = argparse.ArgumentParser(prog="rmjax")
    register(parser.add_subparsers(dest="group", required=True))
    args = parser.parse_args(list(argv))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = args.func(args)
    return rc, out.getvalue()


def reader(path, **kw):
    return ReaderConfig(data_dir=path, image_size=(64, 64), process_index=0, process_count=1, **kw)


@pytest.fixture(scope="module")
def cli_run(bridge_debug_dir, tmp_path_factory):
    run = str(tmp_path_factory.mktemp("policy") / "run")
    rc, out = cli("policy", "train", "--data-dir", bridge_debug_dir, "--out", run, "--config", "tiny",
                  "--steps", str(STEPS), "--batch-size", str(BATCH), "--lr", "1e-3", "--checkpoint-every",
                  str(EVERY), "--no-progress")
    assert rc == 0
    return run, json.loads(out.strip().splitlines()[-1])


def test_bc_batches_shapes_bins_and_seed(bridge_debug_dir):
    cfg = reader(bridge_debug_dir, seed=3)
    it = bc_batches(cfg, BRIDGE_V2_STATS, 16, shuffle_buffer=64)
    batches = [next(it) for _ in range(20)]  # 320 tuples: more than the 250 of one epoch
    b = batches[0]
    assert b["image"].shape == (16, 64, 64, 3) and b["image"].dtype == np.uint8
    assert b["state"].shape == (16, 7) and b["state"].dtype == np.float32
    assert b["instruction"].shape == (16, 64) and b["instruction"].dtype == np.int32
    assert b["action_bins"].shape == (16, 7) and b["action_bins"].dtype == np.int32
    assert all(1 <= x["action_bins"].min() and x["action_bins"].max() <= 256 for x in batches)
    again = next(bc_batches(cfg, BRIDGE_V2_STATS, 16, shuffle_buffer=64))
    for key in b:
        np.testing.assert_array_equal(again[key], b[key])
    other = next(bc_batches(reader(bridge_debug_dir, seed=4), BRIDGE_V2_STATS, 16, shuffle_buffer=64))
    assert not np.array_equal(other["action_bins"], b["action_bins"])
    # Bins are the shared tokenizer's: token id V - d for any vocabulary size V.
    norm = np.array([[-1.0, -0.5, 0.0, 0.5, 1.0, 0.999, 0.0]])
    np.testing.assert_array_equal(action_bins(norm), 32000 - actions.tokenize(norm, 32000))


def test_bc_batches_of_an_all_bad_split_is_a_data_error(tmp_path):
    from data_pipeline.rlds_writer import bridge_features, make_episode, write_rlds

    bad = np.zeros((2, 7), np.float32)
    bad[1, 0] = np.nan
    ep = make_episode(images={"image_0": np.zeros((2, 8, 8, 3), np.uint8)}, states=np.zeros((2, 7), np.float32),
                      actions=bad, instruction="pick up the cup")
    path = write_rlds(str(tmp_path), {"train": [ep]}, bridge_features((8, 8)))
    with pytest.raises(DataError, match="no valid tuples"):
        next(bc_batches(reader(path, on_bad="skip"), BRIDGE_V2_STATS, 4))


def test_cli_writes_the_run_directory(cli_run):
    run, summary = cli_run
    assert summary["steps"] == STEPS and summary["run_dir"] == os.path.abspath(run)
    assert summary["resumed_from"] == 0 and summary["params"] < 1_000_000
    with open(os.path.join(run, "config.json")) as f:
        config = json.load(f)
    assert config["policy"] == P.preset("tiny").to_dict()
    assert config["train"]["steps"] == STEPS and config["data"]["split"] == "train"
    rows = T.read_metrics(run)
    assert [r["step"] for r in rows] == list(range(10, STEPS + 1, 10))
    with open(os.path.join(run, "loss.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert sorted(Checkpointer(os.path.join(run, "checkpoints")).all_steps()) == [EVERY, STEPS]


def test_loss_falls_clearly(cli_run):
    run, summary = cli_run
    rows = T.read_metrics(run)
    first, last = rows[0]["loss"], np.mean([r["loss"] for r in rows[-2:]])
    assert first > 5.0  # about log(256) = 5.55 nats at initialization
    assert last < first - 1.0, (first, last)
    assert summary["final_loss"] == rows[-1]["loss"]


def test_loaded_policy_carries_the_trained_weights(cli_run, bridge_debug_dir):
    run, summary = cli_run
    policy = load_policy(run)
    assert policy.config == P.preset("tiny")
    batch = next(bc_batches(reader(bridge_debug_dir, seed=11), policy.stats, BATCH))
    loss = float(T.eval_loss(policy.graphdef, policy.state, {k: jnp.asarray(v) for k, v in batch.items()}))
    assert loss < summary["initial_loss"] - 1.0
    obs = {"image": batch["image"][:2], "state": batch["state"][:2]}
    a = policy.sample(jax.random.key(0), obs, batch["instruction"][:2], 4, 1.0)
    assert a.shape == (2, 4, 7) and a.dtype == jnp.float32


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path, bridge_debug_dir):
    model = P.build(P.preset("tiny"), seed=3)
    before = P.BasePolicySampler.from_model(model, BRIDGE_V2_STATS)
    with Checkpointer(str(tmp_path / "checkpoints")) as ckpt:
        ckpt.save(7, {"model": nnx.state(model)}, T.checkpoint_meta(model.cfg, BRIDGE_V2_STATS, {}))
    after = load_policy(str(tmp_path))
    assert after.config == model.cfg
    np.testing.assert_array_equal(after.stats.q01, BRIDGE_V2_STATS.q01)
    np.testing.assert_array_equal(after.stats.q99, BRIDGE_V2_STATS.q99)
    rng = np.random.default_rng(1)
    obs = {"image": rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8), "state": np.zeros((2, 7), np.float32)}
    instr = np.asarray(rng.integers(1, 100, (2, 64)), np.int32)
    for temperature in (0.0, 1.0):
        np.testing.assert_array_equal(after.sample(jax.random.key(5), obs, instr, 4, temperature),
                                      before.sample(jax.random.key(5), obs, instr, 4, temperature))


def random_batches(seed, stop_after=None):
    rng = np.random.default_rng(seed)
    k = 0
    while True:
        if stop_after is not None and k == stop_after:
            raise KeyboardInterrupt("simulated interruption")
        k += 1
        yield {"image": rng.integers(0, 256, (BATCH, 64, 64, 3), dtype=np.uint8),
               "state": rng.normal(size=(BATCH, 7)).astype(np.float32),
               "instruction": rng.integers(0, 100, (BATCH, 64)).astype(np.int32),
               "action_bins": rng.integers(1, 257, (BATCH, 7)).astype(np.int32)}


def test_a_non_finite_step_stops_before_it_is_logged_or_saved(tmp_path):
    """A NaN state at step 35 (say a plug-in data source's) poisons the update: the run stops at its
    next log line (step 40) with exit 2's error, keeping checkpoint 30 and nothing after it."""
    from rmjax.errors import NonFiniteLoss

    def poisoned():
        for k, batch in enumerate(random_batches(0)):
            yield dict(batch, state=batch["state"] * np.nan) if k == 34 else batch

    run = str(tmp_path / "run")
    with pytest.raises(NonFiniteLoss, match=r"steps 31..40; stopped without saving them, last good checkpoint: 30"):
        T.train(run, P.preset("tiny", use_state=True), TRAIN_CFG, poisoned(), BRIDGE_V2_STATS, progress=False)
    assert sorted(int(d) for d in os.listdir(os.path.join(run, "checkpoints")) if d.isdigit()) == [30]
    assert [r["step"] for r in T.read_metrics(run)] == [10, 20, 30]


def test_resume_continues_the_step_count(tmp_path):
    run = str(tmp_path / "run")
    policy = P.preset("tiny")
    with pytest.raises(KeyboardInterrupt):
        T.train(run, policy, TRAIN_CFG, random_batches(0, stop_after=EVERY + 10), BRIDGE_V2_STATS, progress=False)
    assert Checkpointer(os.path.join(run, "checkpoints")).latest_step() == EVERY
    assert T.read_metrics(run)[-1]["step"] == EVERY + 10  # logged past the checkpoint, then died
    starts = []

    def factory(start):
        starts.append(start)
        return random_batches(start)

    summary = T.train(run, policy, TRAIN_CFG, factory, BRIDGE_V2_STATS, progress=False)
    assert starts == [EVERY] and summary["resumed_from"] == EVERY and summary["steps"] == STEPS
    assert [r["step"] for r in T.read_metrics(run)] == list(range(10, STEPS + 1, 10))  # no duplicate lines
    ckpt = Checkpointer(os.path.join(run, "checkpoints"))
    assert sorted(ckpt.all_steps()) == [EVERY, STEPS]
    # The optimizer's own step counter continued too (it drives the learning-rate schedule).
    optimizer = nnx.eval_shape(lambda: nnx.Optimizer(P.build(policy), TRAIN_CFG.optimizer(), wrt=nnx.Param))
    restored = ckpt.restore({"optimizer": nnx.state(optimizer)})
    assert int(restored["optimizer"]["step"][...]) == STEPS
    # A finished run asked again does nothing and says so.
    again = T.train(run, policy, TRAIN_CFG, factory, BRIDGE_V2_STATS, progress=False)
    assert again["resumed_from"] == STEPS and again["final_loss"] == summary["final_loss"]


def test_a_resumed_run_logs_what_an_uninterrupted_one_does(tmp_path):
    """The first line after a resume averages the same steps as an uninterrupted run's, though
    checkpoints (steps 27, 54, 60) fall between log lines (every 10)."""
    cfg = dataclasses.replace(TRAIN_CFG, checkpoint_every=27)
    run = str(tmp_path / "run")

    def batches(start):  # the same batch for a step whatever the start
        return (next(random_batches(step)) for step in itertools.count(start))

    def logged():
        return [{k: v for k, v in row.items() if k != "time_s"} for row in T.read_metrics(run)]

    T.train(run, P.preset("tiny"), cfg, batches, BRIDGE_V2_STATS, progress=False)
    uninterrupted = logged()
    # As if killed before the last checkpoint: the rerun resumes from 54, with steps 51-54 not logged yet.
    shutil.rmtree(os.path.join(run, "checkpoints", str(STEPS)))
    assert T.train(run, P.preset("tiny"), cfg, batches, BRIDGE_V2_STATS, progress=False)["resumed_from"] == 54
    assert [r["step"] for r in logged()] == [10, 20, 30, 40, 50, 60] and logged() == uninterrupted


def test_a_finite_iterator_is_a_clear_error(tmp_path):
    short = (b for _, b in zip(range(3), random_batches(0)))
    with pytest.raises(ConfigError, match="ended after 3 batches"):
        T.train(str(tmp_path / "run"), P.preset("tiny"), TRAIN_CFG, short, BRIDGE_V2_STATS, progress=False)


def test_another_config_in_an_existing_run_is_an_error(cli_run, bridge_debug_dir):
    run, _ = cli_run
    names = ["config.json", "metrics.jsonl", "loss.png"]
    before = {n: open(os.path.join(run, n), "rb").read() for n in names}
    with open(os.path.join(run, "config.json")) as f:
        data = json.load(f)["data"]
    with pytest.raises(ConfigError, match="policy.width: 64 in the run, 32 now"):
        T.train(run, P.preset("tiny", width=32), TRAIN_CFG, random_batches(0), BRIDGE_V2_STATS, data=data,
                progress=False)
    with pytest.raises(ConfigError, match="train.lr"):
        cli("policy", "train", "--data-dir", bridge_debug_dir, "--out", run, "--config", "tiny", "--steps",
            str(STEPS), "--batch-size", str(BATCH), "--checkpoint-every", str(EVERY), "--no-progress")
    assert {n: open(os.path.join(run, n), "rb").read() for n in names} == before
    assert sorted(Checkpointer(os.path.join(run, "checkpoints")).all_steps()) == [EVERY, STEPS]


def test_mismatched_checkpoint_names_the_parameter(cli_run, tmp_path):
    run, _ = cli_run
    ckpt = Checkpointer(os.path.join(run, "checkpoints"))
    wrong = nnx.state(P.abstract(P.preset("tiny", width=32)))
    with pytest.raises(ConfigError, match=r"parameter 'model/[\w/]+' has shape \(.*64.*\) in the checkpoint "
                                          r"but \(.*32.*\) in the model"):
        ckpt.restore({"model": wrong})
    # load_policy: a checkpoint whose saved config does not match its arrays.
    model = P.build(P.preset("tiny"), seed=0)
    with Checkpointer(str(tmp_path / "bad" / "checkpoints")) as bad:
        bad.save(1, {"model": nnx.state(model)},
                 T.checkpoint_meta(P.preset("tiny", decoder_depth=1), BRIDGE_V2_STATS, {}))
    with pytest.raises(ConfigError, match="parameter 'model/blocks/1/"):
        load_policy(str(tmp_path / "bad"))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(ConfigError, match="no policy checkpoint"):
        load_policy(str(tmp_path / "empty"))
    with pytest.raises(ConfigError, match="does not exist"):
        load_policy(str(tmp_path / "nowhere"))
    # Damaged checkpoints are reported as damaged, not as another config.
    for damage, message in [("model", "item 'model' cannot be read"), ("meta", "has no item 'meta'")]:
        copy = str(tmp_path / f"damaged_{damage}")
        shutil.copytree(run, copy)
        item = os.path.join(copy, "checkpoints", str(STEPS), damage)
        if damage == "meta":
            shutil.rmtree(item)
        truncate_files(item)
        with pytest.raises(ConfigError, match=message):
            load_policy(copy)


def test_cli_rejects_bad_flags(bridge_debug_dir, tmp_path):
    with pytest.raises(ConfigError, match="patch_size"):
        cli("policy", "train", "--data-dir", bridge_debug_dir, "--out", str(tmp_path / "r"), "--config", "tiny",
            "--image-size", "60")
    with pytest.raises(ConfigError, match="steps"):
        cli("policy", "train", "--data-dir", bridge_debug_dir, "--out", str(tmp_path / "r"), "--steps", "0")
    assert not os.path.exists(tmp_path / "r" / "config.json")
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="--out .* is a file, not a folder"):
        cli("policy", "train", "--data-dir", bridge_debug_dir, "--out", str(tmp_path / "f"), "--config", "tiny",
            "--steps", "2")
    assert (tmp_path / "f").read_text() == "x"
