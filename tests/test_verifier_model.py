"""The verifier model: shapes, prefix-shared == full-sequence scoring, GQA, LoRA, presets, sharding axes."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from rmjax import actions, sharding
from rmjax.errors import ConfigError
from rmjax.models import lora as lora_lib
from rmjax.models import verifier as V
from rmjax.models.decoder import DecoderConfig
from rmjax.models.lora import TRAINABLE_LORA, FROZEN_UNDER_LORA, LoRAConfig, merge_lora
from rmjax.models.vit import CLIP_MEAN, ViTConfig, preprocess_images

TINY = V.verifier_preset("tiny")
INSTRUCTIONS = ["put the eggplant in the basket", "Open the drawer.",
                "pick up the small green block on the far left side of the table and stack it on the yellow one"]

forward = nnx.jit(lambda m, im, p, a: m(im, p, a))
forward_full = nnx.jit(lambda m, im, p, a: m.score_full(im, p, a))


def _inputs(cfg=TINY, g=3, k=4, seed=0, instructions=INSTRUCTIONS, size=(32, 32)):
    """Images already at the ViT's size (so compiled tests skip the resize), prompts, tokens, raw actions."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (g, *size, 3), dtype=np.uint8)
    raw = rng.uniform(actions.BRIDGE_V2_STATS.q01, actions.BRIDGE_V2_STATS.q99, (g, k, 7))
    tokens = actions.encode(raw, cfg.vocab_size).astype(np.int32)
    prompt = V.prompt_builder(cfg.tokenizer, cfg.vocab_size)(instructions[:g])
    return images, prompt, tokens, raw


