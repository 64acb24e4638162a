"""`experiments/bench_trace.py`: a traced step corrected by each kernel kind's measured excess (by
hand), and the chains it times, whose links cannot merge (counted in the compiled program)."""
import json

import jax
import pytest

from experiments import bench_trace


def test_a_traced_step_is_corrected_by_each_kinds_excess_times_its_kernel_count():
    """33.8 ms of 700 matmul kernels, each 1 us over its untraced time, are 33.1 ms untraced; the
    attention's 42 at 2 us, 10.6 -> 10.516 ms; the generated kernels and copies take the
    one-element update's 1.5 us (2,100 and 36 of them): 24.9 -> 21.75 ms, 0.7 -> 0.646 ms."""
    profile = {"by_category_s": {"matmul": 33.8e-3, "other": 24.9e-3, "attention": 10.6e-3, "copy": 0.7e-3},
               "kernels_by_category": {"matmul": 700, "other": 2100, "attention": 42, "copy": 36}}
    kernels = {"gemm": {"excess_s": 1e-6}, "attention": {"excess_s": 2e-6}, "update": {"excess_s": 1.5e-6}}
    out = bench_trace.corrected(profile, kernels)
    want = {"matmul": 33.1e-3, "other": 21.75e-3, "attention": 10.516e-3, "copy": 0.646e-3}
    assert out["by_category_s"] == pytest.approx(want, rel=1e-12)
    assert out["busy_s"] == pytest.approx(66.012e-3) and out["library_s"] == pytest.approx(43.616e-3)


def test_each_chain_runs_one_more_link_of_kernels_for_each_step(tmp_path):
    """Every link of a chain stays its own kernels (none merged or hoisted): the compiled program of
    15 links holds as many kernels more than that of 10 as 10 holds more than 5, and at least one a
    link. On a CPU the trace has no device
    kernels, which the result says, keeping the untraced figure."""
    for kind, (fn, x, _) in bench_trace.chains(quick=True).items():
        count = lambda n: jax.jit(lambda a: fn(a, n)).lower(x).compile().as_text().count("fusion(")  # noqa: E731
        assert count(15) - count(10) == count(10) - count(5) >= 5, kind
    out = tmp_path / "t.json"
    assert bench_trace.main(["--out", str(out), "--quick"]) == 0
    got = json.loads(out.read_text())
    assert set(got["kernels"]) == {"update", "gemm", "attention"} and got["chains"] == [40, 200]
    assert all(k["untraced_s"] > 0 and "no device kernels" in k["error"] for k in got["kernels"].values())


def test_the_step_is_timed_over_runs_of_3_6_and_24_steps_as_the_suite_times_it(tmp_path):
    """`--step` (tiny shapes on a CPU): the runs `bench_train.time_step` takes, 3 steps after a
    warm-up and then 6 and 24, and the slopes between them, by hand from those runs; no chains, so
    no correction."""
    out = tmp_path / "s.json"
    assert bench_trace.main(["--out", str(out), "--quick", "--step", "--no-chains"]) == 0
    st = json.loads(out.read_text())["step"]
    runs = st["runs_s"]
    assert st["preset"] == "1b" and sorted(runs, key=int) == ["3", "6", "24"] and "corrected" not in st
    assert st["slope_3_6_s"] == pytest.approx((runs["6"] - runs["3"]) / 3)
    assert st["slope_6_24_s"] == pytest.approx((runs["24"] - runs["6"]) / 18)
    assert "no device kernels" in st["profile"]["error"]
