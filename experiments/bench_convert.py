"""Peak host memory of `rmjax convert llava` against the checkpoint's size (target: < 1.5x).

    python experiments/bench_convert.py [--preset 1b] [--dtype float32] [--shard-gb 1.0] [--workdir DIR] [--keep]

1. writes a random LLaVA-1.5-layout checkpoint with the preset's shapes (CLIP tower of the
   preset's full depth, projector, LLaMA decoder, LM head) as sharded safetensors, with numpy
   only (no torch, so the writer stays light); each shard is written and freed before the next;
2. runs the converter as a subprocess (`python -m experiments.cli convert llava ...`) and reads
   its peak resident set size (`ru_maxrss` of the waited-for child, i.e. its VmHWM);
3. prints one JSON line: checkpoint bytes, peak RSS, their ratio, seconds, and the parameters.

The converted run has no LoRA, so its zero optimizer state (Adam moments) covers every weight:
the worst case for the writer. `--param-dtype` defaults to the checkpoint dtype's width match
(float32 -> float32, float16 -> bfloat16), so the converted state is as large as the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np


def hf_tensors(cfg) -> list[tuple[str, tuple[int, ...]]]:
    """(name, shape) of every tensor a LLaVA-1.5 checkpoint of `cfg`'s shapes holds (old llava-hf names)."""
    v, d = cfg.vit, cfg.decoder
    out = [("vision_tower.vision_model.embeddings.patch_embedding.weight", (v.width, 3, v.patch_size, v.patch_size)),
           ("vision_tower.vision_model.embeddings.class_embedding", (v.width,)),
           ("vision_tower.vision_model.embeddings.position_embedding.weight", (v.num_positions, v.width)),
           ("vision_tower.vision_model.pre_layrnorm.weight", (v.width,)),
           ("vision_tower.vision_model.pre_layrnorm.bias", (v.width,))]
    for i in range(v.num_layers):
        p = f"vision_tower.vision_model.encoder.layers.{i}."
        for n in ("layer_norm1", "layer_norm2"):
            out += [(p + n + ".weight", (v.width,)), (p + n + ".bias", (v.width,))]
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            out += [(p + f"self_attn.{n}.weight", (v.width, v.width)), (p + f"self_attn.{n}.bias", (v.width,))]
        out += [(p + "mlp.fc1.weight", (v.mlp_dim, v.width)), (p + "mlp.fc1.bias", (v.mlp_dim,)),
                (p + "mlp.fc2.weight", (v.width, v.mlp_dim)), (p + "mlp.fc2.bias", (v.width,))]
    out += [("vision_tower.vision_model.post_layernorm.weight", (v.width,)),
            ("vision_tower.vision_model.post_layernorm.bias", (v.width,)),
            ("multi_modal_projector.linear_1.weight", (d.width, v.width)),
            ("multi_modal_projector.linear_1.bias", (d.width,)),
            ("multi_modal_projector.linear_2.weight", (d.width, d.width)),
            ("multi_modal_projector.linear_2.bias", (d.width,)),
            ("language_model.model.embed_tokens.weight", (d.vocab_size, d.width))]
    kv = d.num_kv_heads * d.hd
    for i in range(d.num_layers):
        p = f"language_model.model.layers.{i}."
        out += [(p + "input_layernorm.weight", (d.width,)), (p + "post_attention_layernorm.weight", (d.width,)),
                (p + "self_attn.q_proj.weight", (d.num_heads * d.hd, d.width)),
                (p + "self_attn.k_proj.weight", (kv, d.width)), (p + "self_attn.v_proj.weight", (kv, d.width)),
                (p + "self_attn.o_proj.weight", (d.width, d.num_heads * d.hd)),
                (p + "mlp.gate_proj.weight", (d.mlp_dim, d.width)), (p + "mlp.up_proj.weight", (d.mlp_dim, d.width)),
                (p + "mlp.down_proj.weight", (d.width, d.mlp_dim))]
    out += [("language_model.model.norm.weight", (d.width,)),
            ("language_model.lm_head.weight", (d.vocab_size, d.width))]
    return out