def _rel(a, b):
    """max |a - b| / max |b|: relative error on the scale of the outputs."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _sharpen_head(model, scale=50.0):
    """Rewards of a random model are ~1e-2; scale the head so comparisons are made at O(1)."""
    model.head.kernel[...] = model.head.kernel[...] * scale


@pytest.fixture(scope="module")
def tiny():
    model = V.build_verifier(TINY, seed=0)
    _sharpen_head(model)
    return model


def test_shapes_and_dtypes(tiny):
    images, prompt, tokens, _ = _inputs()
    assert prompt.prefix_ids.shape[0] == 3 and prompt.prefix_ids.shape == prompt.prefix_mask.shape
    rewards = forward(tiny, images, prompt, tokens)
    assert rewards.shape == (3, 4) and rewards.dtype == jnp.float32
    assert np.all(np.isfinite(rewards))
    assert float(np.std(np.asarray(rewards))) > 0  # candidates and states are told apart
    # Any image size goes in (padded to square, resized); checked by shape only, nothing compiled.
    odd = np.zeros((3, 40, 48, 3), np.uint8)
    img = nnx.eval_shape(lambda m: m.encode_image(odd), tiny)
    assert img.shape == (3, TINY.vit.num_patches, TINY.decoder.width)
    assert nnx.eval_shape(lambda m: m(odd, prompt, tokens), tiny).shape == (3, 4)


def test_prefix_shared_equals_full_sequences(tiny):
    """The prefix-shared forward (the joint pass) and its two-pass form through the prefix cache
    (`score_cached`) equal running each of the G*K full sequences alone (fp32), with prefixes of
    different instruction lengths padded to one width."""
    images, prompt, tokens, _ = _inputs()
    lengths = prompt.prefix_mask.sum(1)
    assert len(set(lengths.tolist())) == 3 and not prompt.prefix_mask.all()  # real padding in play
    shared = forward(tiny, images, prompt, tokens)
    full = forward_full(tiny, images, prompt, tokens)
    assert _rel(shared, full) <= 1e-5
    assert _rel(nnx.jit(lambda m, *a: m.score_cached(*a))(tiny, images, prompt, tokens), full) <= 1e-5


def test_padding_changes_nothing_and_score(tiny):
    """A state scored on its own through the one-state `score` helper (raw actions in, its prompt
    padded for itself alone) gets the rewards it gets inside a batch padded for a longer one."""
    images, prompt, tokens, raw = _inputs()
    batched = np.asarray(forward(tiny, images, prompt, tokens))
    row = 1  # the shortest instruction: the most padding in the batch
    alone_prompt = V.prompt_builder(TINY.tokenizer, TINY.vocab_size)([INSTRUCTIONS[row]])
    assert (~alone_prompt.prefix_mask).sum() < (~prompt.prefix_mask[row]).sum()
    out = V.score(tiny, images[row], INSTRUCTIONS[row], raw[row])
    assert out.shape == (4,) and out.dtype == np.float32
    assert _rel(out, batched[row]) <= 1e-5


def _with_decoder(cfg, **changes):
    return dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, **changes))


def test_grouped_query_attention_equals_repeated_heads(tiny):
    """GQA (4 query heads over 2 kv heads) == multi-head attention whose k/v weights repeat each kv
    head for the query heads that read it; so the grouping is the `repeat_kv` one."""
    assert TINY.decoder.num_kv_heads == 2 and TINY.decoder.num_heads == 4
    mha = V.build_verifier(_with_decoder(TINY, num_kv_heads=4), seed=1)
    decoder_kv = lambda path, _: path[0] == "decoder" and path[-2:-1] in (("k",), ("v",))  # noqa: E731
    nnx.update(mha, nnx.state(tiny, nnx.Not(decoder_kv)))
    hd, rep = TINY.decoder.hd, 2
    for src, dst in zip(tiny.decoder.layers, mha.decoder.layers):
        for name in ("k", "v"):
            w = getattr(src.attn, name).kernel[...]  # [D, KV * hd]
            expanded = jnp.repeat(w.reshape(w.shape[0], -1, hd), rep, axis=1).reshape(w.shape[0], -1)
            getattr(dst.attn, name).kernel[...] = expanded
    images, prompt, tokens, _ = _inputs()
    assert _rel(forward(mha, images, prompt, tokens), forward(tiny, images, prompt, tokens)) <= 1e-5


def test_fused_attention_path_equals_einsum(tiny):
    """`attention="xla"` (jax.nn.dot_product_attention, the code path "cudnn" takes on a GPU: rows as
    batch, GQA heads, the shared prefix put in front of each row's keys) gives the einsum path's
    rewards and gradients, prefix-shared and full-sequence, with real padding in the prompts."""
    fused = V.build_verifier(dataclasses.replace(TINY, attention="xla"), seed=0)
    nnx.update(fused, nnx.state(tiny))
    images, prompt, tokens, _ = _inputs()
    assert not prompt.prefix_mask.all()
    assert _rel(forward(fused, images, prompt, tokens), forward(tiny, images, prompt, tokens)) <= 1e-5
    assert _rel(forward_full(fused, images, prompt, tokens), forward_full(tiny, images, prompt, tokens)) <= 1e-5
    grad = nnx.jit(nnx.grad(lambda m: m(images, prompt, tokens).sum()))
    got, want = jax.tree.leaves(grad(fused)), jax.tree.leaves(grad(tiny))
    scale = max(float(np.max(np.abs(np.asarray(b)))) for b in want)
    for a, b in zip(got, want):  # some leaves' gradients are ~0 (1e-11): held to the overall scale
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6 * scale)


def test_fused_attention_masks_and_cudnn_padding_change_nothing(monkeypatch):
    """The fused path's encoding of the masks (causal + one padding length per row, or the rows' own
    keys first and a shared causal bias over [own | prefix] with the prefix's padding as a length)
    and the padding the "cudnn" path adds (query and key lengths up to a multiple of 8: JAX's cuDNN
    path refuses odd ones under a gradient, an H100 refused 263 without a bias) give the einsum
    attention's outputs and gradients, with valid-first key padding that differs by row; run here
    through the same code with XLA's implementation. A per-row own mask beside a shared block is
    refused (it has no such encoding)."""
    from rmjax.models.decoder import _fused_attention, attention

    seen, real = [], jax.nn.dot_product_attention
    monkeypatch.setattr(jax.nn, "dot_product_attention", lambda q, k, *a, **kw: (
        seen.append((q.shape[1], k.shape[1])), real(q, k, *a, **kw))[1])

    rng = np.random.default_rng(0)
    g, c, length, kv, r, hd, t = 2, 3, 5, 2, 2, 8, 7
    q = jnp.asarray(rng.normal(size=(g, c, length, kv, r, hd)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(g, c, length, kv, hd)), jnp.float32) for _ in range(2))
    sk, sv = (jnp.asarray(rng.normal(size=(g, t, kv, hd)), jnp.float32) for _ in range(2))
    causal = jnp.tril(jnp.ones((length, length), bool))[None, None]
    own_valid = jnp.arange(length)[None, None] < jnp.asarray([[5, 3, 4], [2, 5, 5]])[..., None]  # [G, C, L]
    smask = jnp.arange(t)[None] < jnp.asarray([[7], [4]])  # valid-first, a different length per group
    weight = jnp.asarray(rng.normal(size=q.shape), jnp.float32)
    cases = [(causal & own_valid[:, :, None, :], None), (causal, (sk, sv, smask))]
    for pad_to in (1, 8):
        for mask, shared in cases:
            def loss(fn):
                def f(q, k, v, sk, sv):
                    sh = None if shared is None else (sk, sv, smask)
                    return jnp.sum(fn(q, k, v, mask, sh) * weight)
                return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3, 4)))  # one compile, not one per op

            want = loss(lambda *a: attention(*a))(q, k, v, sk, sv)
            seen.clear()
            got = loss(lambda *a: _fused_attention(*a, "xla", pad_to=pad_to))(q, k, v, sk, sv)
            assert seen and all(n % pad_to == 0 for lengths in seen for n in lengths), (pad_to, seen)
            assert abs(float(got[0]) - float(want[0])) <= 1e-5 * abs(float(want[0]))
            for a, b in zip(got[1], want[1]):
                assert _rel(a, b) <= 1e-5 if np.any(np.asarray(b)) else not np.any(np.asarray(a))
    with pytest.raises(ValueError, match="one for all rows"):
        _fused_attention(q, k, v, causal & own_valid[:, :, None, :], (sk, sv, smask), "xla")


@pytest.mark.parametrize("attention,remat", [("einsum", False), ("einsum", True), ("xla", False)])
def test_joint_prefix_and_rows_pass_equals_prefill_then_extend(attention, remat):
    """`Decoder.prefill_extend` (each layer's Linear products once over the prefix and candidate
    rows together) gives what the prefill, then the extend over its cache, gives: outputs and
    every parameter's and input's gradient, with prefixes padded differently per group, GQA heads,
    under remat, and through the fused attention's code path."""
    from rmjax.models.decoder import Decoder

    cfg = DecoderConfig(vocab_size=64, width=32, num_layers=3, num_heads=4, num_kv_heads=2, mlp_dim=48)
    with nnx.use_eager_sharding(False):  # no mesh here (as build_verifier)
        dec = Decoder(cfg, remat=remat, attention=attention, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(1)
    g, t, c, length = 2, 9, 3, 4
    x = jnp.asarray(rng.normal(size=(g, t, cfg.width)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(g, c, length, cfg.width)), jnp.float32)
    mask = jnp.arange(t)[None] < jnp.asarray([[9], [6]])  # valid-first
    positions = jnp.broadcast_to(jnp.arange(t), (g, t))
    y_pos = jnp.broadcast_to(mask.sum(1)[:, None, None] + jnp.arange(length), (g, c, length))
    w = jnp.asarray(rng.normal(size=y.shape), jnp.float32)

    def loss(fn):  # the weights w an argument: the joint pass's program serves both checks below
        return nnx.jit(nnx.value_and_grad(lambda m, x, y, w: jnp.sum(fn(m, x, y) * w), argnums=(0, 1, 2)))

    joint = loss(lambda m, x, y: m.prefill_extend(x, positions, mask, y, y_pos))
    got = joint(dec, x, y, w)
    want = loss(lambda m, x, y: m.extend(y, y_pos, m.prefill(x, positions, mask), mask))(dec, x, y, w)
    assert abs(float(got[0]) - float(want[0])) <= 1e-5 * abs(float(want[0]))
    leaves = lambda grads: jax.tree.leaves(grads)  # noqa: E731  (model state, x, y)
    assert len(leaves(got[1])) == len(leaves(want[1])) > 3
    for a, b in zip(leaves(got[1]), leaves(want[1])):  # the token embedding is unused here: zero in both
        assert _rel(a, b) <= 1e-5 if np.any(np.asarray(b)) else not np.any(np.asarray(a))

    # `final`: each row's final token alone, its last layer run on that token only; a loss weighting
    # the final tokens alone has the same value and gradients through the full pass.
    w = w.at[:, :, :-1].set(0)
    got = loss(lambda m, x, y: m.prefill_extend(x, positions, mask, y, y_pos, final=True)[:, :, None])(dec, x, y, w)
    want = joint(dec, x, y, w)
    assert abs(float(got[0]) - float(want[0])) <= 1e-5 * abs(float(want[0]))
    for a, b in zip(leaves(got[1]), leaves(want[1])):
        assert _rel(a, b) <= 1e-5 if np.any(np.asarray(b)) else not np.any(np.asarray(a))


def _shared_inputs(g=2, c=4, length=5, kv=2, r=2, hd=8, t=7, seed=0):
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.normal(size=(g, c, length, kv, r, hd)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(g, c, length, kv, hd)), jnp.float32) for _ in range(2))
    sk, sv = (jnp.asarray(rng.normal(size=(g, t, kv, hd)), jnp.float32) for _ in range(2))
    smask = jnp.arange(t)[None] < jnp.asarray([[t], [t - 3]])[:g]  # valid-first, a different length per group
    causal = jnp.tril(jnp.ones((length, length), bool))[None, None]
    return q, k, v, causal, (sk, sv, smask), jnp.asarray(rng.normal(size=q.shape), jnp.float32)


