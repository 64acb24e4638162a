"""Verifier training throughput: grouped (prefix-shared) vs per-pair formulation, comparisons/s and MFU.

    python experiments/bench_train.py [--presets tiny,small] [--groups 8] [--k 8] [--steps 5]
        [--dtype bfloat16] [--peak-tflops 989] [--out bench_train.json] [--compile-only]

For each preset, on one device, with synthetic inputs of the real shapes:
- grouped: a batch of G groups of K candidates; the prefix (image + instruction) runs once per
  group and the K suffixes over its KV cache; the loss forms all C(K,2) comparisons on device;
- per-pair: what LLaVA-RLHF does, each comparison as two full sequences (prefix repeated), a batch
  of P = G*K/2 pairs (the same number of sequences as the grouped batch of K rows per group).
Each is one jitted training step (Adam, grads over the trainable set). FLOPs are counted from the
model's shapes (`bench_suite.verifier_work`), and MFU = counted FLOPs / step time / peak (default:
H100 SXM bf16 dense, 989 TFLOP/s). XLA's cost analysis is recorded beside it ("xla_tflops") but is
not used: on a GPU it leaves out the matmuls it hands to cuBLAS (an H100 run of `1b` reported 5.1
TFLOP for a step of 66 counted). `--compile-only` runs nothing: each step is lowered and compiled
on shapes alone, for the seconds a first step waits and XLA's memory estimate on this backend.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from rmjax.fileio import atomic_write_text
from rmjax.losses import grouped_margin_bradley_terry, margin_bradley_terry
from rmjax.models.lora import trainable_filter
from rmjax.models.verifier import build_verifier, count_params, prompt_builder, verifier_preset
from rmjax.prompt import PromptBatch


def inputs(cfg, groups: int, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    size = cfg.vit.image_size
    prompt = prompt_builder(cfg.tokenizer, cfg.vocab_size)(["put the carrot on the plate"] * groups)
    v = cfg.vocab_size
    return (jnp.asarray(rng.integers(0, 255, (groups, size, size, 3)), jnp.uint8), prompt,
            jnp.asarray(rng.integers(v - 256, v, (groups, k, 7)), jnp.int32),
            jnp.asarray(rng.uniform(size=(groups, k)), jnp.float32))


def loss_fn(mode: str):
    """`loss(model, images [G, H, W, 3], prompt, tokens [G, K, 7], nrmse [G, K])` of one formulation:
    "grouped" (prefix once per group, all C(K,2) comparisons) or "per-pair" (LLaVA-RLHF's: each
    comparison as two full sequences; groups of K become K/2 pairs each)."""

    def loss(m, images, prompt, tokens, nrmse):
        if mode == "grouped":
            rewards = m(images, prompt, tokens)
            return grouped_margin_bradley_terry(rewards, nrmse, jnp.ones_like(nrmse, bool), 0.1)[0]
        g, k = tokens.shape[:2]
        pair_tokens = tokens.reshape(g * k // 2, 2, 7)
        rep = lambda x: jnp.repeat(x, k // 2, axis=0)  # noqa: E731
        pair_prompt = PromptBatch(rep(prompt.prefix_ids), rep(prompt.prefix_mask), prompt.suffix_ids,
                                  prompt.image_index)
        r = m.score_full(rep(images), pair_prompt, pair_tokens)
        return margin_bradley_terry(r[:, 0], r[:, 1], jnp.full(r.shape[0], 0.1), 0.1)

    return loss


def make_step(cfg, mode: str, parts: bool = False, abstract: bool = False, compiler_options: dict | None = None,
              tx=None):
    """(jitted train step `(state, *batch) -> (state, loss)`, state, model); with `parts`, also
    {"forward": loss only, "grad": loss and gradients without the update}, for attributing the step.
    With `abstract`, state and model hold shapes and dtypes only (nothing allocated): enough to
    lower and compile the step, as `compile_step` does. `compiler_options` (XLA's debug options,
    {"xla_gpu_dot_merger_threshold_mb": 0}, say) compile the step with those set. `tx` is the
    optimizer (default Adam at 2e-5, as the PyTorch peer's AdamW: no clipping)."""

    def build():
        model = build_verifier(cfg, 0)
        return model, nnx.Optimizer(model, tx or optax.adam(2e-5), wrt=trainable_filter(cfg.lora))

    model, opt = nnx.eval_shape(build) if abstract else build()
    graphdef, state = nnx.split((model, opt))
    trainable = trainable_filter(cfg.lora)
    loss = loss_fn(mode)

    def step(state, *batch):
        model, opt = nnx.merge(graphdef, state)
        value, grads = nnx.value_and_grad(loss, argnums=nnx.DiffState(0, trainable))(model, *batch)
        opt.update(model, grads)
        return nnx.state((model, opt)), value

    jitted = jax.jit(step, donate_argnums=(0,), compiler_options=compiler_options)
    if not parts:
        return jitted, state, model

    def forward(state, *batch):
        return loss(nnx.merge(graphdef, state)[0], *batch)

    def grad(state, *batch):
        model = nnx.merge(graphdef, state)[0]
        value, grads = nnx.value_and_grad(loss, argnums=nnx.DiffState(0, trainable))(model, *batch)
        return value, grads

    return jitted, state, model, {"forward": jax.jit(forward), "grad": jax.jit(grad)}


@contextlib.contextmanager
def _decoder_with(name: str, value):
    """While open, `rmjax.models.decoder.<name>` is `value` (read when a step is traced); restored after."""
    from rmjax.models import decoder

    saved = getattr(decoder, name)
    setattr(decoder, name, value)
    try:
        yield
    finally:
        setattr(decoder, name, saved)


def einsum_backward_without_barrier():
    """While open, the decoder's einsum attention as it was before session 31: the same forward and
    gradients, its backward's recompute not tied to its cotangent (`decoder._einsum_attention_bwd`),
    so XLA may merge it with the forward and hoist it. A step traced inside is the earlier program,
    timed beside the current one in the same call."""
    from rmjax.models import decoder

    earlier = jax.custom_vjp(decoder._einsum_attention.fun)
    earlier.defvjp(decoder._einsum_attention_fwd, decoder._einsum_backward)
    return _decoder_with("_einsum_attention", earlier)


def training_pack(pack: int):
    """While open, a fused attention under a gradient packs `pack` candidate rows a query sequence
    (`decoder.TRAIN_PACK`, read when the step is traced; the same function at every pack). A step
    first traced inside is that program, timed beside the one at the default pack in the same
    call: `make_step` builds a new jitted step each time, so nothing traced before is reused."""
    return _decoder_with("TRAIN_PACK", pack)


def time_step(step, state, args, steps: int, after: Callable | None = None, losses: list | None = None,
              timing: dict | None = None):
    """(seconds per step, XLA's FLOPs of the step, last loss, seconds to trace and compile it):
    compiled once, a warm-up, then the mean of `steps`; `losses`, if given, gets every step's loss
    (the warm-up's first: the loss at the initial weights, then after one update, ...). `after`,
    if given, is then called with a function that runs one more step and returns its loss (the
    step donates its state, so only this function can go on stepping it: a profile of the same
    compiled step, say) and with the compiled step (whose optimized HLO names the profile's
    kernels). `timing`, if given, gets `steady_state`'s split of the step's time, from runs of
    `2 * steps` and `LONG_RUN * steps` more steps, and the training loops' figures."""
    t0 = time.perf_counter()
    compiled = step.lower(state, *args).compile()  # called directly below: one compile, not two
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0)) if cost else 0.0
    state, loss = compiled(state, *args)  # warm-up
    jax.block_until_ready(loss)
    seen = [loss]
    state, loss, _, first_s, _ = _run_steps(compiled, state, args, steps, seen)
    dt = first_s / steps
    if losses is not None:
        losses.extend(float(x) for x in seen)
    if timing is not None:
        state, _, _, short_s, _ = _run_steps(compiled, state, args, 2 * steps, [])
        state, _, enqueue_s, longer_s, first_call_s = _run_steps(compiled, state, args, LONG_RUN * steps, [])
        timing.update(steady_state(2 * steps, short_s, LONG_RUN * steps, longer_s, enqueue_s, first_call_s))
        state, timing["loops"] = time_loops(compiled, state, args, 2 * steps)
    if after is not None:
        box = [state]

        def one():
            box[0], step_loss = compiled(box[0], *args)
            return step_loss

        after(one, compiled)
    return dt, flops, float(loss), compile_s


