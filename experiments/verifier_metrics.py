"""Offline verifier accuracy on held-out groups: pairwise classification metrics and rank correlation.

Every comparison a group implies (two valid actions with different NRMSE) is put in a random order
(seeded); the label is "the first action is the better one" (lower NRMSE) and the prediction is
"the first scores higher". From that: accuracy, precision, recall, F1, and ROC-AUC of the reward
difference as a score. Within each group, Spearman's correlation of reward with -NRMSE. Each also
restricted to clearly different pairs (Δ* above a threshold), as the paper's margin ablation does.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata, spearmanr


def ordered_pairs(rewards: np.ndarray, nrmse: np.ndarray, valid: np.ndarray, seed: int = 0):
    """All comparisons of groups `[G, K]`, each in a random order.

    Returns `(label, score, delta_star)` over pairs: label True when the first action is better,
    score = reward(first) - reward(second), delta_star = |NRMSE gap|.
    """
    rng = np.random.default_rng(seed)
    k = rewards.shape[1]
    i, j = np.triu_indices(k, 1)
    labels, scores, deltas = [], [], []
    for r, e, v in zip(rewards, nrmse, valid):
        keep = v[i] & v[j] & (e[i] != e[j])
        a, b = i[keep], j[keep]
        flip = rng.random(len(a)) < 0.5
        first, second = np.where(flip, b, a), np.where(flip, a, b)
        labels.append(e[first] < e[second])
        scores.append(r[first] - r[second])
        deltas.append(np.abs(e[first] - e[second]))
    cat = lambda xs, dtype: np.concatenate(xs).astype(dtype) if xs else np.zeros(0, dtype)
    return cat(labels, bool), cat(scores, np.float64), cat(deltas, np.float64)


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """Area under the ROC curve by the rank-sum (Mann-Whitney) statistic, ties counted half."""
    pos, neg = int(labels.sum()), int((~labels).sum())
    if pos == 0 or neg == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def classification(labels: np.ndarray, scores: np.ndarray) -> dict:
    pred = scores > 0
    tp, fp = int(np.sum(pred & labels)), int(np.sum(pred & ~labels))
    fn, tn = int(np.sum(~pred & labels)), int(np.sum(~pred & ~labels))
    n = tp + fp + fn + tn
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if tp else 0.0
    return {"pairs": n, "accuracy": (tp + tn) / n if n else float("nan"), "precision": precision,
            "recall": recall, "f1": f1, "roc_auc": roc_auc(labels, scores)}


def group_spearman(rewards: np.ndarray, nrmse: np.ndarray, valid: np.ndarray) -> float:
    """Mean over groups (with >= 3 valid actions and varying NRMSE) of Spearman(reward, -NRMSE)."""
    values = []
    for r, e, v in zip(rewards, nrmse, valid):
        if v.sum() >= 3 and np.ptp(e[v]) > 0 and np.ptp(r[v]) > 0:
            values.append(spearmanr(r[v], -e[v]).statistic)
    return float(np.mean(values)) if values else float("nan")


def pairwise_report(rewards: np.ndarray, nrmse: np.ndarray, valid: np.ndarray, delta_threshold: float,
                    seed: int = 0) -> dict:
    """All metrics, on every pair and on the pairs with Δ* > `delta_threshold`."""
    labels, scores, deltas = ordered_pairs(rewards, nrmse, valid, seed)
    clear = deltas > delta_threshold
    return {"all": classification(labels, scores),
            f"delta_gt_{delta_threshold:g}": classification(labels[clear], scores[clear]),
            "spearman": group_spearman(rewards, nrmse, valid)}
