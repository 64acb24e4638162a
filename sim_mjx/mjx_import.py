"""`mujoco.mjx`, imported with its stdout chatter dropped.

MJX prints "Failed to import warp: ..." on stdout when its optional warp backend is absent (we do
not use it); stdout carries the commands' JSON results and stderr their one-line errors, so every
module here imports mjx from this one. An import that fails still raises.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
