"""Every `rmjax` command's --help: no placeholder defaults, no doubled percent signs."""

import argparse

from experiments.cli import build_parser


def _parsers(parser, name="rmjax"):
    yield name, parser
    for action in parser._actions:  # argparse keeps its subcommands only here
        if isinstance(action, argparse._SubParsersAction):
            for sub, child in action.choices.items():
                yield from _parsers(child, f"{name} {sub}")


def test_every_help_shows_real_defaults_and_plain_text():
    seen = dict(_parsers(build_parser()))
    assert {"rmjax eval sim", "rmjax sweep scaling", "rmjax sweep sim", "rmjax convert llava"} <= set(seen)
    for name, parser in seen.items():
        text = parser.format_help()
        assert "(default: None)" not in text and "%%" not in text, name
    # A flag whose help states its fallback shows it once, not also as "(default: None)".
    assert "(default: the task's)" in seen["rmjax eval sim"].format_help()
    # A flag with a real default still shows it.
    assert "(default: 16)" in seen["rmjax eval sim"].format_help()


def test_every_seed_flag_refuses_what_jax_would_fold_onto_another_seed():
    """jax.random.key keeps a seed's low 32 bits (x64 off): `--seed 4294967301` would silently rerun
    seed 5. Every command's --seed (and train.seed) takes [0, 2**32) only, and argparse exits 2."""
    import jax
    import numpy as np
    import pytest

    from rmjax.errors import ConfigError
    from rmjax.train import TrainConfig

    np.testing.assert_array_equal(jax.random.key_data(jax.random.key(2 ** 32 + 5)),
                                  jax.random.key_data(jax.random.key(5)))  # the reason
    flags = {name: next(a for a in parser._actions if "--seed" in a.option_strings)
             for name, parser in _parsers(build_parser())
             if any("--seed" in a.option_strings for a in parser._actions)}
    assert {"rmjax sim demos", "rmjax prefs generate", "rmjax eval sim", "rmjax sweep scaling"} <= set(flags)
    for name, action in flags.items():
        assert action.type(str(2 ** 32 - 1)) == 2 ** 32 - 1, name
        for bad in (str(2 ** 32 + 5), "-1"):
            with pytest.raises(argparse.ArgumentTypeError, match="would repeat seed"):
                action.type(bad)
    with pytest.raises(ConfigError, match=r"train.seed must be in \[0, 2\*\*32\)"):
        TrainConfig(seed=2 ** 32)
