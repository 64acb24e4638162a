"""A small reward model over action tokens and image colour, for testing the training loop's
mechanics (resume, signals, sharding) quickly; the real verifier has its own tests."""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx

from rmjax.train import Task

V = 512
init = nnx.initializers.normal(0.02)


class ToyReward(nnx.Module):
    def __init__(self, rngs: nnx.Rngs, width: int = 32):
        p = nnx.with_partitioning
        self.embed = nnx.Embed(V, width, embedding_init=p(init, ("vocab", "embed")), rngs=rngs)
        self.image = nnx.Linear(3, width, kernel_init=p(init, (None, "embed")), rngs=rngs)
        self.up = nnx.Linear(width, 4 * width, kernel_init=p(init, ("embed", "mlp")), rngs=rngs)
        self.down = nnx.Linear(4 * width, width, kernel_init=p(init, ("mlp", "embed")), rngs=rngs)
        self.head = nnx.Linear(width, 1, kernel_init=p(init, ("embed", None)), rngs=rngs)

    def __call__(self, image, tokens):
        """image float [G, 3] (mean colour), tokens int [G, K, 7] -> rewards [G, K]."""
        h = self.embed(tokens).mean(-2) + self.image(image)[:, None, :]
        h = h + self.down(jax.nn.gelu(self.up(h)))
        return self.head(h)[..., 0]


def prepare(batch: dict) -> dict:
    return {"image": batch["image"].astype(np.float32).mean((1, 2)) / 255.0,
            "tokens": batch["action_tokens"], "nrmse": batch["nrmse"], "valid": batch["valid"]}


def task() -> Task:
    return Task(build_model=lambda rngs: ToyReward(rngs), forward=lambda m, b: m(b["image"], b["tokens"]),
                prepare=prepare)
