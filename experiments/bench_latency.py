"""Test-time latency and throughput of our stack, in the layout of the paper's Appendix G table.

    python experiments/bench_latency.py [--verifier-preset tiny] [--policy-preset tiny]
        [--batches 1,2,4,8,16,32,64,128] [--repeats 10] [--dtype auto] [--parts policy,verifier,robomonkey]
        [--num-samples 5] [--num-candidates 16] [--tokenizer byte] [--llama-lengths] [--no-fp32-check]
        [--attention einsum|xla|cudnn]
        [--out experiments/results/bench_latency_<device>.json]

CPU reference (tiny verifier, tiny policy; writes experiments/results/bench_latency_cpu.json):

    .venv/bin/python experiments/bench_latency.py --verifier-preset tiny --policy-preset tiny

One H100 (the paper's setting is llava-7b; writes experiments/results/bench_latency_h100.json):

    python experiments/bench_latency.py --verifier-preset llava-7b --policy-preset small [--llama-lengths]

Prompt length decides most of the verifier's cost: each candidate runs 7 action tokens plus the
suffix text, and the built-in byte tokenizer writes that suffix in 107 tokens where LLaMA's own
tokenizer needs about 26. `--llama-lengths` times prompts cut to LLaMA-like lengths (the weights
are random, so only lengths matter); the JSON records which was timed. Every distinct batch size
is one XLA compile of the whole model, so at 7B split a sweep over calls (`--batches`, `--parts`)
if one call must stay under a time limit.

Three measurements, all for one observation (one robot, one control step):
- policy sampling: the base policy (random weights) draws `batch` actions for the observation at
  T = 1 (context prefilled once, the `batch` samples decoded together over its KV cache);
- verifier scoring: `batch` candidates of the observation scored in one call (ViT + prefix once,
  each candidate as a 7 + S token suffix over the prefix's keys and values, in the same pass);
- the full RoboMonkey step: N̂ policy samples -> gripper vote + Gaussian -> K̂ candidates ->
  tokenize -> verifier scores -> argmax, as one jitted function, timed from host arrays (image,
  state) to the chosen action back on the host, so its Hz is what a robot loop would see.
Beside the verifier rows, at K̂ and at the largest batch, with `--previous-layouts`: the same
scoring as two passes (the prefill, then the candidates over its cache: what ran before the joint
pass, `two_pass`) and as the joint pass with the last layer on every suffix token (before it ran
the final token alone, `every_token`); both measured on an H200 on 2026-12-24 (BENCHMARKS.md), and
off by default since, for the compiles they cost a GPU call. With `--xla-variant JSON` (repeatable),
the joint pass also compiled with those XLA options (`xla_variants`), held to its rewards alike. With
a fused `--attention`, the shared-block attention alone in every packing of candidate rows
(`attention_packing`); each held to the scoring it replaces, and timed after the rows themselves.
After those, the scoring's measured floor at the same two batches (`gemm`): its Linear products
(`bench_train.step_gemms(train=False)`) timed alone at their shapes, the least time the call can
take on this device, and with `--fused-floor` beside it the same products with q|k|v and gate|up
each run as one (`gemm[b].fused`: what concatenating their kernels would save; an H200 measured
nothing to gain, 2026-12-24, so it is not built and no longer timed by default); on a GPU,
a device trace of the scoring call (`profile`) attributes the rest. Every scoring call goes
through `rmjax.models.bound` (the weights one list of arrays, nothing hashed per call); at K̂ the
call form it replaced is timed beside it on the same weights (`host`).
Latency is the median of `--repeats` calls after two warm-up calls (the first compiles), each
ended with `jax.block_until_ready`; throughput = batch / latency. A row that runs out of device
memory is recorded as such (larger batches of that part are then skipped) instead of ending the run.

Weights are random: nothing here needs a checkpoint. The verifier is built op by op on the device,
without a host-side copy (one jit of the whole build compiled for over 4 minutes at 7B on an H100;
a bf16 run builds it in fp32 for the check below, then casts it: 28 + 14 GB at the peak for 7B,
then 14 GB). It is built without LoRA: at test time
adapters are merged into the base kernels (`rmjax.models.lora.merge_lora`), which gives exactly the
structure of the plain model, so that is the model whose speed matters.

Correctness, checked before timing (exit code 1 if it fails): the batched, prefix-shared scores of
K̂ candidates from the very function that is timed equal each candidate scored on its own as a full
sequence (`Verifier.score_full`, no cache, batch of one): in fp32 to within 10x the noise floor of
summation order, and in bf16 to within 4x what bf16 itself costs against fp32 (see `judge`). A bf16
run therefore builds the model in fp32 first, checks it, and casts it for timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import platform
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from experiments import bench_train
from experiments.bench_args import xla_options
from experiments.bench_oom import is_oom, oom_message
from experiments.bench_profile import device_profile
from experiments.bench_profile import lines as profile_lines
from rmjax import actions
from rmjax.actions import BRIDGE_V2_STATS, ActionStats
from rmjax.fileio import atomic_write_text
from rmjax.instructions import encode_instructions
from rmjax.models import policy as policy_lib
from rmjax.models.decoder import ATTENTION
from rmjax.models.bound import bind
from rmjax.models.verifier import (DTYPES, abstract_verifier, build_verifier, count_params, prompt_builder,
                                   verifier_preset)
from rmjax.prompt import PromptBatch
from rmjax.select import RoboMonkey

INSTRUCTION = "put the carrot on the plate"
# Issue 6's targets for llava-7b on one H100, with the paper's figures (Appendix G) beside them.
TARGET_16_MS, PAPER_16_MS = 40.0, 350.0
TARGET_128_APS, PAPER_128_APS = 1000.0, 51.0
# Token counts LLaMA's SentencePiece vocabulary gives the prompt's text after the image (with this
# instruction) and the suffix: estimates at ~4.3 characters a token for plain English, since no
# LLaMA tokenizer.json ships with rmjax. `--llama-lengths` times prompts of these lengths.
LLAMA_TEXT_TOKENS, LLAMA_SUFFIX_TOKENS = 60, 26


# ---------------------------------------------------------------------------------------------
# Timing


def measure(fn, repeats: int) -> dict:
    """Median / min / max wall time of `fn()` (which must block) after two warm-up calls."""
    t0 = time.perf_counter()
    fn()  # compiles
    first_s = time.perf_counter() - t0
    fn()  # a second warm-up: first-run allocations and autotuning stay out of the numbers
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"median_ms": float(np.median(ms)), "min_ms": float(ms.min()), "max_ms": float(ms.max()),
            "first_call_s": first_s, "repeats": repeats}


def sweep(part: str, batches, run_one, rows: list, save) -> None:
    """`run_one(batch) -> dict` for each batch; an OOM row is recorded and the larger ones skipped."""
    oom_at = None
    for b in batches:
        row = {"part": part, "batch": b}
        if oom_at is not None:
            row["error"] = f"skipped: out of memory at batch {oom_at}"
        else:
            try:
                row.update(run_one(b))
                row["actions_per_s"] = b / (row["median_ms"] / 1e3)
            except Exception as e:  # noqa: BLE001 -- only OOM is recorded; anything else is a bug
                if not is_oom(e):
                    raise
                oom_at, row["error"] = b, oom_message(e)
        rows.append(row)
        print(f"{part} batch {b}: " + json.dumps({k: v for k, v in row.items() if k not in ("part", "batch")}),
              file=sys.stderr)
        save()


# ---------------------------------------------------------------------------------------------
# Models (random weights)


def init_verifier(cfg, seed: int, device):
    """(graphdef, state) of a random verifier, built op by op on `device`.

    Not one jit of the whole build: on an H100 that program (a few thousand random-number ops for
    llava-7b) had not finished compiling after 250 s, while the op-by-op build took 9.6 s
    (2026-12-22, BENCHMARKS.md). No parameter exists on the host, or in fp32 unless the config asks."""
    with jax.default_device(device):
        return nnx.split(build_verifier(cfg, seed))


@functools.partial(jax.jit, static_argnums=1)
def cast_state(state, dtype):
    """Floating-point leaves of `state` in `dtype` (integer leaves, if any, left alone)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, state)


