"""Inference-time scaling laws: oracle best-of-k action error against the number of samples k.

For each tuple and sampler, one set of `max_samples` actions is drawn; the best-of-k NRMSE for k
on a log grid is the minimum over the set's first k samples (nested prefixes), so each curve is
monotone and costs one pass. Per sampler: the mean over tuples with a 95% bootstrap interval, and
a least-squares fit `log e = log a + b log k` on the grid with R² and a bootstrap interval for b.

    rmjax sweep scaling --data-dir D --policy RUN --tuples 1000 --max-samples 10000 \\
        --samplers random,policy,gaussian --out OUT

writes `OUT/scaling.json`, `OUT/scaling.png` (log-log, points and fitted lines), `OUT/report.md`
and `OUT/config.json`.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments.provenance import provenance, provenance_markdown
from rmjax import actions
from rmjax.actions import ActionStats
from rmjax.errors import ConfigError
from rmjax.fileio import atomic_write_figure, atomic_write_json, atomic_write_text, require_results_folder
from rmjax.instructions import DEFAULT_MAX_LEN, encode_instructions
from rmjax.samplers import GaussianSampler, Sampler

SAMPLERS = ("random", "policy", "gaussian")


def log_grid(max_k: int) -> np.ndarray:
    """1, 2, 4, ..., up to max_k, with max_k itself last."""
    ks = [1]
    while ks[-1] * 2 <= max_k:
        ks.append(ks[-1] * 2)
    if ks[-1] != max_k:
        ks.append(max_k)
    return np.array(ks)


def best_of_k(errors: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """errors `[T, S]` (NRMSE of each sample) -> best-of-k `[T, len(ks)]` over nested prefixes."""
    return np.minimum.accumulate(errors, axis=1)[:, ks - 1]


def fit_power_law(ks: np.ndarray, e: np.ndarray) -> dict:
    """Least squares of `log e = log a + b log k`: a, b and R² (on the log scale)."""
    x, y = np.log(ks.astype(np.float64)), np.log(np.maximum(e.astype(np.float64), 1e-12))
    b, log_a = np.polyfit(x, y, 1)
    resid = y - (log_a + b * x)
    total = np.sum((y - y.mean()) ** 2)
    r2 = 1.0 - np.sum(resid ** 2) / total if total > 0 else 1.0
    return {"a": float(np.exp(log_a)), "b": float(b), "r2": float(r2)}


def bootstrap(curves: np.ndarray, ks: np.ndarray, reps: int = 1000, seed: int = 0) -> dict:
    """95% intervals over tuples: of the mean curve `[len(ks)]` and of the fitted exponent b."""
    rng = np.random.default_rng(seed)
    t = curves.shape[0]
    idx = rng.integers(0, t, size=(reps, t))
    means = curves[idx].mean(axis=1)  # [reps, len(ks)]
    bs = np.array([fit_power_law(ks, m)["b"] for m in means])
    return {"nrmse_ci": np.percentile(means, [2.5, 97.5], axis=0).T.tolist(),
            "b_ci": [float(np.percentile(bs, 2.5)), float(np.percentile(bs, 97.5))]}


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    data_dir: str
    policies: tuple[str, ...] = ()  # run directories; empty allows only the random sampler
    samplers: tuple[str, ...] = SAMPLERS
    tuples: int = 1000
    max_samples: int = 10000
    temperature: float = 1.0
    gaussian_base: int = 4
    chunk: int = 1000  # samples drawn per call, to bound memory
    batch: int = 50  # tuples per call
    bootstrap: int = 1000
    seed: int = 0
    split: str = "train"
    stats_split: str = "train"  # NRMSE normalizes with the training split's statistics, as OpenVLA's

    def __post_init__(self):
        if not self.samplers:
            raise ConfigError(f"need at least one sampler (--samplers, from {','.join(SAMPLERS)})")
        bad = [s for s in self.samplers if s not in SAMPLERS]
        if bad:
            raise ConfigError(f"unknown samplers {bad}; choose from {SAMPLERS}")
        if not self.policies and set(self.samplers) - {"random"}:
            raise ConfigError("the policy and gaussian samplers need --policy RUN (one or more)")
        # Checked before sampling: a power law needs two sample counts, and intervals a resample.
        if self.tuples < 2 or self.max_samples < 2 or self.chunk < 1 or self.batch < 1 or self.bootstrap < 1:
            raise ConfigError(f"need tuples >= 2, max_samples >= 2, chunk >= 1, batch >= 1, bootstrap >= 1; got "
                              f"{self.tuples}, {self.max_samples}, {self.chunk}, {self.batch}, {self.bootstrap}")
        if self.temperature < 0 or self.gaussian_base < 2:
            raise ConfigError(f"need temperature >= 0 and gaussian_base >= 2, got {self.temperature} and "
                              f"{self.gaussian_base}")


def error_fn(sampler: Sampler, stats: ActionStats, chunk: int, temperature: float):
    """Jitted `(fit_key, key, obs, instructions, a* [B, 7]) -> NRMSE [B, chunk]` of `chunk` fresh samples.

    `fit_key` picks the Gaussian sampler's base-policy seeds; the caller holds it fixed over a
    state's chunks, so its samples come from one Gaussian fitted on `num_base` samples, not one
    per chunk (which would make best-of-k at k > chunk a minimum over several fits, and the curve
    depend on `--chunk`). Other samplers ignore it.
    """

    @jax.jit
    def draw(fit_key, key, obs, instructions, a_star):
        if isinstance(sampler, GaussianSampler):
            s = sampler.draw(key, sampler.seeds(fit_key, obs, instructions, temperature), chunk)
        else:
            s = sampler.sample(key, obs, instructions, chunk, temperature)
        return actions.nrmse(s.astype(jnp.float32), a_star[:, None, :], stats)

    return draw


def sample_errors(draw, chunk: int, n: int, rng: jax.Array, obs, instructions, a_star) -> np.ndarray:
    """NRMSE `[B, n]` of n samples per state, `chunk` per call of the jitted `draw`."""
    fit_key = jax.random.split(rng)[0]  # one per state batch, apart from the chunks' fold_in keys
    out = [np.asarray(draw(fit_key, jax.random.fold_in(rng, i), obs, instructions, a_star))
           for i in range(-(-n // chunk))]
    return np.concatenate(out, axis=1)[:, :n]


def run_sweep(cfg: SweepConfig, tuples: Sequence, stats: ActionStats,
              make_sampler: Callable[[str, str | None], Sampler], image_size_of: Callable[[Sampler], tuple | None],
              progress: bool = True) -> dict:
    """The sweep over `tuples` (StepTuples): per (policy, sampler), curve, fit and intervals."""
    from data_pipeline.images import decode_images

    ks = log_grid(cfg.max_samples)
    results = {}
    jobs = [("random", None)] if "random" in cfg.samplers else []
    jobs += [(s, p) for p in cfg.policies for s in cfg.samplers if s != "random"]
    for name, policy in jobs:
        sampler = make_sampler(name, policy)
        size = image_size_of(sampler)
        chunk = min(cfg.chunk, cfg.max_samples)
        draw = error_fn(sampler, stats, chunk, cfg.temperature)
        draw_greedy = error_fn(sampler, stats, 1, 0.0) if name == "policy" else None
        errors, greedy = [], []
        key = jax.random.fold_in(jax.random.key(cfg.seed), len(results))
        bar = tqdm(total=len(tuples), desc=f"{name}{'' if policy is None else ' ' + os.path.basename(policy)}",
                   unit="tuple", file=sys.stderr, disable=not progress)
        for b, start in enumerate(range(0, len(tuples), cfg.batch)):
            batch = tuples[start:start + cfg.batch]
            obs = {"state": jnp.asarray(np.stack([t.state for t in batch]))}
            if size is not None:
                obs["image"] = jnp.asarray(decode_images([t.image for t in batch], size))
            instr = jnp.asarray(encode_instructions([t.instruction for t in batch], DEFAULT_MAX_LEN))
            a_star = jnp.asarray(np.stack([t.action for t in batch]))
            errors.append(sample_errors(draw, chunk, cfg.max_samples, jax.random.fold_in(key, b), obs, instr, a_star))
            if draw_greedy is not None:
                greedy.append(sample_errors(draw_greedy, 1, 1, key, obs, instr, a_star)[:, 0])
            bar.update(len(batch))
        bar.close()
        curves = best_of_k(np.concatenate(errors), ks)
        mean = curves.mean(axis=0)
        label = name if policy is None else f"{name}:{os.path.basename(os.path.normpath(policy))}"
        results[label] = {"sampler": name, "policy": policy, "k": ks.tolist(), "nrmse": mean.tolist(),
                          "fit": fit_power_law(ks, mean), **bootstrap(curves, ks, cfg.bootstrap, cfg.seed)}
        results[label]["fit"]["b_ci"] = results[label].pop("b_ci")
        if greedy:
            results[label]["greedy_nrmse"] = float(np.concatenate(greedy).mean())
        results[label]["reduction_at_max"] = float(1 - mean[-1] / mean[0])
    return results


def select_tuples(episodes, count: int, seed: int) -> list:
    """Up to `count` (episode, step) pairs spread over episodes: one random step per episode per round."""
    pools = []
    for ep in episodes:
        pools.append(ep)
        if len(pools) >= count:
            break
    chosen, round_ = [], 0
    while len(chosen) < count and any(len(ep) > round_ for ep in pools):
        for ep in pools:
            if len(chosen) >= count:
                break
            order = np.random.default_rng([seed, ep.index]).permutation(len(ep))
            if round_ < len(ep):
                chosen.append((ep, int(order[round_])))
        round_ += 1
    return chosen


def style_axes(ax, xlabel: str, ylabel: str, *, logy: bool = True, title: str | None = None, xticks=None) -> None:
    """The look every scaling plot shares (this sweep's, `sim_scaling`'s, `data_scaling`'s): log x
    (and by default log y, where power laws are straight lines), grid on minor ticks too, labels.
    `xticks`: label exactly these x values, in plain numbers (a sweep's K̂ = 1, 4, 16, ...), instead
    of matplotlib's "3 x 10^0" minor labels on a range under two decades."""
    from matplotlib import ticker

    ax.set_xscale("log")
    if xticks is not None:
        ax.set_xticks(list(xticks))
        ax.xaxis.set_major_formatter(ticker.FuncFormatter(lambda x, _: f"{x:,.0f}"))
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)


def save_figure(fig, path: str, dpi: int = 130) -> None:
    """Lay out, write the PNG atomically, and free the figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=dpi)
    plt.close(fig)


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for i, (label, r) in enumerate(results.items()):
        k, e = np.array(r["k"]), np.array(r["nrmse"])
        lo, hi = np.array(r["nrmse_ci"]).T
        color = f"C{i}"
        ax.fill_between(k, lo, hi, color=color, alpha=0.15, linewidth=0)
        ax.plot(k, e, "o", color=color, markersize=4, label=f"{label} (b = {r['fit']['b']:.3f})")
        ax.plot(k, r["fit"]["a"] * k ** r["fit"]["b"], "-", color=color, linewidth=1)
        if "greedy_nrmse" in r:
            ax.axhline(r["greedy_nrmse"], color=color, linestyle=":", linewidth=1, label=f"{label} greedy")
    style_axes(ax, "samples k", "oracle best-of-k NRMSE", title="Inference-time scaling: action error vs samples")
    save_figure(fig, path)


def report(results: dict, cfg: SweepConfig) -> str:
    lines = ["# Inference-time scaling sweep", "",
             f"Data: `{cfg.data_dir}` ({cfg.split}), {cfg.tuples} tuples, up to {cfg.max_samples} samples each, "
             f"temperature {cfg.temperature}, seed {cfg.seed}.", "",
             "| curve | NRMSE at k=1 | at k=max | reduction | a | b (95% CI) | R² | greedy |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for label, r in results.items():
        f = r["fit"]
        greedy = f"{r['greedy_nrmse']:.4f}" if "greedy_nrmse" in r else ""
        lines.append(f"| {label} | {r['nrmse'][0]:.4f} | {r['nrmse'][-1]:.4f} | {100 * r['reduction_at_max']:.1f}% | "
                     f"{f['a']:.4f} | {f['b']:.4f} ({f['b_ci'][0]:.4f}, {f['b_ci'][1]:.4f}) | {f['r2']:.3f} | {greedy} |")
    lines += ["", "![scaling](scaling.png)", "",
              "Paper reference (OpenVLA on Bridge V2, 1,000 tuples x 10,000 samples): action error falls 59.3% at 10k."]
    return "\n".join(lines) + "\n"


def main_sweep(cfg: SweepConfig, out: str, make_sampler, image_size_of, progress: bool = True) -> dict:
    """Read the tuples, run the sweep, write every output atomically; returns scaling.json's content."""
    from data_pipeline.rlds import ReaderConfig, episode_tuples, iter_episodes
    from data_pipeline.stats import load_or_compute_stats

    require_results_folder(out, "--out", dataclasses.asdict(cfg))
    os.makedirs(out, exist_ok=True)
    reader = ReaderConfig(data_dir=cfg.data_dir, split=cfg.split, seed=cfg.seed, process_index=0, process_count=1)
    stats = load_or_compute_stats(dataclasses.replace(reader, split=cfg.stats_split), out)
    picked = select_tuples(iter_episodes(reader), cfg.tuples, cfg.seed)
    tuples = [list(episode_tuples(ep, stats, (1, 1)))[step] for ep, step in picked]
    if len(tuples) < 2:
        raise ConfigError(f"{cfg.data_dir} ({cfg.split}) gave {len(tuples)} tuples; the sweep needs at least 2")
    results = run_sweep(cfg, tuples, stats, lambda name, policy: make_sampler(name, policy, stats), image_size_of,
                        progress)
    payload = {"tuples": len(tuples), "max_samples": cfg.max_samples, "samplers": results}
    atomic_write_json(os.path.join(out, "scaling.json"), payload)
    plot(results, os.path.join(out, "scaling.png"))
    atomic_write_text(os.path.join(out, "report.md"), report(results, dataclasses.replace(cfg, tuples=len(tuples)))
                      + "\n" + provenance_markdown(provenance(dataclasses.asdict(cfg))))
    # Last, with the results it describes: a failed or cut-off rerun into an old folder leaves the old
    # config beside the old results, not a new one beside them.
    atomic_write_json(os.path.join(out, "config.json"), dataclasses.asdict(cfg))
    return payload