def test_packed_shared_attention_equals_einsum_at_every_pack():
    """Packing p of a group's C rows into one query sequence over [their own keys | the prefix]
    with a block-diagonal causal bias (`_shared_packed`) gives the einsum attention's outputs and
    gradients for every p (1: each row its own copy of the prefix; C: nothing copied; a p not
    dividing C: the last sequence filled up with zero rows), with the prefix's padding differing
    by group, with the cuDNN path's padding to 8, and with one bias for all heads (the variant
    `bench_latency.time_packing` tries on a GPU)."""
    from rmjax.models.decoder import _shared_packed, attention

    cases = [(4, (p, 1, True)) for p in (1, 2, 4)] + [(4, (2, 8, True)), (4, (4, 8, False)), (4, (1, 1, False))]
    cases += [(5, (p, 1, True)) for p in (2, 4)] + [(5, (4, 8, False))]
    for c, (pack, pad_to, per_head) in cases:
        q, k, v, causal, (sk, sv, smask), weight = _shared_inputs(c=c)

        def loss(fn):
            return jax.jit(jax.value_and_grad(
                lambda q, k, v, sk, sv: jnp.sum(fn(q, k, v, causal, (sk, sv, smask)) * weight), argnums=(0, 1, 2, 3, 4)))

        want = loss(attention)(q, k, v, sk, sv)
        got = loss(lambda *a: _shared_packed(*a, "xla", pad_to, pack, per_head))(q, k, v, sk, sv)
        assert abs(float(got[0]) - float(want[0])) <= 1e-5 * abs(float(want[0])), (c, pack, pad_to, per_head)
        for a, b in zip(got[1], want[1]):
            assert _rel(a, b) <= 1e-5, (c, pack, pad_to, per_head)


