"""The training loop's guarantees: exact resume after kill -9, SIGTERM, NaN, corrupt checkpoints,
config mismatch, and sharded == unsharded on 8 simulated devices."""

import dataclasses
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import nnx
from jax.sharding import PartitionSpec as P

import toy_reward
from damage import truncate_files
from data_pipeline.generate import PrefsConfig, generate
from data_pipeline.loader import LoaderConfig, make_loader
from rmjax.errors import ConfigError
from rmjax.samplers import RandomSampler
from rmjax.sharding import make_mesh
from rmjax.train import MeshConfig, OptimConfig, Run, TrainConfig, build_state, fit, make_train_step, resolved

DRIVER = os.path.join(os.path.dirname(__file__), "toy_train_run.py")


@pytest.fixture(scope="module")
def prefs(bridge_debug_dir, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("toyprefs"))
    generate(PrefsConfig(data_dir=bridge_debug_dir, policy="random", n=16, k=4, seed=3, groups_per_shard=64,
                         batch_size=16, kmeans_iters=5), out, 0, RandomSampler)
    return out


def run(prefs, run_dir, steps, *extra, check=True):
    proc = subprocess.run([sys.executable, DRIVER, prefs, run_dir, str(steps), *extra], capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def final_params(run_dir, step):
    return ocp.StandardCheckpointer().restore(os.path.join(run_dir, "checkpoints", str(step), "state"))


def assert_trees_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and la
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def steps_saved(run_dir):
    folder = os.path.join(run_dir, "checkpoints")
    return sorted(int(d) for d in os.listdir(folder) if d.isdigit()) if os.path.isdir(folder) else []


@pytest.fixture(scope="module")
def reference(prefs, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ref") / "run")
    run(prefs, out, 12)
    return out


def test_kill_9_resume_reaches_the_same_parameters(prefs, reference, tmp_path):
    out = str(tmp_path / "run")
    proc = subprocess.Popen([sys.executable, DRIVER, prefs, out, "12", "--sleep", "0.15"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not [s for s in steps_saved(out) if s >= 4]:
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 4 <= max(steps_saved(out)) < 12
    run(prefs, out, 12)
    assert_trees_equal(final_params(out, 12), final_params(reference, 12))
    lines = open(os.path.join(out, "metrics.jsonl")).read().splitlines()
    assert lines and '"step": 12' in lines[-1]


def test_sigterm_saves_and_exits_zero_then_resumes(prefs, tmp_path):
    out = str(tmp_path / "run")
    proc = subprocess.Popen([sys.executable, DRIVER, prefs, out, "40", "--sleep", "0.15"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not steps_saved(out):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    printed, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and "SIGTERM" in err
    stopped = max(steps_saved(out))
    assert 2 <= stopped < 40
    # The summary's metrics are of the last logged step; it says which step was saved beside them.
    assert json.loads(printed.strip().splitlines()[-1])["saved_step"] == stopped
    run(prefs, out, 40)
    assert max(steps_saved(out)) == 40


def logged_steps(run_dir):
    return [json.loads(line)["step"] for line in open(os.path.join(run_dir, "metrics.jsonl"))]


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(prefs, tmp_path):
    out = str(tmp_path / "run")
    proc = run(prefs, out, 12, "--nan-at", "6", "--set", "checkpoint_every=4", check=False)
    assert proc.returncode == 2
    assert "non-finite loss" in proc.stderr and "at step 6" in proc.stderr and "last good checkpoint: 4" in proc.stderr
    assert steps_saved(out) == [4]
    assert jax.tree.leaves(final_params(out, 4))
    assert logged_steps(out) == [1, 2, 3, 4, 5]
    # Resuming from 4 logs step 5 again: the log keeps one line per step, and a torn last line
    # (a crash in mid-append) is dropped rather than breaking the run.
    with open(os.path.join(out, "metrics.jsonl"), "a") as f:
        f.write('{"step": 6, "lo')
    run(prefs, out, 12, "--set", "checkpoint_every=4")
    assert logged_steps(out) == list(range(1, 13))


def test_infinite_gradient_with_a_finite_loss_stops_before_the_update_is_saved(prefs, tmp_path):
    """The loss is of the parameters before the update: an inf gradient there leaves it finite but
    writes NaN into the parameters. Checking the loss alone saved those at step 6 (checkpoint_every
    3) and stopped at step 7, naming the NaN checkpoint as the last good one."""
    out = str(tmp_path / "run")
    proc = run(prefs, out, 12, "--inf-grad-at", "6", "--set", "checkpoint_every=3", check=False)
    assert proc.returncode == 2
    assert "at step 6" in proc.stderr and "last good checkpoint: 3" in proc.stderr, proc.stderr
    assert steps_saved(out) == [3]
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(final_params(out, 3)))


def test_eval_runs_on_its_own_schedule(prefs, tmp_path):
    """eval_every need not be a multiple of log_every: held-out metrics at 3, 6, 9 with logs at 2, 4, ..."""
    cfg = TrainConfig(steps=9, groups_per_batch=8, log_every=2, eval_every=3, eval_batches=1, checkpoint_every=9,
                      async_checkpoints=False, optim=OptimConfig(lr=1e-3))
    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          num_epochs=None, process_index=0, process_count=1)
    held_out = dataclasses.replace(loader, num_epochs=1, shuffle=False)
    out = str(tmp_path / "run")
    fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
        lambda: iter(make_loader(held_out)), progress=False)
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert [r["step"] for r in rows] == [2, 3, 4, 6, 8, 9]
    assert [r["step"] for r in rows if "eval_pairwise_accuracy" in r] == [3, 6, 9]


def test_a_step_is_read_after_the_next_is_dispatched_unless_its_state_is_saved(prefs, tmp_path, monkeypatch):
    """The device runs step n + 1 while the host reads step n's metrics, except where the state
    after step n is saved (checkpoint_every 4, and the last step): that step is read and saved
    before the next dispatch would donate its state. Dispatches d, metric reads r, saves s."""
    import rmjax.train as train_mod

    events, dispatched = [], {}
    make = train_mod.make_train_step

    def recording_make(*a, **kw):
        step_fn, batch_sh = make(*a, **kw)

        def step(state, batch):
            state, metrics = step_fn(state, batch)
            dispatched[id(metrics)] = len(dispatched) + 1
            events.append(f"d{len(dispatched)}")
            return state, metrics

        return step, batch_sh

    device_get, save = jax.device_get, train_mod.Run.save
    monkeypatch.setattr(train_mod, "make_train_step", recording_make)
    monkeypatch.setattr(jax, "device_get", lambda x: (events.append(f"r{dispatched[id(x)]}") if id(x) in dispatched
                                                      else None) or device_get(x))
    monkeypatch.setattr(train_mod.Run, "save", lambda self, step, *a: events.append(f"s{step}") or save(self, step, *a))
    cfg = TrainConfig(steps=9, groups_per_batch=8, log_every=2, checkpoint_every=4, async_checkpoints=False)
    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          num_epochs=None, process_index=0, process_count=1)
    out = str(tmp_path / "run")
    fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)), progress=False)
    assert " ".join(events) == "d1 d2 r1 d3 r2 d4 r3 r4 s4 d5 d6 r5 d7 r6 d8 r7 r8 s8 d9 r9 s9"
    assert logged_steps(out) == [2, 4, 6, 8, 9]