def hf_config(cfg, dtype: str) -> dict:
    v, d = cfg.vit, cfg.decoder
    return {"architectures": ["LlavaForConditionalGeneration"], "model_type": "llava", "image_token_index": 32000,
            "projector_hidden_act": "gelu", "vision_feature_layer": v.select_layer,
            "vision_feature_select_strategy": "default", "torch_dtype": dtype,
            "vision_config": {"model_type": "clip_vision_model", "hidden_size": v.width, "intermediate_size": v.mlp_dim,
                              "num_hidden_layers": v.num_layers, "num_attention_heads": v.num_heads,
                              "image_size": v.image_size, "patch_size": v.patch_size, "hidden_act": "quick_gelu",
                              "layer_norm_eps": v.ln_eps},
            "text_config": {"model_type": "llama", "vocab_size": d.vocab_size, "hidden_size": d.width,
                            "intermediate_size": d.mlp_dim, "num_hidden_layers": d.num_layers,
                            "num_attention_heads": d.num_heads, "num_key_value_heads": d.num_kv_heads,
                            "rms_norm_eps": d.rms_eps, "rope_theta": d.rope_theta}}


def write_checkpoint(folder: str, cfg, dtype: str, shard_bytes: float, seed: int = 0) -> int:
    """A random checkpoint of `cfg`'s shapes in `folder`, sharded; returns the bytes written."""
    from safetensors.numpy import save_file

    os.makedirs(folder, exist_ok=True)
    rng = np.random.default_rng(seed)
    np_dtype = np.dtype(dtype)
    tensors = hf_tensors(cfg)
    shards, current, size = [], [], 0
    for name, shape in tensors:
        current.append((name, shape))
        size += int(np.prod(shape)) * np_dtype.itemsize
        if size >= shard_bytes:
            shards.append(current)
            current, size = [], 0
    if current:
        shards.append(current)
    weight_map = {}
    for i, shard in enumerate(shards):
        file = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        data = {name: (rng.standard_normal(shape, dtype=np.float32) * 0.02).astype(np_dtype) for name, shape in shard}
        save_file(data, os.path.join(folder, file), metadata={"format": "pt"})
        del data
        weight_map.update({name: file for name, _ in shard})
    with open(os.path.join(folder, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {}, "weight_map": weight_map}, f)
    with open(os.path.join(folder, "config.json"), "w") as f:
        json.dump(hf_config(cfg, dtype), f, indent=1)
    return sum(os.path.getsize(os.path.join(folder, s)) for s in set(weight_map.values()))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="1b")
    p.add_argument("--dtype", default="float32", choices=("float32", "float16"), help="checkpoint dtype")
    p.add_argument("--param-dtype", choices=("float32", "bfloat16"), help="converted dtype (default: same width)")
    p.add_argument("--shard-gb", type=float, default=1.0)
    p.add_argument("--workdir", help="where to write (default: a temporary folder, removed after)")
    p.add_argument("--keep", action="store_true", help="keep the checkpoint and the converted run")
    args = p.parse_args(argv)

    from rmjax.models.verifier import verifier_preset

    cfg = verifier_preset(args.preset)
    param_dtype = args.param_dtype or ("float32" if args.dtype == "float32" else "bfloat16")
    work = args.workdir or tempfile.mkdtemp(prefix="bench_convert_")
    ckpt, run = os.path.join(work, "hf"), os.path.join(work, "run")
    try:
        t0 = time.perf_counter()
        nbytes = write_checkpoint(ckpt, cfg, args.dtype, args.shard_gb * 2 ** 30)
        t_write = time.perf_counter() - t0
        cmd = [sys.executable, "-m", "experiments.cli", "convert", "llava", "--hf-dir", ckpt, "--out", run,
               "--tokenizer", "byte", "--param-dtype", param_dtype, "--quiet"]
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        summary = json.loads(proc.stdout.strip().splitlines()[-1])
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # KiB on Linux
        run_bytes = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(run) for f in fs)
        print(json.dumps({"preset": args.preset, "checkpoint_dtype": args.dtype, "param_dtype": param_dtype,
                          "params": summary["params"], "checkpoint_bytes": nbytes, "peak_rss_bytes": peak,
                          "peak_rss_over_checkpoint": round(peak / nbytes, 3), "target": 1.5,
                          "ok": peak < 1.5 * nbytes, "convert_seconds": round(seconds, 1),
                          "write_seconds": round(t_write, 1), "run_bytes_on_disk": run_bytes,
                          "command": " ".join(cmd)}))
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
