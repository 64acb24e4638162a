"""Verifier report metrics against hand-computed cases and sklearn-free direct computations."""

import itertools

import numpy as np
import pytest

from experiments.verifier_metrics import classification, group_spearman, ordered_pairs, pairwise_report, roc_auc


def test_perfect_and_inverted_verifiers():
    rng = np.random.default_rng(0)
    nrmse = rng.uniform(size=(20, 6))
    valid = np.ones_like(nrmse, bool)
    perfect = pairwise_report(-nrmse, nrmse, valid, 0.1)
    assert perfect["all"]["accuracy"] == 1.0 and perfect["all"]["f1"] == 1.0 and perfect["all"]["roc_auc"] == 1.0
    assert perfect["spearman"] == pytest.approx(1.0)
    inverted = pairwise_report(nrmse, nrmse, valid, 0.1)
    assert inverted["all"]["accuracy"] == 0.0 and inverted["all"]["roc_auc"] == 0.0
    assert inverted["spearman"] == pytest.approx(-1.0)
    assert perfect["all"]["pairs"] == 20 * 15


def test_pairs_respect_validity_ties_and_thresholds():
    nrmse = np.array([[0.1, 0.3, 0.3, 0.9]])
    valid = np.array([[True, True, True, False]])
    labels, scores, deltas = ordered_pairs(np.zeros((1, 4)), nrmse, valid)
    assert len(labels) == 2  # (0,1), (0,2); (1,2) is a tie and slot 3 is invalid
    np.testing.assert_allclose(np.sort(deltas), [0.2, 0.2])
    report = pairwise_report(np.array([[1.0, 0.0, 0.5, 0.0]]), nrmse, valid, 0.25)
    assert report["all"]["pairs"] == 2 and report["clear"]["pairs"] == 0


def test_classification_by_hand():
    labels = np.array([True, True, False, False, True])
    scores = np.array([0.5, -0.2, -0.1, 0.3, 0.2])
    m = classification(labels, scores)
    # pred: T F F T T -> TP 2, FN 1, FP 1, TN 1
    assert (m["precision"], m["recall"], m["accuracy"]) == (2 / 3, 2 / 3, 3 / 5)
    assert m["f1"] == pytest.approx(2 / 3)
    # A tie (score 0) is predicted "not better": against recall, not precision, and counted.
    tied = classification(np.array([True, False, True]), np.array([0.0, 0.0, 1.0]))
    assert (tied["precision"], tied["recall"], tied["tied_scores"]) == (1.0, 0.5, 2)


def test_roc_auc_equals_pair_counting():
    rng = np.random.default_rng(3)
    labels = rng.random(50) < 0.4
    scores = np.round(rng.normal(size=50), 1)  # ties on purpose
    pos, neg = scores[labels], scores[~labels]
    direct = np.mean([1.0 if p > n else 0.5 if p == n else 0.0 for p, n in itertools.product(pos, neg)])
    assert roc_auc(labels, scores) == pytest.approx(direct)


def test_order_is_random_but_seeded():
    nrmse = np.random.default_rng(4).uniform(size=(10, 8))
    a, _, _ = ordered_pairs(-nrmse, nrmse, np.ones((10, 8), bool), seed=1)
    b, _, _ = ordered_pairs(-nrmse, nrmse, np.ones((10, 8), bool), seed=1)
    np.testing.assert_array_equal(a, b)
    assert 0.3 < a.mean() < 0.7  # both classes present


def test_spearman_skips_groups_without_an_order_and_counts_flat_rewards_as_zero():
    nrmse = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5]])  # the second group has nothing to rank
    assert group_spearman(np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]]), nrmse, np.ones((2, 3), bool)) == 1.0
    # A verifier that scores a rankable group all alike gets 0 there: (1 + 0) / 2, not 1.
    nrmse = np.array([[0.1, 0.2, 0.3], [0.3, 0.2, 0.1]])
    assert group_spearman(np.array([[3.0, 2.0, 1.0], [7.0, 7.0, 7.0]]), nrmse, np.ones((2, 3), bool)) == 0.5
