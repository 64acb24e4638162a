"""The `rmjax` command line. Each command is a thin layer over library code in the other packages.

Bad input (a `rmjax.errors.UserError`) prints one line, `rmjax: error: ...`, on stderr and exits
with code 2; stdout carries only the command's result (JSON where a program would read it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from rmjax.errors import EXIT_USER_ERROR, UserError


def _cmd_data_inspect(args: argparse.Namespace) -> int:
    from data_pipeline.rlds import ReaderConfig
    from data_pipeline.summary import summarize

    cfg = ReaderConfig(data_dir=args.data_dir, split=args.split, image_key=args.image_key, on_bad=args.on_bad)
    summary = summarize(cfg, progress=not args.no_progress and sys.stderr.isatty())
    json.dump(summary, sys.stdout, indent=None if args.compact else 2)
    sys.stdout.write("\n")
    return 0


def _make_sampler_factory(cfg):
    """stats -> Sampler for a PrefsConfig: the random sampler, or a policy run (plain or Gaussian)."""
    from rmjax.samplers import GaussianSampler, RandomSampler

    def make(stats):
        if cfg.policy == "random" or cfg.sampler == "random":
            base = RandomSampler(stats)
        else:
            from rmjax.policy_io import load_policy

            base = load_policy(cfg.policy)
        return GaussianSampler(base, num_base=cfg.gaussian_base) if cfg.sampler == "gaussian" else base

    return make


def _cmd_prefs_generate(args: argparse.Namespace) -> int:
    from data_pipeline.generate import PrefsConfig, generate

    process_index, num_processes = args.process_id, args.num_processes
    if args.distributed:
        import jax

        jax.distributed.initialize()
        process_index, num_processes = jax.process_index(), jax.process_count()
    cfg = PrefsConfig(data_dir=args.data_dir, policy=args.policy, split=args.split, image_key=args.image_key,
                      on_bad=args.on_bad, sampler=args.sampler, n=args.n, k=args.k, temperature=args.temperature,
                      gaussian_base=args.gaussian_base, seed=args.seed, groups_per_shard=args.groups_per_shard,
                      batch_size=args.batch_size, kmeans_iters=args.kmeans_iters, num_processes=num_processes)
    manifest = generate(cfg, args.out, process_index, _make_sampler_factory(cfg),
                        progress=not args.no_progress and sys.stderr.isatty())
    shards = manifest["shards"]
    print(json.dumps({"out": args.out, "process": process_index, "shards": len(shards),
                      "groups": sum(s["groups"] for s in shards),
                      "comparisons": sum(s["comparisons"] for s in shards), "complete": manifest["complete"]}))
    return 0


def _cmd_prefs_inspect(args: argparse.Namespace) -> int:
    from data_pipeline.generate import summarize_prefs

    print(json.dumps(summarize_prefs(args.out), indent=2))
    return 0


def _add_prefs(groups) -> None:
    prefs = groups.add_parser("prefs", help="generate and inspect synthetic preference groups",
                              description="Synthetic action comparisons: N policy samples per state, clustered "
                                          "to K, labelled by NRMSE to the expert action.")
    cmds = prefs.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    gen = cmds.add_parser(
        "generate", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="write preference shards (resumable: rerun the same command after an interruption)",
        description=(
            "For every (s, a*, I) tuple of a split: draw N actions from the sampler, cluster them to K "
            "(k-means++ on normalized actions, each representative a real sample, no duplicates), label each "
            "by NRMSE to a*, and write groups to ArrayRecord shards with a manifest. Each process writes its "
            "own shards. Rerunning the same command resumes; a different config in OUT is an error (exit 2)."))
    gen.add_argument("--data-dir", required=True, help="Bridge-format RLDS dataset folder")
    gen.add_argument("--policy", required=True,
                     help="policy run directory (from 'rmjax policy train'), or 'random' for uniform action tokens")
    gen.add_argument("--out", required=True, help="output folder for config, manifests and shards")
    gen.add_argument("--sampler", choices=("policy", "gaussian", "random"), default="policy",
                     help="candidates: policy samples at --temperature; a Gaussian fitted on --gaussian-base policy "
                          "samples; or uniform random tokens")
    gen.add_argument("--n", type=int, default=64, help="samples drawn per state (N)")
    gen.add_argument("--k", type=int, default=8, help="representatives kept per state (K), C(K,2) comparisons")
    gen.add_argument("--temperature", type=float, default=1.0, help="policy sampling temperature (0 = greedy)")
    gen.add_argument("--gaussian-base", type=int, default=4, help="policy samples the Gaussian is fitted on")
    gen.add_argument("--seed", type=int, default=0, help="seed for the data order and all sampling")
    gen.add_argument("--split", default="train", help="dataset split")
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


def _cmd_sweep_scaling(args: argparse.Namespace) -> int:
    from experiments.scaling_law import SweepConfig, main_sweep
    from rmjax.samplers import GaussianSampler, RandomSampler

    cfg = SweepConfig(data_dir=os.path.abspath(args.data_dir), policies=tuple(os.path.abspath(p) for p in args.policy),
                      samplers=tuple(s.strip() for s in args.samplers.split(",") if s.strip()), tuples=args.tuples,
                      max_samples=args.max_samples, temperature=args.temperature, gaussian_base=args.gaussian_base,
                      chunk=args.chunk, batch=args.batch, bootstrap=args.bootstrap, seed=args.seed, split=args.split)

    def make_sampler(name, policy, stats):
        if name == "random":
            return RandomSampler(stats)
        from rmjax.policy_io import load_policy

        base = load_policy(policy)
        return GaussianSampler(base, num_base=cfg.gaussian_base) if name == "gaussian" else base

    image_size = lambda sampler: getattr(getattr(sampler, "base", sampler), "image_size", None)
    payload = main_sweep(cfg, args.out, make_sampler, image_size, progress=not args.no_progress and sys.stderr.isatty())
    summary = {label: {"b": r["fit"]["b"], "r2": r["fit"]["r2"], "nrmse_k1": r["nrmse"][0], "nrmse_max": r["nrmse"][-1]}
               for label, r in payload["samplers"].items()}
    print(json.dumps({"out": args.out, "tuples": payload["tuples"], "curves": summary}))
    return 0


def _add_sweep(groups) -> None:
    sweep = groups.add_parser("sweep", help="scaling-law sweeps", description="Scaling-law sweeps with power-law fits.")
    cmds = sweep.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    sc = cmds.add_parser(
        "scaling", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="oracle best-of-k action error vs samples k, with power-law fits",
        description=(
            "For each tuple and sampler draw up to --max-samples actions; report the oracle best-of-k NRMSE on "
            "k = 1, 2, 4, ..., max (nested prefixes of one sample set: monotone curves) with 95%% bootstrap "
            "intervals over tuples, and fit log e = log a + b log k. Writes OUT/scaling.json, scaling.png, "
            "report.md and config.json."))
    sc.add_argument("--data-dir", required=True, help="Bridge-format RLDS dataset folder")
    sc.add_argument("--policy", action="append", default=[],
                    help="policy run directory; repeat for several policies (the cross-policy figure)")
    sc.add_argument("--samplers", default="random,policy,gaussian",
                    help="comma-separated: random (uniform tokens), policy (samples at --temperature), gaussian "
                         "(fitted on --gaussian-base policy samples)")
    sc.add_argument("--tuples", type=int, default=1000, help="tuples, spread over episodes")
    sc.add_argument("--max-samples", type=int, default=10000, help="largest k")
    sc.add_argument("--temperature", type=float, default=1.0, help="policy sampling temperature")
    sc.add_argument("--gaussian-base", type=int, default=4, help="policy samples the Gaussian is fitted on")
    sc.add_argument("--chunk", type=int, default=1000, help="samples per device call (memory bound)")
    sc.add_argument("--batch", type=int, default=50, help="tuples per device call")
    sc.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples for the intervals")
    sc.add_argument("--seed", type=int, default=0, help="seed for tuple choice and sampling")
    sc.add_argument("--split", default="train", help="dataset split")
    sc.add_argument("--out", required=True, help="output folder")
    sc.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    sc.set_defaults(func=_cmd_sweep_scaling)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rmjax",
        description="Train and evaluate action verifiers for robot VLA policies (RoboMonkey method) in JAX.",
        epilog="Run 'rmjax COMMAND --help' for a command's flags. Exit codes: 0 ok, 2 bad input.")
    groups = parser.add_subparsers(dest="group", metavar="COMMAND", required=True)

    data = groups.add_parser("data", help="read and check Bridge-format RLDS datasets",
                             description="Read and check Bridge-format RLDS datasets (tensorflow-datasets).")
    data_cmds = data.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    inspect = data_cmds.add_parser(
        "inspect", help="validate a split and print its summary as JSON",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description=(
            "Validate every episode of a split against the Bridge RLDS schema and print one JSON "
            "object on stdout: episodes, steps, distinct instructions, image keys and shape, action "
            "statistics (q01, q99, mean, std, min, max per dim) and what was skipped."))
    inspect.add_argument("data_dir", metavar="DATA_DIR",
                         help="tfds dataset folder: the version folder (…/bridge_dataset/1.0.0) or a folder "
                              "above it that holds exactly one dataset")
    inspect.add_argument("--split", default="train", help="split to read, e.g. train or val")
    inspect.add_argument("--on-bad", choices=("error", "skip"), default="error",
                         help="on a malformed episode: stop with exit code 2 and one line naming split, "
                              "episode, step and feature (error), or leave the episode out and count it (skip)")
    inspect.add_argument("--image-key", default="image_0", help="observation key of the primary camera")
    inspect.add_argument("--compact", action="store_true", help="print the JSON on one line")
    inspect.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    inspect.set_defaults(func=_cmd_data_inspect)
    _add_prefs(groups)
    _add_sweep(groups)
    from experiments import policy_cli, verifier_cli

    policy_cli.register(groups)
    verifier_cli.register(groups)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"rmjax: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
