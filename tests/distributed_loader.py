"""One epoch of the grouped loader as one of two `jax.distributed` CPU processes (ShardByJaxProcess).

    python tests/distributed_loader.py PROCESS_ID PORT PREFS OUT_JSON
"""

import json
import os
import sys

pid, port, prefs, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402

jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid)

from data_pipeline.loader import LoaderConfig, make_loader  # noqa: E402

cfg = LoaderConfig(prefs, groups_per_batch=4, image_size=(8, 8), seed=3, drop_remainder=False)  # grain shards
seen = [(int(e), int(s)) for batch in make_loader(cfg) for e, s in zip(batch["episode"], batch["step"])]
with open(out, "w") as f:
    json.dump({"process": jax.process_index(), "count": jax.process_count(), "seen": seen}, f)
