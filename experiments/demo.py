"""`make demo`: the whole rmjax flow on the embedded default, on a CPU, in about ten minutes.

    sim demos (4 tasks) -> base policy -> preferences -> tiny verifier -> scaling sweep
        -> verifier report -> closed-loop evaluation -> runs/demo/index.md

Each stage is one `rmjax` command (the same a user types; `index.md` lists them) run in this process,
so compiled programs are shared between stages, and JAX's persistent compilation cache keeps them
for the next run. A stage whose outputs are complete is skipped, so an interrupted demo resumes where
it stopped. The real Bridge V2 debug episodes are validated first when `../shared` holds them.
Outputs: `runs/demo/` (or `--out`), one folder per stage, `index.md` linking every report and plot
with the headline numbers, and `demo.json` with the same numbers and each stage's wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from experiments import cli
from experiments.provenance import provenance, provenance_markdown
from rmjax.errors import EXIT_USER_ERROR
from rmjax.fileio import atomic_write_json, atomic_write_text, read_json_lines

HERE = os.path.dirname(os.path.abspath(__file__))
DEBUG_SET = os.path.normpath(os.path.join(HERE, "..", "..", "shared", "data", "bridge_debug", "bridge_dataset", "1.0.0"))
# Every selector of `rmjax eval sim` costs a compile and a closed loop per task on a CPU; the demo keeps
# the baseline, RoboMonkey and the bound the simulator gives. BENCHMARKS.md has the run with all of them.
SELECTORS = "greedy,robomonkey,sim-oracle"
# Two of the four tasks (a flat target and a stack): each task is a compile per selector on a CPU, and
# the demo's ten minutes do not hold four. BENCHMARKS.md has the run on all four.
EVAL_TASKS = "put_carrot_on_plate,stack_green_block_on_yellow_block"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """The demo's scale: small enough for a 2-core CPU; README.md lists the full-scale settings beside."""

    episodes: int = 6  # successful expert demos per task (train); 4 tasks
    heldout_episodes: int = 2  # per task, from the same rollouts, split "val": held-out preferences
    policy_steps: int = 300
    prefs_n: int = 16  # policy samples per state
    prefs_k: int = 4  # kept after k-means: C(4, 2) = 6 comparisons per state
    verifier_steps: int = 100
    sweep_tuples: int = 64
    sweep_samples: int = 256
    report_max_k: int = 16
    report_groups: int = 96
    eval_envs: int = 8
    eval_candidates: int = 4  # K̂: the sim oracle steps envs x K̂ env copies each control step
    seed: int = 0


