"""Scaling-law sweep: best-of-k, the power-law fit, bootstrap intervals, and the command's outputs."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cli
from experiments.scaling_law import best_of_k, bootstrap, fit_power_law, log_grid


def test_log_grid():
    assert log_grid(1).tolist() == [1]
    assert log_grid(8).tolist() == [1, 2, 4, 8]
    assert log_grid(10000).tolist()[-3:] == [4096, 8192, 10000]


def test_best_of_k_is_the_prefix_minimum():
    e = np.random.default_rng(0).uniform(size=(5, 64))
    ks = log_grid(64)
    got = best_of_k(e, ks)
    direct = np.array([[e[t, :k].min() for k in ks] for t in range(5)])
    np.testing.assert_array_equal(got, direct)
    assert np.all(np.diff(got, axis=1) <= 0)


def test_fit_recovers_an_exact_power_law():
    ks = log_grid(1024)
    fit = fit_power_law(ks, 0.5 * ks ** -0.3)
    assert fit["a"] == pytest.approx(0.5, rel=1e-9) and fit["b"] == pytest.approx(-0.3, rel=1e-9)
    assert fit["r2"] == pytest.approx(1.0)


def test_bootstrap_interval_covers_the_true_exponent():
    rng = np.random.default_rng(1)
    ks = log_grid(256)
    # Per-point noise, so the resampled mean curves differ in slope and the interval has real width.
    curves = 0.4 * ks[None, :] ** -0.2 * np.exp(rng.normal(0, 0.1, size=(200, len(ks))))
    out = bootstrap(curves, ks, reps=300, seed=0)
    lo, hi = out["b_ci"]
    assert lo <= -0.2 <= hi and 1e-3 < hi - lo < 0.05
    mean = curves.mean(axis=0)
    assert lo <= fit_power_law(ks, mean)["b"] <= hi
    assert len(out["nrmse_ci"]) == len(ks)
    assert all(a <= m <= b for (a, b), m in zip(out["nrmse_ci"], mean))


def test_bootstrap_of_scale_noise_alone_keeps_the_exponent():
    # Scale noise per tuple leaves every resampled mean an exact power law with b = -0.2, so the
    # interval collapses onto it (to rounding: compare with a tolerance, not with <=).
    rng = np.random.default_rng(1)
    ks = log_grid(256)
    curves = 0.4 * ks[None, :] ** -0.2 * np.exp(rng.normal(0, 0.1, size=(200, 1)))
    lo, hi = bootstrap(curves, ks, reps=50, seed=0)["b_ci"]
    assert lo == pytest.approx(-0.2, abs=1e-9) and hi == pytest.approx(-0.2, abs=1e-9)


def test_sweep_command_writes_json_plot_and_report(bridge_debug_dir, tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["sweep", "scaling", "--data-dir", bridge_debug_dir, "--samplers", "random", "--tuples", "30",
            "--max-samples", "256", "--chunk", "128", "--bootstrap", "100", "--out", str(out), "--no-progress"]
    assert cli.main(args) == 0
    data = json.loads((out / "scaling.json").read_text())
    r = data["samplers"]["random"]
    assert data["tuples"] == 30 and r["k"] == log_grid(256).tolist()
    assert all(x >= y for x, y in zip(r["nrmse"], r["nrmse"][1:]))  # monotone
    assert r["fit"]["b"] < 0 and r["fit"]["b_ci"][0] <= r["fit"]["b"] <= r["fit"]["b_ci"][1]
    md = (out / "report.md").read_text()
    assert (out / "scaling.png").stat().st_size > 10_000 and "b (95% CI)" in md
    assert "## How this report was produced" in md and '"max_samples": 256' in md
    assert json.loads(capsys.readouterr().out)["curves"]["random"]["b"] == pytest.approx(r["fit"]["b"])
    assert json.loads((out / "config.json").read_text())["samplers"] == ["random"]
    # A rerun into the same folder that fails leaves the config beside the results it describes.
    (tmp_path / "no_checkpoints").mkdir()
    assert cli.main([a if a != "random" else "policy" for a in args] + ["--policy", str(tmp_path / "no_checkpoints")]) == 2
    assert json.loads((out / "config.json").read_text())["samplers"] == ["random"]


def test_policy_samplers_need_a_policy(bridge_debug_dir, tmp_path, capsys):
    assert cli.main(["sweep", "scaling", "--data-dir", bridge_debug_dir, "--samplers", "random,policy",
                     "--out", str(tmp_path / "o")]) == 2
    assert "need --policy" in capsys.readouterr().err


@pytest.mark.parametrize("flag,value", [("--max-samples", "1"), ("--bootstrap", "0"), ("--temperature", "-1"),
                                        ("--samplers", ",")])
def test_settings_the_fit_cannot_use_are_exit_2_before_sampling(bridge_debug_dir, tmp_path, capsys, flag, value):
    # These once crashed in the fit, after the whole sweep had run, with nothing written.
    assert cli.main(["sweep", "scaling", "--data-dir", bridge_debug_dir, "--samplers", "random", flag, value,
                     "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "need " in capsys.readouterr().err and not (tmp_path / "o").exists()


class _OneActionPerCall:
    """A base policy whose samples within a call are one random action repeated: a Gaussian fitted
    on them has zero spread, so each of its draws is that call's action."""

    def sample(self, rng, observations, instructions, n, temperature=1.0):
        one = jax.random.uniform(rng, (observations["state"].shape[0], 1, 7), minval=-0.02, maxval=0.02)
        return jnp.repeat(one.at[..., 6].set(1.0), n, axis=1)


def test_gaussian_samples_drawn_in_chunks_come_from_one_fit():
    """10 samples in chunks of 3 (4 calls): one fit on the base policy's seeds, so 10 equal errors
    per state. Refitting per chunk (a new seed key per call) gave 4 different values, and best-of-k
    beyond one chunk a minimum over several Gaussians."""
    from experiments.scaling_law import error_fn, sample_errors
    from rmjax.actions import BRIDGE_V2_STATS
    from rmjax.samplers import GaussianSampler

    sampler = GaussianSampler(_OneActionPerCall(), num_base=4)
    draw = error_fn(sampler, BRIDGE_V2_STATS, 3, 1.0)
    obs, instr, a_star = {"state": jnp.zeros((2, 7))}, jnp.zeros((2, 8), jnp.int32), jnp.zeros((2, 7))
    errors = sample_errors(draw, 3, 10, jax.random.key(0), obs, instr, a_star)
    assert errors.shape == (2, 10)
    np.testing.assert_allclose(errors, errors[:, :1].repeat(10, axis=1), rtol=1e-6)
    assert errors[0, 0] != errors[1, 0]  # the two states' fits differ: the check is not vacuous
