"""The base policy model and its sampler: shapes, masking, KV-cache decoding, the Sampler contract."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from rmjax import actions
from rmjax.actions import BRIDGE_V2_STATS
from rmjax.errors import ConfigError
from rmjax.instructions import encode_instructions
from rmjax.models import policy as P
from rmjax.samplers import GaussianSampler

B, N = 2, 4


@nnx.jit
def forward(model, images, instr, bins, states=None):
    """Jitted teacher-forced logits: eager NNX runs op by op, which is slow on a shared CPU."""
    return model(images, instr, bins, states)


@pytest.fixture(scope="module")
def model():
    return P.build(P.preset("tiny"), seed=1)


@pytest.fixture(scope="module")
def sampler(model):
    return P.BasePolicySampler.from_model(model, BRIDGE_V2_STATS)


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    obs = {"image": rng.integers(0, 256, (B, 64, 64, 3), dtype=np.uint8),
           "state": rng.normal(size=(B, 7)).astype(np.float32)}
    instr = encode_instructions(["put the carrot on the plate", "open drawer"])
    bins = rng.integers(1, 257, (B, 7)).astype(np.int32)
    return obs, instr, bins


def test_presets_sizes_and_validation():
    tiny = P.count_params(P.abstract(P.preset("tiny")))
    small = P.count_params(P.abstract(P.preset("small")))
    assert tiny < 1_000_000
    assert 2_000_000 < small < 10_000_000
    with pytest.raises(ConfigError, match="patch_size"):
        P.preset("tiny", image_size=60)
    with pytest.raises(ConfigError, match="num_heads"):
        P.PolicyConfig(width=30, num_heads=4)
    with pytest.raises(ConfigError, match="decoder_depth"):
        P.PolicyConfig(decoder_depth=0)
    with pytest.raises(ConfigError, match="unknown policy config"):
        P.preset("huge")
    with pytest.raises(ConfigError, match="unknown fields"):
        P.PolicyConfig.from_dict({**P.PolicyConfig().to_dict(), "depth": 3})
    cfg = P.preset("small", image_size=32)
    assert P.PolicyConfig.from_dict(cfg.to_dict()) == cfg


def test_logits_shape_and_causality(model, inputs):
    obs, instr, bins = inputs
    logits = forward(model, obs["image"], instr, bins)
    assert logits.shape == (B, 7, 256) and logits.dtype == jnp.float32
    # Changing the bin of dim 3 may only change the predictions of dims 4..6 (teacher forcing).
    changed = bins.copy()
    changed[:, 3] = (changed[:, 3] % 256) + 1
    other = forward(model, obs["image"], instr, changed)
    np.testing.assert_allclose(other[:, :4], logits[:, :4], atol=1e-5)
    assert not np.allclose(other[:, 4:], logits[:, 4:], atol=1e-5)
    # The image and the instruction both condition every dim.
    assert not np.allclose(forward(model, 255 - obs["image"], instr, bins), logits, atol=1e-4)
    flipped = encode_instructions(["open drawer", "put the carrot on the plate"])
    assert not np.allclose(forward(model, obs["image"], flipped, bins), logits, atol=1e-4)


def test_padding_is_masked(model, inputs):
    obs, _, bins = inputs
    short = encode_instructions(["pick up the spoon"] * B, max_len=32)
    long = encode_instructions(["pick up the spoon"] * B, max_len=64)
    np.testing.assert_allclose(forward(model, obs["image"], short, bins), forward(model, obs["image"], long, bins), atol=1e-5)


def test_bad_inputs_are_config_errors(model, inputs):
    obs, instr, bins = inputs
    with pytest.raises(ConfigError, match="images"):
        model(obs["image"][:, :32, :32], instr, bins)
    with pytest.raises(ConfigError, match="max_instruction_len"):
        model(obs["image"], encode_instructions(["x"] * B, max_len=65), bins)


def test_kv_cache_greedy_decode_matches_teacher_forcing(sampler, model, inputs):
    obs, instr, _ = inputs
    bins = sampler.sample_bins(jax.random.key(0), obs, instr, N, 0.0)
    assert bins.shape == (B, N, 7) and bins.dtype == jnp.int32
    # Greedy: each decoded bin is the argmax of the teacher-forced logits given the earlier ones.
    forced = jnp.argmax(forward(model, obs["image"], instr, bins[:, 0]), axis=-1) + 1
    np.testing.assert_array_equal(forced, bins[:, 0])


def test_sample_shapes_greedy_and_temperature(sampler, inputs):
    obs, instr, _ = inputs
    greedy = sampler.sample(jax.random.key(0), obs, instr, N, 0.0)
    assert greedy.shape == (B, N, 7) and greedy.dtype == jnp.float32
    # Temperature 0: all n samples identical, and the same for any rng.
    np.testing.assert_array_equal(greedy, jnp.broadcast_to(greedy[:, :1], greedy.shape))
    np.testing.assert_array_equal(greedy, sampler.sample(jax.random.key(7), obs, instr, N, 0.0))
    hot = sampler.sample(jax.random.key(0), obs, instr, N, 1.0)
    assert hot.shape == (B, N, 7)
    assert not np.allclose(hot[:, 0], hot[:, 1])  # an untrained policy is near uniform: samples differ
    np.testing.assert_array_equal(hot, sampler.sample(jax.random.key(0), obs, instr, N, 1.0))  # seeded
    assert not np.array_equal(hot, sampler.sample(jax.random.key(1), obs, instr, N, 1.0))


def test_samples_lie_in_the_q01_q99_box(sampler, inputs):
    obs, instr, _ = inputs
    a = np.asarray(sampler.sample(jax.random.key(3), obs, instr, N, 2.0))
    # Bin centres lie strictly inside [-1, 1], so un-normalized dims 0..5 lie inside q01..q99.
    assert np.all(a[..., :6] >= BRIDGE_V2_STATS.q01[:6] - 1e-7)
    assert np.all(a[..., :6] <= BRIDGE_V2_STATS.q99[:6] + 1e-7)
    assert np.all(np.abs(a[..., 6]) < 1.0)  # the gripper keeps its bin-centre value
    bins = np.asarray(sampler.sample_bins(jax.random.key(3), obs, instr, N, 2.0))
    np.testing.assert_allclose(a, actions.unnormalize(actions.bins_to_normalized(bins), BRIDGE_V2_STATS), atol=1e-7)


def test_sampler_under_jit_and_gaussian(sampler, inputs):
    obs, instr, _ = inputs
    gauss = GaussianSampler(base=sampler, num_base=N)
    # One outer jit over both samplers (temperature traced): the base policy traces inside it.
    both = jax.jit(lambda rng, t: (sampler.sample(rng, obs, instr, N, t), gauss.sample(rng, obs, instr, 16, t)))
    greedy, cands = both(jax.random.key(2), 0.0)
    np.testing.assert_allclose(greedy, sampler.sample(jax.random.key(2), obs, instr, N, 0.0), atol=1e-7)
    assert cands.shape == (B, 16, 7)
    assert set(np.unique(np.asarray(cands[..., 6]))) <= {0.0, 1.0}
    assert np.all(np.isfinite(np.asarray(cands)))
    # At temperature 0 the 4 base samples coincide, so the fitted Gaussian collapses onto them.
    np.testing.assert_allclose(cands[..., :6], jnp.broadcast_to(greedy[:, :1, :6], (B, 16, 6)), atol=1e-4)
    _, hot = both(jax.random.key(2), 1.0)
    assert float(jnp.std(hot[..., :6], axis=1).mean()) > 1e-4


def test_state_token_is_used_when_configured(inputs):
    obs, instr, bins = inputs
    model = P.build(dataclasses.replace(P.preset("tiny"), use_state=True, decoder_depth=1))
    a = forward(model, obs["image"], instr, bins, obs["state"])
    b = forward(model, obs["image"], instr, bins, obs["state"] + 1.0)
    assert not np.allclose(a, b, atol=1e-5)
    assert P.count_params(model) > P.count_params(P.build(dataclasses.replace(P.preset("tiny"), decoder_depth=1)))
