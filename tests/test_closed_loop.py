"""Closed-loop evaluation pieces that need no simulation: intervals, up-front config checks, and what
the commands write (the closed loop stubbed)."""

import dataclasses
import json
import types

import numpy as np
import pytest

from experiments import cli
from experiments.closed_loop import EvalConfig, check_verifier_fits, wilson
from rmjax.actions import BRIDGE_V2_STATS
from rmjax.errors import ConfigError


def test_wilson_interval_by_hand():
    lo, hi = wilson(8, 10)  # p = 0.8, n = 10: the textbook Wilson interval (0.490, 0.943)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == 1.0


@pytest.mark.parametrize("kw, message", [({"tasks": ("fly_to_moon",)}, "unknown tasks"),
                                         ({"selectors": ("oracle",)}, "unknown selectors"),
                                         ({"lookahead": 0}, "lookahead"),
                                         ({"selectors": ("robomonkey",)}, "need --verifier"),
                                         ({"num_candidates": 0}, "k-candidates"),
                                         ({"tasks": ()}, "at least one task"),
                                         ({"selectors": ()}, "one selector"),
                                         ({"horizon": -5}, "horizon >= 1"),
                                         ({"horizon": 0}, "horizon >= 1"),
                                         ({"attention": "flash"}, "--attention must be one of")])
def test_bad_eval_config_fails_before_any_compile(kw, message):
    base = dict(tasks=("put_carrot_on_plate",), policy="P", selectors=("greedy",))
    base.update(kw)
    with pytest.raises(ConfigError, match=message):
        EvalConfig(**base)


def _verifier_run(tmp_path, stats, image_size, name="verifier"):
    run = tmp_path / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"model": {"vit": {"image_size": image_size}},
                                                 "action_stats": stats.to_dict()}))
    return str(run)


def test_a_verifier_with_another_action_vocabulary_is_refused(tmp_path):
    policy = types.SimpleNamespace(stats=BRIDGE_V2_STATS, image_size=(64, 64))
    check_verifier_fits(_verifier_run(tmp_path, BRIDGE_V2_STATS, 32), policy)  # same vocabulary, smaller input: fine
    other = dataclasses.replace(BRIDGE_V2_STATS, q99=np.asarray(BRIDGE_V2_STATS.q99) * 2)
    with pytest.raises(ConfigError, match="different action vocabularies: q99"):
        check_verifier_fits(_verifier_run(tmp_path, other, 32, "other"), policy)


def test_a_verifier_larger_than_the_policy_frames_is_refused(tmp_path):
    policy = types.SimpleNamespace(stats=BRIDGE_V2_STATS, image_size=(64, 64))
    with pytest.raises(ConfigError, match="takes 336x336 images but the policy's frames are 64x64"):
        check_verifier_fits(_verifier_run(tmp_path, BRIDGE_V2_STATS, 336), policy)


def test_an_attention_this_machine_cannot_run_is_refused_before_the_out_folder(tmp_path, monkeypatch):
    """`--attention cudnn` on a CPU: refused in `start`, naming the verifier run, before the output
    folder is made or anything compiles (the policy's loading is stubbed: only the order is tested)."""
    from experiments import closed_loop

    monkeypatch.setattr("rmjax.policy_io.load_policy",
                        lambda run: types.SimpleNamespace(stats=BRIDGE_V2_STATS, image_size=(64, 64)))
    run = _verifier_run(tmp_path, BRIDGE_V2_STATS, 28)  # the default ViT's patches are 14 px
    cfg = EvalConfig(tasks=("put_carrot_on_plate",), policy="P", verifier=run, selectors=("robomonkey",),
                     attention="cudnn")
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=f"verifier '{run}': attention 'cudnn' .* needs an NVIDIA GPU"):
        closed_loop.start(cfg.policy, cfg.verifier, str(out), cfg)
    assert not out.exists()


def test_cli_bad_sweep_k_is_exit_2(capsys):
    assert cli.main(["sweep", "sim", "--task", "put_carrot_on_plate", "--policy", "P", "--k", "4,2", "--out", "O"]) == 2
    assert "--k must be increasing" in capsys.readouterr().err


def test_failure_rate_power_law_recovers_a_and_b_and_skips_zeros():
    from experiments.sim_scaling import fit_failure

    ks = np.array([1, 2, 4, 8, 16])
    failure = 0.9 * ks.astype(float) ** -0.35
    fit = fit_failure(ks, np.concatenate([failure[:4], [0.0]]))  # all 16 succeeded: log 0 is left out
    assert fit["points"] == 4 and fit["a"] == pytest.approx(0.9) and fit["b"] == pytest.approx(-0.35)
    assert fit["r2"] == pytest.approx(1.0)
    assert fit_failure(ks, np.array([0.5, 0, 0, 0, 0])) is None


