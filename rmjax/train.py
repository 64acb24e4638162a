"""Sharded training of a reward model over any iterator of grouped batches.

One pure step function, jitted with explicit in/out shardings and donated state:

    state, metrics = train_step(state, batch)     # state = nnx.state((model, optimizer))

on a `(data, fsdp, tensor)` mesh (`rmjax.sharding`), with parameters placed by their logical axes.
Around it, `fit` keeps a run directory that survives anything: the resolved config is checked on
every start (a different one is an error), orbax checkpoints hold the model, optimizer and step,
and each process's loader position is saved beside them (`loader_states/`), so a re-run after
`kill -9` resumes at the exact next batch and reaches the same parameters; SIGTERM saves and exits
cleanly (every process at one agreed step under jax.distributed); a non-finite loss or gradient stops
the run before anything is saved from it; a checkpoint that cannot be restored is reported and the
one before it is used (none restoring is an error, not a fresh start). Metrics go to
`metrics.jsonl` and TensorBoard event files.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import signal
import sys
import time
import types
from typing import Any, Callable, Iterator, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from flax import nnx
from jax.experimental import multihost_utils
from tqdm import tqdm

from rmjax import config as config_lib
from rmjax.checkpoint import (check_shapes, checkpoint_manager, item_metadata_tree, restore_first_of_pair,
                              tree_shapes)
from rmjax.errors import ConfigError, DataError, NonFiniteLoss, UserError, brief
from rmjax.fileio import (append_json_line, atomic_write_bytes, atomic_write_text, read_config,
                          read_json_lines, read_json_object, require_folder, truncate_json_lines)
from rmjax.inflight import one_ahead
from rmjax.losses import grouped_margin_bradley_terry, rmse_regression
from rmjax.sharding import batch_sharding, make_mesh, state_shardings

LOSSES = ("bt", "regression")


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Mesh axis sizes; `data = -1` takes every device the other two leave."""

    data: int = -1
    fsdp: int = 1
    tensor: int = 1

    def sizes(self, num_devices: int) -> tuple[int, int, int]:
        if self.fsdp < 1 or self.tensor < 1 or num_devices % (self.fsdp * self.tensor):
            raise ConfigError(f"mesh fsdp={self.fsdp} x tensor={self.tensor} does not divide {num_devices} devices")
        data = num_devices // (self.fsdp * self.tensor) if self.data == -1 else self.data
        return data, self.fsdp, self.tensor


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Adam with the paper's defaults: lr 2e-5, constant after 3% linear warm-up, clip 0.3, no decay."""

    lr: float = 2e-5
    warmup_frac: float = 0.03
    weight_decay: float = 0.0
    grad_clip: float = 0.3
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8

    def __post_init__(self):
        if self.lr <= 0 or not 0 <= self.warmup_frac < 1 or self.grad_clip <= 0:
            raise ConfigError(f"optim: need lr > 0, 0 <= warmup_frac < 1, grad_clip > 0; got {self}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    groups_per_batch: int = 8
    loss: str = "bt"  # margin Bradley-Terry, or the RMSE-regression ablation
    alpha: float = 0.1  # BT margin weight
    seed: int = 0
    log_every: int = 10
    eval_every: int = 100
    eval_batches: int = 0  # 0: the whole held-out set
    checkpoint_every: int = 100
    keep_checkpoints: int = 3
    async_checkpoints: bool = True
    mesh: MeshConfig = MeshConfig()
    optim: OptimConfig = OptimConfig()

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise ConfigError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        for name in ("steps", "groups_per_batch", "log_every", "eval_every", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.alpha < 0:
            raise ConfigError(f"alpha must be >= 0, got {self.alpha}")
        config_lib.check_seed(self.seed, "train.seed")


def lr_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 over `warmup_frac` of the steps, then constant; no warm-up at all (the
    first update at full lr) when that rounds to 0 steps. Indexed by updates done: the update of step
    n (1-based) uses schedule(n - 1)."""
    warmup = int(round(cfg.optim.warmup_frac * cfg.steps))
    if warmup == 0:
        return optax.constant_schedule(cfg.optim.lr)
    return optax.join_schedules([optax.linear_schedule(0.0, cfg.optim.lr, warmup),
                                 optax.constant_schedule(cfg.optim.lr)], [warmup])


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.optim.grad_clip),
                       optax.adamw(lr_schedule(cfg), b1=cfg.optim.b1, b2=cfg.optim.b2, eps=cfg.optim.eps,
                                   weight_decay=cfg.optim.weight_decay))


def group_loss(cfg: TrainConfig, rewards: jax.Array, batch: dict):
    """Loss and metrics of rewards `[G, K]` against the batch's `nrmse`/`valid` `[G, K]`."""
    if cfg.loss == "bt":
        return grouped_margin_bradley_terry(rewards, batch["nrmse"], batch["valid"], cfg.alpha)
    return rmse_regression(rewards, batch["nrmse"], batch["valid"])


class StatefulBatches(Protocol):
    """A batch iterator whose position can be saved and restored (grain's DataLoader iterator)."""

    def __next__(self) -> dict: ...
    def get_state(self) -> bytes: ...
    def set_state(self, state: bytes) -> None: ...


@dataclasses.dataclass
class Task:
    """What `fit` needs to know about the model, kept apart from the loop itself."""

    build_model: Callable[[nnx.Rngs], nnx.Module]  # fresh model from a seed
    forward: Callable[[nnx.Module, dict], jax.Array]  # (model, device batch) -> rewards [G, K]
    prepare: Callable[[dict], dict]  # host numpy batch -> arrays the forward takes (same leading G)
    trainable: Any = nnx.Param  # nnx filter of what the optimizer updates (LoRA params only, say)
    flops_per_group: float | None = None  # forward+backward FLOPs of one group, for MFU


class _TensorBoard:
    """Scalars to TensorBoard event files, without TensorFlow."""

    def __init__(self, folder: str):
        # tensorboard's file I/O imports TensorFlow when it is installed, unless this marker module
        # exists; the training process has no use for TensorFlow (its stub does the file writes).
        sys.modules.setdefault("tensorboard.compat.notf", types.ModuleType("tensorboard.compat.notf"))
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = event_pb2, summary_pb2
        self.writer = EventFileWriter(folder)

    def scalars(self, step: int, values: dict[str, float]) -> None:
        summary = self._summary.Summary(value=[self._summary.Summary.Value(tag=k, simple_value=float(v))
                                               for k, v in values.items()])
        self.writer.add_event(self._event.Event(wall_time=time.time(), step=step, summary=summary))

    def close(self):
        self.writer.close()


class Run:
    """The run directory: resolved config, checkpoints, metrics."""

    def __init__(self, run_dir: str, resolved: dict, cfg: TrainConfig):
        self.dir = os.path.abspath(run_dir)
        resolved = json.loads(json.dumps(resolved))  # tuples become lists, as they are stored
        require_folder(self.dir, "--run")
        path = os.path.join(self.dir, "config.json")
        if os.path.exists(path):
            existing = read_config(path, resolved, "restore it or use a new --run")
            # A key absent there reads as None: a run from before a field existed (with a None
            # default) resumes; the file is rewritten with the field below.
            diff = _diff(existing, resolved)
            if diff:
                raise ConfigError(f"run {run_dir} was started with another config ({diff}); use a new --run "
                                  f"or the same flags to resume")
        os.makedirs(self.dir, exist_ok=True)
        atomic_write_text(path, json.dumps(resolved, indent=2, sort_keys=True) + "\n")
        options = ocp.CheckpointManagerOptions(max_to_keep=cfg.keep_checkpoints,
                                               enable_async_checkpointing=cfg.async_checkpoints)
        self.manager = checkpoint_manager(os.path.join(self.dir, "checkpoints"), options)
        self.metrics = os.path.join(self.dir, "metrics.jsonl")

    def save(self, step: int, state, loader_state: bytes, meta: dict) -> None:
        # The loader's position is per process (each reads its own slice of the shards, and grain
        # checks the slice when it restores), but orbax writes JSON items from process 0 alone: each
        # process writes its own file, before the checkpoint exists, so a finished one has them all.
        atomic_write_bytes(self._loader_path(step), loader_state)
        meta = {**meta, "process_count": jax.process_count()}
        items = {"state": ocp.args.StandardSave(state), "meta": ocp.args.JsonSave(meta)}
        self.manager.save(step, args=ocp.args.Composite(**items), force=True)
        # Not `all_steps()` alone: orbax drops a rotated step from it at once, but deletes its folder
        # only once this (asynchronous) save is committed, and until then that step is the newest
        # complete checkpoint, which a crash now would resume from: its loader position must stay.
        self._prune_loader_states(keep=set(checkpoint_steps(self.dir)) | set(self.manager.all_steps()) | {step})

    def _loader_path(self, step: int) -> str:
        return os.path.join(self.dir, "loader_states", f"{step}-process{jax.process_index()}.json")

    def _prune_loader_states(self, keep: set[int]) -> None:
        """Remove this process's loader positions of the checkpoints orbax no longer keeps."""
        folder, mine = os.path.join(self.dir, "loader_states"), f"-process{jax.process_index()}.json"
        for name in os.listdir(folder) if os.path.isdir(folder) else ():
            step = name[:-len(mine)] if name.endswith(mine) else ""
            if step.isdigit() and int(step) not in keep:
                os.remove(os.path.join(folder, name))

    def restore_latest(self, abstract_state) -> tuple[int, Any, bytes, dict] | None:
        """The newest checkpoint that restores, with this process's loader position (None for a run
        with no checkpoints).

        Checkpoints newer than that one are reported and moved aside. If none restores, nothing is
        moved and it is an error: a cause that fails them all (a changed model config, too little
        memory, a storage fault) is not damage, and starting again from step 0 would quietly throw
        the run away."""
        failed = []
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                items = {"state": ocp.args.StandardRestore(abstract_state), "meta": ocp.args.JsonRestore()}
                restored = self.manager.restore(step, args=ocp.args.Composite(**items))
            except Exception as e:  # orbax raises many types for damaged files
                failed.append((step, brief(e)))
                continue
            meta, path = restored["meta"], self._loader_path(step)
            saved_by = meta.get("process_count", 1)
            if saved_by != jax.process_count():
                raise ConfigError(f"checkpoint {step} in {self.dir} was saved by {saved_by} processes and this run "
                                  f"has {jax.process_count()}: each process resumes its own slice of the data, so "
                                  f"resume with {saved_by} processes or use a new --run")
            if not os.path.exists(path):
                raise ConfigError(f"checkpoint {step} in {self.dir} has no loader position for process "
                                  f"{jax.process_index()} ({path} is missing); resuming would replay the data from "
                                  f"the start: restore the file or use a new --run")
            with open(path, "rb") as f:
                loader_state = f.read()
            for bad, why in failed:  # only once this one resumes: a refusal above leaves them all in place
                self._move_aside(bad, why, step)
            return step, restored["state"], loader_state, meta
        if failed:
            step, why = failed[0]
            raise ConfigError(f"none of the {len(failed)} checkpoints in {self.dir}/checkpoints can be restored "
                              f"(newest, {step}: {why}); nothing was moved. Fix the cause and rerun (another "
                              f"model config? too little memory?); if they are damaged, move the checkpoints "
                              f"folder aside to start over")
        return None

    def _move_aside(self, step: int, why: str, resumed: int) -> None:
        """Move checkpoint `step` to unreadable_checkpoints/: not deleted, as a person may want to
        look at it; and out of the way of the step number, which training will reach and save again.
        Under jax.distributed every process shares the run folder and fails on the same files: one
        process moves, and all wait for the move before any looks at the checkpoints again."""
        aside = None
        if jax.process_index() == 0:
            aside = os.path.join(self.dir, "unreadable_checkpoints", f"{step}-{int(time.time())}")
            os.makedirs(os.path.dirname(aside), exist_ok=True)
            os.replace(os.path.join(self.dir, "checkpoints", str(step)), aside)
        if jax.process_count() > 1:
            multihost_utils.sync_global_devices(f"rmjax: checkpoint {step} moved aside")
        self.manager.reload()
        where = f"moved to {aside}" if aside else "moved aside by process 0"
        print(f"rmjax: warning: checkpoint {step} in {self.dir} cannot be restored ({why}); {where}, "
              f"resuming from checkpoint {resumed}", file=sys.stderr)

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()
        self._prune_loader_states(keep=set(checkpoint_steps(self.dir)))


class _StopOnSigterm:
    """When to save and stop after a SIGTERM. One process: at the step it arrives in. Under
    jax.distributed, SIGTERM may reach some processes only, and one that saved and left alone would
    leave the others waiting on it in the next collective; jax's preemption service (which installs
    its own SIGTERM handler at `jax.distributed.initialize`, so none is installed here) tells every
    process of it and names one step, after every process's current one, at which all of them stop."""

    def __init__(self):
        self.signal = None
        self.distributed = jax.process_count() > 1
        if not self.distributed:
            self.previous = signal.signal(signal.SIGTERM, lambda signum, frame: setattr(self, "signal", signum))

    def now(self, step: int) -> bool:
        """Called by every process after every step (the preemption service needs each one)."""
        if self.distributed:
            return multihost_utils.reached_preemption_sync_point(step)
        return self.signal is not None

    def close(self):
        if not self.distributed:
            signal.signal(signal.SIGTERM, self.previous)


def _diff(a: dict, b: dict, prefix: str = "") -> str:
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            inner = _diff(x, y, f"{prefix}{k}.")
            if inner:
                out.append(inner)
        elif x != y:
            out.append(f"{prefix}{k}: {x!r} there vs {y!r} now")
    return ", ".join(out)


def build_state(task: Task, cfg: TrainConfig, mesh, model_state=None, abstract_state=None) -> tuple[Any, Any, Any]:
    """(graphdef, sharded state, state shardings) of model + a fresh optimizer on the mesh.

    The model's weights are `model_state` (restored ones, placed as `abstract_train_state` places
    them) or, without it, freshly initialized op by op: one jit of a whole random initialization had
    not finished compiling after 250 s for llava-7b on an H100, where the op-by-op build took 9.6 s
    (BENCHMARKS.md, 2026-12-22). Only the optimizer (zeros and a count) is built in a jit.
    `abstract_state` is `abstract_train_state(task, cfg, mesh)` where the caller already has it."""
    tx = make_optimizer(cfg)
    graphdef, abstract, shardings = abstract_state or abstract_train_state(task, cfg, mesh)
    model_def = nnx.graphdef(nnx.merge(graphdef, abstract)[0])
    if model_state is None:
        # One of this process's mesh devices holds the whole model for a moment; every process
        # builds the same values from the seed, and each keeps only its own shards of them.
        local = next(d for d in mesh.devices.flat if d.process_index == jax.process_index())
        with jax.default_device(local), nnx.use_eager_sharding(False):
            fresh = nnx.state(task.build_model(nnx.Rngs(cfg.seed)))
        model_state = jax.tree.map(lambda x, s: jax.make_array_from_callback(x.shape, s, lambda index: x[index]),
                                   fresh, shardings[0])
        del fresh

    def with_optimizer(weights):
        with nnx.use_eager_sharding(False):
            model = nnx.merge(model_def, weights)
            return nnx.state((model, nnx.Optimizer(model, tx, wrt=task.trainable)))

    state = jax.jit(with_optimizer, out_shardings=shardings, donate_argnums=0)(model_state)
    return graphdef, state, shardings


def abstract_train_state(task: Task, cfg: TrainConfig, mesh) -> tuple[Any, Any, Any]:
    """(graphdef, state of shape-dtype-sharding leaves, shardings) of model + optimizer: nothing
    is allocated, so a checkpoint can be restored straight into its place."""
    tx = make_optimizer(cfg)
    with nnx.use_eager_sharding(False):
        abstract = nnx.eval_shape(lambda: (lambda m: (m, nnx.Optimizer(m, tx, wrt=task.trainable)))(
            task.build_model(nnx.Rngs(cfg.seed))))
    graphdef, abstract_state = nnx.split(abstract)
    shardings = state_shardings(abstract_state, mesh)
    placed = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract_state, shardings)
    return graphdef, placed, shardings


def make_train_step(task: Task, cfg: TrainConfig, graphdef, shardings, mesh, batch_example: dict):
    batch_sh = {k: batch_sharding(mesh, np.ndim(v)) for k, v in batch_example.items()}

    def train_step(state, batch):
        model, optimizer = nnx.merge(graphdef, state)

        def loss_fn(m):
            rewards = task.forward(m, batch)
            return group_loss(cfg, rewards.astype(jnp.float32), batch)

        grad_fn = nnx.value_and_grad(loss_fn, argnums=nnx.DiffState(0, task.trainable), has_aux=True)
        (loss, metrics), grads = grad_fn(model)
        optimizer.update(model, grads)
        metrics = dict(metrics, loss=loss, grad_norm=optax.global_norm(grads))
        return nnx.state((model, optimizer)), metrics

    return jax.jit(train_step, in_shardings=(shardings, batch_sh), out_shardings=(shardings, None),
                   donate_argnums=(0,)), batch_sh


def make_eval_step(task: Task, cfg: TrainConfig, graphdef, shardings, batch_sh):
    def eval_step(state, batch):
        model, _ = nnx.merge(graphdef, state)
        _, metrics = group_loss(cfg, task.forward(model, batch).astype(jnp.float32), batch)
        return metrics

    return jax.jit(eval_step, in_shardings=(shardings, batch_sh))


def evaluate(eval_step, state, batches: Iterator[dict], prepare, batch_sh, limit: int) -> dict:
    """Pair-weighted held-out pairwise accuracy over up to `limit` batches (0: all)."""
    pairs = correct = 0.0
    calls = (eval_step(state, _to_device(prepare(batch), batch_sh))
             for batch in (itertools.islice(batches, limit) if limit else batches))
    for m in one_ahead(calls):
        m = jax.device_get(m)
        pairs += float(m["pairs"])
        correct += float(m["pairwise_accuracy"]) * float(m["pairs"])
    return {"eval_pairwise_accuracy": correct / pairs if pairs else float("nan"), "eval_pairs": pairs}


def _to_device(batch: dict, shardings: dict) -> dict:
    """This process's slice of the global batch -> global arrays (the whole batch on one process)."""
    return {k: jax.make_array_from_process_local_data(shardings[k], np.asarray(v)) for k, v in batch.items()}


class BatchesRanOut(UserError):
    """The training batches ended before `TrainConfig.steps` (a loader with a finite num_epochs)."""


def _next_batch(batches, done: int, steps: int, run) -> dict:
    try:
        return next(batches)
    except StopIteration:
        saved = " (saved as a checkpoint there)" if done and jax.process_count() == 1 else ""
        raise BatchesRanOut(f"the training batches ran out after step {done} of {steps}{saved} in {run.dir}: the "
                            f"loader makes fewer batches than the run's steps (LoaderConfig num_epochs="
                            f"None repeats the data; or lower TrainConfig steps)") from None


def fit(task: Task, cfg: TrainConfig, run_dir: str, resolved_config: dict,
        make_batches: Callable[[], StatefulBatches], make_eval_batches: Callable[[], Iterator[dict]] | None = None,
        progress: bool = True, devices=None, init_from: str | None = None) -> dict:
    """Train for `cfg.steps` steps in `run_dir`, resuming from its latest checkpoint.

    A new run starts from the model weights of `init_from`'s newest checkpoint when given (a run of
    `rmjax convert llava` or an earlier training run), with a fresh optimizer, step count and data order.

    `make_batches()` returns a fresh stateful iterator of host batches (dict of numpy arrays with
    a leading group dim G); `make_eval_batches()` a fresh iterator over held-out batches.
    Returns the last logged metrics.
    """
    devices = list(jax.devices() if devices is None else devices)
    mesh = make_mesh(*cfg.mesh.sizes(len(devices)), devices=devices)
    # groups_per_batch is global; each process's loader yields groups_per_batch / process_count.
    if cfg.groups_per_batch % (mesh.shape["data"] * mesh.shape["fsdp"]) or cfg.groups_per_batch % jax.process_count():
        raise ConfigError(f"groups_per_batch {cfg.groups_per_batch} must divide over data x fsdp = "
                          f"{mesh.shape['data'] * mesh.shape['fsdp']} devices")
    run = Run(run_dir, resolved_config, cfg)
    # Restored into shape-only targets: a resumed run or one started from --init never builds
    # random weights only to replace them.
    graphdef, target, shardings = abstract_train_state(task, cfg, mesh)
    batches = make_batches()
    start = 0
    restored = run.restore_latest(target)
    if restored is not None:
        start, state, loader_state, _ = restored
        batches.set_state(loader_state)
    else:
        # From init_from: its model's weights, with a fresh optimizer, step count and data order.
        pretrained = restore_weights(init_from, target[0])[1] if init_from else None
        graphdef, state, shardings = build_state(task, cfg, mesh, pretrained, (graphdef, target, shardings))
    # Every process trains; only the first writes the logs (a shared run folder would get one copy
    # of each line per process). Lines after the checkpoint we resume from are logged again.
    primary = jax.process_index() == 0
    if start >= cfg.steps:  # a finished run: nothing to train, and no batch to read (there may be none left)
        run.close()
        logged = read_json_lines(run.metrics)
        return logged[-1] if logged else {}
    if primary:
        truncate_json_lines(run.metrics, start)
    first = task.prepare(_next_batch(batches, start, cfg.steps, run))
    train_step, batch_sh = make_train_step(task, cfg, graphdef, shardings, mesh, first)
    eval_step = make_eval_step(task, cfg, graphdef, shardings, batch_sh) if make_eval_batches else None

    stop = _StopOnSigterm()
    tb = _TensorBoard(os.path.join(run.dir, "tensorboard")) if primary else None
    bar = tqdm(total=cfg.steps, initial=start, unit="step", file=sys.stderr, disable=not progress, desc="train")
    schedule = lr_schedule(cfg)
    last: dict = {}
    batch = first
    t_log, groups_since = time.perf_counter(), 0

    def read(done: int, metrics: dict) -> dict:
        """Step `done`'s metrics on the host, stopping the run if they are not finite."""
        nonlocal groups_since
        metrics = jax.device_get(metrics)
        # The gradient too: a finite loss (of the parameters before the update) with an inf
        # gradient has already written NaN into the parameters, which must not be saved.
        if not (math.isfinite(float(metrics["loss"])) and math.isfinite(float(metrics["grad_norm"]))):
            kept = run.manager.latest_step()
            raise NonFiniteLoss(f"non-finite loss ({metrics['loss']}) or gradient norm ({metrics['grad_norm']}) "
                                f"at step {done}; stopped without saving it, last good checkpoint: "
                                f"{kept if kept is not None else 'none'}")
        bar.update(1)
        groups_since += cfg.groups_per_batch
        return metrics

    def record(done: int, metrics: dict) -> dict:
        nonlocal t_log, groups_since
        dt = time.perf_counter() - t_log
        out = {"step": done, "loss": float(metrics["loss"]), "pairwise_accuracy": float(metrics["pairwise_accuracy"]),
               "pairs": int(metrics["pairs"]), "grad_norm": float(metrics["grad_norm"]),
               "lr": float(schedule(done - 1)), "groups_per_s": groups_since / dt,
               "comparisons_per_s": float(metrics["pairs"]) * (groups_since / cfg.groups_per_batch) / dt}
        if task.flops_per_group:
            out["model_tflops_per_s"] = task.flops_per_group * groups_since / dt / 1e12
        t_log, groups_since = time.perf_counter(), 0
        return out

    def write(done: int, out: dict) -> None:
        nonlocal last
        if primary:
            append_json_line(run.metrics, out)
            tb.scalars(done, {k: v for k, v in out.items() if k != "step"})
        bar.set_postfix(loss=f"{out['loss']:.4f}", acc=f"{out['pairwise_accuracy']:.3f}")
        last = out

    # One step stays in flight: a step whose state nothing reads (no checkpoint, evaluation or stop
    # after it) is checked and logged only once the next one is dispatched, so the device runs that
    # step while the host waits for, checks and logs this one, and dispatches the one after.
    # Reading every step before dispatching the next let the device's queue run dry each step
    # (`rmjax.inflight` says what that cost); `one_ahead` does not fit here, where a step that is
    # saved must be read before the next dispatch donates its state.
    pending = None  # (done, metrics) of the step read after the next one is dispatched
    try:
        for step in range(start, cfg.steps):
            state, metrics = train_step(state, _to_device(batch, batch_sh))
            if pending is not None:
                done, seen = pending
                pending = None
                seen = read(done, seen)
                if done % cfg.log_every == 0:
                    write(done, record(done, seen))
            done = step + 1
            # While the device runs step n: note the loader's position (batch n + 1 comes next, which
            # is what a checkpoint after step n must store) and prepare that batch on the host.
            loader_state = batches.get_state()
            ran_out = eval_failed = None
            if done < cfg.steps:
                try:
                    batch = task.prepare(_next_batch(batches, done, cfg.steps, run))
                except (BatchesRanOut, DataError) as e:  # step `done` is still checked, logged and (below)
                    ran_out = e  # saved: after a damaged record is repaired, the run resumes at its batch
            last_step = done == cfg.steps or ran_out is not None  # the run's last: logged and evaluated
            evaluate_now = eval_step is not None and (done % cfg.eval_every == 0 or last_step)
            stopping = stop.now(done)
            # A checkpoint, an evaluation or a stop reads the state after this step, which the next
            # step's dispatch would donate.
            if not (done % cfg.checkpoint_every == 0 or last_step or stopping or evaluate_now):
                pending = (done, metrics)
                continue
            metrics = read(done, metrics)
            if done % cfg.log_every == 0 or last_step or evaluate_now:
                out = record(done, metrics)
                if evaluate_now:
                    try:
                        out.update(evaluate(eval_step, state, make_eval_batches(), task.prepare, batch_sh,
                                            cfg.eval_batches))
                    except DataError as e:
                        if jax.process_count() > 1:
                            # Its peers wait in the evaluation's collective: a save's barrier would
                            # hang until orbax's timeout and hide this error.
                            raise
                        eval_failed = e  # the step trained is still logged and (below) saved
                write(done, out)
            # Out of batches or held-out data that cannot be read, one process saves what it trained;
            # several cannot agree to save off schedule.
            save_off_schedule = (ran_out is not None or eval_failed is not None) and jax.process_count() == 1
            if done % cfg.checkpoint_every == 0 or done == cfg.steps or stopping or save_off_schedule:
                run.save(done, state, loader_state, {"step": done})
            saved = f"; step {done} is saved: rerun the same command to resume" if save_off_schedule else ""
            if eval_failed is not None:
                if done == cfg.steps:  # a rerun of a finished run trains and evaluates nothing
                    saved = (f"; training is finished and step {done} is saved, without this evaluation: "
                             f"'rmjax report verifier' scores the run on held-out data")
                raise DataError(f"held-out evaluation at step {done}: {eval_failed}{saved}") from None
            if isinstance(ran_out, DataError):
                raise DataError(f"{ran_out}{saved}") from None
            if ran_out is not None:
                raise ran_out
            if stopping:
                print(f"rmjax: SIGTERM: saved checkpoint {done} in {run.dir}; rerun the same command to resume",
                      file=sys.stderr)
                last = {**last, "saved_step": done}  # `step` is the last logged one, its metrics with it
                break
    finally:
        bar.close()
        if tb is not None:
            tb.close()
        run.close()
        stop.close()
    return last


def resolved(train_cfg: TrainConfig, **others) -> dict:
    """The JSON-able resolved config of a run: the train config and any other config trees."""
    out = {"train": config_lib.to_dict(train_cfg)}
    out.update({k: (config_lib.to_dict(v) if dataclasses.is_dataclass(v) else v) for k, v in others.items()})
    return out


def _model_shapes(tree) -> dict[str, tuple]:
    """`tree_shapes` of a model tree: a pure dict of arrays or shape structs, or orbax's metadata of
    a saved nnx state, whose Variables keep each array under a trailing "value" key (dropped here,
    so the two compare)."""
    return {key.removesuffix("/value"): shape for key, shape in tree_shapes(tree).items()}


def checkpoint_steps(run_dir: str) -> list[int]:
    """The steps under RUN/checkpoints, oldest first (none for a run not started)."""
    folder = os.path.join(run_dir, "checkpoints")
    return sorted(int(s) for s in os.listdir(folder) if s.isdigit()) if os.path.isdir(folder) else []


def check_checkpoint_fits(run_dir: str, model: dict, what: str, hint: str = "") -> None:
    """Refuse, naming the first parameter that differs, a run whose newest checkpoint with readable
    metadata (no array is read; older ones where the newest cannot be read, as `restore_weights`
    falls back) has other shapes or parameters than `model` (a pure dict of arrays or shape structs)."""
    steps = checkpoint_steps(run_dir)
    if not steps:
        raise ConfigError(f"{what} has no checkpoints (train one with 'rmjax verifier train' or convert one "
                          f"with 'rmjax convert llava')")
    for step in reversed(steps):
        item = os.path.join(run_dir, "checkpoints", str(step), "state")
        try:
            tree = item_metadata_tree(item)
        except Exception:  # orbax raises many types for damaged files
            continue
        saved = _model_shapes(tree.get("0", {}) if isinstance(tree, dict) else {})
        if saved:
            try:
                check_shapes("model", saved, _model_shapes(model), f"{item} ({what})")
            except ConfigError as e:
                raise ConfigError(f"{e}{hint}") from None
            return
    raise ConfigError(f"{what}: no checkpoint under {os.path.join(run_dir, 'checkpoints')} (steps {steps}) has "
                      f"readable metadata; they are damaged or not orbax checkpoints of a verifier")


def read_run_config(run_dir: str, needs=("model",)) -> dict:
    """RUN/config.json of a verifier run (`rmjax verifier train` or `rmjax convert llava`), which
    must hold the sections `needs` (a base policy's or another folder's does not)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise ConfigError(f"run {run_dir!r} has no config.json; is it a folder written by 'rmjax verifier train' "
                          f"or 'rmjax convert llava'?")
    resolved = read_json_object(path, "restore it or make the run again")
    missing = [k for k in needs if k not in resolved]
    if missing and "model" in resolved and "converted_from" in resolved:
        raise ConfigError(f"{run_dir!r} is a converted checkpoint, not yet trained (its config.json lacks {missing}): "
                          f"train it on preferences first, 'rmjax verifier train --init {run_dir} --prefs PREFS "
                          f"--run NEW', and pass NEW")
    if missing:
        raise ConfigError(f"{path} lacks {missing}; is {run_dir!r} a verifier run (from 'rmjax verifier train' or "
                          f"'rmjax convert llava'), not a base policy or another folder?")
    return resolved


def restore_weights(run_dir: str, abstract_model):
    """(step, model state) of `run_dir`'s newest readable checkpoint, placed like `abstract_model`
    (the model half of `abstract_train_state`'s pair); nothing is moved. The optimizer half is left
    unread: for a full fine-tune Adam's two moments are twice the fp32 weights (56 GB at 7B), which
    a report or `--init` would read and hold for nothing."""
    folder = os.path.join(os.path.abspath(run_dir), "checkpoints")
    if not os.path.isdir(folder):
        raise ConfigError(f"{run_dir!r} has no checkpoints (train one with 'rmjax verifier train' or convert one "
                          f"with 'rmjax convert llava')")
    manager = checkpoint_manager(folder)
    try:
        for step in sorted(manager.all_steps(), reverse=True):
            try:
                return step, restore_first_of_pair(manager, step, "state", abstract_model)
            except Exception as e:  # same policy as `Run.restore_latest`, without moving anything
                print(f"rmjax: warning: checkpoint {step} in {run_dir} cannot be restored ({brief(e)}); "
                      f"trying the one before", file=sys.stderr)
    finally:
        manager.close()
    raise ConfigError(f"{run_dir!r} holds no checkpoint that fits this model (a different config?)")


def load_trained(task: Task, cfg: TrainConfig, run_dir: str, devices=None) -> tuple[nnx.Module, int]:
    """(model, step) of `run_dir`'s newest readable checkpoint (written by `fit` with `cfg`), for
    inference; the step is the one restored (an older one where the newest cannot be read)."""
    devices = list(jax.devices() if devices is None else devices)[:1]
    mesh = make_mesh(1, 1, 1, devices=devices)
    # Restored into shape-only targets: the weights are never initialized first (at 7B that would
    # be a second model, and an optimizer, of random numbers).
    graphdef, target, _ = abstract_train_state(task, cfg, mesh)
    step, weights = restore_weights(run_dir, target[0])
    target[0] = weights  # the optimizer half stays shape-only: it is dropped below
    model, _ = nnx.merge(graphdef, target)
    return model, step
