"""`fit` of the toy reward model as one of two `jax.distributed` CPU processes sharing one run folder.

    python tests/distributed_fit.py PROCESS_ID PORT PREFS RUN_DIR PHASE OUT_JSON

PHASE `first` trains 4 steps (checkpoints after steps 2 and 4), then the same run again in a
second folder, RUN_DIR-again, in the same processes (a sweep's second `fit`: its barriers, its
checkpoint manager and its signal handlers must not trip over the first's). PHASE `resume` first
truncates checkpoint 4's files, so the same command must resume from checkpoint 2, each process at its own
loader position, and redo steps 3 and 4 on the same batches. PHASE `long` trains 40 steps at
0.15 s a batch, long enough for a test to send a SIGTERM partway.
"""

import json
import os
import sys
import time

pid, (port, prefs, run_dir, phase, out) = int(sys.argv[1]), sys.argv[2:7]
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402

jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid)

from jax.experimental import multihost_utils  # noqa: E402

import toy_reward  # noqa: E402
from damage import truncate_files  # noqa: E402
from data_pipeline.loader import LoaderConfig, make_loader  # noqa: E402
from rmjax.train import TrainConfig, fit, resolved  # noqa: E402

cfg = TrainConfig(steps=40 if phase == "long" else 4, groups_per_batch=8, checkpoint_every=2, log_every=1,
                  async_checkpoints=False)

task = toy_reward.task()
if phase == "long":
    prepare = task.prepare
    task.prepare = lambda batch: (time.sleep(0.15), prepare(batch))[1]
loader = LoaderConfig(prefs, groups_per_batch=4, image_size=(8, 8), vocab_size=toy_reward.V, seed=1,
                      num_epochs=None if phase == "long" else 1)
if phase == "resume" and pid == 0:
    truncate_files(os.path.join(run_dir, "checkpoints", "4", "state"))
multihost_utils.sync_global_devices(f"{phase}: ready")
keys = ("step", "loss", "pairwise_accuracy", "pairs", "grad_norm")
last = fit(task, cfg, run_dir, resolved(cfg, loader=loader), lambda: iter(make_loader(loader)), progress=False)
result = {k: last[k] for k in keys}
if phase == "first":
    again = fit(task, cfg, run_dir + "-again", resolved(cfg, loader=loader), lambda: iter(make_loader(loader)),
                progress=False)
    result["again"] = {k: again[k] for k in keys}
with open(out, "w") as f:
    json.dump(result, f)