def test_batches_running_out_before_the_last_step_is_a_clear_error_that_keeps_what_was_trained(prefs, tmp_path):
    """A loader of one pass (num_epochs=1) with fewer batches than the run's steps: `fit` saves the
    steps it trained, logs that last step (off the log schedule) and says where the batches ended
    and what to change (not a bare StopIteration); rerunning resumes at that checkpoint and says
    the same at once."""
    from rmjax.train import BatchesRanOut

    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          num_epochs=1, process_index=0, process_count=1)
    count = sum(1 for _ in make_loader(loader))
    cfg = TrainConfig(steps=count + 3, groups_per_batch=8, checkpoint_every=100, log_every=100,
                      async_checkpoints=False)
    out = str(tmp_path / "run")
    for _ in range(2):
        with pytest.raises(BatchesRanOut, match=f"ran out after step {count} of {count + 3} \\(saved.*num_epochs=None"):
            fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
                progress=False)
        assert steps_saved(out) == [count]
        assert [json.loads(line)["step"] for line in open(os.path.join(out, "metrics.jsonl"))] == [count]


def test_a_damaged_record_stops_with_its_shard_named_and_the_steps_before_it_saved(prefs, tmp_path):
    """A shard edited in place (its size unchanged, so the loader's up-front check passes) fails at
    its damaged record: a DataError naming the shard, the steps trained before it saved, and once the
    shard is repaired the same run resumes there and finishes."""
    from damage import flip_middle_bytes
    from data_pipeline import shards
    from rmjax.errors import DataError

    damaged = str(tmp_path / "prefs")
    shutil.copytree(prefs, damaged)
    last = shards.loadable_shard_paths(damaged)[-1]
    flip_middle_bytes(last)
    loader = LoaderConfig(damaged, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          num_epochs=None, shuffle=False, process_index=0, process_count=1)
    steps = sum(1 for _ in make_loader(dataclasses.replace(LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8),
                                                                       vocab_size=toy_reward.V), num_epochs=1)))
    cfg = TrainConfig(steps=steps, groups_per_batch=8, checkpoint_every=100, log_every=100, async_checkpoints=False)
    out = str(tmp_path / "run")
    with pytest.raises(DataError, match=f"{os.path.basename(last)}, record .* cannot be read .* step .* is saved"):
        fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
            progress=False)
    saved = steps_saved(out)
    assert len(saved) == 1 and 0 < saved[0] < steps
    shutil.copy(os.path.join(prefs, os.path.basename(last)), last)  # repaired
    assert fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
               progress=False)["step"] == steps


