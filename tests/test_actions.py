"""The action vocabulary against hand-computed values and direct numpy computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from rmjax import actions
from rmjax.actions import BRIDGE_V2_STATS, ActionStats
from rmjax.errors import ConfigError

V = 32000
# q01..q99 = -2..2 on dims 0..5, so that normalize(x) = x / 2 up to the 1e-8 guard.
SIMPLE = ActionStats(mean=np.zeros(7), std=np.ones(7), min=np.full(7, -3.0), max=np.full(7, 3.0),
                     q01=np.array([-2.0] * 6 + [0.0]), q99=np.array([2.0] * 6 + [1.0]))


def test_bridge_constants_are_design_values():
    assert BRIDGE_V2_STATS.q01[0] == -0.028727 and BRIDGE_V2_STATS.q99[5] == 0.203826
    assert BRIDGE_V2_STATS.mean[6] == 0.576458 and BRIDGE_V2_STATS.std[2] == 0.012667
    assert BRIDGE_V2_STATS.q01[6] == 0.0 and BRIDGE_V2_STATS.q99[6] == 1.0


def test_normalize_hand_values():
    a = np.array([[1.0, -1.0, 0.0, 2.0, -2.0, 5.0, 0.7]])
    out = actions.normalize(a, SIMPLE)
    np.testing.assert_allclose(out, [[0.5, -0.5, 0.0, 1.0, -1.0, 1.0, 0.7]], atol=1e-7)
    # Bridge dim 0 at x = 0: 2 * 0.028727 / 0.057037 - 1 = 0.0073111...
    b = actions.normalize(np.zeros(7), BRIDGE_V2_STATS)
    assert b[0] == pytest.approx(2 * 0.028727 / (0.057037 + 1e-8) - 1, rel=1e-9)
    assert b[0] == pytest.approx(0.0073111, abs=1e-6)
    assert b[6] == 0.0  # gripper untouched


def test_normalize_endpoints_and_unnormalize_inverse():
    q01, q99 = BRIDGE_V2_STATS.q01, BRIDGE_V2_STATS.q99
    np.testing.assert_allclose(actions.normalize(q01, BRIDGE_V2_STATS)[:6], -1.0, atol=1e-6)
    np.testing.assert_allclose(actions.normalize(q99, BRIDGE_V2_STATS)[:6], 1.0, atol=1e-6)
    x = np.random.default_rng(0).uniform(q01, q99, size=(100, 7))
    np.testing.assert_allclose(actions.unnormalize(actions.normalize(x)), x, atol=1e-8)
    # A gripper outside its absolute range [0, 1] (a bin centre below 0) is clipped into it.
    np.testing.assert_array_equal(actions.unnormalize(np.array([[0.0] * 6 + [g] for g in (-0.5, 0.3, 1.2)]))[:, 6],
                                  [0.0, 0.3, 1.0])


def test_tokenize_hand_values():
    x = np.array([-1.0, 1.0, 0.0, -2.0, 2.0, 0.004, 1.0])
    ids = actions.tokenize(x, V)
    # digitize: -1 -> bin 1, 1 -> bin 256, 0 -> bin 128 (edges[127] = -1/255 <= 0 < edges[128]),
    # 0.004 > edges[128] = 1/255 = 0.00392 -> bin 129; out-of-range values clip to the end bins.
    np.testing.assert_array_equal(ids, [V - 1, V - 256, V - 128, V - 1, V - 256, V - 129, V - 256])
    assert ids.dtype == np.int32
    assert actions.detokenize(np.array([V - 128] * 7), V)[0] == pytest.approx(0.0, abs=1e-7)
    # The top bin (256) decodes to the last centre, edges[254..255] midpoint.
    assert actions.detokenize(np.full(7, V - 256), V)[0] == pytest.approx(1 - 1 / 255, abs=1e-7)


@settings(max_examples=200, deadline=None)
@given(x=hnp.arrays(np.float64, (5, 7), elements=st.floats(-1.0, 1.0)),
       vocab=st.integers(min_value=257, max_value=200_000))
def test_tokenize_round_trip_within_half_bin(x, vocab):
    ids = actions.tokenize(x, vocab)
    assert ids.min() >= vocab - 256 and ids.max() <= vocab - 1
    back = actions.detokenize(ids, vocab)
    assert np.all(np.abs(back - x) <= actions.HALF_BIN + 1e-6)


def test_tokenize_rejects_small_vocab():
    with pytest.raises(ConfigError):
        actions.tokenize(np.zeros(7), 256)


def test_encode_decode_raw_actions_within_half_bin_in_raw_units():
    rng = np.random.default_rng(1)
    raw = rng.uniform(BRIDGE_V2_STATS.q01, BRIDGE_V2_STATS.q99, size=(50, 7))
    back = actions.decode(actions.encode(raw, V), V)
    half_bin_raw = actions.HALF_BIN * (BRIDGE_V2_STATS.q99 - BRIDGE_V2_STATS.q01) / 2
    assert np.all(np.abs(back - raw)[:, :6] <= half_bin_raw[:6] + 1e-7)


def test_nrmse_hand_values():
    ref = np.zeros(7)
    scale = BRIDGE_V2_STATS.q99 - BRIDGE_V2_STATS.q01
    one_range = np.zeros(7)
    one_range[2] = scale[2]
    assert actions.nrmse(one_range, ref) == pytest.approx(np.sqrt(1 / 7), rel=1e-12)
    gripper = np.zeros(7)
    gripper[6] = 1.0  # gripper range is 1
    assert actions.nrmse(gripper, ref) == pytest.approx(np.sqrt(1 / 7), rel=1e-12)
    both = one_range + gripper
    assert actions.nrmse(both, ref) == pytest.approx(np.sqrt(2 / 7), rel=1e-12)
    assert actions.nrmse(ref, ref) == 0.0


def test_nrmse_broadcasts_candidates_against_reference():
    rng = np.random.default_rng(2)
    cand, ref = rng.normal(size=(3, 5, 7)), rng.normal(size=(3, 1, 7))
    out = actions.nrmse(cand, ref)
    scale = np.concatenate([(BRIDGE_V2_STATS.q99 - BRIDGE_V2_STATS.q01)[:6], [1.0]])
    direct = np.sqrt((((cand - ref) / scale) ** 2).mean(-1))
    assert out.shape == (3, 5)
    np.testing.assert_allclose(out, direct, rtol=1e-12)


def test_jax_and_numpy_agree_under_jit():
    rng = np.random.default_rng(3)
    raw = rng.uniform(BRIDGE_V2_STATS.q01 * 1.5, BRIDGE_V2_STATS.q99 * 1.5, size=(4, 6, 7)).astype(np.float32)

    @jax.jit
    def pipeline(a):
        ids = actions.encode(a, V)
        return ids, actions.decode(ids, V), actions.nrmse(a, a[:, :1])

    ids, back, err = pipeline(jnp.asarray(raw))
    assert isinstance(ids, jax.Array)
    np.testing.assert_array_equal(np.asarray(ids), actions.encode(raw, V))
    np.testing.assert_allclose(np.asarray(back), actions.decode(actions.encode(raw, V), V), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(err), actions.nrmse(raw, raw[:, :1]), rtol=1e-5)


def test_stats_from_actions_match_numpy_and_round_trip():
    a = np.random.default_rng(4).normal(size=(1000, 7)).astype(np.float32)
    s = ActionStats.from_actions(a)
    np.testing.assert_allclose(s.q01, np.quantile(a.astype(np.float64), 0.01, axis=0))
    np.testing.assert_allclose(s.std, a.astype(np.float64).std(0))
    assert s.num_transitions == 1000
    again = ActionStats.from_dict(s.to_dict())
    for name in actions.STAT_FIELDS:
        np.testing.assert_array_equal(getattr(again, name), getattr(s, name))


@pytest.mark.parametrize("bad", [{"q01": np.zeros(6)}, {"q99": np.full(7, np.nan)}, {"q99": np.full(7, -5.0)}])
def test_bad_stats_are_config_errors(bad):
    fields = {name: getattr(SIMPLE, name) for name in actions.STAT_FIELDS}
    fields.update(bad)
    with pytest.raises(ConfigError):
        ActionStats(**fields)


def test_wrong_action_width_is_rejected():
    with pytest.raises(ValueError, match="last dimension of 7"):
        actions.normalize(np.zeros((2, 6)))


def test_nrmse_of_a_constant_dim_is_finite():
    q01 = np.array([-0.01, -0.01, -0.01, 0.0, 0.0, -0.2, 0.0])
    q99 = np.array([0.01, 0.01, 0.01, 0.0, 0.0, 0.2, 1.0])  # roll and pitch never vary
    stats = ActionStats(mean=np.zeros(7), std=np.zeros(7), min=q01, max=q99, q01=q01, q99=q99)
    a = np.array([0.01, 0, 0, 0, 0, 0, 1.0])
    assert actions.nrmse(a, a, stats) == 0.0
    assert actions.nrmse(a, np.zeros(7), stats) == pytest.approx(np.sqrt((0.5 ** 2 + 1) / 7))
    assert np.isfinite(actions.nrmse(np.array([0, 0, 0, 0.3, 0, 0, 0.0]), np.zeros(7), stats))
