"""Damaging checkpoints the way a crash or a full disk does, for the tests of what resumes past them."""

import os


def truncate_files(folder: str, size: int = 7) -> None:
    """Cut every file under `folder` to `size` bytes (headers left, contents gone)."""
    for root, _, files in os.walk(folder):
        for name in files:
            os.truncate(os.path.join(root, name), size)
