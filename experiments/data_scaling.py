"""Dataset scaling: verifier quality against the number of synthetic comparisons it was trained on.

    python -m experiments.data_scaling --prefs P --heldout H --policy RUN \\
        --sizes 100,1000,10000,100000 --out OUT [--steps 100] [--sim-envs N]

For each comparison budget n, groups of P are taken in one seeded random order until their
comparisons reach n (so every smaller set is a prefix of the larger ones; a budget above what P
holds is capped, and the report says so), written as a preference folder `OUT/prefs-n/`, and a
verifier (`--config`, tiny by default) is trained on it with `rmjax verifier train` (same compute
for every size: `--steps` steps of `--groups-per-batch` groups). Each run is then measured on the
held-out groups H with the verifier report's pairwise metrics and, with `--sim-envs N`, by
closed-loop success of the RoboMonkey selector in sim_mjx (`experiments.closed_loop`; slow on a
CPU, a compile of a minute or more per task and selector), next to the greedy policy once. Both are
plotted against n on a log axis.

Rerunning the same command resumes: written subsets are kept, finished training runs are not
trained again, and points measured before (OUT/points/n.json, for the same config, subset and
held-out shards) are not measured again. Writes OUT/data_scaling.json, OUT/data_scaling.png,
OUT/report.md, OUT/config.json.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import io
import json
import os
import shutil
import sys

import numpy as np

from data_pipeline import shards
from experiments.help_format import HelpFormatter, seed
from experiments.provenance import provenance, provenance_markdown
from experiments.scaling_law import save_figure, style_axes
from rmjax.errors import EXIT_USER_ERROR, ConfigError, DataError, UserError
from rmjax.fileio import atomic_write_json, atomic_write_text, read_json, read_json_lines


@dataclasses.dataclass(frozen=True)
class DataScalingConfig:
    prefs: str  # training preference folder the subsets are drawn from
    heldout: str  # held-out preference folder for pairwise accuracy
    policy: str | None = None  # base policy run: needed for the closed loop only
    sizes: tuple[int, ...] = (100, 1000, 10000, 100000)  # comparison budgets
    steps: tuple[int, ...] = (100,)  # training steps: one value for every size, or one per size
    preset: str = "tiny"
    groups_per_batch: int = 8
    lr: float = 1e-3
    alpha: float = 0.1
    loss: str = "bt"
    seed: int = 0
    heldout_groups: int = 0  # 0: every held-out group
    delta_threshold: float = 0.1
    batch: int = 16  # held-out groups per scoring call
    sim_envs: int = 0  # 0: no closed loop
    sim_tasks: tuple[str, ...] = ("put_carrot_on_plate",)
    sim_horizon: int | None = None  # None: the task's episode length
    num_samples: int = 5  # RoboMonkey N̂
    num_candidates: int = 16  # RoboMonkey K̂
    overrides: tuple[str, ...] = ()  # extra `rmjax verifier train --set` items, e.g. model.decoder.num_layers=1

    def __post_init__(self):
        if not self.sizes or min(self.sizes) < 1:
            raise ConfigError(f"--sizes must be positive comparison counts, got {self.sizes}")
        if len(set(self.sizes)) != len(self.sizes):
            raise ConfigError(f"--sizes has repeats: {self.sizes}")
        if len(self.steps) not in (1, len(self.sizes)) or min(self.steps) < 1:
            raise ConfigError(f"--steps needs one positive value or one per size ({len(self.sizes)}), got {self.steps}")
        for name in ("sim_envs", "heldout_groups", "delta_threshold"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")
        if self.groups_per_batch < 1:
            raise ConfigError(f"--groups-per-batch must be >= 1, got {self.groups_per_batch}")
        if self.sim_horizon is not None and self.sim_horizon < 1:
            raise ConfigError(f"--sim-horizon must be >= 1, got {self.sim_horizon}")
        if self.sim_envs and not self.policy:
            raise ConfigError("the closed loop (--sim-envs) needs --policy RUN")

    def steps_for(self, i: int) -> int:
        return self.steps[0] if len(self.steps) == 1 else self.steps[i]


# ---------------------------------------------------------------------------------------------
# Subsets of a preference folder


def _group_order(prefs: str, seed: int) -> tuple[list[bytes], np.ndarray]:
    """Every record of `prefs` in one seeded random order, and each one's comparison count."""
    from data_pipeline.preferences import comparison_counts

    records = [r for p in shards.loadable_shard_paths(prefs) for r in shards.read_records(p)]
    if not records:
        raise DataError(f"{prefs!r} holds no complete preference shards (run 'rmjax prefs generate' into it)")
    order = np.random.default_rng(seed).permutation(len(records))
    records = [records[i] for i in order]
    counts = np.array([comparison_counts(g["nrmse"], g["valid"])[0] for g in map(shards.decode_group, records)])
    return records, counts


