"""Losses against hand-computed values and an explicit per-pair numpy listing."""

import itertools
import math

import jax.numpy as jnp
import numpy as np
import pytest

from rmjax.losses import grouped_margin_bradley_terry, margin_bradley_terry, preference_scores, rmse_regression


def test_margin_bt_hand_value():
    # r_w - r_l = 1, Δ̂ = 1, Δ* = 0.5, α = 0.1: -log σ(1 - 0.1 * 0.25) = -log σ(0.975)
    got = margin_bradley_terry(jnp.array([2.0]), jnp.array([1.0]), jnp.array([0.5]), 0.1)
    assert float(got) == pytest.approx(math.log1p(math.exp(-0.975)), rel=1e-6)
    # α = 0 is plain Bradley-Terry; mean over pairs.
    got = margin_bradley_terry(jnp.array([0.0, 1.0]), jnp.array([0.0, 0.0]), jnp.array([3.0, 3.0]), 0.0)
    assert float(got) == pytest.approx((math.log(2) + math.log1p(math.exp(-1))) / 2, rel=1e-6)


def _explicit_pairs(rewards, nrmse, valid):
    r_w, r_l, d = [], [], []
    for g in range(rewards.shape[0]):
        for i, j in itertools.combinations(range(rewards.shape[1]), 2):
            if not (valid[g, i] and valid[g, j]) or nrmse[g, i] == nrmse[g, j]:
                continue
            w, l = (i, j) if nrmse[g, i] < nrmse[g, j] else (j, i)
            r_w.append(rewards[g, w]), r_l.append(rewards[g, l]), d.append(abs(nrmse[g, i] - nrmse[g, j]))
    return np.array(r_w), np.array(r_l), np.array(d)


@pytest.mark.parametrize("alpha", [0.0, 0.1, 1.0])
def test_grouped_equals_explicit_pairs(alpha):
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(3, 6)).astype(np.float32)
    nrmse = rng.uniform(0, 1, size=(3, 6)).astype(np.float32)
    nrmse[0, 1] = nrmse[0, 3]  # a tie, left out
    valid = np.ones((3, 6), bool)
    valid[2, 4:] = False  # masked slots
    loss, metrics = grouped_margin_bradley_terry(jnp.asarray(rewards), jnp.asarray(nrmse), jnp.asarray(valid), alpha)
    r_w, r_l, d = _explicit_pairs(rewards, nrmse, valid)
    assert int(metrics["pairs"]) == len(r_w) == 15 - 1 + 15 + 6
    ref = margin_bradley_terry(jnp.asarray(r_w), jnp.asarray(r_l), jnp.asarray(d), alpha)
    assert float(loss) == pytest.approx(float(ref), rel=1e-6)
    assert float(metrics["pairwise_accuracy"]) == pytest.approx(float(np.mean(r_w > r_l)), rel=1e-6)


def test_regression_hand_value():
    loss, metrics = rmse_regression(jnp.array([[0.5, 0.0, 9.0]]), jnp.array([[0.25, 0.5, 0.1]]),
                                    jnp.array([[True, True, False]]))
    assert float(loss) == pytest.approx((0.25 ** 2 + 0.5 ** 2) / 2)
    assert int(metrics["pairs"]) == 1 and float(metrics["pairwise_accuracy"]) == 0.0  # 0.5 > 0.0 is wrong here


def test_preference_scores_rank_the_regression_head_by_minus_r():
    r = jnp.array([[0.5, 0.0, 0.2]])
    assert int(jnp.argmax(preference_scores(r, "bt"))) == 0
    assert int(jnp.argmax(preference_scores(r, "regression"))) == 1  # the least predicted error
