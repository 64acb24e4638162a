"""Where a step's device time goes, from a `jax.profiler` trace of a few calls.

The suite's train rows time the step's parts (loss, gradients, update) and its matmuls alone; on
the first H100 run (2026-12-22) about 28 ms of the `1b` step's 112 ms were in none of them. A trace
of the real step attributes every kernel instead: matmuls (cuBLAS / cuDNN / Triton GEMMs), fused
attention, copies, and the rest (XLA's fusions: norms, casts, softmax, the loss), with the time the
device sat idle between kernels (host dispatch, synchronisation).

Only kernels on a GPU's stream lines are read; on a CPU the trace has no device plane and the
result says so. XLA launches kernel by kernel while a profiler runs (no CUDA graphs), so the
trace's span and idle time can exceed the timed step's: set the kernel times, not the idle time,
against `step_s`. The einsum attention's products are matmuls here too.
"""

from __future__ import annotations

import glob
import os
import re
import tempfile
import time
from typing import Callable, Iterable

import jax

# Kernel names by what they compute. cuBLAS names its kernels after the instruction set or its
# code generator (sm90_xmma_gemm_..., nvjet_...), CUTLASS and XLA's Triton GEMMs say "gemm".
CATEGORIES = (
    ("attention", re.compile(r"flash|fmha|cudnn|sdpa", re.I)),
    ("matmul", re.compile(r"gemm|xmma|cutlass|cublas|nvjet|wgmma|matmul|dot", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose", re.I)),
)


def category(name: str) -> str:
    for label, pattern in CATEGORIES:
        if pattern.search(name):
            return label
    return "other"


def _union_ns(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals: kernels on several streams may overlap."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


def summarize(events: Iterable[tuple[str, float, float]], calls: int, wall_s: float, top: int = 12) -> dict:
    """Per call: seconds of kernels by category, the busy time (their union), the device's span
    from first kernel start to last kernel end, its idle part, and the `top` kernels by time.
    `events` are (kernel name, start ns, duration ns)."""
    events = list(events)
    if not events:
        return {"error": "the trace holds no device kernels (a CPU, or a profiler without GPU support)"}
    by_cat, by_name = {}, {}
    for name, _, dur in events:
        by_cat[category(name)] = by_cat.get(category(name), 0.0) + dur
        n, t = by_name.get(name, (0, 0.0))
        by_name[name] = (n + 1, t + dur)
    intervals = [(s, s + d) for _, s, d in events]
    busy = _union_ns(intervals)
    span = max(e for _, e in intervals) - min(s for s, _ in intervals)
    per = lambda ns: ns / 1e9 / calls  # noqa: E731
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    return {"calls": calls, "wall_s": wall_s / calls, "span_s": per(span), "busy_s": per(busy),
            "idle_s": per(span - busy), "kernels": len(events) / calls,
            "by_category_s": {k: per(v) for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1])},
            "top": [{"kernel": name[:160], "category": category(name), "s": per(t), "count": n / calls}
                    for name, (n, t) in ranked]}


def device_events(path: str) -> list[tuple[str, float, float]]:
    """(name, start ns, duration ns) of every kernel on a GPU plane's stream lines in an xplane file."""
    data = jax.profiler.ProfileData.from_file(path)
    out = []
    for plane in data.planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            # Raw stream lines only: derived lines ("XLA Ops", "XLA Modules", "Steps") repeat them.
            if not line.name.startswith("Stream"):
                continue
            out.extend((e.name, float(e.start_ns), float(e.duration_ns)) for e in line.events)
    return out


def device_profile(run_one: Callable[[], object], calls: int = 3) -> dict:
    """`summarize` of `calls` calls of `run_one` (compiled and warm already; each call's result is
    waited for before the trace stops). A profiler that fails (no CUPTI, say) gives {"error": ...}:
    the figures timed before it must not be lost to a side figure."""
    try:
        return _traced(run_one, calls)
    except Exception as e:  # noqa: BLE001
        return {"error": f"the trace failed: {type(e).__name__}: {str(e)[:300]}"}


def _traced(run_one: Callable[[], object], calls: int) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        out = None
        t0 = time.perf_counter()
        with jax.profiler.trace(folder):
            for _ in range(calls):
                out = run_one()
            jax.block_until_ready(out)
        wall = time.perf_counter() - t0
        files = glob.glob(os.path.join(folder, "**", "*.xplane.pb"), recursive=True)
        if not files:
            return {"error": f"jax.profiler.trace wrote no .xplane.pb under {folder}"}
        return summarize(device_events(files[0]), calls, wall)


def lines(profile: dict, what: str = "the step") -> list[str]:
    """The profile of one call of `what` as note lines for bench.md."""
    if "error" in profile:
        return [f"device profile: {profile['error']}"]
    cats = ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in profile["by_category_s"].items())
    tops = "; ".join(f"{t['kernel'][:60]} ({t['category']}) {t['s'] * 1e3:.2f} ms x{t['count']:g}"
                     for t in profile["top"][:5])
    return [f"device profile of {what} (per call, {profile['kernels']:.0f} kernels): span "
            f"{profile['span_s'] * 1e3:.2f} ms, kernels busy {profile['busy_s'] * 1e3:.2f} ms, idle "
            f"{profile['idle_s'] * 1e3:.2f} ms; by kind: {cats}; largest: {tops}"]
