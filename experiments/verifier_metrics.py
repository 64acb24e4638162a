"""Offline verifier accuracy on held-out groups: pairwise classification metrics and rank correlation.

Every comparison a group implies (two valid actions with different NRMSE) is put in a random order
(seeded); the label is "the first action is the better one" (lower NRMSE) and the prediction is
"the first scores higher". From that: accuracy, precision, recall, F1, and ROC-AUC of the reward
difference as a score. Within each group, Spearman's correlation of reward with -NRMSE. Each also
restricted to clearly different pairs (Δ* above a threshold), as the paper's margin ablation does.

The selection ablation's arithmetic lives here too: which of k policy samples each rule picks and
its NRMSE to a* (`selection_errors`), and means with bootstrap intervals over groups.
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
    """Accuracy, precision, recall, F1 of "first is better" predicted by score > 0, and ROC-AUC.

    A pair the verifier scores equal (score 0) is predicted "not better", so it counts against recall
    but never precision; `tied_scores` says how many there were (ROC-AUC counts them half).
    """
    pred = scores > 0
    tp, fp = int(np.sum(pred & labels)), int(np.sum(pred & ~labels))
    fn, tn = int(np.sum(~pred & labels)), int(np.sum(~pred & ~labels))
    n = tp + fp + fn + tn
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * precision * recall / (precision + recall) if tp else 0.0
    return {"pairs": n, "accuracy": (tp + tn) / n if n else float("nan"), "precision": precision,
            "recall": recall, "f1": f1, "roc_auc": roc_auc(labels, scores), "tied_scores": int(np.sum(scores == 0))}


def group_spearman(rewards: np.ndarray, nrmse: np.ndarray, valid: np.ndarray) -> float:
    """Mean over groups (with >= 3 valid actions and varying NRMSE) of Spearman(reward, -NRMSE).

    A group the verifier scores all alike counts 0 (it ranks nothing), not left out: leaving it out
    would flatter a verifier that has collapsed on part of the data.
    """
    values = []
    for r, e, v in zip(rewards, nrmse, valid):
        if v.sum() >= 3 and np.ptp(e[v]) > 0:
            values.append(spearmanr(r[v], -e[v]).statistic if np.ptp(r[v]) > 0 else 0.0)
    return float(np.mean(values)) if values else float("nan")


def pairwise_report(rewards: np.ndarray, nrmse: np.ndarray, valid: np.ndarray, delta_threshold: float,
                    seed: int = 0) -> dict:
    """All metrics of rewards `[G, K]` against labels `nrmse`/`valid` `[G, K]`: under "all" every
    pair, under "clear" the pairs with Δ* > `delta_threshold`.

    Spearman is a per-group rank statistic with no per-pair restriction; on clear pairs its role
    is played by the clear-pair accuracy.
    """
    labels, scores, deltas = ordered_pairs(rewards, nrmse, valid, seed)
    clear = deltas > delta_threshold
    return {"groups": int(rewards.shape[0]), "delta_threshold": float(delta_threshold),
            "all": classification(labels, scores), "clear": classification(labels[clear], scores[clear]),
            "spearman": group_spearman(rewards, nrmse, valid)}


# ---------------------------------------------------------------------------------------------
# Selection ablation: which of k policy samples each rule picks, and how far that is from a*


def selection_errors(samples: np.ndarray, greedy: np.ndarray, a_star: np.ndarray, stats,
                     rewards: dict[str, np.ndarray], ks: np.ndarray) -> dict[str, np.ndarray]:
    """Per-group NRMSE to a* of each selector's action among the first k of S samples.

    samples `[G, S, 7]` (one draw per group; each k uses its first k, so curves share samples),
    greedy `[G, 7]`, a_star `[G, 7]`, rewards name -> `[G, S]` (higher is better), ks `[n]` <= S.
    Returns name -> `[G, n]`: one entry per verifier (argmax reward), "majority" (mean of dims
    0..5, gripper by vote), "random" (the expected NRMSE of a uniform pick: the mean over the k,
    exact rather than one noisy draw), "oracle" (the lowest NRMSE), and "greedy" `[G, n]`
    (the temperature-0 action, the same for every k).
    """
    from rmjax import actions
    from rmjax.samplers import majority_gripper

    samples = np.asarray(samples, np.float32)
    a_star = np.asarray(a_star, np.float32)
    err = np.asarray(actions.nrmse(samples, a_star[:, None, :], stats), np.float64)  # [G, S]
    g = np.arange(samples.shape[0])
    out = {name: np.stack([err[g, np.argmax(r[:, :k], axis=1)] for k in ks], axis=1) for name, r in rewards.items()}
    vote = []
    for k in ks:
        head = samples[:, :k, :actions.NUM_NORMALIZED].mean(axis=1)
        grip = np.asarray(majority_gripper(samples[:, :k]))[:, None]
        vote.append(np.asarray(actions.nrmse(np.concatenate([head, grip], axis=-1), a_star, stats)))
    out["majority"] = np.stack(vote, axis=1).astype(np.float64)
    out["random"] = np.stack([err[:, :k].mean(axis=1) for k in ks], axis=1)
    out["oracle"] = np.minimum.accumulate(err, axis=1)[:, np.asarray(ks) - 1]
    greedy_err = np.asarray(actions.nrmse(np.asarray(greedy, np.float32), a_star, stats), np.float64)
    out["greedy"] = np.repeat(greedy_err[:, None], len(ks), axis=1)
    return out


def bootstrap_mean(values: np.ndarray, reps: int = 1000, seed: int = 0) -> dict:
    """Mean over groups of `values [G, n]` with a 95% percentile-bootstrap interval per column."""
    values = np.asarray(values, np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.shape[0], size=(reps, values.shape[0]))
    means = values[idx].mean(axis=1)  # [reps, n]
    lo, hi = np.percentile(means, [2.5, 97.5], axis=0)
    return {"mean": values.mean(axis=0).tolist(), "ci95": np.stack([lo, hi], axis=1).tolist()}