def write_subset(prefs: str, out: str, records: list[bytes], counts: np.ndarray, budget: int) -> dict:
    """The shortest prefix of `records` with >= `budget` comparisons (all of them if fewer), as a
    preference folder `out` the loader reads: one shard, its manifest, stats.json and config.json."""
    take = int(np.searchsorted(np.cumsum(counts), budget) + 1) if counts.sum() >= budget else len(records)
    chosen = records[:take]
    # What the subset is made of, so a rerun into the same OUT reuses it (and the verifier trained
    # on it) only when it is the same subset, not one of other preferences or another seed.
    h = hashlib.sha256()
    for r in chosen:
        h.update(len(r).to_bytes(8, "little") + r)
    source = {"subset_of": os.path.abspath(prefs), "records_sha256": h.hexdigest()}
    summary = {"groups": take, "comparisons": int(counts[:take].sum()), "budget": budget,
               "capped": bool(counts.sum() < budget), "records_sha256": source["records_sha256"]}
    manifest_path = shards.manifest_path(out, 0, 1)
    if os.path.exists(manifest_path):
        existing = shards.load_manifest(manifest_path)
        old = read_json(os.path.join(out, "config.json"))
        if {k: old.get(k) for k in source} != source:
            raise ConfigError(f"{out} holds a subset of {old.get('subset_of')!r} with other records than this "
                              f"command selects from {prefs!r} (other --prefs or --seed?); use a new --out")
        # A damaged shard is written again below.
        if existing.get("complete") and shards.verified_prefix(out, existing) == existing["shards"]:
            return summary
    os.makedirs(out, exist_ok=True)
    name = shards.shard_name(0, 1, 0)
    count, digest = shards.write_shard(os.path.join(out, name), chosen)
    groups = [shards.decode_group(r) for r in chosen]
    errs = np.concatenate([g["nrmse"][g["valid"]] for g in groups])
    ties = sum(int(g["valid"].sum()) * (int(g["valid"].sum()) - 1) // 2 for g in groups) - summary["comparisons"]
    shutil.copyfile(os.path.join(prefs, shards.STATS_FILE), os.path.join(out, shards.STATS_FILE))
    atomic_write_json(os.path.join(out, "config.json"), dict(read_json(os.path.join(prefs, "config.json")),
                                                            **source, comparison_budget=budget))
    shards.save_manifest(manifest_path, {
        "process_index": 0, "num_processes": 1, "complete": True,
        "shards": [{"file": name, "index": 0, "sha256": digest, "bytes": os.path.getsize(os.path.join(out, name)),
                    "groups": count,
                    "comparisons": summary["comparisons"], "ties": ties, "valid_actions": int(errs.size),
                    "nrmse_sum": float(errs.sum()), "nrmse_min": float(errs.min()), "nrmse_max": float(errs.max())}]})
    return summary


# ---------------------------------------------------------------------------------------------
# Training, measuring


def train_verifier(cfg: DataScalingConfig, prefs: str, run: str, steps: int) -> dict:
    """`rmjax verifier train` on `prefs` into `run` (resumed if it exists); returns its last
    metrics line. Bad input raises the command's UserError."""
    from experiments.cli import build_parser

    every = max(1, steps // 10)
    argv = ["verifier", "train", "--config", cfg.preset, "--prefs", prefs, "--run", run, "--no-progress"]
    for item in (f"steps={steps}", f"groups_per_batch={cfg.groups_per_batch}", f"optim.lr={cfg.lr}",
                 f"alpha={cfg.alpha}", f"loss={cfg.loss}", f"seed={cfg.seed}", f"log_every={every}",
                 f"checkpoint_every={steps}", "async_checkpoints=false", *cfg.overrides):
        argv += ["--set", item]
    args = build_parser().parse_args(argv)
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):  # the command prints its result; ours goes to stdout last
        args.func(args)
    lines = read_json_lines(os.path.join(run, "metrics.jsonl"))
    return lines[-1] if lines else {}


def closed_loop_success(cfg: DataScalingConfig, verifier: str | None, selector: str, out: str) -> dict:
    """Success of one selector over `cfg.sim_tasks` (pooled), with a 95% Wilson interval."""
    from experiments.closed_loop import EvalConfig, evaluate, wilson

    ecfg = EvalConfig(tasks=cfg.sim_tasks, policy=cfg.policy, verifier=verifier, selectors=(selector,),
                      envs=cfg.sim_envs, seed=cfg.seed, num_samples=cfg.num_samples,
                      num_candidates=cfg.num_candidates, horizon=cfg.sim_horizon)
    metrics = evaluate(ecfg, out)
    wins = sum(m[selector]["successes"] for m in metrics.values())
    n = sum(m[selector]["episodes"] for m in metrics.values())
    return {"successes": wins, "episodes": n, "success_rate": wins / n, "wilson_95": list(wilson(wins, n)),
            "per_task": {t: m[selector]["success_rate"] for t, m in metrics.items()}}


def _point_key(resolved: dict, subset: dict, steps: int, heldout_shards: list[str]) -> dict:
    """Everything a measured point depends on: the config (but the other sizes), this size's steps,
    the records of its subset, and the held-out shards (the digests their manifests record)."""
    key = {**{k: v for k, v in resolved.items() if k not in ("sizes", "steps")}, "steps": steps,
           "records_sha256": subset["records_sha256"], "heldout_shards": heldout_shards}
    return json.loads(json.dumps(key))  # as it reads back from the file (tuples become lists)


def _finished_point(path: str, key: dict, run: str) -> dict | None:
    """The point measured by an earlier run of this command, if it measured the same thing and its
    verifier's last checkpoint is still there; else None (measure it again)."""
    if not os.path.exists(path):
        return None
    saved = read_json(path, "delete it to measure the point again")
    done = os.path.isdir(os.path.join(run, "checkpoints", str(key["steps"])))
    return saved["point"] if saved.get("key") == key and done else None


def run_scaling(cfg: DataScalingConfig, out: str, progress: bool = True, command: list[str] | None = None) -> dict:
    from experiments.verifier_report import load_heldout, load_verifier
    from experiments.verifier_metrics import pairwise_report

    out = os.path.abspath(out)
    for path, what in ((cfg.prefs, "--prefs"), (cfg.heldout, "--heldout")):
        if not os.path.isdir(path):
            raise ConfigError(f"{what} folder {path!r} does not exist")
    if cfg.policy and not os.path.isdir(cfg.policy):
        raise ConfigError(f"policy run {cfg.policy!r} does not exist")
    heldout = load_heldout(cfg.heldout, cfg.heldout_groups, cfg.seed)  # bad held-out data fails before training
    heldout_shards = [s["sha256"] for m in shards.all_manifests(cfg.heldout) for s in m["shards"]]
    overlap = shards.training_overlap(cfg.prefs, cfg.heldout)
    if overlap:
        raise ConfigError(f"--heldout {cfg.heldout!r} {overlap} (--prefs): held-out accuracy would count "
                          f"training groups; generate the held-out groups apart")
    records, counts = _group_order(cfg.prefs, cfg.seed)
    os.makedirs(out, exist_ok=True)
    resolved = dataclasses.asdict(cfg)
    # config.json describes data_scaling.json: a first run saves it before its first point, a rerun
    # only once it has finished, so one refused for other settings leaves the old run's as it was.
    config_path = os.path.join(out, "config.json")
    if not os.path.exists(config_path):
        atomic_write_json(config_path, resolved)
    points = []
    baseline = None
    if cfg.sim_envs:
        baseline = closed_loop_success(cfg, None, "greedy", os.path.join(out, "sim-greedy"))
    for size in sorted(cfg.sizes):
        steps = cfg.steps_for(list(cfg.sizes).index(size))
        subset = write_subset(cfg.prefs, os.path.join(out, f"prefs-{size}"), records, counts, size)
        run = os.path.join(out, f"verifier-{size}")
        # Each point is saved when measured: a rerun after a stop (or with more --sizes) measures
        # only the points not done, which with --sim-envs is minutes of closed loop a point.
        key, saved = _point_key(resolved, subset, steps, heldout_shards), os.path.join(out, "points", f"{size}.json")
        point = _finished_point(saved, key, run)
        if point is not None:
            print(f"data_scaling: {size} comparisons: measured before ({saved})", file=sys.stderr)
            points.append(point)
            continue
        print(f"data_scaling: {size} comparisons -> {subset['groups']} groups ({subset['comparisons']} comparisons"
              f"{', capped' if subset['capped'] else ''}), {steps} steps", file=sys.stderr)
        last = train_verifier(cfg, os.path.join(out, f"prefs-{size}"), run, steps)
        verifier = load_verifier(run, f"verifier-{size}", heldout.stats, heldout.path)
        rewards = verifier.rewards(heldout, heldout.actions, cfg.batch, progress, desc=f"held-out {size}")
        point = {"size": size, **subset, "steps": steps, "run": run, "train_last": last,
                 "heldout": pairwise_report(rewards, heldout.nrmse, heldout.valid, cfg.delta_threshold, cfg.seed)}
        if cfg.sim_envs:
            point["closed_loop"] = closed_loop_success(cfg, run, "robomonkey", os.path.join(out, f"sim-{size}"))
        os.makedirs(os.path.dirname(saved), exist_ok=True)
        atomic_write_json(saved, {"key": key, "point": point})
        points.append(point)
    result = {"points": points, "heldout_groups": heldout.size, "train_groups_available": len(records),
              "train_comparisons_available": int(counts.sum()), "greedy_closed_loop": baseline,
              "provenance": provenance(resolved, command)}
    atomic_write_json(config_path, resolved)
    atomic_write_json(os.path.join(out, "data_scaling.json"), result)
    plot(result, os.path.join(out, "data_scaling.png"))
    atomic_write_text(os.path.join(out, "report.md"), report_markdown(result, cfg))
    return result


# ---------------------------------------------------------------------------------------------
# Figure, markdown, command line


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = result["points"]
    sim = all("closed_loop" in p for p in pts)
    fig, axes = plt.subplots(1, 2 if sim else 1, figsize=(11.0 if sim else 6.0, 4.2), squeeze=False)
    n = np.array([p["comparisons"] for p in pts])
    ax = axes[0][0]
    ax.plot(n, [p["heldout"]["all"]["accuracy"] for p in pts], "o-", label="all pairs")
    thr = pts[0]["heldout"]["delta_threshold"]
    ax.plot(n, [p["heldout"]["clear"]["accuracy"] for p in pts], "s--", label=f"pairs with Δ* > {thr:g}")
    ax.axhline(0.5, color="gray", linewidth=0.8, linestyle=":")
    style_axes(ax, "training comparisons", "held-out pairwise accuracy", logy=False)
    if sim:
        ax = axes[0][1]
        rate = np.array([p["closed_loop"]["success_rate"] for p in pts])
        lo, hi = np.array([p["closed_loop"]["wilson_95"] for p in pts]).T
        ax.errorbar(n, rate, yerr=[rate - lo, hi - rate], fmt="o-", capsize=3, label="RoboMonkey")
        if result.get("greedy_closed_loop"):
            ax.axhline(result["greedy_closed_loop"]["success_rate"], color="C1", linestyle="--", label="greedy")
        ax.set_ylim(0, 1)
        style_axes(ax, "training comparisons", "closed-loop success (95% Wilson)", logy=False)
    save_figure(fig, path)


def report_markdown(result: dict, cfg: DataScalingConfig) -> str:
    f = lambda x: "n/a" if x is None or not np.isfinite(x) else f"{x:.3f}"  # noqa: E731
    sim = all("closed_loop" in p for p in result["points"])
    lines = ["# Dataset scaling of the verifier", "",
             f"Training groups from `{cfg.prefs}` ({result['train_groups_available']} groups, "
             f"{result['train_comparisons_available']} comparisons), nested random subsets (seed {cfg.seed}); a "
             f"`{cfg.preset}` verifier per size, {cfg.groups_per_batch} groups per step, lr {cfg.lr:g}, loss "
             f"{cfg.loss}, alpha {cfg.alpha:g}. Held-out: `{cfg.heldout}` ({result['heldout_groups']} groups).", "",
             "| budget | groups | comparisons | steps | held-out accuracy | accuracy Δ*>thr | F1 Δ*>thr | ROC-AUC | "
             "Spearman |" + (" RoboMonkey success | 95% Wilson |" if sim else ""),
             "|" + " --- |" * (9 + 2 * sim)]
    for p in result["points"]:
        h = p["heldout"]
        row = (f"| {p['budget']}{' (capped)' if p['capped'] else ''} | {p['groups']} | {p['comparisons']} | "
               f"{p['steps']} | {f(h['all']['accuracy'])} | {f(h['clear']['accuracy'])} | {f(h['clear']['f1'])} | "
               f"{f(h['all']['roc_auc'])} | {f(h['spearman'])} |")
        if sim:
            c = p["closed_loop"]
            row += f" {c['successes']}/{c['episodes']} | [{c['wilson_95'][0]:.3f}, {c['wilson_95'][1]:.3f}] |"
        lines.append(row)
    if result.get("greedy_closed_loop"):
        g = result["greedy_closed_loop"]
        lines += ["", f"Greedy base policy, same envs and seed: {g['successes']}/{g['episodes']} "
                  f"({g['success_rate']:.3f}, 95% Wilson [{g['wilson_95'][0]:.3f}, {g['wilson_95'][1]:.3f}]); tasks "
                  f"{', '.join(cfg.sim_tasks)}, {cfg.sim_envs} envs each."]
    lines += ["", "![data scaling](data_scaling.png)", "",
              "Every size trains for the same number of steps, so the small sets are seen for many epochs. Paper "
              "reference: closed-loop success rises roughly log-linearly with the number of synthetic comparisons.",
              "", provenance_markdown(result["provenance"])]
    return "\n".join(lines)


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.data_scaling", formatter_class=HelpFormatter,
        description="Train one verifier per comparison budget on nested subsets of --prefs, measure held-out "
                    "pairwise accuracy (and optionally closed-loop success) and plot both against the number "
                    "of comparisons. Rerunning the same command resumes.")
    p.add_argument("--prefs", required=True, help="training preference folder the subsets are drawn from")
    p.add_argument("--heldout", required=True, help="held-out preference folder for pairwise accuracy")
    p.add_argument("--policy", help="base-policy run; needed by the closed loop (--sim-envs)")
    p.add_argument("--sizes", type=_ints, default=(100, 1000, 10000, 100000),
                   help="comparison budgets, comma-separated")
    p.add_argument("--steps", type=_ints, default=(100,),
                   help="training steps: one value for every size, or comma-separated, one per size")
    p.add_argument("--config", default="tiny", choices=("tiny", "small", "1b", "llava-7b"), help="verifier preset")
    p.add_argument("--groups-per-batch", type=int, default=8, help="groups per training step")
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate")
    p.add_argument("--alpha", type=float, default=0.1, help="margin weight of the BT loss")
    p.add_argument("--loss", default="bt", choices=("bt", "regression"), help="training loss")
    p.add_argument("--seed", type=seed, default=0, help="subset order, training and evaluation seed")
    p.add_argument("--heldout-groups", type=int, default=0, help="held-out groups to score (0: all)")
    p.add_argument("--delta-threshold", type=float, default=0.1, help="Δ* for the clear-pair metrics")
    p.add_argument("--sim-envs", type=int, default=0,
                   help="closed-loop envs per task for RoboMonkey with each verifier (0: skip the closed loop)")
    p.add_argument("--sim-tasks", default="put_carrot_on_plate", help="comma-separated sim tasks for the closed loop")
    p.add_argument("--sim-horizon", type=int, default=None, help="closed-loop steps (default: the task's length)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="passed on to 'rmjax verifier train --set' (after this command's own), e.g. "
                        "model.decoder.num_layers=1 or optim.warmup_frac=0 (repeatable)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    absolute = lambda x: os.path.abspath(x) if x else x  # noqa: E731
    try:
        cfg = DataScalingConfig(prefs=absolute(args.prefs), heldout=absolute(args.heldout),
                                policy=absolute(args.policy),
                                sizes=args.sizes, steps=args.steps, preset=args.config,
                                groups_per_batch=args.groups_per_batch, lr=args.lr, alpha=args.alpha, loss=args.loss,
                                seed=args.seed, heldout_groups=args.heldout_groups,
                                delta_threshold=args.delta_threshold, sim_envs=args.sim_envs,
                                sim_tasks=tuple(t.strip() for t in args.sim_tasks.split(",") if t.strip()),
                                sim_horizon=args.sim_horizon, overrides=tuple(args.set))
        command = ["python", "-m", "experiments.data_scaling", *(sys.argv[1:] if argv is None else argv)]
        result = run_scaling(cfg, args.out, progress=not args.no_progress, command=command)
    except UserError as e:
        print(f"rmjax: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    print(json.dumps({"out": os.path.abspath(args.out), "points": [
        {"size": p["size"], "comparisons": p["comparisons"], "accuracy": p["heldout"]["all"]["accuracy"],
         **({"success_rate": p["closed_loop"]["success_rate"]} if "closed_loop" in p else {})}
        for p in result["points"]]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