def test_sim_sweep_config_is_checked_before_any_compile():
    from experiments.sim_scaling import SimSweepConfig

    with pytest.raises(ConfigError, match="--selector must be one of"):
        SimSweepConfig(task="put_carrot_on_plate", policy="P", selector="greedy")
    with pytest.raises(ConfigError, match="need --verifier"):
        SimSweepConfig(task="put_carrot_on_plate", policy="P", selector="robomonkey")
    with pytest.raises(ConfigError, match="unknown tasks"):
        SimSweepConfig(task="juggle", policy="P")


def test_verdict_against_greedy_needs_separated_intervals():
    from experiments.closed_loop import pooled, verdict, verdict_lines

    m = lambda k, n: {"successes": k, "episodes": n}  # noqa: E731
    metrics = {"a": {"greedy": m(0, 16), "x": m(3, 16), "y": m(0, 16)},
               "b": {"greedy": m(1, 16), "x": m(15, 16), "y": m(0, 16)}}
    pool = pooled(metrics)
    assert pool["x"]["successes"] == 18 and pool["x"]["episodes"] == 32 and pool["greedy"]["success_rate"] == 1 / 32
    assert verdict(pool["x"], pool["greedy"]) == "beats" and verdict(pool["y"], pool["greedy"]) == "behind"
    assert verdict(pooled({"a": {"greedy": m(0, 8), "x": m(1, 8)}})["x"], {"success_rate": 0, "wilson_95": (0, 0.32)}) \
        == "ahead, not significant"
    assert any("x: 18/32" in line and "**beats**" in line for line in verdict_lines(metrics))


def test_oracle_gripper_mode_is_checked():
    with pytest.raises(ConfigError, match="--oracle-grippers must be vote or both"):
        EvalConfig(tasks=("put_carrot_on_plate",), policy="P", selectors=("sim-oracle",), oracle_grippers="maybe")


def test_eval_and_sim_sweep_write_results_then_config_with_provenance(tmp_path, monkeypatch):
    """What `rmjax eval sim` and `rmjax sweep sim` write, with the closed loop itself stubbed (an MJX
    compile is minutes here): metrics or the sweep's JSON, the plot, a report ending with how it was
    produced, and config.json last. A failing run leaves an old folder's config as it was."""
    from experiments import closed_loop, sim_scaling

    def fake_task(task, cfg, policy, make_score):
        k = {"greedy": 1, "sample": 3, "sim-oracle": 3}
        return {name: {"episodes": cfg.envs, "successes": k[name] + cfg.num_candidates // 8,
                       "success_rate": (k[name] + cfg.num_candidates // 8) / cfg.envs,
                       "wilson_95": wilson(k[name], cfg.envs), "steps": 5} for name in cfg.selectors}

    import rmjax.policy_io

    # `start` runs as it is (it once wrote config.json first); only the policy it loads is a stand-in.
    monkeypatch.setattr(rmjax.policy_io, "load_policy", lambda run: types.SimpleNamespace(stats=BRIDGE_V2_STATS))
    monkeypatch.setattr(closed_loop, "run_task", fake_task)
    monkeypatch.setattr(sim_scaling, "run_task", fake_task)
    out = tmp_path / "eval"
    cfg = EvalConfig(tasks=("put_carrot_on_plate",), policy="P", selectors=("greedy", "sample"), envs=8)
    metrics = closed_loop.evaluate(cfg, str(out))
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(metrics))
    md = (out / "report.md").read_text()
    assert "| put_carrot_on_plate | sample | 5/8 |" in md and "## How this report was produced" in md
    assert json.loads((out / "config.json").read_text())["envs"] == 8 and (out / "success.png").stat().st_size > 0

    def broken(*a):
        raise ConfigError("stop")

    monkeypatch.setattr(closed_loop, "run_task", broken)
    with pytest.raises(ConfigError):
        closed_loop.evaluate(dataclasses.replace(cfg, envs=16), str(out))
    assert json.loads((out / "config.json").read_text())["envs"] == 8

    sweep_out = tmp_path / "sweep"
    payload = sim_scaling.sweep(sim_scaling.SimSweepConfig(task="put_carrot_on_plate", policy="P",
                                                           selector="sim-oracle", ks=(8, 16), envs=8), str(sweep_out))
    assert payload["successes"] == [4, 5]
    assert json.loads((sweep_out / "sim_scaling.json").read_text())["k"] == [8, 16]
    assert "## How this report was produced" in (sweep_out / "report.md").read_text()
    assert json.loads((sweep_out / "config.json").read_text())["ks"] == [8, 16]


