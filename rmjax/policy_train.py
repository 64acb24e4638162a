"""Behavior cloning of the base policy over any iterator of numpy batches.

    batch = {"image": uint8 [B, H, W, 3], "state": float32 [B, 7],
             "instruction": int32 [B, L], "action_bins": int32 [B, 7] in 1..256}

The loss is the cross-entropy of the 7 action bins under teacher forcing (each dim conditioned on
the expert's previous dims), averaged over dims and batch. AdamW with linear warm-up and cosine
decay; one pure jitted step over the split (model, optimizer) state, donated so that XLA updates
it in place.

A run directory holds:
    RUN/config.json        resolved policy, training and data configuration (the run's identity)
    RUN/metrics.jsonl      one JSON line per `log_every` steps (mean loss of the window, ...)
    RUN/loss.png           the loss curve, redrawn at every checkpoint and at the end
    RUN/checkpoints/<step> orbax: model, optimizer, meta (config + action stats), see rmjax.checkpoint

Running again into the same RUN with the same configuration resumes from the latest checkpoint
(the step count continues; the data stream is restarted by the caller's factory, see `train`);
a different configuration is a `ConfigError` and nothing in RUN is touched.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Any, Callable, Iterator, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from rmjax.actions import ActionStats
from rmjax.checkpoint import Checkpointer
from rmjax.config import check_seed
from rmjax.errors import ConfigError, NonFiniteLoss
from rmjax.fileio import (append_json_line, atomic_write_figure, atomic_write_json, read_config, read_json_lines,
                          require_folder, truncate_json_lines)
from rmjax.models.policy import Policy, PolicyConfig, count_params

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
LOSS_PLOT = "loss.png"
CHECKPOINT_DIR = "checkpoints"
BATCH_KEYS = ("image", "state", "instruction", "action_bins")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimization settings of one BC run. Validated on construction; part of the run's identity."""

    steps: int = 2000
    batch_size: int = 64  # recorded for the run's identity; the batch iterator decides the real size
    lr: float = 3e-4
    warmup_frac: float = 0.05  # fraction of `steps` of linear warm-up from 0
    end_lr_ratio: float = 0.1  # the cosine ends at lr * end_lr_ratio
    weight_decay: float = 0.01
    grad_clip: float = 1.0  # global-norm clip; 0 disables
    seed: int = 0  # parameter initialization (the data seed belongs to the data config)
    checkpoint_every: int = 500
    log_every: int = 10
    max_to_keep: int = 3

    def __post_init__(self):
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "max_to_keep"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"train config: {name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ConfigError(f"train config: lr must be > 0, got {self.lr}")
        if not 0 <= self.warmup_frac < 1:
            raise ConfigError(f"train config: warmup_frac must be in [0, 1), got {self.warmup_frac}")
        if not 0 <= self.end_lr_ratio <= 1:
            raise ConfigError(f"train config: end_lr_ratio must be in [0, 1], got {self.end_lr_ratio}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ConfigError("train config: weight_decay and grad_clip must be >= 0")
        check_seed(self.seed, "train config: seed")

    @property
    def warmup_steps(self) -> int:
        return int(self.warmup_frac * self.steps)

    def schedule(self) -> optax.Schedule:
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0, peak_value=self.lr, warmup_steps=self.warmup_steps,
            decay_steps=self.steps, end_value=self.lr * self.end_lr_ratio)

    def optimizer(self) -> optax.GradientTransformation:
        return _optimizer(self)


@functools.lru_cache(maxsize=16)
def _optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """One transformation object per config: `nnx.Optimizer` keeps it in the graphdef, which is
    the jitted step's static argument, so equal configs must give the identical (same hash) object
    for runs in one process to share the compiled step."""
    adamw = optax.adamw(cfg.schedule(), weight_decay=cfg.weight_decay)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adamw) if cfg.grad_clip else adamw


# ---------------------------------------------------------------------------------------------
# The step


def bc_loss(model: Policy, batch: Mapping[str, jax.Array]):
    """Mean cross-entropy over `[B, 7]` teacher-forced bins, and per-dim loss `[7]` / accuracy."""
    bins = batch["action_bins"].astype(jnp.int32)
    logits = model(batch["image"], batch["instruction"], bins, batch.get("state"))  # [B, 7, 256]
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, bins - 1)  # [B, 7]
    accuracy = (jnp.argmax(logits, axis=-1) == bins - 1).mean()
    return ce.mean(), {"loss_per_dim": ce.mean(axis=0), "accuracy": accuracy}


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def train_step(graphdef, state, batch):
    """One AdamW step on the merged (model, optimizer); returns the new state and step metrics."""
    model, optimizer = nnx.merge(graphdef, state)
    (loss, aux), grads = nnx.value_and_grad(bc_loss, has_aux=True)(model, batch)
    optimizer.update(model, grads)
    metrics = {"loss": loss, "grad_norm": optax.global_norm(grads), **aux}
    return nnx.state((model, optimizer)), metrics


