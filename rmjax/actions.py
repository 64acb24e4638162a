"""The action vocabulary every stage shares: statistics, normalization, 256-bin tokens, NRMSE.

An action is 7 floats `[dx, dy, dz, droll, dpitch, dyaw, gripper]` (Bridge V2; gripper 1 = open,
0 = closed). Conventions follow OpenVLA so that its checkpoints and statistics interoperate:

- the first 6 dims are normalized with the 1st/99th percentiles,
  `x' = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)`; the gripper is left as it is;
- a normalized value is cut into 256 bins with edges `linspace(-1, 1, 256)`; bin `d` in 1..256
  (`digitize`) becomes token id `V - d`, so actions take the last 256 ids of a vocabulary of size
  `V`; an id decodes to the centre of its bin, `centers[clip(V - id - 1, 0, 254)]`;
- NRMSE divides each dim's error by its q01..q99 range (the gripper's range is 1) before the RMS.

Every function takes numpy or JAX arrays with any leading batch shape `[..., 7]` and returns the
same kind, so the same code serves the TensorFlow-side reader and jitted JAX code.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from rmjax.errors import ConfigError

ACTION_DIM = 7
NUM_NORMALIZED = 6  # translation + rotation; the gripper (last dim) stays in [0, 1]
NUM_BINS = 256
NORM_EPS = 1e-8
STAT_FIELDS = ("mean", "std", "min", "max", "q01", "q99")

BIN_EDGES = np.linspace(-1.0, 1.0, NUM_BINS)  # [256]
BIN_CENTERS = (BIN_EDGES[:-1] + BIN_EDGES[1:]) / 2.0  # [255]
HALF_BIN = (BIN_EDGES[1] - BIN_EDGES[0]) / 2.0


def _xp(*arrays):
    """numpy for host arrays, jax.numpy for JAX arrays and tracers (so jit works)."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