def test_held_out_data_that_cannot_be_read_stops_with_the_steps_trained_saved(prefs, tmp_path):
    """A damaged held-out shard fails the evaluation: a DataError naming the step and the shard, with
    the step trained logged and saved (it was lost before: the evaluation ran ahead of the save),
    and once the shard is repaired the run resumes there and finishes."""
    from damage import flip_middle_bytes
    from data_pipeline import shards
    from rmjax.errors import DataError

    damaged = str(tmp_path / "held_out")
    shutil.copytree(prefs, damaged)
    for path in shards.loadable_shard_paths(damaged):
        flip_middle_bytes(path)
    cfg = TrainConfig(steps=4, groups_per_batch=8, log_every=100, eval_every=3, eval_batches=100,
                      checkpoint_every=100, async_checkpoints=False)
    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          process_index=0, process_count=1)
    held_out = dataclasses.replace(loader, prefs_dir=damaged, num_epochs=1, shuffle=False)
    out = str(tmp_path / "run")
    def go():
        return fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
                   lambda: iter(make_loader(held_out)), progress=False)
    with pytest.raises(DataError, match="held-out evaluation at step 3: .*cannot be read.*step 3 is saved") as e:
        go()
    assert "\n" not in str(e.value)
    assert steps_saved(out) == [3]
    assert [json.loads(line)["step"] for line in open(os.path.join(out, "metrics.jsonl"))] == [3]
    shutil.rmtree(damaged)
    shutil.copytree(prefs, damaged)  # repaired
    assert go()["step"] == 4 and steps_saved(out) == [3, 4]
    # At the last step nothing is left to resume: the message says so (and where to evaluate).
    flip_middle_bytes(shards.loadable_shard_paths(damaged)[0])
    cfg = dataclasses.replace(cfg, eval_every=4)
    out = str(tmp_path / "run-last")
    with pytest.raises(DataError, match="at step 4: .*training is finished and step 4 is saved.*report verifier"):
        go()
    assert steps_saved(out) == [4]


