"""Runs `rmjax.train.fit` on the toy reward model, as its own process (for kill/signal tests).

    python tests/toy_train_run.py PREFS RUN STEPS [--nan-at N] [--inf-grad-at N] [--sleep S] [--set key=value ...]
"""

import argparse
import faulthandler
import json
import os
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

from data_pipeline.loader import LoaderConfig, make_loader  # noqa: E402
from rmjax import config as config_lib  # noqa: E402
from rmjax.errors import EXIT_USER_ERROR, UserError  # noqa: E402
from rmjax.train import TrainConfig, fit, resolved  # noqa: E402
import toy_reward  # noqa: E402


@jax.custom_vjp
def _scale_grad(x, scale):
    """x, with its gradient multiplied by `scale` on the way back."""
    return x


_scale_grad.defvjp(lambda x, scale: (x, scale), lambda scale, g: (g * scale, scale * 0))


def main():
    # A crash prints every thread's stack to stderr (session 34 saw one exit with SIGSEGV after its
    # run had printed its result, once in hundreds, stderr empty).
    faulthandler.enable()
    p = argparse.ArgumentParser()
    p.add_argument("prefs")
    p.add_argument("run")
    p.add_argument("steps", type=int)
    p.add_argument("--nan-at", type=int, default=0, help="poison the labels of this batch (1-based)")
    p.add_argument("--inf-grad-at", type=int, default=0,
                   help="make the gradient of this batch (1-based) infinite, its loss finite")
    p.add_argument("--sleep", type=float, default=0.0, help="seconds per batch, to give a signal time to land")
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args()
    cfg = config_lib.apply_overrides(TrainConfig(steps=args.steps, groups_per_batch=8, checkpoint_every=2,
                                                 log_every=1, async_checkpoints=True,
                                                 optim=config_lib.from_dict(type(TrainConfig().optim), {"lr": 1e-2})),
                                     args.set)
    task = toy_reward.task()
    base_prepare, count = task.prepare, {"n": 0}

    def prepare(batch):
        count["n"] += 1
        if args.sleep:
            time.sleep(args.sleep)
        out = base_prepare(batch)
        if count["n"] == args.nan_at:
            out["nrmse"] = out["nrmse"] * float("nan")
        out["grad_scale"] = np.full(len(out["nrmse"]), np.inf if count["n"] == args.inf_grad_at else 1.0,
                                    np.float32)
        return out

    task.prepare = prepare
    forward = task.forward
    task.forward = lambda m, b: _scale_grad(forward(m, b), b["grad_scale"][:, None])
    loader = LoaderConfig(args.prefs, groups_per_batch=8, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                          num_epochs=None, process_index=0, process_count=1)
    try:
        last = fit(task, cfg, args.run, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)), progress=False)
    except UserError as e:
        print(f"rmjax: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    print(json.dumps(last))
    return 0


if __name__ == "__main__":
    sys.exit(main())
