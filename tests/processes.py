"""Running a test script as several cooperating local processes (jax.distributed over loopback)."""

import os
import socket
import subprocess
import sys
import time


def run_distributed(script: str, args_for: list[list[str]], timeout: float = 300) -> None:
    """Start `script` once per argument list, with `{port}` in the arguments replaced by a free
    loopback port for the coordinator; assert every process exits 0. XLA_FLAGS pass on without
    the simulated device count, which each script appends for itself."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    procs = [subprocess.Popen([sys.executable, script] + [a.replace("{port}", port) for a in args], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for args in args_for]
    deadline = time.monotonic() + timeout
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
    finally:  # one that failed leaves its peers waiting on it forever
        for p in procs:
            p.kill()
            p.wait()