@functools.partial(jax.jit, static_argnums=0)
def eval_loss(graphdef, model_state, batch):
    """Loss of a model state on one batch, without updating (for tests and reports)."""
    return bc_loss(nnx.merge(graphdef, model_state), batch)[0]


# ---------------------------------------------------------------------------------------------
# The run directory


def resolved_config(policy: PolicyConfig, train: TrainConfig, data: Mapping[str, Any] | None) -> dict[str, Any]:
    return json.loads(json.dumps({"policy": policy.to_dict(), "train": dataclasses.asdict(train),
                                  "data": dict(data or {})}))


def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(old) | set(new)):
            out += _differences(old.get(key, "<absent>"), new.get(key, "<absent>"), f"{prefix}{key}.")
        return out
    return [] if old == new else [f"{prefix[:-1]}: {old!r} in the run, {new!r} now"]


def check_run_dir(run_dir: str, resolved: Mapping[str, Any]) -> bool:
    """True when `run_dir` already holds this configuration (resume), False when it is new or empty.

    Raises `ConfigError` (touching nothing) when it holds another configuration, or checkpoints
    without a config file.
    """
    require_folder(run_dir, "--out")
    path = os.path.join(run_dir, CONFIG_FILE)
    if os.path.exists(path):
        old = read_config(path, resolved, "use a new --out")
        diffs = _differences(old, dict(resolved))
        if diffs:
            raise ConfigError(f"{run_dir} holds a run with another configuration ({'; '.join(diffs[:5])}"
                              f"{'; ...' if len(diffs) > 5 else ''}); use a new --out or the same settings")
        return True
    if os.path.isdir(os.path.join(run_dir, CHECKPOINT_DIR)) and os.listdir(os.path.join(run_dir, CHECKPOINT_DIR)):
        raise ConfigError(f"{run_dir} has checkpoints but no {CONFIG_FILE}; use a new --out")
    return False


def read_metrics(run_dir: str) -> list[dict[str, Any]]:
    return read_json_lines(os.path.join(run_dir, METRICS_FILE))


