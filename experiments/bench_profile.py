"""Where a step's device time goes, from a `jax.profiler` trace of a few calls.

The suite's train rows time the step's parts (loss, gradients, update) and its matmuls alone; on
the first H100 run (2026-12-22) about 28 ms of the `1b` step's 112 ms were in none of them. A trace
of the real step attributes every kernel instead: matmuls (cuBLAS / cuDNN / Triton GEMMs), fused
attention, copies, and the rest (XLA's fusions: norms, casts, softmax, the loss), with the time the
device sat idle between kernels (host dispatch, synchronisation).

Only kernels on a GPU's stream lines are read; on a CPU the trace has no device plane and the
result says so. Given the traced program's optimized HLO (`compiled.as_text()`), each of the top
kernels that XLA generated (its fusions, named after their HLO instruction) is named with the JAX
operation and the source line it came from (`hlo_sources`): a kernel's name alone
("input_pad_reduce_fusion") does not say which part of the step it is. XLA launches kernel by kernel while a profiler runs (no CUDA graphs), so the
trace's span and idle time can exceed the timed step's: set the kernel times, not the idle time,
against `step_s`. The einsum attention's products are matmuls here too. The runtime's own events
on the dispatching thread (PjRt's execute, its argument and output handling) are summed per call
too (`host_summary`): the host's part of a step, which no kernel shows.

The same HLO also gives the program's own byte floor (`hlo_traffic`): what each kernel reads and
writes, by kind and by source, which the model's counted bytes miss (they count each tensor once,
not each cast, transpose and concatenation XLA adds). From a file the train rows keep:

    .venv/bin/python -m experiments.bench_profile DIR/raw/train_grouped.hlo.txt.gz --bandwidth-tbs 4.8
"""

from __future__ import annotations

import glob
import gzip
import math
import os
import re
import sys
import tempfile
import time
from typing import Callable, Iterable

import jax

from rmjax.fileio import atomic_write_bytes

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


_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")


def _computations(text: str) -> tuple[dict[str, list[tuple[str, str, bool]]], str | None]:
    """({computation name: [(instruction, the text after its "=", is root)]}, the entry's name) of
    optimized HLO text."""
    computations: dict[str, list[tuple[str, str, bool]]] = {}
    current, entry = None, None
    for line in text.splitlines():
        c = _COMPUTATION.match(line)
        # A header's parameter list may hold "/*index=5*/" comments: not an instruction's "=".
        if c and "=" not in re.sub(r"/\*.*?\*/", "", line).split("{")[0]:
            current = computations.setdefault(c.group(1), [])
            entry = c.group(1) if line.startswith("ENTRY") else entry
            continue
        m = _INSTRUCTION.match(line)
        if m and current is not None:
            current.append((m.group(1), m.group(2), line.lstrip().startswith("ROOT")))
    return computations, entry


