"""The policy-free samplers and the Gaussian perturbation, against numpy."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax import actions
from rmjax.actions import BRIDGE_V2_STATS
from rmjax.errors import ConfigError
from rmjax.instructions import decode_instructions, encode_instructions
from rmjax.samplers import GaussianSampler, RandomSampler, fit_gaussian, gaussian_candidates, majority_gripper

OBS = {"state": jnp.zeros((3, 7)), "image": jnp.zeros((3, 8, 8, 3), jnp.uint8)}


def test_random_sampler_draws_bin_centres_uniformly():
    out = jax.jit(lambda k: RandomSampler().sample(k, OBS, None, 4096))(jax.random.key(0))
    assert out.shape == (3, 4096, 7)
    centres = actions.unnormalize(np.tile(actions.BIN_CENTERS[:, None], (1, 7)), BRIDGE_V2_STATS)  # [255, 7]
    norm = np.asarray(actions.normalize(np.asarray(out, np.float64), BRIDGE_V2_STATS))
    bins = np.rint((norm[..., :6] + 1) / 2 * 255 - 0.5).astype(int)  # centre i sits at (2i + 1) / 255 - 1
    np.testing.assert_allclose(np.asarray(out)[..., 0], centres[np.clip(bins[..., 0], 0, 254), 0], rtol=1e-5,
                               atol=1e-8)
    counts = np.bincount(bins[..., 0].ravel(), minlength=255)
    # 256 token values over 255 centres: the top centre gets two tokens' share.
    expected = 3 * 4096 / 256
    assert abs(counts[:254].mean() - expected) < 0.1 * expected and counts[254] > 1.5 * expected
    # The gripper: bins 1-128 have centres (2i + 1) / 255 - 1 <= 0 (i = 0..127), clipped to 0 (closed);
    # the other half are the centres in (0, 1].
    grip = np.asarray(out)[..., 6]
    assert grip.min() == 0.0 and grip.max() <= 1.0
    assert abs((grip == 0.0).mean() - 128 / 256) < 0.02


def test_fit_gaussian_matches_numpy():
    rng = np.random.default_rng(0)
    samples = rng.normal(0, 0.01, size=(2, 9, 7)).astype(np.float64)
    mean, root = fit_gaussian(jnp.asarray(samples, jnp.float32))
    np.testing.assert_allclose(mean, samples[..., :6].mean(1), rtol=1e-5, atol=1e-8)
    cov = np.asarray(root) @ np.swapaxes(np.asarray(root), -1, -2)
    for b in range(2):
        np.testing.assert_allclose(cov[b], np.cov(samples[b, :, :6], rowvar=False), rtol=1e-3, atol=1e-9)
    _, diag = fit_gaussian(jnp.asarray(samples, jnp.float32), diagonal=True)
    for b in range(2):  # the per-dim standard deviations (ddof 1) on the diagonal, zeros elsewhere
        np.testing.assert_allclose(np.asarray(diag)[b], np.diag(samples[b, :, :6].std(0, ddof=1)),
                                   rtol=1e-4, atol=1e-9)
    with pytest.raises(ConfigError):
        fit_gaussian(jnp.zeros((1, 1, 7)))


def test_gaussian_draws_follow_the_fit():
    rng = np.random.default_rng(1)
    samples = jnp.asarray(rng.normal(0, 0.02, size=(1, 6, 7)), jnp.float32)
    draws = np.asarray(gaussian_candidates(jax.random.key(3), samples, 20000))
    mean, root = fit_gaussian(samples)
    np.testing.assert_allclose(draws[0, :, :6].mean(0), np.asarray(mean)[0], atol=2e-3)
    cov = np.asarray(root)[0] @ np.asarray(root)[0].T
    np.testing.assert_allclose(np.cov(draws[0, :, :6], rowvar=False), cov, atol=3e-5)
    np.testing.assert_allclose(cov, np.cov(np.asarray(samples, np.float64)[0, :, :6], rowvar=False), atol=1e-9)


@pytest.mark.parametrize("m", [2, 4, 5])
def test_gaussian_draws_stay_finite_for_spread_out_samples(m):
    # A broad policy: bin centres uniform over the whole q01..q99 box, as at a high temperature.
    # With m <= 6 the covariance is singular; a float32 Cholesky of it came out NaN for about a
    # third of such states at m = 2 (and RoboMonkey then executed the NaN).
    samples = RandomSampler().sample(jax.random.key(m), {"state": jnp.zeros((2000, 7))}, None, m)
    draws = np.asarray(gaussian_candidates(jax.random.key(0), samples, 16))
    assert np.isfinite(draws).all()
    _, root = fit_gaussian(samples)
    x = np.asarray(samples, np.float64)[:25, :, :6]
    want = np.einsum("bmi,bmj->bij", x - x.mean(1, keepdims=True), x - x.mean(1, keepdims=True)) / (m - 1)
    np.testing.assert_allclose(np.asarray(root)[:25] @ np.swapaxes(np.asarray(root)[:25], -1, -2), want,
                               rtol=1e-4, atol=1e-9)


def test_majority_gripper_by_hand():
    g = lambda *v: jnp.asarray([[[0, 0, 0, 0, 0, 0, x] for x in v]], jnp.float32)
    assert float(majority_gripper(g(0, 0, 1))[0]) == 0.0
    assert float(majority_gripper(g(1, 1, 0, 0.2))[0]) == 1.0  # tie: open
    assert float(majority_gripper(g(0.9, 1, 0))[0]) == 1.0


@dataclasses.dataclass(frozen=True)
class FixedSampler:
    """A stand-in base policy: the same m actions for every state."""

    base_actions: np.ndarray  # [m, 7]

    def sample(self, rng, observations, instructions, n, temperature):
        b = observations["state"].shape[0]
        return jnp.broadcast_to(jnp.asarray(self.base_actions)[:n], (b, n, 7))


def test_gaussian_sampler_votes_the_gripper_over_base_samples():
    base = np.zeros((4, 7), np.float32)
    base[:, 0] = [0.01, 0.02, 0.0, -0.01]
    base[:, 6] = [0, 0, 0, 1]
    out = GaussianSampler(FixedSampler(base), num_base=4).sample(jax.random.key(0), OBS, None, 32)
    assert out.shape == (3, 32, 7) and np.all(np.asarray(out)[..., 6] == 0.0)
    assert np.std(np.asarray(out)[..., 0]) > 1e-3


def test_gaussian_sampler_with_stats_stays_in_the_box_on_a_near_constant_dim():
    import dataclasses as dc

    from rmjax.actions import BRIDGE_V2_STATS, nrmse

    # Dim 3 barely moves in the data (range 2e-6): an unclipped draw lands many ranges away.
    q01, q99 = np.asarray(BRIDGE_V2_STATS.q01).copy(), np.asarray(BRIDGE_V2_STATS.q99).copy()
    q01[3], q99[3] = -1e-6, 1e-6
    stats = dc.replace(BRIDGE_V2_STATS, q01=q01, q99=q99)
    base = np.zeros((4, 7), np.float32)
    base[:, 3] = [0.02, -0.02, 0.01, -0.01]
    a_star = jnp.zeros((3, 1, 7))
    free = GaussianSampler(FixedSampler(base), num_base=4).sample(jax.random.key(0), OBS, None, 64)
    boxed = GaussianSampler(FixedSampler(base), num_base=4, stats=stats).sample(jax.random.key(0), OBS, None, 64)
    assert float(nrmse(free, a_star, stats).max()) > 100  # the blow-up the clip prevents
    out = np.asarray(boxed)
    assert np.all(out[..., :6] >= q01[:6] - 1e-9) and np.all(out[..., :6] <= q99[:6] + 1e-9)
    assert float(nrmse(boxed, a_star, stats).max()) <= 1.0 + 1e-6


def test_instruction_tokens_round_trip():
    tokens = encode_instructions(["Put carrot on plate ", "stack green block on yellow block"], max_len=16)
    assert tokens.shape == (2, 16) and tokens.dtype == np.int32 and tokens.max() <= 256
    assert decode_instructions(tokens) == ["put carrot on pl", "stack green bloc"]  # stripped, lower-cased, cut
    assert (tokens[0] == 0).sum() == 0
