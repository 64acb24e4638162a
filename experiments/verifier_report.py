"""Offline verifier report: pairwise accuracy on held-out groups and the selection ablation.

    rmjax report verifier --prefs HELDOUT [--prefs-ood HELDOUT2] --verifier RUN [RUN ...] \\
        --policy RUN --out OUT

For each held-out preference folder (in-distribution, and optionally out-of-distribution):

- **Pairwise metrics** of each verifier on the groups' own K actions (`experiments.verifier_metrics`):
  accuracy, precision, recall, F1, ROC-AUC over randomly ordered pairs, within-group Spearman of
  reward with -NRMSE; all pairs and the clearly different ones (Δ* > --delta-threshold).
- **Selection ablation**: S = --max-k actions sampled from the base policy per group (its image,
  state and instruction, temperature T, seeded); for k = 1, 2, 4, ..., S the NRMSE to a* of the
  action chosen among the first k by each verifier, majority vote, random choice and the NRMSE
  oracle, and of the greedy action; mean and 95% bootstrap interval over groups.

Several verifier runs also give an α-ablation table (runs of the margin-BT loss differing in
alpha) and a preference-vs-regression table, both read from each run's config.json. Writes
OUT/report.json, OUT/selection.png, OUT/report.md and the resolved OUT/config.json.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Callable

import jax
import numpy as np
from flax import nnx
from tqdm import tqdm

from data_pipeline import shards
from data_pipeline.images import decode_images
from experiments.provenance import provenance, provenance_markdown
from experiments.scaling_law import log_grid
from experiments.verifier_metrics import bootstrap_mean, pairwise_report, selection_errors
from rmjax import actions
from rmjax.actions import ActionStats
from rmjax.errors import ConfigError, DataError
from rmjax.fileio import atomic_write_figure, atomic_write_json, atomic_write_text, require_results_folder
from rmjax.inflight import one_ahead
from rmjax.instructions import encode_instructions
from rmjax.losses import preference_scores
from rmjax.models.bound import bind_shared

BASELINES = ("majority", "random", "greedy", "oracle")
VERIFIER_PREFIX = "verifier:"


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    prefs: str  # held-out preference folder (in-distribution)
    verifiers: tuple[str, ...]  # verifier run directories
    policy: str  # base-policy run directory, sampled for the selection ablation
    prefs_ood: str | None = None  # a second held-out folder, out of distribution
    max_k: int = 64  # largest number of policy samples k
    temperature: float = 1.0
    delta_threshold: float = 0.1  # Δ* (NRMSE gap) above which a pair counts as clearly different
    max_groups: int = 0  # held-out groups per folder, chosen at random with the seed; 0: all
    batch: int = 16  # groups per jitted call
    bootstrap: int = 1000
    seed: int = 0
    attention: str | None = None  # the verifiers' attention when scoring; None: each as it was trained

    def __post_init__(self):
        from rmjax.models.decoder import check_attention_name

        check_attention_name(self.attention)
        if not self.verifiers:
            raise ConfigError("give at least one --verifier RUN")
        if self.max_k < 1 or self.batch < 1 or self.bootstrap < 1 or self.max_groups < 0:
            raise ConfigError(f"need --max-k >= 1, --batch >= 1, --bootstrap >= 1, --max-groups >= 0; got "
                              f"{self.max_k}, {self.batch}, {self.bootstrap}, {self.max_groups}")
        if self.temperature < 0 or self.delta_threshold < 0:
            raise ConfigError("--temperature and --delta-threshold must be >= 0")

    def command(self, out: str) -> list[str]:
        """The `rmjax report verifier` command line that reproduces this report (every flag explicit)."""
        cmd = ["rmjax", "report", "verifier", "--prefs", self.prefs]
        if self.prefs_ood:
            cmd += ["--prefs-ood", self.prefs_ood]
        cmd += ["--verifier", *self.verifiers, "--policy", self.policy, "--out", out,
                "--max-k", str(self.max_k), "--temperature", f"{self.temperature:g}",
                "--delta-threshold", f"{self.delta_threshold:g}", "--max-groups", str(self.max_groups),
                "--batch", str(self.batch), "--bootstrap", str(self.bootstrap), "--seed", str(self.seed)]
        return cmd + (["--attention", self.attention] if self.attention else [])


# ---------------------------------------------------------------------------------------------
# Held-out groups


@dataclasses.dataclass
class HeldOut:
    """The groups of one held-out preference folder, stacked.

    actions `[G, K, 7]`, nrmse `[G, K]`, valid `[G, K]`, a_star `[G, 7]`, state `[G, 7]`;
    images (encoded bytes) and instructions: G each; `stats`: the folder's action statistics,
    which its NRMSE labels were computed with (and so every NRMSE of this report on it).
    """

    path: str
    actions: np.ndarray
    nrmse: np.ndarray
    valid: np.ndarray
    a_star: np.ndarray
    state: np.ndarray
    images: list
    instructions: list
    stats: ActionStats
    _pixels: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def size(self) -> int:
        return len(self.instructions)

    def pixels(self, size: tuple[int, int]) -> np.ndarray:
        """uint8 `[G, H, W, 3]` at `size`, decoded once per size."""
        size = tuple(size)
        if size not in self._pixels:
            self._pixels[size] = decode_images(self.images, size)
        return self._pixels[size]


def load_heldout(path: str, max_groups: int = 0, seed: int = 0) -> HeldOut:
    """Every group of the preference folder `path` (or `max_groups` of them at random, seeded)."""
    from data_pipeline.loader import load_stats
    from data_pipeline.preferences import comparison_counts

    if not os.path.isdir(path):
        raise ConfigError(f"held-out preference folder {path!r} does not exist")
    stats = load_stats(path)
    paths = shards.loadable_shard_paths(path)
    if not paths:
        raise DataError(f"{path!r} holds no complete preference shards (run 'rmjax prefs generate' into it)")
    groups = [shards.decode_group(r) for p in paths for r in shards.read_records(p)]
    if max_groups and len(groups) > max_groups:
        keep = np.sort(np.random.default_rng(seed).choice(len(groups), max_groups, replace=False))
        groups = [groups[i] for i in keep]
    comparisons = sum(comparison_counts(g["nrmse"], g["valid"])[0] for g in groups)
    if not groups or comparisons == 0:
        raise DataError(f"{path!r} has {len(groups)} groups and {comparisons} comparisons; the report needs some")
    shapes = {g["actions"].shape for g in groups}
    if len(shapes) != 1:
        raise DataError(f"{path!r} mixes groups of shapes {sorted(shapes)}; the report needs one K")
    stack = lambda name: np.stack([np.asarray(g[name]) for g in groups])
    return HeldOut(path=path, actions=stack("actions"), nrmse=stack("nrmse"), valid=stack("valid"),
                   a_star=stack("a_star"), state=stack("state"), images=[g["image"] for g in groups],
                   instructions=[g["instruction"] for g in groups], stats=stats)


def _batches(n: int, batch: int):
    """(start, stop, index) over n rows in chunks of `batch`."""
    for i, start in enumerate(range(0, n, batch)):
        yield start, min(start + batch, n), i


def _pad(x: np.ndarray, batch: int) -> np.ndarray:
    """Rows `[n, ...]` padded to `[batch, ...]` by repeating the last: one compiled shape for every call."""
    return x if len(x) == batch else np.concatenate([x, np.repeat(x[-1:], batch - len(x), axis=0)])


# ---------------------------------------------------------------------------------------------
# Verifiers


def _check_checkpoint_fits(run: str, model_cfg) -> None:
    """Compare the newest checkpoint's parameter shapes with the model its config builds, so a
    mismatch (another vocabulary, image size, width) names the parameter instead of failing deep
    inside orbax."""
    from rmjax.models.verifier import abstract_verifier
    from rmjax.train import check_checkpoint_fits

    check_checkpoint_fits(run, nnx.state(abstract_verifier(model_cfg)).to_pure_dict(), f"verifier run {run!r}")


@dataclasses.dataclass
class LoadedVerifier:
    """A trained verifier run, ready to score `[G, K, 7]` candidates of held-out groups."""

    run: str
    label: str
    loss: str  # "bt" (margin Bradley-Terry) or "regression"
    alpha: float
    steps: int  # of the checkpoint scored (an older one where the newest cannot be read)
    preset: str | None
    image_size: tuple[int, int]
    token_stats: ActionStats  # the statistics its training set was tokenized with
    token_stats_from: str
    _score: Callable = dataclasses.field(repr=False)
    _prompt: Callable = dataclasses.field(repr=False)
    vocab_size: int = 0

    @property
    def describe(self) -> dict:
        return {"run": self.run, "loss": self.loss, "alpha": self.alpha, "steps": self.steps, "preset": self.preset,
                "image_size": list(self.image_size), "vocab_size": self.vocab_size,
                "token_stats_from": self.token_stats_from}

    def rewards(self, heldout: HeldOut, candidates: np.ndarray, batch: int, progress: bool = True,
                desc: str = "") -> np.ndarray:
        """Rewards `[G, K]` (higher = better; a regression head's prediction is negated) of
        `candidates [G, K, 7]` for the held-out states, `batch` groups per jitted call."""
        images = heldout.pixels(self.image_size)
        # One prompt over all G instructions: one padded width, so one compiled shape.
        prompt = self._prompt(heldout.instructions)
        tokens = actions.encode(np.asarray(candidates, np.float32), self.vocab_size, self.token_stats).astype(np.int32)
        out = np.empty(candidates.shape[:2], np.float32)
        bar = tqdm(total=heldout.size, desc=desc or f"score {self.label}", unit="group", file=sys.stderr,
                   disable=not progress)
        calls = ((start, stop, self._score(_pad(images[start:stop], batch), _pad(prompt.prefix_ids[start:stop], batch),
                                           _pad(prompt.prefix_mask[start:stop], batch), _pad(tokens[start:stop], batch)))
                 for start, stop, _ in _batches(heldout.size, batch))
        for start, stop, r in one_ahead(calls):
            out[start:stop] = np.asarray(r)[: stop - start]
            bar.update(stop - start)
        bar.close()
        return preference_scores(out, self.loss)


def _read_config(run: str) -> dict:
    from rmjax.train import read_run_config

    if not os.path.isdir(run):
        raise ConfigError(f"verifier run directory {run!r} does not exist")
    return read_run_config(run, needs=("model", "train", "loader"))


def load_verifier(run: str, label: str, fallback_stats: ActionStats, fallback_from: str,
                  attention: str | None = None) -> LoadedVerifier:
    """Load and check a verifier run: config, vocabulary/image size against its loader, checkpoint
    shapes against the config; scoring with `attention` (None: as trained). Every problem is a
    `ConfigError` naming the run."""
    from experiments.verifier_cli import verifier_task
    from data_pipeline.loader import load_stats
    from rmjax import config as config_lib
    from rmjax.models.verifier import VerifierConfig, prompt_builder, with_attention
    from rmjax.prompt import PromptBatch
    from rmjax.train import TrainConfig, load_trained

    run = os.path.abspath(run)
    resolved = _read_config(run)
    try:
        model_cfg = VerifierConfig.from_dict(resolved["model"])
        train_cfg = config_lib.from_dict(TrainConfig, resolved["train"])
    except (ConfigError, TypeError) as e:
        raise ConfigError(f"verifier run {run!r}: its config.json does not describe a verifier: {e}") from e
    model_cfg = with_attention(model_cfg, attention, f"verifier run {run!r}")
    loader = resolved["loader"]
    size = model_cfg.vit.image_size
    if loader.get("vocab_size") not in (None, model_cfg.vocab_size):
        raise ConfigError(f"verifier run {run!r}: its data were tokenized for vocab {loader['vocab_size']} but the "
                          f"model's vocabulary is {model_cfg.vocab_size}")
    if loader.get("image_size") not in (None, [size, size]):
        raise ConfigError(f"verifier run {run!r}: trained on {loader['image_size']} images but its ViT takes "
                          f"{size}x{size}")
    _check_checkpoint_fits(run, model_cfg)
    # Candidates must be tokenized as the training set was: with its statistics.
    stats_dir = loader.get("stats_dir") or loader.get("prefs_dir")
    try:
        token_stats, token_from = load_stats(stats_dir), stats_dir
    except (ConfigError, TypeError):
        token_stats, token_from = fallback_stats, f"{fallback_from} (training statistics at {stats_dir!r} not found)"
        print(f"rmjax: warning: verifier {run}: {stats_dir!r} has no stats.json; tokenizing with {fallback_from}'s",
              file=sys.stderr)
    model, step = load_trained(verifier_task(model_cfg, train_cfg.seed), train_cfg, run)
    # One compiled scorer per architecture: an ablation's runs share it (rmjax.models.bound).
    bound, leaves = bind_shared(*nnx.split(model))
    builder = prompt_builder(model_cfg.tokenizer, model_cfg.vocab_size)
    suffix, image_index = builder.suffix_ids, builder.image_index

    def score(images, prefix_ids, prefix_mask, tokens):
        prompt = PromptBatch(prefix_ids, prefix_mask, suffix, image_index)
        return bound.apply(leaves, images, prompt, tokens)

    return LoadedVerifier(run=run, label=label, loss=train_cfg.loss, alpha=float(train_cfg.alpha),
                          steps=int(step), preset=resolved.get("preset"), image_size=(size, size),
                          token_stats=token_stats, token_stats_from=token_from,
                          _score=score, _prompt=builder, vocab_size=model_cfg.vocab_size)


def run_labels(runs: tuple[str, ...]) -> list[str]:
    """Short unique names: each run's folder name, numbered where two share one."""
    names = [os.path.basename(os.path.normpath(r)) or r for r in runs]
    return [n if names.count(n) == 1 else f"{n}#{i}" for i, n in enumerate(names)]


# ---------------------------------------------------------------------------------------------
# Policy samples


def policy_samples(policy, heldout: HeldOut, n: int, temperature: float, seed: int, batch: int,
                   progress: bool = True, desc: str = "policy samples") -> tuple[np.ndarray, np.ndarray]:
    """`n` samples `[G, n, 7]` at `temperature` and the greedy action `[G, 7]` for every group's
    image/state/instruction; batch b uses key fold_in(key(seed), b), so the draw is reproducible."""
    images = heldout.pixels(policy.image_size)
    instr = encode_instructions(heldout.instructions, policy.instruction_len)
    key = jax.random.key(seed)
    samples = np.empty((heldout.size, n, actions.ACTION_DIM), np.float32)
    greedy = np.empty((heldout.size, actions.ACTION_DIM), np.float32)
    bar = tqdm(total=heldout.size, desc=desc, unit="group", file=sys.stderr, disable=not progress)
    def calls():
        for start, stop, b in _batches(heldout.size, batch):
            obs = {"image": _pad(images[start:stop], batch), "state": _pad(heldout.state[start:stop], batch)}
            ins = _pad(instr[start:stop], batch)
            k = jax.random.fold_in(key, b)
            yield start, stop, policy.sample(k, obs, ins, n, temperature), policy.sample(k, obs, ins, 1, 0.0)

    for start, stop, drawn, best in one_ahead(calls()):
        samples[start:stop] = np.asarray(drawn)[: stop - start]
        greedy[start:stop] = np.asarray(best)[: stop - start, 0]
        bar.update(stop - start)
    bar.close()
    return samples, greedy


# ---------------------------------------------------------------------------------------------
# The report


def evaluate_split(heldout: HeldOut, verifiers: list[LoadedVerifier], policy, cfg: ReportConfig, split: str,
                   progress: bool = True) -> dict:
    """Pairwise metrics of every verifier and the selection ablation on one held-out folder."""
    pairwise = {}
    for v in verifiers:
        r = v.rewards(heldout, heldout.actions, cfg.batch, progress, desc=f"pairs {v.label} [{split}]")
        pairwise[v.label] = pairwise_report(r, heldout.nrmse, heldout.valid, cfg.delta_threshold, cfg.seed)
    out = {"path": heldout.path, "groups": heldout.size, "k_per_group": int(heldout.actions.shape[1]),
           "pairwise": pairwise}
    if policy is None:
        return out
    samples, greedy = policy_samples(policy, heldout, cfg.max_k, cfg.temperature, cfg.seed, cfg.batch, progress,
                                     desc=f"policy samples [{split}]")
    rewards = {VERIFIER_PREFIX + v.label: v.rewards(heldout, samples, cfg.batch, progress,
                                                    desc=f"select {v.label} [{split}]") for v in verifiers}
    ks = log_grid(cfg.max_k)
    errors = selection_errors(samples, greedy, heldout.a_star, heldout.stats, rewards, ks)
    out["selection"] = {"k": ks.tolist(),
                        "selectors": {name: bootstrap_mean(e, cfg.bootstrap, cfg.seed) for name, e in errors.items()}}
    return out


def verifier_rows(result: dict, verifiers: list[LoadedVerifier]) -> list[dict]:
    """One summary row per verifier: its config and headline numbers on each split."""
    rows = []
    for v in verifiers:
        row = dict(v.describe, label=v.label)
        for split, res in result["splits"].items():
            p = res["pairwise"][v.label]
            row[split] = {"accuracy": p["all"]["accuracy"], "clear": p["clear"], "roc_auc": p["all"]["roc_auc"],
                          "spearman": p["spearman"]}
            if "selection" in res:
                sel = res["selection"]["selectors"]
                at_max = sel[VERIFIER_PREFIX + v.label]["mean"][-1]
                greedy = sel["greedy"]["mean"][-1]
                row[split].update(selected_nrmse=at_max, vs_greedy=at_max / greedy - 1 if greedy else float("nan"))
        rows.append(row)
    return rows


def run_report(cfg: ReportConfig, out: str, progress: bool = True, command: list[str] | None = None) -> dict:
    """Load everything (failing on bad input before any long work), evaluate, write the outputs."""
    from rmjax.policy_io import load_policy

    require_results_folder(out, "--out", dataclasses.asdict(cfg))
    splits = {"in_distribution": cfg.prefs}
    if cfg.prefs_ood:
        splits["out_of_distribution"] = cfg.prefs_ood
    for run in cfg.verifiers:  # a verifier's accuracy on its own training groups says nothing held out
        trained_on = (_read_config(os.path.abspath(run)).get("loader") or {}).get("prefs_dir")
        for name, path in splits.items():
            overlap = shards.training_overlap(trained_on, path) if trained_on and os.path.isdir(trained_on) else None
            if overlap:
                raise ConfigError(f"verifier run {run!r}: the {name} held-out folder {path!r} {overlap}; "
                                  f"pass preferences it was not trained on")
    held = {name: load_heldout(path, cfg.max_groups, cfg.seed) for name, path in splits.items()}
    policy = load_policy(cfg.policy)
    first = held["in_distribution"]
    verifiers = [load_verifier(run, label, first.stats, first.path, cfg.attention)
                 for run, label in zip(cfg.verifiers, run_labels(cfg.verifiers))]
    os.makedirs(out, exist_ok=True)
    resolved = dataclasses.asdict(cfg)
    atomic_write_json(os.path.join(out, "config.json"), resolved)
    info = provenance(resolved, command or cfg.command(out))
    result = {"splits": {name: evaluate_split(h, verifiers, policy, cfg, name, progress) for name, h in held.items()}}
    result["verifiers"] = verifier_rows(result, verifiers)
    result["ablations"] = ablation_tables(result["verifiers"])
    result["provenance"] = info
    atomic_write_json(os.path.join(out, "report.json"), result)
    plot_selection(result, os.path.join(out, "selection.png"))
    atomic_write_text(os.path.join(out, "report.md"), report_markdown(result, cfg))
    return result


def ablation_tables(rows: list[dict]) -> dict:
    """Which runs form the α ablation (margin-BT runs with distinct alphas) and the loss ablation."""
    bt = sorted((r for r in rows if r["loss"] == "bt"), key=lambda r: r["alpha"])
    alpha = [r["label"] for r in bt] if len({r["alpha"] for r in bt}) > 1 else []
    loss = [r["label"] for r in sorted(rows, key=lambda r: (r["loss"], r["alpha"]))] \
        if len({r["loss"] for r in rows}) > 1 else []
    return {"alpha": alpha, "loss": loss}


# ---------------------------------------------------------------------------------------------
# Figure and markdown


def _label(name: str) -> str:
    return f"verifier {name[len(VERIFIER_PREFIX):]}" if name.startswith(VERIFIER_PREFIX) else name


def plot_selection(result: dict, path: str) -> None:
    """NRMSE of the selected action vs k (log2 x), one panel per held-out split, 95% bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    splits = [(n, r) for n, r in result["splits"].items() if "selection" in r]
    if not splits:
        return
    fig, axes = plt.subplots(1, len(splits), figsize=(6.0 * len(splits), 4.4), sharey=True, squeeze=False)
    for ax, (name, res) in zip(axes[0], splits):
        k = np.array(res["selection"]["k"])
        for i, (sel, s) in enumerate(res["selection"]["selectors"].items()):
            mean, (lo, hi) = np.array(s["mean"]), np.array(s["ci95"]).T
            style = dict(linestyle="--", marker=None) if sel == "greedy" else dict(marker="o", markersize=4)
            ax.plot(k, mean, color=f"C{i}", label=_label(sel), **style)
            ax.fill_between(k, lo, hi, color=f"C{i}", alpha=0.15, linewidth=0)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("policy samples k")
        ax.set_title(f"{name.replace('_', ' ')} ({res['groups']} groups)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("NRMSE of the selected action to a*")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=130)
    plt.close(fig)


def _f(x, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{digits}f}"


def _pairwise_table(result: dict, thr: float) -> list[str]:
    lines = [f"| verifier | split | pairs | accuracy | precision | recall | F1 | ROC-AUC | Spearman | "
             f"pairs Δ*>{thr:g} | accuracy | precision | recall | F1 | ROC-AUC |",
             "|" + " --- |" * 15]
    for split, res in result["splits"].items():
        for label, p in res["pairwise"].items():
            a, c = p["all"], p["clear"]
            lines.append(f"| {label} | {split} | {a['pairs']} | {_f(a['accuracy'])} | {_f(a['precision'])} | "
                         f"{_f(a['recall'])} | {_f(a['f1'])} | {_f(a['roc_auc'])} | {_f(p['spearman'])} | "
                         f"{c['pairs']} | {_f(c['accuracy'])} | {_f(c['precision'])} | {_f(c['recall'])} | "
                         f"{_f(c['f1'])} | {_f(c['roc_auc'])} |")
    return lines


def _selection_table(res: dict) -> list[str]:
    sel, ks = res["selection"]["selectors"], res["selection"]["k"]
    names = list(sel)
    lines = ["| k | " + " | ".join(_label(n) for n in names) + " |", "|" + " --- |" * (len(names) + 1)]
    for i, k in enumerate(ks):
        cells = [f"{sel[n]['mean'][i]:.4f} [{sel[n]['ci95'][i][0]:.4f}, {sel[n]['ci95'][i][1]:.4f}]" for n in names]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return lines


def _ablation_table(rows: list[dict], labels: list[str], splits: list[str], first_col: str) -> list[str]:
    by = {r["label"]: r for r in rows}
    head = f"| {first_col} | run | steps |"
    rule = "| --- | --- | --- |"
    for s in splits:
        head += (f" P / R / F1 Δ*>thr [{s}] | acc [{s}] | AUC [{s}] | Spearman [{s}] | NRMSE@max k [{s}] | "
                 f"vs greedy [{s}] |")
        rule += " --- |" * 6
    lines = [head, rule]
    for label in labels:
        r = by[label]
        if first_col == "alpha":
            key = f"{r['alpha']:g}"
        else:  # alpha means nothing to the regression loss
            key = r["loss"] + (f" (α={r['alpha']:g})" if r["loss"] == "bt" else "")
        cells = f"| {key} | {label} | {r['steps']} |"
        for s in splits:
            m = r[s]
            c = m["clear"]
            vs = m.get("vs_greedy")
            cells += (f" {_f(c['precision'], 2)} / {_f(c['recall'], 2)} / {_f(c['f1'], 2)} | {_f(m['accuracy'])} | "
                      f"{_f(m['roc_auc'])} | {_f(m['spearman'])} | {_f(m.get('selected_nrmse'), 4)} | "
                      f"{'n/a' if vs is None else f'{100 * vs:+.1f}%'} |")
        lines.append(cells)
    return lines


def report_markdown(result: dict, cfg: ReportConfig) -> str:
    splits = list(result["splits"])
    lines = ["# Verifier report", "",
             f"Held-out groups: `{cfg.prefs}` (in distribution)"
             + (f", `{cfg.prefs_ood}` (out of distribution)" if cfg.prefs_ood else "") + f"; base policy "
             f"`{cfg.policy}`, {cfg.max_k} samples per group at temperature {cfg.temperature:g}, seed {cfg.seed}.", "",
             "## Pairwise accuracy", "",
             "Every comparison of a group (two valid actions with different NRMSE) in a random order; positive = the "
             "first action is the better one, predicted positive = it scores higher. Spearman: mean over groups of "
             f"the rank correlation of reward with -NRMSE. Right half: pairs with Δ* > {cfg.delta_threshold:g}.", ""]
    lines += _pairwise_table(result, cfg.delta_threshold)
    for split, res in result["splits"].items():
        if "selection" not in res:
            continue
        lines += ["", f"## Selection ablation: {split.replace('_', ' ')} ({res['groups']} groups)", "",
                  "NRMSE to a* of the action each rule picks among the first k policy samples; mean [95% bootstrap "
                  "interval over groups]. random = expected NRMSE of a uniform pick; greedy = the temperature-0 "
                  "action (independent of k); oracle = the lowest NRMSE among the k.", ""]
        lines += _selection_table(res)
        sel, k_max = res["selection"]["selectors"], res["selection"]["k"][-1]
        greedy, oracle = sel["greedy"]["mean"][-1], sel["oracle"]["mean"][-1]
        lines += ["", f"At k = {k_max}: greedy {greedy:.4f}, oracle {oracle:.4f}; "
                  + "; ".join(f"{_label(n)} {sel[n]['mean'][-1]:.4f} ({100 * (sel[n]['mean'][-1] / greedy - 1):+.1f}% "
                              f"vs greedy)" for n in sel if n not in ("greedy", "oracle")) + "."]
    lines += ["", "![selection ablation](selection.png)"]
    abl = result["ablations"]
    lines += ["", "## Margin α ablation", ""]
    lines += (_ablation_table(result["verifiers"], abl["alpha"], splits, "alpha") if abl["alpha"] else
              ["Needs two or more margin-BT verifier runs with different `alpha` (read from each run's config.json)."])
    lines += ["", "## Preference (margin BT) vs RMSE regression", ""]
    lines += (_ablation_table(result["verifiers"], abl["loss"], splits, "loss") if abl["loss"] else
              ["Needs runs of both losses (`--set loss=regression` for the ablation). A regression head predicts "
               "NRMSE, so its score is the negated prediction."])
    lines += ["", "## Verifier runs", "", "| run | path | loss | alpha | steps | preset | tokens from |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["verifiers"]:
        lines.append(f"| {r['label']} | `{r['run']}` | {r['loss']} | {r['alpha']:g} | {r['steps']} | {r['preset']} | "
                     f"`{r['token_stats_from']}` |")
    lines += ["", "Paper reference (LLaVA-7B verifier, Bridge V2): margin ablation on distinctly different actions, "
              "P/R/F1 α=0 0.81/0.85/0.83, α=0.1 0.84/0.87/0.85, α=1.0 0.79/0.83/0.81; selection among 64 OpenVLA "
              "samples: the verifier's pick has 21% lower action error than greedy.", ""]
    lines.append(provenance_markdown(result["provenance"]))
    return "\n".join(lines)