def test_fused_attention_packs_rows_as_pack_size_picks_for_scoring_and_as_train_pack_says_under_a_gradient(monkeypatch):
    """Where no gradient is taken (scoring) the fused attention packs as many rows as `pack_size`
    picks, so no key tensor holds a copy of the prefix per row; under a gradient it packs
    `TRAIN_PACK` rows (8, at most C), or another `TRAIN_PACK` (1: unpacked), forward and backward,
    and the gradient is still einsum's. `pack_size` by hand, in
    bytes per group (C/p (pL + T) (4 kv hd 2 + pL H (2 + 4 hd / 300))): at the llava-7b scoring
    shape, 16 candidates, L 33, T 636, 32 heads of 128: p = 16 costs 1,164 x 95,396 = 111 M
    against 16 x 669 x 36,682 = 393 M for p = 1; with a long suffix over a short prefix (C 4, L 64,
    T 8) packing loses: p = 1 costs 4 x 72 x 40,359 = 11.6 M, p = 4 264 x 63,133 = 16.7 M."""
    from rmjax.models import decoder

    assert decoder.pack_size(16, 33, 636, 32, 32, 128) == 16
    assert decoder.pack_size(127, 33, 636, 32, 32, 128) == 16  # a prime count packs as the next even one
    assert decoder.pack_size(4, 64, 8, 32, 32, 128) == 1
    q, k, v, causal, shared, weight = _shared_inputs(c=8, length=3, t=40)
    g, c, length, kv, _, hd = q.shape
    t = shared[0].shape[1]
    pick = decoder.pack_size(c, length, t, kv, q.shape[3] * q.shape[4], hd, 4)
    assert pick > 1
    packs, real = [], decoder._shared_packed
    monkeypatch.setattr(decoder, "_shared_packed", lambda *a: packs.append(a[-1] if len(a) == 8 else 1) or real(*a))
    forward = jax.make_jaxpr(lambda *a: decoder.attention(*a, impl="xla"))(q, k, v, causal, shared)
    assert packs == [pick]
    shapes = {tuple(x.aval.shape) for e in forward.jaxpr.eqns for x in e.outvars}
    assert (g * c, length + t, kv, hd) not in shapes and (g, c, t, kv, hd) not in shapes
    assert _rel(decoder.attention(q, k, v, causal, shared, "xla"), decoder.attention(q, k, v, causal, shared)) <= 1e-5

    packs.clear()
    grad = lambda impl: jax.grad(lambda q, sk: jnp.sum(decoder.attention(  # noqa: E731
        q, k, v, causal, (sk, *shared[1:]), impl) * weight), argnums=(0, 1))(q, shared[0])
    got, want = grad("xla"), grad("einsum")
    assert decoder.TRAIN_PACK == 8 and packs == [c]  # C = 8: the whole group one sequence
    assert all(_rel(a, b) <= 1e-5 for a, b in zip(got, want))
    # Another training pack (what `bench_suite --train-pack` times), here unpacked: the same gradient.
    # (`test_packed_shared_attention_equals_einsum_at_every_pack` holds every pack's gradient.)
    packs.clear()
    monkeypatch.setattr(decoder, "TRAIN_PACK", 1)
    assert all(_rel(a, b) <= 1e-5 for a, b in zip(grad("xla"), want)) and packs == [1]