def stages(cfg: DemoConfig, out: str) -> list[tuple[str, list[str], str]]:
    """(name, rmjax argv, file that exists once the stage is complete), in order."""
    p = lambda *parts: os.path.join(out, *parts)  # noqa: E731
    return [
        ("bridge", ["data", "inspect", DEBUG_SET, "--compact", "--no-progress"], p("bridge", "summary.json")),
        ("demos", ["sim", "demos", "--task", "all", "--episodes", str(cfg.episodes),
                   "--val-episodes", str(cfg.heldout_episodes), "--seed", str(cfg.seed),
                   "--batch-size", str(cfg.episodes + cfg.heldout_episodes), "--out", p("demos"), "--no-progress"],
         p("demos", "bridge_dataset", "1.0.0", "dataset_info.json")),
        ("policy", ["policy", "train", "--data-dir", p("demos"), "--out", p("policy"), "--config", "tiny",
                    "--steps", str(cfg.policy_steps), "--batch-size", "32", "--lr", "1e-3", "--no-progress"],
         p("policy", "loss.png")),
        ("prefs", ["prefs", "generate", "--data-dir", p("demos"), "--policy", p("policy"), "--n", str(cfg.prefs_n),
                   "--k", str(cfg.prefs_k), "--batch-size", "64", "--seed", str(cfg.seed), "--out", p("prefs"),
                   "--no-progress"], p("prefs", "manifest-p00000-of-00001.json")),
        ("heldout_prefs", ["prefs", "generate", "--data-dir", p("demos"), "--split", "val", "--policy", p("policy"),
                           "--n", str(cfg.prefs_n), "--k", str(cfg.prefs_k), "--batch-size", "64",
                           "--seed", str(cfg.seed + 1), "--out", p("heldout_prefs"), "--no-progress"],
         p("heldout_prefs", "manifest-p00000-of-00001.json")),
        # Out of distribution for everything trained here: real Bridge V2 images, instructions and actions.
        ("ood_prefs", ["prefs", "generate", "--data-dir", DEBUG_SET, "--split", "val", "--policy", p("policy"),
                       "--n", str(cfg.prefs_n), "--k", str(cfg.prefs_k), "--batch-size", "64",
                       "--seed", str(cfg.seed + 2), "--out", p("ood_prefs"), "--no-progress"],
         p("ood_prefs", "manifest-p00000-of-00001.json")),
        ("verifier", ["verifier", "train", "--config", "tiny", "--prefs", p("prefs"), "--run", p("verifier"),
                      "--eval-prefs", p("heldout_prefs"), "--set", f"steps={cfg.verifier_steps}",
                      "--set", "optim.lr=1e-3", "--set", "log_every=50", "--set", f"eval_every={cfg.verifier_steps}",
                      "--set", f"checkpoint_every={cfg.verifier_steps}", "--no-progress"],
         p("verifier", "metrics.jsonl")),
        ("scaling", ["sweep", "scaling", "--data-dir", p("demos"), "--policy", p("policy"),
                     "--tuples", str(cfg.sweep_tuples), "--max-samples", str(cfg.sweep_samples),
                     "--chunk", str(cfg.sweep_samples), "--batch", "16", "--out", p("scaling"), "--no-progress"],
         p("scaling", "report.md")),
        ("report", ["report", "verifier", "--prefs", p("heldout_prefs"), "--prefs-ood", p("ood_prefs"),
                    "--verifier", p("verifier"), "--policy", p("policy"), "--max-k", str(cfg.report_max_k),
                    "--max-groups", str(cfg.report_groups), "--no-progress", "--out", p("report")],
         p("report", "report.md")),
        ("eval", ["eval", "sim", "--task", EVAL_TASKS, "--policy", p("policy"), "--verifier", p("verifier"),
                  "--selectors", SELECTORS, "--envs", str(cfg.eval_envs), "--k-candidates", str(cfg.eval_candidates),
                  "--seed", str(cfg.seed), "--out", p("eval")], p("eval", "report.md")),
    ]


def _bridge_stage(argv: list[str], out: str) -> int:
    """`rmjax data inspect` prints its summary; the demo keeps it as a file."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    if rc == 0:
        atomic_write_text(os.path.join(out, "bridge", "summary.json"), buf.getvalue())
    return rc


def headline(out: str) -> dict:
    """The numbers index.md states, read back from each stage's own outputs."""
    def load(*parts):
        path = os.path.join(out, *parts)
        return json.load(open(path)) if os.path.exists(path) else None

    h: dict = {}
    if (s := load("bridge", "summary.json")):
        h["bridge_debug"] = {"episodes": s["episodes"], "steps": s["steps"]}
    if (m := load("prefs", "manifest-p00000-of-00001.json")):
        h["train_comparisons"] = sum(e["comparisons"] for e in m["shards"])
    if (rows := read_json_lines(os.path.join(out, "verifier", "metrics.jsonl"))):
        evals = [r for r in rows if any(k.startswith("eval") for k in r)]
        if evals:
            h["verifier_heldout"] = {k: v for k, v in evals[-1].items() if k.startswith("eval") or k == "step"}
    if (s := load("scaling", "scaling.json")):
        h["scaling_b"] = {label: r["fit"]["b"] for label, r in s["samplers"].items()}
    if (r := load("report", "report.json")):
        v = r["verifiers"][0]
        h["verifier_report"] = {}
        for split, body in r["splits"].items():
            sel = body["selection"]
            h["verifier_report"][split] = {
                "pairwise_accuracy": v[split]["accuracy"], "roc_auc": v[split]["roc_auc"],
                f"nrmse_at_k{sel['k'][-1]}": {name: round(c["mean"][-1], 4) for name, c in sel["selectors"].items()}}
    if (e := load("eval", "metrics.json")):
        names = list(next(iter(e.values())))
        h["closed_loop_success"] = {n: sum(per[n]["successes"] for per in e.values()) /
                                    sum(per[n]["episodes"] for per in e.values()) for n in names}
    return h


