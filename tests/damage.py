"""Damaging checkpoints the way a crash or a full disk does, for the tests of what resumes past them."""

import os


def truncate_files(folder: str, size: int = 7) -> None:
    """Cut every file under `folder` to `size` bytes (headers left, contents gone)."""
    for root, _, files in os.walk(folder):
        for name in files:
            os.truncate(os.path.join(root, name), size)


def flip_middle_bytes(path: str, count: int = 64) -> None:
    """Invert `count` bytes in the middle of `path`, its size unchanged (bit rot, a bad copy)."""
    with open(path, "r+b") as f:
        size = f.seek(0, os.SEEK_END)
        f.seek(size // 2)
        data = f.read(count)
        f.seek(size // 2)
        f.write(bytes(b ^ 0xFF for b in data))
