"""Every benchmark of the earlier issues in one command, on whatever accelerator `jax.devices()` finds,
each beside the floor its FLOPs and bytes allow and a peer timed in the same run.

    python experiments/bench_suite.py [--quick] [--only score,train,train_lora,sim,scaling,prefs,latency] [--out DIR]
        [--timeout SECONDS] [--budget SECONDS] [--byte-prompt] [--no-fp32-check] [--peak h100|h200] [--rebuild]
        [--attention einsum|xla|cudnn] [--remat auto|on|off] [--groups G] [--no-attribution] [--previous-layouts]
        [--xla-variant JSON ...] [--trace-variants] [--train-pack P ...]

Smoke run on a CPU (tiny presets, small sizes; a few minutes):

    .venv/bin/python experiments/bench_suite.py --quick --out /tmp/bench_quick

One GPU (paper-scale shapes). The whole suite takes longer than one 10-minute call, so split it
with --only; each call merges its paths into DIR/bench.json (bring DIR back between calls):

    python experiments/bench_suite.py --out experiments/results/suite_h100 --only score --budget 560
    python experiments/bench_suite.py --out experiments/results/suite_h100 --only train --budget 560
    python experiments/bench_suite.py --out experiments/results/suite_h100 --only train_lora --budget 560
    python experiments/bench_suite.py --out experiments/results/suite_h100 --only sim,prefs,scaling,latency --budget 560

Re-make the table from stored results (e.g. after changing a floor), running nothing; the jobs of
the --only paths that a call cut off at its hard time limit left only in DIR/raw are taken in too:

    python experiments/bench_suite.py --out DIR --rebuild [--peak h100] [--only PATHS]

Writes DIR/bench.json (every path's measured figures, floors, ratios, targets, peers, errors and the
raw output of each benchmark under `raw`) and DIR/bench.md (the table). DIR/raw/*.json are the
benchmarks' own outputs; DIR/logs/*.log their stderr. A rerun with --only replaces those paths
and keeps the others already in DIR/bench.json.

Paths, and which existing benchmark each runs (nothing is re-implemented here):
- score:   verifier scoring, llava-7b, 16 candidates (latency) and 128 (throughput):
           `bench_latency.py --parts verifier`; peer `bench_peers.py forward` (HF transformers +
           PyTorch, K full sequences);
- train, train_lora: verifier training step, 1b (full fine-tuning) and llava-7b + LoRA r=512,
           grouped vs per-pair at K = 8, G = 8: `bench_train.inputs/make_step/time_step`; peer
           `bench_peers.py train` (per-pair, AdamW, backward); two paths so each fits one call;
- sim:     MJX physics steps/s and 64x64 frames/s at 4,096 and 16,384 envs: `bench_sim.bench_mjx`;
           peer CPU MuJoCo on the same scene (`bench_peers.py sim` = `bench_sim.bench_cpu_mujoco`);
- scaling: the scaling-law sweep at paper scale (1,000 tuples x 10,000 samples x the random,
           policy and Gaussian samplers), wall time of `scaling_law.run_sweep` on in-memory
           synthetic tuples with a random-weight `small` policy (no RLDS, so no TensorFlow);
- latency: the rest of issue 6's Appendix-G table, llava-7b + a `small` policy: policy sampling at
           batch 1-128 and the whole RoboMonkey step (N̂ = 5 -> K̂ = 16, host in, action out), Hz:
           `bench_latency.py --parts policy,robomonkey` (no target; the paper's figures beside);
- prefs:   preference generation on the device (`bench_prefs.device_throughput`: sample N = 64,
           k-means to K = 8) with a random-weight `small` policy, comparisons/s -> hours for 20M.

Every benchmark runs in its own subprocess (JAX and PyTorch each reserve the GPU's memory, and an
out-of-memory or a crash then ends only that process); each path is also wrapped in try/except
here, so a failure is recorded in bench.json with its error and the suite goes on. A worker
writes the rows it has finished as it goes (marked partial), and bench.json is saved after every
benchmark, so one killed at its time limit still leaves its finished rows in the table; with
--pack TGZ the folder is also packed after every benchmark and every 30 s (device calls).

Floors. floor = max(FLOPs / peak FLOP/s, bytes / peak bandwidth): the least time the work can
take on this device; ratio = measured time / floor (>= 1; 1 would be the roofline). Peaks: H100
SXM 989 TFLOP/s bf16 dense, 3.35 TB/s HBM; H200 989 TFLOP/s, 4.8 TB/s; for fp32 work, 495 TFLOP/s
TF32 dense where it is matmuls (policy sampling; XLA's default precision on GPU) and 67 TFLOP/s
fp32 for MJX physics and the ray-caster. On a CPU there is no peak table: floors read n/a.
- verifier (score, train): FLOPs counted from the model's shapes (`verifier_work`): every matmul
  of the ViT, projector and decoder (+ LoRA), attention as 2*H*hd multiply-adds per (query, key)
  pair with causal masks counted as half; training = forward + backward (3x forward for full
  fine-tuning; under LoRA the frozen ViT/projector run forward only and frozen decoder weights
  need only input gradients). Bytes: the weights read once (twice in training, plus gradient and
  Adam traffic of the trainable ones), the prefix KV cache written and read, the residual stream
  written and read once per layer.
- sim, prefs, scaling: FLOPs from XLA's cost analysis of the compiled function (one physics step
  for sim: the substep loop's body would otherwise count once; loops inside are still counted
  once, so these floors are low); bytes = the function's argument + result sizes, the least it can
  move. MFU in the train rows = counted model FLOPs / step time / bf16 peak.
Prompt lengths: LLaMA-like by default (`bench_latency.py --llama-lengths`: what a converted LLaVA
checkpoint's tokenizer gives); `--byte-prompt` times the built-in byte tokenizer's (about 4x longer).
"""

from __future__ import annotations

import argparse
import calendar
import contextlib
import dataclasses
import functools
import io
import json
import math
import os
import platform
import subprocess
import sys
import tarfile
import time
import traceback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from experiments.bench_args import xla_options  # noqa: E402 -- needs ROOT on the path
from experiments.bench_oom import is_oom, oom_message  # noqa: E402
from rmjax.fileio import atomic_write_bytes, atomic_write_text  # noqa: E402
HERE = os.path.join(ROOT, "experiments")
PATHS = ("score", "train", "train_lora", "sim", "scaling", "prefs", "latency")
RESERVE_S = 45.0  # seconds of --budget kept for each job still to come (a peer, the next path)
# Jobs that cannot finish in RESERVE_S at paper scale, so are not started with less than this left:
# what each took on the first H100 run (2026-12-22: train 242 s, train_lora 250 s without the
# attribution, its peer 56 s, sim 104 s, prefs 66 s; 2026-12-24: llava-7b scoring 226 s with 5
# repeats, 125 s of it the fp32 build, check and cast, before its matmul floor was added), with a
# margin; the latency job (it builds llava-7b too) and the scoring peer are estimates still.
MIN_JOB_S = {"score": 270.0, "latency": 240.0, "peer_forward": 120.0, "train": 260.0, "train_lora": 270.0,
             "peer_train_llava-7b_r512": 80.0, "sim": 120.0, "prefs": 80.0}

# Vendor figures (dense, no sparsity). fp32 = non-tensor-core FMA throughput.
PEAKS = {
    "h100": {"bf16": 989e12, "tf32": 494.7e12, "fp32": 66.9e12, "hbm": 3.35e12, "name": "H100 SXM"},
    "h200": {"bf16": 989e12, "tf32": 494.7e12, "fp32": 66.9e12, "hbm": 4.8e12, "name": "H200"},
}
# Targets of the earlier issues (BENCHMARKS.md), with the paper's figure where there is one.
TARGETS = {
    "score16": "<= 40 ms (paper 350 ms); >= 3x the peer", "score128": ">= 1,000 actions/s (paper 51/s); >= 3x the peer",
    "train_mfu": "MFU >= 45%; >= 2x the peer per comparison", "train_ratio": "grouped >= 10x per-pair",
    "physics": ">= 1M physics steps/s at 4,096+ envs", "frames": ">= 100k frames/s",
    "scaling": "<= 60 s at 1,000 tuples x 10,000 samples x 3 samplers",
    "prefs": "20M comparisons <= 1 h (>= 5,556/s)",
}


# ---------------------------------------------------------------------------------------------
# Sizes per mode


def sizes(quick: bool, groups: int | None = None) -> dict:
    """Everything that differs between the paper-scale run and the CPU smoke run; `groups`
    replaces the train paths' G (groups of K candidates per step)."""
    sz = _sizes(quick)
    if groups:
        sz["groups"] = groups
    return sz


def _sizes(quick: bool) -> dict:
    if quick:
        return {"verifier": "tiny", "policy": "tiny", "score_batches": "16,128", "repeats": 3,
                "train": {"preset": "tiny", "lora_rank": 0}, "train_lora": {"preset": "tiny", "lora_rank": 8},
                "groups": 2, "k": 8, "steps": 2, "sim_batches": [16], "sim_seconds": 1.0, "cpu_envs": 4,
                "tuples": 20, "samples": 256, "chunk": 128, "sweep_batch": 10, "bootstrap": 100,
                "prefs_n": 16, "prefs_k": 8, "prefs_batch": 16, "prefs_iters": 3, "latency_batches": "1,16"}
    return {"verifier": "llava-7b", "policy": "small", "score_batches": "16,128", "repeats": 10,
            "train": {"preset": "1b", "lora_rank": 0}, "train_lora": {"preset": "llava-7b", "lora_rank": 512},
            "groups": 8, "k": 8, "steps": 3, "sim_batches": [4096, 16384], "sim_seconds": 3.0, "cpu_envs": 16,
            "tuples": 1000, "samples": 10000, "chunk": 1000, "sweep_batch": 50, "bootstrap": 1000,
            "prefs_n": 64, "prefs_k": 8, "prefs_batch": 1024, "prefs_iters": 10,
            "latency_batches": "1,2,4,8,16,32,64,128"}


# ---------------------------------------------------------------------------------------------
# Counting the verifier's work from its shapes


def _decoder_macs(d) -> tuple[int, int]:
    """Multiply-adds per token of one decoder layer's matmuls, and of its k/v projections alone."""
    kv = 2 * d.width * d.num_kv_heads * d.hd
    return d.width * d.num_heads * d.hd + kv + d.num_heads * d.hd * d.width + 3 * d.width * d.mlp_dim, kv


