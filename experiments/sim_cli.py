"""`rmjax sim demos`: scripted-expert demonstrations from sim_mjx as Bridge-format RLDS."""

from __future__ import annotations

import argparse
import json

from experiments.help_format import HelpFormatter, seed


def _cmd_demos(args: argparse.Namespace) -> int:
    from sim_mjx.export import export_demos
    from sim_mjx.tasks import TASKS

    tasks = sorted(TASKS) if args.task == "all" else [args.task]
    path = export_demos(tasks, args.episodes, args.out, image_size=args.image_size, seed=args.seed,
                        batch_size=args.batch_size, progress=not args.no_progress, val_episodes=args.val_episodes)
    print(json.dumps({"dataset": path, "tasks": tasks, "episodes": args.episodes * len(tasks),
                      "val_episodes": args.val_episodes * len(tasks)}))
    return 0


def register(groups) -> None:
    from sim_mjx.tasks import TASKS

    sim = groups.add_parser("sim", help="simulated WidowX tabletop tasks (MuJoCo MJX)",
                            description="Vectorized MuJoCo MJX tasks modeled on SIMPLER's WidowX tasks.")
    cmds = sim.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    demos = cmds.add_parser(
        "demos", formatter_class=HelpFormatter,
        help="write scripted-expert demos as a Bridge-format RLDS dataset",
        description=(
            "Run each task's scripted expert on a batch of seeded envs and write the successful episodes "
            "(primary camera image, 7-dim end-effector state, applied 7-dim Bridge action, the task's "
            "instruction) as a tfds RLDS dataset with the Bridge schema: OUT/bridge_dataset/1.0.0, split "
            "train (and split val with --val-episodes). Read it with 'rmjax data inspect OUT'."))
    demos.add_argument("--task", required=True, choices=sorted(TASKS) + ["all"], help="task, or all four")
    demos.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    demos.add_argument("--val-episodes", type=int, default=0,
                       help="more successful episodes per task, from the same rollouts, in split 'val' (held out)")
    demos.add_argument("--out", required=True, help="output folder (must not hold a dataset already)")
    demos.add_argument("--image-size", type=int, default=64, help="camera image side in pixels")
    demos.add_argument("--seed", type=seed, default=0, help="seed of the initial states and expert noise")
    demos.add_argument("--batch-size", type=int, default=8, help="envs simulated at once")
    demos.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    demos.set_defaults(func=_cmd_demos)
