"""The benchmark suite's work counts, against hand-counted shapes and XLA's own cost analysis.

The floors and MFU figures in BENCHMARKS.md are only as good as these counts."""

import copy

import jax
import pytest

from experiments import bench_train
from experiments.bench_suite import verifier_work
from rmjax.models.bound import bind
from rmjax.models.lora import LoRAConfig
from rmjax.models.verifier import build_verifier, count_params, prompt_builder, verifier_preset

G, K, T, S = 2, 4, 30, 10  # groups, candidates, prefix tokens, suffix tokens


def gemms(**overrides):
    cfg = verifier_preset("tiny", **overrides)
    return cfg, bench_train.step_gemms(cfg, build_verifier(cfg, 0), G, K, T, S, "grouped")


def test_full_fine_tuning_counts_forward_and_both_gradients():
    cfg, out = gemms()
    d, n_l = cfg.decoder, cfg.decoder.num_layers
    p, s = G * T, G * K * S  # decoder rows: each prefix once, every candidate's suffix; one product over both
    # q and o are 64 x 64 in `tiny`: forward [M,64]x[64,64] and dX [M,64]x[64,64] share a key. The
    # last layer runs q, o and the MLP on each candidate's final token only (G * K rows: the
    # reward's), k and v on every row (the prefix's are all the prefill needs of it).
    assert d.width == d.num_heads * d.hd == 64
    assert out[(p + s, 64, 64)] == (n_l - 1) * 2 * 2 and out[(G * K, 64, 64)] == 2 * 2 and (s, 64, 64) not in out
    assert out[(64, p + s, 64)] == (n_l - 1) * 2 and out[(64, G * K, 64)] == 2  # their weight gradients
    kv = d.num_kv_heads * d.hd
    assert out[(p + s, 64, kv)] == n_l * 2 and out[(p + s, kv, 64)] == n_l * 2 and out[(64, p + s, kv)] == n_l * 2
    # The ViT's rows: one image per group, CLS + patches.
    n_img = G * (cfg.vit.num_patches + 1)
    assert out[(64, n_img, 128)] == cfg.vit.num_used_layers  # fc1 weight gradient (64 -> 128)
    # Separate (prefill, then extend: two products per Linear): the same FLOPs in more, smaller products.
    separate = bench_train.step_gemms(cfg, build_verifier(cfg, 0), G, K, T, S, "grouped", separate=True)
    # Its extend runs the last layer on every candidate row.
    assert separate[(s, 64, 64)] == n_l * 2 * 2 and separate[(p, 64, 64)] == (n_l - 1) * 2 * 2
    for m in (p, s):  # k and v run at every layer on both row sets
        assert separate[(m, 64, kv)] == n_l * 2 and separate[(64, m, kv)] == n_l * 2
    flops = lambda shapes: sum(2 * a * b * c * n for (a, b, c), n in shapes.items())  # noqa: E731
    final_only = 3 * 2 * (2 * 64 * 64 + 3 * 64 * d.mlp_dim) * (s - G * K)  # q, o, MLP: forward, dX, dW
    assert flops(separate) - flops(out) == final_only


def test_remat_adds_one_forward_and_lora_freezes_the_towers():
    cfg, plain = gemms()
    _, remat = gemms(remat=True)
    s, ps = G * K * S, G * (T + K * S)
    assert remat[(ps, 64, 64)] == plain[(ps, 64, 64)] + (cfg.decoder.num_layers - 1) * 2  # q, o: a second forward
    assert remat[(G * K, 64, 64)] == plain[(G * K, 64, 64)] + 2  # the last layer's, on the final tokens alone
    _, lora = gemms(lora=LoRAConfig(rank=8, alpha=2.0))
    n_img = G * (cfg.vit.num_patches + 1)
    # Frozen ViT: forward only, no weight gradient; frozen decoder kernels: no weight gradient.
    assert (64, n_img, 128) not in lora and (64, s, 64) not in lora and (64, ps, 64) not in lora
    assert lora[(ps, 64, 8)] >= cfg.decoder.num_layers  # adapters A: forward (and dX of B's input)
    assert (64, ps, 8) in lora and (8, ps, 64) in lora  # adapter weight gradients


def test_scoring_gemms_are_the_products_the_scoring_program_runs():
    """`step_gemms(train=False)`, the shapes the score path's matmul floor times, against the
    dot_generals with a weight matrix in the lowered program of prefix-shared scoring itself: the
    same (M, K, N) products, as many of each (only the reward head's [K, D] x [D, 1] is left out)."""
    import collections
    import re

    import numpy as np
    from flax import nnx

    from experiments import bench_latency

    cfg = verifier_preset("tiny")
    model = build_verifier(cfg, 0)
    graphdef, state = nnx.split(model)
    prompt = bench_latency.shorten_prompt(prompt_builder(cfg.tokenizer, cfg.vocab_size)([bench_latency.INSTRUCTION]),
                                          20, 6)
    images = np.zeros((1, cfg.vit.image_size, cfg.vit.image_size, 3), np.uint8)
    tokens = np.full((1, K, 7), cfg.vocab_size - 1, np.int32)
    text = bind(graphdef, state).lower(images, prompt, tokens).as_text()
    ran = collections.Counter()
    for lhs, rhs in re.findall(r"stablehlo\.dot_general .*?: \(tensor<([0-9x]+)x\w+>, tensor<([0-9x]+)x\w+>\)", text):
        a, b = [int(v) for v in lhs.split("x")], [int(v) for v in rhs.split("x")]
        if len(b) == 2:  # a Linear's kernel; attention's products have batch dimensions on both sides
            ran[(int(np.prod(a[:-1])), a[-1], b[1])] += 1
    assert ran.pop((K, cfg.decoder.width, 1)) == 1  # the reward head
    prefix, suffix = bench_train.row_tokens(cfg, prompt)
    assert bench_train.step_gemms(cfg, model, 1, K, prefix, suffix, "grouped", train=False) == dict(ran)
    jax.clear_caches()


@pytest.mark.parametrize("train", [False, True])
def test_counted_flops_match_xla(train):
    """verifier_work's count of the prefix-shared forward (and training step) against XLA's cost
    analysis of the same compiled function, on `tiny` (fp32, CPU)."""
    from experiments.bench_latency import LLAMA_SUFFIX_TOKENS, LLAMA_TEXT_TOKENS, shorten_prompt

    cfg = verifier_preset("tiny")
    images, prompt, tokens, nrmse = bench_train.inputs(cfg, G, K)
    prompt = shorten_prompt(prompt, LLAMA_TEXT_TOKENS, LLAMA_SUFFIX_TOKENS)
    step, state, model, parts = bench_train.make_step(cfg, "grouped", parts=True)
    fn = step if train else parts["forward"]
    cost = fn.lower(state, images, prompt, tokens, nrmse).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    prefix, suffix = bench_train.row_tokens(cfg, prompt)
    w = verifier_work(cfg, prefix, suffix, groups=G, k=K, formulation="shared",
                      train=train, trainable=count_params(model), params=count_params(model))
    # XLA also counts elementwise work (norms, softmax, GELU, Adam), which the count leaves out
    # (the count is 0.88-0.90 of XLA's here).
    assert 0.85 < w["flops"] / cost["flops"] <= 1.02, (w["flops"], cost["flops"])
    jax.clear_caches()


def test_matmul_floor_keeps_every_chained_product_in_one_program():
    """The matmul floor times chained products in one program (a call by call timing measured the
    host's dispatch for small shapes): XLA keeps all of them whole (identical products would
    otherwise be merged into one, and the floor divided by their number), and the last equals a
    numpy chain."""
    import numpy as np

    a = jax.random.normal(jax.random.key(1), (16, 8), jax.numpy.float32)
    b = jax.random.normal(jax.random.key(2), (8, 4), jax.numpy.float32)
    hlo = jax.jit(bench_train.chained_matmuls, static_argnums=2).lower(a, b, 5).compile().as_text()
    assert hlo.count(" dot(") == 5 and hlo.count("f32[16,4]{1,0} dot(") == 5  # each one whole: [M, N]
    want, x = None, np.asarray(a, np.float64)
    for _ in range(5):
        want = x @ np.asarray(b, np.float64)
        x = x.copy()
        x[0, 0] = want[0, 0]
    np.testing.assert_allclose(np.asarray(bench_train.chained_matmuls(a, b, 5)), want, rtol=1e-5, atol=1e-5)
    out = bench_train.time_gemms({(16, 8, 4): 3}, jax.numpy.float32, repeats=2)
    assert out["shapes"]["16x8x4"]["count"] == 3 and out["seconds"] == 3 * out["shapes"]["16x8x4"]["s"] >= 3e-7


