"""Verifier losses: margin Bradley-Terry (per pair and grouped on device) and RMSE regression.

Margin Bradley-Terry (DESIGN.md §1), with `Δ̂ = |R(a_W) - R(a_L)|`:

    L = -mean_pairs log σ( R(a_W) - R(a_L) - α (Δ* - Δ̂)² )

The grouped form takes a group's K rewards and NRMSEs and forms all C(K,2) pairs on device: one
forward pass scores K actions and yields up to K(K-1)/2 comparisons, which is where the grouped
formulation's speed over per-pair training comes from.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def margin_bradley_terry(r_w: jax.Array, r_l: jax.Array, delta_star: jax.Array, alpha: float) -> jax.Array:
    """Mean margin-BT loss over pairs: rewards of winners and losers `[P]`, NRMSE gaps `[P]` -> scalar."""
    delta_hat = jnp.abs(r_w - r_l)
    return -jnp.mean(jax.nn.log_sigmoid(r_w - r_l - alpha * (delta_star - delta_hat) ** 2))


def group_pairs(nrmse: jax.Array, valid: jax.Array):
    """The comparisons a group implies, as dense `[G, K, K]` arrays over ordered slots i < j.

    Returns `(mask, i_wins, delta_star)`: `mask` marks pairs of two valid actions with different
    NRMSE (ties are left out), `i_wins` is True where slot i has the lower NRMSE, and
    `delta_star = |nrmse_i - nrmse_j|`.
    """
    k = nrmse.shape[-1]
    upper = jnp.triu(jnp.ones((k, k), bool), 1)
    ei, ej = nrmse[..., :, None], nrmse[..., None, :]
    mask = upper & valid[..., :, None] & valid[..., None, :] & (ei != ej)
    return mask, ei < ej, jnp.abs(ei - ej)


def grouped_margin_bradley_terry(rewards: jax.Array, nrmse: jax.Array, valid: jax.Array, alpha: float):
    """Margin-BT over every comparison of every group: rewards, nrmse, valid `[G, K]`.

    Returns `(loss, metrics)`; loss is the mean over all comparisons in the batch (equal to
    `margin_bradley_terry` on the same pairs listed explicitly), metrics hold the pair count and the
    pairwise accuracy (winner scored strictly higher).
    """
    mask, i_wins, delta_star = group_pairs(nrmse, valid)
    ri, rj = rewards[..., :, None], rewards[..., None, :]
    margin = jnp.where(i_wins, ri - rj, rj - ri)  # R(a_W) - R(a_L) for each pair
    delta_hat = jnp.abs(ri - rj)
    per_pair = -jax.nn.log_sigmoid(margin - alpha * (delta_star - delta_hat) ** 2)
    count = jnp.sum(mask)
    denom = jnp.maximum(count, 1)
    loss = jnp.sum(jnp.where(mask, per_pair, 0.0)) / denom
    accuracy = jnp.sum(jnp.where(mask, margin > 0, False)) / denom
    return loss, {"pairs": count, "pairwise_accuracy": accuracy}


def rmse_regression(rewards: jax.Array, nrmse: jax.Array, valid: jax.Array):
    """The ablation `E[(R(a) - RMSE(a, a*))²]` over valid actions `[G, K]` -> (loss, metrics).

    Here a *lower* reward means a better action; scoring with this head ranks by `-R`.
    """
    count = jnp.maximum(jnp.sum(valid), 1)
    loss = jnp.sum(jnp.where(valid, (rewards - nrmse) ** 2, 0.0)) / count
    mask, i_wins, _ = group_pairs(nrmse, valid)
    ri, rj = rewards[..., :, None], rewards[..., None, :]
    correct = jnp.where(i_wins, ri < rj, rj < ri)
    pairs = jnp.sum(mask)
    return loss, {"pairs": pairs, "pairwise_accuracy": jnp.sum(mask & correct) / jnp.maximum(pairs, 1)}


def preference_scores(rewards, loss: str):
    """Rewards `[..., K]` of a head trained with `loss` as scores where higher is better (what
    `rmjax.select` maximizes): the regression head predicts an error, so its scores are `-R`."""
    return -rewards if loss == "regression" else rewards
