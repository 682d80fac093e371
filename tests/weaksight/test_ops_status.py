"""`weaksight up` + `weaksight status` end to end: a router and a dummy service as OS processes started by the
launcher, counters read back through the status queryable, and a kill -9 survived."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest
import typer
from fixtures.net import free_port, wait_until
from ops_helpers import CHILD_ENV, DUMMY, PY, ROOT
from typer.testing import CliRunner

from common.bus import BusConfig, ZenohBus
from common.messages import Ack
from weaksight import ops
from weaksight.launcher import Launcher


def _app() -> typer.Typer:
    app = typer.Typer()
    ops.register(app)
    return app


def _status(endpoint: str) -> list[dict]:
    res = CliRunner().invoke(
        _app(),
        ["status", "--connect", endpoint, "--mode", "client", "--no-multicast", "--json", "--timeout", "3"],
    )
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_up_status_and_restart(tmp_path: Path) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = "{ " + ", ".join(f'{k} = "{v}"' for k, v in CHILD_ENV.items()) + " }"
    lf = tmp_path / "launch.toml"
    lf.write_text(
        f"""
[launch]
env = {env}
backoff = {{ initial_s = 0.2, factor = 2.0 }}
stop_timeout_s = 5
[bus]
connect = ["{ep}"]
multicast = false
[router]
listen = ["{ep}"]
config = "{ROOT / "deploy" / "router.json5"}"
[[service]]
name = "echo"
command = ["{PY}", "{DUMMY}", "--connect", "{ep}", "--instance", "echo-1"]
"""
    )
    launcher = Launcher.from_file(lf, run_dir=tmp_path / "run")
    launcher.start()
    bus = None
    try:
        # the router itself is a service in status; wait for the echo service too
        rows = wait_until(
            lambda: (
                (r := _status(ep)) and {x["service"] for x in r if x.get("pid")} >= {"router", "dummy"} and r
            ),
            timeout=60,
            what="router and dummy in status",
        )
        echo = next(r for r in rows if r["service"] == "dummy")
        assert echo["instance"] == "echo-1" and echo["state"] == "running"
        assert echo["pid"] == launcher.child("echo").pid
        assert (echo["messages_in"], echo["messages_out"], echo["errors"]) == (0, 0, 0)

        bus = ZenohBus(BusConfig(mode="client", connect=[ep], multicast_scouting=False))
        pub = bus.publisher("weaksight/test/in", Ack)
        replies = bus.subscribe("weaksight/test/out", Ack)
        wait_until(lambda: pub.matching(), what="echo subscriber matched")
        for i in range(5):
            pub.put(Ack(ok=True, detail=str(i)))
        pub.put(Ack(ok=False, detail="bad one"))
        got = [replies.recv(10) for _ in range(5)]
        assert [g.detail for g in got] == [f"echo {i}" for i in range(5)]

        def counted():
            e = next((r for r in _status(ep) if r["service"] == "dummy"), None)
            return e if e and e.get("errors") == 1 else None

        echo = wait_until(counted, timeout=20, what="the bad message counted")
        assert (echo["messages_in"], echo["messages_out"]) == (6, 5)
        assert "refusing a not-ok message: bad one" in echo["last_error"]

        # kill -9 the service: the launcher brings it back and status sees the new process
        old = launcher.child("echo").pid
        os.kill(old, signal.SIGKILL)
        t0 = time.monotonic()

        def back():
            e = next((r for r in _status(ep) if r["service"] == "dummy"), None)
            return e if e and e.get("pid") not in (old, None) else None

        echo = wait_until(back, timeout=60, what="echo back after kill -9")
        assert echo["pid"] == launcher.child("echo").pid and launcher.child("echo").restarts == 1
        assert echo["messages_in"] == 0  # a fresh process
        assert time.monotonic() - t0 >= 0.2
    finally:
        if bus is not None:
            bus.close()
        launcher.stop()
    assert {r["state"] for r in launcher.state()} == {"stopped"}
    assert launcher.child("echo").exit_code == -signal.SIGTERM or launcher.child("echo").exit_code == 0


@pytest.mark.slow
def test_local_launch_file_with_real_services(tmp_path: Path) -> None:
    """deploy/local.toml's router + bridge (synthetic) + segmenter: frames flow, counters show it, a killed
    segmenter comes back. Slow: each service process imports the whole stack."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    flags = {"connect": [ep], "listen": [ep]}
    launcher = Launcher.from_file(
        ROOT / "deploy" / "local.toml",
        run_dir=tmp_path / "run",
        only=["bridge", "segmenter"],
        bus_flags=flags,
    )
    for c in launcher.children:
        c.spec.env.update(CHILD_ENV)
    launcher.backoff = launcher.backoff.model_copy(update={"initial_s": 0.2})
    launcher.start()
    try:

        def flowing():
            rows = {r["service"]: r for r in _status(ep)}
            seg = rows.get("segmenter")
            return rows if seg and seg.get("messages_out", 0) >= 2 and "bridge" in rows else None

        rows = wait_until(flowing, timeout=240, every=1.0, what="proposals from the segmenter")
        assert rows["bridge"]["messages_out"] >= rows["segmenter"]["messages_in"] >= 2
        assert rows["segmenter"]["errors"] == 0
        old = launcher.child("segmenter").pid
        os.kill(old, signal.SIGKILL)
        wait_until(
            lambda: any(r["service"] == "segmenter" and r.get("pid") not in (old, None) for r in _status(ep)),
            timeout=240,
            every=1.0,
            what="segmenter back after kill -9",
        )
        assert launcher.child("segmenter").restarts == 1
    finally:
        launcher.stop()
    assert {r["state"] for r in launcher.state()} == {"stopped"}


def test_collect_status_marks_a_silent_service(tmp_path: Path) -> None:
    """A liveliness token without a status queryable is listed as 'no status', not dropped or fatal."""
    from rich.console import Console

    from common.config import ServiceConfig
    from common.service import Service

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = ZenohBus(BusConfig(listen=[ep], multicast_scouting=False))
    b = ZenohBus(BusConfig(mode="client", connect=[ep], multicast_scouting=False))
    try:
        svc = Service(a, ServiceConfig(instance="real"))
        svc.run_in_thread()
        withdraw = a.token(a.keys.alive("ghost", "g1"))
        rows = wait_until(lambda: (r := ops.collect_status(b, 1.0)) and len(r) == 2 and r, what="two rows")
        by = {r["service"]: r for r in rows}
        assert by["service"]["state"] == "running" and by["service"]["instance"] == "real"
        assert by["ghost"]["state"] == "no status" and "no reply" in by["ghost"]["last_error"]
        console = Console(width=200, record=True)
        console.print(ops.status_table(rows))
        text = console.export_text()
        assert "ghost" in text and "no status" in text and "real" in text
        withdraw()
        wait_until(
            lambda: [r["service"] for r in ops.collect_status(b, 1.0)] == ["service"], what="ghost gone"
        )
        svc.stop()
    finally:
        b.close()
        a.close()


def test_tools_dial_the_local_router_by_default() -> None:
    assert ops.tool_connect(None, None, None) == [ops.LOCAL_ROUTER] == ["tcp/127.0.0.1:7447"]
    assert ops.tool_connect(["tcp/10.0.0.20:7447"], None, None) == ["tcp/10.0.0.20:7447"]
    assert ops.tool_connect(None, "client", None) is None  # a client scouts for a router instead
    assert ops.tool_connect(None, None, Path("client.json5")) is None  # the file says where to go