def test_device_profile_sums_kernels_by_kind_and_counts_overlap_once():
    """The step's trace summary, on hand-made kernels over two calls: each kind's time per call, the
    busy time as the union of kernels that overlap on two streams, the idle rest of the span."""
    from experiments.bench_profile import category, summarize

    events = [("sm90_xmma_gemm_bf16bf16_f32", 0, 100), ("loop_add_fusion", 50, 100),  # overlap 50-100
              ("cudnn_flash_attention_fwd", 300, 50), ("Memcpy HtoD", 400, 10), ("nvjet_hsh_64x8", 500, 20)]
    out = summarize(events, calls=2, wall_s=2e-6)
    ns = lambda x: pytest.approx(x * 1e-9, rel=1e-12)  # noqa: E731  (per call, in seconds)
    assert out["by_category_s"] == {"matmul": ns(60), "other": ns(50), "attention": ns(25), "copy": ns(5)}
    assert list(out["by_category_s"]) == ["matmul", "other", "attention", "copy"]  # largest first
    assert out["kernels_by_category"] == {"matmul": 1.0, "other": 0.5, "attention": 0.5, "copy": 0.5}
    assert out["busy_s"] == ns((150 + 50 + 10 + 20) / 2) and out["span_s"] == ns(520 / 2)
    assert out["idle_s"] == ns((520 - 230) / 2) and out["kernels"] == 2.5 and out["wall_s"] == pytest.approx(1e-6)
    assert out["top"][0] == {"kernel": "sm90_xmma_gemm_bf16bf16_f32", "category": "matmul", "s": ns(50), "count": 0.5}
    assert category("input_reduce_fusion_3") == "other" and "error" in summarize([], 1, 1.0)


def test_profile_names_each_generated_kernel_with_its_hlo_source():
    """The trace's top kernels, named as a GPU names XLA's (an HLO instruction's name, "." as "_"),
    get the JAX operation and the source line they came from: read from a compiled program's own
    optimized HLO (this CPU's, whose metadata points into stack-frame tables), and from the inline
    form, where a fusion without metadata takes its computation's root's."""
    import inspect
    import os

    import jax.numpy as jnp

    from experiments.bench_profile import hlo_sources, lines, summarize

    def step(x, y):
        a = jnp.sum(jnp.pad(x, 3) ** 2)
        return a + jnp.sum(y * 2.0), jnp.tanh(x) * 3

    first = inspect.getsourcelines(step)[1]
    sources = hlo_sources(jax.jit(step).lower(jnp.ones((64, 64)), jnp.ones((128,))).compile().as_text())
    assert not any("." in name for name in sources)
    # This CPU's own rewrites leave fusions without metadata: named by their shapes (tested below).
    sources = {n: v for n, v in sources.items() if not v.startswith("no source: ")}
    assert sources
    here = os.path.basename(__file__)
    assert all(os.path.basename(v.split(" at ")[1]) in (f"{here}:{first + 1}", f"{here}:{first + 2}")
               for v in sources.values()), sources
    assert any("tanh" in v or "mul" in v for n, v in sources.items() if "fusion" in n and v.endswith(f":{first + 2}"))
    assert any("pad" in v or "reduce_sum" in v for v in sources.values() if v.endswith(f":{first + 1}"))

    inline = """HloModule m
%fused_computation.7 (p: f32[8]) -> f32[] {
  %p = f32[8]{0} parameter(0), metadata={op_name="p"}
  ROOT %reduce.1 = f32[] reduce(%p, %c), dimensions={0}, to_apply=%add, metadata={op_name="jit(step)/global_norm/reduce_sum" source_file="/x/optax/linear_algebra.py" source_line=42}
}

ENTRY %main.2 (a: f32[8]) -> f32[] {
  %a = f32[8]{0} parameter(0)
  ROOT %input_pad_reduce_fusion.3 = f32[] fusion(%a), kind=kInput, calls=%fused_computation.7
}
"""
    sources = hlo_sources(inline)
    want = "jit(step)/global_norm/reduce_sum at /x/optax/linear_algebra.py:42"
    assert sources["input_pad_reduce_fusion_3"] == want and "p" not in sources
    profile = summarize([("input_pad_reduce_fusion_3", 0, 100), ("nvjet_sm90_tst", 100, 50)], calls=1, wall_s=1e-6,
                        sources=sources)
    assert profile["top"][0]["source"] == want and "source" not in profile["top"][1]
    assert "input_pad_reduce_fusion_3 (other, global_norm/reduce_sum at linear_algebra.py:42)" in lines(profile)[0]


def test_profile_names_a_fusion_without_metadata_by_its_shapes_and_sums_kernels_by_source(tmp_path):
    """A fusion XLA built itself (no metadata anywhere in it) is named by its result, operands and
    the operations inside; the generated kernels' time adds up by source line (two kernels of one
    line as one entry), library kernels apart; the optimized HLO is kept, gzipped, where asked."""
    import gzip

    from experiments.bench_profile import device_profile, hlo_sources, lines, summarize

    text = """HloModule m
%fused_pad (p.1: bf16[64,33,2048]) -> f32[64,33] {
  %p.1 = bf16[64,33,2048]{2,1,0} parameter(0)
  %c.2 = bf16[] constant(0)
  %pad.3 = bf16[64,1089,2048]{2,1,0} pad(%p.1, %c.2), padding=0_0x0_1056_32x0_0
  %convert.4 = f32[64,1089,2048]{2,1,0} convert(%pad.3)
  ROOT %reduce.5 = f32[64,33]{1,0} reduce(%convert.4, %c.2), dimensions={2}, to_apply=%add
}

%fused_mul (q: f32[8]) -> f32[8] {
  %q = f32[8]{0} parameter(0)
  ROOT %multiply.6 = f32[8]{0} multiply(%q, %q), metadata={op_name="jit(step)/jvp()/mul" source_file="/m/decoder.py" source_line=7}
}

%fused_two (q.1: f32[8], /*index=1*/q.2: f32[8]) -> (f32[8], f32[8], f32[]) {
  %q.1 = f32[8]{0} parameter(0)
  %q.2 = f32[8]{0} parameter(1)
  %iota.1 = s32[8]{0} iota(), iota_dimension=0, metadata={op_name="jit(step)/jvp(jit(tril))/iota" source_file="/m/decoder.py" source_line=475}
  %add.7 = f32[8]{0} add(%q.1, %q.2)
  %exp.8 = f32[8]{0} exponential(%q.2), metadata={op_name="jit(step)/jvp()/exp" source_file="/m/decoder.py" source_line=160}
  %reduce.9 = f32[] reduce(%add.7, %c), dimensions={0}, to_apply=%add
  ROOT %tuple.10 = (f32[8]{0}, f32[8]{0}, f32[]) tuple(%add.7, %exp.8, %reduce.9)
}

ENTRY %main (a: bf16[64,33,2048], b: f32[8]) -> f32[64,33] {
  %a = bf16[64,33,2048]{2,1,0} parameter(0)
  %b = f32[8]{0} parameter(1)
  %loop_multiply_fusion = f32[8]{0} fusion(%b), kind=kLoop, calls=%fused_mul
  %loop_multiply_fusion.2 = f32[8]{0} fusion(%b), kind=kLoop, calls=%fused_mul
  %input_reduce_fusion.4 = (f32[8]{0}, f32[8]{0}, f32[]) fusion(%b, %b), kind=kInput, calls=%fused_two, metadata={scheduling_name="input_reduce_fusion.4"}
  ROOT %input_pad_reduce_fusion = f32[64,33]{1,0} fusion(%a), kind=kInput, calls=%fused_pad
}
"""
    sources = hlo_sources(text)
    assert sources["input_pad_reduce_fusion"] == (
        "no source: f32[64,33] from bf16[64,33,2048] {convert, pad, reduce}"), sources
    # A multi-output fusion (its header with an "/*index=1*/" comment) is named by the first of its
    # outputs that has a source, not by the first instruction of its body (the iota).
    assert sources["input_reduce_fusion_4"] == "jit(step)/jvp()/exp at /m/decoder.py:160"
    from experiments.bench_profile import _signature
    assert _signature("(f32[8]{0}, f32[8]{0}, f32[]) fusion(%b, %b), kind=kInput", []) == \
        "no source: f32[8] x2, f32[] from nothing {}"
    events = [("input_pad_reduce_fusion", 0, 100), ("loop_multiply_fusion", 100, 30),
              ("loop_multiply_fusion_2", 130, 20), ("nvjet_sm90_tst", 150, 70)]
    profile = summarize(events, calls=1, wall_s=1e-6, sources=sources)
    got = {b["source"]: (round(b["s"] * 1e9), b["kernels"]) for b in profile["by_source"]}
    assert got == {sources["input_pad_reduce_fusion"]: (100, 1), "jvp()/mul at decoder.py:7": (50, 2),
                   "unnamed (library kernels, or no HLO instruction of this name)": (70, 1)}
    assert [b["source"] for b in profile["by_source"]][0].startswith("no source")
    assert "jvp()/mul at decoder.py:7 0.00 ms x2" in lines(profile)[1]
    path = tmp_path / "step.hlo.txt.gz"
    assert "error" in device_profile(lambda: None, hlo_text=text, hlo_path=str(path))  # a CPU: no device plane
    assert gzip.decompress(path.read_bytes()).decode() == text