def _run_steps(compiled, state, args, n: int, seen: list):
    """`n` steps dispatched back to back, synced once at the end: (state, last loss, seconds the
    host took to enqueue them, seconds until the last was done, seconds the first call took to
    return). Each loss is appended to `seen`, kept on the device: reading one inside the loop
    would sync it."""
    t0 = time.perf_counter()
    first = None
    for _ in range(n):
        state, loss = compiled(state, *args)
        seen.append(loss)
        first = time.perf_counter() - t0 if first is None else first
    enqueued = time.perf_counter() - t0
    jax.block_until_ready(loss)
    return state, loss, enqueued, time.perf_counter() - t0, first


def time_loops(compiled, state, args, n: int) -> tuple[Any, dict]:
    """(state, seconds per step of `n` steps driven as a training loop drives them): each step's
    batch put from host arrays, as `rmjax.train.fit` puts it, and its loss read on the host
    `read_each` before the next step is dispatched (fit until session 36), `one_in_flight` once the
    next is dispatched (fit since), or `back_to_back` once at the end of the `n` (the bound: the
    device never waits for the host unless the host enqueues more slowly than the device runs)."""
    host = [np.asarray(a) if isinstance(a, jax.Array) else a for a in args]
    place = [a.sharding if isinstance(a, jax.Array) else None for a in args]

    def batch():
        return [jax.device_put(h, p) if p is not None else h for h, p in zip(host, place)]

    out = {"steps": n}
    for name, lag in (("read_each", 0), ("one_in_flight", 1), ("back_to_back", n)):
        t0 = time.perf_counter()
        waiting = []
        for _ in range(n):
            state, loss = compiled(state, *batch())
            waiting.append(loss)
            if len(waiting) > lag:
                float(waiting.pop(0))
        for loss in waiting:
            float(loss)
        out[f"{name}_s"] = (time.perf_counter() - t0) / n
    return state, out


