"""LoRA adapters on the decoder's linear layers, and the filters that say what a run trains.

A LoRA layer computes `y = x W + (alpha / r) (x A) B` with the base kernel `W [in, out]` frozen and
only `A [in, r]`, `B [r, out]` trained. `B` starts at zero, so a freshly adapted model computes
exactly what its base does. The paper's verifier uses r = 512, alpha = 128 on all seven projections
of every decoder layer (q, k, v, o, gate, up, down).

Variables come in three types, so a trainer selects what it trains with an nnx filter:

- `nnx.Param`: pretrained (or base) weights; frozen under LoRA;
- `LoRAParam` (= `nnx.LoRAParam`, a `Param` subclass): the adapters A and B;
- `HeadParam` (a `Param` subclass): layers that are new for the task (the reward head); they are
  trained in every mode, since nothing pretrained them.

`TRAINABLE_LORA` selects adapters + heads; `trainable_filter(lora_cfg)` picks it or plain `nnx.Param`
(full fine-tuning). `merge_lora(model)` folds the adapters into the base kernels for inference.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from rmjax.errors import ConfigError

TARGETS = ("q", "k", "v", "o", "gate", "up", "down")

LoRAParam = nnx.LoRAParam


class HeadParam(nnx.Param):
    """A parameter of a task head with no pretrained value (the reward head): always trained."""


TRAINABLE_LORA = nnx.Any(LoRAParam, HeadParam)  # what a LoRA run differentiates and updates
FROZEN_UNDER_LORA = nnx.All(nnx.Param, nnx.Not(TRAINABLE_LORA))  # what it never changes


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
    """Adapter rank, scale `alpha / rank` (PEFT's convention) and which projections get one."""

    rank: int = 512
    alpha: float = 128.0
    targets: tuple[str, ...] = TARGETS

    def __post_init__(self):
        if not isinstance(self.rank, int) or isinstance(self.rank, bool) or self.rank < 1:
            raise ConfigError(f"lora config: rank must be a positive integer, got {self.rank!r}")
        if not isinstance(self.alpha, (int, float)) or isinstance(self.alpha, bool) or not self.alpha > 0:
            raise ConfigError(f"lora config: alpha must be a positive number, got {self.alpha!r}")
        targets = (self.targets,) if isinstance(self.targets, str) else tuple(self.targets)
        unknown = [t for t in targets if t not in TARGETS]
        if unknown or not targets:
            raise ConfigError(f"lora config: targets must be a non-empty subset of {list(TARGETS)}, got {list(targets)}")
        object.__setattr__(self, "targets", tuple(t for t in TARGETS if t in targets))  # canonical order
        object.__setattr__(self, "alpha", float(self.alpha))

    @property
    def scale(self) -> float:
        return self.alpha / self.rank


def trainable_filter(lora: LoRAConfig | None) -> Any:
    """The nnx filter of what training updates: adapters + heads under LoRA, every `Param` otherwise."""
    return TRAINABLE_LORA if lora is not None else nnx.Param


class LoRALinear(nnx.Module):
    """`base(x) + scale * (x @ A) @ B` around a bias-free `nnx.Linear` whose kernel stays frozen.

    `axes` are the base kernel's logical axes `(in_axis, out_axis)`; A is `(in_axis, "lora_rank")`
    and B `("lora_rank", out_axis)`, so the adapters shard like the kernel they adapt.
    """

    def __init__(self, base: nnx.Linear, rank: int, scale: float, axes: tuple[str, str], *, rngs: nnx.Rngs):
        self.base = base
        self.scale = float(scale)
        d_in, d_out = base.in_features, base.out_features
        dtype = base.param_dtype
        # PEFT's A init (kaiming-uniform, a = sqrt(5)): U(-1/sqrt(in), 1/sqrt(in)).
        init_a = nnx.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
        self.lora_a = LoRAParam(init_a(rngs.params(), (d_in, rank), dtype), out_sharding=(axes[0], "lora_rank"))
        self.lora_b = LoRAParam(jnp.zeros((rank, d_out), dtype), out_sharding=("lora_rank", axes[1]))

    def __call__(self, x):
        """`x [..., in]` -> `[..., out]` in the base layer's compute dtype."""
        dtype = self.base.dtype or x.dtype
        h = x.astype(dtype) @ self.lora_a[...].astype(dtype)
        return self.base(x) + (h @ self.lora_b[...].astype(dtype)) * jnp.asarray(self.scale, dtype)

    def merged_kernel(self) -> jax.Array:
        """`W + scale * A @ B` in the kernel's dtype (fp32 master weights, so no precision is lost)."""
        w = self.base.kernel[...]
        delta = (self.lora_a[...].astype(jnp.float32) @ self.lora_b[...].astype(jnp.float32)) * self.scale
        return (w.astype(jnp.float32) + delta).astype(w.dtype)


def maybe_lora(linear: nnx.Linear, name: str, lora: LoRAConfig | None, axes: tuple[str, str], *,
               rngs: nnx.Rngs) -> nnx.Module:
    """`linear` wrapped in a `LoRALinear` when `lora` targets `name` (one of `TARGETS`), else `linear`."""
    if lora is None or name not in lora.targets:
        return linear
    return LoRALinear(linear, lora.rank, lora.scale, axes, rngs=rngs)


def merge_lora(model: nnx.Module) -> nnx.Module:
    """A copy of `model` with every `LoRALinear` replaced by its base `nnx.Linear`, kernel `W + s A B`.

    The copy has the structure (and parameter tree) of the same model built without LoRA, so it
    scores with plain matmuls. A `cfg` dataclass with a `lora` field, on any module, is updated to
    `lora=None` to match. `model` itself is left untouched.
    """
    merged = nnx.clone(model)
    # Collect first, then mutate: changing attributes while iterating the graph is not safe.
    found = [(path, m) for path, m in merged.iter_modules() if isinstance(m, LoRALinear)]
    for path, layer in found:
        parent = merged
        for part in path[:-1]:
            parent = parent[part] if isinstance(parent, (list, nnx.List)) else getattr(parent, part)
        base = layer.base
        base.kernel[...] = layer.merged_kernel()
        if isinstance(parent, (list, nnx.List)):
            parent[path[-1]] = base
        else:
            setattr(parent, path[-1], base)
    for _, m in merged.iter_modules():
        cfg = getattr(m, "cfg", None)
        if dataclasses.is_dataclass(cfg) and any(f.name == "lora" for f in dataclasses.fields(cfg)):
            m.cfg = dataclasses.replace(cfg, lora=None)
    return merged
