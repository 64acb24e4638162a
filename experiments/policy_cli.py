"""`rmjax policy ...`: training the base policy. `register(groups)` adds the commands to the CLI."""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.help_format import HelpFormatter, positive_int, seed
from rmjax.models.policy import PRESETS

_HELP = HelpFormatter


def _cmd_policy_train(args: argparse.Namespace) -> int:
    from data_pipeline.bc_batches import bc_batches
    from data_pipeline.rlds import ReaderConfig, SkipCounter
    from data_pipeline.stats import load_or_compute_stats
    from rmjax.models.policy import preset
    from rmjax.policy_train import TrainConfig, train

    policy = preset(args.config, image_size=args.image_size)
    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                      checkpoint_every=args.checkpoint_every, log_every=args.log_every)
    reader = ReaderConfig(data_dir=os.path.abspath(args.data_dir), split=args.split, image_key=args.image_key,
                          image_size=(args.image_size, args.image_size), on_bad=args.on_bad, seed=args.seed)
    data = {"data_dir": reader.data_dir, "split": reader.split, "image_key": reader.image_key,
            "on_bad": reader.on_bad, "seed": reader.seed, "shuffle_buffer": args.shuffle_buffer}
    # Validate the run directory before the statistics pass writes its cache into it.
    from rmjax.policy_train import check_run_dir, resolved_config

    check_run_dir(os.path.abspath(args.out), resolved_config(policy, cfg, data))
    stats = load_or_compute_stats(reader, cache_dir=args.out)
    skips = SkipCounter()

    def batches(start_step: int):
        # A resumed run reseeds its stream by the step it resumes from rather than replaying it.
        import dataclasses

        return bc_batches(dataclasses.replace(reader, seed=reader.seed + 7919 * start_step), stats,
                          cfg.batch_size, policy.max_instruction_len, args.shuffle_buffer, skips)

    summary = train(args.out, policy, cfg, batches, stats, data=data,
                    progress=not args.no_progress and sys.stderr.isatty())
    summary["skipped_episodes"] = skips.episodes
    print(json.dumps(summary))
    return 0


def register(groups) -> None:
    """Add the `policy` command group to the top-level subparsers of `experiments.cli`."""
    policy = groups.add_parser("policy", help="train the base (reference) policy",
                               description="The base policy that candidate actions are sampled from.")
    cmds = policy.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    tr = cmds.add_parser(
        "train", help="behavior-clone the base policy on an RLDS dataset", formatter_class=_HELP,
        description=("Behavior-clone the base policy (image + instruction -> 7 action bins, autoregressive) "
                     "on a Bridge-format RLDS split. Writes OUT/config.json, metrics.jsonl, loss.png and "
                     "orbax checkpoints; rerunning with the same flags resumes from the latest checkpoint, "
                     "other flags on an existing OUT are an error (exit code 2). Prints one JSON line."))
    tr.add_argument("--data-dir", required=True,
                    help="tfds dataset folder (…/bridge_dataset/1.0.0 or a folder holding exactly one dataset)")
    tr.add_argument("--out", required=True, help="run directory for config, metrics, loss curve and checkpoints")
    tr.add_argument("--steps", type=int, default=2000, help="total optimizer steps (the learning-rate schedule depends on it, so a resumed run needs the same value)")
    tr.add_argument("--config", choices=sorted(PRESETS), default="small",
                    help="model preset: tiny (<1M parameters, CPU tests) or small (a few M)")
    tr.add_argument("--batch-size", type=int, default=64, help="tuples per batch")
    tr.add_argument("--lr", type=float, default=3e-4, help="peak AdamW learning rate (warm-up, then cosine)")
    tr.add_argument("--seed", type=seed, default=0, help="seed of parameter initialization and data order")
    tr.add_argument("--image-size", type=int, default=64,
                    help="images are resized to this square size; a multiple of the preset's patch size")
    tr.add_argument("--split", default="train", help="dataset split to train on")
    tr.add_argument("--image-key", default="image_0", help="observation key of the camera to use")
    tr.add_argument("--checkpoint-every", type=int, default=500, help="save a checkpoint every this many steps "
                                                                       "(and always at the end)")
    tr.add_argument("--log-every", type=int, default=10, help="write a metrics line every this many steps")
    tr.add_argument("--shuffle-buffer", type=positive_int, default=1024, help="tuples held for the seeded shuffle")
    tr.add_argument("--on-bad", choices=("error", "skip"), default="error",
                    help="on a malformed episode: stop with exit code 2 (error), or leave it out and count it (skip)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    tr.set_defaults(func=_cmd_policy_train)
