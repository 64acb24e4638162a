"""LLaMA-style decoder (RMSNorm, rotary embeddings, SwiGLU, causal grouped-query attention), no LM head.

    embeddings [G, T, D] ── L x { x + attn(rms(x)); x + down(silu(gate(rms(x))) * up(rms(x))) } ── rms

No projection has a bias (LLaMA). Rotary embeddings use LLaMA's "rotate half" layout (the one in
Hugging Face checkpoints). With `num_kv_heads < num_heads`, query head `h` reads key/value head
`h // (num_heads / num_kv_heads)`, as Hugging Face's `repeat_kv` does.

Every layer runs on 4-D activations `[G, C, L, D]`: G groups, C rows per group, L tokens. A row
attends causally to its own L tokens and, optionally, to a block of keys/values *shared* by all C
rows of its group. That one shape serves all three uses:

- prefill of a shared prefix: `C = 1`, no shared block; the keys/values are kept as the cache;
- the K candidates of a group: `C = K` suffixes, the group's prefix cache as the shared block, so
  the einsum attention never copies the prefix K times (its shared einsum broadcasts over C),
  the fused one copies it K / p times, p rows packed a query sequence (`_shared_packed`);
- a plain batch of full sequences: `C = 1`, no shared block.

Softmax, norms and rotary phases are computed in fp32 whatever the compute dtype.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rmjax.errors import ConfigError
from rmjax.models.lora import LoRAConfig, maybe_lora

_INIT = nnx.initializers.normal(0.02)
_MASKED = -1e30  # finite, so a fully masked row gives a uniform softmax instead of NaN

Cache = list  # per layer: (k [G, T, KV, hd], v [G, T, KV, hd]), rotary already applied to k


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """Shape of the decoder. `head_dim` None means `width // num_heads` (LLaMA)."""

    vocab_size: int = 32000
    width: int = 4096
    num_layers: int = 32
    num_heads: int = 32
    num_kv_heads: int = 32
    mlp_dim: int = 11008
    head_dim: int | None = None
    rms_eps: float = 1e-5
    rope_theta: float = 10000.0

    def __post_init__(self):
        for name in ("vocab_size", "width", "num_layers", "num_heads", "num_kv_heads", "mlp_dim"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"decoder config: {name} must be a positive integer, got {value!r}")
        if self.head_dim is None and self.width % self.num_heads:
            raise ConfigError(f"decoder config: width {self.width} is not a multiple of num_heads {self.num_heads} "
                              f"(or set head_dim)")
        if self.head_dim is not None and (not isinstance(self.head_dim, int) or self.head_dim < 1):
            raise ConfigError(f"decoder config: head_dim must be a positive integer or None, got {self.head_dim!r}")
        if self.num_heads % self.num_kv_heads:
            raise ConfigError(f"decoder config: num_heads {self.num_heads} is not a multiple of "
                              f"num_kv_heads {self.num_kv_heads} (grouped-query attention)")
        if self.hd % 2:
            raise ConfigError(f"decoder config: head_dim {self.hd} must be even for rotary embeddings")
        if not self.rms_eps > 0 or not self.rope_theta > 0:
            raise ConfigError(f"decoder config: rms_eps and rope_theta must be > 0, got {self.rms_eps!r}, "
                              f"{self.rope_theta!r}")

    @property
    def hd(self) -> int:
        """Per-head dimension."""
        return self.head_dim if self.head_dim is not None else self.width // self.num_heads


def _linear(d_in: int, d_out: int, axes: tuple[str, str], *, dtype, param_dtype, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(d_in, d_out, use_bias=False, dtype=dtype, param_dtype=param_dtype,
                      kernel_init=nnx.with_partitioning(_INIT, axes), rngs=rngs)


class RMSNorm(nnx.Module):
    """`x / rms(x) * scale`, normalized in fp32 and cast back before the scale (as LLaMA does)."""

    def __init__(self, dim: int, eps: float, *, param_dtype=jnp.float32):
        self.eps = float(eps)
        self.scale = nnx.Param(jnp.ones((dim,), param_dtype), out_sharding=("norm",))

    def __call__(self, x):
        x32 = x.astype(jnp.float32)
        y = (x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)).astype(x.dtype)
        return y * self.scale[...].astype(x.dtype)


def rotary(x, positions, theta: float):
    """Rotary embedding, LLaMA's rotate-half layout: `x [..., L, H, hd]`, `positions [..., L]` int."""
    hd = x.shape[-1]
    inv_freq = 1.0 / (theta ** (np.arange(0, hd, 2, dtype=np.float32) / hd))  # [hd/2]
    angles = positions.astype(jnp.float32)[..., None] * inv_freq  # [..., L, hd/2]
    angles = jnp.concatenate([angles, angles], axis=-1)[..., None, :]  # [..., L, 1, hd]
    x32 = x.astype(jnp.float32)
    half = hd // 2
    rotated = jnp.concatenate([-x32[..., half:], x32[..., :half]], axis=-1)
    return (x32 * jnp.cos(angles) + rotated * jnp.sin(angles)).astype(x.dtype)


