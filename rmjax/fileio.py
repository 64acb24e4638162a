"""Writing files so that a crash never leaves a half-written one: write a temporary name, rename.

Metrics logs (`metrics.jsonl`, one JSON object per line) are appended instead; their readers skip a
last line cut short by a crash, and a resumed run first trims them to its checkpoint's step.
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any

from rmjax.errors import ConfigError

# mkstemp makes files 0600; written files get what open() would give them (0666 less the umask),
# so others on a shared machine can read configs and reports as they can metrics and shards. The
# umask is read once, here, before any thread exists (reading it means setting it).
_UMASK = os.umask(0o022)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK


def set_file_mode(fd: int) -> None:
    """FILE_MODE on an open file; where the filesystem refuses modes (some FUSE and CIFS mounts) the
    file keeps mkstemp's, as before."""
    try:
        os.fchmod(fd, FILE_MODE)
    except OSError:
        pass


def require_folder(path: str, flag: str) -> None:
    """A ConfigError unless `path` (an output folder, given as `flag`) is a folder or can be made one:
    refused when it or the nearest existing folder above it is a file, or that folder is not writable,
    before the work whose results would go there rather than after."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{flag} {path!r} is a file, not a folder")
    above = os.path.abspath(path)
    while not os.path.exists(above):
        above = os.path.dirname(above)
    if not os.path.isdir(above):
        raise ConfigError(f"{flag} {path!r} cannot be made: {above!r} is a file, not a folder")
    if not os.access(above, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path!r}: {above!r} is not writable by this user")


def require_results_folder(path: str, flag: str, keys) -> None:
    """`require_folder`, and refuse a folder holding another command's outputs, whose config.json a
    report would replace: a training run (checkpoints/) or a config.json with keys that are not among
    `keys` (this command's config fields; an older version's file may lack some). A rerun of the same
    command replaces its own results, which are remade from their inputs."""
    require_folder(path, flag)
    if os.path.isdir(os.path.join(path, "checkpoints")):
        raise ConfigError(f"{flag} {path!r} holds a training run (it has checkpoints/), whose config.json this "
                          f"command would replace: use a new {flag}")
    config = os.path.join(path, "config.json")
    if os.path.exists(config):
        read_config(config, keys, f"{flag} {path!r} holds another command's output: use a new {flag}")


def read_config(path: str, keys, what: str) -> dict:
    """The config.json at `path`, which must be a JSON object of this command's config `keys` (an
    older version's may lack some). One that is not an object, or has keys of another command's
    config (a policy run's given for a verifier run's, a report's for a run's), is a ConfigError
    naming them, rather than a traceback or a page-long diff later; `what` says what to do."""
    recorded = read_json_object(path, what)
    foreign = sorted(set(recorded) - set(keys))
    if foreign or not recorded:
        listed = ", ".join(foreign[:4]) + (", ..." if len(foreign) > 4 else "")
        raise ConfigError(f"{path} is another command's config, not this one's (it has {listed or 'no keys'}); {what}")
    return recorded


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and an atomic rename."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.", suffix=".tmp")
    try:
        set_file_mode(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def read_json(path: str, what: str = "") -> Any:
    """The JSON document at `path`; a missing or unparsable file is a ConfigError naming it
    (`what` says what the file is, to tell the person what to fix)."""
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist{f' ({what})' if what else ''}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path} cannot be read as JSON ({e}){f'; {what}' if what else ''}") from None


def atomic_write_figure(fig, path: str, dpi: int | None = None) -> None:
    """A matplotlib figure as PNG at `path`, rendered in memory and written atomically."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())


def append_json_line(path: str, record: dict) -> None:
    """One JSON line appended to `path` in a single write (flushed: a crash cuts at most that line)."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()


def read_json_object(path: str, what: str = "") -> dict:
    """`read_json` of a file that must hold a JSON object (a config), else a ConfigError naming it."""
    data = read_json(path, what)
    if not isinstance(data, dict):
        raise ConfigError(f"{path} is not a JSON object but a {type(data).__name__}{f'; {what}' if what else ''}")
    return data


def read_json_lines(path: str) -> list[dict]:
    """The records of a JSON-lines file (none if it is missing). A last line without its newline that
    does not parse is the write a crash cut short and is skipped; any other bad line raises."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return _parse_json_lines(f.read())


def _parse_json_lines(text: str) -> list[dict]:
    lines = text.split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # no newline after it: a torn append
                break
            raise
    return rows


def truncate_json_lines(path: str, last_step: int) -> None:
    """Keep the records of `path` with `step <= last_step` (a resumed run logs the later ones again)."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        text = f.read()
    rows = [r for r in _parse_json_lines(text) if r["step"] <= last_step]
    kept = "".join(json.dumps(r) + "\n" for r in rows)
    if kept != text:  # left alone (not even touched) when there is nothing to drop
        atomic_write_text(path, kept)