# The long run `steady_state` takes, in multiples of a timed run's steps. On an H100 (session 38)
# the `1b` step's slope between runs of 3 and 6 steps came out at 64.5-67.6 ms, below its own
# traced kernels (69 ms busy), and between 6 and 24 steps at 70.5 ms, which the trace agrees
# with: a 3-step run's fixed cost is not a longer run's, so a slope that short misreads the step.
LONG_RUN = 8


def steady_state(steps: int, first_s: float, longer_steps: int, longer_s: float, enqueue_s: float,
                 first_call_s: float) -> dict:
    """A run of `steps` steps took `first_s`, a run of `longer_steps` took `longer_s`: each is a
    fixed cost paid once a run (the wait before the first kernel, the last step's drain) plus the
    steps, so their difference is `longer_steps - steps` steps alone. The step a long training run
    sees is that slope; a timed mean carries the fixed cost divided by its steps. `enqueue_s`, the
    host's time to dispatch the longer run, says whether the host keeps ahead of the device: a host
    that enqueues a step in about the step's time is what sets the pace. `first_call_s`, the host
    time of that run's first call, is what the device waits for before a run's first kernel."""
    step_s = (longer_s - first_s) / (longer_steps - steps)
    return {"steps": steps, "first_s": first_s, "longer_steps": longer_steps, "longer_s": longer_s,
            "step_s": step_s, "fixed_s": first_s - steps * step_s, "enqueue_s": enqueue_s / longer_steps,
            "first_call_s": first_call_s}


