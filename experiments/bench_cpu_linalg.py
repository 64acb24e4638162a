"""MJX env steps on the CPU with jaxlib's LAPACK lowering against rmjax.cpu_linalg's, in one process.

    python experiments/bench_cpu_linalg.py [--batches 8,16,64,192] [--big 256,1024] [--seconds 4]
        [--out experiments/results/bench_cpu_linalg.json]

jaxlib < 0.11 can deadlock in batched LAPACK calls (rmjax.cpu_linalg says how); `import sim_mjx`
replaces their CPU lowering. This compiles one control step (40 substeps) both ways for each of
`--batches` (sizes where LAPACK did not hang here), checks that they agree, and times them
interleaved; `--big` batches, where LAPACK hung, are timed with the replacement only. Prints a
markdown table; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
from jax._src.interpreters import mlir
from jax._src.lax import linalg

_PRIMS = (linalg.cholesky_p, linalg.triangular_solve_p, linalg.lu_p)


def _cpu_rules():
    return {p: mlir._platform_specific_lowerings["cpu"].get(p) for p in _PRIMS}


def _set_cpu_rules(rules):
    mlir._platform_specific_lowerings["cpu"].update(rules)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="put_carrot_on_plate")
    ap.add_argument("--batches", default="8,16,64,192", help="batches timed both ways")
    ap.add_argument("--big", default="256,1024", help="batches timed with the replacement only")
    ap.add_argument("--seconds", type=float, default=4.0, help="timing window per variant and batch")
    ap.add_argument("--out", default="experiments/results/bench_cpu_linalg.json")
    args = ap.parse_args(argv)

    lapack = _cpu_rules()  # before sim_mjx is imported: jaxlib's own
    import sim_mjx  # noqa: F401  (installs the replacement)
    from rmjax import cpu_linalg
    from sim_mjx.env import make_env, physics_jit

    if not cpu_linalg.install():
        print(f"jax {jax.__version__} does not need rmjax.cpu_linalg: nothing to compare")
        return 0
    ours = _cpu_rules()
    env = make_env(args.task)
    substeps = env.config.substeps

    def compiled(rules, state, action):
        """The step compiled under `rules`, and the seconds lowering and compiling took."""
        _set_cpu_rules(rules)
        jax.clear_caches()  # else the second variant reuses the first one's lowering
        try:
            t0 = time.perf_counter()
            c = physics_jit(env.step).lower(state, action).compile()
            seconds = time.perf_counter() - t0
        finally:
            _set_cpu_rules(ours)
        if ("lapack" in c.as_text()) != (rules is lapack):
            raise RuntimeError("the compiled step does not use the lowering it was built with")
        return c, seconds

    rows = []
    both = [int(b) for b in args.batches.split(",") if b]
    big = [int(b) for b in args.big.split(",") if b]
    for b in both + big:
        state = env.jit.reset(jax.random.key(0), b)
        action = jnp.tile(jnp.array([0.01, 0.0, -0.01, 0.0, 0.0, 0.05, 0.5]), (b, 1))
        row = {"batch": b, "substeps": substeps}
        variants = {}
        for name, rules in [("cpu_linalg", ours)] + ([("lapack", lapack)] if b in both else []):
            variants[name], row[f"{name}_compile_s"] = compiled(rules, state, action)
        outs = {k: c(state, action) for k, c in variants.items()}
        if "lapack" in outs:
            row["max_abs_qpos_diff"] = float(jnp.abs(outs["lapack"].data.qpos - outs["cpu_linalg"].data.qpos).max())
        times = {k: [] for k in variants}
        t_end = time.perf_counter() + args.seconds * len(variants)
        while time.perf_counter() < t_end or min(len(v) for v in times.values()) < 3:
            for k, c in variants.items():  # interleaved, so load changes hit both alike
                t0 = time.perf_counter()
                jax.block_until_ready(c(state, action).t)
                times[k].append(time.perf_counter() - t0)
        for k, v in times.items():
            med = sorted(v)[len(v) // 2]
            row[f"{k}_ms"] = med * 1e3
            row[f"{k}_physics_steps_per_s"] = b * substeps / med
        rows.append(row)
        print(row, flush=True)

    print("\n| envs | LAPACK ms/step | cpu_linalg ms/step | physics steps/s (cpu_linalg) "
          "| compile s, LAPACK / cpu_linalg | max abs qpos diff |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        lap = f"{r['lapack_ms']:.1f}" if "lapack_ms" in r else "not run"
        lap_c = f"{r['lapack_compile_s']:.1f}" if "lapack_compile_s" in r else "-"
        diff = f"{r['max_abs_qpos_diff']:.1e}" if "max_abs_qpos_diff" in r else ""
        print(f"| {r['batch']} | {lap} | {r['cpu_linalg_ms']:.1f} | {r['cpu_linalg_physics_steps_per_s']:,.0f} "
              f"| {lap_c} / {r['cpu_linalg_compile_s']:.1f} | {diff} |")
    meta = {"jax": jax.__version__, "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d"), "task": args.task}
    with open(args.out + ".tmp", "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=1)
    os.replace(args.out + ".tmp", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
