"""How a report was produced: command line, resolved config, package versions, devices, code version.

Every report file ends with this block so that each number in it can be traced to a rerunnable
command (DESIGN.md §5):

    info = provenance(config=resolved, command=["rmjax", "report", "verifier", ...])
    atomic_write_json(out + "/report.json", {..., "provenance": info})
    markdown += provenance_markdown(info)
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
from importlib import metadata
from typing import Any, Sequence

# Distributions whose versions decide the numbers (the JAX stack, data readers, the math around them).
PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy", "scipy", "grain", "array-record",
            "mujoco", "mujoco-mjx", "tensorflow", "tensorflow-datasets", "matplotlib")


def package_versions(names: Sequence[str] = PACKAGES) -> dict[str, str | None]:
    """Installed version of each distribution; None for one that is not installed."""
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _git(*args: str) -> str | None:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        res = subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def code_version() -> dict[str, Any]:
    """The checkout's commit and whether it had uncommitted changes (None outside a git checkout)."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def device_info() -> dict[str, Any]:
    """What `jax.devices()` reports: backend, count and each device's kind."""
    import jax

    devices = jax.devices()
    return {"backend": jax.default_backend(), "count": len(devices),
            "devices": [f"{d.platform}:{d.id} {d.device_kind}" for d in devices],
            "process_count": jax.process_count()}


def provenance(config: Any = None, command: Sequence[str] | None = None) -> dict[str, Any]:
    """The provenance record of a report as a JSON-able dict.

    `command`: the command that reproduces the report (default: this process's `sys.argv`);
    `config`: the resolved configuration (any JSON-able value).
    """
    argv = list(sys.argv)
    return {
        "command": shlex.join(list(command) if command is not None else argv),
        "argv": shlex.join(argv),
        "config": json.loads(json.dumps(config, default=str)) if config is not None else None,
        "packages": package_versions(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "host": platform.node(),
        "device": device_info(),
        "code": code_version(),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def provenance_markdown(info: dict[str, Any], heading: str = "## How this report was produced") -> str:
    """`info` from `provenance` as a markdown section (command, devices, versions, config)."""
    dev = info["device"]
    code = info["code"]
    versions = ", ".join(f"{k} {v}" for k, v in info["packages"].items() if v is not None)
    commit = code["commit"] or "unknown"
    if code["dirty"]:
        commit += " (with uncommitted changes)"
    lines = [heading, "", "```", info["command"], "```", "",
             f"- created: {info['created_utc']} on `{info['host']}` ({info['platform']})",
             f"- devices: {dev['count']} x {dev['backend']}: {', '.join(dev['devices'][:8])}"
             + (" ..." if dev["count"] > 8 else "") + f"; {dev['process_count']} process(es)",
             f"- code: {commit}",
             f"- python {info['python']}; {versions}"]
    if info["argv"] != info["command"]:
        lines.append(f"- process argv: `{info['argv']}`")
    if info.get("config") is not None:
        lines += ["", "<details><summary>resolved config</summary>", "", "```json",
                  json.dumps(info["config"], indent=2, sort_keys=True), "```", "", "</details>"]
    return "\n".join(lines) + "\n"