def test_kernel_floor_keeps_the_steps_matmul_attention_and_optimizer_kernels():
    """`kernel_floor`: a traced step's matmul and attention kernel time as measured, plus its
    optimizer fusions' bytes at the card's bandwidth, and the MFU that allows; by hand, with
    session 32's `1b` cuDNN step on an H100: 33.07 + 15.48 ms + 29.34 GB / 3.35 TB/s (8.758 ms)
    = 57.308 ms, and 24.71 TFLOP / 57.308 ms / 989 TFLOP/s = 43.6%. Fusions of other sources
    count nothing; a materialized attention (no attention kernels) is flagged as a loose bound."""
    from experiments.bench_profile import kernel_floor, kernel_floor_line
    from experiments.bench_suite import PEAKS

    profile = {"by_category_s": {"matmul": 33.07e-3, "other": 25.78e-3, "attention": 15.48e-3},
               "traffic": {"fusion_top": [{"source": "jit(step)/add at update.py:42", "bytes": 29.34e9, "kernels": 387},
                                          {"source": "jvp()/mul at decoder.py:457", "bytes": 3.0e9, "kernels": 22}]}}
    floor = kernel_floor(profile, 24.71e12, PEAKS["h100"])
    assert abs(floor["optimizer_s"] - 29.34e9 / 3.35e12) < 1e-9 and floor["optimizer_bytes"] == 29.34e9
    assert abs(floor["seconds"] - 57.308e-3) < 1e-5 and abs(floor["mfu"] - 0.436) < 5e-4
    line = kernel_floor_line(floor)
    assert "= 57.31 ms, so at most 43.6% MFU" in line and "loose" not in line and "program" not in line
    # With the bytes by kind (as session 36's trace of the step at pack 8 counted them): the matmuls
    # and attention as they ran plus 67.9 GB of other kernels at 3.35 TB/s (20.269 ms) = 68.819 ms, 36.3%.
    moved = {**profile, "traffic": {**profile["traffic"],
                                    "bytes": {"fusion": 67.8e9, "other": 0.1e9, "matmul": 40.3e9, "attention": 6.8e9}}}
    program = kernel_floor(moved, 24.71e12, PEAKS["h100"])
    assert program["program_bytes"] == pytest.approx(67.9e9) and program["seconds"] == floor["seconds"]
    assert abs(program["program_s"] - 68.819e-3) < 1e-5 and abs(program["program_mfu"] - 0.3630) < 5e-4
    assert "on the 67.9 GB it moves: 68.82 ms, at most 36.3% MFU" in kernel_floor_line(program)
    einsum = {**profile, "by_category_s": {"matmul": 42.81e-3, "other": 36.56e-3}}
    assert "loose" in kernel_floor_line(kernel_floor(einsum, 24.71e12, PEAKS["h100"]))
    assert kernel_floor({"error": "no device kernels"}, 1e12, PEAKS["h100"]) is None
    assert kernel_floor(profile, 1e12, None) is None
    # A trace stored before the program's traffic was counted has no optimizer bytes to add: no bound.
    assert kernel_floor({"by_category_s": profile["by_category_s"]}, 24.71e12, PEAKS["h100"]) is None
    # One whose optimizer is not among the traffic's top sources says it left the optimizer out.
    elsewhere = {**profile, "traffic": {"fusion_top": profile["traffic"]["fusion_top"][1:]}}
    assert "its bytes are not counted" in kernel_floor_line(kernel_floor(elsewhere, 24.71e12, PEAKS["h100"]))


def test_least_elementwise_bytes_by_hand():
    """`elementwise_bytes`, the least the grouped step moves outside its matmuls and attention, on
    the tiny shapes by hand (G = 2, K = 8, prefix 10, suffix 3: 2 (10 + 8 * 3) = 68 decoder tokens;
    hd 16; ViT 2 * (16 + 1) = 34 tokens, 1 block run of its 2). bf16 compute, fp32 weights:
    a full layer 2 norms * 8 * 2 * 64 + RoPE 4 * 2 * (4 + 2) * 16 + SwiGLU 8 * 2 * 128 = 4,864 B a
    token; the last layer's norm and k's RoPE 1,024 + 256; a trained ViT block 2 * 8 * 2 * 64 +
    5 * 2 * 128 = 3,328; Adam 6 * 4 + 2 + 2 = 28 a parameter. A frozen ViT (LoRA): forward only,
    2 * 4 * 2 * 64 + 2 * 2 * 128 = 1,536; bf16 adapters, no copy: 6 * 2 + 2 = 14."""
    import dataclasses

    from experiments.bench_suite import elementwise_bytes

    cfg = verifier_preset("tiny", dtype="bfloat16", param_dtype="float32")
    got = elementwise_bytes(cfg, 10, 3, groups=2, k=8, trainable=1000)
    assert got == {"decoder": 68 * (4864 + 1024 + 256), "vit": 34 * 3328, "optimizer": 28 * 1000,
                   "total": 68 * 6144 + 34 * 3328 + 28 * 1000}
    lora = dataclasses.replace(cfg, lora=LoRAConfig(8, 16), param_dtype="bfloat16")
    got = elementwise_bytes(lora, 10, 3, groups=2, k=8, trainable=1000)
    assert got["decoder"] == 68 * 6144 and got["vit"] == 34 * 1536 and got["optimizer"] == 14 * 1000
    # The `1b` row's (263 + 8 * 33 tokens a group, 1,118,995,713 weights): 47.85 GB, the figure
    # BENCHMARKS.md's floor for that step rests on.
    big = elementwise_bytes(verifier_preset("1b", dtype="bfloat16", param_dtype="float32"), 263, 33, groups=8, k=8,
                            trainable=1_118_995_713)
    assert abs(big["total"] / 1e9 - 47.850) < 1e-3 and big["optimizer"] == 28 * 1_118_995_713


def test_library_kernel_floor_adds_the_least_bytes_at_the_cards_and_the_optimizers_bandwidth():
    """`kernel_floor` with the least elementwise bytes, by hand on session 36's `1b` trace: matmuls
    32.60 + attention 10.48 ms + 47.85 GB / 3.35 TB/s (14.284 ms) = 57.364 ms, 24.71 TFLOP at
    989 TFLOP/s in it 43.55%; the optimizer's 29.34 GB in 9.84 ms is 2.982 TB/s, at which the bytes
    take 16.048 ms: 59.128 ms, 42.25%. A trace without the optimizer's time gives the first only."""
    from experiments.bench_profile import kernel_floor, kernel_floor_line
    from experiments.bench_suite import PEAKS

    profile = {"by_category_s": {"matmul": 32.60e-3, "other": 24.73e-3, "attention": 10.48e-3},
               "by_source": [{"source": "jit(step)/add at update.py:42", "s": 9.84e-3, "kernels": 387},
                             {"source": "jvp()/mul at decoder.py:470", "s": 1.92e-3, "kernels": 43}],
               "traffic": {"fusion_top": [{"source": "jit(step)/add at update.py:42", "bytes": 29.34e9, "kernels": 387}]}}
    floor = kernel_floor(profile, 24.71e12, PEAKS["h100"], 47.85e9)
    assert abs(floor["least_s"] - 57.364e-3) < 2e-6 and abs(floor["least_mfu"] - 0.4355) < 5e-4
    assert abs(floor["optimizer_tbs"] - 2.982) < 1e-3
    assert abs(floor["least_measured_s"] - 59.128e-3) < 2e-6 and abs(floor["least_measured_mfu"] - 0.4225) < 5e-4
    line = kernel_floor_line(floor)
    assert "47.9 GB the rest must move at the least" in line and "57.36 ms, at most 43.6% MFU" in line
    assert "at the 2.98 TB/s the optimizer's kernels reached: 59.13 ms, at most 42.3% MFU" in line
    untimed = kernel_floor({**profile, "by_source": []}, 24.71e12, PEAKS["h100"], 47.85e9)
    assert "least_measured_s" not in untimed and "reached" not in kernel_floor_line(untimed)
    assert "least_s" not in kernel_floor(profile, 24.71e12, PEAKS["h100"])


def test_a_long_runs_kernels_are_the_slope_between_two_traces():
    """`steady`, by hand: traces of 3 and 9 calls, busy 67.93 and 64.00 ms a call, give a step of a
    long run (9 * 64.00 - 3 * 67.93) / 6 = 62.035 ms busy; matmul (9 * 31.0 - 3 * 32.55) / 6 = 30.225,
    attention 9.775, the optimizer's source 9.33 ms. The floors then come from those: 40.0 ms of
    library kernels + 47.85 GB at 3.35 TB/s = 54.284 ms (46.0%); the optimizer's 29.34 GB in 9.33 ms
    is 3.145 TB/s, at which 55.216 ms (45.3%). A failed trace, or traces not in order, give none."""
    from experiments.bench_profile import kernel_floor, steady, steady_line
    from experiments.bench_suite import PEAKS

    opt = "jit(step)/add at update.py:42"
    short = {"calls": 3, "busy_s": 67.93e-3, "span_s": 75.15e-3,
             "by_category_s": {"matmul": 32.55e-3, "other": 24.73e-3, "attention": 10.45e-3},
             "by_source": [{"source": opt, "s": 9.84e-3, "kernels": 387}, {"source": "only here", "s": 1e-3}],
             "traffic": {"fusion_top": [{"source": opt, "bytes": 29.34e9, "kernels": 387}]}}
    long = {"calls": 9, "busy_s": 64.0e-3, "span_s": 66.0e-3,
            "by_category_s": {"matmul": 31.0e-3, "other": 23.5e-3, "attention": 10.0e-3, "copy": 0.6e-3},
            "by_source": [{"source": opt, "s": 9.5e-3, "kernels": 387}]}
    st = steady(short, long)
    assert st["calls"] == [3, 9] and abs(st["busy_s"] - 62.035e-3) < 1e-9 and abs(st["span_s"] - 61.425e-3) < 1e-9
    assert abs(st["by_category_s"]["matmul"] - 30.225e-3) < 1e-9 and abs(st["by_category_s"]["attention"] - 9.775e-3) < 1e-9
    assert abs(st["by_category_s"]["copy"] - 0.9e-3) < 1e-9  # none in the short trace: 9 * 0.6 / 6
    assert [b["source"] for b in st["by_source"]] == [opt] and abs(st["by_source"][0]["s"] - 9.33e-3) < 1e-9
    assert st["traffic"] is short["traffic"]
    assert "traced again for 9 calls" in steady_line(st) and "busy 62.04 ms a step" in steady_line(st)
    floor = kernel_floor(st, 24.71e12, PEAKS["h100"], 47.85e9)
    assert abs(floor["least_s"] - 54.2836e-3) < 2e-6 and abs(floor["least_mfu"] - 0.4603) < 5e-4
    assert abs(floor["optimizer_tbs"] - 3.1447) < 1e-3 and abs(floor["least_measured_mfu"] - 0.4525) < 5e-4
    assert steady({"error": "no kernels"}, long) is None and steady(short, {"error": "x"}) is None
    assert steady(long, short) is None


