"""sim_mjx throughput: env control steps/s, physics steps/s and rendered frames/s vs batch size,
with CPU MuJoCo stepping the same scene in the same run for the ratio.

    python experiments/bench_sim.py [--task put_carrot_on_plate] [--batches 1,16,256,4096]
        [--seconds 3] [--image-size 64] [--cpu-envs 16] [--out bench_sim.json]

One control step is all of its physics substeps (5 Hz control): physics steps/s = control steps/s
x substeps. CPU MuJoCo runs `mj_step` over `--cpu-envs` copies of the model's data in a Python loop
on one core (the same number of substeps per control step), which is how a SIMPLER-style
evaluation steps many envs without MJX. Prints a markdown table; writes JSON.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import mujoco

from experiments.help_format import int_list
from rmjax.fileio import atomic_write_json


def timed(fn, seconds: float) -> tuple[int, float]:
    """Call `fn` (which blocks) repeatedly for about `seconds`; returns (calls, elapsed)."""
    fn()  # warm-up / compile
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n, time.perf_counter() - t0


def bench_mjx(task: str, batches, seconds: float, image_size: int) -> list[dict]:
    from sim_mjx import render, scene
    from sim_mjx.env import make_env

    env = make_env(task)
    substeps = env.config.substeps
    spec = render.make_spec(scene.build_model(task), scene.CAMERA_NAME, image_size, image_size)
    reset, step = env.jit.reset, env.jit.step
    draw = jax.jit(render.render_data, static_argnums=0)
    rows = []
    for b in batches:
        state = reset(jax.random.key(0), b)
        action = jnp.zeros((b, 7)).at[:, 6].set(1.0)
        holder = {"s": state}

        def one_step():
            holder["s"] = step(holder["s"], action)
            jax.block_until_ready(holder["s"].t)

        n, dt = timed(one_step, seconds)
        n_r, dt_r = timed(lambda: jax.block_until_ready(draw(spec, holder["s"].data)), seconds)
        rows.append({"batch": b, "control_steps_per_s": n * b / dt, "physics_steps_per_s": n * b * substeps / dt,
                     "frames_per_s": n_r * b / dt_r, "substeps": substeps})
        print(f"mjx batch {b}: {rows[-1]}", file=sys.stderr)
    return rows


def bench_cpu_mujoco(task: str, envs: int, seconds: float, substeps: int) -> dict:
    from sim_mjx import scene

    model = scene.build_model(task)
    datas = [mujoco.MjData(model) for _ in range(envs)]
    for d in datas:
        mujoco.mj_forward(model, d)

    def control_step():
        for d in datas:
            for _ in range(substeps):
                mujoco.mj_step(model, d)

    n, dt = timed(control_step, seconds)
    return {"envs": envs, "control_steps_per_s": n * envs / dt, "physics_steps_per_s": n * envs * substeps / dt}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="put_carrot_on_plate")
    p.add_argument("--batches", type=int_list, default="1,16,256", help="comma-separated MJX batch sizes")
    p.add_argument("--seconds", type=float, default=3.0, help="timing window per measurement")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--cpu-envs", type=int, default=16)
    p.add_argument("--out", default="bench_sim.json")
    args = p.parse_args(argv)
    rows = bench_mjx(args.task, args.batches, args.seconds, args.image_size)
    cpu = bench_cpu_mujoco(args.task, args.cpu_envs, args.seconds, rows[0]["substeps"])
    machine = {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
               "host": f"{platform.machine()}, {os.cpu_count()} cores", "mujoco": mujoco.__version__}
    print(f"| batch | control steps/s | physics steps/s | {args.image_size}² frames/s | physics vs CPU MuJoCo |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['batch']} | {r['control_steps_per_s']:.0f} | {r['physics_steps_per_s']:.0f} | "
              f"{r['frames_per_s']:.0f} | {r['physics_steps_per_s'] / cpu['physics_steps_per_s']:.2f}x |")
    print(f"| CPU MuJoCo, {cpu['envs']} envs, 1 core | {cpu['control_steps_per_s']:.0f} | "
          f"{cpu['physics_steps_per_s']:.0f} | | 1x |")
    print(f"task {args.task}; machine: {machine}")
    atomic_write_json(args.out, {"args": vars(args), "machine": machine, "mjx": rows, "cpu_mujoco": cpu})
    return 0


if __name__ == "__main__":
    sys.exit(main())