def _softmax_attention(q, k, v, mask, shared):
    """Reference for `decoder.attention`: one softmax over the concatenated [shared | own] scores,
    differentiated by autodiff."""
    f32 = jnp.float32
    scores = [jnp.where(mask[:, :, None, None], jnp.einsum("gclnrd,gcsnd->gcnrls", q, k, preferred_element_type=f32),
                        -jnp.inf)]
    values = [jnp.broadcast_to(v, v.shape)]
    if shared is not None:
        sk, sv, smask = shared
        pre = jnp.einsum("gclnrd,gsnd->gcnrls", q, sk, preferred_element_type=f32)
        scores.insert(0, jnp.where(smask[:, None, None, None, None, :], pre, -jnp.inf))
        values.insert(0, jnp.broadcast_to(sv[:, None], (sv.shape[0], q.shape[1], *sv.shape[1:])))
    w = jax.nn.softmax(jnp.concatenate(scores, -1) / np.sqrt(q.shape[-1]), axis=-1)
    return jnp.einsum("gcnrls,gcsnd->gclnrd", w, jnp.concatenate(values, 2).astype(f32))


def test_einsum_attention_gradient_equals_autodiff_of_softmax():
    """The einsum attention's hand-written backward (scores recomputed, only the softmax max and
    sum kept) gives autodiff's gradients of a plain concatenated softmax, for q, k, v and the shared
    block, in fp32 to rounding and in bf16 to bf16 rounding; and in bf16 no matmul of its backward
    takes an fp32 operand (what autodiff of the forward would run)."""
    from rmjax.models.decoder import attention

    rng = np.random.default_rng(1)
    g, c, length, kv, r, hd, t = 2, 3, 5, 2, 2, 8, 7
    mask = jnp.tril(jnp.ones((length, length), bool))[None, None]
    smask = jnp.asarray(rng.random((g, t)) > 0.3).at[:, 0].set(True)
    weight = jnp.asarray(rng.normal(size=(g, c, length, kv, r, hd)), jnp.float32)
    for dtype, tol in ((jnp.float32, 1e-5), (jnp.bfloat16, 2e-2)):
        q = jnp.asarray(rng.normal(size=(g, c, length, kv, r, hd)), dtype)
        k, v = (jnp.asarray(rng.normal(size=(g, c, length, kv, hd)), dtype) for _ in range(2))
        sk, sv = (jnp.asarray(rng.normal(size=(g, t, kv, hd)), dtype) for _ in range(2))
        for with_shared in (False, True):
            def loss(fn):
                def f(q, k, v, sk, sv):
                    out = fn(q, k, v, mask, (sk, sv, smask) if with_shared else None)
                    return jnp.sum(out.astype(jnp.float32) * weight)
                return jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3, 4)))

            (got_v, got), (want_v, want) = loss(attention)(q, k, v, sk, sv), loss(_softmax_attention)(q, k, v, sk, sv)
            assert abs(float(got_v) - float(want_v)) <= tol * abs(float(want_v))
            for name, a, b in zip("q k v shared_k shared_v".split(), got, want):
                assert a.dtype == dtype, name
                if not with_shared and name.startswith("shared"):
                    assert not np.any(np.asarray(a, np.float32)), name
                    continue
                assert _rel(a, b) <= tol, (dtype, with_shared, name, _rel(a, b))
    assert _dot_operand_types(loss(attention).lower(q, k, v, sk, sv).as_text()) == {"bf16"}


def test_einsum_attention_backward_recomputes_after_its_own_cotangent():
    """Each einsum attention's backward passes its residuals through one optimization barrier with
    its own cotangent, so XLA can neither merge the recomputed scores with the forward's (CSE) nor
    hoist every layer's recompute into one fusion ahead of the backward (session 31's 10.6 ms
    kernel on an H200). Two chained calls: two barriers, each holding that call's cotangent."""
    from rmjax.models.decoder import attention

    g, c, length, kv, r, hd = 1, 2, 4, 1, 2, 8
    mask = jnp.tril(jnp.ones((length, length), bool))[None, None]
    x = jnp.ones((g, c, length, kv, r, hd), jnp.bfloat16)
    kk = jnp.ones((g, c, length, kv, hd), jnp.bfloat16)

    def f(q):
        h = attention(q, kk, kk, mask)
        return attention(h * 0.5, kk, kk, mask).astype(jnp.float32).sum()

    jaxpr = jax.make_jaxpr(jax.grad(f))(x).jaxpr
    barriers = [e for e in _all_eqns(jaxpr) if e.primitive.name == "optimization_barrier"]
    assert len(barriers) == 2
    # The cotangent is the barrier's last operand: [G, C, L, KV, R, hd], the output's shape.
    assert all(b.invars[-1].aval.shape == x.shape for b in barriers)
    # The program before the barrier, which the benchmark times beside this one: none, the same
    # gradient, and the decoder's own attention back in place afterwards.
    from experiments.bench_train import einsum_backward_without_barrier
    from rmjax.models import decoder

    want, current = jax.grad(f)(x), decoder._einsum_attention
    with einsum_backward_without_barrier():
        earlier = jax.make_jaxpr(jax.grad(f))(x).jaxpr
        got = jax.grad(f)(x)
    assert not [e for e in _all_eqns(earlier) if e.primitive.name == "optimization_barrier"]
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(want, np.float32))
    assert decoder._einsum_attention is current


