"""Running a test script as several cooperating local processes (jax.distributed over loopback)."""

import os
import socket
import subprocess
import sys
import time


def start_distributed(script: str, args_for: list[list[str]]) -> list[subprocess.Popen]:
    """Start `script` once per argument list, with `{port}` in the arguments replaced by a free
    loopback port for the coordinator. XLA_FLAGS pass on without the simulated device count, which
    each script appends for itself."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    return [subprocess.Popen([sys.executable, script] + [a.replace("{port}", port) for a in args], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for args in args_for]


def wait_all(procs: list[subprocess.Popen], timeout: float = 300) -> list[str]:
    """Wait for every process; assert each exits 0; their stderr."""
    deadline = time.monotonic() + timeout
    errs = []
    try:
        for i, p in enumerate(procs):
            try:
                _, err = p.communicate(timeout=max(deadline - time.monotonic(), 1))
            except subprocess.TimeoutExpired:
                for q in procs:  # one stuck process usually waits on a peer that failed: show them all
                    q.kill()
                tails = [f"process {j}: {q.communicate()[1][-1500:]}" for j, q in enumerate(procs)]
                raise AssertionError(f"still running after {timeout} s\n" + "\n".join(tails)) from None
            assert p.returncode == 0, f"process {i}: {err[-2000:]}"
            errs.append(err)
    finally:  # one that failed leaves its peers waiting on it forever
        for p in procs:
            p.kill()
            p.wait()
    return errs


def run_distributed(script: str, args_for: list[list[str]], timeout: float = 300) -> list[str]:
    """`start_distributed`, then `wait_all`."""
    return wait_all(start_distributed(script, args_for), timeout)