def hlo_sources(text: str) -> dict[str, str]:
    """{instruction name, with "." as "_" (as GPU kernels are named): "op_name at file:line"} of every
    instruction in optimized HLO text that carries source metadata. A fusion without its own takes
    its computation's root's (else, a multi-output fusion's outputs' first; else that of the
    instruction nearest the root that has any; else its shapes, `_signature`). Reads both metadata
    forms: inline `source_file` / `source_line`, and the `stack_frame_id` into the module's
    FileNames / FileLocations / StackFrames tables (innermost frame: the line that called the
    operation)."""
    tables: dict[str, dict[int, str]] = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}
    table = None
    for line in text.splitlines():
        head = line.strip()
        if head in tables:
            table = head
            continue
        m = re.match(r"^(\d+)\s+(.*)$", head) if table else None
        if not m:
            table = None
            continue
        tables[table][int(m.group(1))] = m.group(2)

    def frame(frame_id: int) -> str:
        loc = re.search(r"file_location_id=(\d+)", tables["StackFrames"].get(frame_id, ""))
        spec = tables["FileLocations"].get(int(loc.group(1)), "") if loc else ""
        f, n = re.search(r"file_name_id=(\d+)", spec), re.search(r"\bline=(\d+)", spec)
        name = tables["FileNames"].get(int(f.group(1)), "?").strip('"') if f else "?"
        return f"{name}:{n.group(1)}" if n else name

    def source(rest: str) -> str | None:
        op = re.search(r'op_name="([^"]*)"', rest)
        if not op:
            return None
        inline, line_no = re.search(r'source_file="([^"]*)"', rest), re.search(r"source_line=(\d+)", rest)
        stack = re.search(r"stack_frame_id=(\d+)", rest)
        if inline:
            at = f"{inline.group(1)}:{line_no.group(1) if line_no else '?'}"
        elif stack:
            at = frame(int(stack.group(1)))
        else:
            return op.group(1) if "/" in op.group(1) else None  # a parameter's bare name says nothing
        return f"{op.group(1)} at {at}"

    computations, _ = _computations(text)
    out = {}
    for body in computations.values():
        for name, rest, _ in body:
            found = source(rest)
            called = re.search(r"calls=%?([\w.\-]+)", rest)
            if found is None and called and called.group(1) in computations:
                inner = computations[called.group(1)]
                # The root, then (a multi-output fusion's root is a tuple, which has no metadata)
                # the outputs it gathers, then the rest: what the kernel is for before what it reads.
                root = [r for r in inner if r[2]]
                gathered = re.findall(r"%([\w.\-]+)", root[0][1].split(" tuple(", 1)[1]) \
                    if root and " tuple(" in root[0][1] else []
                by_name = {r[0]: r for r in inner}
                # Nearest the root first: a body opens with what it reads (iotas, broadcasts).
                ranked = root + [by_name[n] for n in gathered if n in by_name] + [r for r in inner[::-1] if not r[2]]
                found = next((src for src in (source(r[1]) for r in ranked) if src), None)
                if found is None:
                    found = _signature(rest, inner)
            if found:
                out[name.replace(".", "_")] = found
    return out


def _signature(rest: str, body: list[tuple[str, str, bool]]) -> str:
    """What a fusion without any source metadata computes, from its shapes alone (XLA's own
    rewrites, such as splitting a long reduction into a padded two-stage one, leave none):
    "no source: f32[64,33] from bf16[64,33,2048] {convert, pad, reduce}", its result, its
    parameters in order and the operations inside (optimized HLO names operands without types)."""
    params = sorted((int(m.group(2)), m.group(1)) for _, r, _ in body
                    if (m := re.match(r"(\S+?)(?:\{[^}]*\})?\s+parameter\((\d+)\)", r)))
    ops = sorted({m.group(1) for _, r, _ in body if (m := re.search(r"\]\S*\s+([a-z][\w\-]*)\(", r))
                  and m.group(1) not in ("parameter", "constant")})
    types = re.findall(r"\w+\[[\d,]*\]", rest.split(" fusion(")[0])  # a multi-output fusion: a tuple of them
    counts = {t: types.count(t) for t in types}
    result = ", ".join(t + (f" x{n}" if n > 1 else "") for t, n in counts.items()) or "?"
    return f"no source: {result} from {', '.join(t for _, t in params) or 'nothing'} {{{', '.join(ops)}}}"


_ELEMENT_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s16": 2, "u16": 2, "f32": 4, "s32": 4,
                  "u32": 4, "f64": 8, "s64": 8, "u64": 8}
_CALL = re.compile(r"^(.*?)\s([a-z][\w\-]*)\((.*)$")  # "<result type> <opcode>(<operands>), attributes"
_NO_WORK = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "opt-barrier"}


def _bytes(types: str) -> int:
    """Bytes of every array type in `types` ("bf16[8,33]{1,0}", or a tuple of them)."""
    return sum(_ELEMENT_BYTES.get(dt, 4) * math.prod(int(x) for x in dims.split(",") if x)
               for dt, dims in re.findall(r"\b([a-z]+\d*)\[([\d,]*)\]", types))


