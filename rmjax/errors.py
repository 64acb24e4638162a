"""Errors that mean "the user's input is wrong", as opposed to bugs.

Every command line catches `UserError`, prints its one-line message on stderr and exits with
code 2 (`EXIT_USER_ERROR`); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

EXIT_USER_ERROR = 2


def brief(error: BaseException) -> str:
    """`Type: first line of the message` (at most 200 characters of it), for a one-line report of a
    library's exception; an empty message gives just the type's name and the colon."""
    lines = str(error).splitlines()
    # orbax's read errors end in a pointer to TensorStore's own report, which prints as a bound method.
    first = lines[0].split(" See full TensorStore details")[0] if lines else ""
    return f"{type(error).__name__}: {first[:200]}"


class UserError(Exception):
    """Bad input that the user can fix: a wrong flag, a malformed file, a mismatched checkpoint."""


class ConfigError(UserError):
    """A configuration value is invalid; the message names the field and what is allowed."""


class NonFiniteLoss(UserError):
    """Training produced a non-finite loss or gradient; the run stopped before saving it."""


class DataError(UserError):
    """A record of a dataset is malformed.

    The message is one line that names where (split, episode index, step, feature) and what is
    wrong, so a person can find the record without a debugger.
    """

    def __init__(self, problem: str, *, split: str | None = None, episode: int | None = None,
                 step: int | None = None, feature: str | None = None, source: str | None = None):
        self.problem = problem
        self.split = split
        self.episode = episode
        self.step = step
        self.feature = feature
        self.source = source
        where = [f"{k}={v}" for k, v in (("source", source), ("split", split), ("episode", episode),
                                          ("step", step), ("feature", feature)) if v is not None]
        super().__init__(f"{' '.join(where)}: {problem}" if where else problem)

    @property
    def reason(self) -> str:
        """A short key for counting skips by cause, e.g. `action: non-finite value`."""
        head = self.problem.split(" (")[0].split(":")[0]
        return f"{self.feature}: {head}" if self.feature else head
