"""A PEFT LoRA adapter folder (`adapter_config.json` + `adapter_model.safetensors`) for the LLaMA decoder.

PEFT stores, per adapted `nn.Linear` with weight `W [out, in]`, `lora_A.weight [r, in]` and
`lora_B.weight [out, r]`, and computes `W x + (lora_alpha / r) B A x` (`alpha / sqrt(r)` with
`use_rslora`). Our `LoRALinear` keeps `lora_a [in, r] = A^T` and `lora_b [r, out] = B^T` with scale
`alpha / rank`, so an adapter maps over exactly (rslora by folding `sqrt(r)` into alpha).

Only adapters of the language model's seven projections are understood; adapters on the vision
tower or projector, DoRA, per-module rank/alpha patterns, trained biases and `modules_to_save`
are refused with a `ConfigError` naming what was found.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

from rmjax.convert.safetensors_reader import SafetensorsFolder
from rmjax.errors import ConfigError
from rmjax.models.lora import TARGETS, LoRAConfig

HF_PROJ = {"q_proj": "q", "k_proj": "k", "v_proj": "v", "o_proj": "o",
           "gate_proj": "gate", "up_proj": "up", "down_proj": "down"}
_KEY = re.compile(r"^(?P<module>.+)\.lora_(?P<ab>[AB])(?:\.default)?\.weight$")
_DECODER = re.compile(r"(?:^|\.)layers\.(?P<layer>\d+)\.(?:self_attn|mlp)\.(?P<proj>[a-z_]+)$")


@dataclasses.dataclass
class Adapter:
    """A parsed adapter: `config` for our model and `tensors[(layer, target)] = (A name, B name)`."""

    folder: str
    rank: int
    alpha: float  # effective: scale = alpha / rank also for rslora adapters
    tensors: dict[tuple[int, str], tuple[str, str]]
    weights: SafetensorsFolder

    @property
    def scale(self) -> float:
        return self.alpha / self.rank

    @property
    def targets(self) -> tuple[str, ...]:
        return tuple(t for t in TARGETS if any(k[1] == t for k in self.tensors))

    def lora_config(self, num_layers: int) -> LoRAConfig:
        """Our `LoRAConfig`; every layer must carry every target (our LoRA is uniform over layers)."""
        for layer in range(num_layers):
            for target in self.targets:
                if (layer, target) not in self.tensors:
                    raise ConfigError(f"adapter {self.folder}: layer {layer} has no '{target}' adapter while other "
                                      f"layers do; keeping it needs every layer adapted alike (merge it instead)")
        extra = sorted({k[0] for k in self.tensors if k[0] >= num_layers})
        if extra:
            raise ConfigError(f"adapter {self.folder}: adapts layer {extra[0]} but the model has {num_layers} layers")
        return LoRAConfig(rank=self.rank, alpha=self.alpha, targets=self.targets)


def load_adapter(folder: str, canonical) -> Adapter:
    """Parse `folder`; `canonical(name)` maps a checkpoint module path to the converter's canonical one."""
    from rmjax.convert.hf_config import read_json

    cfg = read_json(os.path.join(folder, "adapter_config.json"), "PEFT adapter config")
    where = f"adapter {folder}"
    if str(cfg.get("peft_type", "LORA")).upper() != "LORA":
        raise ConfigError(f"{where}: peft_type {cfg.get('peft_type')!r} is not LORA")
    for name in ("use_dora",):
        if cfg.get(name):
            raise ConfigError(f"{where}: {name} is not supported")
    for name in ("rank_pattern", "alpha_pattern"):
        if cfg.get(name):
            raise ConfigError(f"{where}: {name} {cfg[name]!r} is not supported (one rank and alpha for all layers)")
    if cfg.get("bias", "none") != "none":
        raise ConfigError(f"{where}: bias {cfg['bias']!r} is not supported (only 'none')")
    if cfg.get("modules_to_save"):
        raise ConfigError(f"{where}: modules_to_save {cfg['modules_to_save']!r} is not supported")
    if cfg.get("fan_in_fan_out"):
        raise ConfigError(f"{where}: fan_in_fan_out is not supported (nn.Linear adapters only)")
    rank, alpha = cfg.get("r"), cfg.get("lora_alpha")
    if not isinstance(rank, int) or rank < 1 or not isinstance(alpha, (int, float)) or alpha <= 0:
        raise ConfigError(f"{where}: needs a positive integer r and a positive lora_alpha, got r={rank!r}, "
                          f"lora_alpha={alpha!r}")
    alpha = float(alpha) * (math.sqrt(rank) if cfg.get("use_rslora") else 1.0)
    weights = SafetensorsFolder(folder, single="adapter_model.safetensors",
                                index="adapter_model.safetensors.index.json")
    found: dict[tuple[int, str], dict[str, str]] = {}
    for name in weights.names():
        m = _KEY.match(name)
        module = canonical(m.group("module").removeprefix("base_model.model.")) if m else None
        if module and re.match(r"^(model\.)?layers\.", module):  # PEFT applied to the LLaMA model alone
            module = "language_model." + module.removeprefix("model.")
        d = _DECODER.search(module) if module and module.startswith("language_model.") else None
        if d is None or d.group("proj") not in HF_PROJ:
            raise ConfigError(f"{where}: tensor {name!r} is not a LoRA A/B weight of a language-model projection "
                              f"({', '.join(HF_PROJ)}); only those can be converted")
        found.setdefault((int(d.group("layer")), HF_PROJ[d.group("proj")]), {})[m.group("ab")] = name
    tensors = {}
    for key, ab in sorted(found.items()):
        if set(ab) != {"A", "B"}:
            raise ConfigError(f"{where}: layer {key[0]} '{key[1]}' has lora_{''.join(ab)} but not its pair")
        a_shape, b_shape = weights.shape(ab["A"]), weights.shape(ab["B"])
        if len(a_shape) != 2 or len(b_shape) != 2 or a_shape[0] != rank or b_shape[1] != rank:
            raise ConfigError(f"{where}: tensor {ab['A']!r} has shape {a_shape} and {ab['B']!r} {b_shape}; "
                              f"expected [{rank}, in] and [out, {rank}] for r={rank}")
        tensors[key] = (ab["A"], ab["B"])
    if not tensors:
        raise ConfigError(f"{where}: no LoRA weights found")
    declared = cfg.get("target_modules")
    if isinstance(declared, (list, tuple)):
        names = {HF_PROJ.get(t.split(".")[-1]) for t in declared}
        missing = sorted({t for _, t in tensors} - names)
        if missing:
            raise ConfigError(f"{where}: weights adapt {missing} which target_modules {declared} does not list")
    return Adapter(folder=folder, rank=rank, alpha=alpha, tensors=tensors, weights=weights)
