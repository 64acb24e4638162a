"""Out-of-memory as a benchmark result: every bench script records an OOM as a row and goes on.

One definition for the JAX side (XLA's RESOURCE_EXHAUSTED) and the PyTorch peers (CUDA and CPU
allocator errors), so every row says it the same way and the markdown tables can count them.
"""
from __future__ import annotations

_MARKERS = ("RESOURCE_EXHAUSTED", "CUDA error: out of memory", "DefaultCPUAllocator")


def is_oom(err: BaseException) -> bool:
    """Whether `err` is an allocator running out of memory (anything else is a bug and goes up)."""
    text = str(err)
    return "out of memory" in text.lower() or any(m in text for m in _MARKERS)


def oom_message(err: BaseException) -> str:
    """What a row records of an out-of-memory: the error's first line."""
    return "out of memory: " + str(err).splitlines()[0][:300]