def _all_eqns(jaxpr):
    """Every equation of a jaxpr and of the jaxprs inside its equations (custom_vjp, pjit)."""
    for e in jaxpr.eqns:
        yield e
        for p in e.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    yield from _all_eqns(getattr(inner, "jaxpr", inner))


def _dot_operand_types(hlo: str) -> set:
    """Element types of every matmul operand in StableHLO text."""
    import re

    types = set()
    for line in hlo.splitlines():
        if "dot_general" in line:
            operands = re.search(r": \((tensor<[^>]*>), (tensor<[^>]*>)\)", line)
            types |= {x.rsplit("x", 1)[-1].rstrip(">") for x in operands.groups()}
    return types


def test_attention_choice_is_validated():
    with pytest.raises(ConfigError, match="attention must be one of"):
        dataclasses.replace(TINY, attention="flash")
    with pytest.raises(ConfigError, match="needs dtype bfloat16"):
        dataclasses.replace(TINY, attention="cudnn")
    assert V.VerifierConfig.from_dict({k: v for k, v in TINY.to_dict().items() if k != "attention"}) == TINY


LORA_TINY = dataclasses.replace(TINY, lora=LoRAConfig(rank=4, alpha=8.0))


def test_lora_starts_at_base_and_merges_exactly():
    model = V.build_verifier(LORA_TINY, seed=3)
    _sharpen_head(model)
    n_lora = V.count_params(model, lora_lib.LoRAParam)
    d, m, r = TINY.decoder.width, TINY.decoder.mlp_dim, 4
    kv = TINY.decoder.num_kv_heads * TINY.decoder.hd
    per_layer = r * ((d + d) * 2 + (d + kv) * 2 + (d + m) * 3)
    assert n_lora == TINY.decoder.num_layers * per_layer
    images, prompt, tokens, _ = _inputs()
    adapted = forward(model, images, prompt, tokens)

    # B = 0: the merged model (plain kernels W + s A B = W) computes what the adapted one does.
    base = merge_lora(model)
    assert base.cfg.lora is None and model.cfg.lora is not None  # the original is untouched
    assert V.count_params(base, lora_lib.LoRAParam) == 0
    fresh = V.abstract_verifier(dataclasses.replace(LORA_TINY, lora=None))
    same_tree = jax.tree.map(lambda a, b: a.shape == b.shape, nnx.state(base, nnx.Param), nnx.state(fresh, nnx.Param))
    assert all(jax.tree.leaves(same_tree))
    np.testing.assert_array_equal(np.asarray(forward(base, images, prompt, tokens)), np.asarray(adapted))

    # Non-zero adapters: merged == unmerged.
    rng = np.random.default_rng(0)
    for _, layer in model.iter_modules():
        if isinstance(layer, lora_lib.LoRALinear):
            layer.lora_b[...] = jnp.asarray(rng.normal(0, 0.05, layer.lora_b.shape), jnp.float32)
    unmerged = forward(model, images, prompt, tokens)
    assert _rel(unmerged, adapted) > 1e-3  # the adapters now matter
    merged = merge_lora(model)
    assert _rel(forward(merged, images, prompt, tokens), unmerged) <= 1e-5
    np.testing.assert_array_equal(np.asarray(forward(model, images, prompt, tokens)), np.asarray(unmerged))


