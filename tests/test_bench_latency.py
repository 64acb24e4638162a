"""bench_latency's scoring path as the GPU run's score call runs it (bf16, LLaMA prompt lengths),
at tiny size on the CPU: both scoring checks run and pass, the table has both batches, and the
two-pass forward (the layout before the joint pass) and the joint pass with its last layer on every
suffix token are timed beside it and held to its rewards, as is the joint pass under other XLA
options; the call's Linear matmuls are timed alone at both batches (the measured floor)."""

import json

import jax


def test_score_call_in_bf16_checks_against_fp32_and_full_sequences(tmp_path, monkeypatch):
    from experiments import bench_latency
    from rmjax.models.verifier import Verifier

    out = tmp_path / "score.json"
    rc = bench_latency.main(["--verifier-preset", "tiny", "--policy-preset", "tiny", "--parts", "verifier",
                             "--batches", "4,8", "--num-candidates", "8", "--repeats", "1", "--llama-lengths", "--dtype", "bfloat16",
                             "--attention", "einsum", "--fused-floor", "--previous-layouts", "--out", str(out),
                             "--xla-variant", '{"xla_gpu_dot_merger_threshold_mb": 0}',
                             "--xla-variant", '{"xla_gpu_no_such_flag": 1}'])
    r = json.loads(out.read_text())
    assert rc == 0 and r["check"]["passed"]
    # The joint pass under other XLA options: one this XLA takes (the same rewards), one it refuses
    # (recorded at each batch, not a failed check).
    taken, refused = (r["xla_variants"][k] for k in ('{"xla_gpu_dot_merger_threshold_mb": 0}', '{"xla_gpu_no_such_flag": 1}'))
    # Side timings at the candidate count and the largest batch, here both 8 (one compile each).
    assert sorted(taken) == ["8"] and all(t["passed"] and t["median_ms"] > 0 for t in taken.values())
    # ... the variant held to what bf16 rounding costs on these weights, the layouts to LAYOUT_TOLERANCE.
    assert taken["8"]["tolerance"] >= bench_latency.LAYOUT_TOLERANCE["bfloat16"] > 0
    assert all(t["tolerance"] == bench_latency.LAYOUT_TOLERANCE["bfloat16"] for t in r["two_pass"].values())
    assert all("No such compile option" in t["error"] for t in refused.values()) and r["check"]["xla_variants_passed"]
    lines = bench_latency.variant_lines(r, 8)
    assert len(lines) == 2 and "relative" in lines[0] and "refused or failed" in lines[1]
    assert [c["dtype"] for c in r["check"]["runs"]] == ["float32", "bfloat16"]
    assert r["check"]["bfloat16_vs_float32"]["max_abs_diff"] > 0  # the bf16 run really was bf16
    assert [row["batch"] for row in r["rows"] if row.get("part") == "verifier"] == [4, 8]
    assert all(row["actions_per_s"] > 0 for row in r["rows"])
    for key in ("two_pass", "every_token"):  # the layouts before the joint pass and its final-token last layer
        assert sorted(r[key]) == ["8"] and all(t["passed"] and t["median_ms"] > 0 for t in r[key].values())
    # The measured floor at the same batch (no trace on a CPU): the products of 8 candidates' rows.
    assert sorted(r["gemm"]) == ["8"] and r["profile"] == {}
    assert r["gemm"]["8"]["flops"] > 0 and all(g["seconds"] > 0 and g["repeats"] == 1 for g in r["gemm"].values())
    assert all(g["fused"]["flops"] == g["flops"] for g in r["gemm"].values())  # the same work as fewer products
    assert any(line.startswith("batch 8: its Linear matmuls alone take") for line in bench_latency.floor_lines(r))
    right, every = Verifier.score_cached, Verifier.score_every_token
    monkeypatch.setattr(Verifier, "score_cached", lambda self, *a: right(self, *a) * 1.1)  # planted bugs
    monkeypatch.setattr(Verifier, "score_every_token", lambda self, *a: every(self, *a) + 0.5)
    jax.clear_caches()  # so the jitted scorers trace the patched method
    rc = bench_latency.main(["--verifier-preset", "tiny", "--policy-preset", "tiny", "--parts", "verifier",
                             "--batches", "4", "--num-candidates", "4", "--repeats", "1", "--no-fp32-check", "--previous-layouts",
                             "--out", str(out)])
    r = json.loads(out.read_text())
    assert rc == 1 and r["check"]["two_pass_passed"] is False and not r["two_pass"]["4"]["passed"]
    assert r["check"]["every_token_passed"] is False and not r["every_token"]["4"]["passed"]
    # Without the flag, neither is timed (their compiles would cost a GPU call's time).
    assert bench_latency.main(["--verifier-preset", "tiny", "--policy-preset", "tiny", "--parts", "verifier",
                               "--batches", "4", "--num-candidates", "4", "--repeats", "1", "--no-fp32-check",
                               "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert "two_pass" not in r and "every_token" not in r and "two_pass_passed" not in r["check"]


def test_the_scoring_trace_reads_the_compiled_programs_own_hlo():
    """What the GPU branch of the score call hands its trace: the compiled scoring program's
    optimized HLO, at once (the call compiled it already), and None rather than an error when it
    cannot be had."""
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from experiments.bench_latency import scoring_hlo
    from experiments.bench_profile import hlo_traffic
    from rmjax.models.bound import bind
    from rmjax.models.verifier import build_verifier, prompt_builder, verifier_preset

    cfg = verifier_preset("tiny")
    scorer = bind(*nnx.split(build_verifier(cfg, 0)))
    call = (jnp.zeros((1, cfg.vit.image_size, cfg.vit.image_size, 3), jnp.uint8),
            prompt_builder(cfg.tokenizer, cfg.vocab_size)(["put the carrot on the plate"]),
            jnp.asarray(np.full((1, 4, 7), cfg.vocab_size - 1), jnp.int32))
    jax.block_until_ready(scorer(*call))
    text = scoring_hlo(scorer, call)
    assert text.startswith("HloModule") and hlo_traffic(text)
    assert scoring_hlo(scorer, call[:2]) is None  # a call it cannot lower


def test_an_xla_variant_may_move_rewards_as_much_as_bf16_rounding_does():
    """`variant_tolerance` by hand: session 37's H100 call, bf16 moving the rewards by 7.8e-2 of up
    to 1.68: (4 * 0.078 + 1e-4 * 1.68) / 1.68 = 0.18581, which the dot merger off (5.7e-2) is inside;
    fp32, or no fp32 yardstick, or rounding too small to matter: `LAYOUT_TOLERANCE`."""
    from experiments.bench_latency import LAYOUT_TOLERANCE, variant_tolerance

    assert abs(variant_tolerance("bfloat16", 0.078, 1.68) - 0.18581) < 1e-5
    assert variant_tolerance("float32", 0.078, 1.68) == LAYOUT_TOLERANCE["float32"]
    assert variant_tolerance("bfloat16", None, 1.68) == LAYOUT_TOLERANCE["bfloat16"]
    assert variant_tolerance("bfloat16", 1e-4, 1.0) == LAYOUT_TOLERANCE["bfloat16"]
    assert variant_tolerance("bfloat16", 0.078, 0.0) == LAYOUT_TOLERANCE["bfloat16"]
