"""Checkpoints of NNX states (model, optimizer, ...) with orbax, plus a JSON record of what they are.

One checkpoint directory holds numbered steps (`DIR/<step>/`), each with one orbax item per state
tree (`model`, `optimizer`, ...) and a `meta` item: a JSON file with whatever the caller needs to
rebuild the model before restoring, typically the resolved config and the action statistics.

    ckpt = Checkpointer(run_dir + "/checkpoints")
    ckpt.save(step, {"model": nnx.state(model), "optimizer": nnx.state(opt)}, meta={...})
    meta = ckpt.meta()                        # latest step's JSON
    states = ckpt.restore({"model": nnx.state(abstract_model)})   # shapes checked first
    nnx.update(model, states["model"])

Before any array is read, every parameter's shape in the checkpoint is compared with the target
built from the caller's config; a mismatch (or a missing/extra parameter) raises `ConfigError`
naming the parameter and both shapes, instead of orbax's error from deep inside a thread pool.
Generic over models; the base policy's runs use it, the verifier's training runs (`rmjax.train`)
keep their own items in a `checkpoint_manager`.
"""

from __future__ import annotations

import functools
import os
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from rmjax.errors import ConfigError, brief
from rmjax.orbax_quiet import orbax_warnings_off, quiet_abandoned_reads

META = "meta"
# Orbax saves a replicated jax.Array by splitting it among its replicas, one eager slice op (and its
# compile) per replica and shape. For a model's many small arrays (norm scales, biases, adapters) the
# ops cost more than the writes: the tiny verifier's first train-state save on 8 CPU devices took
# 5.9 s that way and 0.7 s with only slices of 1 MiB and up split (later saves: 1.2 s and 0.5 s;
# the 2-core CI-like machine, 2026-12-18). Big replicated arrays are still split among replicas.
MIN_REPLICA_SLICE_BYTES = 1 << 20


@functools.cache
def _register_array_handler() -> None:
    """jax.Arrays saved with the settings above: orbax reads them from its global type-handler
    registry. Once a process, and without orbax's warning that a default is overridden, which every
    command that touches a checkpoint printed (twice in a report)."""
    handler = ocp.type_handlers.ArrayHandler(min_slice_bytes_for_replica_parallel=MIN_REPLICA_SLICE_BYTES)
    with orbax_warnings_off():
        ocp.type_handlers.register_type_handler(jax.Array, handler, override=True)


def item_metadata_tree(item_folder: str):
    """The metadata tree (shapes and dtypes, no arrays) of one item folder of a checkpoint step
    (`DIR/<step>/<item>`). Read from the folder, as a fresh process's manager knows no handler for
    it yet; orbax then warns that the step's own metadata file is not in the item folder, which is
    where it never is."""
    with orbax_warnings_off():  # a relative path gives None, not an error: it read as "nothing to check"
        metadata = ocp.StandardCheckpointer().metadata(os.path.abspath(item_folder)).item_metadata
    return metadata.tree if hasattr(metadata, "tree") else metadata


def checkpoint_manager(directory: str, options: ocp.CheckpointManagerOptions | None = None) -> ocp.CheckpointManager:
    """An orbax CheckpointManager over `directory`, saving jax.Arrays with the settings above."""
    _register_array_handler()
    quiet_abandoned_reads()
    return ocp.CheckpointManager(directory, options=options)


def _to_tree(state: Any) -> Any:
    """An `nnx.State` as a plain nested dict of arrays (what orbax stores); other pytrees as they are."""
    return state.to_pure_dict() if isinstance(state, nnx.State) else state


def _path_key(path) -> str:
    parts = []
    for entry in path:
        for attr in ("key", "name", "idx"):
            if hasattr(entry, attr):
                parts.append(str(getattr(entry, attr)))
                break
        else:
            parts.append(str(entry))
    return "/".join(parts)