@dataclasses.dataclass(frozen=True)
class ActionStats:
    """Per-dim action statistics over all transitions of a dataset, each `[7]` float64.

    `num_transitions` is how many actions they were computed from (None for published constants).
    """

    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    num_transitions: int | None = None

    def __post_init__(self):
        for name in STAT_FIELDS:
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (ACTION_DIM,):
                raise ConfigError(f"action stats: '{name}' has shape {value.shape}, expected ({ACTION_DIM},)")
            if not np.all(np.isfinite(value)):
                raise ConfigError(f"action stats: '{name}' has non-finite values {value.tolist()}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.q99 < self.q01):
            raise ConfigError(f"action stats: q99 {self.q99.tolist()} is below q01 {self.q01.tolist()}")

    @classmethod
    def from_actions(cls, actions: np.ndarray) -> "ActionStats":
        """Statistics of `actions [N, 7]`: mean, population std, min, max, 1%/99% quantiles."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] == 0:
            raise ConfigError(f"action stats need actions of shape [N>0, {ACTION_DIM}], got {a.shape}")
        return cls(mean=a.mean(0), std=a.std(0), min=a.min(0), max=a.max(0),
                   q01=np.quantile(a, 0.01, axis=0), q99=np.quantile(a, 0.99, axis=0),
                   num_transitions=int(a.shape[0]))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {name: getattr(self, name).tolist() for name in STAT_FIELDS}
        out["num_transitions"] = self.num_transitions
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ActionStats":
        missing = [name for name in STAT_FIELDS if name not in d]
        if missing:
            raise ConfigError(f"action stats: missing fields {missing}")
        return cls(**{name: np.asarray(d[name]) for name in STAT_FIELDS},
                   num_transitions=d.get("num_transitions"))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


# Bridge V2 (`bridge_orig`) action statistics as OpenVLA publishes them. mean/std/q01/q99 are
# DESIGN.md's 6-decimal values; min/max are OpenVLA's dataset_statistics for the same dataset.
BRIDGE_V2_STATS = ActionStats(
    q01=np.array([-0.028727, -0.041703, -0.026094, -0.080921, -0.092887, -0.207183, 0.0]),
    q99=np.array([0.028310, 0.040855, 0.040162, 0.081920, 0.077929, 0.203826, 1.0]),
    mean=np.array([0.000233, 0.000130, -0.000128, -0.000156, -0.000404, 0.000236, 0.576458]),
    std=np.array([0.009766, 0.013689, 0.012667, 0.028534, 0.030638, 0.076914, 0.497370]),
    min=np.array([-0.400751, -0.138748, -0.225539, -3.201079, -1.861811, -6.279076, 0.0]),
    max=np.array([0.416912, 0.258648, 0.212182, 3.122202, 1.861811, 6.280478, 1.0]),
)


def _check_last_dim(x, what: str):
    if x.shape[-1:] != (ACTION_DIM,):
        raise ValueError(f"{what}: expected a last dimension of {ACTION_DIM}, got shape {tuple(x.shape)}")


def normalize(actions, stats: ActionStats = BRIDGE_V2_STATS):
    """Raw actions `[..., 7]` -> normalized `[..., 7]`: dims 0..5 into [-1, 1], gripper unchanged."""
    xp = _xp(actions)
    a = xp.asarray(actions)
    _check_last_dim(a, "normalize")
    lo, hi = stats.q01[:NUM_NORMALIZED], stats.q99[:NUM_NORMALIZED]
    head = xp.clip(2.0 * (a[..., :NUM_NORMALIZED] - lo) / (hi - lo + NORM_EPS) - 1.0, -1.0, 1.0)
    return xp.concatenate([head.astype(a.dtype), a[..., NUM_NORMALIZED:]], axis=-1)


def unnormalize(normalized, stats: ActionStats = BRIDGE_V2_STATS):
    """Normalized actions `[..., 7]` -> raw `[..., 7]` (inverse of `normalize` inside q01..q99).

    The gripper is clipped into its absolute range [0, 1]: half the 256 tokens decode below 0 (no
    Bridge action has them; a uniform random token lands there half the time), and an action
    outside the action space would be compared with NRMSE over a range of 1 it exceeds. The sim
    executes the clipped value, so nothing executed changes."""
    xp = _xp(normalized)
    x = xp.asarray(normalized)
    _check_last_dim(x, "unnormalize")
    lo, hi = stats.q01[:NUM_NORMALIZED], stats.q99[:NUM_NORMALIZED]
    head = 0.5 * (x[..., :NUM_NORMALIZED] + 1.0) * (hi - lo) + lo
    return xp.concatenate([head.astype(x.dtype), xp.clip(x[..., NUM_NORMALIZED:], 0.0, 1.0)], axis=-1)


def _check_vocab(vocab_size: int):
    if int(vocab_size) <= NUM_BINS:
        raise ConfigError(f"vocab_size must exceed the {NUM_BINS} action tokens, got {vocab_size}")


def tokenize(normalized, vocab_size: int):
    """Normalized actions `[..., 7]` -> int32 token ids `[..., 7]` in `[V - 256, V - 1]`."""
    _check_vocab(vocab_size)
    xp = _xp(normalized)
    x = xp.asarray(normalized)
    _check_last_dim(x, "tokenize")
    # Values are clipped first so that anything at or past the edges lands in bins 1 and 256.
    bins = xp.digitize(xp.clip(x, -1.0, 1.0), xp.asarray(BIN_EDGES, dtype=x.dtype))
    return (vocab_size - bins).astype(np.int32)


def bins_to_normalized(bins):
    """Bin numbers `d` in 1..256 (any shape) -> bin centres, float32; bins 255 and 256 share the last."""
    xp = _xp(bins)
    return xp.asarray(BIN_CENTERS, dtype=np.float32)[xp.clip(xp.asarray(bins) - 1, 0, NUM_BINS - 2)]


def detokenize(token_ids, vocab_size: int):
    """Token ids `[..., 7]` -> normalized actions `[..., 7]` (bin centres, float32)."""
    _check_vocab(vocab_size)
    ids = _xp(token_ids).asarray(token_ids)
    _check_last_dim(ids, "detokenize")
    return bins_to_normalized(vocab_size - ids)


def encode(actions, vocab_size: int, stats: ActionStats = BRIDGE_V2_STATS):
    """Raw actions `[..., 7]` -> token ids `[..., 7]`."""
    return tokenize(normalize(actions, stats), vocab_size)


def decode(token_ids, vocab_size: int, stats: ActionStats = BRIDGE_V2_STATS):
    """Token ids `[..., 7]` -> raw actions `[..., 7]`."""
    return unnormalize(detokenize(token_ids, vocab_size), stats)


def nrmse_scale(stats: ActionStats = BRIDGE_V2_STATS) -> np.ndarray:
    """The per-dim divisor of NRMSE, `[7]`: q99 - q01 for dims 0..5 and 1 for the gripper.

    A dim that never varies in the data (q01 == q99, e.g. roll and pitch of a scripted expert)
    would make the formula 0/0; such a dim is measured in raw units instead (divisor 1).
    """
    scale = stats.q99 - stats.q01
    scale = np.concatenate([scale[:NUM_NORMALIZED], np.ones(ACTION_DIM - NUM_NORMALIZED)])
    return np.where(scale > 0, scale, 1.0)


def nrmse(actions, reference, stats: ActionStats = BRIDGE_V2_STATS):
    """`sqrt(mean_d(((a_d - a*_d) / range_d)^2))` over all 7 dims; `[..., 7]` x `[..., 7]` -> `[...]`.

    Shapes broadcast, so candidates `[B, K, 7]` against `a* [B, 1, 7]` give `[B, K]`.
    """
    xp = _xp(actions, reference)
    a, ref = xp.asarray(actions), xp.asarray(reference)
    _check_last_dim(a, "nrmse actions")
    _check_last_dim(ref, "nrmse reference")
    scale = xp.asarray(nrmse_scale(stats), dtype=xp.result_type(a, ref, np.float32))
    return xp.sqrt(xp.mean(((a - ref) / scale) ** 2, axis=-1))
