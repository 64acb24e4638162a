"""What `rmjax data inspect` reports: one validating pass over a split, summarized as a dict."""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from rmjax.actions import ActionStats
from rmjax.errors import DataError
from data_pipeline.images import decode_image
from data_pipeline.rlds import (ReaderConfig, SkipCounter, iter_episodes, open_builder, validate_schema,
                                whole_split)


def summarize(cfg: ReaderConfig, progress: bool = False) -> dict:
    """Counts, schema facts and action statistics of `cfg.split`, read whole, in one pass.

    `progress` draws a bar on stderr (stdout stays clean for the JSON)."""
    cfg = whole_split(cfg)
    builder = open_builder(cfg.data_dir)
    schema = validate_schema(builder, cfg.image_key, cfg.split)
    skips = SkipCounter()
    episodes = steps = truncated = 0
    lengths, instructions, actions, states = [], set(), [], []
    first_image = None
    bar = tqdm(total=builder.info.splits[cfg.split].num_examples, unit="ep", file=sys.stderr,
               disable=not progress, desc=f"inspect {cfg.split}")
    for ep in iter_episodes(cfg, skips, schema=schema):
        bar.update(1)
        episodes += 1
        steps += len(ep)
        truncated += ep.truncated
        lengths.append(len(ep))
        instructions.update(ep.instructions)
        actions.append(ep.actions)
        states.append(ep.states)
        if first_image is None:
            first_image = ep.images[0]
    bar.update(skips.episodes)
    bar.close()
    if episodes == 0 and cfg.on_bad == "error":
        raise DataError("the split has no episodes", source=cfg.data_dir, split=cfg.split)
    image_shape = list(schema.image_shape)
    if None in image_shape and first_image is not None:  # open spec: report what the data holds
        image_shape = list(decode_image(first_image).shape)
    return {
        "data_dir": str(builder.data_dir),
        "dataset": builder.info.name,
        "version": str(builder.info.version),
        "split": cfg.split,
        "episodes": episodes,
        "steps": steps,
        "instructions": len(instructions),
        "episode_length": ({"min": min(lengths), "mean": float(np.mean(lengths)), "max": max(lengths)}
                           if lengths else None),
        "truncated_episodes": truncated,
        "image_keys": list(schema.image_keys),
        "image_shape": image_shape,
        "action_stats": ActionStats.from_actions(np.concatenate(actions)).to_dict() if actions else None,
        "state_stats": ActionStats.from_actions(np.concatenate(states)).to_dict() if states else None,
        "skipped_episodes": skips.episodes,
        "skipped_reasons": dict(skips.reasons),
    }