ATTENTION = ("einsum", "xla", "cudnn")


def check_attention_name(name: str | None, what: str = "--attention") -> None:
    """A `ConfigError` naming `what` unless `name` is one of ATTENTION (or None: left as it is)."""
    if name is not None and name not in ATTENTION:
        raise ConfigError(f"{what} must be one of {', '.join(ATTENTION)}, got {name!r}")


def attention(q, k, v, mask, shared=None, impl: str = "einsum"):
    """Causal attention of rows over their own keys and, optionally, a block shared by their group.

    q     [G, C, L, KV, R, hd]  queries, heads grouped by the key/value head they read (R = H / KV)
    k, v  [G, C, L, KV, hd]     the rows' own keys and values
    mask  bool, broadcasts to [G, C, L, L]: True where query l may read own key s
    shared: None or (k [G, T, KV, hd], v [G, T, KV, hd], mask bool [G, T]), keys every row of
        group g reads in addition (before its own, in one softmax)
    impl: "einsum" (the scores materialized, fp32 softmax; `_einsum_attention`), or
        `jax.nn.dot_product_attention` with implementation "xla" or "cudnn" (fused flash attention
        on NVIDIA GPUs: the [L, L] scores are never stored, which is what bounds memory in
        training). Every one computes the same function, the fused ones for valid-first key
        masks (real keys, then padding), the layout `Verifier` gives its prefixes.
    returns [G, C, L, KV, R, hd]
    """
    if impl != "einsum":
        return _fused_attention(q, k, v, mask, shared, impl)
    return _einsum_attention(q, k, v, mask, shared)


def _scores(q, k, mask, shared):
    """Scaled, masked fp32 scores of each key block: own [G, C, KV, R, L, L], shared
    [G, C, KV, R, L, T] (None without a shared block). The shared einsum broadcasts over C."""
    scale = q.shape[-1] ** -0.5
    own = jnp.einsum("gclnrd,gcsnd->gcnrls", q, k, preferred_element_type=jnp.float32) * scale
    own = jnp.where(mask[:, :, None, None], own, _MASKED)
    if shared is None:
        return own, None
    sk, _, smask = shared
    pre = jnp.einsum("gclnrd,gsnd->gcnrls", q, sk, preferred_element_type=jnp.float32) * scale
    return own, jnp.where(smask[:, None, None, None, None, :], pre, _MASKED)


def _attend(q, k, v, mask, shared):
    """(out [G, C, L, KV, R, hd], softmax max and sum [G, C, KV, R, L, 1]): one softmax over both
    key blocks, taken block by block (no [.., T + L] concatenation is ever built)."""
    own, pre = _scores(q, k, mask, shared)
    m = own.max(-1, keepdims=True)
    if pre is not None:
        m = jnp.maximum(m, pre.max(-1, keepdims=True))
    total = jnp.exp(own - m).sum(-1, keepdims=True)
    if pre is not None:
        total = total + jnp.exp(pre - m).sum(-1, keepdims=True)
    weights = lambda s: (jnp.exp(s - m) / total).astype(v.dtype)  # noqa: E731
    out = jnp.einsum("gcnrls,gcsnd->gclnrd", weights(own), v)
    if pre is not None:
        out = out + jnp.einsum("gcnrls,gsnd->gclnrd", weights(pre), shared[1])
    return out, (m, total)


@jax.custom_vjp
def _einsum_attention(q, k, v, mask, shared):
    """`attention` with the scores materialized. Its gradient is written out rather than left to
    autodiff, which would keep the fp32 softmax output for the backward pass and run the score
    gradients as fp32 x fp32 matmuls (the cotangent of an fp32-accumulated bf16 einsum is fp32).
    Here the backward recomputes the scores from q and k (one more matmul), keeps only the
    softmax max and sum ([.., L, 1]), and multiplies the score gradient in the compute dtype with
    fp32 accumulation, as flash attention does. With fp32 compute it equals autodiff to rounding."""
    return _attend(q, k, v, mask, shared)[0]