class Scorers:
    """One verifier's scoring layouts, each a jitted function of its arrays (`rmjax.models.bound`:
    no graphdef to hash and no `nnx.State` to flatten per call): `shared` the joint prefix +
    candidate pass (`Verifier.__call__`, what the rows time), `every` the same with the last layer
    on every suffix token, `cached` the two-pass forward (the prefill, then the rows over its
    cache), `full` each candidate as its own full sequence."""

    def __init__(self, graphdef, state, variants=()):
        self.shared = bind(graphdef, state)
        self.every = bind(graphdef, state, "score_every_token")
        self.cached = bind(graphdef, state, "score_cached")
        self.full = bind(graphdef, state, "score_full")
        # {options as JSON text: the joint pass compiled with those XLA options}
        self.variants = {v: bind(graphdef, state, compiler_options=json.loads(v)) for v in variants}


# What scoring ran before, timed beside the joint pass so each change is a measured one:
# result key -> (the `Scorers` attribute, what it is).
PREVIOUS_LAYOUTS = {
    "two_pass": ("cached", "two-pass forward (prefill, then the rows over its cache)"),
    "every_token": ("every", "joint pass with the last layer on every suffix token"),
}


@functools.partial(jax.jit, static_argnums=0)
def _score_static(graphdef, state, images, prompt, tokens):
    """`Scorers.shared` in the call form it replaced (graphdef static, the state as an `nnx.State`),
    timed beside it at K̂ for the host time per call that form costs."""
    return nnx.merge(graphdef, state)(images, prompt, tokens)


def host_time(scorers: Scorers, graphdef, state, call: tuple, repeats: int, tolerance: float) -> dict:
    """The scoring call in both forms at one batch (`call` = images, prompt, tokens), the same
    rewards from each (to `tolerance`, relative), and the host work the static form adds before
    the device can start: hashing the graphdef (jit keys its cache on static arguments) and
    flattening the `nnx.State`, against flattening the bound list of arrays. Each host figure is
    the fastest of 5 x 20 calls."""
    import timeit

    def fastest_ms(fn):
        return 1e3 * min(timeit.repeat(fn, number=20, repeat=5)) / 20

    static = measure(lambda: jax.block_until_ready(_score_static(graphdef, state, *call)), repeats)
    bound = measure(lambda: jax.block_until_ready(scorers.shared(*call)), repeats)
    a, b = (np.asarray(f, np.float64) for f in (_score_static(graphdef, state, *call), scorers.shared(*call)))
    diff = float(np.abs(a - b).max() / max(float(np.abs(a).max()), 1e-30))
    return {"batch": int(call[-1].shape[1]), "static_median_ms": static["median_ms"],
            "bound_median_ms": bound["median_ms"], "hash_graphdef_ms": fastest_ms(lambda: hash(graphdef)),
            "flatten_state_ms": fastest_ms(lambda: jax.tree.flatten(state)),
            "flatten_leaves_ms": fastest_ms(lambda: jax.tree.flatten(scorers.shared.leaves)),
            "arrays": len(scorers.shared.leaves), "rel_diff": diff, "passed": diff <= tolerance}


@dataclasses.dataclass(frozen=True)
class TracedPolicy:
    """A `Sampler` over a policy merged inside the caller's trace.

    `BasePolicySampler` holds concrete parameters; traced through an outer jit they would be baked
    into the program as constants. Here the parameters arrive as jit arguments instead."""

    model: policy_lib.Policy
    stats: ActionStats

    def sample(self, rng, observations, instructions, n, temperature=1.0):
        bins = self.model.sample_bins(rng, observations["image"], instructions, n, temperature,
                                      observations.get("state") if self.model.cfg.use_state else None)
        return actions.unnormalize(actions.bins_to_normalized(bins), self.stats).astype(jnp.float32)


def make_robomonkey_step(p_graphdef, p_treedef, v_graphdef, v_treedef, vocab: int, num_samples: int,
                         num_candidates: int):
    """jit(p_leaves, v_leaves, key, policy_image, verifier_image, state, instr, prompt) -> action [1, 7],
    each model's arrays passed as the flat list of its state (`jax.tree.flatten`; the treedefs
    given here), as `rmjax.models.bound` passes them: nothing to hash or walk per call."""

    def step(p_leaves, v_leaves, key, policy_image, verifier_image, state, instr, prompt):
        verifier = nnx.merge(v_graphdef, jax.tree.unflatten(v_treedef, v_leaves))

        def score_fn(obs, instructions, candidates):
            del instructions  # the verifier reads the prompt built from the same instruction
            return verifier(obs["verifier_image"], prompt, actions.encode(candidates, vocab, BRIDGE_V2_STATS))

        policy = nnx.merge(p_graphdef, jax.tree.unflatten(p_treedef, p_leaves))
        selector = RoboMonkey(TracedPolicy(policy, BRIDGE_V2_STATS), score_fn,
                              BRIDGE_V2_STATS, num_samples, num_candidates, temperature=1.0)
        obs = {"image": policy_image, "verifier_image": verifier_image, "state": state}
        return selector.select(key, obs, instr)

    return jax.jit(step)


