"""Shared by the bus/bridge/transport tests: loopback endpoints and a `weaksight bridge run` subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from common.bus import BusConfig

ROOT = Path(__file__).resolve().parents[1]
# the same typer app as `weaksight bridge` (the weaksight-bridge console script), without importing every
# other service's CLI in the child; tests/services/bridge/test_bridge.py checks the umbrella mounts it
BRIDGE_MODULE = "services.bridge.cli"


def listen_config(port: int, prefix: str, host: str = "127.0.0.1", **kw) -> BusConfig:
    return BusConfig(listen=[f"tcp/{host}:{port}"], multicast_scouting=False, prefix=prefix, **kw)


def bridge_args(port: int, prefix: str, *args: str, host: str = "127.0.0.1") -> list[str]:
    """`weaksight bridge run` connecting to tcp/host:port only, multicast scouting off."""
    return [
        sys.executable,
        "-m",
        BRIDGE_MODULE,
        "run",
        "--connect",
        f"tcp/{host}:{port}",
        "--no-multicast",
        "--set",
        f"bus.prefix={prefix}",
        "--set",
        "log_level=WARNING",
        *args,
    ]


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def spawn(args: list[str], prefix_cmd: list[str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [*(prefix_cmd or []), *args],
        cwd=ROOT,
        env=child_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
