"""One sharded training step of the toy reward model, as one of several `jax.distributed` processes.

    python tests/distributed_step.py PROCESS_ID NUM_PROCESSES PORT PREFS OUT_JSON

8 CPU devices in all (8 / NUM_PROCESSES per process), mesh data=2 x fsdp=2 x tensor=2. With
NUM_PROCESSES = 1 the process assembles the same global batch itself from both data shards.
"""

import json
import os
import sys

pid, nproc, port, prefs, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={8 // nproc}"
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import numpy as np  # noqa: E402

if nproc > 1:
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=nproc, process_id=pid)

import toy_reward  # noqa: E402
from data_pipeline.loader import LoaderConfig, make_loader  # noqa: E402
from rmjax.sharding import make_mesh  # noqa: E402
from rmjax.train import MeshConfig, TrainConfig, _to_device, build_state, make_train_step  # noqa: E402

DATA_SHARDS = 2
cfg = TrainConfig(steps=10, groups_per_batch=8, mesh=MeshConfig(data=2, fsdp=2, tensor=2))
mesh = make_mesh(2, 2, 2)
task = toy_reward.task()
graphdef, state, shardings = build_state(task, cfg, mesh)


def shard_batch(index):
    loader = LoaderConfig(prefs, groups_per_batch=8 // DATA_SHARDS, image_size=(8, 8), vocab_size=toy_reward.V,
                          seed=1, shuffle=False, process_index=index, process_count=DATA_SHARDS)
    return task.prepare(next(iter(make_loader(loader))))


if nproc == 1:
    parts = [shard_batch(i) for i in range(DATA_SHARDS)]
    local = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
else:
    local = shard_batch(pid)
step, batch_sh = make_train_step(task, cfg, graphdef, shardings, mesh, local)
for _ in range(3):
    state, metrics = step(state, _to_device(local, batch_sh))
metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
if pid == 0:
    with open(out, "w") as f:
        json.dump(metrics, f)
