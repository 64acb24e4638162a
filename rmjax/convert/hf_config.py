"""A LLaVA-1.5 checkpoint's `config.json` (+ `preprocessor_config.json`) -> our `VerifierConfig`.

What is read, with transformers' defaults for absent fields (old llava-hf configs spell out only
what differs from `CLIPVisionConfig()` / `LlamaConfig()`):

- architecture: `LlavaForConditionalGeneration` (or `model_type` "llava"), a `clip_vision_model`
  tower and a `llama` text model; anything else is a `ConfigError` ("unknown architecture");
- vision: width, depth, heads, MLP, image/patch size, `layer_norm_eps`, `hidden_act`
  (quick_gelu or gelu), `vision_feature_layer` (one int: our `select_layer`) and
  `vision_feature_select_strategy` ("default" drops the class token: our "patch"; "full": "cls_patch");
- projector: `projector_hidden_act` must be exact GELU (LLaVA's 2-layer MLP);
- text: vocab (embedding rows), width, layers, heads, `num_key_value_heads` (GQA), `head_dim`,
  `intermediate_size`, `rms_norm_eps`, rope theta (`rope_theta`, or `rope_parameters` in
  transformers 5); rope scaling, biases in attention/MLP and activations other than SiLU are refused;
- preprocessing: shortest-edge resize, centre crop, `do_pad` (pad to square), mean/std.

The decoder's `vocab_size` is the embedding's row count (llava-1.5-hf: 32064 = LLaMA's 32000 +
`<image>`, `<pad>` and filler to a multiple of 64). Rows 32000..32063 were never trained: HF's
conversion script fills them with the mean embedding plus 0.3% noise. The action ids are therefore
counted down from the text vocabulary's size, which llava-hf marks with the image token (its first
added id, 32000): `action_vocab` = 32000, actions 31744..31999, the ids OpenVLA's take and the
`llava-7b` preset's. (Counting from the rows put bins 1..64 on those filler rows, all alike.)
"""

from __future__ import annotations

import json
import os
from typing import Any

from rmjax.actions import NUM_BINS
from rmjax.errors import ConfigError
from rmjax.models.decoder import DecoderConfig
from rmjax.models.vit import CLIP_MEAN, CLIP_STD, ViTConfig

ARCHITECTURE = "LlavaForConditionalGeneration"

# transformers' defaults for fields a config.json may leave out.
CLIP_DEFAULTS = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                     image_size=224, patch_size=32, hidden_act="quick_gelu", layer_norm_eps=1e-5, num_channels=3,
                     model_type="clip_vision_model")
LLAMA_DEFAULTS = dict(vocab_size=32000, hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                      num_attention_heads=32, num_key_value_heads=None, head_dim=None, hidden_act="silu",
                      rms_norm_eps=1e-6, rope_theta=10000.0, rope_scaling=None, attention_bias=False,
                      mlp_bias=False, tie_word_embeddings=False, model_type="llama")
LLAVA_DEFAULTS = dict(vision_feature_layer=-2, vision_feature_select_strategy="default",
                      projector_hidden_act="gelu", multimodal_projector_bias=True, image_token_index=32000)


def read_json(path: str, what: str) -> dict:
    if not os.path.isfile(path):
        raise ConfigError(f"{what} {path!r} does not exist")
    try:
        with open(path) as f:
            value = json.load(f)
    except (OSError, ValueError) as e:
        raise ConfigError(f"{what} {path!r} is not readable JSON ({type(e).__name__}: {e})") from e
    if not isinstance(value, dict):
        raise ConfigError(f"{what} {path!r} must hold a JSON object, got {type(value).__name__}")
    return value


def _merged(defaults: dict, given: dict | None) -> dict:
    out = dict(defaults)
    out.update({k: v for k, v in (given or {}).items() if v is not None or k not in defaults})
    return out


def check_architecture(hf: dict, where: str) -> None:
    archs = hf.get("architectures") or []
    if ARCHITECTURE not in archs and hf.get("model_type") != "llava":
        raise ConfigError(f"{where}: unknown architecture {archs or hf.get('model_type')!r}; only LLaVA-1.5 "
                          f"checkpoints ({ARCHITECTURE}, model_type 'llava') can be converted")
    vision = hf.get("vision_config") or {}
    text = hf.get("text_config") or {}
    if vision.get("model_type", "clip_vision_model") != "clip_vision_model":
        raise ConfigError(f"{where}: unknown vision tower {vision.get('model_type')!r}; only CLIP "
                          f"('clip_vision_model') is supported")
    if text.get("model_type", "llama") != "llama":
        raise ConfigError(f"{where}: unknown text model {text.get('model_type')!r}; only LLaMA ('llama') is supported")


def rope_theta(text: dict, where: str) -> float:
    """LLaMA's rope base: `rope_parameters.rope_theta` (transformers 5) or `rope_theta`; no scaling."""
    params = text.get("rope_parameters") or {}
    scaling = text.get("rope_scaling")
    kind = params.get("rope_type", "default")
    if scaling or kind != "default":
        raise ConfigError(f"{where}: rope scaling {scaling or params!r} is not supported (plain rotary only)")
    return float(params.get("rope_theta", text.get("rope_theta", LLAMA_DEFAULTS["rope_theta"])))