def test_corrupt_run_config_is_exit_2(prefs, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text('{"train": {"steps": 2')
    proc = run(prefs, str(out), 2, check=False)
    assert proc.returncode == 2 and "config.json cannot be read as JSON" in proc.stderr
    assert (out / "config.json").read_text() == '{"train": {"steps": 2'  # left for a person to look at
    (tmp_path / "f").write_text("x")
    proc = run(prefs, str(tmp_path / "f"), 2, check=False)
    assert proc.returncode == 2 and "is a file, not a folder" in proc.stderr and (tmp_path / "f").read_text() == "x"


def test_a_config_json_of_another_kind_is_refused_naming_it(tmp_path):
    """A --run, --out or preference folder whose config.json is another command's (a policy run's
    given as a verifier run, a verifier run's as a policy run's or a preference folder) or not an
    object at all: a ConfigError naming the file and its foreign keys, the file left as it was (it
    was a TypeError, an AttributeError, a KeyError or a page-long diff of two configs)."""
    from data_pipeline.generate import PrefsConfig, check_config, summarize_prefs
    from rmjax.policy_train import check_run_dir

    cfg = TrainConfig(steps=1)
    verifier_run = resolved(cfg, model={}, loader={})
    policy_run = {"data": {}, "policy": {}, "train": {}}
    cases = [("[1, 2]", "not a JSON object but a list"),
             (json.dumps(policy_run), r"another command's config, not this one's \(it has data"),
             (json.dumps(verifier_run), r"another command's config, not this one's \(it has loader, model")]
    for i, (text, message) in enumerate(cases):
        out = tmp_path / str(i)
        out.mkdir()
        (out / "config.json").write_text(text)
        if i != 1:
            with pytest.raises(ConfigError, match=message):
                Run(str(out), verifier_run if i == 0 else resolved(cfg, other={}), cfg)
        if i != 2:
            with pytest.raises(ConfigError, match=message):
                check_run_dir(str(out), policy_run if i == 0 else verifier_run)
        for call in (lambda: check_config(PrefsConfig(data_dir="D", policy="random"), str(out)), lambda: summarize_prefs(str(out))):
            with pytest.raises(ConfigError, match=message):
                call()
        assert (out / "config.json").read_text() == text


def test_corrupt_checkpoint_is_reported_and_the_previous_used(prefs, reference, tmp_path):
    out = str(tmp_path / "run")
    shutil.copytree(reference, out)
    truncate_files(os.path.join(out, "checkpoints", "12", "state"))
    # Asking for the same 12 steps: 12 cannot be read, so training resumes from 10 and redoes 11-12.
    proc = run(prefs, out, 12)
    assert "checkpoint 12" in proc.stderr and "cannot be restored" in proc.stderr
    assert_trees_equal(final_params(out, 12), final_params(reference, 12))


def test_no_restorable_checkpoint_is_an_error_that_moves_nothing(prefs, reference, tmp_path):
    """Every checkpoint failing is not damage to step past (another model config, too little memory,
    a storage fault fail them all): moving them aside and training from step 0 threw the run away."""
    out = str(tmp_path / "run")
    shutil.copytree(reference, out)
    saved = steps_saved(out)
    assert len(saved) >= 2
    for step in saved:
        truncate_files(os.path.join(out, "checkpoints", str(step), "state"))
    proc = run(prefs, out, 12, check=False)
    assert proc.returncode == 2 and f"none of the {len(saved)} checkpoints" in proc.stderr, proc.stderr[-2000:]
    assert "nothing was moved" in proc.stderr
    assert steps_saved(out) == saved and not os.path.exists(os.path.join(out, "unreadable_checkpoints"))
    assert logged_steps(out) == logged_steps(reference)  # the log not cut back to a fresh start


def test_a_run_from_before_a_config_field_existed_resumes(tmp_path):
    """A verifier run started before `model.action_vocab` existed (its default None) resumes; a
    field the run did set otherwise is still a different config."""
    from rmjax.models.verifier import verifier_preset

    cfg = TrainConfig(async_checkpoints=False)
    now = resolved(cfg, model=verifier_preset("tiny"))
    assert now["model"]["action_vocab"] is None
    old = json.loads(json.dumps(now))
    del old["model"]["action_vocab"]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(old))
    Run(str(run_dir), now, cfg).close()
    assert json.loads((run_dir / "config.json").read_text())["model"]["action_vocab"] is None  # rewritten
    other = resolved(cfg, model=dataclasses.replace(verifier_preset("tiny"), action_vocab=600))
    with pytest.raises(ConfigError, match="model.action_vocab: None there vs 600 now"):
        Run(str(run_dir), other, cfg)


def test_a_rotated_checkpoint_keeps_its_loader_position_until_its_folder_is_gone(tmp_path):
    """orbax drops a rotated step from `all_steps()` when the next asynchronous save starts, but
    deletes its folder only once that save is committed; until then it is the newest complete
    checkpoint, which a crash would resume from. Its loader position must outlive the folder."""
    run_dir = str(tmp_path / "run")
    cfg = TrainConfig(keep_checkpoints=1, async_checkpoints=True)
    one_device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    state = {"w": jax.device_put(np.zeros((1 << 20,), np.float32), one_device)}  # 4 MB: not committed at once
    run_ = Run(run_dir, {"train": {"steps": 4}}, cfg)
    loaders = os.path.join(run_dir, "loader_states")
    try:
        run_.save(2, state, b"after 2", {"step": 2})
        run_.manager.wait_until_finished()
        run_.save(4, state, b"after 4", {"step": 4})
        on_disk = steps_saved(run_dir)
        kept = sorted(int(n.split("-")[0]) for n in os.listdir(loaders))
        assert set(on_disk) <= set(kept), (on_disk, kept)
    finally:
        run_.close()
    assert steps_saved(run_dir) == [4] and os.listdir(loaders) == ["4-process0.json"]  # pruned at close


