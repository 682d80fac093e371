"""What every operator command shares: the consoles, and (from common/cli.py, where the services' CLIs
take them too) the common bus flags and how they become a BusConfig.

`with_bus_flags` gives a command (`status`, `tap`, `record`, `replay`, `view`) the six bus flags at once and
hands them to it as one `BusFlags`; `BusFlags.open()` is the tool's way from flags to an open bus.
"""

from __future__ import annotations

from rich.console import Console

from common.cli import (
    LOCAL_ROUTER,
    BusFlags,
    PrefixOpt,
    ZenohCfgOpt,
    bus_config,
    tool_connect,
    with_bus_flags,
)
from common.cli import open_bus_or_exit as open_bus

__all__ = [
    "LOCAL_ROUTER",
    "BusFlags",
    "PrefixOpt",
    "ZenohCfgOpt",
    "bus_config",
    "console",
    "err_console",
    "open_bus",
    "tool_connect",
    "with_bus_flags",
]

console = Console()
err_console = Console(stderr=True)