def shorten_prompt(prompt: PromptBatch, text_tokens: int | None, suffix_tokens: int | None) -> PromptBatch:
    """The prompt cut to `text_tokens` after the image and `suffix_tokens` after the actions.

    The built-in byte tokenizer spends one token per character, about 4x what LLaMA's own
    tokenizer spends on this English prompt, and the suffix runs once per candidate. Random weights
    do not care which ids they read, only how many, so cutting the byte prompt to LLaMA's lengths
    times what a LLaVA tokenizer would cost, without needing its tokenizer.json."""
    ids, mask, suffix, b = (np.asarray(prompt.prefix_ids), np.asarray(prompt.prefix_mask),
                            np.asarray(prompt.suffix_ids), prompt.image_index)
    if text_tokens is not None:
        if not 0 < text_tokens <= int(mask[:, b:].sum(axis=1).min()):
            raise SystemExit(f"--prefix-text-tokens must be in 1..{int(mask[:, b:].sum(axis=1).min())}")
        # Text after the image is left-padded, so its last `text_tokens` columns are all real.
        ids = np.concatenate([ids[:, :b], ids[:, -text_tokens:]], axis=1)
        mask = np.concatenate([mask[:, :b], mask[:, -text_tokens:]], axis=1)
    if suffix_tokens is not None:
        if not 0 < suffix_tokens <= len(suffix):
            raise SystemExit(f"--suffix-tokens must be in 1..{len(suffix)}")
        suffix = suffix[:suffix_tokens]
    return PromptBatch(ids, mask, suffix, b)


# ---------------------------------------------------------------------------------------------
# Correctness


def check_scoring(scorers: Scorers, image, prompt, tokens, dtype: str) -> dict:
    """Batched prefix-shared scores of `tokens [1, K, 7]` vs each candidate as its own full sequence.

    fp32 runs at full matmul precision (GPUs otherwise use TF32 for fp32 dots, whose rounding
    would swamp the comparison). Returns the measurements; `judge` decides."""
    precision = "highest" if dtype == "float32" else None
    with jax.default_matmul_precision(precision):
        shared = np.asarray(scorers.shared(image, prompt, tokens), np.float64)[0]
        separate = np.asarray([np.asarray(scorers.full(image, prompt, tokens[:, k:k + 1]))[0, 0]
                               for k in range(tokens.shape[1])], np.float64)
        # fp32 only (bf16 is judged against fp32, and a 7B compile is not free): the same full
        # sequences as one batch, the same math in other shapes and summation orders; its distance
        # to `separate` is the noise floor of the comparison.
        full_batch = (np.asarray(scorers.full(image, prompt, tokens), np.float64)[0]
                      if dtype == "float32" else separate)
    err = float(np.abs(shared - separate).max())
    spread = float(separate.std())
    return {"dtype": dtype, "candidates": int(tokens.shape[1]), "max_abs_err": err,
            "noise_full_batch_vs_separate": float(np.abs(full_batch - separate).max()) if dtype == "float32" else None,
            "max_abs_reward": float(np.abs(separate).max()), "reward_std_over_candidates": spread,
            "err_over_std": err / spread if spread > 0 else float("inf"),
            "argmax_agrees": bool(np.argmax(shared) == np.argmax(separate)), "shared_rewards": shared.tolist()}


def check_attention(v_cfg, v_state, image, prompt, tokens, fused_rewards, fp32_rewards=None,
                    noise: float | None = None) -> dict:
    """`fused_rewards` (the prefix-shared scores of `v_cfg`'s fused attention) against the same
    weights through the einsum attention in the same dtype: in fp32 at most 10x `noise` (the
    scoring check's noise floor), in a low precision at most 4x that dtype's own distance to the
    fp32 scores `fp32_rewards`, each + 1e-4 max|reward|; with neither, 0.25 max|reward| (weak)."""
    graphdef = nnx.split(abstract_verifier(dataclasses.replace(v_cfg, attention="einsum")))[0]
    with jax.default_matmul_precision("highest" if v_cfg.dtype == "float32" else None):  # as check_scoring
        ref = np.asarray(bind(graphdef, v_state)(image, prompt, tokens), np.float64)[0]
    fused = np.asarray(fused_rewards, np.float64)
    diff, scale = float(np.abs(fused - ref).max()), float(np.abs(ref).max())
    c = {"compared": f"{v_cfg.attention} vs einsum attention, {v_cfg.dtype}, same weights", "max_abs_diff": diff,
         "argmax_agrees": bool(np.argmax(fused) == np.argmax(ref))}
    if v_cfg.dtype == "float32" and noise is not None:
        c.update(criterion=f"diff <= 10 * noise floor ({noise:.1e}) + 1e-4 * max|reward|",
                 passed=bool(diff <= 10 * noise + 1e-4 * scale))
    elif fp32_rewards is not None:
        yard = float(np.abs(ref - np.asarray(fp32_rewards, np.float64)).max())
        c.update(criterion=f"diff <= 4 * max|einsum {v_cfg.dtype} - float32| ({yard:.2e}) + 1e-4 * max|reward|",
                 passed=bool(diff <= 4 * yard + 1e-4 * scale))
    else:
        c.update(criterion="weak, no float32 reference: diff <= 0.25 * max|reward|", passed=bool(diff <= 0.25 * scale))
    return c


def judge(c: dict, rounding: float | None) -> None:
    """Sets `c["criterion"]` and `c["passed"]`.

    Random weights make a weak witness: attention is nearly uniform, so the model barely notices
    positions, and bugs of the kind a faster path could bring (suffix positions off by one, the
    last prefix key masked out) move the tiny preset's scores by only ~5% of their spread over the
    candidates, far inside any tolerance on the rewards' magnitude. They do move them ~1000x more
    than summation order does, so fp32 is held to the noise floor: at most 10x the distance
    between the full sequences run as one batch and one by one (plus 1e-4 max|reward|, should
    that distance be exactly zero, as it can be when a backend picks the same kernels for both).
    bf16 rounding dwarfs that floor, so the bf16 test is that the fast path adds no more error
    than bf16 already costs against fp32 on the same weights (`rounding`, at most 4x); without an
    fp32 run only a weak magnitude test is left."""
    err, scale = c["max_abs_err"], c["max_abs_reward"]
    floor = 1e-4 * scale
    if not np.isfinite(err):
        c["criterion"], c["passed"] = "finite", False
    elif c["dtype"] == "float32":
        noise = c["noise_full_batch_vs_separate"]
        c["criterion"] = f"err <= 10 * noise floor ({noise:.1e}) + 1e-4 * max|reward|"
        c["passed"] = bool(err <= 10 * noise + floor)
    elif rounding is not None:
        c["criterion"] = (f"err <= 4 * max|{c['dtype']} - float32| on the same weights ({rounding:.2e}) "
                          f"+ 1e-4 * max|reward|")
        c["passed"] = bool(err <= 4 * rounding + floor)
    else:
        c["criterion"] = "weak, no float32 reference: err <= 0.25 * max|reward|"
        c["passed"] = bool(err <= 0.25 * scale)


