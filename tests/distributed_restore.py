"""Resuming past an unreadable checkpoint as one of two `jax.distributed` CPU processes that share
one run folder: the newest checkpoint's files are truncated, both processes must fall back to the
one before, which must be moved aside once (not once per process, which fails the second mover),
and each process must get back its own loader position (each reads its own slice of the data).

    python tests/distributed_restore.py PROCESS_ID PORT RUN_DIR OUT_JSON
"""

import json
import os
import sys

pid, port, run_dir, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402

jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec as P  # noqa: E402

from damage import truncate_files  # noqa: E402
from rmjax.sharding import make_mesh  # noqa: E402
from rmjax.train import Run, TrainConfig  # noqa: E402

mesh = make_mesh(4, 1, 1)  # every device of both processes
sharding = NamedSharding(mesh, P("data"))


def state_at(step: int) -> dict:
    return {"w": jax.make_array_from_callback((8,), sharding, lambda i: np.arange(8.0)[i] + step)}


cfg = TrainConfig(async_checkpoints=False)
run = Run(run_dir, {"train": {"steps": 2}}, cfg)
for step in (1, 2):
    run.save(step, state_at(step), f"process {pid} after step {step}".encode(), {"step": step})
run.manager.wait_until_finished()
multihost_utils.sync_global_devices("saved")
if pid == 0:
    truncate_files(os.path.join(run_dir, "checkpoints", "2", "state"))
multihost_utils.sync_global_devices("truncated")

abstract = {"w": jax.ShapeDtypeStruct((8,), jnp.float32, sharding=sharding)}
step, state, loader_state, meta = run.restore_latest(abstract)
run.close()
local = np.concatenate([np.asarray(s.data) for s in state["w"].addressable_shards])
with open(out, "w") as f:
    json.dump({"step": step, "meta": meta, "local": local.tolist(), "loader": loader_state.decode(),
               "aside": sorted(os.listdir(os.path.join(run_dir, "unreadable_checkpoints"))),
               "left": sorted(os.listdir(os.path.join(run_dir, "checkpoints")))}, f)
