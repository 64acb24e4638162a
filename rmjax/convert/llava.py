"""Import a LLaVA-1.5 Hugging Face checkpoint into an rmjax verifier run.

    HF folder (config.json, safetensors, tokenizer.json, preprocessor_config.json)
      ── hf_config ──> VerifierConfig        (+ optional PEFT adapter: kept as LoRA, or merged)
      ── one tensor at a time: read (numpy) -> transpose/reshape -> param dtype -> its slot
      ── RUN/config.json + RUN/checkpoints/0/{state, meta}  (the layout `rmjax verifier train` writes)

The run holds step 0 of a fresh training state: the converted model plus a zero optimizer state
(Adam's moments and counters all start at zero), so `rmjax.train.load_trained`,
`experiments.closed_loop.verifier_scorer` and `rmjax.train.fit` (continued training) restore it
like any trained run.

Weight layout (HF `[out, in]` linear weights become our `[in, out]` kernels):

| ours | LLaVA-1.5 (canonical name; prefixes of every transformers version are accepted) |
| --- | --- |
| vit.patch_embed.kernel `[p*p*3, D]` | vision_tower.embeddings.patch_embedding.weight `[D, 3, p, p]`, `(row, col, channel)` order |
| vit.class_embed, vit.pos_embed | embeddings.class_embedding, embeddings.position_embedding.weight (CLS at 0) |
| vit.ln_pre | pre_layrnorm (CLIP's spelling) |
| vit.blocks[i].{ln1, q, k, v, o, ln2, fc1, fc2} | encoder.layers.i.{layer_norm1, self_attn.{q,k,v,out}_proj, layer_norm2, mlp.fc1, mlp.fc2} |
| projector.linear_{1,2} | multi_modal_projector.linear_{1,2} (zero bias when the checkpoint has none) |
| decoder.embed_tokens | language_model.embed_tokens.weight |
| decoder.layers[i].{attn_norm, attn.{q,k,v,o}, mlp_norm, mlp.{gate,up,down}} | layers.i.{input_layernorm, self_attn.*_proj, post_attention_layernorm, mlp.*_proj} |
| decoder.norm | language_model.norm |
| head.{kernel, bias} | `--reward-head` file, else N(0, 0.02) from the seed and a zero bias |

Not read: CLIP's layers after `vision_feature_layer` and its post-layernorm (LLaVA never uses
them), the LM head (`lm_head.weight`, tied or not: the verifier has a reward head instead), rotary
`inv_freq` and `position_ids` buffers. Any other tensor is an error: the checkpoint is not LLaVA-1.5.
HF's LLaMA q/k weights are already in the rotate-half layout our rotary uses, so none is permuted.

Memory: the target state is built abstractly (shapes only); each tensor is read alone, converted
once into its final dtype and layout, and kept; the file is closed between reads. Peak host
memory is the converted state plus about two copies of the largest tensor (`experiments/bench_convert.py`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import shutil
import zipfile
from typing import Any, Callable

import numpy as np

from rmjax.convert import hf_config
from rmjax.convert.peft_adapter import Adapter, load_adapter
from rmjax.convert.safetensors_reader import SafetensorsFile, SafetensorsFolder
from rmjax.errors import ConfigError, DataError

LORA_MODES = ("keep", "merge")
_HF_VIT = {"ln1": "layer_norm1", "ln2": "layer_norm2", "q": "self_attn.q_proj", "k": "self_attn.k_proj",
           "v": "self_attn.v_proj", "o": "self_attn.out_proj", "fc1": "mlp.fc1", "fc2": "mlp.fc2"}
_HF_DEC = {"q": "self_attn.q_proj", "k": "self_attn.k_proj", "v": "self_attn.v_proj", "o": "self_attn.o_proj",
           "gate": "mlp.gate_proj", "up": "mlp.up_proj", "down": "mlp.down_proj"}
_HF_NORM = {"attn_norm": "input_layernorm", "mlp_norm": "post_attention_layernorm"}
_IGNORED = re.compile(r"^(lm_head\.weight|vision_tower\.post_layernorm\.(weight|bias)|"
                      r".*\.rotary_emb\.inv_freq|vision_tower\.embeddings\.position_ids)$")
_VIT_LAYER = re.compile(r"^vision_tower\.encoder\.layers\.(\d+)\.")


def canonical(name: str) -> str:
    """A LLaVA tensor name in one spelling whatever transformers version saved it:
    `model.language_model.X` (>= 4.52), `language_model.model.X` (older) -> `language_model.X`;
    `language_model.lm_head` -> `lm_head`; `vision_tower.vision_model.X` -> `vision_tower.X`."""
    parts = name.split(".")
    if parts[0] == "model" and len(parts) > 1 and parts[1] in ("vision_tower", "language_model",
                                                                  "multi_modal_projector"):
        name = ".".join(parts[1:])
    if name.startswith("language_model.model."):
        name = "language_model." + name[len("language_model.model."):]
    if name.startswith("language_model.lm_head."):
        name = name[len("language_model."):]
    if name.startswith("vision_tower.vision_model."):
        name = "vision_tower." + name[len("vision_tower.vision_model."):]
    return name


# ---------------------------------------------------------------------------------------------
# Our parameter path -> the checkpoint tensor it comes from


@dataclasses.dataclass(frozen=True)
class Source:
    """Where one parameter comes from: canonical tensor `name` and how it is laid out there."""

    name: str
    kind: str  # "linear" ([out, in] -> [in, out]), "conv" (patch embedding), "same"
    lora: tuple[int, str] | None = None  # (layer, target) of the decoder projection this kernel is


def source_of(path: tuple) -> Source | None:
    """The checkpoint tensor behind our parameter at `path` (a pure-dict key path); None for
    parameters no checkpoint has (reward head, LoRA adapters)."""
    p = tuple(path)
    if p[0] == "vit":
        if p[1] == "patch_embed":
            return Source("vision_tower.embeddings.patch_embedding.weight", "conv")
        if p[1] == "class_embed":
            return Source("vision_tower.embeddings.class_embedding", "same")
        if p[1] == "pos_embed":
            return Source("vision_tower.embeddings.position_embedding.weight", "same")
        if p[1] == "ln_pre":
            return Source(f"vision_tower.pre_layrnorm.{'weight' if p[2] == 'scale' else 'bias'}", "same")
        if p[1] == "blocks":
            layer, module, leaf = p[2], p[3], p[4]
            base = f"vision_tower.encoder.layers.{layer}.{_HF_VIT[module]}"
            if module in ("ln1", "ln2"):
                return Source(f"{base}.{'weight' if leaf == 'scale' else 'bias'}", "same")
            kernel = leaf == "kernel"
            return Source(f"{base}.{'weight' if kernel else 'bias'}", "linear" if kernel else "same")
    if p[0] == "projector":
        leaf = p[2]
        return Source(f"multi_modal_projector.{p[1]}.{'weight' if leaf == 'kernel' else 'bias'}",
                      "linear" if leaf == "kernel" else "same")
    if p[0] == "decoder":
        if p[1] == "embed_tokens":
            return Source("language_model.embed_tokens.weight", "same")
        if p[1] == "norm":
            return Source("language_model.norm.weight", "same")
        if p[1] == "layers":
            layer, module = p[2], p[3]
            if module in _HF_NORM:
                return Source(f"language_model.layers.{layer}.{_HF_NORM[module]}.weight", "same")
            target, leaf = p[4], p[5:]
            if leaf in (("kernel",), ("base", "kernel")):
                return Source(f"language_model.layers.{layer}.{_HF_DEC[target]}.weight", "linear", (layer, target))
            return None  # lora_a / lora_b
    if p[0] == "head":
        return None
    raise ConfigError(f"converter: no checkpoint source known for parameter {'/'.join(map(str, p))}")


def expected_shape(source: Source, target_shape: tuple, patch: int) -> tuple:
    """The shape the checkpoint tensor must have to give a parameter of `target_shape`."""
    if source.kind == "linear":
        return tuple(target_shape[::-1])
    if source.kind == "conv":
        return (target_shape[1], 3, patch, patch)
    return tuple(target_shape)


def to_target(x: np.ndarray, source: Source, patch: int) -> np.ndarray:
    """Checkpoint layout -> ours, as a view where possible (the single copy is the dtype cast)."""
    if source.kind == "linear":
        return x.T
    if source.kind == "conv":
        return x.transpose(2, 3, 1, 0).reshape(patch * patch * 3, x.shape[0])
    return x


# ---------------------------------------------------------------------------------------------
# Reward head


def load_reward_head(path: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """A linear head `D -> 1` from a `.safetensors` or `.npz` file -> (kernel `[D, 1]`, bias `[1]`).

    The file holds one tensor whose name ends in `weight` (PyTorch `nn.Linear(D, 1)`: `[1, D]`) or
    `kernel` (`[D, 1]`), or a `[D]` vector; and optionally one ending in `bias` (1 value, else 0).
    """
    if not os.path.isfile(path):
        raise ConfigError(f"reward head file {path!r} does not exist")
    if path.endswith(".npz"):
        try:
            with np.load(path) as f:
                tensors = {k: f[k] for k in f.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:  # not an npz, or one holding objects
            raise DataError(f"not a readable .npz of arrays ({e})", source=path) from None
    else:
        file = SafetensorsFile(path)
        tensors = {k: file.read(k) for k in file.entries}
    weights = [k for k in tensors if k.endswith(("weight", "kernel"))]
    biases = [k for k in tensors if k.endswith("bias")]
    if len(weights) != 1 or len(biases) > 1:
        raise DataError(f"a reward head file needs exactly one '*weight'/'*kernel' tensor and at most one '*bias'; "
                        f"found {sorted(tensors)}", source=path)
    w = np.asarray(tensors[weights[0]], np.float32)
    if w.shape in ((1, width), (width,)):
        kernel = w.reshape(width, 1)
    elif w.shape == (width, 1):
        kernel = w
    else:
        raise DataError(f"reward head tensor {weights[0]!r} has shape {w.shape}; expected [1, {width}] (weight), "
                        f"[{width}, 1] (kernel) or [{width}] for the decoder width {width}", source=path)
    bias = np.zeros((1,), np.float32)
    if biases:
        b = np.asarray(tensors[biases[0]], np.float32).reshape(-1)
        if b.shape != (1,):
            raise DataError(f"reward head tensor {biases[0]!r} has shape {tensors[biases[0]].shape}; expected [1]",
                            source=path)
        bias = b
    return kernel, bias


# ---------------------------------------------------------------------------------------------
# Config


def _resolve_tokenizer(spec: str, hf_dir: str) -> str:
    """"auto": the checkpoint's tokenizer.json if it has one, else the built-in byte tokenizer."""
    from rmjax import tokenizer as tok_lib

    if spec == "auto":
        path = os.path.join(hf_dir, "tokenizer.json")
        return path if os.path.isfile(path) else tok_lib.BUILTIN
    if spec != tok_lib.BUILTIN and os.path.isdir(spec):
        spec = os.path.join(spec, "tokenizer.json")
    if spec != tok_lib.BUILTIN and not os.path.isfile(spec):
        raise ConfigError(f"--tokenizer {spec!r}: no such tokenizer.json (or use 'auto' or 'byte')")
    return spec


