"""What orbax prints that says nothing wrong, kept off stderr, so rmjax's own one-line messages show.

A failed orbax restore abandons its other reads of that checkpoint in flight: their TensorStore
callbacks find the event loop closed, their coroutines and futures are collected holding the error,
and Python prints each one (7,600 lines for the tiny verifier, burying the one-line warning that a
run falls back to an older checkpoint). `quiet_abandoned_reads` drops exactly those, by their
orbax or TensorStore signature; the same kinds of report from any other code still print.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import logging
import os
import re
import sys
import warnings

_ORBAX_DIR = f"{os.sep}orbax{os.sep}"
# The text of a TensorStore read error, which reaches asyncio with no Python frame to tell it by.
_TENSORSTORE_TEXT = ("TensorStore", "tensorstore", "OCDBT")


@contextlib.contextmanager
def orbax_warnings_off():
    """orbax's warnings (absl's Python logger) off for one call whose warning says nothing wrong."""
    absl_log = logging.getLogger("absl")
    level = absl_log.level
    absl_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        absl_log.setLevel(level)


def _codes(exc: BaseException | None):
    """The code objects of `exc`'s traceback, outermost first."""
    tb = exc.__traceback__ if exc is not None else None
    while tb is not None:
        yield tb.tb_frame.f_code
        tb = tb.tb_next


def _on_closed_event_loop(exc: BaseException) -> bool:
    """A TensorStore callback's `loop.call_soon_threadsafe` on the event loop orbax already closed."""
    return (isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"
            and any(code.co_name == "call_soon_threadsafe" for code in _codes(exc)))


class _AbandonedReadFilter(logging.Filter):
    """asyncio's "Task/Future exception was never retrieved" for an orbax or TensorStore read."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        if "exception was never retrieved" not in text:
            return True
        exc = record.exc_info[1] if record.exc_info else None
        ours = any(s in text for s in _TENSORSTORE_TEXT) or any(_ORBAX_DIR in c.co_filename for c in _codes(exc))
        return not ours


def _orbax_coroutine_names() -> list[str]:
    """Qualified names of the coroutine functions in orbax's loaded modules."""
    names = set()
    for name, module in list(sys.modules.items()):
        if not name.startswith("orbax"):
            continue
        for obj in list(vars(module).values()):
            members = vars(obj).values() if inspect.isclass(obj) and obj.__module__.startswith("orbax") else [obj]
            names.update(m.__qualname__ for m in members if inspect.iscoroutinefunction(m))
    return sorted(names)


@functools.cache
def quiet_abandoned_reads() -> None:
    """Drop, from now on in this process, the reports an abandoned orbax read leaves: some print
    before the failed restore has even raised, so this is set up before any restore, not after a
    failure (a restore that succeeds leaves none of them). Call after orbax is imported."""
    previous = sys.unraisablehook

    def hook(unraisable) -> None:
        coroutine = getattr(unraisable.object, "cr_code", None)
        if not (_on_closed_event_loop(unraisable.exc_value) or
                (coroutine is not None and _ORBAX_DIR in coroutine.co_filename)):
            previous(unraisable)

    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_AbandonedReadFilter())
    # Issued where the collector happens to run, so only orbax's coroutine names tell them apart.
    names = "|".join(re.escape(n) for n in _orbax_coroutine_names())
    if names:
        warnings.filterwarnings("ignore", message=f"coroutine '({names})' was never awaited", category=RuntimeWarning)
