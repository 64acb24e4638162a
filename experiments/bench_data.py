"""Throughput of the RLDS reader: decoded `(s, a*, I)` tuples per second on this machine's CPU.

    python experiments/bench_data.py [--data-dir DIR] [--epochs 4] [--image-size 224]
        [--synthetic-episodes 40] [--synthetic-steps 25] [--out bench_data.json]

Measures three things per dataset: episodes read and validated (images still encoded), tuples
with images decoded and resized to `--image-size`, and the first-batch latency. Datasets: the
real Bridge debug set (64x64 JPEG) when found, and a synthetic 256x256 set (the release's size)
written with our tfds writer into a temporary folder. Prints a markdown table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import numpy as np

from data_pipeline.rlds import ReaderConfig, iter_episodes, iter_tuples
from data_pipeline.rlds_writer import bridge_features, make_episode, write_rlds
from rmjax.actions import BRIDGE_V2_STATS

DEFAULT_DEBUG = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "bridge_debug",
                             "bridge_dataset", "1.0.0")


def synthetic_dataset(folder: str, episodes: int, steps: int, size: int = 256) -> str:
    rng = np.random.default_rng(0)
    # Smooth images with noise compress like camera frames, not like white noise.
    yy, xx = np.mgrid[0:size, 0:size]
    def ep(i):
        base = ((xx + yy + 7 * i) % 256).astype(np.uint8)
        frames = np.stack([np.stack([base, base[::-1], base.T], -1)] * steps)
        frames = np.clip(frames + rng.integers(0, 8, frames.shape), 0, 255).astype(np.uint8)
        return make_episode(images={"image_0": frames}, states=rng.normal(size=(steps, 7)),
                            actions=np.c_[rng.normal(0, 0.01, size=(steps, 6)), rng.integers(0, 2, (steps, 1))],
                            instruction=f"task {i % 5}")
    return write_rlds(folder, {"train": (ep(i) for i in range(episodes))}, bridge_features((size, size)))


def measure(label: str, path: str, epochs: int, image_size: int) -> dict:
    cfg = ReaderConfig(data_dir=path, image_size=(image_size, image_size), process_index=0, process_count=1)
    t0 = time.perf_counter()
    n_ep = n_steps = 0
    for _ in range(epochs):
        for ep in iter_episodes(cfg):
            n_ep += 1
            n_steps += len(ep)
    encoded = time.perf_counter() - t0
    t0 = time.perf_counter()
    first = None
    n_tuples = 0
    for _ in range(epochs):
        for tup in iter_tuples(cfg, BRIDGE_V2_STATS):
            tup.pixels()
            n_tuples += 1
            if first is None:
                first = time.perf_counter() - t0
    decoded = time.perf_counter() - t0
    return {"dataset": label, "path": path, "epochs": epochs, "steps": n_steps, "image_size": image_size,
            "encoded_steps_per_s": n_steps / encoded, "episodes_per_s": n_ep / encoded,
            "decoded_tuples_per_s": n_tuples / decoded, "first_tuple_s": first}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", default=DEFAULT_DEBUG, help="a real Bridge-format dataset (skipped if absent)")
    p.add_argument("--epochs", type=int, default=4, help="passes over each dataset")
    p.add_argument("--image-size", type=int, default=224, help="decoded image side")
    p.add_argument("--synthetic-episodes", type=int, default=40)
    p.add_argument("--synthetic-steps", type=int, default=25)
    p.add_argument("--out", default="bench_data.json")
    args = p.parse_args(argv)

    results = []
    if os.path.isdir(args.data_dir):
        results.append(measure("real Bridge V2 debug (64x64)", os.path.abspath(args.data_dir), args.epochs,
                               args.image_size))
    else:
        print(f"note: {args.data_dir} not found, real-data row skipped", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        path = synthetic_dataset(tmp, args.synthetic_episodes, args.synthetic_steps)
        label = f"synthetic 256x256 ({args.synthetic_episodes} episodes x {args.synthetic_steps} steps)"
        results.append(measure(label, path, args.epochs, args.image_size))
    machine = f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}"
    print(f"| dataset | steps read | encoded steps/s | decoded tuples/s ({args.image_size}²) | first tuple (s) |")
    print("| --- | --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['dataset']} | {r['steps']} | "
              f"{r['encoded_steps_per_s']:.0f} | {r['decoded_tuples_per_s']:.0f} | {r['first_tuple_s']:.2f} |")
    with open(args.out, "w") as f:
        json.dump({"machine": machine, "results": results}, f, indent=2)
    print(f"machine: {machine}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