def test_two_processes_skip_an_unreadable_checkpoint_together(tmp_path):
    """Both processes of a jax.distributed run resume from the checkpoint before an unreadable one,
    which is moved aside once, each with its own loader position."""
    from processes import run_distributed

    script = os.path.join(os.path.dirname(__file__), "distributed_restore.py")
    run_dir = str(tmp_path / "run")
    # Before the fix the second mover crashed and its peer waited forever in the restore: a short limit.
    run_distributed(script, [[str(i), "{port}", run_dir, str(tmp_path / f"{i}.json")] for i in range(2)], timeout=120)
    seen = [json.load(open(tmp_path / f"{i}.json")) for i in range(2)]
    for i, got in enumerate(seen):
        assert got["step"] == 1 and got["meta"] == {"step": 1, "process_count": 2}
        assert got["loader"] == f"process {i} after step 1"
        # Step 1's values (arange(8) + 1), this process's half of them: the data axis splits 8 by 4.
        np.testing.assert_array_equal(got["local"], np.arange(8.0)[4 * i:4 * i + 4] + 1)
        assert len(got["aside"]) == 1 and got["aside"][0].startswith("2-") and "2" not in got["left"]
    # One process cannot take over two processes' loader positions.
    run = Run(run_dir, {"train": {"steps": 2}}, TrainConfig(async_checkpoints=False))
    one_device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    with pytest.raises(ConfigError, match="saved by 2 processes and this run has 1"):
        run.restore_latest({"w": jax.ShapeDtypeStruct((8,), np.float32, sharding=one_device)})
    run.close()


def test_two_processes_resume_each_at_its_own_loader_position(prefs, tmp_path):
    """A two-process run resumed from an earlier checkpoint redoes the same steps on the same data:
    each process's loader reads its own slice, so each must get back its own position. The same
    run trained a second time in the same processes (another folder) ends where the first did."""
    from processes import run_distributed

    script = os.path.join(os.path.dirname(__file__), "distributed_fit.py")
    run_dir = str(tmp_path / "run")
    for phase in ("first", "resume"):
        run_distributed(script, [[str(i), "{port}", prefs, run_dir, phase, str(tmp_path / f"{phase}{i}.json")]
                                 for i in range(2)], timeout=180)
    first, resumed = (json.load(open(tmp_path / f"{phase}0.json")) for phase in ("first", "resume"))
    assert first["step"] == resumed["step"] == first["again"]["step"] == 4
    for key in ("loss", "pairwise_accuracy", "pairs", "grad_norm"):
        np.testing.assert_allclose(resumed[key], first[key], rtol=1e-6, err_msg=key)
        np.testing.assert_allclose(first["again"][key], first[key], rtol=1e-6, err_msg=f"second fit: {key}")
    assert sorted(os.listdir(os.path.join(run_dir + "-again", "checkpoints"))) == ["2", "4"]
    assert len(os.listdir(os.path.join(run_dir, "unreadable_checkpoints"))) == 1


def test_sigterm_to_one_of_two_processes_stops_both_at_one_step(prefs, tmp_path):
    """A SIGTERM that reaches process 0 alone: both processes save the same step and exit 0 (one
    that left alone would leave its peer waiting in the next collective), and the same command then
    resumes the run to its end."""
    import re

    from processes import run_distributed, start_distributed, wait_all

    script = os.path.join(os.path.dirname(__file__), "distributed_fit.py")
    run_dir = str(tmp_path / "run")
    args = [[str(i), "{port}", prefs, run_dir, "long", str(tmp_path / f"long{i}.json")] for i in range(2)]
    procs = start_distributed(script, args)
    deadline = time.time() + 120
    while time.time() < deadline and all(p.poll() is None for p in procs) and not steps_saved(run_dir):
        time.sleep(0.05)
    procs[0].send_signal(signal.SIGTERM)
    errs = wait_all(procs, timeout=120)
    stopped = [re.findall(r"SIGTERM: saved checkpoint (\d+)", err) for err in errs]
    assert stopped[0] == stopped[1] and len(stopped[0]) == 1, stopped
    assert 2 <= int(stopped[0][0]) < 40 and max(steps_saved(run_dir)) == int(stopped[0][0])
    run_distributed(script, args, timeout=180)
    assert max(steps_saved(run_dir)) == 40 and json.load(open(tmp_path / "long0.json"))["step"] == 40


def test_other_config_in_existing_run_is_exit_2(prefs, reference):
    proc = run(prefs, reference, 12, "--set", "alpha=0.5", check=False)
    assert proc.returncode == 2 and "another config" in proc.stderr and "alpha: 0.1 there vs 0.5 now" in proc.stderr


