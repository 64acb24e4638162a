"""The `rmjax` command line. Each command is a thin layer over library code in the other packages.

Bad input (a `rmjax.errors.UserError`, or an `OSError` on a path given: read-only, a file where a
folder belongs) prints one line, `rmjax: error: ...`, on stderr and exits with code 2; stdout
carries only the command's result (JSON where a program would read it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.help_format import HelpFormatter
from rmjax.errors import EXIT_USER_ERROR, UserError


def _cmd_data_inspect(args: argparse.Namespace) -> int:
    from data_pipeline.rlds import ReaderConfig
    from data_pipeline.summary import summarize

    cfg = ReaderConfig(data_dir=args.data_dir, split=args.split, image_key=args.image_key, on_bad=args.on_bad)
    summary = summarize(cfg, progress=not args.no_progress and sys.stderr.isatty())
    json.dump(summary, sys.stdout, indent=None if args.compact else 2)
    sys.stdout.write("\n")
    return 0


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
        formatter_class=HelpFormatter,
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
    from experiments import convert_cli, eval_cli, policy_cli, prefs_cli, report_cli, sim_cli, sweep_cli, verifier_cli

    for module in (sim_cli, policy_cli, prefs_cli, verifier_cli, eval_cli, sweep_cli, report_cli, convert_cli):
        module.register(groups)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rmjax import compile_cache

    args = build_parser().parse_args(argv)
    compile_cache.enable()
    try:
        return args.func(args)
    except UserError as e:
        print(f"rmjax: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except BrokenPipeError:  # `rmjax ... | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as e:  # a path the user gave that cannot be read or written: read-only, a file, missing
        where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
        print(f"rmjax: error: {e.strerror or e}{': ' + where if where else ''} (check the paths given and their "
              f"permissions)", file=sys.stderr)
        return EXIT_USER_ERROR
    except Exception as e:  # noqa: BLE001 -- (last) out of memory: the settings do not fit this machine
        # Only an allocator's: absl and TensorStore also say RESOURCE_EXHAUSTED for a full disk or
        # too many open files, which keep their traceback.
        if not (isinstance(e, MemoryError) or "out of memory" in str(e).lower()):
            raise
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:300]
        print(f"rmjax: error: out of memory ({first}); lower the batch or the model size (verifier train: "
              f"--set groups_per_batch=N or --set model.remat=true; prefs generate: --batch-size N)", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
