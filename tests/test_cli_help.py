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
        assert "(default: False)" not in text and "(default: [])" not in text, name  # a switch, an empty list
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


def test_out_of_memory_is_one_line_and_exit_2_other_crashes_are_not_hidden(monkeypatch, capsys):
    """A batch or model too big for the machine (XLA's RESOURCE_EXHAUSTED, numpy's MemoryError) is
    the settings' fault: one line saying what to lower, exit 2. Any other exception is a bug and
    keeps its traceback."""
    import pytest

    from experiments import cli, verifier_cli

    for error in (RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 2.2T bytes.\nmore"),
                  MemoryError()):
        def fail(args, error=error):
            raise error

        monkeypatch.setattr(verifier_cli, "_cmd_train", fail)
        assert cli.main(["verifier", "train", "--prefs", "P", "--run", "R"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("rmjax: error: out of memory (") and "groups_per_batch" in err
        assert len(err.strip().splitlines()) == 1
    monkeypatch.setattr(verifier_cli, "_cmd_train", lambda args: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        cli.main(["verifier", "train", "--prefs", "P", "--run", "R"])
    # TensorStore's RESOURCE_EXHAUSTED for a file limit (or a full disk) is not memory: not relabelled.
    def files(args):
        raise ValueError("RESOURCE_EXHAUSTED: Failed to open directory: Too many open files [os_error_code='24']")

    monkeypatch.setattr(verifier_cli, "_cmd_train", files)
    with pytest.raises(ValueError, match="Too many open files"):
        cli.main(["verifier", "train", "--prefs", "P", "--run", "R"])
