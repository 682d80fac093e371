"""What the benchmarks that run services as OS processes share: a free loopback port, starting a
process with its output in a log file, and stopping them all at the end."""

from __future__ import annotations

import socket
import subprocess
from collections.abc import Iterable, Mapping
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(args: list[str], log: Path, env: Mapping[str, str] | None = None) -> subprocess.Popen:
    """Start `args` with stdout and stderr appended to `log`."""
    out = open(log, "ab")  # noqa: SIM115 - closed with the process
    return subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT)


def stop_all(procs: Iterable[subprocess.Popen], grace_s: float = 15.0) -> None:
    """SIGTERM every process still running (all at once, so their shutdowns overlap), wait `grace_s` for
    each, then SIGKILL the ones that did not stop."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
