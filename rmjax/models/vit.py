"""CLIP-style vision transformer (the verifier's image encoder) and its image preprocessing.

    uint8 [G, H, W, 3] ── preprocess ── float [G, S, S, 3] ── patches [G, N, p*p*3] ── linear ──
    ‖ class token, + learned positions [N + 1] ── ln_pre ── pre-LN blocks (quick-GELU MLP) ──
    hidden state after `select_layer` blocks ── drop the class token ── [G, N, width]

This follows CLIP's vision tower as LLaVA uses it: LLaVA reads `hidden_states[select_layer]` (the
penultimate layer, -2) and keeps the patch tokens only. CLIP's later layers and its post-layernorm
are never read by LLaVA, so they are not built here (a converter drops them).

Patch embedding is a linear layer over flattened patches in `(row, col, channel)` order; CLIP's
conv weight `[width, 3, p, p]` maps to our kernel as `w.transpose(2, 3, 1, 0).reshape(p*p*3, width)`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rmjax.errors import ConfigError

# CLIP's normalization (OpenAI CLIP / LLaVA image processor), RGB in [0, 1].
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
FEATURES = ("patch", "cls_patch")
ACTIVATIONS = ("quick_gelu", "gelu")  # OpenAI CLIP uses quick-GELU; other CLIP-style towers exact GELU

_INIT = nnx.initializers.normal(0.02)


def _positive_int(value, what: str):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ConfigError(f"{what} must be a positive integer, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Shape of the vision tower. `num_layers` is the tower's depth as published (CLIP-L: 24);
    only the `num_used_layers` that `select_layer` reads are built."""

    image_size: int = 336
    patch_size: int = 14
    width: int = 1024
    num_layers: int = 24
    num_heads: int = 16
    mlp_dim: int = 4096
    select_layer: int = -2  # LLaVA's mm_vision_select_layer: index into [embeddings, block 1, ..., block L]
    select_feature: str = "patch"  # "patch" drops the class token (LLaVA); "cls_patch" keeps it
    ln_eps: float = 1e-5
    act: str = "quick_gelu"  # the blocks' MLP activation, one of ACTIVATIONS
    # Image preprocessing (see `preprocess_images`); the defaults are LLaVA-1.5's own recipe.
    pad_to_square: bool = True  # pad with the mean colour first (LLaVA's "pad" aspect-ratio mode)
    resize_shortest: int | None = None  # resize the shortest side to this (None: image_size), then centre-crop
    image_mean: tuple[float, ...] = CLIP_MEAN
    image_std: tuple[float, ...] = CLIP_STD

    def __post_init__(self):
        for name in ("image_size", "patch_size", "width", "num_layers", "num_heads", "mlp_dim"):
            _positive_int(getattr(self, name), f"vit config: {name}")
        if self.image_size % self.patch_size:
            raise ConfigError(f"vit config: image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.num_heads:
            raise ConfigError(f"vit config: width {self.width} is not a multiple of num_heads {self.num_heads}")
        if not isinstance(self.select_layer, (int, np.integer)) or not -self.num_layers - 1 <= self.select_layer <= self.num_layers:
            raise ConfigError(f"vit config: select_layer must be in [{-self.num_layers - 1}, {self.num_layers}] "
                              f"(an index into the {self.num_layers + 1} hidden states), got {self.select_layer!r}")
        if self.select_feature not in FEATURES:
            raise ConfigError(f"vit config: select_feature must be one of {FEATURES}, got {self.select_feature!r}")
        if not self.ln_eps > 0:
            raise ConfigError(f"vit config: ln_eps must be > 0, got {self.ln_eps!r}")
        if self.act not in ACTIVATIONS:
            raise ConfigError(f"vit config: act must be one of {ACTIVATIONS}, got {self.act!r}")
        if not isinstance(self.pad_to_square, bool):
            raise ConfigError(f"vit config: pad_to_square must be true or false, got {self.pad_to_square!r}")
        if self.resize_shortest is not None:
            _positive_int(self.resize_shortest, "vit config: resize_shortest")
            if self.resize_shortest < self.image_size:
                raise ConfigError(f"vit config: resize_shortest {self.resize_shortest} is smaller than the crop "
                                  f"image_size {self.image_size}")
        for name in ("image_mean", "image_std"):
            value = getattr(self, name)
            try:
                value = tuple(float(v) for v in value)
            except (TypeError, ValueError):
                raise ConfigError(f"vit config: {name} must be 3 numbers, got {value!r}") from None
            if len(value) != 3 or (name == "image_std" and min(value) <= 0):
                raise ConfigError(f"vit config: {name} must be 3 numbers (std > 0), got {value!r}")
            # Tuples, not the lists JSON gives back: the config is static in the jitted graph, so hashable.
            object.__setattr__(self, name, value)

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_positions(self) -> int:
        return self.num_patches + 1

    @property
    def num_used_layers(self) -> int:
        """Blocks run (and built): hidden state `select_layer` comes after this many."""
        return self.select_layer if self.select_layer >= 0 else self.num_layers + 1 + self.select_layer

    @property
    def num_tokens(self) -> int:
        """Image tokens handed to the projector."""
        return self.num_patches + (self.select_feature == "cls_patch")

    def preprocess(self, images) -> jax.Array:
        """uint8 `[G, H, W, 3]` -> float32 `[G, image_size, image_size, 3]` by this config's recipe."""
        return preprocess_images(images, self.image_size, pad_to_square=self.pad_to_square,
                                 resize_shortest=self.resize_shortest, mean=self.image_mean, std=self.image_std)


# ---------------------------------------------------------------------------------------------
# Preprocessing


def _resized_shape(h: int, w: int, shortest: int) -> tuple[int, int]:
    """`(h, w)` scaled so the shorter side is `shortest`, the longer one truncated as HF's CLIP processor does."""
    if h <= w:
        return shortest, int(shortest * w / h)
    return int(shortest * h / w), shortest


def preprocess_images(images, size: int, *, pad_to_square: bool = True, resize_shortest: int | None = None,
                      mean=CLIP_MEAN, std=CLIP_STD) -> jax.Array:
    """uint8 `[G, H, W, 3]` -> float32 `[G, size, size, 3]`, as a LLaVA-1.5 checkpoint prepares images for CLIP.

    1. `pad_to_square`: pad to square with the mean colour (`int(mean * 255)`), centred (LLaVA's
       "pad" aspect-ratio mode; the HF image processor's `do_pad`);
    2. resize so the shortest side is `resize_shortest` (default `size`), bicubic with antialiasing
       (CLIP resizes with PIL's bicubic; this is close, not bit-identical); skipped when the image
       already has that size;
    3. centre-crop to `size` x `size` (a no-op after padding when `resize_shortest` is `size`);
    4. scale to [0, 1] and normalize with the per-channel `mean` and `std`.
    With the defaults this is LLaVA-1.5's recipe. Runs under jit (shapes are static), so the
    trainer feeds the loader's uint8 images as they are. `ViTConfig.preprocess` passes a config's fields.
    """
    x = jnp.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ConfigError(f"images must be [G, H, W, 3], got shape {tuple(x.shape)}")
    x = x.astype(jnp.float32)
    g, h, w, _ = x.shape
    if pad_to_square and h != w:
        side = max(h, w)
        fill = jnp.asarray([int(m * 255) for m in mean], jnp.float32)
        canvas = jnp.broadcast_to(fill, (g, side, side, 3))
        top, left = (side - h) // 2, (side - w) // 2
        x = jax.lax.dynamic_update_slice(canvas, x, (0, top, left, 0))
        h = w = side
    rh, rw = _resized_shape(h, w, size if resize_shortest is None else int(resize_shortest))
    if (rh, rw) != (h, w):
        x = jax.image.resize(x, (g, rh, rw, 3), method="bicubic", antialias=True)
        x = jnp.clip(x, 0.0, 255.0)  # bicubic overshoots; PIL clips to the uint8 range
        h, w = rh, rw
    if (h, w) != (size, size):
        if h < size or w < size:
            raise ConfigError(f"images of {h}x{w} after resizing cannot be centre-cropped to {size}x{size}")
        top, left = (h - size) // 2, (w - size) // 2
        x = x[:, top:top + size, left:left + size]
    x = x / 255.0
    return (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)


def patchify(pixels, patch: int):
    """`[G, S, S, C]` -> `[G, (S/p)^2, p*p*C]`, patches in row-major order, each `(row, col, channel)`."""
    g, s, _, c = pixels.shape
    n = s // patch
    x = pixels.reshape(g, n, patch, n, patch, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(g, n * n, patch * patch * c)


# ---------------------------------------------------------------------------------------------
# Layers


def quick_gelu(x):
    """CLIP's activation, `x * sigmoid(1.702 x)`."""
    return x * jax.nn.sigmoid(1.702 * x)


def _activation(name: str):
    return quick_gelu if name == "quick_gelu" else (lambda x: jax.nn.gelu(x, approximate=False))


def linear(d_in: int, d_out: int, axes: tuple[str, str], *, bias: bool, dtype, param_dtype, rngs: nnx.Rngs):
    """`nnx.Linear` whose kernel (and bias) carry logical axes for `rmjax.sharding`."""
    return nnx.Linear(d_in, d_out, use_bias=bias, dtype=dtype, param_dtype=param_dtype,
                      kernel_init=nnx.with_partitioning(_INIT, axes),
                      bias_init=nnx.with_partitioning(nnx.initializers.zeros_init(), (axes[1],)),
                      rngs=rngs)


class LayerNorm(nnx.Module):
    """LayerNorm computed in fp32 (cast back to the input dtype), with a scale and a bias `[dim]`."""

    def __init__(self, dim: int, eps: float, *, param_dtype=jnp.float32):
        self.eps = float(eps)
        self.scale = nnx.Param(jnp.ones((dim,), param_dtype), out_sharding=("norm",))
        self.bias = nnx.Param(jnp.zeros((dim,), param_dtype), out_sharding=("norm",))

    def __call__(self, x):
        x32 = x.astype(jnp.float32)
        mean = x32.mean(-1, keepdims=True)
        var = jnp.square(x32 - mean).mean(-1, keepdims=True)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.eps)
        return (y * self.scale[...].astype(jnp.float32) + self.bias[...].astype(jnp.float32)).astype(x.dtype)


class ViTBlock(nnx.Module):
    """Pre-LN block: `x + attn(ln1(x))`, then `x + fc2(act(fc1(ln2(x))))` (act: `cfg.act`, quick-GELU
    for CLIP); all projections biased."""

    def __init__(self, cfg: ViTConfig, *, dtype, param_dtype, rngs: nnx.Rngs):
        d, kw = cfg.width, dict(bias=True, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.num_heads = cfg.num_heads
        self.act = cfg.act
        self.ln1 = LayerNorm(d, cfg.ln_eps, param_dtype=param_dtype)
        self.q = linear(d, d, ("vision_embed", "vision_heads"), **kw)
        self.k = linear(d, d, ("vision_embed", "vision_heads"), **kw)
        self.v = linear(d, d, ("vision_embed", "vision_heads"), **kw)
        self.o = linear(d, d, ("vision_heads", "vision_embed"), **kw)
        self.ln2 = LayerNorm(d, cfg.ln_eps, param_dtype=param_dtype)
        self.fc1 = linear(d, cfg.mlp_dim, ("vision_embed", "vision_mlp"), **kw)
        self.fc2 = linear(cfg.mlp_dim, d, ("vision_mlp", "vision_embed"), **kw)

    def __call__(self, x):
        """`x [G, T, D]` -> `[G, T, D]`; attention is bidirectional over all T tokens."""
        g, t, d = x.shape
        h = self.ln1(x)
        split = lambda y: y.reshape(g, t, self.num_heads, d // self.num_heads)  # noqa: E731
        q, k, v = split(self.q(h)), split(self.k(h)), split(self.v(h))
        logits = jnp.einsum("gqhd,gkhd->ghqk", q, k).astype(jnp.float32) * (d // self.num_heads) ** -0.5
        weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        x = x + self.o(jnp.einsum("ghqk,gkhd->gqhd", weights, v).reshape(g, t, d))
        return x + self.fc2(_activation(self.act)(self.fc1(self.ln2(x))))


class ViT(nnx.Module):
    """Image tokens for the projector: float pixels `[G, S, S, 3]` (preprocessed) -> `[G, num_tokens, width]`."""

    def __init__(self, cfg: ViTConfig, *, dtype: Any = jnp.float32, param_dtype: Any = jnp.float32,
                 remat: bool = False, rngs: nnx.Rngs):
        self.cfg, self.dtype, self.remat = cfg, dtype, remat
        d = cfg.width
        self.patch_embed = linear(cfg.patch_size ** 2 * 3, d, ("patch", "vision_embed"), bias=False,
                                  dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.class_embed = nnx.Param(_INIT(rngs.params(), (d,), param_dtype), out_sharding=("vision_embed",))
        self.pos_embed = nnx.Param(_INIT(rngs.params(), (cfg.num_positions, d), param_dtype),
                                   out_sharding=("positions", "vision_embed"))
        self.ln_pre = LayerNorm(d, cfg.ln_eps, param_dtype=param_dtype)
        self.blocks = nnx.List([ViTBlock(cfg, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
                                for _ in range(cfg.num_used_layers)])

    def __call__(self, pixels):
        cfg = self.cfg
        if pixels.shape[1:] != (cfg.image_size, cfg.image_size, 3):
            raise ConfigError(f"the ViT expects pixels [G, {cfg.image_size}, {cfg.image_size}, 3], got {tuple(pixels.shape)}")
        x = self.patch_embed(patchify(pixels.astype(self.dtype), cfg.patch_size))  # [G, N, D]
        cls = jnp.broadcast_to(self.class_embed[...].astype(x.dtype), (x.shape[0], 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1) + self.pos_embed[...].astype(x.dtype)
        x = self.ln_pre(x)
        for block in self.blocks:
            x = nnx.remat(lambda b, y: b(y))(block, x) if self.remat else block(x)
        return x[:, 1:] if cfg.select_feature == "patch" else x
