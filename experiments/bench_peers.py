"""Peers for the benchmark suite: the same work done the usual way, timed on the same machine.

    python experiments/bench_peers.py forward --preset llava-7b --candidates 16,128 [--llama-lengths] [--out F.json]
    python experiments/bench_peers.py train --preset llava-7b --groups 8 --k 8 [--lora-rank 512] [--grad-ckpt]
        [--steps 3] [--llama-lengths] [--out T.json]
    python experiments/bench_peers.py sim --task put_carrot_on_plate --envs 16 --seconds 3 [--out S.json]

`experiments/bench_suite.py` runs these as subprocesses (PyTorch and JAX each want the GPU's
memory, so they never share a process) and sets the ratios rmjax / peer.

- forward: the verifier written with Hugging Face transformers + PyTorch the LLaVA-RLHF way: a
  `LlavaModel` (CLIP tower, projector, LLaMA; no LM head, which a reward model does not need)
  built from a config with our preset's sizes (random weights, nothing downloaded) and a linear
  reward head on the last token's hidden state. K candidates are K full sequences (image,
  prompt, 7 action tokens, suffix), one batch, the image encoded once per sequence.
- train: LLaVA-RLHF's training step: each comparison as two full sequences, the margin
  Bradley-Terry loss of `rmjax.losses` written in torch, AdamW (lr 2e-5, no weight decay), one
  backward. `--lora-rank R` puts PEFT LoRA (alpha R/4, as bench_train) on the decoder's seven
  projections and trains adapters + head; without it the whole model trains (fp32 master weights
  under bf16 autocast on GPU). `--grad-ckpt` turns on transformers' gradient checkpointing.
- sim: CPU MuJoCo stepping the same scene (`bench_sim.bench_cpu_mujoco`, reused as is).

Sequence lengths come from the same prompt builder as the JAX benches (`--llama-lengths`: the
prompt cut to the lengths LLaMA's tokenizer gives, as `bench_latency.py --llama-lengths`), so
both sides run the same shapes. dtype: bf16 on CUDA, fp32 on CPU (`--dtype` overrides). Timings:
median of `--repeats` calls after two warm-ups, each ended by `torch.cuda.synchronize()`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import time

# This process never computes with JAX (rmjax is imported for configs and prompt lengths only):
# keep JAX off the GPU so it cannot reserve the memory PyTorch is about to need.
os.environ["JAX_PLATFORMS"] = "cpu"
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from experiments.bench_oom import is_oom, oom_message  # noqa: E402
from experiments.bench_latency import INSTRUCTION, LLAMA_SUFFIX_TOKENS, LLAMA_TEXT_TOKENS, shorten_prompt  # noqa: E402
from rmjax.fileio import atomic_write_text  # noqa: E402


# ---------------------------------------------------------------------------------------------
# Shapes shared with the JAX side


def prompt_lengths(cfg, llama_lengths: bool) -> dict:
    """Token counts of our prompt for `cfg`: text before the image, image tokens, text after it, suffix text.

    The JAX benches build the same prompt (bench_latency / bench_train: one instruction, the
    config's tokenizer), so a peer sequence has exactly the length of one of our candidates' rows."""
    from rmjax.models.verifier import prompt_builder

    prompt = prompt_builder(cfg.tokenizer, cfg.vocab_size)([INSTRUCTION])
    if llama_lengths:
        prompt = shorten_prompt(prompt, LLAMA_TEXT_TOKENS, LLAMA_SUFFIX_TOKENS)
    mask, b = np.asarray(prompt.prefix_mask)[0], prompt.image_index
    return {"before_image": int(mask[:b].sum()), "image": cfg.vit.num_tokens, "after_image": int(mask[b:].sum()),
            "actions": 7, "suffix": int(np.asarray(prompt.suffix_ids).shape[0])}


def sequence_length(lengths: dict) -> int:
    return sum(lengths.values())


# ---------------------------------------------------------------------------------------------
# The torch model


def hf_llava_config(cfg):
    """A transformers LlavaConfig with `cfg`'s sizes; the image token gets one id past our vocabulary."""
    import transformers

    from experiments.bench_convert import hf_config

    d = hf_config(cfg, "float32")
    vision = {k: v for k, v in d["vision_config"].items() if k != "model_type"}
    text = {k: v for k, v in d["text_config"].items() if k != "model_type"}
    text["vocab_size"] = cfg.vocab_size + 1  # + the image placeholder id
    text["max_position_embeddings"] = 4096
    return transformers.LlavaConfig(vision_config=transformers.CLIPVisionConfig(**vision),
                                    text_config=transformers.LlamaConfig(**text), image_token_index=cfg.vocab_size,
                                    projector_hidden_act="gelu", vision_feature_layer=d["vision_feature_layer"],
                                    vision_feature_select_strategy="default", image_seq_length=cfg.vit.num_tokens)


def build_reward_model(cfg, device, dtype):
    """(LlavaModel + reward head as one nn.Module, its LlavaConfig), random weights on `device` in `dtype`.

    Built under `torch.device(device)` with `dtype` as the default, so a 7B model is initialized
    straight on the GPU in bf16 instead of in fp32 on the host."""
    import torch
    import transformers

    class RewardModel(torch.nn.Module):
        def __init__(self, config):
            super().__init__()
            self.backbone = transformers.LlavaModel(config)
            self.head = torch.nn.Linear(config.text_config.hidden_size, 1)

        def forward(self, input_ids, pixel_values):
            h = self.backbone(input_ids=input_ids, pixel_values=pixel_values, use_cache=False).last_hidden_state
            return self.head(h[:, -1]).float()[:, 0]

    config = hf_llava_config(cfg)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = RewardModel(config)
    finally:
        torch.set_default_dtype(previous)
    return model, config


def make_inputs(cfg, config, lengths: dict, rows: int, device, dtype, seed: int = 0):
    """input_ids [rows, L] (text, image placeholders, text, action tokens, suffix) and pixel_values [rows, 3, S, S]."""
    import torch

    g = torch.Generator().manual_seed(seed)
    v = cfg.vocab_size
    text = lambda n: torch.randint(0, v - 256, (rows, n), generator=g)  # noqa: E731
    parts = [text(lengths["before_image"]), torch.full((rows, lengths["image"]), config.image_token_index),
             text(lengths["after_image"]), torch.randint(v - 256, v, (rows, 7), generator=g), text(lengths["suffix"])]
    ids = torch.cat(parts, dim=1).to(device)
    size = cfg.vit.image_size
    pixels = torch.randn(rows, 3, size, size, generator=g).to(device=device, dtype=dtype)
    return ids, pixels


def sync(device):
    import torch

    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, repeats: int, device) -> dict:
    """Median/min/max ms of `fn()` after two warm-ups (the first allocates and autotunes)."""
    fn(); sync(device)  # noqa: E702
    fn(); sync(device)  # noqa: E702
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(times)
    return {"median_ms": float(np.median(ms)), "min_ms": float(ms.min()), "max_ms": float(ms.max()), "repeats": repeats}


