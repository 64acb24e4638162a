"""What a device trace adds to each kernel's time, and what a traced step's kernels take untraced.

A floor built on a step's traced kernel times (`bench_profile.kernel_floor`) is a floor only if a
trace does not lengthen the kernels. On the H100 (session 38) the `1b` step's traced kernels added
up to 69.2 ms busy a step against 64.5 ms for an untraced step (the slope between runs of 3 and 6
steps), with or without the step's CUDA graphs kept while tracing. This measures a trace's excess
for each kind of kernel: chains of one kernel, each fed by the one before so that none can overlap
or be merged, timed untraced (the slope between chains of `SHORT` and `LONG` links, one program
each, so the per-link figure holds no launch) and traced (the kernels' busy time). It found a GEMM
0.5% over its untraced time and the other kernels under it, and the 64.5 ms a short slope's error:
the 1b step over 6 to 24 steps takes 70.5 ms, its corrected trace 70.1 (BENCHMARKS.md, "One H100,
sixth time"). Kernels:

- `update`: a one-element in-place update (`x.at[0].add`), the smallest kernel a step runs;
- `gemm`: `[M, D] @ [D, D]` bf16, M the grouped step's decoder rows, D its width (a q or o
  projection), with an orthogonal `[D, D]` so that the values neither grow nor vanish;
- `attention`: the decoder's fused attention forward at the step's prefill shape, each output the
  next call's queries (cuDNN on a GPU; "xla" on a CPU, where only the wiring is tested).

With `--step`, the grouped `1b` step (the suite's shapes, cuDNN attention; or `llava-7b` + LoRA)
is then timed over runs of 3, 6 and 24 steps (the slopes: a long run's step; the suite's
`bench_train.time_step`, whose training loops then run too) and traced for 3 calls, and its traced kernel time by kind is corrected by each kind's measured excess times its
kernel count (`corrected`): the corrected busy time against the untraced long-run step says
whether the excess is accounted for.

    python experiments/bench_trace.py --out trace.json [--step [1b|llava-7b]] [--no-chains]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

SHORT, LONG = 40, 200  # kernels a chain; the untraced figure is the slope between the two


def chains(quick: bool) -> dict:
    """{kind: (function(x, n) running n chained kernels, x, what)} at the `1b` step's shapes, or
    at tiny ones with `quick` (a CPU)."""
    from rmjax.models.decoder import attention
    from rmjax.models.verifier import verifier_preset

    d = verifier_preset("tiny" if quick else "1b").decoder
    rows, prefix, groups = (64, 20, 2) if quick else (8 * 263 + 8 * 8 * 33, 263, 8)  # suite: G 8, K 8, 263 + 33
    rng = np.random.default_rng(0)
    w = jnp.asarray(np.linalg.qr(rng.standard_normal((d.width, d.width)))[0], jnp.bfloat16)
    impl = "xla" if jax.default_backend() == "cpu" else "cudnn"
    kv, r, hd = d.num_kv_heads, d.num_heads // d.num_kv_heads, d.hd
    k, v = (jnp.asarray(rng.standard_normal((groups, 1, prefix, kv, hd)), jnp.bfloat16) for _ in range(2))
    causal = jnp.tril(jnp.ones((prefix, prefix), bool))[None, None]

    def update(x, n):
        for _ in range(n):
            x = x.at[0].add(1.0)
        return x

    def gemm(x, n):
        for _ in range(n):
            x = jnp.matmul(x, w, preferred_element_type=jnp.float32).astype(x.dtype)
        return x

    def attend(q, n):
        for _ in range(n):
            q = attention(q, k, v, causal, None, impl)
        return q

    return {"update": (update, jnp.zeros((1024,), jnp.float32), "x.at[0].add(1) on f32[1024]"),
            "gemm": (gemm, jnp.asarray(rng.standard_normal((rows, d.width)), jnp.bfloat16),
                     f"bf16 [{rows}, {d.width}] @ [{d.width}, {d.width}]"),
            "attention": (attend, jnp.asarray(rng.standard_normal((groups, 1, prefix, kv, r, hd)), jnp.bfloat16),
                          f"{impl} attention forward, [{groups}, 1, {prefix}, {kv}, {r}, {hd}] causal")}


def _best(fn, x, calls: int = 5) -> float:
    jax.block_until_ready(fn(x))
    best = float("inf")
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        best = min(best, time.perf_counter() - t0)
    return best


def per_kernel(fn, x) -> dict:
    """One link of a chain (a kernel, or the few one call of it runs): its seconds untraced (the
    slope between chains of SHORT and LONG links, best of 5 calls each) and traced (the kernels'
    busy time over 3 calls of the LONG chain, a link's share), the kernels a link runs, the most
    frequent kernel's name, and the excess of the traced time per kernel."""
    from experiments.bench_profile import device_profile

    short, long = (jax.jit(lambda a, n=n: fn(a, n)) for n in (SHORT, LONG))
    out = {"untraced_s": (_best(long, x) - _best(short, x)) / (LONG - SHORT)}
    prof = device_profile(lambda: long(x), calls=3)
    if "error" in prof:
        return {**out, "error": prof["error"]}
    out.update(traced_s=prof["busy_s"] / LONG, kernels_per_link=prof["kernels"] / LONG,
               kernel=max(prof["top"], key=lambda t: t["count"])["kernel"])
    out["excess_s"] = (out["traced_s"] - out["untraced_s"]) / out["kernels_per_link"]
    return out


# Which chain's excess stands for each kind of a step's kernels.
STANDS_FOR = {"matmul": "gemm", "attention": "attention", "other": "update", "copy": "update"}


def corrected(profile: dict, kernels: dict) -> dict:
    """A traced step's kernel seconds by kind, each less its kernel count times the excess its
    chain measured (`STANDS_FOR`): {"by_category_s", "busy_s" (their sum: a lower figure than
    the traced union only where kernels overlap, which one stream's do not), "library_s" (matmul
    + attention)}."""
    counts = profile["kernels_by_category"]
    cats = {c: t - counts.get(c, 0) * kernels[STANDS_FOR.get(c, "update")]["excess_s"]
            for c, t in profile["by_category_s"].items()}
    return {"by_category_s": cats, "busy_s": sum(cats.values()),
            "library_s": cats.get("matmul", 0.0) + cats.get("attention", 0.0)}


def step(preset: str, quick: bool) -> dict:
    """The suite's grouped train step of `preset` (`bench_suite.train_config`: cuDNN attention,
    bf16; `llava-7b` with LoRA r = 512, as the suite's `train_lora` path; `tiny` on a CPU's
    settings, with `quick`), timed as the suite times it (`bench_train.time_step`: 3 steps after a
    warm-up, then runs of 6 and 24): the runs, the slopes from 3 to 6 and from 6 to 24 steps, and a
    3-call trace after them."""
    from experiments import bench_train
    from experiments.bench_latency import LLAMA_SUFFIX_TOKENS, LLAMA_TEXT_TOKENS, shorten_prompt
    from experiments.bench_profile import device_profile
    from experiments.bench_suite import train_config

    rank = (8 if quick else 512) if preset == "llava-7b" else 0
    cfg = train_config("tiny" if quick else preset, rank, gpu=not quick, attention="cudnn")
    images, prompt, tokens, nrmse = bench_train.inputs(cfg, 2 if quick else 8, 8)
    batch = (images, shorten_prompt(prompt, LLAMA_TEXT_TOKENS, LLAMA_SUFFIX_TOKENS), tokens, nrmse)
    jitted, state, _ = bench_train.make_step(cfg, "grouped")
    timing, traced = {}, {}
    dt, _, _, _ = bench_train.time_step(jitted, state, batch, 3, timing=timing,
                                        after=lambda one, compiled: traced.update(
                                            device_profile(one, hlo_text=compiled.as_text())))
    runs = {"3": 3 * dt, str(timing["steps"]): timing["first_s"], str(timing["longer_steps"]): timing["longer_s"]}
    return {"runs_s": runs, "slope_3_6_s": (timing["first_s"] - 3 * dt) / (timing["steps"] - 3),
            "slope_6_24_s": timing["step_s"], "profile": traced}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="JSON file to write (atomically)")
    p.add_argument("--step", nargs="?", const="1b", choices=("1b", "llava-7b"), default=None,
                   help="also time and trace the grouped step of this preset (1b if none given; llava-7b: with "
                        "LoRA r=512, as the suite's train_lora path), and correct its trace by the chains'")
    p.add_argument("--no-chains", dest="chains", action="store_false",
                   help="skip the chains (a step's trace is then not corrected)")
    p.add_argument("--quick", action="store_true", help="tiny shapes (a CPU run: only the wiring means anything)")
    args = p.parse_args(argv)
    from rmjax.fileio import atomic_write_text

    out = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "chains": [SHORT, LONG], "kernels": {}}
    for kind, (fn, x, what) in chains(args.quick).items() if args.chains else ():
        out["kernels"][kind] = {"what": what, **per_kernel(fn, x)}
        print(f"{kind}: {json.dumps(out['kernels'][kind])}", file=sys.stderr, flush=True)
        atomic_write_text(args.out, json.dumps(out, indent=2))
    if args.step:
        out["step"] = {"preset": args.step, **step(args.step, args.quick)}
        prof = out["step"]["profile"]
        if "error" not in prof and out["kernels"] and not any("error" in k for k in out["kernels"].values()):
            out["step"]["corrected"] = corrected(prof, out["kernels"])
        print(f"step: {json.dumps({k: v for k, v in out['step'].items() if k != 'profile'})}", file=sys.stderr)
        atomic_write_text(args.out, json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