def verifier_config(hf_dir: str, *, tokenizer: str = "auto", lora=None, dtype: str = "float32",
                    param_dtype: str = "float32"):
    """The `VerifierConfig` of the checkpoint in `hf_dir` (and the parsed `config.json`)."""
    from rmjax.models.verifier import VerifierConfig

    if not os.path.isdir(hf_dir):
        raise ConfigError(f"--hf-dir {hf_dir!r} is not a folder (a Hugging Face checkpoint folder: config.json and "
                          f"*.safetensors, as saved by save_pretrained)")
    where = os.path.join(hf_dir, "config.json")
    hf = hf_config.read_json(where, "checkpoint config")
    hf_config.check_architecture(hf, where)
    vit = hf_config.vision_config(hf, where)
    pre_path = os.path.join(hf_dir, "preprocessor_config.json")
    pre = hf_config.read_json(pre_path, "image processor config") if os.path.isfile(pre_path) else None
    vit = dataclasses.replace(vit, **hf_config.preprocessing(pre, vit.image_size, pre_path))
    decoder = hf_config.decoder_config(hf, where)
    cfg = VerifierConfig(vit=vit, decoder=decoder, lora=lora, tokenizer=_resolve_tokenizer(tokenizer, hf_dir),
                         dtype=dtype, param_dtype=param_dtype,
                         action_vocab=hf_config.action_vocab(hf, decoder.vocab_size))
    return cfg, hf


