"""`mujoco.mjx`, imported with its stdout chatter sent to stderr.

MJX prints "Failed to import warp: ..." on stdout when its optional warp backend is absent (we do
not use it); stdout carries the commands' JSON results, so every module here imports mjx from this one.
"""

import contextlib
import sys

with contextlib.redirect_stdout(sys.stderr):
    from mujoco import mjx  # noqa: F401
