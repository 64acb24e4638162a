"""`make demo`: the data stage of rmjax on the real Bridge V2 debug episodes.

It validates the debug episodes (when the shared folder is present), caches their action
statistics next to the run's outputs, and streams a few `(s, a*, I)` tuples with their action
tokens. The full flow (sim demos -> policy -> preferences -> verifier -> reports) as one demo is
issue 7's; its stages run one by one today with the commands in README.md and BENCHMARKS.md.
Outputs go to `runs/demo/` (resolved config, summary JSON, report).
"""

from __future__ import annotations

import dataclasses
import os
import sys

from data_pipeline.rlds import ReaderConfig, iter_tuples
from data_pipeline.stats import load_or_compute_stats
from data_pipeline.summary import summarize
from rmjax.actions import encode
from rmjax.errors import EXIT_USER_ERROR, UserError
from rmjax.fileio import atomic_write_json, atomic_write_text

HERE = os.path.dirname(os.path.abspath(__file__))
DEBUG_SET = os.path.join(HERE, "..", "..", "shared", "data", "bridge_debug", "bridge_dataset", "1.0.0")
NOT_BUILT = ["closed-loop evaluation and latency tables (issue 6)", "verifier reports, data scaling and the "
             "one-command end-to-end demo (issue 7)", "LLaVA / RoboMonkey checkpoint import (issue 8)"]
VOCAB = 32000  # LLaMA's text vocabulary: action tokens are ids 31744..31999


def main(out: str = os.path.join("runs", "demo")) -> int:
    data_dir = os.path.abspath(os.environ.get("RMJAX_DEMO_DATA", DEBUG_SET))
    if not os.path.isdir(data_dir):
        print(f"demo: no dataset at {data_dir}; set RMJAX_DEMO_DATA to a Bridge-format RLDS folder "
              f"(e.g. one written by 'rmjax sim demos').", file=sys.stderr)
        return EXIT_USER_ERROR
    os.makedirs(out, exist_ok=True)
    cfg = ReaderConfig(data_dir=data_dir, split="train", image_size=(224, 224), process_index=0, process_count=1)
    atomic_write_json(os.path.join(out, "config.json"), dataclasses.asdict(cfg))
    try:
        summaries = {split: summarize(dataclasses.replace(cfg, split=split), progress=True) for split in ("train", "val")}
        stats = load_or_compute_stats(cfg, out)
        tuples = [t for _, t in zip(range(3), iter_tuples(cfg, stats))]
    except UserError as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    atomic_write_json(os.path.join(out, "summary.json"), summaries)
    lines = ["# rmjax demo", "", f"Dataset: `{data_dir}`", ""]
    for split, s in summaries.items():
        lines.append(f"- {split}: {s['episodes']} episodes, {s['steps']} steps, {s['instructions']} instructions, "
                     f"images {s['image_shape']}, skipped {s['skipped_episodes']}")
    lines += ["", "First tuples (train, seeded order):", "", "| episode | step | instruction | action tokens |",
              "| --- | --- | --- | --- |"]
    for t in tuples:
        lines.append(f"| {t.episode_index} | {t.step} | {t.instruction} | {encode(t.action, VOCAB, stats).tolist()} |")
    lines += ["", "Not built yet: " + "; ".join(NOT_BUILT) + "."]
    report = "\n".join(lines) + "\n"
    atomic_write_text(os.path.join(out, "report.md"), report)
    print(report)
    print(f"wrote {out}/config.json, summary.json, report.md and the cached action statistics")
    return 0


if __name__ == "__main__":
    sys.exit(main())
