"""Closed-loop evaluation in sim_mjx: every selector on the same seeded initial states, all envs at once.

    rmjax eval sim --task TASK|all --policy RUN [--verifier RUN] --selectors greedy,robomonkey,...
        --envs 64 --seed S --out OUT

writes `OUT/metrics.json` (per task and selector: episodes, successes, success rate with a 95%
Wilson interval, and `steps`, the horizon every episode ran), `OUT/report.md` with a table and
`OUT/success.png`, and last the resolved `OUT/config.json`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from experiments.provenance import provenance, provenance_markdown
from rmjax import actions
from rmjax.errors import ConfigError
from rmjax.fileio import atomic_write_figure, atomic_write_json, atomic_write_text, require_results_folder
from rmjax.instructions import encode_instructions

SELECTORS = ("greedy", "sample", "robomonkey", "sample-verify", "majority", "random", "sim-oracle")
NEEDS_VERIFIER = ("robomonkey", "sample-verify")
ORACLE_GRIPPERS = ("vote", "both")  # sim oracle: the voted gripper only, or each candidate also flipped


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    tasks: tuple[str, ...]
    policy: str
    verifier: str | None = None
    selectors: tuple[str, ...] = ("greedy", "robomonkey")
    envs: int = 64
    seed: int = 0
    num_samples: int = 5  # N̂
    num_candidates: int = 16  # K̂
    temperature: float = 1.0
    horizon: int | None = None  # None: the env's episode length
    lookahead: int = 1  # sim oracle: control steps each candidate is tried for
    oracle_grippers: str = "vote"  # sim oracle: "vote" (RoboMonkey's candidates) or "both" (each also flipped)
    attention: str | None = None  # the verifier's attention when scoring; None: as it was trained

    def __post_init__(self):
        from rmjax.models.decoder import check_attention_name
        from sim_mjx.tasks import TASKS

        check_attention_name(self.attention)
        if not self.tasks or not self.selectors:
            raise ConfigError(f"need at least one task and one selector, got tasks {list(self.tasks)} and "
                              f"selectors {list(self.selectors)}")
        if (self.horizon is not None and self.horizon < 1) or self.temperature < 0:
            raise ConfigError(f"need --horizon >= 1 (got {self.horizon}) and --temperature >= 0 "
                              f"(got {self.temperature})")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown:
            raise ConfigError(f"unknown tasks {unknown}; choose from {sorted(TASKS)}")
        bad = [s for s in self.selectors if s not in SELECTORS]
        if bad:
            raise ConfigError(f"unknown selectors {bad}; available: {', '.join(SELECTORS)}")
        if any(s in NEEDS_VERIFIER for s in self.selectors) and not self.verifier:
            raise ConfigError(f"selectors {[s for s in self.selectors if s in NEEDS_VERIFIER]} need --verifier RUN")
        if self.oracle_grippers not in ORACLE_GRIPPERS:
            raise ConfigError(f"--oracle-grippers must be vote or both, got {self.oracle_grippers!r}")
        if self.num_candidates < 1 or self.num_samples < 2 or self.envs < 1 or self.lookahead < 1:
            raise ConfigError(f"need --k-candidates >= 1 (got {self.num_candidates}), --n-samples >= 2 (got "
                              f"{self.num_samples}), --envs >= 1 (got {self.envs}) and --lookahead >= 1 "
                              f"(got {self.lookahead})")


def check_verifier_fits(run_dir: str, policy) -> None:
    """Stop before any compile when the verifier cannot judge this policy's actions or frames.

    Its action tokens must mean the same actions (the statistics of the preferences it was trained
    on equal the policy's: the 256 bins span q01..q99 of those), and the frames the env renders for
    the policy must be at least the verifier's input size (we downsample, never upsample).
    """
    from data_pipeline.loader import load_stats
    from rmjax.actions import ActionStats
    from rmjax.train import read_run_config

    resolved = read_run_config(run_dir)
    loader = resolved.get("loader") or {}
    stats_dir = loader.get("stats_dir") or loader.get("prefs_dir")
    if "action_stats" in resolved:  # what `rmjax verifier train` records; older runs name their prefs folder
        trained, where = ActionStats.from_dict(resolved["action_stats"]), f"{run_dir}/config.json"
    elif stats_dir and os.path.exists(os.path.join(stats_dir, "stats.json")):
        trained, where = load_stats(stats_dir), stats_dir
    else:
        trained = None  # a converted checkpoint carries no training statistics: nothing to compare
    for name in ("q01", "q99") if trained is not None else ():
        a, b = np.asarray(getattr(trained, name)), np.asarray(getattr(policy.stats, name))
        if not np.allclose(a, b, rtol=1e-5, atol=1e-7):
            raise ConfigError(
                f"verifier {run_dir!r} and the policy use different action vocabularies: {name} of the "
                f"verifier's training data ({where}) is {np.round(a, 5).tolist()}, the policy's is "
                f"{np.round(b, 5).tolist()}; train the verifier on preferences from the policy's dataset")
    need = int(resolved["model"]["vit"]["image_size"])
    have = int(policy.image_size[0])
    if have < need:
        raise ConfigError(f"verifier {run_dir!r} takes {need}x{need} images but the policy's frames are "
                          f"{have}x{have}; use a verifier trained at <= {have} px or a policy at >= {need} px")


def scoring_config(run_dir: str, attention: str | None) -> tuple[dict, VerifierConfig]:  # noqa: F821 (imported below)
    """(the verifier run's resolved config, its model config scoring with `attention`: None, as
    trained); a choice this process cannot run is a `ConfigError` naming the run."""
    from rmjax.models.verifier import VerifierConfig, with_attention
    from rmjax.train import read_run_config

    resolved = read_run_config(run_dir)
    return resolved, with_attention(VerifierConfig.from_dict(resolved["model"]), attention, f"verifier {run_dir!r}")


def verifier_scorer(run_dir: str, stats, instruction: str, attention: str | None = None):
    """score_fn(obs, instructions, candidates [B, K, 7]) -> scores [B, K] from a verifier run, higher
    is better for either loss (`rmjax.losses.preference_scores`), its attention `attention` (None: as
    trained). Its `bounds` list the bound scorer that holds the weights (`run_task` passes them to
    its compiled step as arguments)."""
    from experiments.verifier_cli import verifier_task
    from rmjax import config as config_lib
    from rmjax.losses import preference_scores
    from rmjax.models.bound import bind
    from rmjax.models.verifier import prompt_builder
    from rmjax.train import TrainConfig, load_trained

    resolved, model_cfg = scoring_config(run_dir, attention)
    train_cfg = config_lib.from_dict(TrainConfig, resolved["train"])
    model, _ = load_trained(verifier_task(model_cfg, train_cfg.seed), train_cfg, run_dir)
    vocab = model_cfg.vocab_size
    one = prompt_builder(model_cfg.tokenizer, vocab)([instruction])
    bound = bind(*nnx.split(model))

    def score(obs, instructions, candidates):
        from rmjax.prompt import PromptBatch

        b = candidates.shape[0]
        prompt = PromptBatch(jnp.broadcast_to(one.prefix_ids, (b,) + one.prefix_ids.shape[1:]),
                             jnp.broadcast_to(one.prefix_mask, (b,) + one.prefix_mask.shape[1:]),
                             one.suffix_ids, one.image_index)
        rewards = bound(obs["image"], prompt, actions.encode(candidates, vocab, stats))
        return preference_scores(rewards, train_cfg.loss)

    score.bounds = [bound]
    return score


def make_selector(name: str, policy, score_fn, stats, cfg: EvalConfig, env=None):
    from rmjax import select

    if name == "greedy":
        return select.Greedy(policy)
    if name == "sample":
        return select.RandomChoice(policy, num_samples=1, temperature=cfg.temperature)  # one sample at T
    if name == "robomonkey":
        return select.RoboMonkey(policy, score_fn, stats, cfg.num_samples, cfg.num_candidates, cfg.temperature)
    if name == "sample-verify":
        return select.SampleAndVerify(policy, score_fn, cfg.num_candidates, cfg.temperature)
    if name == "majority":
        return select.MajorityVote(policy, cfg.num_candidates, cfg.temperature)
    if name == "sim-oracle":
        from sim_mjx.oracle import SimOracle

        propose = select.RoboMonkey(policy, None, stats, cfg.num_samples, cfg.num_candidates, cfg.temperature).candidates
        return SimOracle(env, propose, cfg.lookahead, both_grippers=cfg.oracle_grippers == "both")
    return select.RandomChoice(policy, cfg.num_candidates, cfg.temperature)


def run_task(task: str, cfg: EvalConfig, policy, make_score) -> dict:
    from sim_mjx.env import make_env, physics_jit
    from sim_mjx.tasks import TASK_NAMES

    from rmjax.models.bound import as_arguments, bounds_of

    env = make_env(task, image_size=policy.image_size[0])
    instr = jnp.asarray(encode_instructions([env.instruction] * cfg.envs, policy.instruction_len))
    score_fn = make_score(env.instruction) if cfg.verifier else None
    # The models' weights enter the compiled step as its arguments: closed over, they would be
    # constants of the program (a 7B verifier's 14 GB).
    bounds = bounds_of(policy, score_fn)
    weights = [b.leaves for b in bounds]
    out = {}
    for name in cfg.selectors:
        selector = make_selector(name, policy, score_fn, policy.stats, cfg, env)
        needs_state = getattr(selector, "needs_env_state", False)

        def select_action(key, state, selector=selector, needs_state=needs_state):
            """Render, observe, select: the action [B, 7] for `state`'s envs."""
            obs = {"image": env.render(state), "state": env.observation(state)}
            return selector.select(key, obs, instr, *((state,) if needs_state else ()))

        # Two programs a control step: the selector's, and the physics step, compiled once per task
        # and shared by every selector (about a minute of compiling on a CPU; it was once per selector
        # while the two were one program). physics_jit for the selector's too: the oracle steps copies.
        act = physics_jit(lambda key, state, weights, fn=select_action: as_arguments(bounds, weights, fn, key, state))

        # The same starts for every selector; each task its own (most share the source's xy range,
        # and pooled intervals count the tasks' episodes as independent).
        task_key = jax.random.fold_in(jax.random.key(cfg.seed), TASK_NAMES.index(task))
        state = env.jit.reset(jax.random.fold_in(task_key, 0), cfg.envs)
        key = jax.random.fold_in(task_key, 1)
        horizon = env.config.max_episode_steps if cfg.horizon is None else cfg.horizon
        for t in range(horizon):
            state = env.jit.step(state, act(jax.random.fold_in(key, t), state, weights))
        success = np.asarray(env.jit.success(state))
        k = int(success.sum())
        out[name] = {"episodes": cfg.envs, "successes": k, "success_rate": k / cfg.envs,
                     "wilson_95": wilson(k, cfg.envs), "steps": horizon}
        print(f"eval {task} {name}: {k}/{cfg.envs}", file=sys.stderr)
    return out


def plot(metrics: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(metrics)
    selectors = list(next(iter(metrics.values())))
    width = 0.8 / len(selectors)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(tasks) * len(selectors) / 2), 4.0))
    for i, s in enumerate(selectors):
        rates = [metrics[t][s]["success_rate"] for t in tasks]
        lo = [r - metrics[t][s]["wilson_95"][0] for t, r in zip(tasks, rates)]
        hi = [metrics[t][s]["wilson_95"][1] - r for t, r in zip(tasks, rates)]
        ax.bar(np.arange(len(tasks)) + i * width, rates, width, yerr=[lo, hi], capsize=3, label=s)
    ax.set_xticks(np.arange(len(tasks)) + width * (len(selectors) - 1) / 2)
    ax.set_xticklabels([t.replace("_", " ") for t in tasks], fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (95% Wilson)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=120)
    plt.close(fig)