def _fmt(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return str(value)


def _leaves(cfg, prefix: str = "") -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_leaves(v, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = v
    return out


def train_overrides(cfg) -> tuple[str | None, list[str] | None]:
    """(preset, `--set model.KEY=VALUE` items) that rebuild `cfg` in `rmjax verifier train`: how a
    converted model is named on that command line. (None, None) when no preset reaches it: `--set`
    applies one item at a time and validates each step, so some configs (a 28 px image with 7 px
    patches from a 32/8 preset, say) cannot be reached through valid intermediate configs."""
    from rmjax import config as config_lib
    from rmjax.models.verifier import PRESETS

    candidates = []
    for name, preset in PRESETS.items():
        items = ["model.lora=none"] if preset.lora is not None and cfg.lora is None else []
        want, have = _leaves(cfg), _leaves(preset)
        items += [f"model.{key}={_fmt(value)}" for key, value in want.items() if key not in have or have[key] != value]
        candidates.append((len(items), name, items))
    for _, name, items in sorted(candidates, key=lambda c: c[0]):
        for order in (items, items[::-1]):
            try:
                if config_lib.apply_overrides(PRESETS[name], [i[len("model."):] for i in order]) == cfg:
                    return name, list(order)
            except ConfigError:
                continue
    return None, None


# ---------------------------------------------------------------------------------------------
# Conversion


def _abstract_state(model_cfg, seed: int):
    """(graphdef, abstract nnx.State of (model, optimizer)) exactly as `rmjax.train.build_state` makes it."""
    from flax import nnx

    from rmjax.models.lora import trainable_filter
    from rmjax.models.verifier import KeySequence, Verifier
    from rmjax.train import TrainConfig, make_optimizer

    tx = make_optimizer(TrainConfig())  # the optimizer's state structure does not depend on its settings
    with nnx.use_eager_sharding(False):
        abstract = nnx.eval_shape(lambda: (lambda m: (m, nnx.Optimizer(m, tx, wrt=trainable_filter(model_cfg.lora))))(
            Verifier(model_cfg, rngs=KeySequence(seed))))
    return nnx.split(abstract)


def _walk(tree: dict, prefix: tuple = ()):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _walk(value, prefix + (key,))
        else:
            yield prefix + (key,), value


def _set(tree: dict, path: tuple, value) -> None:
    for key in path[:-1]:
        tree = tree[key]
    tree[path[-1]] = value


def _np_dtype(name: str):
    import ml_dtypes

    return {"float32": np.float32, "bfloat16": ml_dtypes.bfloat16}[name]


def _save_step0(folder: str, state, meta: dict) -> None:
    """Step 0 in `fit`'s checkpoint layout (items "state" and "meta"), without a second copy in memory.

    Three orbax defaults would each add about one more copy of the model to peak memory, measured
    on CPU: the numpy handler deep-copies every host array before writing (a guard against the
    caller mutating it meanwhile; nothing does here, the save is synchronous), which also
    materializes the zero optimizer moments; OCDBT buffers the written data; and a whole-array
    chunk is compressed in one piece. So: no copy, plain zarr (no OCDBT), 16 MB chunks. The
    trainer's `StandardRestore` reads this format like its own.
    """
    import jax
    import orbax.checkpoint as ocp

    from rmjax.orbax_quiet import orbax_warnings_off

    registry = ocp.type_handlers.create_type_handler_registry(
        (np.ndarray, ocp.type_handlers.NumpyHandler(deepcopy_host_arrays=False)),
        (jax.Array, ocp.type_handlers.ArrayHandler()))  # unused; registered so orbax does not warn
    handlers = {"state": ocp.PyTreeCheckpointHandler(type_handler_registry=registry, use_ocdbt=False),
                "meta": ocp.JsonCheckpointHandler()}
    save_args = jax.tree.map(lambda _: ocp.SaveArgs(chunk_byte_size=16 * 2 ** 20), state)
    options = ocp.CheckpointManagerOptions(enable_async_checkpointing=False)
    # orbax warns it skips merging OCDBT checkpoints: this layout is non-OCDBT on purpose (see above).
    with orbax_warnings_off(), ocp.CheckpointManager(folder, options=options, item_handlers=handlers) as manager:
        manager.save(0, args=ocp.args.Composite(state=ocp.args.PyTreeSave(state, save_args=save_args),
                                                meta=ocp.args.JsonSave(meta)), force=True)
        manager.wait_until_finished()


def convert(hf_dir: str, out: str, *, lora_adapter: str | None = None, lora_mode: str = "keep", new_lora=None,
            reward_head: str | None = None, tokenizer: str = "auto", dtype: str = "float32",
            param_dtype: str = "float32", seed: int = 0, progress: Callable[[str], None] | None = None) -> dict:
    """Convert the LLaVA-1.5 checkpoint in `hf_dir` into the run folder `out` (see the module docstring).

    `lora_adapter`: a PEFT adapter folder, kept as our LoRA (`lora_mode="keep"`, trained further
    by `rmjax verifier train`) or folded into the base kernels (`"merge"`, `W + s B A`).
    `new_lora`: a `LoRAConfig` for fresh adapters (B = 0, so the model computes the checkpoint's
    function) when there is no adapter to import. `reward_head`: a head file (`load_reward_head`);
    without one the head is N(0, 0.02) from `seed` with a zero bias. Returns a JSON-able summary.
    """
    from flax import nnx

    from rmjax import tokenizer as tok_lib
    from rmjax.fileio import atomic_write_text
    from rmjax.train import TrainConfig, resolved

    if lora_mode not in LORA_MODES:
        raise ConfigError(f"lora mode must be one of {LORA_MODES}, got {lora_mode!r}")
    if lora_adapter and new_lora is not None:
        raise ConfigError("give either a LoRA adapter to import or a new LoRA rank, not both")
    hf_dir = os.path.abspath(hf_dir)
    out = os.path.abspath(out)
    if os.path.exists(os.path.join(out, "checkpoints")) or os.path.exists(os.path.join(out, "config.json")):
        raise ConfigError(f"--out {out!r} already holds a run; convert into a new folder")
    model_cfg, hf = verifier_config(hf_dir, tokenizer=tokenizer, lora=new_lora, dtype=dtype, param_dtype=param_dtype)
    weights = SafetensorsFolder(hf_dir)
    adapter: Adapter | None = load_adapter(lora_adapter, canonical) if lora_adapter else None
    if adapter is not None and lora_mode == "keep":
        model_cfg = dataclasses.replace(model_cfg, lora=adapter.lora_config(model_cfg.decoder.num_layers))
    tok_lib.load_tokenizer(model_cfg.tokenizer, model_cfg.vocab_size)  # fails here, not at training time

    names = {canonical(n): n for n in weights.names()}
    graphdef, abstract = _abstract_state(model_cfg, seed)
    pure = abstract.to_pure_dict()
    patch, used_vit = model_cfg.vit.patch_size, model_cfg.vit.num_used_layers
    where = f"checkpoint {hf_dir}"

    # Pass 1, headers only: every parameter's tensor exists with the right shape, before any read.
    plan, consumed = [], set()
    for path, leaf in _walk(pure[0]):
        src = source_of(path)
        if src is None:
            continue
        if src.name not in names:
            if src.name.startswith("multi_modal_projector.") and src.name.endswith(".bias") \
                    and not hf_config.projector_bias(hf):
                plan.append((path, None, leaf))  # a bias-free projector: zeros
                continue
            raise DataError(f"tensor {src.name!r} (for parameter {'/'.join(map(str, path))}, shape "
                            f"{expected_shape(src, leaf.shape, patch)}) is not in the checkpoint", source=hf_dir)
        have = tuple(weights.shape(names[src.name]))
        want = expected_shape(src, leaf.shape, patch)
        if have != want:
            raise ConfigError(f"{where}: tensor {names[src.name]!r} has shape {list(have)} but the model built from "
                              f"its config.json needs {list(want)} (for parameter {'/'.join(map(str, path))})")
        plan.append((path, src, leaf))
        consumed.add(src.name)
    unused = []
    for canon, name in names.items():
        if canon in consumed:
            continue
        m = _VIT_LAYER.match(canon)
        if _IGNORED.match(canon) or (m and int(m.group(1)) >= used_vit):
            unused.append(name)
            continue
        raise ConfigError(f"{where}: tensor {name!r} (shape {list(weights.shape(name))}) is not part of a LLaVA-1.5 "
                          f"checkpoint as config.json describes it; unknown architecture?")
    if adapter is not None:
        for (layer, target), (a, b) in adapter.tensors.items():
            src = source_of(("decoder", "layers", layer, "attn" if target in "qkvo" else "mlp", target, "kernel"))
            base = tuple(weights.shape(names[src.name]))
            if (adapter.weights.shape(b)[0], adapter.weights.shape(a)[1]) != base:
                raise ConfigError(f"adapter {lora_adapter}: tensors {a!r} {list(adapter.weights.shape(a))} and {b!r} "
                                  f"{list(adapter.weights.shape(b))} do not fit {names[src.name]!r} {list(base)}")

    # Pass 2: one tensor at a time, straight into its final layout and dtype.
    target_dtype = _np_dtype(model_cfg.param_dtype)
    for i, (path, src, leaf) in enumerate(plan):
        if src is None:
            _set(pure[0], path, np.zeros(leaf.shape, target_dtype))
            continue
        x = to_target(weights.read(names[src.name]), src, patch)
        if adapter is not None and lora_mode == "merge" and src.lora in adapter.tensors:
            a_name, b_name = adapter.tensors[src.lora]
            a, b = adapter.weights.read(a_name).astype(np.float32), adapter.weights.read(b_name).astype(np.float32)
            x = x.astype(np.float32) + adapter.scale * (a.T @ b.T)  # kernel + s (B A)^T, in fp32
        _set(pure[0], path, np.ascontiguousarray(x, dtype=target_dtype))
        del x
        if progress and (i + 1) % 50 == 0:
            progress(f"{i + 1}/{len(plan)} tensors")

    # Parameters no checkpoint holds.
    rng = np.random.default_rng(seed)
    width = model_cfg.decoder.width
    if reward_head:
        kernel, bias = load_reward_head(reward_head, width)
    else:
        kernel, bias = rng.normal(0.0, 0.02, (width, 1)), np.zeros((1,))
    pure[0]["head"]["kernel"] = kernel.astype(target_dtype)
    pure[0]["head"]["bias"] = bias.astype(target_dtype)
    for path, leaf in list(_walk(pure[0])):
        if path[-1] not in ("lora_a", "lora_b") or isinstance(leaf, np.ndarray):
            continue
        layer, target = path[2], path[4]
        if adapter is not None:
            a_name, b_name = adapter.tensors[(layer, target)]
            value = adapter.weights.read(a_name if path[-1] == "lora_a" else b_name).T
        elif path[-1] == "lora_a":  # PEFT's init: U(-1/sqrt(in), 1/sqrt(in)); B = 0 keeps the base function
            value = rng.uniform(-1.0, 1.0, leaf.shape) / np.sqrt(leaf.shape[0])
        else:
            value = np.zeros(leaf.shape)
        _set(pure[0], path, np.ascontiguousarray(value, dtype=target_dtype))
    # A fresh optimizer: Adam's moments, its step counters and the schedule's count all start at
    # zero. np.zeros pages are only materialized when written, so these cost no memory here.
    for path, leaf in list(_walk(pure[1])):
        _set(pure[1], path, np.zeros(leaf.shape, leaf.dtype))

    nnx.replace_by_pure_dict(abstract, pure)
    os.makedirs(out, exist_ok=True)
    if model_cfg.tokenizer != tok_lib.BUILTIN:  # the run keeps its own copy: it must not depend on hf_dir
        folder = os.path.join(out, "tokenizer")
        os.makedirs(folder, exist_ok=True)
        for name in ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json"):
            src_path = os.path.join(os.path.dirname(model_cfg.tokenizer), name)
            if os.path.isfile(src_path):
                shutil.copyfile(src_path, os.path.join(folder, name))
        shutil.copyfile(model_cfg.tokenizer, os.path.join(folder, "tokenizer.json"))
        model_cfg = dataclasses.replace(model_cfg, tokenizer=os.path.join(folder, "tokenizer.json"))
    preset, overrides = train_overrides(model_cfg)
    source = {"hf_dir": hf_dir, "files": [os.path.basename(p) for p in weights.files()], "bytes": weights.nbytes(),
              "image_token_id": hf_config.image_token_id(hf),
              "lora_adapter": lora_adapter and os.path.abspath(lora_adapter),
              "lora_mode": lora_mode if lora_adapter else None,
              "reward_head": reward_head and os.path.abspath(reward_head), "seed": seed}
    _save_step0(os.path.join(out, "checkpoints"), abstract, {"step": 0, "converted_from": hf_dir})
    # config.json last: a run folder with one is complete.
    record = resolved(TrainConfig(seed=seed), model=model_cfg, preset=None, converted_from=source)
    atomic_write_text(os.path.join(out, "config.json"), json.dumps(json.loads(json.dumps(record)), indent=2,
                                                                   sort_keys=True) + "\n")
    n_params = sum(int(np.prod(leaf.shape)) for _, leaf in _walk(pure[0]))
    return {"run": out, "params": n_params, "tensors_read": len(consumed), "tensors_unused": len(unused),
            "checkpoint_bytes": source["bytes"], "lora": None if model_cfg.lora is None else
            dataclasses.asdict(model_cfg.lora), "lora_mode": source["lora_mode"], "tokenizer": model_cfg.tokenizer,
            "reward_head": source["reward_head"] or f"random N(0, 0.02), seed {seed}",
            "image_token_id": source["image_token_id"], "train_preset": preset, "train_overrides": overrides,
            "continue_training": f"rmjax verifier train --init {shlex.quote(out)} --prefs PREFS --run NEW"}
