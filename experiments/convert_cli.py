"""`rmjax convert llava`: import a LLaVA-1.5 Hugging Face checkpoint as a verifier run (no PyTorch needed)."""

from __future__ import annotations

import argparse
import json
import sys

from experiments.help_format import HelpFormatter, seed
from rmjax.errors import ConfigError


def _cmd_llava(args: argparse.Namespace) -> int:
    from rmjax.convert.llava import convert
    from rmjax.models.lora import TARGETS, LoRAConfig

    new_lora = None
    if args.lora_rank is not None:
        targets = tuple(t.strip() for t in args.lora_targets.split(",") if t.strip()) if args.lora_targets else TARGETS
        new_lora = LoRAConfig(rank=args.lora_rank, alpha=args.lora_alpha if args.lora_alpha else 2.0 * args.lora_rank,
                              targets=targets)
    elif args.lora_alpha is not None or args.lora_targets is not None:
        raise ConfigError("--lora-alpha and --lora-targets need --lora-rank (new adapters)")
    progress = (lambda msg: print(f"rmjax convert: {msg}", file=sys.stderr)) if not args.quiet else None
    summary = convert(args.hf_dir, args.out, lora_adapter=args.lora_adapter, lora_mode=args.lora_mode,
                      new_lora=new_lora, reward_head=args.reward_head, tokenizer=args.tokenizer, dtype=args.dtype,
                      param_dtype=args.param_dtype, seed=args.seed, progress=progress)
    print(json.dumps(summary))
    return 0


def register(groups) -> None:
    g = groups.add_parser("convert", help="import pretrained checkpoints (LLaVA-1.5) as verifier runs",
                          description="Import pretrained checkpoints as rmjax verifier runs.")
    cmds = g.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    p = cmds.add_parser(
        "llava", formatter_class=HelpFormatter,
        help="a LLaVA-1.5 HF checkpoint (+ PEFT LoRA adapter, reward head) -> a verifier run",
        description=(
            "Convert a LLaVA-1.5 Hugging Face checkpoint (config.json + model.safetensors or a sharded "
            "model.safetensors.index.json; CLIP vision tower, 2-layer GELU projector, LLaMA decoder) into RUN: "
            "RUN/config.json and an orbax checkpoint at step 0, the layout 'rmjax verifier train' writes, so "
            "'rmjax eval sim --verifier RUN' scores with it. Tensors are streamed one at a time. To train on from "
            "the converted weights: 'rmjax verifier train --init RUN --prefs PREFS --run NEW'. "
            "Bad input (missing shard, shape mismatch, unknown architecture) exits with code 2."))
    p.add_argument("--hf-dir", required=True, help="the checkpoint folder (config.json, *.safetensors, tokenizer.json, "
                                                   "preprocessor_config.json)")
    p.add_argument("--out", required=True, help="run folder to create (must not hold a run)")
    p.add_argument("--lora-adapter", help="PEFT LoRA adapter folder (adapter_config.json + adapter_model.safetensors) "
                                          "on the language model's projections")
    p.add_argument("--lora-mode", choices=("keep", "merge"), default="keep",
                   help="keep the adapter as trainable LoRA, or merge it into the base weights")
    p.add_argument("--lora-rank", type=int, help="without an adapter: add fresh LoRA adapters of this rank (B = 0)")
    p.add_argument("--lora-alpha", type=float, help="alpha of the fresh adapters (default 2 x rank)")
    p.add_argument("--lora-targets", help="comma-separated projections for fresh adapters (default all: "
                                          "q,k,v,o,gate,up,down)")
    p.add_argument("--reward-head", help="linear head file (.safetensors or .npz: one [1, D] '*weight' or [D, 1] "
                                         "'*kernel' tensor, optional '*bias'); default: N(0, 0.02) from --seed, "
                                         "zero bias")
    p.add_argument("--tokenizer", default="auto", help="'auto' (the checkpoint's tokenizer.json, else 'byte'), "
                                                       "'byte', or a tokenizer.json path")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="compute dtype of the run")
    p.add_argument("--param-dtype", choices=("float32", "bfloat16"), default="float32",
                   help="dtype the weights are stored and trained in")
    p.add_argument("--seed", type=seed, default=0, help="seed of the random reward head / fresh adapters")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_cmd_llava)