def plot_loss(run_dir: str) -> str:
    """Draw `RUN/loss.png` from `RUN/metrics.jsonl`; returns its path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # no global backend switch
    from matplotlib.figure import Figure

    rows = read_metrics(run_dir)
    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if rows:
        ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], label="train loss (window mean)")
        ax.legend()
    ax.set_xlabel("step")
    ax.set_ylabel("cross-entropy (nats per action dim)")
    ax.set_title(f"base policy BC: {os.path.basename(os.path.abspath(run_dir))}")
    ax.grid(alpha=0.3)
    path = os.path.join(run_dir, LOSS_PLOT)
    atomic_write_figure(fig, path)
    return path


def checkpoint_meta(policy: PolicyConfig, stats: ActionStats, resolved: Mapping[str, Any]) -> dict[str, Any]:
    return {"kind": "base_policy", "policy": policy.to_dict(), "stats": stats.to_dict(), "run_config": dict(resolved)}


# ---------------------------------------------------------------------------------------------
# The loop


def _check_batch(batch: Mapping[str, np.ndarray]) -> None:
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise ConfigError(f"training batch lacks {missing}; expected keys {list(BATCH_KEYS)}")
    bins = np.asarray(batch["action_bins"])
    if bins.ndim != 2 or bins.shape[1] != 7 or bins.min() < 1 or bins.max() > 256:
        raise ConfigError(f"action_bins must be int [B, 7] in 1..256, got shape {bins.shape}, "
                          f"range {bins.min()}..{bins.max()}")


def train(run_dir: str, policy: PolicyConfig, cfg: TrainConfig, batches: Iterator | Callable[[int], Iterator],
          stats: ActionStats, data: Mapping[str, Any] | None = None, progress: bool = True) -> dict[str, Any]:
    """Train (or resume) a BC run in `run_dir`; returns a summary dict.

    `batches` is an iterator of numpy batches, or a factory `start_step -> iterator` so that a
    resumed run can start its data stream afresh (e.g. reseeded by the step). `data` describes
    the data source (it joins `config.json` and the run's identity).
    """
    run_dir = os.path.abspath(run_dir)
    resolved = resolved_config(policy, cfg, data)
    resume = check_run_dir(run_dir, resolved)
    os.makedirs(run_dir, exist_ok=True)
    if not resume:
        atomic_write_json(os.path.join(run_dir, CONFIG_FILE), resolved)

    def fresh():
        model = Policy(policy, rngs=nnx.Rngs(params=cfg.seed))
        return model, nnx.Optimizer(model, cfg.optimizer(), wrt=nnx.Param)

    ckpt = Checkpointer(os.path.join(run_dir, CHECKPOINT_DIR), max_to_keep=cfg.max_to_keep)
    start = ckpt.latest_step() or 0
    # Per-step metrics since the last log line: saved with each checkpoint, so the first line after
    # a resume averages the same steps as an uninterrupted run's (checkpoint_every need not divide
    # by log_every).
    window: list[dict[str, Any]] = []
    if start:  # restored into the structure alone: nothing is initialized only to be overwritten
        model, optimizer = nnx.eval_shape(fresh)
        restored = ckpt.restore({"model": nnx.state(model), "optimizer": nnx.state(optimizer)}, start)
        nnx.update(model, restored["model"])
        nnx.update(optimizer, restored["optimizer"])
        window = [{k: np.asarray(v, np.float32) for k, v in m.items()} for m in ckpt.meta(start).get("log_window", [])]
    else:  # one compiled program; eager, every parameter's initializer compiles on its own
        model, optimizer = nnx.jit(fresh)()
    metrics_path = os.path.join(run_dir, METRICS_FILE)
    truncate_json_lines(metrics_path, start)  # lines after the checkpoint (or all, with none) are logged again
    params = count_params(model)
    graphdef, state = nnx.split((model, optimizer))
    # Commit fresh and restored arrays alike to one device: jit's cache tells committed (orbax's)
    # from uncommitted (freshly initialized) arguments, and would compile the step twice.
    # (Sharded placement over a device mesh is the sharding issue's job.)
    state = jax.device_put(state, jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))
    meta = checkpoint_meta(policy, stats, resolved)
    schedule = cfg.schedule()

    def save(step, state, window):
        # The merged modules share the state's arrays; the save finishes before the next step donates them.
        model_now, optimizer_now = nnx.merge(graphdef, state)
        pending = [{k: np.asarray(v).tolist() for k, v in m.items()} for m in jax.device_get(window)]
        ckpt.save(step, {"model": nnx.state(model_now), "optimizer": nnx.state(optimizer_now)},
                  {**meta, "log_window": pending})
        plot_loss(run_dir)

    stream = batches(start) if callable(batches) else batches
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, desc="policy train", unit="step",
               dynamic_ncols=True)
    t0 = time.perf_counter()
    # Every step's loss and gradient norm finite since the last check, kept on the device (no sync
    # per step) and checked before each log line and save: a NaN update must never be saved.
    finite, checked_at = jnp.array(True), start

    def check(done):
        nonlocal finite, checked_at
        if not bool(finite):
            raise NonFiniteLoss(f"non-finite loss or gradient norm in steps {checked_at + 1}..{done}; stopped "
                                f"without saving them, last good checkpoint: {ckpt.latest_step() or 'none'}")
        checked_at = done

    try:
        for step in range(start, cfg.steps):
            try:
                batch = next(stream)
            except StopIteration:
                raise ConfigError(f"the batch iterator ended after {step - start} batches; training needs "
                                  f"{cfg.steps - start} (pass an endless iterator, e.g. bc_batches)") from None
            if step == start:
                _check_batch(batch)
            state, metrics = train_step(graphdef, state, {k: jnp.asarray(batch[k]) for k in BATCH_KEYS})
            window.append(metrics)
            finite = finite & jnp.isfinite(metrics["loss"]) & jnp.isfinite(metrics["grad_norm"])
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                check(done)
                mean = jax.device_get(jax.tree.map(lambda *xs: jnp.mean(jnp.stack(xs), axis=0), *window))
                row = {"step": done, "loss": float(mean["loss"]), "accuracy": float(mean["accuracy"]),
                       "grad_norm": float(mean["grad_norm"]), "lr": float(schedule(step)),
                       "loss_per_dim": [round(float(x), 5) for x in mean["loss_per_dim"]],
                       "time_s": round(time.perf_counter() - t0, 3)}
                append_json_line(metrics_path, row)
                window = []
                bar.set_postfix(loss=f"{row['loss']:.3f}")
            bar.update(1)
            if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                check(done)
                save(done, state, window)
    finally:
        bar.close()
        ckpt.close()
    if not os.path.exists(os.path.join(run_dir, LOSS_PLOT)):
        plot_loss(run_dir)
    rows = read_metrics(run_dir)
    return {"run_dir": run_dir, "steps": cfg.steps, "resumed_from": start, "params": params,
            "initial_loss": rows[0]["loss"] if rows else None, "final_loss": rows[-1]["loss"] if rows else None,
            "final_accuracy": rows[-1]["accuracy"] if rows else None,
            "train_seconds": round(time.perf_counter() - t0, 2)}