def compile_step(step, state, args) -> dict:
    """Seconds to trace + lower and to compile the step, and XLA's memory estimate of the compiled
    program (bytes of arguments, outputs, temporaries; donated arguments alias outputs): what a
    first step waits for and whether it fits, without running (or allocating) anything."""
    t0 = time.perf_counter()
    lowered = step.lower(state, *args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    out = {"lower_s": t1 - t0, "compile_s": time.perf_counter() - t1}
    ma = compiled.memory_analysis()
    if ma is not None:
        out.update(argument_bytes=int(ma.argument_size_in_bytes), output_bytes=int(ma.output_size_in_bytes),
                   temp_bytes=int(ma.temp_size_in_bytes), alias_bytes=int(ma.alias_size_in_bytes))
        out["peak_bytes"] = out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    return out


def time_parts(parts: dict, state, args, steps: int) -> dict:
    """Seconds of each of `make_step(..., parts=True)`'s functions (loss only; loss + gradients),
    compiled once, a warm-up, then the mean of `steps` calls. The step minus "grad" is the update."""
    out = {}
    for name, fn in parts.items():
        compiled = fn.lower(state, *args).compile()
        jax.block_until_ready(compiled(state, *args))
        t0 = time.perf_counter()
        for _ in range(steps):
            y = compiled(state, *args)
        jax.block_until_ready(y)
        out[f"{name}_s"] = (time.perf_counter() - t0) / steps
        del compiled, y
    return out


def step_gemms(cfg, model, groups: int, k: int, prefix: int, suffix: int, mode: str, separate: bool = False,
               train: bool = True, fused: bool = False) -> dict:
    """Every matrix product one training step runs (with `train=False`, one scoring forward: the
    same products without gradients or remat), as {(M, K, N): count}: `model`'s Linear kernels
    and LoRA adapters, each at the rows that pass through it, in the forward pass, the input
    gradient (dX, [M, N] x [N, K]) and the weight gradient (dW, [K, M] x [M, N]) where the weight
    trains; remat adds a second forward of the rematerialized towers. Under LoRA the frozen ViT
    and projector need no backward at all (nothing before them trains). Attention's batched
    products are left out (they are not Linear layers). In the grouped step each decoder Linear
    runs once over the prefix rows (G * prefix) and candidate rows (G * K * suffix) together, as
    the model's joint pass does (`Decoder.prefill_extend`), except in the last layer, where k and
    v read every row and q, o and the MLP each candidate's final token alone (G * K rows: the
    reward's); `separate` counts them as the two products per Linear the model ran before that
    pass (prefill, then extend, whose last layer runs every candidate row). With `fused`, each
    decoder layer's q, k and v count as one product over all its rows (N = their widths summed;
    in the last layer k|v, q apart on its own rows), and gate and up as one: the products a model
    with concatenated kernels would run (a candidate speed-up, timed by `bench_latency` beside
    the plain floor; XLA's dot merger leaves 7B-sized products unmerged).
    `experiments/bench_suite.py` times these shapes alone for the matmul floor."""
    from rmjax.models.lora import LoRALinear

    n_img = cfg.vit.num_patches + 1
    if mode == "grouped":
        images, dec_rows = groups, groups * prefix + groups * k * suffix
    else:  # per-pair: G*K full sequences, one image per pair
        images, dec_rows = groups * k // 2, groups * k * (prefix + suffix)
    lora = cfg.lora is not None
    if fused and (lora or mode != "grouped" or separate):
        raise ValueError("step_gemms: fused counts the grouped joint pass of a model without LoRA adapters")
    last = cfg.decoder.num_layers - 1
    siblings = {"q": ("q", "k", "v"), "gate": ("gate", "up")}  # fused: the first name stands for the product
    out: dict = {}

    def add(m, kk, n, trains, needs_dx, recompute):
        if not train:
            trains = needs_dx = recompute = 0
        shape = lambda *x: tuple(int(v) for v in x)  # noqa: E731
        for key, times in ((shape(m, kk, n), 1 + recompute), (shape(m, n, kk), needs_dx), (shape(kk, m, n), trains)):
            if times:
                out[key] = out.get(key, 0) + times

    def decoder_rows(path) -> list[int]:
        """Rows of each product a decoder Linear at `path` (decoder, layers, i, attn|mlp, name) runs."""
        if mode != "grouped":
            return [dec_rows]
        p, s = groups * prefix, groups * k * suffix
        suffix_only = path[2] == last and path[4] not in ("k", "v")  # the prefill needs only the last k, v
        if separate:
            return [s] if suffix_only else [p, s]
        return [groups * k if suffix_only else p + s]  # the joint pass's last layer: the final tokens

    for path, node in nnx.iter_graph(model):
        tower = path[0] if path else ""
        if tower == "decoder" and fused and isinstance(node, nnx.Linear) and path[-1] in ("k", "v", "up"):
            continue  # counted in its sibling's product
        if tower == "decoder" and isinstance(node, (LoRALinear, nnx.Linear)):  # a LoRA base: path (..., name, base)
            row_sets = decoder_rows(path)
            if fused and path[-1] in siblings:
                parent = model.decoder.layers[path[2]].attn if path[-1] == "q" else model.decoder.layers[path[2]].mlp
                names = siblings[path[-1]]
                if path[2] == last and path[-1] == "q":  # q on the final tokens, k|v on every row
                    add(row_sets[0], node.kernel.shape[0], node.kernel.shape[1], False, False, 0)
                    names = ("k", "v")
                width = sum(getattr(parent, name).kernel.shape[1] for name in names)
                rows = groups * prefix + groups * k * suffix if path[-1] == "q" else row_sets[0]
                add(rows, node.kernel.shape[0], width, False, False, 0)
                continue
        elif tower in ("vit", "projector"):
            # The patch embedding reads the patches alone (the CLS token is added after it).
            per_image = n_img - (path[:2] == ("vit", "patch_embed")) if tower == "vit" else cfg.vit.num_tokens
            row_sets = [images * per_image]
        else:
            continue
        frozen_tower = lora and tower != "decoder"
        recompute = int(cfg.remat and tower != "projector" and not frozen_tower)
        for rows in row_sets:
            if isinstance(node, LoRALinear):
                (d_in, r), d_out = node.lora_a.shape, node.lora_b.shape[1]
                add(rows, d_in, r, True, True, recompute)
                add(rows, r, d_out, True, True, recompute)
            elif isinstance(node, nnx.Linear):
                d_in, d_out = node.kernel.shape
                trains = not (lora or frozen_tower)
                add(rows, d_in, d_out, trains, not frozen_tower, recompute)
    return out


@functools.cache
def _normal_pool() -> np.ndarray:
    return np.random.default_rng(0).standard_normal(1 << 20, dtype=np.float32)


def random_operand(shape, dtype, which: int = 0) -> jax.Array:
    """Standard-normal values of `shape` tiled from one host pool of 2**20, rotated by `which`
    (operands of one product or call differ): no program compiled a shape, as `jax.random.normal`
    does (0.1-0.4 s a shape on the 2-core dev machine), and tiled random values stay random."""
    return jnp.asarray(np.resize(np.roll(_normal_pool(), 7919 * which), shape), dtype)


def chained_matmuls(a, b, n: int):
    """`a @ b` (`a.dtype` out, fp32 accumulation) n times in one program, each product made to
    depend on the one before through one element of `a`, so that XLA can neither hoist nor merge
    them. Returns the last product."""
    for _ in range(n):
        y = jnp.matmul(a, b, preferred_element_type=jnp.float32).astype(a.dtype)
        a = a.at[0, 0].set(y[0, 0])
    return y


def time_gemms(shapes: dict, dtype=jnp.bfloat16, repeats: int = 5) -> dict:
    """Seconds of each `(M, K, N)` product alone (`[M, K] @ [K, N]`, `dtype` in and out, fp32
    accumulation), and their total weighted by count: the least time the step's Linear layers take
    at the rate this device reaches on these shapes. A product's time is the difference between one
    program of 5 * `repeats` chained products and one of `repeats`, over 4 * `repeats` (the fastest
    of 3 calls of each): a call costs the host 40-90 us, longer than a small product takes an H100
    (a 768x1576x768 product timed call by call came out at 20 TFLOP/s there, 2026-12-22), and the
    step launches its products from one program. What stays in is the chain's one-element update
    per product (a small kernel: the floor errs slow, by about a microsecond a product). On a CPU
    `repeats` is 1: its products take far longer than a call's launch, and the longer chains only
    cost compile time (0.42 s a shape at 5, 0.026 s at 1: tiny fp32 shapes on the 2-core dev
    machine, 2026-12-24). The result's "repeats" is the one used."""
    if jax.default_backend() == "cpu":
        repeats = 1
    mm = jax.jit(chained_matmuls, static_argnums=2)

    def fastest(a, b, n):
        jax.block_until_ready(mm(a, b, n))  # compiles
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(mm(a, b, n))
            best = min(best, time.perf_counter() - t0)
        return best

    per, total = {}, 0.0
    for (m, kk, n), count in sorted(shapes.items()):
        # Random operands: a Hopper multiplies constant data faster (fewer bits toggle), which
        # would make this floor, and the MFU it allows, look better than the model's own inputs.
        a, b = random_operand((m, kk), dtype), random_operand((kk, n), dtype, 1)
        # A difference at or below 0 (timer noise on a product far faster than a call) is floored
        # at a tenth of a microsecond rather than reported as free.
        dt = max((fastest(a, b, 5 * repeats) - fastest(a, b, repeats)) / (4 * repeats), 1e-7)
        per[f"{m}x{kk}x{n}"] = {"count": count, "s": dt, "tflops": 2 * m * kk * n / dt / 1e12}
        total += count * dt
        del a, b
    flops = sum(2 * m * kk * n * c for (m, kk, n), c in shapes.items())
    return {"seconds": total, "flops": float(flops), "shapes": per, "repeats": repeats}


def attention_calls(cfg, groups: int, k: int, prefix: int, suffix: int, mode: str) -> list[dict]:
    """The decoder's attention calls in one training step, as `decoder.attention` takes them: name,
    G, C rows per group, L query tokens a row, T shared keys a group (0: none), and how many layers
    run it (the prefill skips the last layer's attention: only its keys and values are cached; the
    extend's last layer is the final tokens' alone)."""
    n = cfg.decoder.num_layers
    if mode == "grouped":
        # The last layer's extend has one query a row (its final token): 1 / suffix of an extend,
        # left out, as are the attention kernels' own shapes for it (queries and keys of one length).
        return [{"name": "prefill", "g": groups, "c": 1, "length": prefix, "shared": 0, "layers": n - 1},
                {"name": "extend", "g": groups, "c": k, "length": suffix, "shared": prefix, "layers": n - 1}]
    return [{"name": "full", "g": groups * k, "c": 1, "length": prefix + suffix, "shared": 0, "layers": n}]


def autodiff_attention(q, k, v, mask, shared):
    """The einsum attention as it was before its backward was written out (session 3): one fp32
    softmax over the concatenated [shared | own] scores, differentiated by autodiff. Kept here
    only as the "before" of the comparison `time_attention` makes in one run."""
    f32 = jnp.float32
    parts = [jnp.where(mask[:, :, None, None], jnp.einsum("gclnrd,gcsnd->gcnrls", q, k, preferred_element_type=f32),
                       -1e30)]
    if shared is not None:
        sk, sv, smask = shared
        pre = jnp.einsum("gclnrd,gsnd->gcnrls", q, sk, preferred_element_type=f32)
        parts.insert(0, jnp.where(smask[:, None, None, None, None, :], pre, -1e30))
    weights = jax.nn.softmax(jnp.concatenate(parts, -1) * q.shape[-1] ** -0.5, axis=-1).astype(v.dtype)
    t = 0 if shared is None else shared[0].shape[1]
    out = jnp.einsum("gcnrls,gcsnd->gclnrd", weights[..., t:], v)
    return out if shared is None else out + jnp.einsum("gcnrls,gsnd->gclnrd", weights[..., :t], shared[1])


GRAD_TOLERANCE = {"float32": 1e-4, "bfloat16": 5e-2}  # attention gradients vs the einsum ones, relative max


def time_attention(cfg, calls: list[dict], impls, repeats: int = 10) -> dict:
    """Forward + backward of `calls`' attention alone, per implementation in `impls` (those of
    `decoder.attention`, and "einsum-autodiff": `autodiff_attention`), at the
    compute dtype, on random q, k, v (causal rows, every shared key valid); total seconds over the
    layers. Each implementation other than "einsum" is also checked against it on the same inputs:
    the relative max error of the loss's gradients for q, k, v and the shared block must be within
    `GRAD_TOLERANCE` of the dtype (bf16: rounding of the score gradients, ~1%). One that fails to
    compile or run is recorded with its error instead (cuDNN refuses some shapes)."""
    from rmjax.models.decoder import attention as rmjax_attention

    attention = lambda q, k, v, mask, shared, impl: (  # noqa: E731
        autodiff_attention(q, k, v, mask, shared) if impl == "einsum-autodiff" else rmjax_attention(q, k, v, mask, shared, impl))
    d = cfg.decoder
    dtype = jnp.dtype(cfg.dtype)
    kv, r, hd = d.num_kv_heads, d.num_heads // d.num_kv_heads, d.hd
    out, reference = {}, {}
    for impl in impls:
        res = {"seconds": 0.0, "calls": {}}
        try:
            for call in calls:
                g, c, length, t = call["g"], call["c"], call["length"], call["shared"]
                q = random_operand((g, c, length, kv, r, hd), dtype)
                kk, v = (random_operand((g, c, length, kv, hd), dtype, i) for i in (1, 2))
                sk, sv = (random_operand((g, max(t, 1), kv, hd), dtype, i) for i in (3, 4))
                w = random_operand(q.shape, jnp.float32, 5)
                mask = jnp.tril(jnp.ones((length, length), bool))[None, None]

                def loss(q, kk, v, sk, sv, impl=impl, t=t, mask=mask, w=w):
                    shared = (sk, sv, jnp.ones(sk.shape[:2], bool)) if t else None
                    return jnp.sum(attention(q, kk, v, mask, shared, impl).astype(jnp.float32) * w)

                fn = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3, 4))).lower(q, kk, v, sk, sv).compile()
                _, grads = fn(q, kk, v, sk, sv)
                jax.block_until_ready(grads)
                t0 = time.perf_counter()
                for _ in range(repeats):
                    y = fn(q, kk, v, sk, sv)
                jax.block_until_ready(y)
                dt = (time.perf_counter() - t0) / repeats
                row = {"s": dt, "layers": call["layers"]}
                if impl == "einsum":
                    reference[call["name"]] = grads
                elif call["name"] in reference:
                    rel = max(float(jnp.max(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)))
                                    / jnp.maximum(jnp.max(jnp.abs(b.astype(jnp.float32))), 1e-30))
                              for a, b in zip(grads[:3] + (grads[3:] if t else ()),
                                              reference[call["name"]][:3] + (reference[call["name"]][3:] if t else ())))
                    row.update(grad_rel_vs_einsum=rel, grad_check_passed=rel <= GRAD_TOLERANCE[dtype.name])
                res["calls"][call["name"]] = row
                res["seconds"] += dt * call["layers"]
                del fn, y, grads
        except Exception as e:  # noqa: BLE001 -- a refused implementation is a result, not a crash
            res = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"}
        out[impl] = res
        # Logged as each finishes: a driver crash in the next (cuDNN) still leaves these in the log.
        print(f"attention alone, {impl}: {json.dumps(res)}", file=sys.stderr, flush=True)
    return out