def _one_step(prefs, devices, mesh_cfg, make_task=toy_reward.task, vocab=toy_reward.V, image_size=(8, 8)):
    """(parameters before, state after, metrics) of one training step at full lr. Adam's eps is 1 here:
    its first update is otherwise lr * sign(g), and a gradient within rounding of 0 flips sign
    between the two programs; with eps 1 the update is lr * g / (|g| + 1), as smooth as g."""
    cfg = TrainConfig(steps=10, groups_per_batch=8, mesh=mesh_cfg,
                      optim=OptimConfig(lr=0.1, warmup_frac=0.0, eps=1.0))
    mesh = make_mesh(*mesh_cfg.sizes(len(devices)), devices=devices)
    task = make_task()
    graphdef, state, shardings = build_state(task, cfg, mesh)
    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=image_size, vocab_size=vocab, seed=1,
                          shuffle=False, process_index=0, process_count=1)
    batch = task.prepare(next(iter(make_loader(loader))))
    step, batch_sh = make_train_step(task, cfg, graphdef, shardings, mesh, batch)
    before = jax.device_get(nnx.to_pure_dict(state[0]))  # the step donates `state`
    new_state, metrics = step(state, {k: jax.device_put(v, batch_sh[k]) for k, v in batch.items()})
    return before, new_state, jax.device_get(metrics)


def _assert_steps_agree(one, many, atol):
    (before, one_state, one_m), (_, many_state, many_m) = one, many
    for key in ("loss", "grad_norm", "pairwise_accuracy"):
        np.testing.assert_allclose(many_m[key], one_m[key], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(nnx.to_pure_dict(many_state)), jax.tree.leaves(nnx.to_pure_dict(one_state))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=atol)
    moved = [np.abs(np.asarray(a) - b).max() for a, b in
             zip(jax.tree.leaves(nnx.to_pure_dict(one_state[0])), jax.tree.leaves(before))]
    assert max(moved) > 100 * atol  # the update moved the parameters well past the tolerance


def test_learning_rate_schedule_by_hand_and_as_logged(prefs, tmp_path):
    """Warm-up from 0 over round(frac * steps) updates, then constant; none at all when that rounds
    to 0 (a `max(1, ...)` made the first update lr 0 even so). The log gives the lr its step used."""
    from rmjax.train import lr_schedule

    warm = lr_schedule(TrainConfig(steps=10, optim=OptimConfig(lr=1e-3, warmup_frac=0.2)))
    np.testing.assert_allclose([float(warm(n)) for n in range(4)], [0.0, 5e-4, 1e-3, 1e-3])
    flat = lr_schedule(TrainConfig(steps=10, optim=OptimConfig(lr=1e-3, warmup_frac=0.04)))
    assert float(flat(0)) == pytest.approx(1e-3)
    out = str(tmp_path / "run")
    run(prefs, out, 4, "--set", "optim.warmup_frac=0.5", "--set", "checkpoint_every=4")
    rows = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    np.testing.assert_allclose([r["lr"] for r in rows], [0.0, 5e-3, 1e-2, 1e-2])  # toy_train_run's lr 1e-2


def test_held_out_accuracy_counts_every_real_pair_once_and_no_padding(prefs):
    """`evaluate` over a one-pass, padded loader (250 groups: 31 batches of 8 and one of 2 real groups
    + 6 filler) equals a plain count over the real groups' pairs with the same rewards."""
    from rmjax.train import evaluate, make_eval_step

    cfg = TrainConfig(steps=1, groups_per_batch=8)
    mesh = make_mesh(1, 1, 1, devices=jax.devices()[:1])
    task = toy_reward.task()
    graphdef, state, shardings = build_state(task, cfg, mesh)
    held_out = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, shuffle=False,
                            num_epochs=1, drop_remainder=False, pad_last=True, process_index=0, process_count=1)
    batches = list(make_loader(held_out))
    assert len(batches) == 32 and int(batches[-1]["valid"].any(1).sum()) == 2
    _, batch_sh = make_train_step(task, cfg, graphdef, shardings, mesh, task.prepare(batches[0]))
    got = evaluate(make_eval_step(task, cfg, graphdef, shardings, batch_sh), state, iter(batches), task.prepare,
                   batch_sh, 0)
    model, _ = nnx.merge(graphdef, state)
    pairs = correct = 0
    for b in batches:
        r = np.asarray(task.forward(model, task.prepare(b)))
        for rg, e, v in zip(r, b["nrmse"], b["valid"]):
            for i, j in itertools.combinations(np.flatnonzero(v), 2):
                if e[i] != e[j]:
                    pairs += 1
                    correct += bool(rg[i] != rg[j] and (rg[i] > rg[j]) == (e[i] < e[j]))
    assert got["eval_pairs"] == pairs and 240 * 6 <= pairs <= 250 * 6
    np.testing.assert_allclose(got["eval_pairwise_accuracy"], correct / pairs, rtol=1e-6)