def restore_first_of_pair(manager: ocp.CheckpointManager, step: int, item: str, abstract: Any) -> Any:
    """The first tree of item `item` at `step`, an nnx state of a pair saved under keys "0" and "1"
    (`rmjax.train.fit`'s and the converter's (model, optimizer)), read into `abstract` (a tree of
    `jax.ShapeDtypeStruct`s with shardings); the second tree is never read (orbax placeholders).
    A parameter `abstract` lacks, or one the checkpoint lacks, raises (KeyError / ValueError)."""
    on_disk = item_metadata_tree(os.path.join(manager.directory, str(step), item))
    wanted = {_path_key(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    # The target in the checkpoint's own structure (nested dicts with "value" keys for an nnx
    # state): orbax matches placeholders only against the structure it wrote.
    target = jax.tree_util.tree_map_with_path(lambda path, _: wanted[_path_key(path)], on_disk["0"])
    if len(jax.tree_util.tree_leaves(target)) != len(wanted):
        raise ValueError(f"the checkpoint's first tree has {len(jax.tree_util.tree_leaves(target))} arrays, "
                         f"the model {len(wanted)}")
    skip = jax.tree.map(lambda _: ocp.PLACEHOLDER, on_disk["1"])
    placed = jax.tree.map(lambda x: ocp.ArrayRestoreArgs(sharding=x.sharding, dtype=x.dtype), target)
    args = ocp.args.PyTreeRestore({"0": target, "1": skip}, {"0": placed, "1": skip})
    restored = manager.restore(step, args=ocp.args.Composite(**{item: args}))[item]["0"]
    got = {_path_key(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(restored)[0]}
    return jax.tree_util.tree_map_with_path(lambda path, _: got[_path_key(path)], abstract)


def tree_shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    """`{"a/b/kernel": shape}` for every array-like leaf of `tree`."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {_path_key(path): tuple(np.shape(leaf) if not hasattr(leaf, "shape") else leaf.shape)
            for path, leaf in leaves}


def check_shapes(item: str, saved: Mapping[str, tuple], wanted: Mapping[str, tuple], where: str) -> None:
    """Raise `ConfigError` on the first parameter whose shape differs, or that only one side has."""
    for key in sorted(set(saved) | set(wanted)):
        if key not in saved:
            raise ConfigError(f"checkpoint {where}: parameter '{item}/{key}' (shape {wanted[key]}) is not in the "
                              f"checkpoint; the config does not match the one it was saved with")
        if key not in wanted:
            raise ConfigError(f"checkpoint {where}: parameter '{item}/{key}' (shape {saved[key]}) of the checkpoint "
                              f"does not exist in the model built from the config")
        if tuple(saved[key]) != tuple(wanted[key]):
            raise ConfigError(f"checkpoint {where}: parameter '{item}/{key}' has shape {tuple(saved[key])} in the "
                              f"checkpoint but {tuple(wanted[key])} in the model built from the config")


class Checkpointer:
    """A `ocp.CheckpointManager` over named state trees plus a JSON `meta` item per step."""

    def __init__(self, directory: str, max_to_keep: int | None = 3, create: bool = True):
        self.directory = os.path.abspath(directory)
        if not create and not os.path.isdir(self.directory):
            raise ConfigError(f"no checkpoint directory at {self.directory}")
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
        self._manager = checkpoint_manager(self.directory, options)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, states: Mapping[str, Any], meta: Mapping[str, Any]) -> None:
        """Save `states` (name -> `nnx.State` or pytree of arrays) and `meta` (JSON-able) as `step`.

        Orbax writes to a temporary folder and renames it when complete, so a crash mid-save
        leaves the previous steps readable. Saving waits for the write to finish.
        """
        if META in states:
            raise ValueError(f"'{META}' is reserved for the JSON record")
        items = {name: ocp.args.StandardSave(_to_tree(state)) for name, state in states.items()}
        items[META] = ocp.args.JsonSave(dict(meta))
        self._manager.save(int(step), args=ocp.args.Composite(**items), force=True)
        self._manager.wait_until_finished()

    def _step(self, step: int | None) -> int:
        step = self.latest_step() if step is None else int(step)
        if step is None:
            raise ConfigError(f"no checkpoint in {self.directory}")
        if step not in self.all_steps():
            raise ConfigError(f"no checkpoint of step {step} in {self.directory}; it has {self.all_steps()}")
        return step

    def meta(self, step: int | None = None) -> dict[str, Any]:
        """The JSON record saved with `step` (default: the latest)."""
        step = self._step(step)
        self._item_folder(step, META)
        try:
            return dict(self._manager.restore(step, args=ocp.args.Composite(**{META: ocp.args.JsonRestore()}))[META])
        except Exception as e:  # orbax raises many types for damaged files
            raise self._unreadable(step, META, e) from None

    def _item_folder(self, step: int, name: str) -> str:
        path = os.path.join(self.directory, str(step), name)
        if not os.path.isdir(path):
            raise ConfigError(f"checkpoint {self.directory} step {step} has no item '{name}' (an incomplete or "
                              f"damaged checkpoint, or not one of this kind)")
        return path

    def _unreadable(self, step: int, name: str, error: Exception | None = None) -> ConfigError:
        why = f" ({brief(error)})" if error else ""
        return ConfigError(f"checkpoint {self.directory} step {step}: item '{name}' cannot be read{why}; the "
                           f"checkpoint is damaged: restore it from a copy or train again")

    def _saved_shapes(self, step: int, name: str) -> dict[str, tuple[int, ...]]:
        """Shapes of item `name` of `step`, from orbax's metadata alone (no array is read).

        Read from the item's folder rather than `CheckpointManager.item_metadata`, which only
        knows items whose handler this manager has already used (not so in a fresh process).
        """
        path = self._item_folder(step, name)
        try:
            shapes = tree_shapes(item_metadata_tree(path))
        except Exception as e:  # orbax raises many types for damaged files
            raise self._unreadable(step, name, e) from None
        if not shapes:  # what orbax gives for a truncated metadata file, not a config mismatch
            raise self._unreadable(step, name)
        return shapes

    def restore(self, targets: Mapping[str, Any], step: int | None = None) -> dict[str, Any]:
        """Restore the named items into the structure of `targets` (concrete or abstract states).

        Returns name -> a state of the target's type (an `nnx.State` for an `nnx.State`) holding
        the checkpoint's arrays. Only the named items are read, so a model can be restored
        without its optimizer.
        """
        step = self._step(step)
        where = f"{self.directory} step {step}"
        args = {}
        for name, target in targets.items():
            check_shapes(name, self._saved_shapes(step, name), tree_shapes(_to_tree(target)), where)
            tree = _to_tree(target)
            # Restore onto this process's first device unless the target says where: a checkpoint
            # written on another machine (CPU here, GPU there) records a sharding that cannot apply.
            here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
            abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype,
                                                                   sharding=getattr(x, "sharding", None) or here), tree)
            args[name] = ocp.args.StandardRestore(abstract)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(**args))
        except Exception as e:  # orbax raises many types for damaged files
            raise self._unreadable(step, "/".join(targets), e) from None
        out = {}
        for name, target in targets.items():
            if isinstance(target, nnx.State):
                # Copy the target's State (variable types and metadata), then fill in the arrays.
                state = jax.tree.map(lambda x: x, target)
                nnx.replace_by_pure_dict(state, restored[name])
                out[name] = state
            else:
                out[name] = restored[name]
        return out

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
