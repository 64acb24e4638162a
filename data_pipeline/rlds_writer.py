"""Writing Bridge-format RLDS datasets with tensorflow-datasets.

Used by sim_mjx to export demos and by the tests to make datasets of their own (good and bad).
The result is an ordinary tfds dataset directory, `OUT/<name>/<version>/`, that `rlds.open_builder`
and `tfds.builder_from_directory` read like real Bridge V2.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import tempfile
from typing import Iterable, Mapping, Sequence

import numpy as np

from rmjax.actions import ACTION_DIM
from rmjax.errors import ConfigError
from rmjax.fileio import require_folder
from data_pipeline.tf_cpu import tfds

STEP_FLOAT_FEATURES = ("reward", "discount")
STEP_BOOL_FEATURES = ("is_first", "is_last", "is_terminal")


BRIDGE_VIEWS = tuple(f"image_{i}" for i in range(4))  # the release's camera views; missing ones are zeros


def bridge_features(image_size: tuple[int, int] = (64, 64), image_keys: Sequence[str] = ("image_0",),
                    language_embedding: bool = False, action_shape=(ACTION_DIM,), state_shape=(ACTION_DIM,),
                    drop: Sequence[str] = ()) -> tfds.features.FeaturesDict:
    """The Bridge RLDS feature spec (DESIGN.md §3). `drop` removes step features by path, e.g.
    `"action"` or `"observation/state"`, and the shapes can be overridden, to make bad datasets."""
    h, w = image_size
    observation = {k: tfds.features.Image(shape=(h, w, 3), encoding_format="jpeg") for k in image_keys}
    observation["state"] = tfds.features.Tensor(shape=tuple(state_shape), dtype=np.float32)
    step = {
        "observation": observation,
        "action": tfds.features.Tensor(shape=tuple(action_shape), dtype=np.float32),
        "language_instruction": tfds.features.Text(),
        **{k: tfds.features.Scalar(dtype=np.float32) for k in STEP_FLOAT_FEATURES},
        **{k: tfds.features.Scalar(dtype=np.bool_) for k in STEP_BOOL_FEATURES},
    }
    if language_embedding:
        step["language_embedding"] = tfds.features.Tensor(shape=(512,), dtype=np.float32)
    for path in drop:
        parent, _, leaf = path.rpartition("/")
        (step[parent] if parent else step).pop(leaf)
    metadata = {"file_path": tfds.features.Text(), "episode_id": tfds.features.Scalar(dtype=np.int32),
                **{f"has_{k}": tfds.features.Scalar(dtype=np.bool_) for k in BRIDGE_VIEWS},
                "has_language": tfds.features.Scalar(dtype=np.bool_)}
    return tfds.features.FeaturesDict({"steps": tfds.features.Dataset(step), "episode_metadata": metadata})


def make_episode(images: Mapping[str, np.ndarray], states: np.ndarray, actions: np.ndarray,
                 instruction: str | Sequence[str], episode_id: int = 0, file_path: str = "",
                 truncated: bool = False) -> dict:
    """One RLDS episode from arrays: `images[key] [T, H, W, 3] uint8`, `states [T, 7]`, `actions [T, 7]`.

    Flags follow RLDS: `is_first` on step 0, `is_last`/`is_terminal` and reward 1 on the final step
    (unless `truncated`). Shapes are not checked here, so tests can write malformed records.
    """
    n = len(actions)
    texts = [instruction] * n if isinstance(instruction, str) else list(instruction)
    steps = []
    for t in range(n):
        last = t == n - 1 and not truncated
        steps.append({
            "observation": {**{k: v[t] for k, v in images.items()}, "state": np.asarray(states[t], np.float32)},
            "action": np.asarray(actions[t], np.float32),
            "language_instruction": texts[t],
            "reward": np.float32(1.0 if last else 0.0), "discount": np.float32(1.0),
            "is_first": t == 0, "is_last": last, "is_terminal": last,
        })
    meta = {"file_path": file_path, "episode_id": np.int32(episode_id),
            **{f"has_{k}": k in images for k in BRIDGE_VIEWS}, "has_language": bool(texts and texts[0])}
    return {"steps": steps, "episode_metadata": meta}


def _fit_to_spec(episode: dict, features: tfds.features.FeaturesDict) -> dict:
    """Drop the fields of an episode that the feature spec leaves out (for the `drop=` variants), and
    write the camera views the spec has but the episode lacks as zeros, as Bridge does (its
    `has_image_i` flags, set by `make_episode`, still say which views are real)."""
    def prune(value, spec):
        if isinstance(spec, tfds.features.FeaturesDict):
            return {k: prune(value[k], spec[k]) for k in spec.keys() if k in value}
        return value
    step_spec = features["steps"].feature
    views = [k for k in step_spec["observation"].keys() if k.startswith("image_")]

    def fill(step):
        obs = step["observation"]
        blank = {k: np.zeros(step_spec["observation"][k].shape, np.uint8) for k in views if k not in obs}
        return dict(step, observation={**obs, **blank}) if blank else step
    return {"steps": [prune(fill(s), step_spec) for s in episode["steps"]],
            "episode_metadata": prune(episode["episode_metadata"], features["episode_metadata"])}


def check_target(out_dir: str, name: str = "bridge_dataset", version: str = "1.0.0") -> None:
    """Raises `ConfigError` unless `out_dir` can take a new dataset `name/version`: a dataset already
    there, or `out_dir` itself a dataset's folder (the reader would then find two), is refused, so a
    caller can check before minutes of work rather than after."""
    require_folder(out_dir, "--out")
    root = os.path.abspath(out_dir)
    final = os.path.join(root, name, version)
    if os.path.exists(final):
        raise ConfigError(f"{final} already exists; choose another output folder or remove it first")
    for below in (root, *(os.path.join(root, d) for d in (os.listdir(root) if os.path.isdir(root) else ()))):
        if os.path.isfile(os.path.join(below, "dataset_info.json")):
            raise ConfigError(f"{out_dir!r} already holds a dataset ({below}); give a new or empty output folder")


def write_rlds(out_dir: str, splits: Mapping[str, Iterable[dict]], features: tfds.features.FeaturesDict | None = None,
               name: str = "bridge_dataset", version: str = "1.0.0", overwrite: bool = False) -> str:
    """Write `splits` (split name -> episodes from `make_episode`) to `out_dir/name/version`.

    Episode order is kept (shuffling disabled), so an episode's index in its split is its position
    here. The dataset is built in a temporary folder and renamed into place when complete, so an
    interrupted write leaves nothing behind. Returns the version directory.
    """
    features = features or bridge_features()
    final = os.path.join(os.path.abspath(out_dir), name, version)
    if not overwrite:
        check_target(out_dir, name, version)
    os.makedirs(os.path.dirname(final), exist_ok=True)
    tmp_root = tempfile.mkdtemp(dir=os.path.dirname(final), prefix=f".{version}.tmp-")
    try:
        # tfds takes (key, example) pairs; keys in write order keep the order (shuffling is off).
        split_data = {split: ((i, _fit_to_spec(ep, features)) for i, ep in enumerate(episodes))
                      for split, episodes in splits.items()}
        with contextlib.redirect_stdout(sys.stderr):  # tfds reports progress on stdout
            builder = tfds.dataset_builders.store_as_tfds_dataset(
                name=name, version=version, features=features, split_datasets=split_data,
                data_dir=tmp_root, disable_shuffling=True,
                description="Bridge-format RLDS episodes written by rmjax (data_pipeline.rlds_writer).")
        built = str(builder.data_dir)
        if os.path.exists(final):
            shutil.rmtree(final)
        os.replace(built, final)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return final
