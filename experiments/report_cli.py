"""`rmjax report verifier`: offline verifier accuracy report (issue 7). NOT BUILT YET: the command says so and exits 2."""

from __future__ import annotations

import argparse

from rmjax.errors import UserError


def _not_built(args: argparse.Namespace) -> int:
    raise UserError("`rmjax report verifier` is not built yet (offline verifier accuracy report (issue 7))")


def register(groups) -> None:
    g = groups.add_parser("report", help="offline verifier accuracy report (issue 7) [not built]")
    cmds = g.add_subparsers(dest="cmd", metavar="SUBCOMMAND", required=True)
    cmds.add_parser("verifier", help="not built yet").set_defaults(func=_not_built)
