"""Verifier training throughput: grouped (prefix-shared) vs per-pair formulation, comparisons/s and MFU.

    python experiments/bench_train.py [--presets tiny,small] [--groups 8] [--k 8] [--steps 5]
        [--dtype bfloat16] [--peak-tflops 989] [--out bench_train.json]

For each preset, on one device, with synthetic inputs of the real shapes:
- grouped: a batch of G groups of K candidates; the prefix (image + instruction) runs once per
  group and the K suffixes over its KV cache; the loss forms all C(K,2) comparisons on device;
- per-pair: what LLaVA-RLHF does, each comparison as two full sequences (prefix repeated), a batch
  of P = G*K/2 pairs (the same number of sequences as the grouped batch of K rows per group).
Each is one jitted training step (Adam, grads over the trainable set); FLOPs come from XLA's cost
analysis of the compiled step, and MFU = FLOPs / step time / peak (default: H100 SXM bf16 dense,
989 TFLOP/s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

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


def make_step(cfg, mode: str):
    model = build_verifier(cfg, 0)
    opt = nnx.Optimizer(model, optax.adam(2e-5), wrt=trainable_filter(cfg.lora))
    graphdef, state = nnx.split((model, opt))
    trainable = trainable_filter(cfg.lora)

    def step(state, images, prompt, tokens, nrmse):
        model, opt = nnx.merge(graphdef, state)

        def loss_fn(m):
            if mode == "grouped":
                rewards = m(images, prompt, tokens)
                return grouped_margin_bradley_terry(rewards, nrmse, jnp.ones_like(nrmse, bool), 0.1)[0]
            # Per pair: (winner, loser) as two full sequences; groups of K become K/2 pairs each.
            g, k = tokens.shape[:2]
            pair_tokens = tokens.reshape(g * k // 2, 2, 7)
            rep = lambda x: jnp.repeat(x, k // 2, axis=0)
            pair_prompt = PromptBatch(rep(prompt.prefix_ids), rep(prompt.prefix_mask), prompt.suffix_ids,
                                      prompt.image_index)
            r = m.score_full(rep(images), pair_prompt, pair_tokens)
            return margin_bradley_terry(r[:, 0], r[:, 1], jnp.full(r.shape[0], 0.1), 0.1)

        loss, grads = nnx.value_and_grad(loss_fn, argnums=nnx.DiffState(0, trainable))(model)
        opt.update(model, grads)
        return nnx.state((model, opt)), loss

    return jax.jit(step, donate_argnums=(0,)), state, model


def time_step(step, state, args, steps: int):
    compiled = step.lower(state, *args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", 0.0)) if cost else 0.0
    state, loss = step(state, *args)  # warm-up
    jax.block_until_ready(loss)
    t0 = time.perf_counter()
    for _ in range(steps):
        state, loss = step(state, *args)
    jax.block_until_ready(loss)
    return (time.perf_counter() - t0) / steps, flops, float(loss)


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
            step, state, model = make_step(cfg, mode)
            dt, flops, loss = time_step(step, state, (images, prompt, tokens, nrmse), args.steps)
            comparisons = args.groups * args.k * (args.k - 1) // 2 if mode == "grouped" else args.groups * args.k // 2
            row = {"preset": preset, "mode": mode, "params": count_params(model), "step_s": dt,
                   "comparisons_per_s": comparisons / dt, "step_tflops": flops / 1e12,
                   "mfu": flops / dt / (args.peak_tflops * 1e12), "loss": loss}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr)
            with open(args.out, "w") as f:  # after every row: a later out-of-memory keeps what ran
                json.dump({"args": vars(args), "devices": [str(d) for d in jax.devices()], "rows": rows}, f, indent=2)
            del step, state, model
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
