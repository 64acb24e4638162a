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