def test_lora_training_leaves_base_untouched():
    """With the trainer's filter, gradients and updates reach only the adapters and the reward head,
    and the prefix-shared path's gradients equal the full-sequence path's."""
    model = V.build_verifier(LORA_TINY, seed=4)
    images, prompt, tokens, _ = _inputs(g=2, k=2)
    frozen_before = jax.tree.map(np.asarray, nnx.state(model, FROZEN_UNDER_LORA))
    lora_before = jax.tree.map(np.asarray, nnx.state(model, TRAINABLE_LORA))
    optimizer = nnx.Optimizer(model, optax.adam(1e-2), wrt=TRAINABLE_LORA)

    def pair_loss(rewards):
        return -jnp.mean(jax.nn.log_sigmoid(rewards[:, 0] - rewards[:, 1]))

    @nnx.jit
    def step(m, opt):  # one compile for both paths' gradients
        diff = nnx.DiffState(0, TRAINABLE_LORA)
        grads = nnx.grad(lambda mm: pair_loss(mm(images, prompt, tokens)), argnums=diff)(m)
        grads_full = nnx.grad(lambda mm: pair_loss(mm.score_full(images, prompt, tokens)), argnums=diff)(m)
        opt.update(m, grads)
        return grads, grads_full

    grads, grads_full = step(model, optimizer)
    # Training backpropagates through the KV cache: its gradients are the full-sequence ones.
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(grads_full)):
        scale = float(np.abs(b).max())
        if scale > 1e-8:  # A (while B = 0) and the head bias have exactly zero gradient
            assert float(np.abs(np.asarray(a) - np.asarray(b)).max()) <= 1e-4 * scale
    grad_types = {type(v) for v in jax.tree.leaves(grads, is_leaf=lambda x: isinstance(x, nnx.Variable))}
    assert grad_types <= {lora_lib.LoRAParam, lora_lib.HeadParam}, grad_types
    step(model, optimizer)
    frozen_after = jax.tree.map(np.asarray, nnx.state(model, FROZEN_UNDER_LORA))
    for a, b in zip(jax.tree.leaves(frozen_before), jax.tree.leaves(frozen_after)):
        np.testing.assert_array_equal(a, b)  # bitwise: never updated
    lora_after = jax.tree.map(np.asarray, nnx.state(model, TRAINABLE_LORA))
    moved = {jax.tree_util.keystr(path): not np.array_equal(a, b) for (path, a), b in
             zip(jax.tree.leaves_with_path(lora_before), jax.tree.leaves(lora_after))}
    # Every adapter moved (A once B is off zero) and the head kernel; the head bias cancels in a
    # pairwise loss, so its gradient is exactly zero.
    assert all(v for k, v in moved.items() if "bias" not in k), moved
    assert lora_lib.trainable_filter(None) is nnx.Param and lora_lib.trainable_filter(LORA_TINY.lora) is TRAINABLE_LORA


def test_bf16_compute_and_remat():
    """bf16 compute keeps fp32 master weights and tracks fp32; remat puts each block under a
    checkpoint in the gradient (JAX guarantees the values; checked by tracing, nothing compiled)."""
    images, prompt, tokens, _ = _inputs()
    ref = V.build_verifier(TINY, seed=0)
    _sharpen_head(ref)
    bf16 = V.build_verifier(dataclasses.replace(TINY, dtype="bfloat16"), seed=0)
    nnx.update(bf16, nnx.state(ref))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(nnx.state(bf16, nnx.Param)))
    assert _rel(forward(bf16, images, prompt, tokens), forward(ref, images, prompt, tokens)) < 0.1

    def grad_jaxpr(cfg):
        graphdef, state = nnx.split(V.abstract_verifier(cfg))
        loss = lambda st: jnp.sum(nnx.merge(graphdef, st)(images, prompt, tokens) ** 2)  # noqa: E731
        return str(jax.make_jaxpr(jax.grad(loss))(state))

    n_blocks = TINY.vit.num_used_layers + TINY.decoder.num_layers
    assert grad_jaxpr(dataclasses.replace(TINY, remat=True)).count("remat2[") >= n_blocks


# ---------------------------------------------------------------------------------------------
# Presets and parameter counts (abstract: nothing is allocated)


def _llava_7b_hand_count() -> tuple[int, int]:
    """LLaVA-1.5-7B as built here, from the published dimensions (not from our config objects).

    Vision: CLIP ViT-L/14-336, 23 of its 24 blocks (LLaVA reads the penultimate hidden state; the
    last block and the post-layernorm are never used). Decoder: LLaMA-7B without its LM head.
    """
    w, mlp, layers_used = 1024, 4096, 23
    vit_block = 4 * (w * w + w) + 2 * (2 * w) + (w * mlp + mlp) + (mlp * w + w)  # q k v o, 2 LNs, fc1 fc2
    vit = 14 * 14 * 3 * w + w + 577 * w + 2 * w + layers_used * vit_block  # patch, class, positions, ln_pre
    assert vit + vit_block + 2 * w == 303_507_456  # the full CLIP-L/336 vision tower, as published
    d, ff, vocab, n_layers = 4096, 11008, 32000, 32
    projector = (1024 * d + d) + (d * d + d)
    llama_block = 4 * d * d + 3 * d * ff + 2 * d  # q k v o, gate up down, 2 RMSNorms
    llama = vocab * d + n_layers * llama_block + d  # embeddings, blocks, final norm
    assert llama + vocab * d == 6_738_415_616  # LLaMA-7B with its LM head, as published
    head = d + 1
    r = 512
    lora = n_layers * r * (4 * (d + d) + 2 * (d + ff) + (ff + d))
    return vit + projector + llama + head, lora