def _lora_macs(d, lora) -> int:
    """Extra multiply-adds per token per layer of unmerged adapters: r (in + out) per target."""
    if lora is None:
        return 0
    q, kv = d.num_heads * d.hd, d.num_kv_heads * d.hd
    shapes = {"q": (d.width, q), "k": (d.width, kv), "v": (d.width, kv), "o": (q, d.width),
              "gate": (d.width, d.mlp_dim), "up": (d.width, d.mlp_dim), "down": (d.mlp_dim, d.width)}
    return sum(lora.rank * (i + o) for t, (i, o) in shapes.items() if t in lora.targets)


def _vit_macs(v, d_model: int) -> int:
    """One image: patch embedding, the blocks that are run (CLS + patches), the projector."""
    n, w = v.num_patches + 1, v.width
    block = n * (4 * w * w + 2 * w * v.mlp_dim) + 2 * n * n * w
    patch_embed = v.num_patches * 3 * v.patch_size ** 2 * w
    return patch_embed + v.num_used_layers * block + v.num_tokens * (w + d_model) * d_model


def verifier_work(cfg, prefix: int, suffix: int, *, groups: int, k: int, formulation: str, train: bool,
                  trainable: int = 0, params: int = 0) -> dict:
    """FLOPs and least bytes of one call: `formulation` "shared" (prefix once per group, K suffix
    rows over its cache) or "per-pair" (G*K/2 pairs, each two full sequences, the image encoded
    once per pair, as bench_train does). `prefix` = image + text tokens, `suffix` = 7 + suffix text."""
    d, n_l = cfg.decoder, cfg.decoder.num_layers
    lin, kv = _decoder_macs(d)
    att = 2 * d.num_heads * d.hd  # per (query, key) pair: q.k and p.v
    causal = lambda n: n * (n + 1) / 2  # noqa: E731
    t, s = prefix, suffix
    if formulation == "shared":
        # prefill skips the last layer's output (only its keys/values are needed); the candidates'
        # last layer runs k, v on every suffix token and the rest on the final one (the reward's)
        dec_lin = groups * ((n_l - 1) * t * lin + t * kv) + groups * k * ((n_l - 1) * s * lin + s * kv + lin - kv)
        attn = groups * (n_l - 1) * att * causal(t) + groups * k * ((n_l - 1) * att * (s * t + causal(s)) + att * (t + s))
        tokens, images, cached = groups * t + groups * k * s, groups, groups * t
    else:
        rows = groups * k
        dec_lin = rows * n_l * (t + s) * lin
        attn = rows * n_l * att * causal(t + s)
        tokens, images, cached = rows * (t + s), groups * k // 2, 0
    vit = images * _vit_macs(cfg.vit, d.width)
    lora = tokens * n_l * _lora_macs(d, cfg.lora)
    c_item = 2 if cfg.dtype == "bfloat16" else 4
    p_item = 2 if cfg.param_dtype == "bfloat16" else 4
    kv_bytes = 2 * cached * n_l * kv // d.width * c_item  # the cache, written then read
    resid = 2 * tokens * d.width * n_l * c_item
    if not train:
        flops = 2 * (vit + dec_lin + attn + lora)
        nbytes = params * c_item + kv_bytes + resid
    else:
        if cfg.lora is None:  # every weight gets input and weight gradients
            flops = 3 * 2 * (vit + dec_lin + attn)
        else:  # frozen tower and projector: forward only; frozen decoder weights: input gradients only
            flops = 2 * (vit + 2 * dec_lin + 3 * attn + 3 * lora)
        # weights read forward and backward; per trainable weight: gradient written + read, Adam
        # moments read + written, the new value written; activations saved and read back.
        nbytes = 2 * params * p_item + 7 * trainable * p_item + kv_bytes + 2 * resid
    return {"flops": float(flops), "bytes": float(nbytes), "tokens": int(tokens)}


def elementwise_bytes(cfg, prefix: int, suffix: int, *, groups: int, k: int, trainable: int) -> dict:
    """The least HBM bytes the grouped training step's work outside its matmuls and attention must
    move, when those are library kernels (cuBLAS, cuDNN) that read their operands from and write
    their results to memory: each remaining op reads its inputs once and writes its outputs once,
    with every fusion that could be made made (a residual add inside its norm, SwiGLU in one pass,
    Adam in one pass). Per token and layer, E the compute dtype's bytes:
    - each residual add + norm: forward reads the two summands, writes the sum and the normed value
      (4 E D); backward reads the saved sum, the normed value's cotangent and the residual's, writes
      the residual's (4 E D);
    - RoPE on q and k: read and write forward, the same backward (4 E (H + KV) hd);
    - SwiGLU: forward reads gate and up, writes their product (3 E F); backward reads those three
      and writes the gate's and up's cotangents (5 E F); the ViT's GELU: 2 E F forward, 3 E F back;
    - Adam, per trainable parameter: the weight and both moments read and written (6 P), the
      gradient read (E), and the compute-dtype copy the matmuls read written (E, when P != E).
    Left out, so this is a lower bound: the last decoder layer's work on the rows' final tokens,
    the embedding, projector and loss, the norms' scale gradients, the softmax inside a fused
    attention. A frozen ViT (under LoRA) runs its forward only; adapters add nothing here (their
    sum into the frozen product can be a GEMM's own accumulate). Returns bytes by part and total."""
    e = 2 if cfg.dtype == "bfloat16" else 4
    p_item = 2 if cfg.param_dtype == "bfloat16" else 4
    d, v = cfg.decoder, cfg.vit
    tokens = groups * (prefix + k * suffix)  # the joint pass: each group's prefix, then its K rows
    per_norm = 8 * e  # a value's bytes through one residual add + norm, forward and backward
    norm, rope_kv = per_norm * d.width, 4 * e * d.num_kv_heads * d.hd
    layer = 2 * norm + 4 * e * (d.num_heads + d.num_kv_heads) * d.hd + 8 * e * d.mlp_dim
    # The last layer runs its first norm and k, v on every token; its queries, MLP and second norm
    # only on the rows' final tokens (left out).
    decoder = tokens * ((d.num_layers - 1) * layer + norm + rope_kv)
    vit_tokens = groups * (v.num_patches + 1)
    trained = cfg.lora is None
    vit_layer = (2 * per_norm * v.width + 5 * e * v.mlp_dim) if trained else (2 * 4 * e * v.width + 2 * e * v.mlp_dim)
    vit = vit_tokens * v.num_used_layers * vit_layer
    optimizer = trainable * (6 * p_item + e + (e if p_item != e else 0))
    return {"decoder": int(decoder), "vit": int(vit), "optimizer": int(optimizer),
            "total": int(decoder + vit + optimizer)}


def floor_s(flops: float, nbytes: float, peak: dict | None, unit: str) -> float | None:
    if peak is None:
        return None
    return max(flops / peak[unit], nbytes / peak["hbm"])


def device_peak(device: dict) -> dict | None:
    kind = device.get("device_kind", "").lower()
    if device.get("platform") == "cpu":
        return None
    return next((v for k, v in PEAKS.items() if k in kind), None)


# ---------------------------------------------------------------------------------------------
# Workers: each runs in its own process (`--worker NAME`), writes DIR/raw/NAME.json


def compiled_cost(jitted, *args) -> dict:
    """XLA's counted FLOPs and bytes of `jitted(*args)`, and its argument / result sizes."""
    compiled = jitted.lower(*args).compile()
    ca = compiled.cost_analysis()
    ca = (ca[0] if isinstance(ca, (list, tuple)) else ca) or {}
    out = {"flops": float(ca.get("flops", 0.0)), "bytes_accessed": float(ca.get("bytes accessed", 0.0))}
    try:
        ma = compiled.memory_analysis()
        out.update(arg_bytes=int(ma.argument_size_in_bytes), out_bytes=int(ma.output_size_in_bytes))
    except Exception:  # noqa: BLE001 -- not every backend reports it; fall back below
        import jax

        out.update(arg_bytes=int(sum(x.nbytes for x in jax.tree.leaves(args) if hasattr(x, "nbytes"))), out_bytes=0)
    return out


def accelerated() -> bool:
    """Whether the train workers take the accelerator's settings (bf16 compute, a bf16 frozen base
    under LoRA, bf16 matmuls timed alone, cuDNN attention tried)."""
    import jax

    return jax.devices()[0].platform != "cpu"


def train_config(preset: str, rank: int, gpu: bool, attention: str):
    """The verifier config of a train path's rows: `preset`, LoRA of `rank` (0: full fine-tuning),
    bf16 compute on a GPU (fp32 on a CPU, where cuDNN attention falls back to einsum). Under LoRA the
    frozen base is bf16 too (14 GB for 7B, not 28), as the paper trains; full fine-tuning keeps
    fp32 master weights."""
    from rmjax.models.lora import LoRAConfig
    from rmjax.models.verifier import verifier_preset

    return verifier_preset(preset, dtype="bfloat16" if gpu else "float32",
                           param_dtype="bfloat16" if (gpu and rank) else "float32",
                           lora=LoRAConfig(rank=rank, alpha=rank / 4) if rank else None,
                           attention="einsum" if (attention == "cudnn" and not gpu) else attention)


