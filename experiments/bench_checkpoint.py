"""Checkpoint save time of a verifier train state, orbax's replica-parallel split on and limited.

    python experiments/bench_checkpoint.py [--preset tiny] [--devices 8] [--saves 3]

Orbax saves a replicated jax.Array by splitting it among its replicas, one eager slice op per
replica and shape; `rmjax.checkpoint.checkpoint_manager` splits only slices of
`MIN_REPLICA_SLICE_BYTES` and up. Each variant runs in its own process (orbax's array handler is
process-global, and a first save pays the slice ops' compiles): model + optimizer state built on a
data mesh of `--devices` devices (simulated CPU devices without an accelerator), then `--saves`
synchronous saves, each timed, then a restore checked bit for bit against the saved state.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def run_variant(variant: str, preset: str, devices: int, saves: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np
    import orbax.checkpoint as ocp

    from experiments.verifier_cli import verifier_task
    from rmjax.checkpoint import MIN_REPLICA_SLICE_BYTES, checkpoint_manager
    from rmjax.models.verifier import verifier_preset
    from rmjax.sharding import make_mesh
    from rmjax.train import TrainConfig, build_state

    _, state, _ = build_state(verifier_task(verifier_preset(preset), 0), TrainConfig(), make_mesh(data=devices))
    folder = tempfile.mkdtemp(prefix="bench-checkpoint-")
    options = ocp.CheckpointManagerOptions(enable_async_checkpointing=False)
    manager = checkpoint_manager(folder, options) if variant == "limited" else ocp.CheckpointManager(folder, options=options)
    seconds = []
    for step in range(1, saves + 1):
        t0 = time.perf_counter()
        manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state)), force=True)
        manager.wait_until_finished()
        seconds.append(time.perf_counter() - t0)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)
    back = manager.restore(saves, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
    same = all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(back)))
    manager.close()
    leaves = jax.tree.leaves(state)
    return {"variant": variant, "save_s": seconds, "restored_equal": same, "arrays": len(leaves),
            "bytes": int(sum(np.asarray(x).nbytes for x in leaves)),
            "min_replica_slice_bytes": MIN_REPLICA_SLICE_BYTES if variant == "limited" else 0,
            "devices": jax.device_count(), "platform": jax.devices()[0].platform}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--devices", type=int, default=8)
    p.add_argument("--saves", type=int, default=3)
    p.add_argument("--variant", choices=("orbax-default", "limited"), help=argparse.SUPPRESS)  # one child's job
    args = p.parse_args(argv)
    if args.variant:
        print(json.dumps(run_variant(args.variant, args.preset, args.devices, args.saves)))
        return 0
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={args.devices}".strip()
    rows = []
    for variant in ("orbax-default", "limited"):
        cmd = [sys.executable, os.path.join(HERE, "bench_checkpoint.py"), "--variant", variant, "--preset", args.preset,
               "--devices", str(args.devices), "--saves", str(args.saves)]
        done = subprocess.run(cmd, env=env, cwd=os.path.dirname(HERE), capture_output=True, text=True, check=True)
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), file=sys.stderr)
    print(json.dumps({"rows": rows}, indent=2))
    return 0 if all(r["restored_equal"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