def _einsum_attention_fwd(q, k, v, mask, shared):
    out, (m, total) = _attend(q, k, v, mask, shared)
    return out, (q, k, v, mask, shared, out, m, total)


def _einsum_attention_bwd(res, dout):
    # Without the barrier XLA's CSE merges the recomputed scores in `_einsum_backward` with the
    # forward's (the same einsum of the same q and k), so every layer's fp32 scores stay live until
    # the backward, and the probabilities, which then read nothing of `dout`, are hoisted out of all
    # layers into one multi-output fusion: on an H200, 10.6 ms a step of the `1b` model's ~102 ms
    # (BENCHMARKS.md, session 31). Tied to this layer's cotangent, the recompute runs when its
    # layer's backward does.
    return _einsum_backward(*jax.lax.optimization_barrier((res, dout)))


def _einsum_backward(res, dout):
    """The einsum attention's gradients from its forward's residuals and the output's cotangent
    `dout [G, C, L, KV, R, hd]`: the scores recomputed, the softmax from the kept max and sum."""
    q, k, v, mask, shared, out, m, total = res
    f32, scale = jnp.float32, q.shape[-1] ** -0.5
    own, pre = _scores(q, k, mask, shared)
    # sum_s p_ls dp_ls = dout_l . out_l (the softmax backward's row term, without the [L, S] product)
    delta = jnp.moveaxis((dout.astype(f32) * out.astype(f32)).sum(-1), 2, -1)[..., None]

    def block(s, values, spec):
        """(p in v's dtype, d(raw q.k) in q's dtype) of one key block."""
        p = jnp.exp(s - m) / total  # 0 where masked
        dp = jnp.einsum(spec, dout, values, preferred_element_type=f32)
        return p.astype(v.dtype), (p * (dp - delta) * scale).astype(q.dtype)

    p, ds = block(own, v, "gclnrd,gcsnd->gcnrls")
    mm = lambda spec, a, b: jnp.einsum(spec, a, b, preferred_element_type=f32)  # noqa: E731
    dq = mm("gcnrls,gcsnd->gclnrd", ds, k)
    dk = mm("gcnrls,gclnrd->gcsnd", ds, q)
    dv = mm("gcnrls,gclnrd->gcsnd", p, dout)
    dshared = None
    if shared is not None:
        sk, sv, _ = shared
        p, ds = block(pre, sv, "gclnrd,gsnd->gcnrls")
        dq = dq + mm("gcnrls,gsnd->gclnrd", ds, sk)
        dshared = (mm("gcnrls,gclnrd->gsnd", ds, q).astype(sk.dtype), mm("gcnrls,gclnrd->gsnd", p, dout).astype(sv.dtype),
                   None)
    return dq.astype(q.dtype), dk.astype(k.dtype), dv.astype(v.dtype), None, dshared


_einsum_attention.defvjp(_einsum_attention_fwd, _einsum_attention_bwd)


_BIAS_MASKED = -(2.0 ** 41)  # what JAX's own mask-to-bias uses for bf16 (cuDNN mishandles -inf - -inf)