def hlo_traffic(text: str, sources: dict[str, str] | None = None) -> list[dict]:
    """What each kernel of a compiled program reads and writes: one {"name", "kind", "bytes",
    "source"} for every instruction of optimized HLO's entry computation that does work (fusions,
    library calls such as cuBLAS's, copies), its result's bytes plus its operands'. A fusion
    parameter that it only slices counts as the slices it takes. At the card's bandwidth, the
    fusions' sum is the least time the program's non-matmul kernels can take: the floor the
    counted model bytes (`verifier_work`) do not see, since they count each tensor once."""
    computations, entry = _computations(text)
    sources = hlo_sources(text) if sources is None else sources
    types, out = {}, []
    for name, rest, _ in computations.get(entry, []):
        m = _CALL.match(rest)
        if not m:
            continue
        result, op, args = m.groups()
        types[name] = result
        if op in _NO_WORK:
            continue
        operands = re.findall(r"%([\w.\-]+)", re.split(r"\),\s", args, maxsplit=1)[0])
        called = re.search(r"calls=%?([\w.\-]+)", rest)
        body = computations.get(called.group(1), []) if op == "fusion" and called else []
        read = sum(_read(i, types.get(a, ""), body) for i, a in enumerate(operands))
        target = re.search(r'custom_call_target="([^"]*)"', rest)
        out.append({"name": name, "kind": _kind(name, op, target.group(1) if target else ""),
                    "bytes": _bytes(result) + read, "source": sources.get(name.replace(".", "_"), op)})
    return out


def _kind(name: str, op: str, target: str) -> str:
    """A kernel's kind by its instruction: "matmul" (cuBLAS calls, XLA's Triton GEMM fusions),
    "attention" (cuDNN's), "fusion" (XLA's other generated kernels) or "other" (copies, the rest)."""
    if (op == "custom-call" and re.search(r"cublas|gemm|matmul", target, re.I)) or name.startswith("gemm_fusion"):
        return "matmul"
    if op == "custom-call" and "cudnn" in target.lower():
        return "attention"
    return "fusion" if op == "fusion" else "other"


def _read(index: int, whole: str, body: list[tuple[str, str, bool]]) -> int:
    """Bytes a fusion reads of its `index`th operand (of type `whole`): the slices it takes where
    every use in its body is a slice, else all of it."""
    param = next((n for n, r, _ in body if re.search(rf"\sparameter\({index}\)", r)), None)
    if param is None:
        return _bytes(whole)
    uses = [(m.group(1), m.group(2)) for _, r, _ in body  # (result type, opcode) of each user
            if (m := _CALL.match(r)) and re.search(rf"%{re.escape(param)}\b", m.group(3))]
    if uses and all(op in ("slice", "dynamic-slice") for _, op in uses):
        return sum(_bytes(t) for t, _ in uses)
    return _bytes(whole)


def traffic_summary(kernels: list[dict], top: int = 12) -> dict:
    """`hlo_traffic`'s kernels summed: bytes by kind (`_kind`), and the `top` sources of the
    fusions (XLA's own non-matmul kernels, whose time is their traffic) by bytes."""
    by_op: dict[str, int] = {}
    by_source: dict[str, list[int]] = {}
    for k in kernels:
        by_op[k["kind"]] = by_op.get(k["kind"], 0) + k["bytes"]
        if k["kind"] == "fusion":
            key = _short(k["source"]) if " at " in k["source"] else k["source"][:120]
            acc = by_source.setdefault(key, [0, 0])
            acc[0], acc[1] = acc[0] + k["bytes"], acc[1] + 1
    ranked = sorted(by_source.items(), key=lambda kv: -kv[1][0])[:top]
    return {"bytes": by_op, "fusion_top": [{"source": s, "bytes": b, "kernels": n} for s, (b, n) in ranked]}


