"""The device mesh and the one table that maps parameters' logical axes onto it.

Every parameter declares logical axis names when it is created
(`nnx.with_partitioning(init, ("embed", "mlp"))`); `LOGICAL_RULES` below is the only place that
says which mesh axis each name is split over. The mesh has three axes:

- `data`: pure data parallelism (batch split, parameters replicated);
- `fsdp`: batch split *and* parameters sharded along their `embed` dims (ZeRO-3 style);
- `tensor`: Megatron-style tensor parallelism over heads and MLP width.

Models are built with eager sharding off (`build_abstract`, `nnx.use_eager_sharding(False)`) so the
same code runs on one CPU; the training step places state with `state_shardings`.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from rmjax.errors import ConfigError

MESH_AXES = ("data", "fsdp", "tensor")
BATCH = ("data", "fsdp")  # activations' leading (group/batch) dim is split over both

# logical axis name -> mesh axis (or None: replicated). One table for every model in rmjax.
LOGICAL_RULES: dict[str, str | tuple[str, ...] | None] = {
    "batch": BATCH,
    "embed": "fsdp",  # decoder width
    "mlp": "tensor",  # decoder MLP hidden
    "heads": "tensor",  # query heads x head_dim, flattened
    "kv_heads": "tensor",  # key/value heads x head_dim (GQA), flattened
    "vocab": "tensor",
    "vision_embed": "fsdp",
    "vision_mlp": "tensor",
    "vision_heads": "tensor",
    "lora_rank": None,
    "norm": None,
    "positions": None,
    "patch": None,
    "reward": None,
}


def make_mesh(data: int = 1, fsdp: int = 1, tensor: int = 1, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A `(data, fsdp, tensor)` mesh over `devices` (default: all); sizes must multiply to their count."""
    devices = list(jax.devices() if devices is None else devices)
    want = data * fsdp * tensor
    if min(data, fsdp, tensor) < 1 or want != len(devices):
        raise ConfigError(f"mesh data={data} x fsdp={fsdp} x tensor={tensor} = {want} devices, but {len(devices)} "
                          f"are available; choose sizes whose product is {len(devices)}")
    return Mesh(np.asarray(devices).reshape(data, fsdp, tensor), MESH_AXES)


def logical_to_mesh(spec: PartitionSpec | tuple | None) -> PartitionSpec:
    """A PartitionSpec of logical names -> one of mesh axes, through `LOGICAL_RULES`."""
    if spec is None:
        return PartitionSpec()
    out = []
    for name in spec:
        if name is None:
            out.append(None)
            continue
        if name not in LOGICAL_RULES:
            raise ConfigError(f"logical axis {name!r} has no rule in rmjax.sharding.LOGICAL_RULES")
        out.append(LOGICAL_RULES[name])
    return PartitionSpec(*out)


def _fit(spec: PartitionSpec, shape: tuple[int, ...], mesh: Mesh) -> PartitionSpec:
    """Drop mesh axes from dims they do not divide (tiny test models), so every config can run."""
    out = []
    for dim, axes in zip(shape, tuple(spec) + (None,) * (len(shape) - len(spec))):
        names = (axes,) if isinstance(axes, str) else tuple(axes or ())
        size = int(np.prod([mesh.shape[a] for a in names])) if names else 1
        out.append(axes if names and dim % size == 0 else None)
    return PartitionSpec(*out)


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """NamedShardings for an nnx State (or abstract State) from its variables' logical axes."""
    logical = nnx.get_partition_spec(state)

    def one(spec, leaf):
        shape = getattr(leaf, "shape", ())
        return NamedSharding(mesh, _fit(logical_to_mesh(spec), tuple(shape), mesh))

    return jax.tree.map(one, logical, state, is_leaf=lambda x: isinstance(x, PartitionSpec))


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    """Leading dim split over (data, fsdp), the rest replicated."""
    return NamedSharding(mesh, PartitionSpec(BATCH, *([None] * (ndim - 1))))