def start(policy_run: str, verifier_run: str | None, out: str, cfg) -> tuple:
    """Load the policy, check the verifier against it (before any compile), make `out`; the resolved
    config is written last, beside the results it describes, by the caller.

    Returns (policy, make_score) with make_score(instruction) -> score_fn, or None without a verifier.
    """
    from rmjax.policy_io import load_policy

    require_results_folder(out, "--out", dataclasses.asdict(cfg))
    policy = load_policy(policy_run)
    if verifier_run:
        check_verifier_fits(verifier_run, policy)
        if cfg.attention:  # a choice this process cannot run fails here, not after the first compile
            scoring_config(verifier_run, cfg.attention)
    make_score = ((lambda instruction: verifier_scorer(verifier_run, policy.stats, instruction, cfg.attention))
                  if verifier_run else None)
    os.makedirs(out, exist_ok=True)
    return policy, make_score


def evaluate(cfg: EvalConfig, out: str) -> dict:
    policy, make_score = start(cfg.policy, cfg.verifier, out, cfg)
    metrics = {task: run_task(task, cfg, policy, make_score) for task in cfg.tasks}
    atomic_write_json(os.path.join(out, "metrics.json"), metrics)
    plot(metrics, os.path.join(out, "success.png"))
    lines = ["# Closed-loop evaluation", "", f"Policy `{cfg.policy}`, verifier `{cfg.verifier}`, {cfg.envs} envs per "
             f"task, seed {cfg.seed}, N̂={cfg.num_samples}, K̂={cfg.num_candidates}, T={cfg.temperature}.", "",
             "| task | selector | successes | rate | 95% Wilson |", "| --- | --- | --- | --- | --- |"]
    for task, per in metrics.items():
        for name, m in per.items():
            lo, hi = m["wilson_95"]
            lines.append(f"| {task} | {name} | {m['successes']}/{m['episodes']} | {m['success_rate']:.3f} | "
                         f"[{lo:.3f}, {hi:.3f}] |")
    lines += ["", "![success](success.png)", ""] + verdict_lines(metrics)
    lines += ["", provenance_markdown(provenance(dataclasses.asdict(cfg)))]
    atomic_write_text(os.path.join(out, "report.md"), "\n".join(lines))
    atomic_write_json(os.path.join(out, "config.json"), dataclasses.asdict(cfg))
    return metrics