def _fused_attention(q, k, v, mask, shared, impl: str, pad_to: int | None = None):
    """`attention` through `jax.nn.dot_product_attention` ("xla", or "cudnn": flash attention),
    with the masks in the forms cuDNN takes natively, heads in its [B, L, H, hd] layout (head
    h = kv * R + r reads key/value head kv, as its GQA does).

    Key masks must be valid-first (each row's real keys, then its padding; `Verifier` lays its
    prefixes out so): they are read as one length per row.
    - No shared block (prefill, full sequences): rows are the batch; `mask` is causal & key-valid
      and goes in as cuDNN's causal + padding masks (`is_causal`, `key_value_seq_lengths`), no bias.
      Lengths are padded as below: JAX's cuDNN path takes only even lengths under a gradient even
      without a bias (its backward sees a placeholder bias; an H100 refused 263 and 643).
    - A shared block (the K candidates over their group's prefix): `mask` (causality among a
      row's own keys, the same for every row: leading dims 1) goes in as an additive bias shared
      by the batch, the prefix's padding as one padding length per batch entry, with rows packed
      into query sequences (`_shared_packed`): as many rows a sequence as `pack_size` finds
      fastest where no gradient is taken (scoring), `TRAIN_PACK` under differentiation (training); see
      `_shared_block`. cuDNN with a bias in training takes only even lengths (an H100 refused
      491), so for "cudnn" query and key lengths are padded to a multiple of `pad_to` (default 8):
      padded keys lie beyond the padding length, padded queries read every key and their outputs
      are dropped."""
    g, c, length, kv, r, hd = q.shape
    pad_to = (8 if impl == "cudnn" else 1) if pad_to is None else pad_to
    if shared is None:
        # Padded at the end, queries and keys alike: causality is unchanged for the real queries,
        # the padded keys lie beyond every row's length, the padded queries' outputs are dropped.
        rows, extra = g * c, -length % pad_to
        qf = _pad_seq(q.reshape(rows, length, kv * r, hd), extra)
        kf, vf = (_pad_seq(x.reshape(rows, length, kv, hd), extra) for x in (k, v))
        lengths = jnp.broadcast_to(mask[:, :, -1, :].sum(-1), (g, c)).reshape(rows).astype(jnp.int32)
        out = jax.nn.dot_product_attention(qf, kf.astype(qf.dtype), vf.astype(qf.dtype), is_causal=True,
                                           key_value_seq_lengths=lengths, implementation=impl)
        return out[:, :length].reshape(g, c, length, kv, r, hd)
    if mask.shape[:2] != (1, 1):
        raise ValueError(f"fused attention over a shared block: the rows' own mask must be one for all rows "
                         f"(shape [1, 1, L, L]), got {mask.shape}")
    return _shared_block(q, k, v, mask, shared, impl, pad_to)


def _pad_seq(x, n: int):
    """x [B, S, H, hd] with n zero positions appended on axis 1."""
    return jnp.pad(x, ((0, 0), (0, n), (0, 0), (0, 0))) if n else x


def _biased_attention(qf, kf, vf, allowed, lengths, impl: str, pad_to: int, per_head_bias: bool = True):
    """`jax.nn.dot_product_attention` of qf [B, Q, H, hd] over kf, vf [B, S, KV, hd] where
    `allowed` [Q, S] (the same for every batch row) and key s < lengths [B] hold, with Q and S
    padded to multiples of `pad_to`. Returns [B, Q, H, hd]. The bias is [1, H, Q, S], the shape
    cuDNN's backward takes; `per_head_bias=False` passes [1, 1, Q, S] (H times fewer bytes to read),
    which only `bench_latency.time_packing` uses until a GPU run shows cuDNN's forward takes it."""
    n_q = qf.shape[1]
    extra_q, extra_k = -n_q % pad_to, -kf.shape[1] % pad_to
    if extra_q or extra_k:
        qf, kf, vf = _pad_seq(qf, extra_q), _pad_seq(kf, extra_k), _pad_seq(vf, extra_k)
        allowed = jnp.pad(allowed, ((0, extra_q), (0, extra_k)), constant_values=True)  # beyond `lengths`
    bias = jnp.where(allowed, 0.0, _BIAS_MASKED).astype(qf.dtype)
    bias = jnp.broadcast_to(bias, (1, qf.shape[2] if per_head_bias else 1, *allowed.shape))
    out = jax.nn.dot_product_attention(qf, kf.astype(qf.dtype), vf.astype(qf.dtype), bias=bias,
                                       key_value_seq_lengths=lengths.astype(jnp.int32), implementation=impl)
    return out[:, :n_q]