def test_hlo_traffic_counts_each_kernels_bytes_by_kind(tmp_path, capsys):
    """The bytes each kernel of a compiled program moves, by hand on a small entry computation: a
    fusion's result plus its operands, a parameter it only slices as the slices; cuBLAS calls and
    Triton GEMM fusions as matmuls; the CLI's table at a bandwidth, and exit 2 on an unreadable file.
    Then on this CPU's own compiled program: every fusion counted, none with negative bytes."""
    import gzip

    import jax.numpy as jnp

    from experiments.bench_profile import hlo_traffic, main, traffic_summary

    text = """HloModule m
%fused_slice (p.0: f32[4,8], p.1: bf16[4,2]) -> f32[4,2] {
  %p.0 = f32[4,8]{1,0} parameter(0)
  %p.1 = bf16[4,2]{1,0} parameter(1)
  %slice.2 = f32[4,2]{1,0} slice(%p.0), slice={[0:4], [0:2]}
  %convert.3 = f32[4,2]{1,0} convert(%p.1)
  ROOT %add.4 = f32[4,2]{1,0} add(%slice.2, %convert.3), metadata={op_name="jit(f)/add" source_file="/m/x.py" source_line=3}
}

%gemm_fusion_dot.5_computation (q.0: bf16[4,8], q.1: bf16[8,16]) -> bf16[4,16] {
  %q.0 = bf16[4,8]{1,0} parameter(0)
  %q.1 = bf16[8,16]{1,0} parameter(1)
  ROOT %dot.6 = bf16[4,16]{1,0} dot(%q.0, %q.1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

ENTRY %main (a: f32[4,8], b: bf16[4,2], c: bf16[4,8], d: bf16[8,16]) -> f32[4,2] {
  %a = f32[4,8]{1,0} parameter(0)
  %b = bf16[4,2]{1,0} parameter(1)
  %c = bf16[4,8]{1,0} parameter(2)
  %d = bf16[8,16]{1,0} parameter(3)
  %cublas.7 = (bf16[4,16]{1,0}, s8[64]{0}) custom-call(%c, %d), custom_call_target="__cublas$lt$matmul"
  %gemm_fusion_dot.5 = bf16[4,16]{1,0} fusion(%c, %d), kind=kCustom, calls=%gemm_fusion_dot.5_computation
  %copy.8 = bf16[8,16]{0,1} copy(%d)
  ROOT %loop_add_fusion = f32[4,2]{1,0} fusion(%a, %b), kind=kLoop, calls=%fused_slice
}
"""
    got = {k["name"]: (k["kind"], k["bytes"]) for k in hlo_traffic(text)}
    mm = 4 * 16 * 2 + 4 * 8 * 2 + 8 * 16 * 2  # result + both operands, bf16
    assert got == {"cublas.7": ("matmul", mm + 64), "gemm_fusion_dot.5": ("matmul", mm),
                   "copy.8": ("other", 2 * 8 * 16 * 2),
                   "loop_add_fusion": ("fusion", 4 * 2 * 4 + 4 * 2 * 4 + 4 * 2 * 2)}  # out, a's slice, b
    summary = traffic_summary(hlo_traffic(text))
    assert summary["bytes"] == {"matmul": 2 * mm + 64, "other": 512, "fusion": 80}
    assert summary["fusion_top"] == [{"source": "jit(f)/add at x.py:3", "bytes": 80, "kernels": 1}]
    path = tmp_path / "step.hlo.txt.gz"
    path.write_bytes(gzip.compress(text.encode()))
    assert main([str(path), "--bandwidth-tbs", "1e-9"]) == 0  # 1 kB/s: a byte a millisecond
    out = capsys.readouterr().out
    assert "4 kernels" in out and "80.00 ms  x1    jit(f)/add at x.py:3" in out and "960.00 ms" in out
    assert main([str(tmp_path / "missing.gz")]) == 2

    def f(x, y):
        return jnp.tanh(x @ y).sum(0) * 2

    compiled = jax.jit(f).lower(jnp.ones((32, 64)), jnp.ones((64, 16))).compile().as_text()
    kernels = hlo_traffic(compiled)
    assert kernels and all(k["bytes"] > 0 for k in kernels)
    assert sum(k["bytes"] for k in kernels) >= (32 * 64 + 64 * 16) * 4  # at least the inputs, read once


def test_xla_variants_are_checked_before_anything_runs(tmp_path, capsys):
    """`--xla-variant` takes a JSON object of XLA options; anything else is exit 2 naming it, before a
    job starts; a good one reaches the train worker's command line in a canonical form."""
    from experiments import bench_suite

    for bad in ("notjson", "[1]", "{}", '{"dot_merger": 0}', '{"xla_gpu_x": [1]}'):
        with pytest.raises(SystemExit) as e:
            bench_suite.main(["--out", str(tmp_path / "o"), "--only", "train", "--xla-variant", bad])
        assert e.value.code == 2 and "--xla-variant" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    from experiments.bench_args import xla_options

    assert xla_options('{"xla_b": 1, "xla_a": true}') == '{"xla_a": true, "xla_b": 1}'


def test_train_packs_are_checked_before_anything_runs(tmp_path, capsys):
    """`--train-pack` packs a fused attention's rows: with the einsum attention, or below 1, it is
    exit 2 saying what to change, before a job starts; a good one reaches the train worker's command line."""
    import argparse

    from experiments import bench_suite

    for bad, want in ((["--train-pack", "4"], "add --attention cudnn"),
                      (["--attention", "cudnn", "--train-pack", "0"], "1 or more")):
        with pytest.raises(SystemExit) as e:
            bench_suite.main(["--out", str(tmp_path / "o"), "--only", "train", *bad])
        assert e.value.code == 2 and want in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    args = argparse.Namespace(
        byte_prompt=False, previous_layouts=False, xla_variant=[], train_pack=[4, 8], out="o", task="t", quick=True,
        no_attribution=True, groups=None, attention="cudnn", remat="auto", fp32_check=True, fit_optimizer=True,
        trace_variants=True)
    command = dict(bench_suite.jobs("train", args, bench_suite.sizes(quick=True), "raw"))["train"]
    assert " --train-pack 4 --train-pack 8 --fit-optimizer --trace-variants" in " ".join(command)


def test_a_training_step_at_another_pack_is_timed_beside_and_held_to_the_default_one(monkeypatch):
    """`--train-pack P`: the grouped step with the fused attention packing P candidate rows a query
    sequence under the gradient (`bench_train.training_pack`) runs the attention at that pack,
    forward and backward, from the same weights as the row's step (at `decoder.TRAIN_PACK`, 8), and
    its losses at those weights and after one update equal the row's (fp32 here, so to rounding),
    and its verdict names both; a pack above K runs as K and says so; the pack goes back to the
    default after. The row's own figures are handed out before the first variant is built, then
    once after each, so that a job killed in a variant keeps them."""
    from experiments import bench_suite, bench_train
    from rmjax.models import decoder
    from rmjax.models.verifier import verifier_preset

    cfg = verifier_preset("tiny", attention="xla")
    sz = {**bench_suite.sizes(quick=True), "steps": 1}
    batch = bench_train.inputs(cfg, sz["groups"], sz["k"])
    packs, real = [], decoder._shared_packed
    monkeypatch.setattr(decoder, "_shared_packed", lambda *a: packs.append(a[-1] if len(a) == 8 else 1) or real(*a))
    monkeypatch.setattr(decoder, "pack_size", lambda *a: 2)  # marks the forward-only calls (a loss alone)
    updates = []
    out = bench_suite._train_row(cfg, "grouped", batch, sz, attribute=False, profile=False, gemm_dtype=None,
                                 prefix=0, suffix=0, packs=[1, 16],
                                 on_update=lambda done: updates.append(copy.deepcopy(done)))
    # The row's step at TRAIN_PACK (8, here K: the whole group), then the variants' at 1 and at K
    assert decoder.TRAIN_PACK == 8 == sz["k"] and [p for p in packs if p != 2] == [8, 1, 8], packs
    assert [len(u.get("packs", [])) for u in updates] == [0, 1, 2] and updates[-1] == out
    assert updates[0]["step_s"] == out["step_s"] and updates[0]["losses"] == out["losses"]
    packed, capped = out["packs"]
    assert packed["pack"] == 1 and packed["default"] == 8 and packed["passed"]
    assert packed["first_rel"] <= 1e-5 and packed["update_rel"] <= 1e-4, packed
    assert (capped["pack"], capped["asked"]) == (sz["k"], 16) and capped["passed"]  # a pack above K runs as K
    note = bench_suite.variant_verdict(packed)
    assert "at the initial weights" in note and "(both within 1e-2)" in note and "after 1 update " in note
    # A result stored before session 32 kept only the last loss, its check then.
    assert bench_suite.variant_verdict({"loss_rel": 0.079}) == "loss rel. diff 7.9e-02 **FAILED** (over 1e-2)"