def setup(args):
    import torch

    from rmjax.models.verifier import verifier_preset

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    dtype_name = args.dtype if args.dtype != "auto" else ("bfloat16" if device.startswith("cuda") else "float32")
    torch.manual_seed(args.seed)
    if device == "cpu":
        torch.set_num_threads(max(1, os.cpu_count() or 1))
    cfg = verifier_preset(args.preset, lora=None)
    return torch, cfg, device, dtype_name, getattr(torch, dtype_name)


def machine(device) -> dict:
    import torch
    import transformers

    name = torch.cuda.get_device_name(0) if str(device).startswith("cuda") else platform.processor() or "cpu"
    return {"device": f"{device}: {name}", "torch": torch.__version__, "transformers": transformers.__version__,
            "host": f"{platform.machine()}, {os.cpu_count()} cores", "load_avg": os.getloadavg()}


# ---------------------------------------------------------------------------------------------
# Paths


def bench_forward(args) -> dict:
    torch, cfg, device, dtype_name, dtype = setup(args)
    lengths = prompt_lengths(cfg, args.llama_lengths)
    model, config = build_reward_model(cfg, device, dtype)
    model.eval()
    params = sum(p.numel() for p in model.parameters())
    out = {"peer": "transformers LlavaModel + linear head, K full sequences", "preset": args.preset,
           "dtype": dtype_name, "params": params, "lengths": lengths, "sequence_length": sequence_length(lengths),
           "machine": machine(device), "rows": []}
    for k in sorted(int(c) for c in args.candidates.split(",")):
        row = {"candidates": k}
        try:
            ids, pixels = make_inputs(cfg, config, lengths, k, device, dtype)
            with torch.inference_mode():
                row.update(timed(lambda: model(ids, pixels), args.repeats, device))
            row["actions_per_s"] = k / (row["median_ms"] / 1e3)
        except Exception as e:  # noqa: BLE001 -- an OOM row is a result; the rest go up
            if not is_oom(e):
                raise
            row["error"] = oom_message(e)
        finally:
            ids = pixels = None
            if device.startswith("cuda"):
                torch.cuda.empty_cache()
        out["rows"].append(row)
        print(f"peer forward {args.preset} K={k}: {row}", file=sys.stderr)
    return out


def add_lora(model, rank: int):
    """PEFT LoRA (alpha = rank / 4, as bench_train) on the decoder's q, k, v, o, gate, up, down only;
    everything else frozen except the reward head."""
    import peft

    targets = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)"
    model = peft.inject_adapter_in_model(peft.LoraConfig(r=rank, lora_alpha=rank / 4, lora_dropout=0.0,
                                                         target_modules=targets), model)
    for name, p in model.named_parameters():
        p.requires_grad_("lora_" in name or name.startswith("head."))
    return model


