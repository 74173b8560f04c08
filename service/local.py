"""Run the service locally on loopback: free ports, a service subprocess, readiness.

Used by the demo, the benchmarks and the tests (always 127.0.0.1, never another address).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from service import wire
from service.zconf import client_config


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    """The loopback Zenoh endpoint of ``port``."""
    return f"tcp/127.0.0.1:{port}"


def spawn_service(
    state_dir: Path,
    port: int,
    *,
    model: str = "untrained",
    extra: Sequence[str] = (),
    log_path: Path | None = None,
) -> subprocess.Popen:
    """Start ``brdpn-service`` as a subprocess listening on loopback ``port``.

    ``-P`` (Python 3.11+) keeps the working directory off the child's ``sys.path``: a
    folder there named like one of this project's packages (``service``, ``sim``, ...)
    would be imported instead of ours. The tree this module is in goes first on the
    child's ``PYTHONPATH``, so the child runs the parent's code."""
    cmd = [
        sys.executable,
        *(["-P"] if sys.version_info >= (3, 11) else []),
        "-m",
        "service.server",
        "--state-dir",
        str(state_dir),
        "--listen",
        endpoint(port),
        "--model",
        model,
        *extra,
    ]
    out = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
    # the child runs this very tree's code (a second checkout or worktree too, where -P
    # alone would fall back on the installed one)
    root = str(Path(__file__).resolve().parents[1])
    path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path}
    return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)


def wait_health(
    port: int,
    timeout: float = 60.0,
    prefix: str = wire.PROTOCOL,
    proc: subprocess.Popen | None = None,
) -> dict:
    """Poll ``<prefix>/health`` on ``port`` until it answers with a status other than
    ``recovering`` (its stored sessions replayed); returns the reply body.

    Raises:
        TimeoutError: if nothing answered within ``timeout`` (or ``proc`` exited).
    """
    deadline = time.monotonic() + timeout
    with zenoh.open(client_config(connect=[endpoint(port)])) as z:
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise TimeoutError(f"service exited with {proc.returncode} before it was ready")
            for r in z.get(f"{prefix}/health", timeout=2.0):
                if r.ok is not None:
                    body = wire.unpackb(r.ok.payload.to_bytes())
                    if body.get("status") != "recovering":  # its sessions all replayed
                        return body
            time.sleep(0.1)
    raise TimeoutError(f"no health reply on port {port} within {timeout} s")


def kill9(proc: subprocess.Popen) -> None:
    """SIGKILL a subprocess started here and reap it."""
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


def stop(proc: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGTERM a subprocess started here; SIGKILL it if it does not exit in time."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill9(proc)