# Two layouts of the same function (a pack vs pack 1, the two-pass forward vs the joint one),
# held to each other: the relative max difference of their outputs, by dtype.
LAYOUT_TOLERANCE = {"float32": 1e-5, "bfloat16": 2e-2}


def variant_tolerance(dtype: str, rounding: float | None, scale: float) -> float:
    """The relative tolerance of the joint pass compiled under other XLA options (`--xla-variant`)
    against itself, its rewards' largest magnitude `scale`. Our own layouts are held to
    `LAYOUT_TOLERANCE`: the same products in another arrangement. An option that regroups the
    products (the dot merger off, say) moves bf16 rounding as much as bf16 itself moves the rewards
    from fp32, which on random 7B weights is several % (an H100, session 37: 7.8e-2 of rewards up to
    1.68). So where that rounding was measured on the same weights (`judge`'s yardstick), a variant
    may differ by what `judge` allows the bf16 path itself: 4x that rounding + 1e-4 of `scale`."""
    tol = LAYOUT_TOLERANCE[dtype]
    if dtype == "float32" or rounding is None or scale <= 0:
        return tol
    return max(tol, (4 * rounding + 1e-4 * scale) / scale)


def time_packing(v_cfg, prefix: int, suffix: int, candidates, impl: str, repeats: int) -> dict:
    """Forward time of one decoder layer's shared-block attention at the scoring shapes (one
    group of C candidates, `suffix` tokens each, over a `prefix`-token cache; the model's heads;
    random inputs in its compute dtype) for every pack `decoder.pack_choices` gives, with
    `decoder.pack_size`'s pick beside them: the measurement its roofline model is a guess at;
    each also with one bias for all heads (`one_bias`) instead of the product's per-head one.
    Each output is held to the einsum attention's on the same inputs within `LAYOUT_TOLERANCE`
    (`passed`). A layout the implementation refuses is recorded with its error; that fails the
    check only for the pick, the layout scoring runs."""
    from rmjax.models import decoder

    d, dtype = v_cfg.decoder, DTYPES[v_cfg.dtype]
    kv, r, hd = d.num_kv_heads, d.num_heads // d.num_kv_heads, d.hd
    pad_to = 8 if impl == "cudnn" else 1
    mask = jnp.tril(jnp.ones((suffix, suffix), bool))[None, None]
    out = {}
    for c in candidates:
        q = bench_train.random_operand((1, c, suffix, kv, r, hd), dtype)
        k, v = (bench_train.random_operand((1, c, suffix, kv, hd), dtype, i) for i in (1, 2))
        sk, sv = (bench_train.random_operand((1, prefix, kv, hd), dtype, i) for i in (3, 4))
        smask = jnp.ones((1, prefix), bool)
        ref = np.asarray(jax.jit(decoder.attention)(q, k, v, mask, (sk, sv, smask)), np.float32)
        picked = decoder.pack_size(c, suffix, prefix, kv, kv * r, hd, jnp.dtype(dtype).itemsize)

        def one(p, per_head_bias):
            """This layout's timing row, its output held to the einsum attention's."""
            fn = jax.jit(functools.partial(decoder._shared_packed, impl=impl, pad_to=pad_to, pack=p,
                                           per_head_bias=per_head_bias))
            try:
                row = measure(lambda: jax.block_until_ready(fn(q, k, v, mask, (sk, sv, smask))), repeats)
                y = np.asarray(fn(q, k, v, mask, (sk, sv, smask)), np.float32)
            except Exception as e:  # noqa: BLE001 -- a refused or out-of-memory layout is a result
                error = oom_message(e) if is_oom(e) else f"{type(e).__name__}: {str(e)[:300]}"
                return {"error": error, "passed": not (p == picked and per_head_bias)}
            rel = float(np.abs(y - ref).max() / max(float(np.abs(ref).max()), 1e-30))
            return {"ms_per_layer": row["median_ms"], "ms_all_layers": row["median_ms"] * d.num_layers,
                    "rel_diff_vs_einsum": rel, "passed": rel <= LAYOUT_TOLERANCE[v_cfg.dtype]}

        # The product's bias is per head (cuDNN's backward takes no other); one bias for all heads
        # reads H times fewer bytes, if cuDNN's forward takes it.
        packs = {p: {**one(p, True), "one_bias": one(p, False)} for p in decoder.pack_choices(c)}
        out[str(c)] = {"picked": picked, "packs": packs,
                       "shape": {"candidates": c, "suffix": suffix, "prefix": prefix, "heads": kv * r,
                                 "kv_heads": kv, "head_dim": hd, "impl": impl}}
    return out


def scoring_hlo(bound, call: tuple) -> str | None:
    """The optimized HLO of `bound`'s program at `call`'s shapes, which names the trace's kernels and
    counts their bytes (`bench_profile`); the program is compiled already, so this costs
    milliseconds. None if it cannot be had: the trace goes on without it."""
    try:
        return bound.lower(*call).compile().as_text()
    except Exception as e:  # noqa: BLE001 -- a side figure's side figure must not cost the row
        print(f"bench_latency: no optimized HLO for the trace: {type(e).__name__}: {str(e)[:200]}", file=sys.stderr)
        return None


def _scoring_rows(result: dict) -> dict:
    """{batch: row} of the verifier rows that were measured (the joint pass)."""
    return {r["batch"]: r for r in result["rows"] if r["part"] == "verifier" and "error" not in r}


def _beside_lines(what: str, times: dict, joint: dict, batch: int | None, error=lambda e: e) -> list[str]:
    """One line per batch of `times` (or for `batch` alone): a layout or variant timed beside the
    joint pass (`joint`, its rows by batch), or the error it met (as `error` words it)."""
    lines = []
    for b, t in times.items():
        if batch is not None and int(b) != batch:
            continue
        if "error" in t:
            lines.append(f"{what}, batch {b}: {error(t['error'])}")
            continue
        vs = f" against the joint pass's {joint[int(b)]['median_ms']:.2f} ms" if int(b) in joint else ""
        lines.append(f"{what}, batch {b}: {t['median_ms']:.2f} ms{vs}; "
                     f"rewards vs joint {t['rel_diff_vs_joint']:.1e} relative"
                     + (f" (tolerance {t['tolerance']:.1e})" if "tolerance" in t else "")
                     + ("" if t["passed"] else " **FAIL**"))
    return lines