def summarize(events: Iterable[tuple[str, float, float]], calls: int, wall_s: float, top: int = 12,
              sources: dict[str, str] | None = None, top_sources: int = 25) -> dict:
    """Per call: seconds and counts of kernels by category, the busy time (their union), the device's span
    from first kernel start to last kernel end, its idle part, and the `top` kernels by time, each
    with its HLO source where `sources` (`hlo_sources`) names it, and then, by source, the
    `top_sources` operations and lines whose kernels took longest. `events` are (kernel name, start
    ns, duration ns)."""
    events = list(events)
    if not events:
        return {"error": "the trace holds no device kernels (a CPU, or a profiler without GPU support)"}
    by_cat, by_name, counts = {}, {}, {}
    for name, _, dur in events:
        by_cat[category(name)] = by_cat.get(category(name), 0.0) + dur
        counts[category(name)] = counts.get(category(name), 0) + 1
        n, t = by_name.get(name, (0, 0.0))
        by_name[name] = (n + 1, t + dur)
    intervals = [(s, s + d) for _, s, d in events]
    busy = _union_ns(intervals)
    span = max(e for _, e in intervals) - min(s for s, _ in intervals)
    per = lambda ns: ns / 1e9 / calls  # noqa: E731
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    out = {"calls": calls, "wall_s": wall_s / calls, "span_s": per(span), "busy_s": per(busy),
           "idle_s": per(span - busy), "kernels": len(events) / calls,
           "by_category_s": {k: per(v) for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1])},
           "kernels_by_category": {k: n / calls for k, n in counts.items()},
           "top": [{"kernel": name[:160], "category": category(name), "s": per(t), "count": n / calls,
                    **({"source": sources[name][:300]} if sources and name in sources else {})}
                   for name, (n, t) in ranked]}
    if sources:
        # The generated kernels' time by the source line they came from: many small fusions of
        # one line (a norm's backward in every layer) add up where no single kernel stands out.
        # cuBLAS's and cuDNN's kernels carry their library's names, not an HLO one: unnamed here.
        by_line: dict[str, list[float]] = {}
        for name, (n, t) in by_name.items():
            line = sources.get(name, "unnamed (library kernels, or no HLO instruction of this name)")
            acc = by_line.setdefault(_short(line) if " at " in line else line, [0, 0.0])
            acc[0], acc[1] = acc[0] + n, acc[1] + t
        ranked_lines = sorted(by_line.items(), key=lambda kv: -kv[1][1])[:top_sources]
        out["by_source"] = [{"source": line[:300], "s": per(t), "kernels": n / calls} for line, (n, t) in ranked_lines]
    return out


def device_events(data) -> list[tuple[str, float, float]]:
    """(name, start ns, duration ns) of every kernel on a GPU plane's stream lines of a trace
    (`jax.profiler.ProfileData`)."""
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


def device_profile(run_one: Callable[[], object], calls: int = 3, hlo_text: str | None = None,
                   hlo_path: str | None = None, traffic: bool = True) -> dict:
    """`summarize` of `calls` calls of `run_one` (compiled and warm already; each call's result is
    waited for before the trace stops), its top kernels named from `hlo_text`, the program's
    optimized HLO, where given, with that program's bytes by kernel kind (`hlo_traffic`; not with
    `traffic` False, for a second trace of a program whose bytes are already counted); the text
    is also kept, gzipped, at `hlo_path` if given (a GPU's optimized program cannot be had on the
    CPU machine where its trace is read). A profiler that
    fails (no CUPTI, say) gives {"error": ...}: the figures timed before it must not be lost to a
    side figure."""
    try:
        if hlo_text and hlo_path:
            atomic_write_bytes(hlo_path, gzip.compress(hlo_text.encode(), 6))
        sources = hlo_sources(hlo_text) if hlo_text else None
        out = _traced(run_one, calls, sources)
        if hlo_text and traffic:
            out["traffic"] = traffic_summary(hlo_traffic(hlo_text, sources))
        return out
    except Exception as e:  # noqa: BLE001
        return {"error": f"the trace failed: {type(e).__name__}: {str(e)[:300]}"}


def _traced(run_one: Callable[[], object], calls: int, sources: dict[str, str] | None) -> dict:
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
        data = jax.profiler.ProfileData.from_file(files[0])
        out = summarize(device_events(data), calls, wall, sources=sources)
        out["host"] = host_summary(host_events(data), calls)
        return out


