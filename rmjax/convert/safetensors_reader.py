"""Read a Hugging Face safetensors checkpoint one tensor at a time, as numpy, without PyTorch.

A checkpoint folder holds either one `model.safetensors` or shards listed by
`model.safetensors.index.json` (`{"weight_map": {tensor name: shard file}}`). `SafetensorsFolder`
indexes the names, shapes and dtypes of every tensor from the file headers alone, and `read(name)`
returns one tensor as a fresh numpy array (bf16 as `ml_dtypes.bfloat16`).

Why each read opens and closes its file: the safetensors library memory-maps a file for as long as
its handle lives, and every page a read touches stays mapped, so it counts in the process's
resident memory. Kept open over a whole 7B shard, those pages add a second copy of the checkpoint
to the converter's footprint; opened per tensor, only the tensor being read is ever mapped.
"""

from __future__ import annotations

import json
import os
from typing import Iterator

import numpy as np

from rmjax.errors import ConfigError, DataError

SINGLE = "model.safetensors"
INDEX = "model.safetensors.index.json"


def _safe_open(path: str):
    try:
        from safetensors import safe_open
    except ImportError as e:  # optional dependency: only checkpoint import needs it
        raise ConfigError("reading safetensors checkpoints needs the 'safetensors' package: "
                          "pip install safetensors") from e
    try:
        return safe_open(path, framework="np")
    except Exception as e:  # the library raises its own error types for damaged headers
        raise DataError(f"cannot read safetensors header: {type(e).__name__}: {e}", source=path) from e


class SafetensorsFile:
    """One `.safetensors` file: `{name: (shape, dtype)}` from its header; `read(name)` per tensor."""

    def __init__(self, path: str):
        if not os.path.isfile(path):
            raise DataError("safetensors file does not exist", source=path)
        self.path = path
        with _safe_open(path) as f:
            self.entries = {name: (tuple(f.get_slice(name).get_shape()), f.get_slice(name).get_dtype())
                            for name in f.keys()}

    def read(self, name: str) -> np.ndarray:
        if name not in self.entries:
            raise DataError(f"tensor {name!r} is not in this file", source=self.path)
        with _safe_open(self.path) as f:
            try:
                # get_tensor copies out of the mapping, so the array outlives the closed file.
                return f.get_tensor(name)
            except Exception as e:
                raise DataError(f"tensor {name!r}: cannot read ({type(e).__name__}: {e})", source=self.path) from e


class SafetensorsFolder:
    """Every tensor of a checkpoint folder (single file or sharded), readable one at a time.

    `files`: the files to read; default `model.safetensors`, or the shards of
    `model.safetensors.index.json` when that exists. A shard the index names but the folder lacks is
    a `DataError` naming the shard and one tensor that lives in it.
    """

    def __init__(self, folder: str, single: str = SINGLE, index: str = INDEX):
        self.folder = os.path.abspath(folder)
        if not os.path.isdir(self.folder):
            raise ConfigError(f"checkpoint folder {folder!r} does not exist")
        index_path = os.path.join(self.folder, index)
        single_path = os.path.join(self.folder, single)
        self._where: dict[str, SafetensorsFile] = {}
        if os.path.isfile(index_path):
            try:
                with open(index_path) as f:
                    weight_map = json.load(f)["weight_map"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise DataError(f"not a safetensors index ({type(e).__name__}: {e})", source=index_path) from e
            shards: dict[str, list[str]] = {}
            for name, shard in weight_map.items():
                shards.setdefault(shard, []).append(name)
            for shard, names in sorted(shards.items()):
                path = os.path.join(self.folder, shard)
                if not os.path.isfile(path):
                    raise DataError(f"shard {shard!r} listed by {index} is missing (it holds {len(names)} tensors, "
                                    f"e.g. {sorted(names)[0]!r})", source=self.folder)
                file = SafetensorsFile(path)
                absent = sorted(set(names) - set(file.entries))
                if absent:
                    raise DataError(f"shard {shard!r} lacks tensor {absent[0]!r} that {index} places there",
                                    source=self.folder)
                for name in names:
                    self._where[name] = file
        elif os.path.isfile(single_path):
            file = SafetensorsFile(single_path)
            self._where = {name: file for name in file.entries}
        else:
            raise DataError(f"no {single} and no {index}: not a safetensors checkpoint", source=self.folder)

    def __contains__(self, name: str) -> bool:
        return name in self._where

    def names(self) -> list[str]:
        return sorted(self._where)

    def shape(self, name: str) -> tuple[int, ...]:
        return self._where[name].entries[name][0]

    def dtype(self, name: str) -> str:
        """The safetensors dtype code, e.g. "F32", "F16", "BF16"."""
        return self._where[name].entries[name][1]

    def read(self, name: str) -> np.ndarray:
        if name not in self._where:
            raise DataError(f"tensor {name!r} is not in the checkpoint", source=self.folder)
        return self._where[name].read(name)

    def files(self) -> list[str]:
        return sorted({f.path for f in self._where.values()})

    def nbytes(self) -> int:
        """Total size of the checkpoint's files on disk."""
        return sum(os.path.getsize(p) for p in self.files())

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())
