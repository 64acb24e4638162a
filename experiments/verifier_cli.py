"""`rmjax verifier train`: the VLM verifier on grouped comparisons, through `rmjax.train.fit`."""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.help_format import HelpFormatter
from rmjax import config as config_lib
from rmjax.errors import ConfigError


def split_overrides(items: list[str]) -> tuple[list[str], list[str]]:
    """`--set` items -> (train-config overrides, model-config overrides without the `model.` prefix)."""
    train, model = [], []
    for item in items:
        (model if item.startswith("model.") else train).append(item[len("model."):] if item.startswith("model.") else item)
    return train, model


def verifier_task(model_cfg, seed: int):
    """The `rmjax.train.Task` of a verifier config: build, forward over prompt arrays, host prepare."""
    import numpy as np

    from rmjax.models.lora import trainable_filter
    from rmjax.models.verifier import KeySequence, Verifier, prompt_builder
    from rmjax.prompt import PromptBatch
    from rmjax.train import Task

    builder = prompt_builder(model_cfg.tokenizer, model_cfg.vocab_size)
    suffix = builder.suffix_ids
    image_index = builder.image_index

    def prepare(batch: dict) -> dict:
        prompt = builder(batch["instruction"])
        return {"image": batch["image"], "prefix_ids": prompt.prefix_ids, "prefix_mask": prompt.prefix_mask,
                "action_tokens": batch["action_tokens"], "nrmse": batch["nrmse"], "valid": batch["valid"]}

    def forward(model, b):
        prompt = PromptBatch(prefix_ids=b["prefix_ids"], prefix_mask=b["prefix_mask"], suffix_ids=np.asarray(suffix),
                             image_index=image_index)
        return model(b["image"], prompt, b["action_tokens"])

    return Task(build_model=lambda rngs: Verifier(model_cfg, rngs=KeySequence(seed)), forward=forward,
                prepare=prepare, trainable=trainable_filter(model_cfg.lora))


def attention_note(model_cfg, device_kind: str) -> str | None:
    """A note for a run about to train with the einsum attention on an NVIDIA GPU (`device_kind`:
    `jax.devices()[0].device_kind`), where cuDNN's flash attention computes the same function
    faster (measured on an H100, BENCHMARKS.md); None where there is nothing to say (another
    device, another attention, or fp32, which cuDNN's flash attention does not take)."""
    if "nvidia" not in device_kind.lower() or model_cfg.attention != "einsum" or model_cfg.dtype != "bfloat16":
        return None
    return ("rmjax: note: model.attention is einsum on a GPU; --set model.attention=cudnn computes the same function "
            "with cuDNN's flash attention, 12-21% less time a grouped training step on an H100 (BENCHMARKS.md)")


INIT_HINT = ("; --init restores every parameter, adapters included, into the model that its config and the --set "
             "model.* overrides build, so the overrides must keep its shapes (LoRA adapters are added when "
             "converting: 'rmjax convert llava ... --lora-rank R')")