def host_events(data) -> list[tuple[str, float, float]]:
    """(name, start ns, duration ns) of the runtime's events on the dispatching Python thread of a
    trace (`jax.profiler.ProfileData`): what the host does per call before the device can run it
    (PjRt's execute, preparing arguments, creating outputs, launching thunks). The Python tracer's
    own function events ("$file.py:N name") are left out."""
    out = []
    for plane in data.planes:
        if not plane.name.startswith("/host:"):
            continue
        for line in plane.lines:
            if line.name.startswith("python"):
                out.extend((e.name, float(e.start_ns), float(e.duration_ns)) for e in line.events
                           if not e.name.startswith("$"))
    return out


def host_summary(events: Iterable[tuple[str, float, float]], calls: int, top: int = 8) -> dict:
    """The `top` host events by time per call, each with its count per call. Events nest (an
    execute holds its argument handling), so the times overlap and do not add up to a span."""
    by_name: dict[str, list[float]] = {}
    for name, _, dur in events:
        acc = by_name.setdefault(name, [0, 0.0])
        acc[0], acc[1] = acc[0] + 1, acc[1] + dur
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    return {"top": [{"event": name[:160], "s": t / 1e9 / calls, "count": n / calls} for name, (n, t) in ranked]}


def lines(profile: dict, what: str = "the step") -> list[str]:
    """The profile of one call of `what` as note lines for bench.md."""
    host = ([f"host events of {what} per call (nested, so they overlap): "
             + "; ".join(f"{t['event'][:70]} {t['s'] * 1e3:.2f} ms x{t['count']:g}" for t in profile["host"]["top"])]
            if profile.get("host", {}).get("top") else [])
    if "error" in profile:
        return [f"device profile: {profile['error']}"] + host
    cats = ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in profile["by_category_s"].items())
    tops = "; ".join(f"{t['kernel'][:60]} ({t['category']}"
                     + (f", {_short(t['source'])}" if "source" in t else "") + f") {t['s'] * 1e3:.2f} ms x{t['count']:g}"
                     for t in profile["top"][:5])
    out = [f"device profile of {what} (per call, {profile['kernels']:.0f} kernels): span "
           f"{profile['span_s'] * 1e3:.2f} ms, kernels busy {profile['busy_s'] * 1e3:.2f} ms, idle "
           f"{profile['idle_s'] * 1e3:.2f} ms; by kind: {cats}; largest: {tops}"]
    if profile.get("traffic"):
        kinds = ", ".join(f"{k} {v / 1e9:.1f} GB" for k, v in sorted(profile["traffic"]["bytes"].items(), key=lambda kv: -kv[1]))
        out.append(f"bytes the compiled program's kernels read and write, by kind: {kinds}; fusions by source: "
                   + "; ".join(f"{t['source'][:70]} {t['bytes'] / 1e9:.2f} GB" for t in profile["traffic"]["fusion_top"][:5]))
    if profile.get("by_source"):
        out.append(f"device profile of {what}, generated kernels by source: "
                   + "; ".join(f"{b['source'][:90]} {b['s'] * 1e3:.2f} ms x{b['kernels']:g}" for b in profile["by_source"][:8]))
    return out + host


def steady(short: dict, long: dict) -> dict | None:
    """A step's kernels in a long run's steady state, from two traces of the same step, `short`
    and `long` (`device_profile`s of n1 < n2 calls): each per-call figure as the slope
    (n2 x_long - n1 x_short) / (n2 - n1), so what a trace's first call pays once (a device gone
    idle before it, slower at first) drops out, as `bench_train.steady_state` takes it out of the
    step's time. Busy, span, the kernels by kind and by source (sources in both); `short`'s bytes
    (`traffic`, the same program). None if either trace failed or they are not n1 < n2."""
    if "error" in short or "error" in long or long.get("calls", 0) <= short.get("calls", 0):
        return None
    n1, n2 = short["calls"], long["calls"]
    slope = lambda a, b: (n2 * b - n1 * a) / (n2 - n1)  # noqa: E731
    cats = {k: slope(short["by_category_s"].get(k, 0.0), v) for k, v in long["by_category_s"].items()}
    first = {b["source"]: b["s"] for b in short.get("by_source", [])}
    out = {"calls": [n1, n2], "busy_s": slope(short["busy_s"], long["busy_s"]),
           "span_s": slope(short["span_s"], long["span_s"]), "by_category_s": cats,
           "by_source": [{"source": b["source"], "s": slope(first[b["source"]], b["s"])}
                         for b in long.get("by_source", []) if b["source"] in first]}
    if "traffic" in short:
        out["traffic"] = short["traffic"]
    return out


