"""The PyTorch peers of the benchmark suite run the configurations the GPU run asks of them.

The GPU call is scarce; a peer that fails there (a transformers API renamed, a dtype mix-up) costs a
session's run. Timings are not checked, only that each step ran as configured and its loss is finite."""

import json
import math

import pytest


@pytest.fixture(scope="module", autouse=True)
def hf_libraries():
    """Imported when this module's tests run, not when every worker collects it (as in
    tests/test_convert_llava.py)."""
    for name in ("torch", "transformers", "peft"):
        pytest.importorskip(name)


def peer(tmp_path, *args) -> dict:
    """One `bench_peers.py` call, in this process: the suite runs it as a script, but starting one
    re-imports torch and transformers (about 12 s on this 2-core machine, for each call)."""
    from experiments import bench_peers

    out = tmp_path / "peer.json"
    assert bench_peers.main([*args, "--out", str(out)]) == 0
    return json.loads(out.read_text())


@pytest.mark.parametrize("lora_rank", [0, 8])
def test_peer_training_step_with_checkpointing_in_bf16(tmp_path, lora_rank):
    """As the suite runs the big presets: gradient checkpointing on; LoRA trains adapters + head only."""
    r = peer(tmp_path, "train", "--preset", "tiny", "--groups", "2", "--k", "4", "--steps", "1", "--dtype", "bfloat16",
             "--lora-rank", str(lora_rank), "--grad-ckpt", "--llama-lengths")
    assert "error" not in r and r["grad_ckpt_on"] and r["pairs"] == 4 and r["step_s"] > 0 and math.isfinite(r["loss"])
    assert (r["trainable"] < r["params"] / 5) == bool(lora_rank)


def test_peer_forward_scores_each_candidate_count(tmp_path):
    r = peer(tmp_path, "forward", "--preset", "tiny", "--candidates", "2,4", "--repeats", "1", "--dtype", "bfloat16")
    assert [row["candidates"] for row in r["rows"]] == [2, 4] and all(row["median_ms"] > 0 for row in r["rows"])