def _cmd_train(args: argparse.Namespace) -> int:
    import jax

    from data_pipeline import shards
    from data_pipeline.loader import LoaderConfig, load_stats, make_loader
    from rmjax.models.verifier import verifier_preset
    from rmjax.train import TrainConfig, fit, resolved

    train_items, model_items = split_overrides(args.set)
    cfg = config_lib.apply_overrides(TrainConfig(), train_items)
    if bool(args.config) == bool(args.init):
        raise ConfigError("give exactly one of --config PRESET (random weights) and --init RUN (pretrained weights)")
    if args.init:
        from rmjax.models.verifier import VerifierConfig
        from rmjax.train import read_run_config

        base = VerifierConfig.from_dict(read_run_config(args.init)["model"])
    else:
        base = verifier_preset(args.config)
    model_cfg = config_lib.apply_overrides(base, model_items, prefix="model.")
    size = (model_cfg.vit.image_size, model_cfg.vit.image_size)
    if cfg.groups_per_batch % jax.process_count():
        raise ConfigError(f"groups_per_batch {cfg.groups_per_batch} must divide over {jax.process_count()} processes")
    local = cfg.groups_per_batch // jax.process_count()
    loader = LoaderConfig(os.path.abspath(args.prefs), groups_per_batch=local, image_size=size,
                          vocab_size=model_cfg.vocab_size, seed=cfg.seed, num_epochs=None)
    eval_loader = (LoaderConfig(os.path.abspath(args.eval_prefs), groups_per_batch=local, image_size=size,
                                vocab_size=model_cfg.vocab_size, shuffle=False, num_epochs=1,
                                drop_remainder=False, pad_last=True, stats_dir=loader.prefs_dir)
                   if args.eval_prefs else None)
    for flag, checked in (("--prefs", loader), ("--eval-prefs", eval_loader)):
        if checked is not None:  # a missing or incomplete folder is refused before RUN is written
            try:
                make_loader(checked)
            except ConfigError as e:
                raise ConfigError(f"{flag}: {e}") from None
    groups = sum(e.get("groups", 0) for m in shards.all_manifests(loader.prefs_dir) for e in m["shards"])
    if cfg.groups_per_batch > groups:  # allowed (a small data-scaling subset on many devices), but said
        print(f"rmjax: note: groups_per_batch {cfg.groups_per_batch} is more than the {groups} groups in --prefs: "
              f"every batch repeats groups", file=sys.stderr)
    note = attention_note(model_cfg, jax.devices()[0].device_kind)
    if note:
        print(note, file=sys.stderr)
    from rmjax.train import check_checkpoint_fits, checkpoint_steps

    # A new run's --init is refused here, before RUN is written, rather than by fit's restore; a
    # resumed run restores its own checkpoints and never reads --init's (they may be gone by now).
    if args.init and not checkpoint_steps(args.run):
        from flax import nnx

        from rmjax.models.verifier import abstract_verifier

        check_checkpoint_fits(args.init, nnx.state(abstract_verifier(model_cfg)).to_pure_dict(),
                              f"--init run {args.init!r}", INIT_HINT)
    task = verifier_task(model_cfg, cfg.seed)
    last = fit(task, cfg, args.run, resolved(cfg, model=model_cfg, loader=loader, eval_loader=eval_loader,
                                              preset=args.config, init_from=os.path.abspath(args.init) if args.init else None,
                                              action_stats=load_stats(loader.prefs_dir).to_dict()),
               lambda: iter(make_loader(loader)),
               (lambda: iter(make_loader(eval_loader))) if eval_loader else None,
               progress=not args.no_progress and sys.stderr.isatty(),
               init_from=os.path.abspath(args.init) if args.init else None)
    print(json.dumps({"run": args.run, **last}))
    return 0


def register(groups) -> None:
    verifier = groups.add_parser("verifier", help="train the VLM action verifier",
                                 description="The reward model R(a, s, I): ViT -> projector -> LLaMA-style decoder -> "
                                             "scalar head, trained on grouped comparisons.")
    cmds = verifier.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    tr = cmds.add_parser(
        "train", formatter_class=HelpFormatter,
        help="train on preference shards (resumable: rerun the same command)",
        description=(
            "Train with the grouped margin Bradley-Terry loss on the groups of --prefs, on a (data, fsdp, tensor) "
            "mesh over every visible device. The resolved config is saved in RUN/config.json; rerunning the same "
            "command resumes from RUN's last checkpoint at the exact next batch; a different config in RUN is an "
            "error (exit 2). SIGTERM saves a checkpoint and exits 0. Metrics: RUN/metrics.jsonl and TensorBoard "
            "event files in RUN/tensorboard."))
    tr.add_argument("--config", choices=("tiny", "small", "1b", "llava-7b"),
                    help="model preset, random initial weights: tiny (CPU tests), small, 1b (1.1B parameters, "
                         "LLaMA-like) or llava-7b (LLaVA-1.5-7B's shapes); or give --init")
    tr.add_argument("--init", metavar="RUN",
                    help="start from the model and weights of RUN's newest checkpoint (a run of 'rmjax convert llava' "
                         "or an earlier training run): its model config, a fresh optimizer and step count; --set "
                         "model.* may change how it computes (dtype, attention), not its parameters' shapes (LoRA "
                         "adapters are added when converting)")
    tr.add_argument("--prefs", required=True, help="preference folder from 'rmjax prefs generate'")
    tr.add_argument("--run", required=True, help="run directory (created, or resumed)")
    tr.add_argument("--eval-prefs", help="held-out preference folder for pairwise accuracy")
    tr.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. steps=2000, optim.lr=1e-4, alpha=0, loss=regression, "
                         "mesh.fsdp=2, model.lora.rank=8, model.dtype=bfloat16 (repeatable)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    tr.set_defaults(func=_cmd_train)