def row_tokens(cfg, prompt) -> tuple[int, int]:
    """(prefix tokens: image + the first state's text, suffix tokens: 7 actions + suffix text) of
    one candidate's row, as `bench_suite.verifier_work` counts them."""
    return int(np.asarray(prompt.prefix_mask)[0].sum()) + cfg.vit.num_tokens, 7 + int(prompt.suffix_ids.shape[0])


def counted_flops(cfg, prompt, groups: int, k: int, mode: str, params: int, trainable: int) -> float:
    """Model FLOPs of one training step, counted from the shapes (what MFU is defined on)."""
    from experiments.bench_suite import verifier_work

    prefix, suffix = row_tokens(cfg, prompt)
    return verifier_work(cfg, prefix, suffix, groups=groups, k=k, train=True, trainable=trainable, params=params,
                         formulation="shared" if mode == "grouped" else "per-pair")["flops"]


def _timed_row(args, cfg, preset: str, mode: str, batch) -> dict:
    step, state, model = make_step(cfg, mode)
    dt, flops, loss, compile_s = time_step(step, state, batch, args.steps)
    comparisons = args.groups * args.k * (args.k - 1) // 2 if mode == "grouped" else args.groups * args.k // 2
    params = count_params(model)
    counted = counted_flops(cfg, batch[1], args.groups, args.k, mode, params, count_params(model, trainable_filter(cfg.lora)))
    return {"preset": preset, "mode": mode, "params": params, "step_s": dt,
            "comparisons_per_s": comparisons / dt, "step_tflops": counted / 1e12, "xla_tflops": flops / 1e12,
            "mfu": counted / dt / (args.peak_tflops * 1e12), "loss": loss, "compile_s": compile_s}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="tiny,small")
    p.add_argument("--groups", type=int, default=8)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    p.add_argument("--lora-rank", type=int, default=0, help="> 0: train LoRA adapters of this rank (alpha = rank/4)")
    p.add_argument("--modes", default="grouped,per-pair")
    p.add_argument("--peak-tflops", type=float, default=989.0, help="device peak for MFU (H100 SXM bf16 dense)")
    p.add_argument("--out", default="bench_train.json")
    p.add_argument("--compile-only", action="store_true",
                   help="lower and compile each step on abstract inputs and report its trace and compile seconds and "
                        "XLA's memory estimate, running and allocating nothing (the 7B step compiles on a 24 GB CPU machine)")
    args = p.parse_args(argv)
    rows = []
    for preset in args.presets.split(","):
        overrides = {"dtype": args.dtype}
        if args.lora_rank:
            from rmjax.models.lora import LoRAConfig

            overrides["lora"] = LoRAConfig(rank=args.lora_rank, alpha=args.lora_rank / 4)
        cfg = verifier_preset(preset, **overrides)
        images, prompt, tokens, nrmse = inputs(cfg, args.groups, args.k)
        for mode in args.modes.split(","):
            if args.compile_only:
                step, state, model = make_step(cfg, mode, abstract=True)
                row = {"preset": preset, "mode": mode, "params": count_params(model),
                       **compile_step(step, state, (images, prompt, tokens, nrmse))}
            else:
                row = _timed_row(args, cfg, preset, mode, (images, prompt, tokens, nrmse))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
            # After every row (a later out-of-memory keeps what ran), never half-written.
            atomic_write_text(args.out, json.dumps({"args": vars(args), "devices": [str(d) for d in jax.devices()],
                                                    "rows": rows}, indent=2))
    if args.compile_only:
        print("| preset | mode | params | trace + lower (s) | compile (s) | XLA's peak memory estimate (GB) |")
        print("| --- | --- | --- | --- | --- | --- |")
        for r in rows:
            peak = f"{r['peak_bytes'] / 1e9:.1f}" if "peak_bytes" in r else "n/a"
            print(f"| {r['preset']} | {r['mode']} | {r['params'] / 1e6:.1f}M | {r['lower_s']:.1f} | {r['compile_s']:.1f} | {peak} |")
        print(f"devices: {jax.devices()}; groups {args.groups}, K {args.k}, dtype {args.dtype}")
        return 0
    print("| preset | mode | params | step (ms) | comparisons/s | TFLOP/step | MFU |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['preset']} | {r['mode']} | {r['params'] / 1e6:.1f}M | {1e3 * r['step_s']:.1f} | "
              f"{r['comparisons_per_s']:.0f} | {r['step_tflops']:.3f} | {100 * r['mfu']:.1f}% |")
    for preset in dict.fromkeys(r["preset"] for r in rows):
        g = [r for r in rows if r["preset"] == preset]
        if len(g) == 2:
            print(f"{preset}: grouped / per-pair comparisons/s = {g[0]['comparisons_per_s'] / g[1]['comparisons_per_s']:.1f}x")
    print(f"devices: {jax.devices()}; groups {args.groups}, K {args.k}, dtype {args.dtype}")
    with open(args.out, "w") as f:
        json.dump({"args": vars(args), "devices": [str(d) for d in jax.devices()], "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