def vision_config(hf: dict, where: str) -> ViTConfig:
    llava = _merged(LLAVA_DEFAULTS, hf)
    v = _merged(CLIP_DEFAULTS, hf.get("vision_config"))
    layer = llava["vision_feature_layer"]
    if not isinstance(layer, int) or isinstance(layer, bool):
        raise ConfigError(f"{where}: vision_feature_layer {layer!r} is not supported (one layer index only)")
    strategy = {"default": "patch", "full": "cls_patch"}.get(llava["vision_feature_select_strategy"])
    if strategy is None:
        raise ConfigError(f"{where}: vision_feature_select_strategy {llava['vision_feature_select_strategy']!r} "
                          f"is not one of 'default', 'full'")
    if v["hidden_act"] not in ("quick_gelu", "gelu"):
        raise ConfigError(f"{where}: vision hidden_act {v['hidden_act']!r} is not one of quick_gelu, gelu")
    if v["num_channels"] != 3:
        raise ConfigError(f"{where}: vision num_channels {v['num_channels']} is not 3 (RGB)")
    if llava["projector_hidden_act"] != "gelu":
        raise ConfigError(f"{where}: projector_hidden_act {llava['projector_hidden_act']!r} is not 'gelu' (LLaVA-1.5)")
    return ViTConfig(image_size=int(v["image_size"]), patch_size=int(v["patch_size"]), width=int(v["hidden_size"]),
                     num_layers=int(v["num_hidden_layers"]), num_heads=int(v["num_attention_heads"]),
                     mlp_dim=int(v["intermediate_size"]), select_layer=layer, select_feature=strategy,
                     ln_eps=float(v["layer_norm_eps"]), act=v["hidden_act"])


def decoder_config(hf: dict, where: str) -> DecoderConfig:
    t = _merged(LLAMA_DEFAULTS, hf.get("text_config"))
    if "vocab_size" in hf and "vocab_size" not in (hf.get("text_config") or {}):
        t["vocab_size"] = hf["vocab_size"]  # llava-hf configs of transformers 4.3x put it at the top
    if t["hidden_act"] != "silu":
        raise ConfigError(f"{where}: text hidden_act {t['hidden_act']!r} is not 'silu' (LLaMA)")
    for name in ("attention_bias", "mlp_bias"):
        if t[name]:
            raise ConfigError(f"{where}: text_config.{name} is true; LLaMA projections have no bias")
    heads = int(t["num_attention_heads"])
    head_dim = t["head_dim"]
    width = int(t["hidden_size"])
    return DecoderConfig(vocab_size=int(t["vocab_size"]), width=width, num_layers=int(t["num_hidden_layers"]),
                         num_heads=heads, num_kv_heads=int(t["num_key_value_heads"] or heads),
                         mlp_dim=int(t["intermediate_size"]),
                         head_dim=None if head_dim in (None, width // heads) else int(head_dim),
                         rms_eps=float(t["rms_norm_eps"]), rope_theta=rope_theta(t, where))


def preprocessing(pre: dict | None, image_size: int, where: str) -> dict[str, Any]:
    """`ViTConfig` preprocessing fields from a `preprocessor_config.json` (None: LLaVA-1.5's own recipe,
    pad to square then resize, which is what the original LLaVA code does)."""
    if pre is None:
        return dict(pad_to_square=True, resize_shortest=None, image_mean=CLIP_MEAN, image_std=CLIP_STD)
    size = pre.get("size", {"shortest_edge": image_size})
    if isinstance(size, int):
        size = {"shortest_edge": size}
    crop = pre.get("crop_size", image_size)
    crop = (crop.get("height"), crop.get("width")) if isinstance(crop, dict) else (crop, crop)
    if pre.get("do_resize", True) is False or pre.get("do_rescale", True) is False or \
            pre.get("do_normalize", True) is False or pre.get("do_convert_rgb", True) is False:
        raise ConfigError(f"{where}: do_resize/do_rescale/do_normalize/do_convert_rgb false is not supported")
    if pre.get("resample", 3) != 3:  # PIL's BICUBIC, what CLIP and LLaVA use; the only one we implement
        raise ConfigError(f"{where}: resample {pre['resample']!r} is not supported (3, bicubic, only)")
    if abs(float(pre.get("rescale_factor", 1 / 255)) - 1 / 255) > 1e-9:
        raise ConfigError(f"{where}: rescale_factor {pre['rescale_factor']} is not 1/255")
    if pre.get("do_center_crop", True):
        if crop != (image_size, image_size):
            raise ConfigError(f"{where}: crop_size {crop} differs from the vision tower's image_size {image_size}")
    if "shortest_edge" in size:
        shortest = int(size["shortest_edge"])
        if not pre.get("do_center_crop", True) and shortest != image_size:
            raise ConfigError(f"{where}: without a centre crop the shortest edge {shortest} must be {image_size}")
    elif size.get("height") == size.get("width") == image_size:
        shortest = image_size  # a fixed square resize; images are square after padding or by assumption
    else:
        raise ConfigError(f"{where}: resize size {size} is not supported (shortest_edge, or {image_size}x{image_size})")
    return dict(pad_to_square=bool(pre.get("do_pad", False)),
                resize_shortest=None if shortest == image_size else shortest,
                image_mean=tuple(float(x) for x in pre.get("image_mean", CLIP_MEAN)),
                image_std=tuple(float(x) for x in pre.get("image_std", CLIP_STD)))


def image_token_id(hf: dict) -> int:
    return int(hf.get("image_token_index", hf.get("image_token_id", LLAVA_DEFAULTS["image_token_index"])))


def action_vocab(hf: dict, rows: int) -> int | None:
    """The text vocabulary's size, V of the action ids: the image token's id, llava-hf's first added
    id, when it lies inside the embedding's `rows`; else None (the rows: nothing is known to lie
    past the text ids). `HFTokenizer` refuses a V that would put BOS or EOS among the actions."""
    first_added = image_token_id(hf)
    return first_added if NUM_BINS < first_added < rows else None


def projector_bias(hf: dict) -> bool:
    return bool(hf.get("multimodal_projector_bias", True))