def previous_layout_lines(result: dict, batch: int | None = None) -> list[str]:
    """One line per previous layout (PREVIOUS_LAYOUTS) and batch (or for `batch` alone) comparing
    it with the joint pass."""
    joint = _scoring_rows(result)
    return [line for key, (_, what) in PREVIOUS_LAYOUTS.items()
            for line in _beside_lines(what, result.get(key, {}), joint, batch)]


def variant_lines(result: dict, batch: int | None = None) -> list[str]:
    """One line per XLA-options variant of the joint pass and batch (or for `batch` alone)."""
    joint = _scoring_rows(result)
    return [line for options, times in result.get("xla_variants", {}).items()
            for line in _beside_lines(f"the joint pass compiled with {options}", times, joint, batch,
                                      lambda e: f"refused or failed: {e[:200]}")]


def floor_lines(result: dict, batch: int | None = None) -> list[str]:
    """One line per batch (or for `batch` alone): scoring against its Linear matmuls timed alone
    (the measured floor), and the device trace of the call where there is one."""
    joint = _scoring_rows(result)
    out = []
    for b, g in result.get("gemm", {}).items():
        if batch is not None and int(b) != batch:
            continue
        line = (f"batch {b}: its Linear matmuls alone take {g['seconds'] * 1e3:.2f} ms "
                f"({g['flops'] / g['seconds'] / 1e12:.3g} TFLOP/s), the least time scoring can take at these shapes here")
        if int(b) in joint:
            line += f"; scoring takes {joint[int(b)]['median_ms'] / (g['seconds'] * 1e3):.2f}x that"
        if "fused" in g:
            line += (f"; with q|k|v and gate|up each one product (concatenated kernels, not built) they would "
                     f"take {g['fused']['seconds'] * 1e3:.2f} ms")
        out.append(line)
        h = result.get("host", {})
        if h.get("batch") == int(b):
            out.append(f"batch {b}: the call with the graphdef static and the weights an nnx.State (the form before "
                       f"`rmjax.models.bound`) {h['static_median_ms']:.2f} ms, bound {h['bound_median_ms']:.2f} ms; "
                       f"host work per call: graphdef hash {h['hash_graphdef_ms']:.2f} ms + State flatten "
                       f"{h['flatten_state_ms']:.2f} ms, against {h['flatten_leaves_ms']:.2f} ms for the list of "
                       f"{h['arrays']} arrays")
        if b in result.get("profile", {}):
            out += profile_lines(result["profile"][b], f"scoring, batch {b}")
    return out


def packing_rows(packing: dict):
    """Every timed layout of `time_packing`'s result: each pack's row and its `one_bias` row."""
    for res in packing.values():
        for row in res["packs"].values():
            yield row
            yield row.get("one_bias", {})


def packing_lines(packing: dict) -> list[str]:
    def cell(row):
        what = "refused" if "error" in row else f"{row['ms_all_layers']:.2f} ms"
        return what + ("" if row.get("passed", True) else " **FAIL**")

    lines = []
    for c, res in packing.items():
        cells = [f"{p}{'*' if int(p) == res['picked'] else ''}: {cell(row)}"
                 + (f" ({cell(row['one_bias'])})" if "one_bias" in row else "") for p, row in res["packs"].items()]
        lines.append(f"shared-block attention alone, {c} candidates, all layers, by pack (* = pack_size's pick; "
                     f"in brackets with one bias for all heads): " + ", ".join(cells))
    return lines


# ---------------------------------------------------------------------------------------------
# Report


def device_slug() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return "cpu"
    kind = d.device_kind.lower()
    m = re.search(r"\b([a-z]\d{2,3})\b", kind)  # "nvidia h100 80gb hbm3" -> h100
    return m.group(1) if m else re.sub(r"[^a-z0-9]+", "_", kind).strip("_")


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        return platform.processor()