def test_the_step_a_long_run_sees_is_the_slope_of_two_timed_runs():
    """`bench_train.steady_state`: runs of 6 and 24 steps that took 0.65 s and 2.45 s are 0.1 s a
    step plus 0.05 s once a run (by hand), and a host that enqueued the 24 in 0.48 s took 0.02 s a
    step. `time_step(timing=)` steps its donated state through the timed run and then the two
    longer ones (the state counts its calls) and records them, without adding their losses to
    `losses`, whose first entries the variants' checks read."""
    import jax.numpy as jnp

    from experiments import bench_suite

    t = bench_train.steady_state(6, 0.65, 24, 2.45, 0.48, 0.03)
    assert t["step_s"] == pytest.approx(0.1) and t["fixed_s"] == pytest.approx(0.05)
    assert t["enqueue_s"] == pytest.approx(0.02) and (t["steps"], t["longer_steps"]) == (6, 24)
    assert bench_suite.steady_state_line(t) == ("a run of 24 steps in 2.5 s against 6 in 650.00 ms: a step "
                                                "alone 100.00 ms and 50.00 ms once a run; the host enqueues "
                                                "a step in 20.00 ms, the first in 30.00 ms")
    noisy = bench_suite.steady_state_line(bench_train.steady_state(3, 0.30, 6, 0.62, 0.12, 0.03))  # the intercept below 0
    assert "a step alone 106.67 ms and -20.00 ms once a run" in noisy
    step = jax.jit(lambda calls, x: (calls + 1, (calls + x).astype(jnp.float32)), donate_argnums=0)
    losses, timing, after = [], {}, []
    _, _, last, _ = bench_train.time_step(step, jnp.int32(0), (jnp.int32(0),), 3, losses=losses, timing=timing,
                                          after=lambda one, compiled: after.append(float(one())))
    assert losses == [0.0, 1.0, 2.0, 3.0] and last == 3.0  # the warm-up, 3 timed steps, whose last it returns
    assert bench_train.LONG_RUN == 8 and after == [52.0]  # 1 + 3 + 6 + 24 calls, then 6 of each of the 3 loops
    assert (timing["steps"], timing["longer_steps"]) == (6, 24) and timing["longer_s"] > 0 < timing["first_s"]
    assert timing["fixed_s"] == pytest.approx(timing["first_s"] - 6 * timing["step_s"])
    assert 0 < timing["first_call_s"] <= 24 * timing["enqueue_s"]
    assert timing["loops"]["steps"] == 6 and all(timing["loops"][f"{n}_s"] > 0 for n in LOOPS)
    assert "; as a training loop, reading each loss before the next step " in bench_suite.steady_state_line(timing)


LOOPS = ("read_each", "one_in_flight", "back_to_back")


def test_the_training_loops_read_each_loss_one_step_late_or_at_the_end():
    """`bench_train.time_loops` drives 3 steps three ways, in this order of dispatches (d) and
    loss reads (r), each step's batch put on the device afresh from the host's copy."""
    import jax.numpy as jnp

    events = []

    class Loss:
        def __init__(self, i):
            self.i = i

        def __float__(self):
            events.append(f"r{self.i}")
            return 0.0

    def compiled(calls, x):
        assert isinstance(x, jax.Array) and int(x) == 7
        events.append(f"d{calls % 3}")
        return calls + 1, Loss(calls % 3)

    calls, got = bench_train.time_loops(compiled, 0, (jnp.int32(7),), 3)
    assert calls == 9 and got["steps"] == 3 and all(got[f"{n}_s"] > 0 for n in LOOPS)
    assert " ".join(events) == ("d0 r0 d1 r1 d2 r2 "  # read_each
                                "d0 d1 r0 d2 r1 r2 "  # one_in_flight, as rmjax.train.fit
                                "d0 d1 d2 r0 r1 r2")  # back_to_back


def test_compile_only_allocates_nothing_and_sizes_the_arguments(tmp_path):
    """`bench_train --compile-only`: the abstract step's argument bytes are the state's and the
    batch's, summed here from their shapes (an allocated state would give the same); the
    program's estimate holds at least its inputs."""
    import json

    import numpy as np

    cfg = verifier_preset("tiny", dtype="bfloat16")
    step, state, model = bench_train.make_step(cfg, "grouped", abstract=True)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(state))
    out = tmp_path / "c.json"
    assert bench_train.main(["--presets", "tiny", "--modes", "grouped", "--groups", str(G), "--k", str(K),
                             "--compile-only", "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    batch = bench_train.inputs(cfg, G, K)
    nbytes = lambda tree: sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))  # noqa: E731
    assert row["argument_bytes"] == nbytes(state) + nbytes(batch)
    assert row["params"] == count_params(model) and row["compile_s"] > 0 and row["lower_s"] > 0
    assert row["peak_bytes"] >= row["argument_bytes"] and row["alias_bytes"] > 0  # the state is donated
    jax.clear_caches()


def test_attention_alone_checks_each_implementation_against_einsum(monkeypatch):
    """`time_attention` (the suite's attention-alone figure and cuDNN pre-flight) times every
    implementation at the step's attention calls, passes the ones that match einsum's gradients,
    fails one that does not, and records a refused one instead of crashing."""
    cfg = verifier_preset("tiny")
    calls = bench_train.attention_calls(cfg, G, K, T, S, "grouped")
    n = cfg.decoder.num_layers
    assert [(c["name"], c["c"], c["length"], c["shared"], c["layers"]) for c in calls] == \
        [("prefill", 1, T, 0, n - 1), ("extend", K, S, T, n - 1)]
    assert bench_train.attention_calls(cfg, G, K, T, S, "per-pair")[0]["g"] == G * K
    out = bench_train.time_attention(cfg, calls, ("einsum", "einsum-autodiff", "xla", "bogus"), repeats=1)
    for impl in ("einsum-autodiff", "xla"):
        assert all(c["grad_check_passed"] for c in out[impl]["calls"].values()), out[impl]
        assert out[impl]["seconds"] > 0
    assert "error" in out["bogus"]
    wrong = bench_train.autodiff_attention
    monkeypatch.setattr(bench_train, "autodiff_attention", lambda q, *a: wrong(q * 1.5, *a))  # a scale bug
    out = bench_train.time_attention(cfg, calls, ("einsum", "einsum-autodiff"), repeats=1)
    assert not any(c["grad_check_passed"] for c in out["einsum-autodiff"]["calls"].values())


def test_train_rows_retry_with_remat_after_running_out_of_memory(monkeypatch):
    """`--remat auto`: the grouped step runs without remat first and, only if that is out of
    memory, again with it (the row keeps the first error); per-pair rows of small presets run as
    they are, and any other error is not swallowed. The model work is stubbed: this is the policy."""
    import argparse

    from experiments import bench_suite

    def fake_row(cfg, mode, *a, **kw):
        if mode == "grouped" and not cfg.remat:
            raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 94 GiB")
        return {"step_s": 1.0}

    monkeypatch.setattr(bench_suite, "_train_row", fake_row)
    monkeypatch.setattr(bench_train, "time_attention", lambda *a, **kw: {"einsum": {"seconds": 0.0, "calls": {}}})
    args = argparse.Namespace(worker="train", remat="auto", attention="einsum", byte_prompt=False, no_attribution=True,
                              out="unused", previous_layouts=False,
                              xla_variant=[], train_pack=[], fit_optimizer=False, trace_variants=False)
    sz = bench_suite.sizes(quick=True)
    emitted = []
    rows = bench_suite.worker_train(args, sz, lambda res: emitted.append(len(res["rows"])))["rows"]
    assert [(r["mode"], r["config"]["remat"], "no_remat_error" in r, "error" in r) for r in rows] == \
        [("grouped", True, True, False), ("per-pair", False, False, False)]
    assert emitted == [1, 2]  # the rows so far, after each (not the failed no-remat try)
    args.remat = "off"
    rows = bench_suite.worker_train(args, sz, lambda res: None)["rows"]
    assert rows[0]["error"].startswith("out of memory") and not rows[0]["config"]["remat"]
    monkeypatch.setattr(bench_suite, "_train_row", lambda *a, **kw: (_ for _ in ()).throw(ValueError("a bug")))
    with pytest.raises(ValueError, match="a bug"):
        bench_suite.worker_train(args, sz, lambda res: None)


def test_scoring_attention_check_catches_a_wrong_fused_attention(monkeypatch):
    """bench_latency's check of a fused attention (`--attention cudnn` on a GPU; "xla", the same
    code, here) against the einsum attention on the same weights passes the real one and fails one
    with a planted scale bug, which its shared-vs-full-sequence check alone would not see."""
    import numpy as np

    from experiments import bench_latency
    from rmjax.models import decoder

    cfg = verifier_preset("tiny", attention="xla")
    graphdef, state = bench_latency.init_verifier(cfg, 0, jax.devices()[0])
    images, prompt, tokens, _ = bench_train.inputs(cfg, 1, K)
    fused = np.asarray(bind(graphdef, state)(images, prompt, tokens))[0]
    assert bench_latency.check_attention(cfg, state, images, prompt, tokens, fused, noise=1e-7)["passed"]
    right = decoder._fused_attention
    monkeypatch.setattr(decoder, "_fused_attention", lambda q, *a, **kw: right(q * 3.0, *a, **kw))
    jax.clear_caches()
    wrong = np.asarray(bind(graphdef, state)(images, prompt, tokens))[0]
    assert not bench_latency.check_attention(cfg, state, images, prompt, tokens, wrong, noise=1e-7)["passed"]
    jax.clear_caches()