def test_a_finished_run_rerun_trains_nothing_and_reads_no_batch(prefs, tmp_path):
    """A finished run's rerun resumes at its last step: nothing to train, so no batch is asked for
    (a one-pass loader of exactly `steps` batches has none left) and its last logged line comes back."""
    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          num_epochs=1, process_index=0, process_count=1)
    count = sum(1 for _ in make_loader(loader))
    cfg = TrainConfig(steps=count, groups_per_batch=8, checkpoint_every=100, log_every=5, async_checkpoints=False)
    out = str(tmp_path / "run")
    first = fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
                progress=False)
    again = fit(toy_reward.task(), cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
                progress=False)
    assert again == first and again["step"] == count and steps_saved(out) == [count]


def test_fresh_state_is_the_seeded_init_placed_and_a_resume_builds_none(prefs, tmp_path, monkeypatch):
    """`build_state` builds the model op by op (one jit of a whole llava-7b initialization had not
    compiled after 250 s on an H100): the weights equal that jit's, each placed as
    `abstract_train_state` places it on 8 devices, with a fresh optimizer (zero moments, count 0);
    given weights, it keeps them. A resumed run (here a finished one, rerun) restores into
    shape-only targets and builds nothing."""
    import rmjax.train as train_lib

    cfg = TrainConfig(steps=2, groups_per_batch=8, mesh=MeshConfig(2, 2, 2), checkpoint_every=2,
                      async_checkpoints=False)
    mesh, task = make_mesh(2, 2, 2), toy_reward.task()
    graphdef, state, shardings = build_state(task, cfg, mesh)
    with nnx.use_eager_sharding(False):
        want = jax.jit(lambda: nnx.state(task.build_model(nnx.Rngs(cfg.seed))))()
    pairs = list(zip(jax.tree.leaves(nnx.to_pure_dict(state[0])), jax.tree.leaves(nnx.to_pure_dict(want))))
    assert pairs and all(np.allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7) for a, b in pairs)
    assert [x.sharding for x in jax.tree.leaves(state)] == jax.tree.leaves(shardings)
    opt = jax.tree.leaves(nnx.to_pure_dict(state[1]))
    assert opt and all(not np.any(np.asarray(x)) for x in opt)  # Adam's moments and its count
    given = jax.tree.map(lambda x: x + 1, state[0])
    expect = [np.asarray(x) for x in jax.tree.leaves(nnx.to_pure_dict(given))]
    _, kept, _ = build_state(task, cfg, mesh, given)
    assert all(np.array_equal(np.asarray(a), b) for a, b in zip(jax.tree.leaves(nnx.to_pure_dict(kept[0])), expect))

    loader = LoaderConfig(prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          process_index=0, process_count=1)
    out = str(tmp_path / "run")
    fit(task, cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)), progress=False)
    monkeypatch.setattr(train_lib, "build_state", lambda *a, **kw: pytest.fail("a resumed run built weights"))
    assert fit(task, cfg, out, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
               progress=False)["step"] == 2


def test_sharded_verifier_step_equals_one_device(prefs):
    """The tiny VLM verifier: a (2, 2, 2)-sharded step equals the one-device step."""
    from experiments.verifier_cli import verifier_task
    from rmjax.models.verifier import verifier_preset

    model_cfg = verifier_preset("tiny")
    kw = dict(make_task=lambda: verifier_task(model_cfg, 0), vocab=model_cfg.vocab_size,
              image_size=(model_cfg.vit.image_size,) * 2)
    one = _one_step(prefs, jax.devices()[:1], MeshConfig(1, 1, 1), **kw)
    many = _one_step(prefs, jax.devices(), MeshConfig(2, 2, 2), **kw)
    _assert_steps_agree(one, many, atol=1e-6)