def test_llava_7b_parameter_count():
    cfg = V.verifier_preset("llava-7b")
    model = V.abstract_verifier(cfg)
    base = V.count_params(model, FROZEN_UNDER_LORA) + V.count_params(model, lora_lib.HeadParam)
    adapters = V.count_params(model, lora_lib.LoRAParam)
    want_base, want_lora = _llava_7b_hand_count()
    print(f"\nllava-7b: {base:,} base parameters (hand formula {want_base:,}), "
          f"{adapters:,} LoRA r=512 parameters (hand formula {want_lora:,})")
    assert base == want_base and adapters == want_lora
    assert V.count_params(model) == base + adapters
    assert cfg.vit.num_positions == 577 and cfg.vit.num_tokens == 576


@pytest.mark.parametrize("name,low,high", [("tiny", 1e5, 1e6), ("small", 0.8e8, 1.3e8), ("1b", 0.9e9, 1.3e9)])
def test_preset_sizes(name, low, high):
    n = V.count_params(V.abstract_verifier(V.verifier_preset(name)))
    print(f"\n{name}: {n:,} parameters")
    assert low <= n <= high


def test_every_parameter_has_logical_axes():
    """Each parameter names one logical axis per dim, all from rmjax.sharding's table, and the
    tiny model places on an 8-device (data, fsdp, tensor) mesh."""
    model = V.abstract_verifier(dataclasses.replace(TINY, lora=LoRAConfig(rank=4, alpha=8.0)))
    state = nnx.state(model, nnx.Param)
    specs = nnx.get_partition_spec(state)
    for (path, spec), leaf in zip(jax.tree.leaves_with_path(specs, is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec)),
                                  jax.tree.leaves(state)):
        assert isinstance(spec, jax.sharding.PartitionSpec) and len(spec) == leaf.ndim, (path, spec)
        assert all(name in sharding.LOGICAL_RULES for name in spec), (path, spec)
    if len(jax.devices()) == 8:
        mesh = sharding.make_mesh(data=2, fsdp=2, tensor=2)
        shardings = sharding.state_shardings(state, mesh)
        assert len(jax.tree.leaves(shardings)) == len(jax.tree.leaves(state))


# ---------------------------------------------------------------------------------------------
# Configs and preprocessing


@pytest.mark.parametrize("make,match", [
    (lambda: V.verifier_preset("nope"), "unknown verifier preset"),
    (lambda: _with_decoder(TINY, vocab_size=512), "too small for the byte tokenizer"),
    (lambda: DecoderConfig(width=64, num_heads=4, num_kv_heads=3), "num_kv_heads"),
    (lambda: ViTConfig(num_layers=4, select_layer=-6), "select_layer"),
    (lambda: ViTConfig(image_size=30, patch_size=8), "multiple of patch_size"),
    (lambda: LoRAConfig(rank=8, targets=("q", "lm_head")), "targets"),
    (lambda: dataclasses.replace(TINY, dtype="float16"), "dtype"),
])
def test_config_errors(make, match):
    with pytest.raises(ConfigError, match=match):
        make()


def test_config_round_trip_and_layers():
    for name in V.PRESETS:
        cfg = V.verifier_preset(name)
        assert V.VerifierConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert ViTConfig(num_layers=24, select_layer=-2).num_used_layers == 23
    assert ViTConfig(num_layers=24, select_layer=-1).num_used_layers == 24
    assert ViTConfig(num_layers=24, select_layer=5).num_used_layers == 5
    with pytest.raises(ConfigError, match="verifier config"):
        V.VerifierConfig.from_dict({"vit": {"widht": 3}})


def test_preprocess_images():
    mean_colour = np.broadcast_to(np.round(np.asarray(CLIP_MEAN) * 255), (2, 20, 30, 3)).astype(np.uint8)
    out = np.asarray(preprocess_images(mean_colour, 32))
    assert out.shape == (2, 32, 32, 3) and out.dtype == np.float32
    assert np.abs(out).max() < 0.02  # the mean colour (and the square padding) normalize to ~0
    white = np.full((1, 32, 32, 3), 255, np.uint8)
    np.testing.assert_allclose(np.asarray(preprocess_images(white, 32))[0, 0, 0],
                               (1 - np.asarray(CLIP_MEAN)) / np.asarray([0.26862954, 0.26130258, 0.27577711]),
                               rtol=1e-6)
