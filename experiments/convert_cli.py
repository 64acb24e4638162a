"""`rmjax convert llava`: LLaVA checkpoint import (issue 8). NOT BUILT YET: the command says so and exits 2."""

from __future__ import annotations

import argparse

from rmjax.errors import UserError


def _not_built(args: argparse.Namespace) -> int:
    raise UserError("`rmjax convert llava` is not built yet (LLaVA checkpoint import (issue 8))")


def register(groups) -> None:
    g = groups.add_parser("convert", help="LLaVA checkpoint import (issue 8) [not built]")
    cmds = g.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    cmds.add_parser("llava", help="not built yet").set_defaults(func=_not_built)
