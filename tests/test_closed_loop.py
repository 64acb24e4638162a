"""Closed-loop evaluation pieces that need no simulation: intervals and up-front config checks."""

import pytest

from experiments.closed_loop import EvalConfig, wilson
from rmjax.errors import ConfigError


def test_wilson_interval_by_hand():
    lo, hi = wilson(8, 10)  # p = 0.8, n = 10: the textbook Wilson interval (0.490, 0.943)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == 1.0


@pytest.mark.parametrize("kw, message", [({"tasks": ("fly_to_moon",)}, "unknown tasks"),
                                         ({"selectors": ("sim-oracle",)}, "not built yet"),
                                         ({"selectors": ("robomonkey",)}, "need --verifier"),
                                         ({"num_candidates": 0}, "k-candidates")])
def test_bad_eval_config_fails_before_any_compile(kw, message):
    base = dict(tasks=("put_carrot_on_plate",), policy="P", selectors=("greedy",))
    base.update(kw)
    with pytest.raises(ConfigError, match=message):
        EvalConfig(**base)