def test_packing_timings_check_each_pack_against_the_einsum_attention(monkeypatch):
    """bench_latency's attention-packing figure times every pack of `pack_choices`, records
    `pack_size`'s pick, passes the real packs and fails one with a planted bug (rows packed two by
    two reading their queries scaled, pack 1 too, so a comparison with pack 1 would miss it); a
    refused layout is a result, except for the pick, the layout scoring runs."""
    from experiments import bench_latency
    from rmjax.models import decoder

    cfg = verifier_preset("tiny", attention="xla")
    out = bench_latency.time_packing(cfg, T, S, [K], "xla", repeats=1)[str(K)]
    d = cfg.decoder
    assert out["picked"] == decoder.pack_size(K, S, T, d.num_kv_heads, d.num_heads, d.hd, 4)
    assert sorted(out["packs"]) == [1, 2, 4]
    rows = list(bench_latency.packing_rows({str(K): out}))
    assert len(rows) == 6 and all(row["passed"] and row["ms_per_layer"] > 0 for row in rows), out
    right = decoder._shared_packed
    monkeypatch.setattr(decoder, "_shared_packed", lambda q, *a, pack=1, per_head_bias=True, **kw: right(
        q * (1.5 if pack in (1, 2) or not per_head_bias else 1.0), *a, pack=pack, per_head_bias=per_head_bias, **kw))
    out = bench_latency.time_packing(cfg, T, S, [K], "xla", repeats=1)[str(K)]
    assert [out["packs"][p]["passed"] for p in (1, 2, 4)] == [False, False, True]
    assert not any(out["packs"][p]["one_bias"]["passed"] for p in (1, 2, 4))
    assert "2: " in bench_latency.packing_lines({str(K): out})[0] and "FAIL" in bench_latency.packing_lines({str(K): out})[0]

    def refuse(q, *a, pack=1, **kw):
        if pack != 1:
            raise ValueError("planted: this layout is refused")
        return right(q, *a, pack=pack, **kw)

    monkeypatch.setattr(decoder, "_shared_packed", refuse)
    out = bench_latency.time_packing(cfg, T, S, [K], "xla", repeats=1)[str(K)]
    assert out["picked"] != 1 and "error" in out["packs"][out["picked"]]
    assert [out["packs"][p]["passed"] for p in (1, 2, 4)] == [p != out["picked"] for p in (1, 2, 4)]


def test_suite_packs_what_ran_before_a_cut_off(tmp_path):
    """A device call can be cut off mid-benchmark: the suite's packed folder must already hold the log
    so far, and a benchmark past its time is killed and recorded, not waited for."""
    import sys
    import tarfile

    from experiments.bench_suite import pack, run_job

    out = tmp_path / "suite_x"
    (out / "logs").mkdir(parents=True)
    (out / "raw").mkdir()
    dest = str(tmp_path / "suite.tgz")
    ticks = []

    def tick():
        ticks.append(1)
        pack(str(out), dest)

    cmd = [sys.executable, "-c", "import time; print('stage one done', flush=True); time.sleep(30)"]
    status = run_job("slow", cmd, str(out), timeout=1.5, tick=tick, every=0.5)
    assert status["rc"] is None and status["error"].startswith("timed out") and status["seconds"] < 10
    assert ticks, "no tick while the benchmark ran"
    with tarfile.open(dest) as tar:
        log = tar.extractfile("suite_x/logs/slow.log").read().decode()
    assert "stage one done" in log
    ok = run_job("fast", [sys.executable, "-c", "print('x')"], str(out), timeout=10, every=0.5)
    assert ok["rc"] == 0 and "no result" in ok["error"]  # ran, but wrote no raw/fast.json


def test_a_worker_cut_off_leaves_its_finished_rows(tmp_path, monkeypatch):
    """What a worker `emit`s is on disk (marked partial) before it ends; its final result replaces it."""
    import json
    import types

    from experiments import bench_suite

    (tmp_path / "raw").mkdir()
    args = types.SimpleNamespace(worker="train", out=str(tmp_path), quick=True, groups=None)
    raw = tmp_path / "raw" / "train.json"

    def dies(args, sz, emit):
        emit({"rows": [{"mode": "grouped", "step_s": 0.1}]})
        raise MemoryError("killed here")

    monkeypatch.setitem(bench_suite.WORKERS, "train", dies)
    with pytest.raises(MemoryError):
        bench_suite.run_worker(args)
    left = json.loads(raw.read_text())
    assert left["partial"] and left["rows"] == [{"mode": "grouped", "step_s": 0.1}] and left["device"]["platform"]
    monkeypatch.setitem(bench_suite.WORKERS, "train", lambda args, sz, emit: {"rows": []})
    bench_suite.run_worker(args)
    assert "partial" not in json.loads(raw.read_text()) and not list((tmp_path / "raw").glob("*.tmp"))


def test_train_worker_runs_with_the_accelerators_settings(monkeypatch, tmp_path):
    """The GPU run's train rows, unstubbed, at tiny size on the CPU: bf16 compute, a bf16 frozen
    base under LoRA, the parts and the bf16 matmuls timed alone, and cuDNN tried and refused (there is
    none here) without ending the row. A first GPU call is too scarce to find such a bug in."""
    import argparse
    import gzip

    import jax.numpy as jnp

    from experiments import bench_suite

    monkeypatch.setattr(bench_suite, "accelerated", lambda: True)
    args = argparse.Namespace(worker="train_lora", remat="auto", attention="einsum", byte_prompt=False,
                              no_attribution=False, out=str(tmp_path), previous_layouts=True,
                              xla_variant=['{"xla_gpu_dot_merger_threshold_mb": 0}', '{"xla_gpu_no_such_flag": 1}'],
                              train_pack=[4], fit_optimizer=True, trace_variants=True)
    (tmp_path / "raw").mkdir()
    sz = {**bench_suite.sizes(quick=True), "steps": 1}
    emitted = []
    rows = bench_suite.worker_train(args, sz, lambda res: emitted.append(copy.deepcopy(res["rows"])))["rows"]
    assert [r["mode"] for r in rows] == ["grouped", "per-pair"] and not any("error" in r for r in rows)
    # The grouped row went out timed before its side variants were built, and again after each.
    firsts = [e[0] for e in emitted if len(e) == 1]
    assert firsts[0]["step_s"] == rows[0]["step_s"] and "previous" not in firsts[0] and "variants" not in firsts[0]
    assert [len(e.get("variants", [])) for e in firsts] == [0, 0, 1, 2, 2, 2]
    assert "fit_optimizer" in firsts[4] and "fit_optimizer" not in firsts[3]
    assert firsts[-1]["variants"] == rows[0]["variants"]
    grouped = rows[0]
    assert grouped["config"]["dtype"] == "bfloat16" and grouped["config"]["param_dtype"] == "bfloat16"
    assert "error" in grouped["attention_alone"]["cudnn"]  # tried; the CPU has no cuDNN
    assert jnp.isfinite(grouped["loss"]) and grouped["step_s"] > 0 and grouped["comparisons"] == 2 * 28
    assert grouped["compile_s"] > 0
    assert grouped["gemm"] and grouped["gemm_separate"] and grouped["trainable"] < grouped["params"]
    # The step's device trace ran (3 more steps after the timing); a CPU trace has no GPU kernels.
    assert "no device kernels" in grouped["profile"]["error"] and "profile" not in rows[1]
    assert "no device kernels" in grouped["profile_long"]["error"] and "profile_long" not in rows[1]
    # The step as compiled before the barrier, from the same weights: the same losses at those weights
    # and after one update (and, at this size, after every step).
    before = grouped["previous"]
    assert before["passed"] and before["first_rel"] <= 1e-2 and before["update_rel"] <= 1e-2
    assert len(before["losses"]) == len(grouped["losses"]) == 2 and before["loss_rel"] <= 1e-2
    assert before["step_s"] > 0 and "previous" not in rows[1]
    # ... and with other XLA options: one this XLA takes, one it refuses, which costs the row nothing.
    merged, refused = grouped["variants"]
    assert merged["options"] == {"xla_gpu_dot_merger_threshold_mb": 0} and merged["passed"]
    # --trace-variants: the variant's long run and its two traces, taken as the row's are.
    assert merged["timing"]["longer_steps"] == 8 and "step_s" in merged["timing"]
    assert "no device kernels" in merged["profile"]["error"] and "no device kernels" in merged["profile_long"]["error"]
    assert "packs" not in grouped  # the einsum attention packs nothing
    # ... and with rmjax.train's optimizer: clipping before Adam's sign-like first update, so to rounding.
    clipped = grouped["fit_optimizer"]
    assert clipped["passed"] and clipped["step_s"] > 0 and "fit_optimizer" not in rows[1]
    assert "No such compile option" in refused["error"] and "variants" not in rows[1]
    # ... and the optimized program its kernels are named from came back beside raw/train_lora.json.
    assert [p.name for p in (tmp_path / "raw").iterdir()] == ["train_lora_grouped.hlo.txt.gz"]
    assert b"HloModule" in gzip.decompress((tmp_path / "raw" / "train_lora_grouped.hlo.txt.gz").read_bytes())
    # The table's attribution: a step timed faster than its loss + gradients claims no update time.
    table = lambda: bench_suite.rows_train({"train_lora": {"result": {"rows": rows}}},  # noqa: E731
                                           bench_suite.PEAKS["h100"])[0]["note"]
    grouped["step_s"] = grouped["grad_s"] + 2e-3
    assert "+ update 2.00 ms" in table() and "device profile: the trace holds no device kernels" in table()
    assert grouped["timing"]["longer_steps"] == 8 and "; a run of 8 steps in " in table()  # a long run's step
    assert "as taken before session 38" not in table()
    grouped["timing"].update(steps=3, longer_steps=6)  # a row stored before LONG_RUN: its slope says so
    assert "(a slope between runs of 3 and 6 steps, as taken before session 38" in table()
    grouped["timing"].update(steps=2, longer_steps=8)
    assert "timing" not in rows[1]
    assert "backward without its barrier (before session 31): " in table() and "(both within 1e-2)" in table()
    assert 'compiled with {"xla_gpu_dot_merger_threshold_mb": 0}: ' in table()
    assert (f"; over a long run {bench_suite._seconds(merged['timing']['step_s'])} against "
            f"{bench_suite._seconds(grouped['timing']['step_s'])}; its device profile: the trace holds no device "
            "kernels") in table()
    assert 'compiled with {"xla_gpu_no_such_flag": 1}: **FAILED**: ' in table()
    assert "; with rmjax.train's optimizer (clip to 0.3, then AdamW): " in table()
    grouped["step_s"] = grouped["grad_s"] - 1e-3
    assert "the whole step 1.00 ms faster than that (no update time" in table() and "update -" not in table()
    # A peer kept from an earlier call (its own job skipped for time in this one) says so in the row.
    kept = {"train_lora": {"result": {"rows": rows}},
            "peer_train_tiny_r8": {"result": {"comparisons_per_s": 10.0}, "note": "measured in call A"}}
    assert "; the peer: measured in call A" in bench_suite.rows_train(kept, bench_suite.PEAKS["h100"])[0]["note"]


