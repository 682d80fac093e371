"""Operator commands, one module each: `weaksight router`, `up`, `status`, `tap` (weaksight/ops/<command>.py).

Each takes the common bus flags (``--connect``, ``--listen``, ``--mode``, ``--no-multicast``) plus
``--zenoh-config`` (a Zenoh JSON5 file applied first: TLS, user/password) and ``--prefix`` (common/cli.py, re-exported by ops/common.py).
`python -m weaksight.ops ...` runs them without importing every service (fast start).
"""

from __future__ import annotations

import typer

from weaksight.ops import router, status, tap, up
from weaksight.ops.common import LOCAL_ROUTER, bus_config, open_bus, tool_connect
from weaksight.ops.router import DEFAULT_ROUTER_LISTEN, RouterService, run_router
from weaksight.ops.status import collect_status, status_table
from weaksight.ops.tap import KeyRate, describe_sample, hz_table, parse_encoding, summarise, tap_stream

__all__ = [
    "DEFAULT_ROUTER_LISTEN",
    "LOCAL_ROUTER",
    "KeyRate",
    "RouterService",
    "bus_config",
    "collect_status",
    "describe_sample",
    "hz_table",
    "main",
    "open_bus",
    "parse_encoding",
    "register",
    "run_router",
    "status_table",
    "summarise",
    "tap_stream",
    "tool_connect",
]

COMMANDS = (router, up, status, tap)  # registered in this order (the order of `weaksight --help`)


def register(app: typer.Typer) -> None:
    for command in COMMANDS:
        command.register(app)


def main() -> None:
    """`python -m weaksight.ops ...`: the operator commands without importing every service (fast start)."""
    app = typer.Typer(add_completion=False, no_args_is_help=True)
    register(app)
    app()