def worker_train(args, sz, emit) -> dict:
    """bench_train's grouped and per-pair steps for the path's preset (`sz["train"]` or `sz["train_lora"]`),
    with this suite's dtypes, remat and prompt lengths; `emit`s the rows so far after each."""
    import jax
    import jax.numpy as jnp

    from experiments import bench_train
    from experiments.bench_latency import LLAMA_SUFFIX_TOKENS, LLAMA_TEXT_TOKENS, shorten_prompt
    from rmjax.models.lora import trainable_filter
    from rmjax.models.verifier import abstract_verifier, count_params

    gpu = accelerated()
    rows = []
    for spec in [sz[args.worker]]:
        preset, rank = spec["preset"], spec["lora_rank"]
        big = preset in ("1b", "llava-7b")
        cfg = train_config(preset, rank, gpu, args.attention)
        images, prompt, tokens, nrmse = bench_train.inputs(cfg, sz["groups"], sz["k"])
        if not args.byte_prompt:
            prompt = shorten_prompt(prompt, LLAMA_TEXT_TOKENS, LLAMA_SUFFIX_TOKENS)
        abstract = abstract_verifier(cfg)
        prefix, suffix = bench_train.row_tokens(cfg, prompt)
        base = {"preset": preset, "lora_rank": rank, "groups": sz["groups"], "k": sz["k"],  # + each row's config
                "params": count_params(abstract), "trainable": count_params(abstract, trainable_filter(cfg.lora)),
                "prefix_tokens": prefix, "suffix_tokens": suffix}
        # The decoder's attention alone at the grouped step's shapes, forward + backward, for every
        # implementation this device has, each checked against the einsum one. Cheap, so
        # --no-attribution keeps it. cuDNN goes first only when the rows use it (a refusal then shows
        # in seconds, before a model is compiled); otherwise it is a side figure, timed after the
        # rows, so that a driver crash in it cannot cost them.
        calls = bench_train.attention_calls(cfg, sz["groups"], sz["k"], prefix, suffix, "grouped")
        side = ("cudnn",) if gpu and cfg.dtype == "bfloat16" and cfg.attention != "cudnn" else ()
        impls = ("einsum", "einsum-autodiff") + (("cudnn",) if gpu and cfg.attention == "cudnn" else ())
        attention_alone = bench_train.time_attention(cfg, calls, impls)
        print(f"train {preset} r={rank} attention alone: {json.dumps(attention_alone)}", file=sys.stderr)
        refused = attention_alone.get(cfg.attention, {}).get("error")
        batch = (images, prompt, tokens, nrmse)
        for mode in ("grouped", "per-pair"):
            # Remat "auto": the grouped step first without it (recomputing the forward only costs
            # time; the einsum attention keeps no [L, S] tensor for the backward, so 7B grouped at
            # G = 8 should fit an 80 GB card) and with it only if that runs out of memory; per-pair
            # on the big presets always with it (G*K full sequences: the 1b try without needed 94 GiB).
            tries = {"on": [True], "off": [False]}.get(args.remat, [False, True] if mode == "grouped" else [big])
            no_remat_error = None
            for i, remat in enumerate(tries):
                cfg = dataclasses.replace(cfg, remat=remat)
                row = {**base, "config": cfg.to_dict(), "mode": mode}
                if mode == "grouped":
                    row["attention_alone"] = attention_alone
                if no_remat_error:
                    row["no_remat_error"] = no_remat_error
                if refused:  # the model would fail the same way, after minutes of compiling
                    row["error"] = f"{cfg.attention} attention refused at the grouped shapes: {refused}"
                    rows.append(row)
                    emit({"rows": rows})
                    break
                try:
                    attribute = mode == "grouped" and not args.no_attribution
                    # The trace costs 3 steps, so --no-attribution keeps it; the optimized program it
                    # reads its kernels' names from comes back beside raw/NAME.json.
                    hlo = os.path.join(args.out, "raw", f"{args.worker}_{mode}.hlo.txt.gz")
                    # The row so far goes out before each side variant is built, so a job killed
                    # at its time limit in one of them keeps the row's own figures.
                    so_far = lambda done, row=row: emit({"rows": rows + [{**row, **done}]})  # noqa: E731
                    row.update(_train_row(cfg, mode, batch, sz, attribute=attribute, profile=mode == "grouped" and gpu,
                                          gemm_dtype=jnp.bfloat16 if gpu else jnp.float32, prefix=prefix, suffix=suffix,
                                          hlo_path=hlo, previous=args.previous_layouts,
                                          variants=[json.loads(v) for v in args.xla_variant], packs=args.train_pack,
                                          fit_optimizer=args.fit_optimizer, trace_variants=args.trace_variants,
                                          on_update=so_far))
                except Exception as e:  # noqa: BLE001 -- one OOM row must not end the others
                    if not is_oom(e):
                        raise
                    row["error"] = oom_message(e)
                finally:
                    jax.clear_caches()
                print(f"train {preset} r={rank} {mode} remat={remat}: "
                      f"{json.dumps({k: v for k, v in row.items() if k != 'config'})}", file=sys.stderr)
                if "error" in row and i < len(tries) - 1:
                    no_remat_error = row["error"]  # retried with remat; kept on that row
                    continue
                rows.append(row)
                emit({"rows": rows})
                break
        if side:  # the grouped row holds `attention_alone`: it gains the side figure
            attention_alone.update({i: r for i, r in bench_train.time_attention(cfg, calls, ("einsum",) + side).items()
                                    if i in side})
            print(f"train {preset} r={rank} attention alone, after the rows: "
                  f"{json.dumps({i: attention_alone[i] for i in side})}", file=sys.stderr)
            emit({"rows": rows})
    return {"rows": rows}


def _train_row(cfg, mode: str, batch, sz, *, attribute: bool, profile: bool, gemm_dtype, prefix: int,
               suffix: int, hlo_path: str | None = None, previous: bool = False,
               variants: list[dict] = (), packs: list[int] = (), fit_optimizer: bool = False,
               trace_variants: bool = False, on_update=None) -> dict:
    """One train row's measurements: the step's time (grouped: also `bench_train.steady_state`'s
    split of it; and, with `attribute`, its parts and its
    Linear matmuls timed alone; with `profile`, a device trace of 3 more steps, then one of
    `LONG_TRACE_CALLS` (`profile_long`: the two give a long run's kernels), the step's optimized
    HLO kept gzipped at `hlo_path`; with `previous`, the grouped einsum step as compiled before
    session 31, for each of `variants` (XLA options) the grouped step compiled with them (with
    `profile` and `trace_variants`, traced as the step is), and for a
    fused attention, for each of `packs`, the grouped step with that many rows a query sequence
    (`bench_train.training_pack`), each timed after it); for a fused attention, the loss against
    einsum's on the same weights. `on_update(out)` is called with what is measured so far once the
    step is timed and after each of those side variants."""
    from experiments import bench_train

    out = {}
    g, k = sz["groups"], sz["k"]
    step, state, model, parts = bench_train.make_step(cfg, mode, parts=True)
    if attribute:
        # Where the step's time goes: loss alone, loss + gradients (the rest is the update), and
        # the step's Linear matmuls timed alone at their shapes.
        out.update(bench_train.time_parts(parts, state, batch, sz["steps"]))
        out["gemm"] = bench_train.time_gemms(bench_train.step_gemms(cfg, model, g, k, prefix, suffix, mode), gemm_dtype)
        if mode == "grouped":  # the prefill-then-extend products the model ran before its joint pass
            out["gemm_separate"] = bench_train.time_gemms(
                bench_train.step_gemms(cfg, model, g, k, prefix, suffix, mode, separate=True), gemm_dtype)
    if mode == "grouped" and cfg.attention != "einsum":
        # Same weights (same seed), the einsum attention: the loss must agree to bf16 rounding.
        ref = bench_train.make_step(dataclasses.replace(cfg, attention="einsum"), mode, parts=True)
        want, got = float(ref[3]["forward"](ref[1], *batch)), float(parts["forward"](state, *batch))
        out["attention_check"] = {"einsum_loss": want, "loss": got, "rel": abs(got - want) / abs(want)}
        del ref
    del parts, model
    traces: dict = {}
    # The grouped step's time split into a long run's step and a cost paid once a timed run, then
    # the training loops: 16 * steps more of it (2 * steps, LONG_RUN * steps, then 2 * steps for
    # each of 3 loops), about 3.4 s for `1b` and 24 s for llava-7b on an H100 (the per-pair 7B
    # step's would be 170 s).
    losses, timing = [], ({} if mode == "grouped" else None)
    dt, flops, loss, compile_s = bench_train.time_step(step, state, batch, sz["steps"],
                                                       after=_tracer(traces, hlo_path) if profile else None,
                                                       losses=losses, timing=timing)
    if timing:
        out["timing"] = timing
    out.update(traces)
    comps = g * k * (k - 1) // 2 if mode == "grouped" else g * k // 2
    out.update(step_s=dt, comparisons=comps, comparisons_per_s=comps / dt, xla_flops=flops, loss=loss,
               losses=losses, compile_s=compile_s)
    del step, state
    update = on_update or (lambda done: None)
    update(out)
    if mode == "grouped":
        # Other programs of the same step, each from the same initial weights, timed after it: its
        # losses at those weights and after one update must agree to bf16 rounding.
        if previous and cfg.attention == "einsum":
            out["previous"] = {"what": "the einsum attention's backward without its barrier (before session 31)",
                               **_step_variant(cfg, mode, batch, sz, losses,
                                               context=bench_train.einsum_backward_without_barrier)}
            update(out)
        for o in variants:
            out.setdefault("variants", []).append({"options": o, **_step_variant(cfg, mode, batch, sz, losses,
                                                                                 options=o,
                                                                                 trace=profile and trace_variants)})
            update(out)
        if fit_optimizer:
            # The row's Adam has no clipping, as the peer's AdamW; `rmjax.train.fit` clips to 0.3
            # first (a global norm over every gradient). Its first update is Adam's sign step either
            # way, so the losses still check to rounding. Constant lr, as the row's.
            from rmjax.train import OptimConfig, TrainConfig, make_optimizer

            tx = make_optimizer(TrainConfig(optim=OptimConfig(warmup_frac=0.0)))
            out["fit_optimizer"] = _step_variant(cfg, mode, batch, sz, losses, tx=tx)
            update(out)
        if cfg.attention != "einsum":  # only the fused attention packs rows
            from rmjax.models.decoder import TRAIN_PACK

            for n in packs:  # a pack above K runs as K (`decoder._shared_block_fwd`): the row says what ran
                out.setdefault("packs", []).append(
                    {"pack": min(n, k), "asked": n, "default": TRAIN_PACK,
                     **_step_variant(cfg, mode, batch, sz, losses,
                                     context=functools.partial(bench_train.training_pack, n))})
                update(out)
    return out


LONG_TRACE_CALLS = 9  # a grouped step's second trace; its slope against the 3-call one is a long run's step


def _tracer(into: dict, hlo_path: str | None = None):
    """`time_step`'s `after` for a traced step: a device trace of 3 calls into `into["profile"]`
    (its top kernels named from the compiled program, kept at `hlo_path` if given), then one of
    `LONG_TRACE_CALLS` into `into["profile_long"]`: the slope between the two is a long run's step,
    kernel by kernel (`bench_profile.steady`), on which the row's note builds its floors too."""
    from experiments.bench_profile import device_profile

    def after(one, compiled):
        text = compiled.as_text()
        into["profile"] = device_profile(one, hlo_text=text, hlo_path=hlo_path)
        long = device_profile(one, calls=LONG_TRACE_CALLS, hlo_text=text, traffic=False)
        into["profile_long"] = {k: v for k, v in long.items() if k not in ("top", "host")}

    return after


