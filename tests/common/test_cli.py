"""common/cli.py: the one declaration of the bus flags that the service CLIs and the operator tools share."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from common.cli import BusFlags, with_bus_flags


def _app(only: tuple[str, ...] | None) -> tuple[typer.Typer, list[BusFlags]]:
    seen: list[BusFlags] = []
    app = typer.Typer()

    @app.command()
    @with_bus_flags(only=only)
    def cmd(n: int = 1, *, bus_flags: BusFlags) -> None:
        seen.append(bus_flags)

    return app, seen


def test_only_declares_the_named_flags_and_leaves_the_rest_at_their_defaults() -> None:
    app, seen = _app(("connect", "no_multicast"))
    runner = CliRunner()
    res = runner.invoke(app, ["--n", "2", "-e", "tcp/127.0.0.1:1", "--no-multicast"])
    assert res.exit_code == 0, res.output
    assert seen == [BusFlags(connect=["tcp/127.0.0.1:1"], no_multicast=True)]
    assert runner.invoke(app, ["--prefix", "x"]).exit_code == 2  # not declared: typer refuses it


def test_plain_config_is_the_flags_without_the_tools_local_router() -> None:
    cfg = BusFlags(listen=["tcp/127.0.0.1:2"], mode="client", no_multicast=True, prefix="p").plain_config()
    assert (cfg.connect, cfg.listen, cfg.mode, cfg.multicast_scouting, cfg.prefix) == (
        [],
        ["tcp/127.0.0.1:2"],
        "client",
        False,
        "p",
    )
    assert BusFlags().config().connect == ["tcp/127.0.0.1:7447"]  # the tools' default, for contrast


def test_only_refuses_a_name_that_is_no_bus_flag() -> None:
    with pytest.raises(ValueError, match="zenoh_cfg"):
        with_bus_flags(only=("zenoh_cfg",))(lambda *, bus_flags: None)