def index(out: str, cfg: DemoConfig, times: dict, numbers: dict, commands: list[tuple[str, list[str]]]) -> str:
    links = {"bridge": "bridge/summary.json", "policy": "policy/loss.png", "prefs": "prefs/config.json",
             "verifier": "verifier/metrics.jsonl", "scaling": "scaling/report.md", "report": "report/report.md",
             "eval": "eval/report.md"}
    lines = ["# rmjax demo", "", "The whole flow on the embedded default (sim_mjx demos of all four tasks), on this "
             "machine's CPU. Each stage is the `rmjax` command below; rerunning `make demo` skips finished stages.", "",
             "## Headline numbers", "", "```json", json.dumps(numbers, indent=2), "```", "",
             "## Stages", "", "| stage | wall s | output | command |", "| --- | --- | --- | --- |"]
    for name, argv in commands:
        link = f"[{links[name]}]({links[name]})" if name in links else f"`{name}/`"
        lines.append(f"| {name} | {times.get(name, 'skipped')} | {link} | `rmjax {' '.join(argv)}` |")
    lines += ["", "Plots: ![loss](policy/loss.png) ![scaling](scaling/scaling.png) ![selection](report/selection.png) "
              "![success](eval/success.png)", "",
              provenance_markdown(provenance(), heading="## How this was produced"),
              f"Demo config: `{json.dumps(dataclasses.asdict(cfg))}`"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=os.path.join("runs", "demo"), help="output folder")
    parser.add_argument("--only", help="comma-separated stage names to run (default: all)")
    args = parser.parse_args(argv)
    cfg = DemoConfig()
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    atomic_write_json(os.path.join(out, "config.json"), dataclasses.asdict(cfg))
    todo = stages(cfg, out)
    if not os.path.isfile(os.path.join(os.path.abspath(DEBUG_SET), "dataset_info.json")):
        print(f"demo: the Bridge V2 debug set is not at {DEBUG_SET}; skipping its validation", file=sys.stderr)
        todo = [s for s in todo if s[0] not in ("bridge", "ood_prefs")]
        todo = [(n, [a for a in argv if a != "--prefs-ood" and not a.endswith("ood_prefs")], d) for n, argv, d in todo]
    only = set(args.only.split(",")) if args.only else None
    times_path = os.path.join(out, "times.json")
    times = json.load(open(times_path)) if os.path.exists(times_path) else {}
    for name, stage_argv, done in todo:
        if (only and name not in only) or (name in times and os.path.exists(done)):
            continue  # finished in an earlier run (a stage is recorded in times.json only once it exits 0)
        print(f"demo: {name}: rmjax {' '.join(stage_argv)}", file=sys.stderr, flush=True)
        start = time.perf_counter()
        rc = _bridge_stage(stage_argv, out) if name == "bridge" else cli.main(stage_argv)
        if rc != 0:
            print(f"demo: stage {name} failed (exit {rc}); fix it and rerun `make demo` to resume", file=sys.stderr)
            return rc if rc == EXIT_USER_ERROR else 1
        times[name] = round(time.perf_counter() - start, 1)
        atomic_write_json(times_path, times)
    numbers = headline(out)
    atomic_write_json(os.path.join(out, "demo.json"), {"config": dataclasses.asdict(cfg), "stage_seconds": times,
                                                       "headline": numbers})
    text = index(out, cfg, times, numbers, [(n, a) for n, a, _ in todo])
    atomic_write_text(os.path.join(out, "index.md"), text)
    print(json.dumps({"index": os.path.join(out, "index.md"), "total_s": round(sum(times.values()), 1), **numbers}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
