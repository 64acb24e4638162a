"""Loading a trained base policy from its run directory as a `BasePolicySampler`."""

from __future__ import annotations

import os

from flax import nnx

from rmjax.actions import ActionStats
from rmjax.checkpoint import Checkpointer
from rmjax.errors import ConfigError
from rmjax.models.policy import BasePolicySampler, PolicyConfig, abstract

CHECKPOINT_DIR = "checkpoints"  # the layout of rmjax.policy_train's run directories


def _checkpoint_dir(run_dir: str) -> str:
    """`RUN/checkpoints`, or `run_dir` itself when it is the checkpoint folder."""
    inner = os.path.join(run_dir, CHECKPOINT_DIR)
    return inner if os.path.isdir(inner) else run_dir


def _require_run(run_dir: str) -> None:
    if not os.path.isdir(run_dir):
        raise ConfigError(f"policy run {run_dir!r} does not exist (train one with 'rmjax policy train')")


def latest_policy_step(run_dir: str) -> int:
    """The newest checkpoint step of a policy run (ConfigError when it has none)."""
    _require_run(run_dir)
    ckpt = Checkpointer(_checkpoint_dir(run_dir), create=False)
    try:
        step = ckpt.latest_step()
    finally:
        ckpt.close()
    if step is None:
        raise ConfigError(f"{run_dir!r} holds no policy checkpoint (train one with 'rmjax policy train')")
    return step


def load_policy(run_dir: str, step: int | None = None) -> BasePolicySampler:
    """The policy of `run_dir` at `step` (default: the latest checkpoint), ready to `sample`.

    The model is rebuilt from the config saved with the checkpoint, and every parameter's shape
    is checked against it; a run without checkpoints or without `step`, a checkpoint of another
    kind, or shapes that do not match the saved config raise `ConfigError`.
    """
    _require_run(run_dir)
    step = latest_policy_step(run_dir) if step is None else step
    folder = _checkpoint_dir(run_dir)
    ckpt = Checkpointer(folder, create=False)
    try:
        if step not in ckpt.all_steps():  # e.g. a preference folder's pinned step, rotated out since
            raise ConfigError(f"policy run {run_dir!r} has no checkpoint of step {step} (it has "
                              f"{ckpt.all_steps()}): pass --policy-step one of those, or none for the latest "
                              f"(a preference folder pinned to a step rotated out since cannot resume: use a "
                              f"new --out)")
        meta = ckpt.meta(step)
        if meta.get("kind") != "base_policy" or "policy" not in meta or "stats" not in meta:
            raise ConfigError(f"{run_dir!r} is not a base-policy run (its checkpoint in {folder!r} is "
                              f"{'of kind ' + repr(meta['kind']) if meta.get('kind') else 'of another kind'}): "
                              f"pass a run of 'rmjax policy train' as --policy")
        config = PolicyConfig.from_dict(meta["policy"])
        stats = ActionStats.from_dict(meta["stats"])
        model = abstract(config)
        graphdef, shapes = nnx.split(model)
        state = ckpt.restore({"model": shapes}, step)["model"]
    finally:
        ckpt.close()
    return BasePolicySampler(graphdef, state, stats, config)


def make_sampler(kind: str, policy_run: str | None, stats: ActionStats, gaussian_base: int = 4,
                 step: int | None = None):
    """The candidate source by name: "random" (uniform tokens over `stats`), "policy" (the run's
    samples, from checkpoint `step`, default the latest) or "gaussian" (fitted on `gaussian_base` of
    those samples)."""
    from rmjax.samplers import GaussianSampler, RandomSampler

    if kind == "random":
        return RandomSampler(stats)
    if kind not in ("policy", "gaussian"):
        raise ConfigError(f"unknown sampler {kind!r}; choose random, policy or gaussian")
    base = load_policy(policy_run, step)
    return GaussianSampler(base, num_base=gaussian_base, stats=stats) if kind == "gaussian" else base