def steady_line(st: dict) -> str:
    """`steady`'s figures as a note line for bench.md."""
    cats = ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in sorted(st["by_category_s"].items(), key=lambda kv: -kv[1]))
    return (f"the step traced again for {st['calls'][1]} calls: in a long run's steady state (the slope between "
            f"the traces of {st['calls'][0]} and {st['calls'][1]}) kernels busy {st['busy_s'] * 1e3:.2f} ms a step, "
            f"span {st['span_s'] * 1e3:.2f} ms; by kind: {cats}")


# Where XLA roots the fused optimizer update of a train step: optax's `apply_updates`
# (optax/_src/update.py), which the traffic's fusion sources name by file and line.
OPTIMIZER_SOURCE = "update.py:"


def kernel_floor(profile: dict, flops: float, peak: dict | None, least_bytes: float | None = None) -> dict | None:
    """The least time a traced train step could take keeping the kernels it cannot do without as
    they ran: its matmul and attention kernels' measured time, plus its optimizer's bytes
    (`OPTIMIZER_SOURCE` fusions) at the card's full bandwidth, with every other kernel and every
    gap at zero; and the MFU of `flops` that allows. A lower bound on the time: the optimizer's
    bytes are those of the traffic's top sources rooted in `apply_updates` (`optimizer_found`
    False: none there, so not counted). With the traffic's bytes by kind, also `program_s`: the
    matmuls and attention as they ran plus every other kernel's bytes (`program_bytes`) at full
    bandwidth, the least this compiled program can take. With `least_bytes` (what the step's work
    outside its matmuls and attention must move at the least, `bench_suite.elementwise_bytes`),
    also `least_s`: the matmuls and attention as they ran plus those bytes at the card's bandwidth,
    the least any program built on those library kernels can take; and `least_measured_s`, the same
    at the bandwidth the optimizer's own kernels reached in the trace (`optimizer_tbs`, its bytes
    over their time), where the trace has their time. None without a trace, the program's traffic
    (traces before session 31 have none) or a peak."""
    cats = profile.get("by_category_s")
    if "error" in profile or not cats or not peak or "traffic" not in profile:
        return None
    opt_bytes = sum(t["bytes"] for t in profile["traffic"].get("fusion_top", []) if OPTIMIZER_SOURCE in t["source"])
    out = {"matmul_s": cats.get("matmul", 0.0), "attention_s": cats.get("attention", 0.0),
           "optimizer_bytes": opt_bytes, "optimizer_s": opt_bytes / peak["hbm"], "optimizer_found": bool(opt_bytes)}
    library_s = out["matmul_s"] + out["attention_s"]
    out["seconds"] = library_s + out["optimizer_s"]
    out["mfu"] = flops / out["seconds"] / peak["bf16"]
    # The floor of this compiled program rather than of the step: every kernel but the matmuls and
    # the attention at full bandwidth on the bytes it moves, the optimizer's among them.
    moved = sum(b for kind, b in profile["traffic"].get("bytes", {}).items() if kind not in ("matmul", "attention"))
    if moved:
        out["program_bytes"] = moved
        out["program_s"] = library_s + moved / peak["hbm"]
        out["program_mfu"] = flops / out["program_s"] / peak["bf16"]
    if least_bytes:
        out["least_bytes"] = least_bytes
        out["least_s"] = library_s + least_bytes / peak["hbm"]
        out["least_mfu"] = flops / out["least_s"] / peak["bf16"]
        opt_s = sum(b["s"] for b in profile.get("by_source", []) if OPTIMIZER_SOURCE in b["source"])
        if opt_bytes and opt_s > 0:
            # A card's streaming kernels reach less than its datasheet bandwidth; the optimizer's
            # (one pass over every weight, nothing to wait on but memory) say how much less.
            out["optimizer_tbs"] = opt_bytes / opt_s / 1e12
            out["least_measured_s"] = library_s + least_bytes / min(opt_bytes / opt_s, peak["hbm"])
            out["least_measured_mfu"] = flops / out["least_measured_s"] / peak["bf16"]
    return out