def test_sharded_step_equals_one_device(prefs):
    assert len(jax.devices()) == 8, "tests/conftest.py sets 8 simulated CPU devices"
    one = _one_step(prefs, jax.devices()[:1], MeshConfig(data=1, fsdp=1, tensor=1))
    many = _one_step(prefs, jax.devices(), MeshConfig(data=2, fsdp=2, tensor=2))
    _assert_steps_agree(one, many, atol=1e-7)
    many_state = many[1]
    # Each parameter sits where its logical axes say (rules: vocab->tensor, embed->fsdp, mlp->tensor).
    model_state = many_state[0]
    expect = {("embed", "embedding"): P("tensor", "fsdp"), ("image", "kernel"): P(None, "fsdp"),
              ("up", "kernel"): P("fsdp", "tensor"), ("down", "kernel"): P("tensor", "fsdp"),
              ("head", "kernel"): P("fsdp", None)}
    for (module, name), spec in expect.items():
        assert model_state[module][name].value.sharding.spec == spec, (module, name)


def test_two_processes_match_one(prefs, tmp_path):
    """Two CPU processes under jax.distributed (4 devices each) == one process with 8 devices."""
    import json

    from processes import run_distributed

    script = os.path.join(os.path.dirname(__file__), "distributed_step.py")
    run_distributed(script, [[str(i), "2", "{port}", prefs, str(tmp_path / "two.json")] for i in range(2)])
    run_distributed(script, [["0", "1", "{port}", prefs, str(tmp_path / "one.json")]])
    two, single = json.load(open(tmp_path / "two.json")), json.load(open(tmp_path / "one.json"))
    for key in ("loss", "grad_norm", "pairwise_accuracy", "pairs"):
        np.testing.assert_allclose(two[key], single[key], rtol=1e-5)


def test_checkpoints_of_replicated_and_sharded_arrays_read_back_exactly(tmp_path):
    """On 8 devices: arrays too small to split among their replicas (written whole), a replicated one
    big enough to split (8 slices of 1 MiB), and a sharded one; each must read back bit for bit."""
    from jax.sharding import NamedSharding

    from rmjax.checkpoint import MIN_REPLICA_SLICE_BYTES, checkpoint_manager

    mesh = make_mesh(data=8)
    rng = np.random.default_rng(0)
    big = MIN_REPLICA_SLICE_BYTES * 8 // 4  # float32 elements: exactly the smallest split size
    host = {"norm": rng.normal(size=(16,)), "bias": rng.normal(size=(3, 5)), "big": rng.normal(size=(big,)),
            "sharded": rng.normal(size=(8, 64))}
    specs = {"norm": P(), "bias": P(), "big": P(), "sharded": P("data")}
    state = {k: jax.device_put(v.astype(np.float32), NamedSharding(mesh, specs[k])) for k, v in host.items()}
    manager = checkpoint_manager(str(tmp_path / "ckpt"), ocp.CheckpointManagerOptions(enable_async_checkpointing=False))
    manager.save(1, args=ocp.args.Composite(state=ocp.args.StandardSave(state)), force=True)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
    back = manager.restore(1, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
    manager.close()
    for k, v in host.items():
        np.testing.assert_array_equal(np.asarray(back[k]), v.astype(np.float32), err_msg=k)
        assert back[k].sharding == state[k].sharding, k


def test_atomically_written_files_get_the_mode_open_would_give_them(tmp_path):
    """mkstemp's 0600 made every config.json, manifest and report unreadable to others on a shared
    machine, unlike metrics.jsonl and the shards beside them."""
    import stat

    from rmjax.fileio import FILE_MODE, atomic_write_json

    atomic_write_json(str(tmp_path / "config.json"), {"a": 1})
    with open(tmp_path / "plain.txt", "w") as f:
        f.write("x")
    mode = lambda name: stat.S_IMODE(os.stat(tmp_path / name).st_mode)  # noqa: E731
    assert mode("config.json") == mode("plain.txt") == FILE_MODE


def test_training_with_einsum_attention_on_a_gpu_gets_a_note_naming_cudnn():
    """`rmjax verifier train` notes, before training, that a bf16 run on an NVIDIA GPU could use
    cuDNN's flash attention (the same function, faster there); nothing on a CPU or another GPU,
    for a run already on cuDNN, or in fp32, which cuDNN's flash attention does not take."""
    import dataclasses

    from experiments.verifier_cli import attention_note
    from rmjax.models.verifier import verifier_preset

    bf16 = verifier_preset("tiny", dtype="bfloat16")
    note = attention_note(bf16, "NVIDIA H100 80GB HBM3")
    assert "--set model.attention=cudnn" in note and "H100" in note
    assert attention_note(bf16, "cpu") is None and attention_note(bf16, "AMD Instinct MI300X") is None
    assert attention_note(dataclasses.replace(bf16, attention="cudnn"), "NVIDIA H100 80GB HBM3") is None
    assert attention_note(verifier_preset("tiny", dtype="float32"), "NVIDIA H100 80GB HBM3") is None