def pooled(metrics: dict) -> dict:
    """Per selector, successes and episodes summed over tasks, with the Wilson interval of the pool."""
    names = list(next(iter(metrics.values())))
    out = {}
    for name in names:
        k = sum(per[name]["successes"] for per in metrics.values())
        n = sum(per[name]["episodes"] for per in metrics.values())
        out[name] = {"successes": k, "episodes": n, "success_rate": k / n, "wilson_95": wilson(k, n)}
    return out


def verdict(selector: dict, baseline: dict) -> str:
    """'beats', 'ahead, not significant', 'level' or 'behind', from the pooled rates and 95% intervals."""
    if selector["wilson_95"][0] > baseline["wilson_95"][1]:
        return "beats"
    if selector["success_rate"] > baseline["success_rate"]:
        return "ahead, not significant"
    return "level" if selector["success_rate"] == baseline["success_rate"] else "behind"


def verdict_lines(metrics: dict) -> list[str]:
    """The report's plain statement of which selectors beat greedy decoding, pooled over tasks."""
    pool = pooled(metrics)
    if "greedy" not in pool:
        return []
    g = pool["greedy"]
    lines = ["## Against greedy decoding, pooled over tasks", "",
             f"greedy: {g['successes']}/{g['episodes']} ({g['success_rate']:.3f}, 95% [{g['wilson_95'][0]:.3f}, "
             f"{g['wilson_95'][1]:.3f}]). 'beats' needs the selector's interval entirely above greedy's.", ""]
    for name, m in pool.items():
        if name != "greedy":
            lines.append(f"- {name}: {m['successes']}/{m['episodes']} ({m['success_rate']:.3f}, 95% "
                         f"[{m['wilson_95'][0]:.3f}, {m['wilson_95'][1]:.3f}]): **{verdict(m, g)}**")
    return lines
