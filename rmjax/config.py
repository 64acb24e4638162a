"""Typed run configs, `--set key=value` overrides, and their JSON form saved with every run.

A config is a tree of frozen dataclasses. `apply_overrides(cfg, ["optim.lr=1e-4", "mesh.data=2"])`
returns a new tree with those leaves replaced, each value parsed as its field's type, and raises a
`ConfigError` naming the key (and the valid keys) for anything unknown or unparsable. Validation
lives in each dataclass's `__post_init__`, so an invalid combination fails before any work starts.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Sequence

from rmjax.errors import ConfigError


SEED_LIMIT = 2 ** 32  # jax.random.key keeps a seed's low 32 bits (x64 off): 2**32 + 5 is seed 5


def check_seed(seed: int, name: str = "seed") -> int:
    """`seed` if it is in [0, 2**32), else a ConfigError: larger ones would silently repeat small ones."""
    if not 0 <= seed < SEED_LIMIT:
        raise ConfigError(f"{name} must be in [0, 2**32), got {seed}: jax keeps only its low 32 bits, "
                          f"so it would repeat seed {seed % SEED_LIMIT}")
    return seed


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _parse(value: str, kind: Any, key: str):
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(kind) if a is not type(None)]
        if value.lower() in ("none", "null"):
            return None
        return _parse(value, options[0], key)
    if origin is tuple:
        parts = [p for p in value.strip("()[] ").split(",") if p.strip()]
        inner = typing.get_args(kind)[0]
        return tuple(_parse(p.strip(), inner, key) for p in parts)
    if kind is bool:
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"--set {key}={value}: expected true or false")
    if kind in (int, float, str):
        try:
            parsed = kind(value)
        except ValueError:
            raise ConfigError(f"--set {key}={value}: expected {kind.__name__}") from None
        if kind is float and not math.isfinite(parsed):  # nan passes every `x <= 0` check after it
            raise ConfigError(f"--set {key}={value}: expected a finite number")
        return parsed
    if dataclasses.is_dataclass(kind):
        raise ConfigError(f"--set {key}: {key} is a group; set one of its fields, e.g. {key}.<field>=...")
    raise ConfigError(f"--set {key}: fields of type {kind} cannot be set from the command line")


def keys(cfg, prefix: str = "") -> list[str]:
    """Every settable dotted key of a config tree."""
    out = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        out += keys(value, name + ".") if dataclasses.is_dataclass(value) else [name]
    return out


def _set(cfg, path: list[str], value: str, full_key: str):
    names = {f.name for f in dataclasses.fields(cfg)}
    head = path[0]
    if head not in names:
        here = full_key[:len(full_key) - len(".".join(path))]  # the path down to this config, as typed
        raise ConfigError(f"--set {full_key}: unknown key; valid keys are: {', '.join(here + k for k in keys(cfg))}")
    current = getattr(cfg, head)
    if len(path) > 1:
        if current is None:  # an optional group that is off: setting a field turns it on with defaults
            kinds = [a for a in typing.get_args(_field_types(type(cfg))[head]) if dataclasses.is_dataclass(a)]
            current = kinds[0]() if kinds else None
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"--set {full_key}: {head} has no fields")
        return dataclasses.replace(cfg, **{head: _set(current, path[1:], value, full_key)})
    return dataclasses.replace(cfg, **{head: _parse(value, _field_types(type(cfg))[head], full_key)})


def apply_overrides(cfg, overrides: Sequence[str], prefix: str = ""):
    """`cfg` with each `key=value` of `overrides` applied (dotted keys into nested configs); errors
    name keys as the user typed them, `prefix` first (`model.` for the model's part of `--set`)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {prefix + item!r}: expected key=value")
        key, value = item.split("=", 1)
        cfg = _set(cfg, key.strip().split("."), value.strip(), prefix + key.strip())
    return cfg


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def to_json(cfg) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def from_dict(cls, data: dict):
    """Rebuild a config tree of type `cls` from `to_dict` output (tuples restored from lists)."""
    hints = _field_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        kind, value = hints[f.name], data[f.name]
        options = [a for a in typing.get_args(kind) if a is not type(None)] or [kind]
        target = options[0] if typing.get_origin(kind) in (typing.Union, types.UnionType) else kind
        if dataclasses.is_dataclass(target) and isinstance(value, dict):
            value = from_dict(target, value)
        elif typing.get_origin(target) is tuple and isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)