def kernel_floor_line(floor: dict) -> str:
    """`kernel_floor`'s result as a note line for bench.md."""
    line = (f"the kernels it cannot do without, as they ran: matmuls {floor['matmul_s'] * 1e3:.2f} ms + attention "
            f"{floor['attention_s'] * 1e3:.2f} ms + the optimizer's {floor['optimizer_bytes'] / 1e9:.2f} GB at the "
            f"card's bandwidth {floor['optimizer_s'] * 1e3:.2f} ms = {floor['seconds'] * 1e3:.2f} ms, so at most "
            f"{100 * floor['mfu']:.1f}% MFU with every other kernel and gap at zero")
    if not floor["attention_s"]:  # a materialized attention: its products are matmuls, its softmax generated kernels
        line += " (no attention kernels: the attention's score-sized softmax passes are left out, so this bound is loose)"
    if not floor.get("optimizer_found", True):
        line += " (no optimizer fusion among the traffic's top sources, so its bytes are not counted)"
    if floor.get("program_s"):
        line += (f"; this compiled program's floor, every other kernel at the card's bandwidth on the "
                 f"{floor['program_bytes'] / 1e9:.1f} GB it moves: {floor['program_s'] * 1e3:.2f} ms, at most "
                 f"{100 * floor['program_mfu']:.1f}% MFU")
    if floor.get("least_s"):
        line += (f"; any program on these library kernels: they as they ran + the {floor['least_bytes'] / 1e9:.1f} GB "
                 f"the rest must move at the least (each op reading its inputs and writing its outputs once) "
                 f"at the card's bandwidth: {floor['least_s'] * 1e3:.2f} ms, at most {100 * floor['least_mfu']:.1f}% MFU")
        if floor.get("least_measured_s"):
            line += (f"; at the {floor['optimizer_tbs']:.2f} TB/s the optimizer's kernels reached: "
                     f"{floor['least_measured_s'] * 1e3:.2f} ms, at most {100 * floor['least_measured_mfu']:.1f}% MFU")
    return line


def _short(source: str) -> str:
    """An HLO source shortened for a table note: the op's last two name parts and the file's name."""
    op, _, at = source.partition(" at ")
    return "/".join(op.split("/")[-2:]) + (f" at {os.path.basename(at)}" if at else "")


def main(argv=None) -> int:
    """Bytes by kernel kind and the fusions' largest sources of an optimized HLO file (as the train
    rows keep it, `raw/train_grouped.hlo.txt.gz`), with the time they need at a bandwidth."""
    import argparse

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("hlo", help="optimized HLO text, plain or .gz")
    p.add_argument("--bandwidth-tbs", type=float, default=3.35, help="HBM TB/s (3.35: H100 SXM; 4.8: H200)")
    p.add_argument("--top", type=int, default=20)
    args = p.parse_args(argv)
    try:
        with (gzip.open if args.hlo.endswith(".gz") else open)(args.hlo, "rt") as f:
            text = f.read()
    except (OSError, EOFError) as e:
        print(f"bench_profile: cannot read {args.hlo}: {e}", file=sys.stderr)
        return 2
    kernels = hlo_traffic(text)
    if not kernels:
        print(f"bench_profile: {args.hlo} holds no entry computation with kernels (not optimized HLO text?)",
              file=sys.stderr)
        return 2
    summary = traffic_summary(kernels, args.top)
    ms = lambda b: b / (args.bandwidth_tbs * 1e12) * 1e3  # noqa: E731
    print(f"{len(kernels)} kernels; at {args.bandwidth_tbs} TB/s:")
    for kind, b in sorted(summary["bytes"].items(), key=lambda kv: -kv[1]):
        print(f"  {kind:9s} {b / 1e9:8.2f} GB  {ms(b):7.2f} ms")
    print("fusions by source:")
    for t in summary["fusion_top"]:
        print(f"  {t['bytes'] / 1e9:8.2f} GB  {ms(t['bytes']):7.2f} ms  x{t['kernels']:<4d} {t['source']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