def test_run_task_steps_every_selector_from_the_same_starts_and_counts_the_last_states(monkeypatch):
    """The closed loop itself, against a direct rollout: every selector starts from the task's seeded
    states, the policy sees the rendered frame, the EEF state and the encoded instruction, runs the
    horizon, and the success rule is read once on the last states. The policy is a deterministic
    stand-in (so "greedy" and "sample" must act alike), and the success rule is wrapped to record the
    states it is given and to mark every other env a success, so the count is not trivially zero.
    The stand-in holds weights through a bound function, as the real policy and verifier do: they
    must enter the compiled step as its argument, not as a constant of its program."""
    import jax
    import jax.numpy as jnp

    import re

    from flax import nnx

    from experiments.closed_loop import run_task
    from rmjax.instructions import encode_instructions
    from rmjax.models.bound import bind
    from sim_mjx import env as sim_env
    from sim_mjx.env import make_env
    from sim_mjx.tasks import TASK_NAMES

    # The MJX tests' task and batch: this module runs in their worker (tests/conftest.py), so the
    # reference rollout's reset and step are the programs they compiled already.
    task, envs, seed, horizon = "put_carrot_on_plate", 4, 5, 3
    env = make_env(task)

    def act(image, state):  # [B, H, W, 3] uint8, [B, 7] -> [B, 7]: depends on both inputs
        bright = image.astype(jnp.float32).mean(axis=(1, 2, 3)) / 255.0
        a = jnp.zeros((state.shape[0], 7)).at[:, 0].set(0.03 * bright).at[:, 1].set(-0.3 * state[:, 1])
        return a.at[:, 2].set(-0.01).at[:, 6].set(1.0)

    seen_instructions = []

    class Weights(nnx.Module):  # a shape no scene array has, to be found in the program text
        def __init__(self):
            self.w = nnx.Param(jax.random.normal(jax.random.key(3), (72, 5)))

        def __call__(self, x):
            return x @ self.w[...]

    class StandIn:
        image_size, instruction_len, stats = (env.config.image_size,) * 2, 24, BRIDGE_V2_STATS

        def __init__(self):
            self.weights = bind(*nnx.split(Weights()))
            self.bounds = [self.weights]

        def sample(self, rng, obs, instructions, n, temperature):
            seen_instructions.append(instructions)
            nudge = 1e-9 * self.weights(jnp.ones((1, 72))).sum()  # its weights in the step; far below atol
            return jnp.repeat((act(obs["image"], obs["state"]) + nudge)[:, None], n, axis=1)

    # The selectors' compiled programs (the physics step is the env's own), as lowered at their first call.
    texts, real_jit = [], sim_env.physics_jit

    def recording_jit(fn, **kw):
        jitted = real_jit(fn, **kw)

        def call(*args):
            if not getattr(call, "seen", False):
                call.seen = True
                texts.append(jitted.lower(*args).as_text())
            return jitted(*args)

        return call


    recorded = []

    def success(state):
        recorded.append(state)
        return jnp.arange(state.target_pos.shape[0]) % 2 == 0

    monkeypatch.setitem(env.__dict__, "jit", env.jit._replace(success=success))
    monkeypatch.setattr(sim_env, "physics_jit", recording_jit)  # after the env's own jits are made
    cfg = EvalConfig(tasks=(task,), policy="P", selectors=("greedy", "sample"), envs=envs, seed=seed,
                     horizon=horizon)
    out = run_task(task, cfg, StandIn(), None)

    start = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), TASK_NAMES.index(task)), 0)
    state = env.jit.reset(start, envs)
    for _ in range(horizon):
        state = env.jit.step(state, act(env.jit.render(state), env.jit.observation(state)))
    assert len(recorded) == 2
    for got in recorded:
        np.testing.assert_allclose(np.asarray(got.data.qpos), np.asarray(state.data.qpos), atol=1e-4)
        np.testing.assert_allclose(np.asarray(got.target_pos), np.asarray(state.target_pos), atol=1e-5)
    want_instr = encode_instructions([env.instruction] * envs, 24)
    np.testing.assert_array_equal(np.asarray(seen_instructions[0]), want_instr)
    for name in ("greedy", "sample"):
        assert out[name] == {"episodes": envs, "successes": 2, "success_rate": 2 / envs,
                             "wilson_95": wilson(2, envs), "steps": horizon}
    # The policy's weights reach each step's program as an argument, never as a constant in it.
    assert len(texts) == 2 and all("72x5xf32" in t for t in texts)
    assert not any(re.search(r"constant dense<[^>]*> : tensor<72x5xf32>", t) for t in texts)