def test_suite_budget_keeps_time_for_the_jobs_to_come_and_a_new_machine_keeps_the_old_table(tmp_path, monkeypatch):
    """Under --budget each job's time limit leaves RESERVE_S (45 s) for every job still to come:
    the first of four in a 300 s call gets 300 - 15 - 3 x 45 = 150 s. When it overruns (killed
    20 s late, at 170 s), the second would get 300 - 170 - 15 - 90 = 25 s, less than 45: recorded
    as skipped, not started; the third gets 300 - 170 - 15 - 45 = 70 s, the last the rest. A
    bench.json measured on another device is moved aside under a dated name, never emptied in place."""
    import json

    from experiments import bench_suite

    assert bench_suite.RESERVE_S == 45
    clock = [0.0]
    monkeypatch.setattr(bench_suite.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(bench_suite, "probe_device", lambda: {"platform": "gpu", "device_kind": "card B"})
    monkeypatch.setattr(bench_suite, "jobs", lambda path, *a: [(f"{path}_{i}", ["true"]) for i in range(2)])
    limits, spend = {}, {"score_0": 170.0, "score_1": 10.0, "train_0": 10.0, "train_1": 0.0}

    def run_job(name, cmd, out, timeout, tick=None):
        limits[name] = timeout
        clock[0] += spend[name]
        return {"rc": 0, "seconds": spend[name], "result": {}}

    monkeypatch.setattr(bench_suite, "run_job", run_job)
    monkeypatch.setitem(bench_suite.ROWS, "score", lambda jobs, peak: [])
    monkeypatch.setitem(bench_suite.ROWS, "train", lambda jobs, peak: [])
    out = tmp_path / "suite"
    out.mkdir()
    old = {"device": {"platform": "gpu", "device_kind": "card A"}, "quick": False, "paths": {"sim": {"rows": [1]}}}
    (out / "bench.json").write_text(json.dumps(old))
    assert bench_suite.main(["--out", str(out), "--only", "score,train", "--budget", "300"]) == 0
    assert limits == {"score_0": 150, "train_0": 70, "train_1": 300 - 180 - 15}
    bench = json.loads((out / "bench.json").read_text())
    assert set(bench["paths"]) == {"score", "train"} and bench["device"]["device_kind"] == "card B"
    assert bench["paths"]["score"]["jobs"]["score_1"]["error"].startswith("skipped: --budget spent or --timeout too short (25 s for it")
    kept = [p for p in out.iterdir() if p.name.startswith("bench.") and p.name not in ("bench.json", "bench.md")]
    assert len(kept) == 1 and json.loads(kept[0].read_text()) == old


def test_rebuild_takes_in_what_a_cut_off_call_left_only_in_raw(tmp_path, monkeypatch):
    """A call killed at its hard limit mid-job leaves that job in raw/ but not in bench.json;
    --rebuild takes it in (marked recovered), and leaves out raw files older than the call."""
    import json
    import os
    import time

    from experiments import bench_suite

    out = tmp_path / "suite"
    (out / "raw").mkdir(parents=True)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    bench = {"device": {"platform": "cpu"}, "quick": True, "date": started, "host": "test",
             "paths": {"score": {"jobs": {"score": {"rc": 0, "result": {"rows": ["s"]}}}}}}
    (out / "bench.json").write_text(json.dumps(bench))
    monkeypatch.setattr(bench_suite, "jobs", lambda path, *a: [(path, ["true"])] + [(f"peer_{path}", ["true"])])
    (out / "raw" / "train.json").write_text(json.dumps({"rows": ["t"], "partial": True}))
    (out / "raw" / "peer_train.json").write_text(json.dumps({"rows": ["old"]}))
    os.utime(out / "raw" / "peer_train.json", (time.time() - 3600,) * 2)  # an earlier call's
    seen = {}
    monkeypatch.setitem(bench_suite.ROWS, "score", lambda jobs, peak: seen.setdefault("score", jobs) and [])
    monkeypatch.setitem(bench_suite.ROWS, "train", lambda jobs, peak: seen.setdefault("train", jobs) and [])
    assert bench_suite.main(["--out", str(out), "--rebuild", "--only", "score,train"]) == 0
    assert seen["train"]["train"]["result"] == {"rows": ["t"], "partial": True}
    assert "recovered" in seen["train"]["train"]["error"] and "peer_train" not in seen["train"]
    assert seen["score"]["score"]["result"] == {"rows": ["s"]}  # what bench.json had, untouched


def test_packing_skips_temporaries_and_files_gone_between_listing_and_reading(tmp_path, monkeypatch):
    """A worker's atomic write leaves `.NAME.*.tmp` in raw/ for a moment, and a job may replace a
    file while the suite packs: neither may end the pack (it runs every 30 s beside a job)."""
    import os
    import tarfile

    from experiments import bench_suite

    out = tmp_path / "suite_x"
    (out / "raw").mkdir(parents=True)
    (out / "raw" / "train.json").write_text("{}")
    (out / "raw" / ".train.json.abc.tmp").write_text("{")
    real_walk = os.walk

    def walk(folder):  # lists a file that is renamed away before it is read
        for root, dirs, files in real_walk(folder):
            yield root, dirs, files + (["gone.json"] if root.endswith("raw") else [])

    monkeypatch.setattr(bench_suite.os, "walk", walk)
    dest = str(tmp_path / "suite.tgz")
    bench_suite.pack(str(out), dest)
    with tarfile.open(dest) as tar:
        assert sorted(tar.getnames()) == ["suite_x", "suite_x/raw", "suite_x/raw/train.json"]


def test_a_failing_pack_or_an_interrupt_leaves_no_benchmark_running(tmp_path):
    """run_job's 30 s pack failing is logged and the job goes on; anything that ends run_job itself
    kills its subprocess first (one left running would hold the GPU's memory against the next)."""
    import os
    import sys
    import time

    from experiments.bench_suite import run_job

    out = tmp_path / "suite"
    (out / "logs").mkdir(parents=True)
    (out / "raw").mkdir()

    def failing_pack():
        raise FileNotFoundError("raw/.x.tmp")

    status = run_job("a", [sys.executable, "-c", "import time; time.sleep(1.0)"], str(out), None,
                     tick=failing_pack, every=0.2)
    assert status["rc"] == 0
    pid_file = tmp_path / "pid"

    def interrupt():
        raise KeyboardInterrupt

    cmd = [sys.executable, "-c", f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(60)"]
    with pytest.raises(KeyboardInterrupt):
        run_job("b", cmd, str(out), None, tick=lambda: pid_file.exists() and interrupt(), every=0.2)
    time.sleep(0.2)
    with pytest.raises(ProcessLookupError):  # killed and reaped
        os.kill(int(pid_file.read_text()), 0)


def test_a_job_that_cannot_finish_is_skipped_with_its_path_and_the_budget_counts_from_since(tmp_path, monkeypatch):
    """The first device call, `--only train,score --budget 540` started 30 s before the suite (pip,
    nvidia-smi): train gets 540 - 30 - 15 - 3 x 45 = 360 s. When train and its peer have spent 380 s,
    the score job would get 540 - 30 - 380 - 15 - 45 = 70 s, below the 240 s a llava-7b score job needs:
    it is skipped, and its peer with it (a peer alone makes no row), so the call ends early."""
    import json

    from experiments import bench_suite

    clock = [100.0]
    monkeypatch.setattr(bench_suite.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(bench_suite.time, "time", lambda: 1_000_000.0 + clock[0])
    monkeypatch.setattr(bench_suite, "probe_device", lambda: {"platform": "gpu", "device_kind": "H100"})
    names = {"train": ["train", "peer_train_1b_r0"], "score": ["score", "peer_forward"]}
    monkeypatch.setattr(bench_suite, "jobs", lambda path, *a: [(n, ["true"]) for n in names[path]])
    limits, spend = {}, {"train": 350.0, "peer_train_1b_r0": 30.0}

    def run_job(name, cmd, out, timeout, tick=None):
        limits[name] = timeout
        clock[0] += spend[name]
        return {"rc": 0, "seconds": spend[name], "result": {}}

    monkeypatch.setattr(bench_suite, "run_job", run_job)
    for path in names:
        monkeypatch.setitem(bench_suite.ROWS, path, lambda jobs, peak: [])
    out = tmp_path / "suite"
    since = str(1_000_000.0 + clock[0] - 30)
    assert bench_suite.main(["--out", str(out), "--only", "train,score", "--budget", "540", "--since", since]) == 0
    assert limits == {"train": 360, "peer_train_1b_r0": 540 - 30 - 350 - 15 - 2 * 45}
    jobs = json.loads((out / "bench.json").read_text())["paths"]["score"]["jobs"]
    need = f"70 s for it, it needs {bench_suite.MIN_JOB_S['score']:.0f} s"
    assert jobs["score"]["skipped"] and need in jobs["score"]["error"]
    assert jobs["peer_forward"]["skipped"] and "score has no result" in jobs["peer_forward"]["error"]


def test_a_device_that_cannot_be_queried_runs_nothing_and_keeps_the_table(tmp_path, monkeypatch):
    import json

    from experiments import bench_suite

    def probe():
        raise RuntimeError("cannot query jax.devices(): CUDA_ERROR_NO_DEVICE")

    monkeypatch.setattr(bench_suite, "probe_device", probe)
    monkeypatch.setattr(bench_suite, "run_job", lambda *a, **kw: pytest.fail("a job ran"))
    out = tmp_path / "suite"
    out.mkdir()
    old = {"device": {"platform": "gpu", "device_kind": "H100"}, "quick": False, "paths": {"sim": {"rows": [1]}}}
    (out / "bench.json").write_text(json.dumps(old))
    assert bench_suite.main(["--out", str(out), "--only", "train"]) == 1
    assert json.loads((out / "bench.json").read_text()) == old and sorted(p.name for p in out.iterdir()) == \
        ["bench.json", "logs", "raw"]


def test_rebuild_after_a_later_call_keeps_the_path_an_earlier_call_was_cut_off_in(tmp_path, monkeypatch):
    """Call 1 is cut off in its train job (raw/train.json written, bench.json's train entry without
    it); call 2 runs --only score. A rebuild then takes train's raw file in by train's own date (not
    call 2's), and never drops a path bench.json had; a folder with no bench.json at all rebuilds too."""
    import json
    import os
    import time

    from experiments import bench_suite

    fmt = lambda t: time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t))  # noqa: E731
    now = time.time()
    out = tmp_path / "suite"
    (out / "raw").mkdir(parents=True)
    bench = {"device": {"platform": "gpu"}, "quick": False, "date": fmt(now), "host": "test",
             "paths": {"train": {"jobs": {}, "date": fmt(now - 3600)},
                       "train_lora": {"jobs": {}, "date": fmt(now - 3600)},
                       "score": {"jobs": {"score": {"rc": 0, "result": {"rows": ["s"]}}}, "date": fmt(now)}}}
    (out / "bench.json").write_text(json.dumps(bench))
    (out / "raw" / "train.json").write_text(json.dumps({"rows": ["t"], "partial": True}))
    os.utime(out / "raw" / "train.json", (now - 1800,) * 2)  # during call 1, before call 2
    monkeypatch.setattr(bench_suite, "jobs", lambda path, *a: [(path, ["true"])])
    for path in ("train", "train_lora", "score"):
        monkeypatch.setitem(bench_suite.ROWS, path, lambda jobs, peak: [])
    assert bench_suite.main(["--out", str(out), "--rebuild", "--only", "train,train_lora"]) == 0
    paths = json.loads((out / "bench.json").read_text())["paths"]
    assert paths["train"]["jobs"]["train"]["result"] == {"rows": ["t"], "partial": True}
    assert "train_lora" in paths and paths["score"]["jobs"]["score"]["result"] == {"rows": ["s"]}
    empty = tmp_path / "empty"
    assert bench_suite.main(["--out", str(empty), "--rebuild", "--only", "train"]) == 0


def test_cudnn_is_a_side_figure_after_the_rows_unless_the_rows_use_it(monkeypatch):
    """On a GPU with the einsum attention, the cuDNN attention-alone try runs after both train rows
    (a driver crash there must not cost them) and still lands in the grouped row; with
    `--attention cudnn` it runs first, as the pre-flight of the rows that use it."""
    import argparse

    from experiments import bench_suite

    order = []

    def time_attention(cfg, calls, impls):
        order.append(tuple(impls))
        return {i: {"seconds": 0.0, "calls": {}} for i in impls}

    monkeypatch.setattr(bench_suite, "accelerated", lambda: True)
    monkeypatch.setattr(bench_train, "time_attention", time_attention)
    monkeypatch.setattr(bench_suite, "_train_row", lambda cfg, mode, *a, **kw: order.append(mode) or {"step_s": 1.0})
    sz = bench_suite.sizes(quick=True)
    for attention, want in (("einsum", [("einsum", "einsum-autodiff"), "grouped", "per-pair", ("einsum", "cudnn")]),
                            ("cudnn", [("einsum", "einsum-autodiff", "cudnn"), "grouped", "per-pair"])):
        order.clear()
        args = argparse.Namespace(worker="train", remat="off", attention=attention, byte_prompt=False,
                                  no_attribution=True, out="unused", previous_layouts=False,
                                  xla_variant=[], train_pack=[], fit_optimizer=False, trace_variants=False)
        rows = bench_suite.worker_train(args, sz, lambda res: None)["rows"]
        assert order == want and "cudnn" in rows[0]["attention_alone"]


def test_a_trace_names_the_hosts_work_per_call():
    """`device_profile` also sums the runtime's events on the dispatching thread per call: on a
    CPU, where the trace has no device kernels, PjRt's execute of the program is there, once a
    call, and the Python tracer's own function events are not; the note prints them."""
    import jax.numpy as jnp

    from experiments.bench_profile import device_profile, lines

    f = jax.jit(lambda x: (x @ x).sum())
    x = jnp.ones((64, 64))
    f(x).block_until_ready()
    got = device_profile(lambda: f(x), calls=3)
    assert "no device kernels" in got["error"]
    top = {t["event"]: t for t in got["host"]["top"]}
    execute = [t for name, t in top.items() if "Execute" in name]
    assert execute and all(t["count"] >= 1 and t["s"] > 0 for t in execute), top
    assert not any(name.startswith("$") for name in top)
    assert lines(got)[1].startswith("host events of the step per call (nested, so they overlap): ")


def test_a_failing_trace_is_a_note_not_a_lost_row():
    """A profiler that raises (no CUPTI on the machine, say) gives an error entry, so the train row
    timed before it is kept."""
    from experiments.bench_profile import device_profile

    def boom():
        raise RuntimeError("CUPTI_ERROR_NOT_INITIALIZED")

    assert "CUPTI_ERROR_NOT_INITIALIZED" in device_profile(boom)["error"]


def test_fused_scoring_gemms_merge_siblings_and_keep_the_work():
    """`step_gemms(fused=True)`: one q|k|v and one gate|up product a layer, hand-counted, doing the
    unfused products' work; in the last layer k|v over every row, q and gate|up on the final tokens."""
    import collections

    cfg = verifier_preset("tiny")
    model = build_verifier(cfg, 0)
    prefix, suffix = 20, 9
    plain = bench_train.step_gemms(cfg, model, 1, K, prefix, suffix, "grouped", train=False)
    fused = bench_train.step_gemms(cfg, model, 1, K, prefix, suffix, "grouped", train=False, fused=True)
    d, n, rows = cfg.decoder, cfg.decoder.num_layers, prefix + K * suffix
    w, q, kv = d.width, d.num_heads * d.hd, d.num_kv_heads * d.hd
    want = collections.Counter()
    for layer in range(n):
        m = K if layer == n - 1 else rows  # the last layer's q, o and MLP: the final tokens alone
        if layer == n - 1:
            want[(K, w, q)] += 1
            want[(rows, w, 2 * kv)] += 1
        else:
            want[(rows, w, q + 2 * kv)] += 1
        for shape in ((m, q, w), (m, w, 2 * d.mlp_dim), (m, d.mlp_dim, w)):  # o, gate|up, down
            want[shape] += 1
    assert {shape: c for shape, c in fused.items() if shape[0] in (rows, K)} == dict(want)
    flops = lambda shapes: sum(2 * m * kk * nn * c for (m, kk, nn), c in shapes.items())  # noqa: E731
    assert flops(fused) == flops(plain)
    with pytest.raises(ValueError, match="LoRA"):
        bench_train.step_gemms(verifier_preset("tiny", lora=LoRAConfig(rank=8, alpha=2.0)), model, 1, K, prefix,
                               suffix, "grouped", train=False, fused=True)