def bench_train(args) -> dict:
    torch, cfg, device, dtype_name, dtype = setup(args)
    lengths = prompt_lengths(cfg, args.llama_lengths)
    cuda = device.startswith("cuda")
    # Full fine-tuning keeps fp32 master weights and computes in bf16 under autocast (as rmjax's
    # bf16 runs do); under LoRA the frozen base is stored in the compute dtype and PEFT makes the
    # adapters in the base layer's dtype (bf16 on a GPU; seen under peft 0.22), as rmjax's
    # adapters and their Adam state are there.
    store = dtype if args.lora_rank else torch.float32
    model, config = build_reward_model(cfg, device, store)
    if args.lora_rank:
        model = add_lora(model, args.lora_rank)
    # transformers 5.2x renamed gradient checkpointing to activation checkpointing (the methods, their
    # kwargs argument and the flag); the GPU image has an earlier 5.x.
    renamed = hasattr(model.backbone, "activation_checkpointing_enable")
    if args.grad_ckpt:
        no_reentrant = {"use_reentrant": False}
        if renamed:
            model.backbone.activation_checkpointing_enable(activation_checkpointing_kwargs=no_reentrant)
        else:
            model.backbone.gradient_checkpointing_enable(gradient_checkpointing_kwargs=no_reentrant)
    model.train()
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=2e-5, weight_decay=0.0)
    pairs = args.groups * args.k // 2  # the same number of sequences as bench_train's per-pair batch
    autocast = (torch.autocast("cuda", dtype=dtype) if cuda and dtype != torch.float32 else contextlib.nullcontext())
    out = {"peer": "transformers LlavaModel + head, per-pair (two full sequences per comparison), AdamW",
           "preset": args.preset, "dtype": dtype_name, "lora_rank": args.lora_rank, "grad_ckpt": args.grad_ckpt,
           "params": sum(p.numel() for p in model.parameters()), "trainable": sum(p.numel() for p in trainable),
           "grad_ckpt_on": bool(model.backbone.is_activation_checkpointing if renamed
                                else model.backbone.is_gradient_checkpointing),
           "pairs": pairs, "lengths": lengths, "sequence_length": sequence_length(lengths),
           "machine": machine(device)}
    try:
        ids, pixels = make_inputs(cfg, config, lengths, 2 * pairs, device, dtype)
        delta_star = torch.rand(pairs, device=device) * 0.1

        last_loss = []

        def step():
            with autocast:
                r = model(ids, pixels).view(pairs, 2)
            # Margin Bradley-Terry (rmjax.losses.margin_bradley_terry):
            # -log sigmoid(R_w - R_l - alpha (D* - |R_w - R_l|)^2), alpha = 0.1.
            diff = r[:, 0] - r[:, 1]
            loss = -torch.nn.functional.logsigmoid(diff - 0.1 * (delta_star - diff.abs()) ** 2).mean()
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            last_loss[:] = [loss.detach()]  # read after timing: no host sync inside a timed step

        out.update(timed(step, args.steps, device))
        out["step_s"] = out["median_ms"] / 1e3
        out["comparisons_per_s"] = pairs / out["step_s"]
        out["loss"] = float(last_loss[0])
    except Exception as e:  # noqa: BLE001
        if not is_oom(e):
            raise
        out["error"] = oom_message(e)
    print(f"peer train {args.preset}: {json.dumps({k: v for k, v in out.items() if k != 'machine'})}", file=sys.stderr)
    return out


def bench_sim(args) -> dict:
    from experiments.bench_sim import bench_cpu_mujoco
    from sim_mjx.env import make_env

    substeps = make_env(args.task).config.substeps
    r = bench_cpu_mujoco(args.task, args.envs, args.seconds, substeps)
    return {"peer": f"CPU MuJoCo mj_step, {args.envs} envs in a Python loop, one core", "task": args.task,
            "substeps": substeps, **r, "host": f"{platform.machine()}, {os.cpu_count()} cores",
            "load_avg": os.getloadavg()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="path", required=True)
    for name in ("forward", "train"):
        s = sub.add_parser(name)
        s.add_argument("--preset", default="tiny")
        s.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"))
        s.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
        s.add_argument("--llama-lengths", action="store_true")
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--out", default=None)
    fwd, train = sub.choices["forward"], sub.choices["train"]
    fwd.add_argument("--candidates", default="16,128")
    fwd.add_argument("--repeats", type=int, default=5)
    train.add_argument("--groups", type=int, default=8)
    train.add_argument("--k", type=int, default=8)
    train.add_argument("--steps", type=int, default=3, help="timed steps (median reported)")
    train.add_argument("--lora-rank", type=int, default=0)
    train.add_argument("--grad-ckpt", action="store_true")
    sim = sub.add_parser("sim")
    sim.add_argument("--task", default="put_carrot_on_plate")
    sim.add_argument("--envs", type=int, default=16)
    sim.add_argument("--seconds", type=float, default=3.0)
    sim.add_argument("--out", default=None)
    args = p.parse_args(argv)
    result = {"forward": bench_forward, "train": bench_train, "sim": bench_sim}[args.path](args)
    result["args"] = vars(args)
    text = json.dumps(result, indent=2)
    if args.out:
        atomic_write_text(args.out, text)
    else:
        print(text)
    return 0 if "error" not in result else 3


if __name__ == "__main__":
    sys.exit(main())