def markdown(result: dict) -> str:
    rows = result["rows"]
    by = {(r["part"], r["batch"]): r for r in rows}
    batches = sorted({r["batch"] for r in rows if r["part"] != "robomonkey"})

    def cells(part, b) -> str:
        r = by.get((part, b))
        if r is None:
            return " | "
        if "error" in r:
            return ("OOM" if r["error"].startswith("out of") else "skipped") + " | "
        return f"{r['median_ms']:.2f} | {r['actions_per_s']:,.0f}"

    v, p, m = result["verifier"], result["policy"], result["machine"]
    lines = [f"verifier `{v['preset']}` ({v['params'] / 1e6:,.1f}M params, {v['dtype']}, prefix {v['prefix_tokens']} "
             f"tokens, suffix 7 + {v['suffix_text_tokens']} per candidate, tokenizer {v['tokenizer']}"
             + (", prompt cut to LLaMA-like lengths" if any(v["prompt_cut_to"].values()) else "") + "); policy "
             f"`{p['preset']}` ({p['params'] / 1e6:,.2f}M params, fp32); {m['device']} ({m['host']}, load average "
             f"{m['load_avg_start'][0]:.1f} at start)", "",
             "| batch | policy sampling (ms) | policy actions/s | verifier scoring (ms) | verifier actions/s |",
             "| --- | --- | --- | --- | --- |"]
    for b in batches:
        lines.append(f"| {b} | {cells('policy', b)} | {cells('verifier', b)} |")
    for r in rows:
        if r["part"] == "robomonkey":
            body = (r["error"] if "error" in r else
                    f"{r['median_ms']:.2f} ms = **{1e3 / r['median_ms']:.1f} Hz** "
                    f"(min {r['min_ms']:.2f}, max {r['max_ms']:.2f} ms)")
            lines += ["", f"RoboMonkey step, one observation, N̂={r['num_samples']} -> K̂={r['num_candidates']} "
                          f"(host image in, action out): {body}"]
    v16, v128 = by.get(("verifier", 16)), by.get(("verifier", 128))
    ok = lambda r: r is not None and "error" not in r  # noqa: E731
    lines += ["", "targets (llava-7b on one H100): 16 candidates scored <= "
              f"{TARGET_16_MS:.0f} ms (paper {PAPER_16_MS:.0f} ms): "
              + (f"{v16['median_ms']:.1f} ms" if ok(v16) else "n/a")
              + f"; >= {TARGET_128_APS:,.0f} actions/s at batch 128 (paper {PAPER_128_APS:.0f}/s): "
              + (f"{v128['actions_per_s']:,.0f}/s" if ok(v128) else "n/a")
              + ("" if v["preset"] == "llava-7b" else f"  [this run: {v['preset']}, not comparable]")]
    if f"{v['dtype']}_vs_float32" in result["check"]:
        d = result["check"][f"{v['dtype']}_vs_float32"]
        lines.append(f"{v['dtype']} vs float32 scores of the same weights (information): max |diff| "
                     f"{d['max_abs_diff']:.2e}, argmax agrees {d['argmax_agrees']}")
    if "attention_vs_einsum" in result["check"]:
        a = result["check"]["attention_vs_einsum"]
        lines.append(f"attention check ({a['compared']}): max |diff| {a['max_abs_diff']:.2e}, argmax agrees "
                     f"{a['argmax_agrees']}; {a['criterion']}: " + ("PASS" if a["passed"] else "**FAIL**"))
    lines += packing_lines(result.get("attention_packing", {}))
    lines += previous_layout_lines(result)
    lines += variant_lines(result)
    lines += floor_lines(result)
    for c in result["check"]["runs"]:
        if "error" in c:
            lines.append(f"scoring check {c['dtype']}: not run ({c['error']}) **FAIL**")
            continue
        lines.append(f"scoring check {c['dtype']} ({c['candidates']} candidates, one prefix-shared call vs each "
                     f"alone as a full sequence): max |err| {c['max_abs_err']:.2e}; rewards: max |r| "
                     f"{c['max_abs_reward']:.2e}, std over candidates {c['reward_std_over_candidates']:.2e}; "
                     f"argmax agrees {c['argmax_agrees']}; {c['criterion']}: "
                     + ("PASS" if c["passed"] else "**FAIL**"))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--verifier-preset", default="tiny", help="tiny | small | 1b | llava-7b")
    p.add_argument("--policy-preset", default="tiny", help="tiny | small")
    p.add_argument("--batches", default="1,2,4,8,16,32,64,128", help="comma-separated batch sizes")
    p.add_argument("--repeats", type=int, default=10, help="timed calls per row (median reported)")
    p.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"),
                   help="verifier compute and parameter dtype; auto: bfloat16 on accelerators, float32 on CPU")
    p.add_argument("--parts", default="policy,verifier,robomonkey")
    p.add_argument("--num-samples", type=int, default=5, help="N̂ of the RoboMonkey step")
    p.add_argument("--num-candidates", type=int, default=16, help="K̂ of the RoboMonkey step (and of the check)")
    p.add_argument("--tokenizer", default=None,
                   help="verifier tokenizer: 'byte' or a tokenizer.json path (default: the preset's)")
    p.add_argument("--prefix-text-tokens", type=int, default=None,
                   help="cut the prompt text after the image to this many tokens (timing a shorter tokenization)")
    p.add_argument("--suffix-tokens", type=int, default=None,
                   help="cut the per-candidate suffix text to this many tokens (timing a shorter tokenization)")
    p.add_argument("--llama-lengths", action="store_true",
                   help=f"shorthand: --prefix-text-tokens {LLAMA_TEXT_TOKENS} --suffix-tokens {LLAMA_SUFFIX_TOKENS}, "
                        "about what LLaMA's tokenizer makes of this prompt (the byte tokenizer: 257 and 107)")
    p.add_argument("--no-fp32-check", dest="fp32_check", action="store_false",
                   help="in a bf16 run, skip the strict check on an fp32 copy of the verifier")
    p.add_argument("--attention", default="einsum", choices=ATTENTION,
                   help="the verifier decoder's attention (cudnn: fused flash attention, bf16 on NVIDIA GPUs; "
                        "a fused one is also checked against the einsum attention on the same weights)")
    p.add_argument("--xla-variant", action="append", default=[], metavar="JSON", type=xla_options,
                   help="also time the joint pass compiled with these XLA options, a JSON object "
                        "('{\"xla_gpu_dot_merger_threshold_mb\": 0}'), at K-hat and the largest batch, its rewards "
                        "held to the joint pass's; an option this XLA refuses is recorded; repeat for more")
    p.add_argument("--previous-layouts", action="store_true",
                   help="also time the layouts scoring ran before (two passes; the last layer on every suffix "
                        "token) beside the joint pass, each held to its rewards")
    p.add_argument("--fused-floor", action="store_true",
                   help="also time the matmul floor with q|k|v and gate|up each one product (concatenated kernels)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_latency_<device>.json)")
    args = p.parse_args(argv)
    batches = sorted(int(b) for b in args.batches.split(","))
    parts = set(args.parts.split(","))
    device = jax.devices()[0]
    dtype = args.dtype if args.dtype != "auto" else ("float32" if device.platform == "cpu" else "bfloat16")
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                   f"bench_latency_{device_slug()}.json")
    rng = np.random.default_rng(args.seed)

    attention = args.attention
    if attention == "cudnn" and (device.platform != "gpu" or dtype != "bfloat16"):
        print(f"bench_latency: cuDNN attention needs bf16 on an NVIDIA GPU; timing einsum attention on "
              f"{device.platform} {dtype} instead", file=sys.stderr)
        attention = "einsum"
    overrides = {"lora": None, "dtype": dtype, "param_dtype": dtype, "attention": attention}
    if args.tokenizer:
        overrides["tokenizer"] = args.tokenizer
    v_cfg = verifier_preset(args.verifier_preset, **overrides)
    p_cfg = policy_lib.preset(args.policy_preset)
    vocab = v_cfg.vocab_size

    # Correctness first, so that a broken fast path cannot produce a table that looks fine. In a
    # bf16 run the strict check runs on the model in fp32, which is then cast to bf16 for timing:
    # the same weights, and a peak of 28 + 14 GB for 7B while both exist, well inside one H100.
    cand = rng.uniform(BRIDGE_V2_STATS.q01, BRIDGE_V2_STATS.q99, (1, args.num_candidates, 7)).astype(np.float32)
    cand[..., 6] = 1.0
    check_tokens = jax.device_put(actions.encode(cand, vocab, BRIDGE_V2_STATS).astype(np.int32))
    prompt = prompt_builder(v_cfg.tokenizer, vocab)([INSTRUCTION])
    if args.llama_lengths:
        args.prefix_text_tokens = args.prefix_text_tokens or LLAMA_TEXT_TOKENS
        args.suffix_tokens = args.suffix_tokens or LLAMA_SUFFIX_TOKENS
    prompt = shorten_prompt(prompt, args.prefix_text_tokens, args.suffix_tokens)
    prompt_dev = jax.device_put(prompt)
    v_image = rng.integers(0, 256, (1, v_cfg.vit.image_size, v_cfg.vit.image_size, 3), dtype=np.uint8)
    v_image_dev = jax.device_put(v_image)
    checks, v_state = [], None
    t0 = time.perf_counter()
    v_abstract = abstract_verifier(v_cfg)  # shapes only: the graphdef, the parameter count, the floor's products
    v_graphdef, _ = nnx.split(v_abstract)
    if dtype != "float32" and args.fp32_check:
        try:
            g32, s32 = init_verifier(dataclasses.replace(v_cfg, dtype="float32", param_dtype="float32",
                                                         attention="einsum"),  # cuDNN's is bf16 only
                                     args.seed, device)
            checks.append(check_scoring(Scorers(g32, s32), v_image_dev, prompt_dev, check_tokens, "float32"))
            v_state = cast_state(s32, DTYPES[dtype])
        except Exception as e:  # noqa: BLE001
            if not is_oom(e):
                raise
            checks.append({"dtype": "float32", "error": oom_message(e)})
        finally:
            g32 = s32 = None  # frees the fp32 weights
    if v_state is None:
        v_graphdef, v_state = init_verifier(v_cfg, args.seed, device)
    jax.block_until_ready(v_state)
    v_build_s = time.perf_counter() - t0
    sampler = policy_lib.BasePolicySampler.from_model(policy_lib.build(p_cfg, args.seed), BRIDGE_V2_STATS)

    # One observation, in each model's native image size (the verifier would resize any camera frame).
    p_image = rng.integers(0, 256, (1, p_cfg.image_size, p_cfg.image_size, 3), dtype=np.uint8)
    state = np.zeros((1, 7), np.float32)
    # Per-episode constants (prompt, instruction) live on the device, as a control loop would cache
    # them; in the RoboMonkey step the images and state come from the host every call.
    instr = jax.device_put(encode_instructions([INSTRUCTION], p_cfg.max_instruction_len))
    p_image_dev = jax.device_put(p_image)

    machine = {"backend": device.platform, "device": f"{device.platform}: {device.device_kind}",
               "host": f"{platform.machine()}, {os.cpu_count()} cores, {cpu_model()}",
               "load_avg_start": os.getloadavg(),
               "jax": jax.__version__}
    result = {"args": vars(args), "machine": machine,
              "verifier": {"preset": args.verifier_preset, "params": count_params(v_abstract),
                           "dtype": dtype, "attention": attention, "tokenizer": v_cfg.tokenizer,
                           "image_size": v_cfg.vit.image_size,
                           "prefix_tokens": int(prompt.prefix_mask.sum()) + v_cfg.vit.num_patches
                           + int(v_cfg.vit.select_feature == "cls_patch"),
                           "suffix_text_tokens": int(prompt.suffix_ids.shape[0]),
                           "prompt_cut_to": {"text_after_image": args.prefix_text_tokens,
                                             "suffix": args.suffix_tokens},
                           "build_s": v_build_s},  # fp32 build + check + cast, in a bf16 run
              "policy": {"preset": args.policy_preset,
                         "params": policy_lib.count_params(nnx.merge(sampler.graphdef, sampler.state)),
                         "image_size": p_cfg.image_size, "temperature": 1.0},
              "rows": []}
    rows = result["rows"]
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)

    def save():  # after every row, so an interrupted or crashed run keeps what it measured
        atomic_write_text(out, json.dumps(result, indent=2))

    scorers = Scorers(v_graphdef, v_state, args.xla_variant)
    checks.append(check_scoring(scorers, v_image_dev, prompt_dev, check_tokens, dtype))
    result["check"] = {"compared": f"Verifier.__call__ on [1, {args.num_candidates}, 7] (one call, the joint "
                                   f"prefix + candidate pass; the function timed below) vs Verifier.score_full on each [1, 1, 7] alone "
                                   f"(the whole sequence, no cache)", "runs": checks}
    rounding = None
    if len(checks) == 2 and "shared_rewards" in checks[0]:
        # How far rounding to the bench dtype moves the scores of the same weights: the bf16 yardstick.
        r32, rlow = np.asarray(checks[0]["shared_rewards"]), np.asarray(checks[1]["shared_rewards"])
        rounding = float(np.abs(rlow - r32).max())
        result["check"][f"{dtype}_vs_float32"] = {"max_abs_diff": rounding,
                                                  "argmax_agrees": bool(np.argmax(rlow) == np.argmax(r32))}
    for c in checks:
        if "error" not in c:
            judge(c, rounding)
        print("check: " + json.dumps({k: v for k, v in c.items() if k != "shared_rewards"}), file=sys.stderr)
    result["check"]["passed"] = all(c.get("passed", False) for c in checks)
    if attention != "einsum" and "shared_rewards" in checks[-1]:
        # The check above compares the fused path with itself (shared vs full sequences), and the
        # fp32 yardstick against it would pass a wrong fused attention. So: the same weights
        # through the einsum attention in the same dtype, held to what that dtype already costs.
        c = check_attention(v_cfg, v_state, v_image_dev, prompt_dev, check_tokens, checks[-1]["shared_rewards"],
                            fp32_rewards=checks[0].get("shared_rewards") if len(checks) == 2 else None,
                            noise=checks[-1].get("noise_full_batch_vs_separate"))
        result["check"]["attention_vs_einsum"] = c
        result["check"]["passed"] = result["check"]["passed"] and c["passed"]
        print("check: " + json.dumps(c), file=sys.stderr)
    result["check"]["scoring_passed"] = result["check"]["passed"]
    save()

    key = jax.random.key(args.seed)
    if "policy" in parts:
        obs = {"image": p_image_dev, "state": jax.device_put(state)}
        sweep("policy", batches, lambda b: measure(
            lambda: jax.block_until_ready(sampler.sample(key, obs, instr, b, 1.0)), args.repeats), rows, save)

    # K̂ and the largest batch: where the two-pass forward, the matmul floor and the packings are timed.
    side_batches = sorted({args.num_candidates, max(batches)})

    def candidate_tokens(b):  # `[1, b, 7]` random action tokens on the device
        return jax.device_put(rng.integers(vocab - 256, vocab, (1, b, 7)).astype(np.int32))

    if "verifier" in parts:
        def verifier_row(b):
            tokens = candidate_tokens(b)
            return measure(lambda: jax.block_until_ready(scorers.shared(v_image_dev, prompt_dev, tokens)), args.repeats)

        sweep("verifier", batches, verifier_row, rows, save)
        result["host"] = host_time(scorers, v_graphdef, v_state, (v_image_dev, prompt_dev,
                                                                  candidate_tokens(args.num_candidates)), args.repeats,
                                   LAYOUT_TOLERANCE[dtype])
        result["check"]["host_passed"] = result["host"]["passed"]
        result["check"]["passed"] = result["check"]["passed"] and result["host"]["passed"]
        print("verifier host time: " + json.dumps(result["host"]), file=sys.stderr)
        save()

        def beside(before, times: dict, name: str, xla_variant: bool = False) -> bool:
            """`before` timed at the side batches into `times`, its rewards held to the joint pass's
            (a layout within `LAYOUT_TOLERANCE`; an `xla_variant` within
            `variant_tolerance`): whether all agree. Only running out of memory is recorded, or for
            an `xla_variant` any error (an option this XLA does not take); anything else is a bug."""
            for b in side_batches:
                tokens = candidate_tokens(b)
                call = (v_image_dev, prompt_dev, tokens)
                try:
                    r = measure(lambda: jax.block_until_ready(before(*call)), args.repeats)
                except Exception as e:  # noqa: BLE001
                    if not (xla_variant or is_oom(e)):
                        raise
                    times[str(b)] = {"error": oom_message(e) if is_oom(e) else f"{type(e).__name__}: {str(e)[:300]}"}
                    continue
                joint, other = (np.asarray(f(*call), np.float64) for f in (scorers.shared, before))
                scale = float(np.abs(joint).max())
                rel = float(np.abs(other - joint).max() / max(scale, 1e-30))
                tol = variant_tolerance(dtype, rounding, scale) if xla_variant else LAYOUT_TOLERANCE[dtype]
                times[str(b)] = {"median_ms": r["median_ms"], "rel_diff_vs_joint": rel, "tolerance": tol,
                                 "passed": rel <= tol}
                print(f"verifier {name} batch {b}: " + json.dumps(times[str(b)]), file=sys.stderr)
            return all(t.get("passed", True) for t in times.values())

        # The layouts scoring ran before (PREVIOUS_LAYOUTS), and the joint pass under other XLA
        # options (--xla-variant), each timed beside the joint pass.
        # (check key, function, its times, its name in the log, whether it is an XLA variant)
        others = [(key, getattr(scorers, attr), result.setdefault(key, {}), key, False)
                  for key, (attr, _) in (PREVIOUS_LAYOUTS.items() if args.previous_layouts else ())]
        others += [("xla_variants", fn, result.setdefault("xla_variants", {}).setdefault(v, {}), v, True)
                   for v, fn in scorers.variants.items()]
        for key, before, times, name, xla_variant in others:
            agrees = beside(before, times, name, xla_variant)
            result["check"][f"{key}_passed"] = result["check"].get(f"{key}_passed", True) and agrees
            result["check"]["passed"] = result["check"]["passed"] and agrees
            save()

        # The measured floor (the rate this card reaches on scoring's own matmul shapes), and where
        # the rest of the call's time goes. Three chained repeats: a 7B call's products are large.
        v = result["verifier"]
        floors, traces = result["gemm"], result["profile"] = {}, {}
        for b in side_batches:
            def floor(fused):  # fused: the candidate speed-up of concatenated q|k|v and gate|up kernels
                shapes = bench_train.step_gemms(v_cfg, v_abstract, 1, b, v["prefix_tokens"],
                                                7 + v["suffix_text_tokens"], "grouped", train=False, fused=fused)
                return bench_train.time_gemms(shapes, DTYPES[dtype], repeats=3)

            floors[str(b)] = {**floor(False), **({"fused": floor(True)} if args.fused_floor else {})}
            if device.platform == "gpu":
                tokens = candidate_tokens(b)
                traces[str(b)] = device_profile(lambda: scorers.shared(v_image_dev, prompt_dev, tokens),
                                                hlo_text=scoring_hlo(scorers.shared, (v_image_dev, prompt_dev, tokens)),
                                                hlo_path=f"{os.path.splitext(out)[0]}_b{b}.hlo.txt.gz")
            print(f"verifier batch {b}: Linear matmuls alone {floors[str(b)]['seconds'] * 1e3:.2f} ms", file=sys.stderr)
            save()

    if "robomonkey" in parts:
        p_leaves, p_treedef = jax.tree.flatten(sampler.state)
        step = make_robomonkey_step(sampler.graphdef, p_treedef, v_graphdef, scorers.shared.treedef, vocab,
                                    args.num_samples, args.num_candidates)

        def robomonkey_row(_):
            # np.asarray waits for the action and copies it to the host: the robot's view of a step.
            r = measure(lambda: np.asarray(step(p_leaves, scorers.shared.leaves, key, p_image, v_image, state, instr,
                                                prompt_dev)), args.repeats)
            return {**r, "num_samples": args.num_samples, "num_candidates": args.num_candidates,
                    "hz": 1e3 / r["median_ms"]}

        sweep("robomonkey", [1], robomonkey_row, rows, save)

    if attention != "einsum" and "verifier" in parts:
        # The packing the fused path's scoring uses, picked by a model; timed here against every
        # other, so the next change to `pack_size` is a measured one.
        v = result["verifier"]
        result["attention_packing"] = time_packing(v_cfg, v["prefix_tokens"], 7 + v["suffix_text_tokens"],
                                                   side_batches, attention, args.repeats)
        result["check"]["packing_passed"] = all(row.get("passed", True) for row in packing_rows(result["attention_packing"]))
        result["check"]["passed"] = result["check"]["passed"] and result["check"]["packing_passed"]

    machine["load_avg_end"] = os.getloadavg()
    save()
    print(markdown(result))
    print(f"wrote {out}", file=sys.stderr)
    if not result["check"]["passed"]:  # an fp32 check skipped for memory counts as not passed
        failed = [what for key, what in [
            ("packing_passed", "a packed attention layout disagrees with the einsum attention, or the picked one "
                               "was refused (see 'attention_packing')"),
            *((f"{key}_passed", f"the {what} disagrees with the joint pass (see '{key}')")
              for key, (_, what) in PREVIOUS_LAYOUTS.items()),
            ("xla_variants_passed", "the joint pass under an --xla-variant disagrees with it (see 'xla_variants')"),
            ("scoring_passed", "prefix-shared scores disagree with full-sequence scoring or the einsum attention "
                               "(see 'check')")] if result["check"].get(key) is False]
        for what in failed:
            print(f"bench_latency: {what}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
