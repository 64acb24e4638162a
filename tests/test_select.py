"""Test-time selectors against hand-built samplers and scores."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.actions import BRIDGE_V2_STATS
from rmjax.errors import ConfigError
from rmjax.select import (Greedy, MajorityVote, RandomChoice, RoboMonkey, SampleAndVerify, argmax_pick, clip_to_box,
                          nrmse_oracle)

OBS = {"state": jnp.zeros((2, 7)), "image": jnp.zeros((2, 8, 8, 3), jnp.uint8)}


@dataclasses.dataclass(frozen=True)
class Noisy:
    """A stand-in policy: mean action `mu` plus Gaussian noise of scale `sigma * temperature`."""

    mu: tuple = (0.01, -0.01, 0.0, 0.0, 0.0, 0.0, 1.0)
    sigma: float = 0.005

    def sample(self, rng, observations, instructions, n, temperature):
        b = observations["state"].shape[0]
        noise = jax.random.normal(rng, (b, n, 7)) * self.sigma * temperature
        noise = noise.at[..., 6].set(0.0)
        return jnp.asarray(self.mu) + noise


def closeness_to(target):
    """A verifier that prefers actions near `target` (higher is better)."""
    t = jnp.asarray(target)
    return lambda obs, instr, cands: -jnp.sum((cands - t) ** 2, axis=-1)


def test_robomonkey_picks_the_best_scored_clipped_candidate():
    target = (0.015, -0.005, 0.001, 0.0, 0.0, 0.0, 1.0)
    rm = RoboMonkey(Noisy(), closeness_to(target), BRIDGE_V2_STATS, num_samples=5, num_candidates=32)
    rng = jax.random.key(0)
    cands = rm.candidates(rng, OBS, None)
    assert cands.shape == (2, 32, 7)
    q01, q99 = BRIDGE_V2_STATS.q01, BRIDGE_V2_STATS.q99
    assert np.all(np.asarray(cands)[..., :6] >= q01[:6] - 1e-7) and np.all(np.asarray(cands)[..., :6] <= q99[:6] + 1e-7)
    picked = jax.jit(rm.select)(rng, OBS, None)
    scores = np.asarray(closeness_to(target)(None, None, cands))
    # jit and eager Cholesky of the near-singular 5-sample covariance differ by ~1e-6 in action units
    np.testing.assert_allclose(picked, np.asarray(cands)[np.arange(2), scores.argmax(1)], rtol=1e-5, atol=5e-6)
    assert np.all(np.asarray(picked)[:, 6] == 1.0)  # the vote of five open grippers


def test_robomonkey_beats_greedy_with_a_good_verifier():
    target = (0.02, -0.02, 0.01, 0.0, 0.0, 0.0, 1.0)
    rm = RoboMonkey(Noisy(sigma=0.01), closeness_to(target), BRIDGE_V2_STATS, num_samples=9, num_candidates=64)
    err = lambda a: float(np.mean(np.sum((np.asarray(a) - np.asarray(target)) ** 2, -1)))
    assert err(rm.select(jax.random.key(1), OBS, None)) < err(Greedy(Noisy(sigma=0.01)).select(jax.random.key(1), OBS, None))


def test_baselines_shapes_and_values():
    pol = Noisy()
    rng = jax.random.key(2)
    greedy = Greedy(pol).select(rng, OBS, None)
    np.testing.assert_allclose(greedy, np.tile(pol.mu, (2, 1)), atol=1e-7)  # temperature 0: the mode
    mean = MajorityVote(pol, num_samples=8).select(rng, OBS, None)
    samples = pol.sample(rng, OBS, None, 8, 1.0)
    np.testing.assert_allclose(mean[:, :6], np.asarray(samples)[..., :6].mean(1), rtol=1e-5, atol=1e-8)
    chosen = RandomChoice(pol, num_samples=8).select(rng, OBS, None)
    assert chosen.shape == (2, 7)
    verify = SampleAndVerify(pol, closeness_to(pol.mu), num_samples=8).select(rng, OBS, None)
    assert verify.shape == (2, 7)


def test_nrmse_oracle_and_helpers_by_hand():
    cands = jnp.asarray([[[0.0] * 7, [0.01] * 6 + [1.0], [0.5] * 6 + [0.0]]])
    a_star = jnp.asarray([[0.01] * 6 + [1.0]])
    np.testing.assert_array_equal(nrmse_oracle(cands, a_star, BRIDGE_V2_STATS), cands[:, 1])
    np.testing.assert_array_equal(argmax_pick(cands, jnp.asarray([[0.0, -1.0, 3.0]])), cands[:, 2])
    clipped = clip_to_box(cands, BRIDGE_V2_STATS)
    np.testing.assert_allclose(clipped[0, 2, :6], BRIDGE_V2_STATS.q99[:6], rtol=1e-6)
    assert float(clipped[0, 2, 6]) == 0.0


def test_robomonkey_config_checked():
    with pytest.raises(ConfigError):
        RoboMonkey(Noisy(), closeness_to((0,) * 7), BRIDGE_V2_STATS, num_samples=1)
