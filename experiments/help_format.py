"""The `--help` layout and the flag types every `rmjax` command shares."""

from __future__ import annotations

import argparse

from rmjax.config import check_seed
from rmjax.errors import ConfigError


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each flag's default after its help, except where there is nothing to show: no default (None,
    as for required flags and ones whose help says what they fall back to), or a help text that
    already states its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        # A switch's default (False) and an empty list say nothing a reader needs.
        if action.default is None or action.nargs == 0 or action.default == [] or "default" in text:
            return text
        return super()._get_help_string(action)


def seed(text: str) -> int:
    """argparse type of `--seed`: an int in [0, 2**32) (argparse then exits 2 naming the flag)."""
    try:
        return check_seed(int(text))
    except (ValueError, ConfigError) as e:
        raise argparse.ArgumentTypeError(str(e) if isinstance(e, ConfigError) else f"not an integer: {text!r}")


def positive_int(text: str) -> int:
    """argparse type of a count that must be at least 1 (argparse then exits 2 naming the flag)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def int_list(text: str) -> list[int]:
    """argparse type of a comma-separated list of positive ints ("1,16,256")."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values