LOSS_TOLERANCE = 1e-2  # a step variant's losses against the row's, relative: bf16 rounding moves ~1e-3


def _step_variant(cfg, mode: str, batch, sz, losses: list[float], *, options: dict | None = None,
                  context=contextlib.nullcontext, tx=None, trace: bool = False) -> dict:
    """The step built and traced inside `context`, compiled with XLA `options` (with optimizer `tx`
    where given), timed as the row's
    step is, from the same initial weights, against the row's `losses` (`time_step`'s): {"step_s",
    "timing" (`steady_state`'s split: a long run's step), "losses", "first_rel" (the loss at the
    initial weights), "update_rel" (after one update), "loss_rel" (after the last step), "passed"},
    with `trace` also the row's two device traces ("profile", "profile_long"), or {"error"} if it
    cannot compile or run: a variant is a side figure and must not cost the row. Only the first two
    decide: Adam's first updates are about lr * sign(g) per weight, so gradients that differ by
    rounding where they are near zero move those weights a whole step apart, and on one batch at
    the step's rate the losses then drift apart by more than rounding however right both programs
    are."""
    import jax

    from experiments import bench_train

    got, timing, traces = [], {}, {}
    try:
        with context():
            step, state, _ = bench_train.make_step(cfg, mode, compiler_options=options, tx=tx)
            dt, _, _, _ = bench_train.time_step(step, state, batch, sz["steps"], losses=got, timing=timing,
                                                after=_tracer(traces) if trace else None)
    except Exception as e:  # noqa: BLE001
        return {"error": oom_message(e) if is_oom(e) else f"{type(e).__name__}: {str(e)[:300]}"}
    finally:
        jax.clear_caches()  # its compiled program and buffers go before the next one is built
    rel = [abs(a - b) / abs(b) for a, b in zip(got, losses)]
    return {"step_s": dt, "timing": timing, **traces, "losses": got, "loss": got[-1], "first_rel": rel[0],
            "update_rel": rel[1], "loss_rel": rel[-1],
            "passed": rel[0] <= LOSS_TOLERANCE and rel[1] <= LOSS_TOLERANCE}


def steady_state_line(t: dict) -> str:
    """`bench_train.steady_state`'s split, as a train row's note gives it."""
    return (f"a run of {t['longer_steps']} steps in {_seconds(t['longer_s'])} against {t['steps']} in "
            f"{_seconds(t['first_s'])}: a step alone {_seconds(t['step_s'])} and {_seconds(t['fixed_s'])} "
            f"once a run; the host enqueues a step in {_seconds(t['enqueue_s'])}, the first in "
            f"{_seconds(t['first_call_s'])}" + (
                f"; as a training loop, reading each loss before the next step {_seconds(l['read_each_s'])} a "
                f"step, with one step in flight {_seconds(l['one_in_flight_s'])}, reading once at the end "
                f"{_seconds(l['back_to_back_s'])}" if (l := t.get("loops")) else ""))


def variant_verdict(v: dict) -> str:
    """The check of a `_step_variant` result, as the table notes it (those before session 32 kept
    only the loss after the last step, which was their check)."""
    if "first_rel" not in v:
        return f"loss rel. diff {v['loss_rel']:.1e} " + (
            "(within 1e-2)" if v["loss_rel"] <= LOSS_TOLERANCE else "**FAILED** (over 1e-2)")
    return (f"loss rel. diff at the initial weights {v['first_rel']:.1e}, after one update {v['update_rel']:.1e} "
            + ("(both within 1e-2)" if v["passed"] else "**FAILED** (over 1e-2)")
            + f", after {len(v['losses']) - 1} update{'s' if len(v['losses']) > 2 else ''} {v['loss_rel']:.1e}")


def worker_sim(args, sz, emit) -> dict:
    import jax

    from experiments.bench_sim import bench_mjx
    from sim_mjx import render as render_lib
    from sim_mjx import scene
    from sim_mjx.env import make_env, physics_jit
    from sim_mjx.mjx_import import mjx

    env = make_env(args.task)
    spec = render_lib.make_spec(env.mj_model, scene.CAMERA_NAME, 64, 64)
    cam = lambda x: x[:, spec.camera]  # noqa: E731
    draw = jax.jit(lambda gp, gm, cp, cm: render_lib.render(spec, gp, gm, cp, cm))
    runs = []
    for b in sz["sim_batches"]:  # each alone, so an out-of-memory at the largest keeps the others
        try:
            rows = bench_mjx(args.task, [b], sz["sim_seconds"], 64)
            # Floors: one physics step (mjx.step over the batch) and one render, costed by XLA.
            # Another Env than bench_mjx's, so reset compiles again (the persistent cache has it).
            data = env.jit.reset(jax.random.key(0), b).data
            physics = compiled_cost(physics_jit(jax.vmap(lambda d: mjx.step(env.model, d))), data)
            frames = compiled_cost(draw, data.geom_xpos, data.geom_xmat, cam(data.cam_xpos), cam(data.cam_xmat))
            runs.append({"mjx": rows, "batch": b, "substeps": rows[0]["substeps"], "physics_step_cost": physics,
                         "render_cost": frames})
        except Exception as e:  # noqa: BLE001
            if not is_oom(e):
                raise
            runs.append({"batch": b, "error": oom_message(e)})
        finally:
            jax.clear_caches()
        emit({"runs": runs})
    return {"runs": runs}


def _random_policy(preset: str, stats):
    from rmjax.models import policy as policy_lib

    return policy_lib.BasePolicySampler.from_model(policy_lib.build(policy_lib.preset(preset), 0), stats)


def worker_prefs(args, sz, emit) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from data_pipeline.preferences import make_clusterer
    from experiments.bench_prefs import device_throughput
    from rmjax.actions import BRIDGE_V2_STATS
    from rmjax.instructions import encode_instructions
    from rmjax.samplers import GaussianSampler

    base = _random_policy(sz["policy"], BRIDGE_V2_STATS)
    n, k, batch = sz["prefs_n"], sz["prefs_k"], sz["prefs_batch"]
    size = base.image_size[0]
    out = {"policy": sz["policy"], "n": n, "k": k, "batch": batch, "rows": []}
    for name, sampler in (("policy", base), ("gaussian", GaussianSampler(base, num_base=4))):
        row = {"sampler": name}
        try:
            row.update(device_throughput(sampler, n, k, batch, size, sz["prefs_iters"]))
            # The same step as device_throughput's, compiled once more for its cost (that function
            # does not hand its jitted step out).
            cluster = make_clusterer(BRIDGE_V2_STATS, k)
            rng = np.random.default_rng(0)
            obs = {"state": jnp.zeros((batch, 7), jnp.float32),
                   "image": jnp.asarray(rng.integers(0, 255, (batch, size, size, 3)), jnp.uint8)}
            instr = jnp.asarray(encode_instructions(["put carrot on plate"] * batch))
            a_star = jnp.zeros((batch, 7), jnp.float32)

            def step(key, obs, instr, a_star):
                s_key, c_key = jax.random.split(key)
                return cluster(c_key, sampler.sample(s_key, obs, instr, n, 1.0).astype(jnp.float32), a_star)

            row["cost"] = compiled_cost(jax.jit(step), jax.random.key(0), obs, instr, a_star)
        except Exception as e:  # noqa: BLE001
            if not is_oom(e):
                raise
            row["error"] = oom_message(e)
        out["rows"].append(row)
        emit(out)
        print(f"prefs {name}: {row}", file=sys.stderr)
    return out


@dataclasses.dataclass(frozen=True)
class _Tuple:
    """What `scaling_law.run_sweep` reads of a StepTuple."""

    image: bytes
    state: object
    action: object
    instruction: str


def worker_scaling(args, sz, emit) -> dict:  # one measurement: nothing to emit early
    import jax
    import jax.numpy as jnp
    import numpy as np
    from PIL import Image

    from experiments.scaling_law import SAMPLERS, SweepConfig, error_fn, run_sweep
    from rmjax.actions import BRIDGE_V2_STATS
    from rmjax.instructions import DEFAULT_MAX_LEN, encode_instructions
    from rmjax.samplers import GaussianSampler, RandomSampler

    stats = BRIDGE_V2_STATS
    base = _random_policy(sz["policy"], stats)
    size = base.image_size
    rng = np.random.default_rng(0)

    def png(i):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 255, (*size, 3), dtype=np.uint8)).save(buf, format="PNG")
        return buf.getvalue()

    # Synthetic tuples in memory: the sweep's cost does not depend on the pixel values, and
    # reading RLDS would need TensorFlow, which the GPU machine does not have.
    tuples = [_Tuple(png(i), rng.normal(size=7).astype(np.float32),
                     rng.uniform(stats.q01, stats.q99).astype(np.float32), "put the carrot on the plate")
              for i in range(sz["tuples"])]
    samplers = {"random": RandomSampler(stats), "policy": base, "gaussian": GaussianSampler(base, num_base=4)}
    cfg = SweepConfig(data_dir="(synthetic, in memory)", policies=(f"random-weights-{sz['policy']}",),
                      samplers=SAMPLERS, tuples=sz["tuples"], max_samples=sz["samples"], chunk=sz["chunk"],
                      batch=sz["sweep_batch"], bootstrap=sz["bootstrap"])
    t0 = time.perf_counter()
    results = run_sweep(cfg, tuples, stats, lambda name, policy: samplers[name],
                        lambda s: getattr(getattr(s, "base", s), "image_size", None), progress=False)
    wall = time.perf_counter() - t0
    # Floor: XLA's cost of each sampler's draw call, times the calls the sweep makes.
    b, chunk = cfg.batch, min(cfg.chunk, cfg.max_samples)
    calls = math.ceil(cfg.tuples / b) * math.ceil(cfg.max_samples / chunk)
    obs = {"state": jnp.zeros((b, 7), jnp.float32), "image": jnp.zeros((b, *size, 3), jnp.uint8)}
    instr = jnp.asarray(encode_instructions(["put the carrot on the plate"] * b, DEFAULT_MAX_LEN))
    a_star = jnp.zeros((b, 7), jnp.float32)
    costs = {}
    for name, sampler in samplers.items():
        o = obs if name != "random" else {"state": obs["state"]}
        key = jax.random.key(0)
        c = compiled_cost(error_fn(sampler, stats, chunk, cfg.temperature), key, key, o, instr, a_star)
        costs[name] = {**c, "calls": calls}
    return {"tuples": cfg.tuples, "max_samples": cfg.max_samples, "samplers": list(SAMPLERS), "wall_s": wall,
            "policy": sz["policy"], "costs": costs,
            "curves": {k: {"b": v["fit"]["b"], "reduction_at_max": v["reduction_at_max"]} for k, v in results.items()}}


