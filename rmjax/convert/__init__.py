"""Checkpoint import: LLaVA-1.5 Hugging Face checkpoints (safetensors, PEFT adapters) -> rmjax verifier runs.

`rmjax.convert.llava.convert(hf_dir, out, ...)` is the entry point (`rmjax convert llava` on the
command line). Nothing here imports PyTorch.
"""