def _shared_packed(q, k, v, mask, shared, impl: str, pad_to: int, pack: int = 1, per_head_bias: bool = True):
    """Shared-block attention with `pack` rows of a group as one query sequence of pack * L over
    keys [those rows' own pack * L | the group's prefix T], a block-diagonal causal bias
    [1, H, pack * L, pack * L + T] keeping each row to its own keys. Where `pack` does not divide
    C the last sequence of a group is filled up with zero rows, whose outputs are dropped (no real
    row reads their keys: the bias keeps each row to its own block).

    pack = 1: each row is a batch entry with its own copy of the prefix ([G * C, L + T] keys).
    pack = C: a group is one batch entry, nothing copied. Packing p rows copies the prefix p times
    less, but computes (p L + T) / (L + T) times the scores (the off-diagonal blocks, masked) and
    reads a bias p (p L + T) / (L + T) times larger; `pack_size` weighs the two."""
    g, c, length, kv, r, hd = q.shape
    n, lp = -(-c // pack), pack * length  # sequences per group, queries per sequence
    if n * pack != c:
        fill = lambda x: jnp.pad(x, ((0, 0), (0, n * pack - c)) + ((0, 0),) * (x.ndim - 2))  # noqa: E731
        q, k, v = fill(q), fill(k), fill(v)
    sk, sv, smask = shared
    t = sk.shape[1]
    keys = lambda x, own: jnp.concatenate(  # noqa: E731  [G * n, lp + T, KV, hd]: own keys, then the prefix
        [own.reshape(g * n, lp, kv, hd), jnp.broadcast_to(x[:, None], (g, n, t, kv, hd)).reshape(g * n, t, kv, hd)],
        axis=1)
    own = jnp.eye(pack, dtype=bool)[:, None, :, None] & jnp.broadcast_to(mask[0, 0], (length, length))[None, :, None, :]
    allowed = jnp.concatenate([own.reshape(lp, lp), jnp.ones((lp, t), bool)], axis=1)
    lengths = jnp.repeat(lp + smask.sum(-1), n)  # [G * n], group-major as the reshapes
    out = _biased_attention(q.reshape(g * n, lp, kv * r, hd), keys(sk, k), keys(sv, v), allowed, lengths,
                            impl, pad_to, per_head_bias)
    return out.reshape(g, n * pack, length, kv, r, hd)[:, :c]


# H100 bf16 dense FLOPs per byte of HBM traffic (989 TFLOP/s over 3.35 TB/s): what a memory pass
# costs in matmul work, for weighing copied keys and bias reads against masked scores.
_FLOPS_PER_BYTE = 300.0


def pack_size(c: int, length: int, t: int, kv: int, heads: int, hd: int, itemsize: int = 2) -> int:
    """The pack p of `pack_choices(C)` that `_shared_packed` runs fastest with, by a roofline model
    in bytes per group: ceil(C / p) sequences of (p L + T) keys, each key costing its K and V
    written and read (4 kv hd itemsize), each of its p L H scores the bias read (itemsize) plus
    4 hd FLOPs.

    At the llava-7b scoring shape (L = 33, T = 643, 32 heads of 128) this picks 16 for 16
    candidates (112 MB against 397 MB at p = 1) and 16 for 128 (and for 127: the filled-up last
    pack costs what a 128th row would); BENCHMARKS.md has the measured times of every p
    ("Packed shared-block attention")."""
    def cost(p):
        return -(-c // p) * (p * length + t) * (4 * kv * hd * itemsize
                                                + p * length * heads * (itemsize + 4 * hd / _FLOPS_PER_BYTE))
    return min(pack_choices(c), key=cost)


def pack_choices(c: int) -> list[int]:
    """The packs `pack_size` weighs (and `bench_latency` times) for C rows a group: the divisors of
    C and the powers of two below it, so a prime C is not left with 1 and C alone."""
    return sorted({p for p in range(1, c + 1) if c % p == 0} | {1 << i for i in range(c.bit_length()) if 1 << i < c})


# Rows packed a query sequence where a gradient is taken (`_shared_block_fwd`). Packing copies the
# prefix fewer times and makes fewer, longer query sequences (an H100 ran cuDNN's forward at
# llava-7b's scoring shapes in 19.2 ms unpacked, 10.4-11.5 ms at packs 2-16), but cuDNN's backward
# also writes the gradient of the larger bias. On an H100 (`bench_suite --train-pack`, through
# `bench_train.training_pack`; BENCHMARKS.md, sessions 33 and 34) the `1b` grouped step took
# 83.19 ms at pack 1, 132.45 ms at 2, 78.87 ms at 4 and 77.92 ms at 8; the llava-7b + LoRA step
# 541.89 ms at 1, 504.25 ms at 4 and 496.31 ms at 8. Not monotonic (pack 2), so the pack is the one
# timed fastest at both shapes, not a rule; K below 8 packs the whole group.
TRAIN_PACK = 8


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _shared_block(q, k, v, mask, shared, impl: str, pad_to: int):
    """`_shared_packed` at `pack_size` where no gradient is taken, at `TRAIN_PACK` where one is;
    every pack computes the same function. Scoring (forward only, many candidates over a long
    prefix: C = 16, L = 33, T = 643 for llava-7b) is bound by copying the prefix C times, which
    packing removes; in training the larger bias would be differentiated too (cuDNN's backward
    writes its gradient), so training packs as `TRAIN_PACK` says, its forward and backward the
    same pack."""
    g, c, length, kv, r, hd = q.shape
    p = pack_size(c, length, shared[0].shape[1], kv, kv * r, hd, jnp.dtype(q.dtype).itemsize)
    return _shared_packed(q, k, v, mask, shared, impl, pad_to, p)


def _shared_block_fwd(q, k, v, mask, shared, impl, pad_to):
    sk, sv, smask = shared
    pack = min(TRAIN_PACK, q.shape[1])
    out, pullback = jax.vjp(lambda *a: _shared_packed(*a[:3], mask, (*a[3:], smask), impl, pad_to, pack),
                            q, k, v, sk, sv)
    return out, pullback  # a pytree of the residuals of the layout at `pack`


def _shared_block_bwd(impl, pad_to, pullback, dout):
    dq, dk, dv, dsk, dsv = pullback(dout)
    return dq, dk, dv, None, (dsk, dsv, None)


_shared_block.defvjp(_shared_block_fwd, _shared_block_bwd)


class Attention(nnx.Module):
    """q, k, v, o projections (optionally LoRA-adapted) with rotary embeddings on q and k."""

    def __init__(self, cfg: DecoderConfig, lora: LoRAConfig | None, *, dtype, param_dtype, rngs: nnx.Rngs,
                 impl: str = "einsum"):
        self.cfg, self.impl = cfg, impl
        d, hd = cfg.width, cfg.hd
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        proj = lambda name, d_in, d_out, axes: maybe_lora(_linear(d_in, d_out, axes, **kw), name, lora, axes,  # noqa: E731
                                                          rngs=rngs)
        self.q = proj("q", d, cfg.num_heads * hd, ("embed", "heads"))
        self.k = proj("k", d, cfg.num_kv_heads * hd, ("embed", "kv_heads"))
        self.v = proj("v", d, cfg.num_kv_heads * hd, ("embed", "kv_heads"))
        self.o = proj("o", cfg.num_heads * hd, d, ("heads", "embed"))

    def keys_values(self, h, positions):
        """`h [..., L, D]` (normed) -> k, v `[..., L, KV, hd]`, rotary applied to k."""
        cfg = self.cfg
        k = self.k(h).reshape(*h.shape[:-1], cfg.num_kv_heads, cfg.hd)
        v = self.v(h).reshape(*h.shape[:-1], cfg.num_kv_heads, cfg.hd)
        return rotary(k, positions, cfg.rope_theta), v

    def queries(self, h, positions):
        """`h [..., L, D]` (normed) -> q `[..., L, KV, R, hd]`, rotary applied, grouped by the
        key/value head each reads."""
        cfg = self.cfg
        q = rotary(self.q(h).reshape(*h.shape[:-1], cfg.num_heads, cfg.hd), positions, cfg.rope_theta)
        return q.reshape(*h.shape[:-1], cfg.num_kv_heads, cfg.num_heads // cfg.num_kv_heads, cfg.hd)

    def __call__(self, h, positions, mask, shared=None):
        """`h [G, C, L, D]` (normed), `positions [G, C, L]` -> (`[G, C, L, D]`, (k, v) `[G, C, L, KV, hd]`)."""
        cfg = self.cfg
        g, c, length, _ = h.shape
        q = self.queries(h, positions)
        k, v = self.keys_values(h, positions)
        out = attention(q, k, v, mask, shared, self.impl)
        return self.o(out.reshape(g, c, length, cfg.num_heads * cfg.hd)), (k, v)

    def joint(self, h, positions, t: int, c: int, prefix_mask, key_mask, last: bool, final: bool = False):
        """A group's prefix and its C rows through one product per projection: `h [G, T + C L, D]`
        (normed: the prefix's T tokens, then the rows' L each), `positions [G, T + C L]`,
        `prefix_mask [G, 1, T, T]` (causal & key-valid), `key_mask [G, T]` -> `[G, T + C L, D]`; with
        `last`, `[G, C L, D]` (after the last layer only the prefix's keys and values are read);
        with `last` and `final`, `[G, C, D]`: each row's final token alone (where the reward is read).
        The prefix attends causally to itself, each row to the prefix and causally to its own L."""
        cfg = self.cfg
        g, n, _ = h.shape
        length = (n - t) // c
        k, v = self.keys_values(h, positions)  # [G, T + C L, KV, hd]
        own = lambda x: x[:, -c * length:].reshape(g, c, length, *x.shape[2:])  # noqa: E731  [G, C, L, ...]
        shared = (k[:, :t], v[:, :t], key_mask)
        if last and final:
            ends = slice(t + length - 1, None, length)  # each row's final token
            q = self.queries(h[:, ends], positions[:, ends])[:, :, None]  # [G, C, 1, KV, R, hd]
            # One query a row reads all of its row's keys. The einsum form, whatever `impl`: the fused
            # kernels here take a row's queries and keys at one length, and C queries are little work.
            out = attention(q, own(k), own(v), jnp.ones((1, 1, 1, length), bool), shared, "einsum")
            return self.o(out.reshape(g, c, cfg.num_heads * cfg.hd))
        start = t if last else 0  # the last layer needs no prefix queries
        q = self.queries(h[:, start:], positions[:, start:])  # [G, n - start, KV, R, hd]
        out = attention(own(q), own(k), own(v), _causal(length)[None, None], shared, self.impl)
        out = out.reshape(g, c * length, cfg.num_heads * cfg.hd)
        if not last:
            pre = attention(q[:, None, :t], k[:, None, :t], v[:, None, :t], prefix_mask, None, self.impl)
            out = jnp.concatenate([pre.reshape(g, t, cfg.num_heads * cfg.hd), out], axis=1)
        return self.o(out)


class MLP(nnx.Module):
    """SwiGLU: `down(silu(gate(x)) * up(x))`."""

    def __init__(self, cfg: DecoderConfig, lora: LoRAConfig | None, *, dtype, param_dtype, rngs: nnx.Rngs):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.gate = maybe_lora(_linear(cfg.width, cfg.mlp_dim, ("embed", "mlp"), **kw), "gate", lora,
                               ("embed", "mlp"), rngs=rngs)
        self.up = maybe_lora(_linear(cfg.width, cfg.mlp_dim, ("embed", "mlp"), **kw), "up", lora,
                             ("embed", "mlp"), rngs=rngs)
        self.down = maybe_lora(_linear(cfg.mlp_dim, cfg.width, ("mlp", "embed"), **kw), "down", lora,
                               ("mlp", "embed"), rngs=rngs)

    def __call__(self, x):
        return self.down(jax.nn.silu(self.gate(x)) * self.up(x))


class DecoderLayer(nnx.Module):
    def __init__(self, cfg: DecoderConfig, lora: LoRAConfig | None, *, dtype, param_dtype, rngs: nnx.Rngs,
                 attention: str = "einsum"):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.attn_norm = RMSNorm(cfg.width, cfg.rms_eps, param_dtype=param_dtype)
        self.attn = Attention(cfg, lora, impl=attention, **kw)
        self.mlp_norm = RMSNorm(cfg.width, cfg.rms_eps, param_dtype=param_dtype)
        self.mlp = MLP(cfg, lora, **kw)

    def __call__(self, x, positions, mask, shared=None):
        """`x [G, C, L, D]` -> (`[G, C, L, D]`, this layer's (k, v) `[G, C, L, KV, hd]`)."""
        attended, kv = self.attn(self.attn_norm(x), positions, mask, shared)
        x = x + attended
        return x + self.mlp(self.mlp_norm(x)), kv

    def joint(self, x, positions, prefix_mask, key_mask, *, t: int, c: int, last: bool, final: bool = False):
        """`x [G, T + C L, D]` (a prefix, then its C rows) -> the same (`[G, C L, D]` when `last`,
        `[G, C, D]` when `last` and `final`); see `Attention.joint`."""
        attended = self.attn.joint(self.attn_norm(x), positions, t, c, prefix_mask, key_mask, last, final)
        if last:
            length = (x.shape[1] - t) // c
            x = x[:, t + length - 1::length] if final else x[:, t:]  # final: each row's final token
        x = x + attended
        return x + self.mlp(self.mlp_norm(x))


def _causal(length: int):
    return jnp.tril(jnp.ones((length, length), bool))


class Decoder(nnx.Module):
    """Token embedding, layers, final RMSNorm. Inputs are embeddings, so callers can splice in image tokens."""

    def __init__(self, cfg: DecoderConfig, lora: LoRAConfig | None = None, *, dtype: Any = jnp.float32,
                 param_dtype: Any = jnp.float32, remat: bool = False, attention: str = "einsum", rngs: nnx.Rngs):
        check_attention_name(str(attention), "decoder: attention")  # None is no choice here
        self.cfg, self.dtype, self.remat = cfg, dtype, remat
        self.embed_tokens = nnx.Param(_INIT(rngs.params(), (cfg.vocab_size, cfg.width), param_dtype),
                                      out_sharding=("vocab", "embed"))
        self.layers = nnx.List([DecoderLayer(cfg, lora, dtype=dtype, param_dtype=param_dtype, rngs=rngs,
                                             attention=attention)
                                for _ in range(cfg.num_layers)])
        self.norm = RMSNorm(cfg.width, cfg.rms_eps, param_dtype=param_dtype)

    def embed(self, ids):
        """int ids `[...]` -> `[..., D]` in the compute dtype."""
        return jnp.take(self.embed_tokens[...], ids, axis=0).astype(self.dtype)

    def _layer(self, layer, *args, joint: dict | None = None):
        """`layer(*args)`, or `layer.joint(*args, **joint)`, under remat if the decoder has it."""
        call = (lambda m, *a: m(*a)) if joint is None else (lambda m, *a: m.joint(*a, **joint))  # noqa: E731
        return nnx.remat(call)(layer, *args) if self.remat else call(layer, *args)

    def __call__(self, x, positions, mask):
        """Full causal sequences: `x [B, T, D]`, `positions [B, T]`, key `mask [B, T]` -> normed `[B, T, D]`."""
        h, pos = x[:, None].astype(self.dtype), positions[:, None]
        m = _causal(x.shape[1])[None, None] & mask[:, None, None, :]
        for layer in self.layers:
            h, _ = self._layer(layer, h, pos, m)
        return self.norm(h[:, 0])

    def prefill(self, x, positions, mask) -> Cache:
        """The KV cache of prefixes `x [G, T, D]` (`positions [G, T]`, key `mask [G, T]`).

        The last layer's output is not needed (only its keys/values are), so it is not computed."""
        h, pos = x[:, None].astype(self.dtype), positions[:, None]
        m = _causal(x.shape[1])[None, None] & mask[:, None, None, :]
        cache = []
        for layer in self.layers[:-1]:
            h, (k, v) = self._layer(layer, h, pos, m)
            cache.append((k[:, 0], v[:, 0]))
        last = self.layers[-1]
        k, v = last.attn.keys_values(last.attn_norm(h), pos)
        cache.append((k[:, 0], v[:, 0]))
        return cache

    def prefill_extend(self, x, positions, mask, y, y_positions, final: bool = False):
        """`extend(y, y_positions, prefill(x, positions, mask), mask)` in one pass: prefixes `x [G, T, D]`
        (`positions [G, T]`, key `mask [G, T]`) and the rows that continue them `y [G, C, L, D]`
        (`y_positions [G, C, L]`) -> normed `[G, C, L, D]`, or with `final` `[G, C, D]`: each row's
        final token alone, the `[:, :, -1]` of the former, for which the last layer's queries,
        output projection and MLP run on that token only (C rows instead of C L).

        Each layer's Linear products run once over both row sets (`[G, T + C L, D]`) instead of once
        per set: the weights are read once, not twice, and each product has the rows of both (a
        few thousand at the paper's shapes, where a larger M runs nearer a GPU's peak; predicted
        and pending measurement in BENCHMARKS.md, "Joint prefix + candidate pass"). The cache
        itself is never kept."""
        g, t, _ = x.shape
        _, c, length, d = y.shape
        h = jnp.concatenate([x.astype(self.dtype), y.astype(self.dtype).reshape(g, c * length, d)], axis=1)
        pos = jnp.concatenate([positions, y_positions.reshape(g, c * length)], axis=1)
        m = _causal(t)[None, None] & mask[:, None, None, :]
        for i, layer in enumerate(self.layers):
            last = i == len(self.layers) - 1
            h = self._layer(layer, h, pos, m, mask, joint=dict(t=t, c=c, last=last, final=last and final))
        return self.norm(h.reshape((g, c, d) if final else (g, c, length, d)))

    def extend(self, x, positions, cache: Cache, cache_mask):
        """Rows that continue their group's cached prefix: `x [G, C, L, D]`, `positions [G, C, L]`,
        `cache` from `prefill`, `cache_mask [G, T]` -> normed `[G, C, L, D]`."""
        h = x.astype(self.dtype)
        m = _causal(x.shape[2])[None, None]
        for layer, (k, v) in zip(self.layers, cache):
            h, _ = self._layer(layer, h, positions, m, (k, v, cache_mask))
        return self.norm(h)