WORKERS = {"train": worker_train, "train_lora": worker_train, "sim": worker_sim, "prefs": worker_prefs,
           "scaling": worker_scaling}


def run_worker(args) -> int:
    from rmjax import compile_cache

    compile_cache.enable()
    sz = sizes(args.quick, args.groups)
    path = os.path.join(args.out, "raw", f"{args.worker}.json")
    device = probe_device_inline()

    def write(result: dict) -> None:
        atomic_write_text(path, json.dumps({**result, "device": device}, indent=2))

    # What is done so far, marked partial, so a worker killed at its time limit still leaves its
    # finished rows (the suite reads them back and builds the table from them).
    result = WORKERS[args.worker](args, sz, lambda res: write({**res, "partial": True}))
    write(result)
    return 0


# ---------------------------------------------------------------------------------------------
# The orchestrating process: never touches the accelerator itself


def probe_device_inline() -> dict:
    import jax

    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind, "count": len(jax.devices()), "jax": jax.__version__}


def probe_device() -> dict:
    """What jax.devices() finds, asked in a subprocess, so that this process holds no GPU memory."""
    code = "import json; from experiments.bench_suite import probe_device_inline as p; print(json.dumps(p()))"
    # A bounded wait: a hung driver would otherwise hold the call past its limit with nothing packed.
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=180)
    if proc.returncode:
        raise RuntimeError("cannot query jax.devices(): " + proc.stderr[-500:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def jobs(path: str, args, sz: dict, raw: str) -> list[tuple[str, list[str]]]:
    """(name, command) of the subprocesses of one path; each writes raw/NAME.json."""
    py = sys.executable
    lengths = [] if args.byte_prompt else ["--llama-lengths"]
    # What each hot path also times beside itself; the score and train jobs take both flags.
    beside = (["--previous-layouts"] if args.previous_layouts else []) \
        + [x for v in args.xla_variant for x in ("--xla-variant", v)]
    me = [py, os.path.abspath(__file__), "--out", args.out, "--task", args.task] + (["--quick"] if args.quick else []) \
        + (["--byte-prompt"] if args.byte_prompt else []) + (["--no-attribution"] if args.no_attribution else []) \
        + (["--groups", str(args.groups)] if args.groups else []) + ["--attention", args.attention, "--remat", args.remat] \
        + beside + [x for n in args.train_pack for x in ("--train-pack", str(n))] \
        + (["--fit-optimizer"] if args.fit_optimizer else []) + (["--trace-variants"] if args.trace_variants else [])
    if path == "score":
        return [("score", [py, os.path.join(HERE, "bench_latency.py"), "--verifier-preset", sz["verifier"],
                           "--policy-preset", sz["policy"], "--parts", "verifier", "--batches", sz["score_batches"],
                           "--repeats", str(sz["repeats"]), "--out", os.path.join(raw, "score.json"), *lengths,
                           "--attention", args.attention]
                 + ([] if args.fp32_check else ["--no-fp32-check"]) + beside),
                ("peer_forward", [py, os.path.join(HERE, "bench_peers.py"), "forward", "--preset", sz["verifier"],
                                  "--candidates", sz["score_batches"], "--repeats", str(max(2, sz["repeats"] // 2)),
                                  "--out", os.path.join(raw, "peer_forward.json"), *lengths])]
    if path == "latency":  # issue 6's Appendix-G table: policy sampling by batch, the whole RoboMonkey step
        return [("latency", [py, os.path.join(HERE, "bench_latency.py"), "--verifier-preset", sz["verifier"],
                             "--policy-preset", sz["policy"], "--parts", "policy,robomonkey",
                             "--batches", sz["latency_batches"], "--repeats", str(sz["repeats"]),
                             "--out", os.path.join(raw, "latency.json"), *lengths, "--attention", args.attention,
                             "--no-fp32-check"])]  # the score path holds the verifier to fp32
    if path in ("train", "train_lora"):
        out = [(path, me + ["--worker", path])]
        for spec in [sz[path]]:
            name = f"peer_train_{spec['preset']}_r{spec['lora_rank']}"
            out.append((name, [py, os.path.join(HERE, "bench_peers.py"), "train", "--preset", spec["preset"],
                               "--groups", str(sz["groups"]), "--k", str(sz["k"]), "--steps", str(sz["steps"]),
                               "--lora-rank", str(spec["lora_rank"]), "--out", os.path.join(raw, f"{name}.json"),
                               *lengths] + (["--grad-ckpt"] if spec["preset"] in ("1b", "llava-7b") else [])))
        return out
    if path == "sim":
        return [("sim", me + ["--worker", "sim"]),
                ("peer_sim", [py, os.path.join(HERE, "bench_peers.py"), "sim", "--task", args.task, "--envs",
                              str(sz["cpu_envs"]), "--seconds", str(sz["sim_seconds"]),
                              "--out", os.path.join(raw, "peer_sim.json")])]
    return [(path, me + ["--worker", path])]


def recover_cut_off(bench: dict, args, only: list[str], raw: str) -> None:
    """Jobs of the `only` paths that bench.json lacks but raw/NAME.json holds: a call killed at
    its hard time limit mid-job (the suite saves bench.json after each job; a worker writes its
    raw file after each row). Taken in, marked as recovered, so `--rebuild` tables what they measured."""
    sz = bench.get("sizes") or sizes(args.quick, args.groups)
    for path in only:
        had = path in bench["paths"]
        entry = bench["paths"].setdefault(path, {"jobs": {}})
        # Only files written since this path's own call began (a later call's --only other paths
        # leaves it alone): an older call's leftovers are not this table's.
        date = entry.get("date", bench.get("date"))
        since = calendar.timegm(time.strptime(date, "%Y-%m-%d %H:%M UTC")) - 60 if date else 0
        for name, cmd in jobs(path, args, sz, raw):
            file = os.path.join(raw, f"{name}.json")
            if "result" in entry["jobs"].get(name, {}) or not os.path.exists(file) or os.path.getmtime(file) < since:
                continue
            try:
                with open(file) as f:
                    result = json.load(f)
            except (OSError, ValueError) as e:
                print(f"[suite] {file} cannot be read, left out: {e}", file=sys.stderr)
                continue
            entry["jobs"][name] = {"command": " ".join(cmd), "result": result,
                                   "error": "recovered from raw/ after the call was cut off (partial)"}
            print(f"[suite] {path}: {name} recovered from {file}", file=sys.stderr)
        if not entry["jobs"] and not had:
            del bench["paths"][path]


def run_job(name: str, cmd: list[str], out: str, timeout: float | None, tick=None, every: float = 30.0) -> dict:
    """Run one benchmark; returns {"rc", "seconds", "error"?, "result"?} (the result read back from raw/NAME.json).

    `tick()`, if given, is called every `every` seconds while it runs (the suite packs OUT then, so a
    call cut off mid-benchmark still brings back the log so far)."""
    log = os.path.join(out, "logs", f"{name}.log")
    t0 = time.perf_counter()
    status = {"command": " ".join(cmd)}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        try:
            while True:
                left = None if timeout is None else timeout - (time.perf_counter() - t0)
                try:
                    status["rc"] = proc.wait(timeout=every if left is None else max(0.0, min(every, left)))
                    break
                except subprocess.TimeoutExpired:
                    if left is not None and left <= every:
                        status["rc"] = None
                        status["error"] = f"timed out after {timeout:.0f} s"
                        break
                    if tick is not None:
                        try:
                            tick()
                        except Exception as e:  # noqa: BLE001 -- a failed pack must not orphan the job
                            print(f"[suite] packing {out} while {name} runs failed: {e}", file=sys.stderr)
        finally:  # whatever happens here, no benchmark is left holding the accelerator for the next
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    status["seconds"] = round(time.perf_counter() - t0, 1)
    path = os.path.join(out, "raw", f"{name}.json")
    if os.path.exists(path) and os.path.getmtime(path) >= time.time() - status["seconds"] - 1:
        with open(path) as f:
            status["result"] = json.load(f)
    if status.get("rc") not in (0, None) or "result" not in status:
        with open(log) as f:
            tail = f.read()[-1500:]
        last = tail.strip().splitlines()[-1][:400] if tail.strip() else "(no output)"
        status.setdefault("error", f"exit code {status.get('rc')}{'' if 'result' in status else ', no result'}: {last}")
        status["log_tail"] = tail
    print(f"[suite] {name}: rc {status.get('rc')} in {status['seconds']} s"
          + (f" -- {status['error']}" if "error" in status else ""), file=sys.stderr)
    return status


# ---------------------------------------------------------------------------------------------
# Rows of the table


def _si(x: float, unit: str) -> str:
    """1.2e12 -> '1.20 T' + unit, down to plain units."""
    for scale, prefix in ((1e15, "P"), (1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.2f} {prefix}{unit}"
    return f"{x:.0f} {unit}"


def _rate(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:,.1f}"


def _seconds(s: float) -> str:
    # By size, not sign: a difference of two timings (`steady_state`'s fixed cost) can come out below 0.
    return f"{s:,.1f} s" if abs(s) >= 1 else f"{1e3 * s:,.2f} ms" if abs(s) >= 1e-3 else f"{1e6 * s:,.1f} us"


def _ratio(measured_s, floor) -> float | None:
    return None if floor is None or not floor else measured_s / floor


def _row(path, metric, measured, measured_s, floor, unit_fmt, target, peer=None, peer_s=None, note=""):
    """One table row; times in seconds for the ratios, display strings made by `unit_fmt(seconds)`."""
    return {"path": path, "metric": metric, "measured": measured, "measured_s": measured_s, "floor_s": floor,
            "floor": unit_fmt(floor) if floor else "n/a", "ratio": _ratio(measured_s, floor), "target": target,
            "peer": peer, "peer_s": peer_s,
            "rmjax_over_peer": (peer_s / measured_s) if (peer_s and measured_s) else None, "note": note}


def rows_score(jobs_out, peak) -> list[dict]:
    from experiments.bench_latency import floor_lines, packing_lines, previous_layout_lines, variant_lines
    from rmjax.models.verifier import verifier_preset

    res = jobs_out["score"].get("result")
    if not res:
        raise RuntimeError(jobs_out["score"].get("error", "no result"))
    v = res["verifier"]
    cfg = verifier_preset(v["preset"], lora=None, dtype=v["dtype"], param_dtype=v["dtype"])
    prefix, suffix = v["prefix_tokens"], 7 + v["suffix_text_tokens"]
    peer_job = jobs_out["peer_forward"]
    peer = {r["candidates"]: r for r in (peer_job.get("result") or {}).get("rows", [])}
    by = {r["batch"]: r for r in res["rows"] if r["part"] == "verifier"}
    out = []
    for b, metric, target in ((16, "verifier scoring, 16 candidates: latency", TARGETS["score16"]),
                              (128, "verifier scoring, batch 128: actions/s", TARGETS["score128"])):
        r, pr = by.get(b), peer.get(b)
        w = verifier_work(cfg, prefix, suffix, groups=1, k=b, formulation="shared", train=False, params=v["params"])
        fl = floor_s(w["flops"], w["bytes"], peak, "bf16" if cfg.dtype == "bfloat16" else "tf32")
        ms = r["median_ms"] / 1e3 if r and "error" not in r else None
        ps = pr["median_ms"] / 1e3 if pr and "error" not in pr else None
        fmt = _seconds if b == 16 else (lambda s, b=b: f"{b / s:,.0f}/s")  # noqa: E731
        attn = "" if v.get("attention", "einsum") == "einsum" else f", {v['attention']} attention"
        note = (f"{_si(w['flops'], 'FLOP')}, {_si(w['bytes'], 'B')} counted; check "
                f"{'passed' if res.get('check', {}).get('passed') else 'FAILED'}")
        if jobs_out["score"].get("note"):  # how a job came to be run apart from the suite, where one was
            note += f"; {jobs_out['score']['note']}"
        if str(b) in res.get("attention_packing", {}):
            note += "; " + packing_lines({str(b): res["attention_packing"][str(b)]})[0]
        note += "".join("; " + line for line in previous_layout_lines(res, b) + variant_lines(res, b) + floor_lines(res, b))
        out.append(_row("score", f"{metric} ({v['preset']}, {v['dtype']}{attn}, prefix {prefix} + suffix {suffix} tokens)",
                        (fmt(ms) if ms else (r or {}).get("error", "missing")), ms, fl, fmt, target,
                        peer=(fmt(ps) if ps else (pr or {}).get("error") or ("missing" if "result" in peer_job else "not run")),
                        peer_s=ps, note=note))
    return out


def rows_train(jobs_out, peak) -> list[dict]:
    from rmjax.models.verifier import VerifierConfig

    path = "train" if "train" in jobs_out else "train_lora"
    job = jobs_out[path]
    res = job.get("result")
    if not res:
        raise RuntimeError(job.get("error", "no result"))
    out = []
    for r in res["rows"]:
        cfg = VerifierConfig.from_dict(r["config"])
        form = "shared" if r["mode"] == "grouped" else "per-pair"
        w = verifier_work(cfg, r["prefix_tokens"], r["suffix_tokens"], groups=r["groups"], k=r["k"], formulation=form,
                          train=True, trainable=r["trainable"], params=r["params"])
        fl = floor_s(w["flops"], w["bytes"], peak, "bf16" if cfg.dtype == "bfloat16" else "tf32")
        comps = r["groups"] * r["k"] * (r["k"] - 1) // 2 if r["mode"] == "grouped" else r["groups"] * r["k"] // 2
        fmt = lambda s, c=comps: f"{_rate(c / s)} comparisons/s"  # noqa: E731
        name = f"{r['preset']}" + (f" + LoRA r={r['lora_rank']}" if r["lora_rank"] else " full FT")
        peer_entry = jobs_out.get(f"peer_train_{r['preset']}_r{r['lora_rank']}", {})
        peer_job = peer_entry.get("result") or {}
        # The peer is per-pair: it does the comparisons of the per-pair batch (G*K/2 per step);
        # compared per comparison, so its time is scaled to this row's comparisons.
        peer_cps = peer_job.get("comparisons_per_s")
        peer_s = comps / peer_cps if peer_cps else None
        step = r.get("step_s")
        mfu = w["flops"] / step / peak["bf16"] if (step and peak) else None
        grouped = next((x for x in res["rows"] if x["preset"] == r["preset"] and x["lora_rank"] == r["lora_rank"]
                        and x["mode"] == "grouped"), None)
        note = (f"{_si(w['flops'], 'FLOP')}, {_si(w['bytes'], 'B')} per step counted (XLA's cost analysis: "
                f"{_si(r.get('xla_flops', 0), 'FLOP')}, without the matmuls it hands to cuBLAS on a GPU); ")
        note += f"MFU {100 * mfu:.1f}%" if mfu is not None else "MFU n/a"
        if r.get("compile_s") is not None:
            note += f"; the step traced and compiled in {_seconds(r['compile_s'])}"
        if r.get("timing"):
            note += "; " + steady_state_line(r["timing"])
            long_step = r["timing"]["step_s"]
            if peak and long_step > 0:  # the timed mean carries a run's start; a long run pays it once
                note += f"; MFU over a long run {100 * w['flops'] / long_step / peak['bf16']:.1f}%"
            if r["timing"]["longer_steps"] <= 2 * r["timing"]["steps"]:
                note += (" (a slope between runs of 3 and 6 steps, as taken before session 38: on an H100 it read "
                         "the 1b step 4-9% faster than the slope from 6 to 24 steps, which now replaces it)")
        if r.get("gemm") and step:
            # The measured floor: the step's Linear matmuls alone, at the rate this card reaches on
            # their shapes (attention, norms, the update and everything else come on top of it).
            gm = r["gemm"]
            # Timed apart, the step can come out faster than its loss + gradients alone (noise, or
            # XLA fusing the update into the backward pass): no update time is claimed then.
            update_s = step - r["grad_s"]
            update = (f"+ update {_seconds(update_s)}" if update_s > 0 else
                      f"the whole step {_seconds(-update_s)} faster than that (no update time to attribute)")
            note += (f"; where the time goes: loss {_seconds(r['forward_s'])}, + gradients {_seconds(r['grad_s'])}, "
                     f"{update}; its Linear matmuls alone take {_seconds(gm['seconds'])} "
                     f"({_si(gm['flops'] / gm['seconds'], 'FLOP/s')}), so MFU can be at most "
                     f"{100 * w['flops'] / gm['seconds'] / peak['bf16']:.0f}% with these shapes on this card"
                     if peak else "")
            if r.get("gemm_separate") and peak:
                note += (f" (as two products per decoder Linear, prefix rows then candidate rows, the "
                         f"layout before the joint pass: {_seconds(r['gemm_separate']['seconds'])})")
        if r.get("attention_alone"):
            shown = []
            for impl, a in r["attention_alone"].items():
                if "error" in a:
                    shown.append(f"{impl} refused ({a['error'][:120]})")
                    continue
                checked = [c for c in a["calls"].values() if "grad_rel_vs_einsum" in c]
                verdict = ("" if not checked else f" (gradients vs einsum: {max(c['grad_rel_vs_einsum'] for c in checked):.1e}, "
                           + ("within tolerance)" if all(c["grad_check_passed"] for c in checked) else "**FAILED**)"))
                shown.append(f"{impl} {_seconds(a['seconds'])}{verdict}")
            note += "; decoder attention alone, forward + backward over all layers: " + ", ".join(shown)
        least = (elementwise_bytes(cfg, r["prefix_tokens"], r["suffix_tokens"], groups=r["groups"], k=r["k"],
                                   trainable=r["trainable"])["total"] if form == "shared" else None)
        if r.get("profile"):
            note += "; " + _trace_note(r, w["flops"], peak, least)
        others = ([(r["previous"]["what"], r["previous"])] if r.get("previous") else []) \
            + [(f"compiled with {json.dumps(v['options'])}", v) for v in r.get("variants", [])] \
            + ([("with rmjax.train's optimizer (clip to 0.3, then AdamW)", r["fit_optimizer"])]
               if r.get("fit_optimizer") else []) \
            + [(f"{v['pack']} rows a query sequence under the gradient"
                + (f" (asked {v['asked']}: a group has only K)" if v.get("asked", v["pack"]) != v["pack"] else "")
                + f" (against {v['default']})", v) for v in r.get("packs", [])]
        for what, v in others if step else ():
            note += (f"; {what}: " + (f"**FAILED**: {v['error'][:200]}" if "error" in v else
                                      f"{_seconds(v['step_s'])} against {_seconds(step)}, {variant_verdict(v)}"))
            if "error" not in v and v.get("timing") and r.get("timing"):
                note += (f"; over a long run {_seconds(v['timing']['step_s'])} against "
                         f"{_seconds(r['timing']['step_s'])}")
            if "error" not in v and v.get("profile"):
                note += "; its " + _trace_note(v, w["flops"], peak, least)
        if r.get("no_remat_error"):
            note += f"; without remat: {r['no_remat_error'][:120]}, so remat"
        if r.get("attention_check"):
            rel = r["attention_check"]["rel"]  # bf16 rounding moves a loss of ~0.7 by ~1e-3
            note += (f"; loss vs einsum attention on the same weights: rel. diff {rel:.1e}, "
                     + ("within 1e-2" if rel <= 1e-2 else "**FAILED** (over 1e-2)"))
        if r["mode"] == "per-pair" and grouped and grouped.get("comparisons_per_s") and r.get("comparisons_per_s"):
            note += f"; grouped / per-pair = {grouped['comparisons_per_s'] / r['comparisons_per_s']:.1f}x"
        if peer_cps and peer_entry.get("note"):  # a peer kept from an earlier call says which
            note += f"; the peer: {peer_entry['note']}"
        out.append(_row(path, f"train step {name}, {r['mode']}, G={r['groups']} K={r['k']}"
                        + (", remat" if cfg.remat else "") + (f", {cfg.attention} attention" if cfg.attention != "einsum" else ""),
                        fmt(step) if step else r.get("error", "missing"), step, fl, fmt,
                        TARGETS["train_mfu"] + ("; " + TARGETS["train_ratio"] if r["mode"] == "per-pair" else ""),
                        peer=(f"{_rate(peer_cps)} comparisons/s (per-pair)" if peer_cps
                              else peer_job.get("error", "missing")), peer_s=peer_s, note=note))
    return out


def _trace_note(r: dict, flops: float, peak, least: float | None) -> str:
    """A traced step's note (a train row's, or one of its variants'): its profile, the floors built
    on it, and the same from the long run's kernels where it was traced twice."""
    from experiments.bench_profile import kernel_floor, kernel_floor_line, steady, steady_line
    from experiments.bench_profile import lines as profile_lines

    note = " ".join(profile_lines(r["profile"]))
    floor = kernel_floor(r["profile"], flops, peak, least)
    if floor:
        note += "; " + kernel_floor_line(floor)
    st = steady(r["profile"], r["profile_long"]) if r.get("profile_long") else None
    if st:
        note += "; " + steady_line(st)
        floor = kernel_floor(st, flops, peak, least)
        if floor:
            note += "; from these, " + kernel_floor_line(floor)
    return note


def _cost_floor(cost: dict, peak, unit: str, calls: int = 1):
    return floor_s(cost["flops"] * calls, (cost["arg_bytes"] + cost["out_bytes"]) * calls, peak, unit)


def rows_sim(jobs_out, peak) -> list[dict]:
    res = jobs_out["sim"].get("result")
    if not res:
        raise RuntimeError(jobs_out["sim"].get("error", "no result"))
    peer = jobs_out["peer_sim"].get("result") or {}
    out = []
    for run in res["runs"]:
        b = run["batch"]
        fmt_p = lambda s, b=b: f"{b / s:,.0f} physics steps/s"  # noqa: E731  (s = seconds per physics step of the batch)
        fmt_f = lambda s, b=b: f"{b / s:,.0f} frames/s"  # noqa: E731
        if "error" in run:
            out.append(_row("sim", f"MJX physics and 64x64 frames, {b} envs", run["error"], None, None, fmt_p,
                            TARGETS["physics"]))
            continue
        r, sub, c = run["mjx"][0], run["substeps"], run["physics_step_cost"]
        phys_s = b / r["physics_steps_per_s"]
        peer_s = b / peer["physics_steps_per_s"] if peer.get("physics_steps_per_s") else None
        out += [_row("sim", f"MJX physics, {b} envs ({sub} substeps per control step)", fmt_p(phys_s), phys_s,
                     _cost_floor(c, peak, "fp32"), fmt_p, TARGETS["physics"],
                     peer=(f"{peer['physics_steps_per_s']:,.0f} physics steps/s (CPU MuJoCo, {peer['envs']} envs, "
                           f"1 core)" if peer_s else peer.get("error", "missing")), peer_s=peer_s,
                     note=f"XLA: {_si(c['flops'], 'FLOP')}, {_si(c['arg_bytes'] + c['out_bytes'], 'B')} in+out "
                          f"per physics step of the batch"),
                _row("sim", f"64x64 frames, {b} envs (JAX ray-caster)", fmt_f(b / r["frames_per_s"]),
                     b / r["frames_per_s"], _cost_floor(run["render_cost"], peak, "fp32"), fmt_f, TARGETS["frames"],
                     peer="not timed", note=f"XLA: {_si(run['render_cost']['flops'], 'FLOP')} per batch")]
    return out


def rows_latency(jobs_out, peak) -> list[dict]:
    res = jobs_out["latency"].get("result")
    if not res:
        raise RuntimeError(jobs_out["latency"].get("error", "no result"))
    v, p = res["verifier"], res["policy"]
    policy = {r["batch"]: r for r in res["rows"] if r["part"] == "policy" and "error" not in r}
    step = next((r for r in res["rows"] if r["part"] == "robomonkey"), {})
    by_batch = ", ".join(f"{b}: {r['median_ms']:.2f} ms" for b, r in sorted(policy.items()))
    out = []
    if policy:
        b = 16 if 16 in policy else max(policy)
        r = policy[b]
        out.append(_row("latency", f"policy sampling, {b} actions for one observation (`{p['preset']}`, random weights)",
                        _seconds(r["median_ms"] / 1e3), r["median_ms"] / 1e3, None, _seconds,
                        "none set (paper: OpenVLA + SGLang, 16 samples in 0.72 s)", peer="none",
                        note=f"median of {res['args']['repeats']} calls; every batch: {by_batch}"))
    ms = step.get("median_ms")
    out.append(_row("latency", f"RoboMonkey step, N̂={step.get('num_samples')} -> K̂={step.get('num_candidates')} "
                    f"(policy `{p['preset']}` + verifier `{v['preset']}`, {v['dtype']}, host image in, action out)",
                    f"{ms:.1f} ms = {1e3 / ms:.1f} Hz" if ms else step.get("error", "missing"),
                    ms / 1e3 if ms else None, None, lambda s: f"{1e3 * s:.1f} ms",
                    "none set (paper: ~650 ms, 1.5 Hz, 16 candidates)", peer="none",
                    note=f"verifier prefix {v['prefix_tokens']} + suffix 7 + {v['suffix_text_tokens']} tokens"))
    return out


def rows_scaling(jobs_out, peak) -> list[dict]:
    res = jobs_out["scaling"].get("result")
    if not res:
        raise RuntimeError(jobs_out["scaling"].get("error", "no result"))
    fl = None
    if peak is not None:
        fl = sum(_cost_floor(c, peak, "tf32", c["calls"]) for c in res["costs"].values())
    fmt = _seconds
    return [_row("scaling", f"scaling sweep, {res['tuples']} tuples x {res['max_samples']} samples x "
                 f"{len(res['samplers'])} samplers (policy {res['policy']}, random weights), wall",
                 fmt(res["wall_s"]), res["wall_s"], fl, fmt, TARGETS["scaling"], peer="none",
                 note="wall includes compiles, PNG decoding and bootstrap on the host")]


def rows_prefs(jobs_out, peak) -> list[dict]:
    res = jobs_out["prefs"].get("result")
    if not res:
        raise RuntimeError(jobs_out["prefs"].get("error", "no result"))
    out = []
    for r in res["rows"]:
        if "error" in r:
            out.append(_row("prefs", f"preference generation ({r['sampler']})", r["error"], None, None, str,
                            TARGETS["prefs"]))
            continue
        # Per batch of groups: measured seconds and the floor; shown as comparisons/s and hours for 20M.
        per_batch = res["batch"] / r["groups_per_s"]
        comps = r["comparisons_per_group"] * res["batch"]
        fmt = lambda s, c=comps: f"{c / s:,.0f} comparisons/s = {20e6 / (c / s) / 3600:.2f} h for 20M"  # noqa: E731
        out.append(_row("prefs", f"preference generation, {r['sampler']} sampler (policy {res['policy']}), "
                        f"N={res['n']} K={res['k']}, batch {res['batch']}", fmt(per_batch), per_batch,
                        _cost_floor(r["cost"], peak, "tf32"), fmt, TARGETS["prefs"], peer="none",
                        note=f"device part (inputs on device); XLA: {_si(r['cost']['flops'], 'FLOP')} per batch"))
    return out


ROWS = {"score": rows_score, "train": rows_train, "train_lora": rows_train, "sim": rows_sim, "scaling": rows_scaling,
        "prefs": rows_prefs, "latency": rows_latency}


def markdown(bench: dict) -> str:
    dev = bench.get("device", {})  # a folder a call was cut off in before its first save has none
    lines = [f"# Benchmark suite ({'quick, tiny presets' if bench.get('quick') else 'paper-scale shapes'})", "",
             f"Device: {dev.get('platform')} {dev.get('device_kind')} (x{dev.get('count')}), JAX {dev.get('jax')}; "
             f"host {bench.get('host', 'unknown')}; {bench.get('date', 'date unknown')}. Peak used: "
             + (bench["peak"]["name"] if bench.get("peak") else "none (CPU): floors n/a") + ".", "",
             "| path | what | measured | floor | measured/floor | target | peer (same run) | rmjax vs peer |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for path in PATHS:
        p = bench["paths"].get(path)
        if p is None:
            continue
        if "error" in p:
            lines.append(f"| {path} | **failed** | {p['error'][:200]} | | | | | |")
            continue
        if "rows" not in p:  # cut off before its rows (a rerun with --rebuild makes them from its jobs)
            lines.append(f"| {path} | **incomplete** | jobs done: {', '.join(p['jobs']) or 'none'} | | | | | |")
            continue
        for r in p["rows"]:
            ratio = f"{r['ratio']:.1f}x" if r.get("ratio") else "n/a"
            x = r.get("rmjax_over_peer")
            vs = "" if not x else f"{x:.1f}x faster" if x >= 1 else f"{1 / x:.1f}x slower"
            lines.append(f"| {path} | {r['metric']} | {r['measured']} | {r['floor']} | {ratio} | {r['target']} | "
                         f"{r['peer'] or ''} | {vs} |")
    lines += ["", "Notes:"]
    for path in PATHS:
        p = bench["paths"].get(path)
        for r in (p or {}).get("rows", []):
            if r.get("note"):
                lines.append(f"- {path}, {r['metric']}: {r['note']}")
        for name, j in (p or {}).get("jobs", {}).items():
            if "error" in j:
                lines.append(f"- {path}: job `{name}` failed: {j['error'][:300]}")
    lines += ["", "floor = max(FLOPs / peak, bytes / HBM bandwidth) (see experiments/bench_suite.py); "
              "measured/floor >= 1. 'rmjax vs peer' = peer time / rmjax time for the same work."]
    return "\n".join(lines) + "\n"


def pack(folder: str, dest: str) -> None:
    """Write `folder` as a gzipped tarball at `dest` (its top entry the folder's name), atomically."""
    buf = io.BytesIO()
    top = os.path.basename(os.path.normpath(folder))
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for root, dirs, files in os.walk(folder):
            dirs.sort()
            here = os.path.normpath(os.path.join(top, os.path.relpath(root, folder)))
            tar.add(root, arcname=here, recursive=False)
            for name in sorted(files):
                # A worker's atomic write (.NAME.*.tmp, then renamed) is left out: it may vanish
                # between this listing and its reading, as may any file a job replaces.
                if name.endswith(".tmp"):
                    continue
                try:
                    tar.add(os.path.join(root, name), arcname=os.path.join(here, name))
                except FileNotFoundError:
                    continue
    atomic_write_bytes(dest, buf.getvalue())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny presets and small sizes (a CPU smoke run)")
    p.add_argument("--only", default=",".join(PATHS), help=f"comma-separated subset of {','.join(PATHS)}")
    p.add_argument("--out", default="bench_suite_out", help="output folder (bench.json, bench.md, raw/, logs/)")
    p.add_argument("--timeout", type=float, default=None, help="seconds allowed to each benchmark subprocess")
    p.add_argument("--budget", type=float, default=None,
                   help="seconds for the whole call: each subprocess gets at most what is left, less 15 s to "
                        "write the table and 45 s for each benchmark still to come; one that would get less "
                        "than 45 s (or than its own least time, MIN_JOB_S: 240-270 s for the train, train_lora, score "
                        "and latency jobs) is recorded as skipped, "
                        "with the rest of its path")
    p.add_argument("--since", type=float, default=None, metavar="UNIX_SECONDS",
                   help="count --budget from this time rather than from this process's start (device_call.sh "
                        "passes the call's start, so its installs and this start-up count)")
    p.add_argument("--task", default="put_carrot_on_plate", help="sim scene")
    p.add_argument("--byte-prompt", action="store_true", help="time the byte tokenizer's prompt lengths")
    p.add_argument("--attention", default="einsum", choices=("einsum", "xla", "cudnn"),
                   help="score and train paths on a GPU: the verifier decoder's attention (cudnn = fused flash "
                        "attention; checked against einsum on the same weights; einsum on a CPU)")
    p.add_argument("--remat", default="auto", choices=("auto", "on", "off"),
                   help="train paths: recompute each block in the backward pass (auto: on for llava-7b and for "
                        "per-pair 1b, where the activations would not fit 80 GB otherwise)")
    p.add_argument("--groups", type=int, default=None,
                   help="train paths: groups of K candidates per step (default 8; 2 with --quick)")
    p.add_argument("--no-attribution", action="store_true",
                   help="train paths: skip timing the grouped step's parts (loss, gradients) and its matmuls alone "
                        "(two more model compiles; attention alone and the step's device trace are still taken)")
    p.add_argument("--previous-layouts", action="store_true",
                   help="also time what each hot path ran before its latest change, held to the current results: "
                        "the score path's earlier layouts (bench_latency's flag), and on the train paths the grouped "
                        "einsum step as compiled before session 31 (the attention's backward without its barrier)")
    p.add_argument("--xla-variant", action="append", default=[], metavar="JSON", type=xla_options,
                   help="also time the hot paths compiled with these XLA options, a JSON object "
                        "('{\"xla_gpu_dot_merger_threshold_mb\": 0}'): on the train paths the grouped step, its loss "
                        "held to the step's; on the score path the joint pass (bench_latency's flag); repeat for more")
    p.add_argument("--trace-variants", action="store_true",
                   help="train paths on a GPU: trace each --xla-variant of the grouped step as the step itself is "
                        "traced (3 calls, then %d); with '{\"xla_enable_command_buffers_during_profiling\": true}' "
                        "the trace keeps the step's CUDA graphs, which XLA otherwise drops while a profiler runs"
                        % LONG_TRACE_CALLS)
    p.add_argument("--train-pack", action="append", default=[], metavar="P", type=int,
                   help="train paths with a fused --attention (xla, cudnn): also time the grouped step with P "
                        "candidate rows packed a query sequence in the attention under the gradient (the default "
                        "is rmjax.models.decoder.TRAIN_PACK), its losses held to the step's; repeat for more")
    p.add_argument("--fit-optimizer", action="store_true",
                   help="train paths: also time the grouped step with rmjax.train's optimizer (gradients clipped to "
                        "a global norm of 0.3, then AdamW, as `rmjax verifier train` runs; the rows' Adam has no "
                        "clipping, as the PyTorch peer's), its losses held to the step's")
    p.add_argument("--no-fp32-check", dest="fp32_check", action="store_false",
                   help="skip bench_latency's strict fp32 scoring check (saves a 7B fp32 build and compile)")
    p.add_argument("--peak", choices=sorted(PEAKS), default=None,
                   help="use this device's peaks for the floors (default: from jax.devices(); a CPU has none)")
    p.add_argument("--pack", default=None, metavar="TGZ",
                   help="pack OUT into this .tgz after every benchmark and every 30 s while one runs (written to a "
                        "temporary name, then renamed): a call cut off by its time limit still brings back what ran")
    p.add_argument("--rebuild", action="store_true",
                   help="run nothing: recompute rows and the table from the results stored in OUT/bench.json "
                        "(and the --only paths' jobs a cut-off call left only in OUT/raw)")
    p.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.train_pack and min(args.train_pack) < 1:
        p.error(f"--train-pack {args.train_pack}: a pack is a number of candidate rows, 1 or more")
    if args.train_pack and args.attention == "einsum":
        p.error("--train-pack: only a fused attention packs rows; add --attention cudnn (or xla)")
    started = time.perf_counter() - (max(0.0, time.time() - args.since) if args.since else 0.0)
    args.out = os.path.abspath(args.out)
    if args.worker:
        return run_worker(args)
    only = [x.strip() for x in args.only.split(",") if x.strip()]
    bad = [x for x in only if x not in PATHS]
    if bad:
        p.error(f"unknown paths {bad}; choose from {','.join(PATHS)}")
    raw = os.path.join(args.out, "raw")
    for d in (raw, os.path.join(args.out, "logs")):
        os.makedirs(d, exist_ok=True)
    bench_path = os.path.join(args.out, "bench.json")
    bench = {"paths": {}}
    if os.path.exists(bench_path):  # a rerun with --only keeps the other paths
        with open(bench_path) as f:
            bench = json.load(f)

    def save():  # bench.json keeps the paths in the order they ran (no sort_keys)
        atomic_write_text(bench_path, json.dumps(bench, indent=2))
        atomic_write_text(os.path.join(args.out, "bench.md"), markdown(bench))
        if args.pack:
            pack(args.out, args.pack)

    if args.rebuild:
        peak = PEAKS[args.peak] if args.peak else device_peak(bench.get("device", {}))
        bench["peak"] = peak
        recover_cut_off(bench, args, only, raw)
        for path, entry in bench["paths"].items():
            try:
                entry["rows"] = ROWS[path](entry["jobs"], peak)
                entry.pop("error", None)
            except Exception as e:  # noqa: BLE001
                entry["error"] = f"{type(e).__name__}: {e}"
        save()
        print(markdown(bench))
        return 0
    try:
        device = probe_device()
    except Exception as e:  # noqa: BLE001
        # Every benchmark would fail the same way, and a table of an unknown device would set the
        # stored one aside: nothing is run or written.
        print(f"[suite] the device could not be queried, nothing run: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    peak = PEAKS[args.peak] if args.peak else device_peak(device)
    sz = sizes(args.quick, args.groups)
    if bench["paths"] and (bench.get("quick", args.quick) != args.quick or bench.get("device", device) != device):
        # Never one table of two sizes or two machines; the other machine's table is kept aside.
        kept = os.path.join(args.out, f"bench.{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}.json")
        os.replace(bench_path, kept)
        print(f"[suite] {bench_path} was measured on {bench.get('device')} (quick={bench.get('quick')}), this run "
              f"on {device} (quick={args.quick}): moved it to {kept}; this table starts empty", file=sys.stderr)
        bench["paths"] = {}
    bench.update(device=device, peak=peak, quick=args.quick, sizes=sz, args=vars(args),
                 host=f"{platform.machine()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}",
                 date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))

    save()  # a call cut off in its first job still leaves a table that --rebuild can fill
    deadline = started + args.budget if args.budget else None
    tick = (lambda: pack(args.out, args.pack)) if args.pack else None  # while a job runs, only its log grows
    # Under --budget every job still to come keeps RESERVE_S back from the ones before it, so a
    # slow first benchmark cannot leave its peer (or the next path) nothing; a job with less than
    # that left (or than its MIN_JOB_S) is skipped rather than started to be killed, and so is the
    # rest of its path: a peer timed without the rmjax side makes no row.
    plan = {path: jobs(path, args, sz, raw) for path in only}
    for i, path in enumerate(only):
        entry = {"jobs": {}, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        bench["paths"][path] = entry  # saved after every job: rows come when the path is done
        t0 = time.perf_counter()
        try:
            first = plan[path][0][0]
            for j, (name, cmd) in enumerate(plan[path]):
                later = len(plan[path]) - j - 1 + sum(len(plan[q]) for q in only[i + 1:])
                if j and "result" not in entry["jobs"][first]:
                    entry["jobs"][name] = {"command": " ".join(cmd), "skipped": True,
                                           "error": f"skipped: {first} has no result, and a peer alone makes no row"}
                    continue
                timeout = args.timeout
                if deadline is not None:
                    left = deadline - time.perf_counter() - 15 - RESERVE_S * later
                    timeout = left if timeout is None else min(timeout, left)
                need = RESERVE_S if args.quick else MIN_JOB_S.get(name, RESERVE_S)
                if timeout is not None and timeout < need:
                    entry["jobs"][name] = {"command": " ".join(cmd), "skipped": True,
                                           "error": f"skipped: --budget spent or --timeout too short "
                                                    f"({max(timeout, 0):.0f} s for it, it needs {need:.0f} s)"}
                    continue
                entry["jobs"][name] = run_job(name, cmd, args.out, timeout, tick=tick)
                save()
            entry["rows"] = ROWS[path]({n: j for n, j in entry["jobs"].items()}, peak)
        except Exception as e:  # noqa: BLE001 -- recorded, and the next path runs
            entry["error"] = f"{type(e).__name__}: {e}"
            entry["traceback"] = traceback.format_exc()[-2000:]
            print(f"[suite] {path} failed: {entry['error']}", file=sys.stderr)
        entry["seconds"] = round(time.perf_counter() - t0, 1)
        save()
    print(markdown(bench))
    print(f"wrote {bench_path} and bench.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
