"""`rmjax prefs generate | inspect`: synthetic preference groups."""

from __future__ import annotations

import argparse
import json
import sys

from experiments.help_format import HelpFormatter, seed


def _cmd_prefs_generate(args: argparse.Namespace) -> int:
    from data_pipeline.generate import PrefsConfig, generate, pin_policy_step

    process_index, num_processes = args.process_id, args.num_processes
    if args.distributed:
        import jax

        jax.distributed.initialize()
        process_index, num_processes = jax.process_index(), jax.process_count()
    cfg = PrefsConfig(data_dir=args.data_dir, policy=args.policy, policy_step=args.policy_step, split=args.split,
                      stats_split=args.stats_split,
                      image_key=args.image_key, on_bad=args.on_bad, sampler=args.sampler, n=args.n, k=args.k, temperature=args.temperature,
                      gaussian_base=args.gaussian_base, seed=args.seed, groups_per_shard=args.groups_per_shard,
                      batch_size=args.batch_size, kmeans_iters=args.kmeans_iters, num_processes=num_processes)
    from rmjax.policy_io import make_sampler

    # The checkpoint generate pins (and a resume keeps sampling, though training went on); asked for
    # once generate has checked its inputs and pinned it, so a bad input leaves nothing behind.
    step = lambda: pin_policy_step(cfg, args.out).policy_step
    # PrefsConfig records sampler "random" whenever --policy random, so the kind alone decides.
    manifest = generate(cfg, args.out, process_index,
                        lambda stats: make_sampler(cfg.sampler, cfg.policy, stats, cfg.gaussian_base, step()),
                        progress=not args.no_progress and sys.stderr.isatty())
    shards = manifest["shards"]
    print(json.dumps({"out": args.out, "process": process_index, "shards": len(shards),
                      "groups": sum(s["groups"] for s in shards),
                      "comparisons": sum(s["comparisons"] for s in shards), "complete": manifest["complete"],
                      "skipped_episodes": manifest.get("skipped_episodes", 0),
                      "skipped_reasons": manifest.get("skipped_reasons", {})}))
    return 0


def _cmd_prefs_inspect(args: argparse.Namespace) -> int:
    from data_pipeline.generate import summarize_prefs

    print(json.dumps(summarize_prefs(args.out), indent=2))
    return 0


def register(groups) -> None:
    prefs = groups.add_parser("prefs", help="generate and inspect synthetic preference groups",
                              description="Synthetic action comparisons: N policy samples per state, clustered "
                                          "to K, labelled by NRMSE to the expert action.")
    cmds = prefs.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    gen = cmds.add_parser(
        "generate", formatter_class=HelpFormatter,
        help="write preference shards (resumable: rerun the same command after an interruption)",
        description=(
            "For every (s, a*, I) tuple of a split: draw N actions from the sampler, cluster them to K "
            "(k-means++ on normalized actions, each representative a real sample, no duplicates), label each "
            "by NRMSE to a*, and write groups to ArrayRecord shards with a manifest. Each process writes its "
            "own shards. Rerunning the same command resumes; a different config in OUT is an error (exit 2)."))
    gen.add_argument("--data-dir", required=True, help="Bridge-format RLDS dataset folder")
    gen.add_argument("--policy", required=True,
                     help="policy run directory (from 'rmjax policy train'), or 'random' for uniform action tokens")
    gen.add_argument("--policy-step", type=int, default=None,
                     help="checkpoint step of the policy run to sample (default: its latest when OUT is started; "
                          "recorded in OUT/config.json, so a resume samples the same one though training went on)")
    gen.add_argument("--out", required=True, help="output folder for config, manifests and shards")
    gen.add_argument("--sampler", choices=("policy", "gaussian", "random"), default="policy",
                     help="candidates: policy samples at --temperature; a Gaussian fitted on --gaussian-base policy "
                          "samples; or uniform random tokens")
    gen.add_argument("--n", type=int, default=64, help="samples drawn per state (N)")
    gen.add_argument("--k", type=int, default=8, help="representatives kept per state (K), C(K,2) comparisons")
    gen.add_argument("--temperature", type=float, default=1.0, help="policy sampling temperature (0 = greedy)")
    gen.add_argument("--gaussian-base", type=int, default=4, help="policy samples the Gaussian is fitted on")
    gen.add_argument("--seed", type=seed, default=0, help="seed for the data order and all sampling")
    gen.add_argument("--split", default="train", help="dataset split")
    gen.add_argument("--stats-split", default="train",
                     help="split whose action statistics (q01/q99) normalize the actions: the training split, "
                          "so held-out labels rank pairs as training ones do")
    gen.add_argument("--image-key", default="image_0", help="observation key of the primary camera")
    gen.add_argument("--on-bad", choices=("error", "skip"), default="error", help="malformed episodes: stop or skip")
    gen.add_argument("--groups-per-shard", type=int, default=1024, help="groups in one shard file")
    gen.add_argument("--batch-size", type=int, default=64, help="states sampled at once (split over local devices)")
    gen.add_argument("--kmeans-iters", type=int, default=20, help="Lloyd iterations after k-means++ seeding")
    gen.add_argument("--process-id", type=int, default=0, help="this process's index, for plain multi-process runs")
    gen.add_argument("--num-processes", type=int, default=1, help="number of processes sharing the split")
    gen.add_argument("--distributed", action="store_true",
                     help="call jax.distributed.initialize() and take process index/count from JAX")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    gen.set_defaults(func=_cmd_prefs_generate)
    ins = cmds.add_parser("inspect", help="summarize a preference folder as JSON",
                          description="Print groups, comparisons (ties excluded), k, n, shards, whether every "
                                      "process finished (complete), and NRMSE mean/min/max, from the manifests.")
    ins.add_argument("out", metavar="OUT", help="preference folder written by 'rmjax prefs generate'")
    ins.set_defaults(func=_cmd_prefs_inspect)
