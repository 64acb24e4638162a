"""Preference generation throughput: comparisons/s, device part alone and end to end.

    python experiments/bench_prefs.py [--policy random|RUN] [--n 64] [--k 8] [--batch-size 256]
        [--episodes 200] [--steps 25] [--image-size 64] [--out bench_prefs.json]

1. device: sampling N candidates + k-means to K for a batch of states, jitted, timed over
   repeated batches after a warm-up (what the accelerator does, inputs already on device);
2. end to end: `data_pipeline.generate.generate` over a synthetic Bridge-format dataset written
   to a temporary folder (reading, image decoding, sampling, clustering, shard writing).
comparisons = C(K,2) per group minus ties and pairs involving a duplicate-masked slot. The
paper-scale target is 20M comparisons in under an hour on one H100 (5,556/s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from data_pipeline.preferences import comparison_counts, make_clusterer
from rmjax.actions import BRIDGE_V2_STATS
from rmjax.instructions import encode_instructions


def make_sampler(policy: str, sampler: str, stats):
    from rmjax.policy_io import make_sampler as by_kind

    return by_kind("random" if policy == "random" else sampler, policy, stats)


def device_throughput(sampler, n, k, batch, image_size, iters=10) -> dict:
    cluster = make_clusterer(BRIDGE_V2_STATS, k)
    rng = np.random.default_rng(0)
    obs = {"state": jnp.asarray(rng.normal(size=(batch, 7)), jnp.float32),
           "image": jnp.asarray(rng.integers(0, 255, size=(batch, image_size, image_size, 3)), jnp.uint8)}
    instr = jnp.asarray(encode_instructions(["put carrot on plate"] * batch))
    a_star = jnp.asarray(rng.normal(0, 0.01, size=(batch, 7)), jnp.float32)

    @jax.jit
    def step(key):
        s_key, c_key = jax.random.split(key)
        return cluster(c_key, sampler.sample(s_key, obs, instr, n, 1.0).astype(jnp.float32), a_star)

    out = jax.block_until_ready(step(jax.random.key(0)))  # compile
    t0 = time.perf_counter()
    for i in range(iters):
        out = step(jax.random.key(i + 1))
    out = jax.block_until_ready(out)
    dt = time.perf_counter() - t0
    _, err, valid = (np.asarray(x) for x in out)
    comps = sum(comparison_counts(e, v)[0] for e, v in zip(err, valid))
    return {"groups_per_s": batch * iters / dt, "comparisons_per_s": comps * iters / dt,
            "comparisons_per_group": comps / batch}


def synthetic(folder, episodes, steps, size) -> str:
    from data_pipeline.rlds_writer import bridge_features, make_episode, write_rlds  # TensorFlow side

    rng = np.random.default_rng(1)
    eps = (make_episode(images={"image_0": rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)},
                        states=rng.normal(size=(steps, 7)),
                        actions=np.c_[rng.normal(0, 0.01, size=(steps, 6)), rng.integers(0, 2, (steps, 1))],
                        instruction=f"task {i % 8}") for i in range(episodes))
    return write_rlds(folder, {"train": eps}, bridge_features((size, size)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="random", help="'random' or a policy run directory")
    p.add_argument("--sampler", default="policy", choices=("policy", "gaussian"))
    p.add_argument("--n", type=int, default=64)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--out", default="bench_prefs.json")
    p.add_argument("--device-only", action="store_true",
                   help="skip the end-to-end run (it reads RLDS, which needs TensorFlow on the machine)")
    args = p.parse_args(argv)

    sampler = make_sampler(args.policy, args.sampler, BRIDGE_V2_STATS)
    size = getattr(getattr(sampler, "base", sampler), "image_size", None) or (args.image_size, args.image_size)
    device = device_throughput(sampler, args.n, args.k, args.batch_size, size[0])
    e2e = end_to_end(args) if not args.device_only else None
    machine = {"platform": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
               "host": f"{platform.machine()}, {os.cpu_count()} cores"}
    hours_20m = 20e6 / device["comparisons_per_s"] / 3600
    print("| path | groups/s | comparisons/s | 20M comparisons would take |")
    print("| --- | --- | --- | --- |")
    print(f"| device (sample N={args.n} + k-means K={args.k}, batch {args.batch_size}) | {device['groups_per_s']:.0f} | "
          f"{device['comparisons_per_s']:.0f} | {hours_20m:.2f} h |")
    if e2e:
        print(f"| end to end ({e2e['groups']} tuples, {args.image_size}² images, incl. compile) | "
              f"{e2e['groups_per_s']:.0f} | {e2e['comparisons_per_s']:.0f} | "
              f"{20e6 / e2e['comparisons_per_s'] / 3600:.2f} h |")
    print(f"policy: {args.policy} ({args.sampler}); machine: {machine}")
    with open(args.out, "w") as f:
        json.dump({"args": vars(args), "machine": machine, "device": device, "end_to_end": e2e}, f, indent=2)
    return 0


def end_to_end(args) -> dict:
    from data_pipeline.generate import PrefsConfig, generate, summarize_prefs  # TensorFlow side

    with tempfile.TemporaryDirectory() as tmp:
        data = synthetic(os.path.join(tmp, "data"), args.episodes, args.steps, args.image_size)
        cfg = PrefsConfig(data_dir=data, policy=args.policy, sampler="random" if args.policy == "random" else args.sampler,
                          n=args.n, k=args.k, batch_size=args.batch_size, groups_per_shard=4096)
        out = os.path.join(tmp, "prefs")
        t0 = time.perf_counter()
        generate(cfg, out, 0, lambda stats: make_sampler(args.policy, args.sampler, stats))
        dt = time.perf_counter() - t0
        summary = summarize_prefs(out)
    return {"groups_per_s": summary["groups"] / dt, "comparisons_per_s": summary["comparisons"] / dt,
            "seconds": dt, "groups": summary["groups"], "comparisons": summary["comparisons"]}


if __name__ == "__main__":
    sys.exit(main())
