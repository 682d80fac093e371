"""deploy/: every example config, launch file, Zenoh JSON5 file and unit file is valid, and the three-host
topology of deploy/multi-host (spoke routers dialling a hub router, services as clients of their local router)
carries data and liveliness end to end (three routers on loopback in one process)."""

from __future__ import annotations

import importlib
import importlib.util
import json
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import zenoh
from fixtures.net import free_port, wait_until
from ops_helpers import ROOT

from common.bus import BusConfig, ZenohBus
from common.config import ServiceConfig, load_config
from common.messages import Ack
from common.service import Service
from weaksight.launcher import Launcher
from weaksight.ops import collect_status

DEPLOY = ROOT / "deploy"


def _generator():
    spec = importlib.util.spec_from_file_location("deploy_generate", DEPLOY / "config" / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("service", ["bridge", "segmenter", "recognizer", "labeler", "trainer"])
def test_example_config_loads(service: str) -> None:
    path = DEPLOY / "config" / f"{service}.toml"
    assert path.is_file(), f"{path} is missing (python deploy/config/generate.py {service})"
    module, attr = _generator().CLASSES[service]
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        pytest.skip(f"{module}.{attr} is not importable yet: {e}")
    cfg = load_config(cls, service, path, environ={})  # extra=forbid: a renamed/removed field fails here
    assert cfg.bus.prefix == "weaksight"


def test_nested_settings_and_older_flat_files_load_with_the_same_precedence(tmp_path: Path) -> None:
    """labeler.settings / trainer.settings are nested; a file, variable or flag of the older flat spelling
    still means the nested field, and a later source wins whichever spelling each uses."""
    from services.labeler.node import LabelerConfig, settings_from
    from services.trainer.node import TrainerConfig

    flat = tmp_path / "old.toml"
    flat.write_text('[labeler]\ntau = 0.6\ndurability = "normal"\nweb = false\n')
    cfg = load_config(LabelerConfig, "labeler", flat, environ={})
    assert (cfg.settings.tau, cfg.settings.durability, cfg.web) == (0.6, "normal", False)
    cfg = load_config(
        LabelerConfig, "labeler", flat, {"settings": {"tau": 0.5}}, {"WEAKSIGHT_LABELER__TAU": "0.4"}
    )
    assert cfg.settings.tau == 0.5  # the flag (nested) beats the variable (flat) beats the file (flat)
    cfg = load_config(LabelerConfig, "labeler", DEPLOY / "config" / "labeler.toml", {"tau": 0.3}, {})
    assert cfg.settings.tau == 0.3 and settings_from(cfg).tau == 0.3  # a flat flag beats the nested file
    assert not settings_from(cfg).features_on_ingest  # the node's feature thread computes them
    assert LabelerConfig(gpc_max_iter=5).settings.gpc_max_iter == 5
    with pytest.raises(Exception, match="settings.tau"):
        load_config(LabelerConfig, "labeler", None, {"tau": 3}, {})
    t = load_config(TrainerConfig, "trainer", DEPLOY / "config" / "trainer.toml", {"work_dir": "/w"}, {})
    assert t.settings.work_dir == Path("/w") and t.settings.to_core().work_dir == Path("/w")
    assert "work_dir" not in TrainerConfig.model_fields and "tau" not in LabelerConfig.model_fields


def test_launch_files_build() -> None:
    local = Launcher.from_file(DEPLOY / "local.toml", python="PY")
    names = [c.spec.name for c in local.children]
    assert names == ["router", "bridge", "segmenter", "recognizer", "labeler", "trainer"]
    assert local.child("router").spec.ready == "tcp/127.0.0.1:7447"
    hosts = {
        "camera-pc": ["router", "bridge", "segmenter"],
        "gpu-box": ["router", "recognizer", "trainer"],
        "workstation": ["router", "labeler"],
    }
    for host, expected in hosts.items():
        la = Launcher.from_file(DEPLOY / "multi-host" / f"{host}.toml", python="PY")
        assert [c.spec.name for c in la.children] == expected
        for c in la.children[1:]:
            cmd = c.spec.command
            assert cmd[cmd.index("--connect") + 1] == "tls/localhost:7447" and "--no-multicast" in cmd
            # each service joins with its own certificate: the identity the routers' access control knows
            assert f"bus.zenoh_config=/etc/weaksight/client-{c.spec.name}.json5" in cmd
        router_cmd = la.child("router").spec.command
        if host != "gpu-box":
            assert router_cmd[router_cmd.index("--connect") + 1] == "tls/10.0.0.20:7447"


def test_zenoh_json5_files_parse() -> None:
    files = sorted(DEPLOY.rglob("*.json5"))
    assert len(files) >= 6
    for f in files:
        cfg = zenoh.Config.from_file(str(f))  # raises on a key zenoh does not know
        if f.name.startswith("router"):
            assert json.loads(cfg.get_json("mode")) == "router", f
    hub = zenoh.Config.from_file(str(DEPLOY / "multi-host" / "router-gpu-box.json5"))
    assert "tls/10.0.0.20:7447" in json.loads(hub.get_json("listen/endpoints"))


def test_unit_files_and_scripts() -> None:
    for unit in ("weaksight-router.service", "weaksight@.service"):
        text = (DEPLOY / "systemd" / unit).read_text()
        for section in ("[Unit]", "[Service]", "[Install]"):
            assert section in text, f"{unit}: no {section}"
        assert "ExecStart=/opt/weaksight/.venv/bin/" in text and "Restart=" in text
    assert "%i run --config /etc/weaksight/%i.toml" in (DEPLOY / "systemd" / "weaksight@.service").read_text()
    subprocess.run(["bash", "-n", str(DEPLOY / "tls" / "make-certs.sh")], check=True)
    for env in (DEPLOY / "multi-host").glob("*.env"):
        assert "WEAKSIGHT_ARGS=--connect tls/localhost:7447" in env.read_text()
    for lf in (DEPLOY / "multi-host").glob("*.toml"):
        tomllib.loads(lf.read_text())


class _Publisher(Service):
    name = "segmenter-sim"

    def setup(self) -> None:
        self.out = self.output("weaksight/cam/cam0/proposals-sim", Ack)


class _Receiver(Service):
    name = "labeler-sim"

    def setup(self) -> None:
        self.inbox = self.input("weaksight/cam/*/proposals-sim", Ack)


def test_three_host_topology_on_loopback() -> None:
    hub_ep, cam_ep, ws_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    open_ = []

    def bus(**kw) -> ZenohBus:
        b = ZenohBus(BusConfig(multicast_scouting=False, **kw))
        open_.append(b)
        return b

    try:
        bus(mode="router", listen=[hub_ep])  # GPU box
        bus(mode="router", listen=[cam_ep], connect=[hub_ep])  # camera PC
        bus(mode="router", listen=[ws_ep], connect=[hub_ep])  # workstation
        cam_bus, ws_bus = bus(mode="client", connect=[cam_ep]), bus(mode="client", connect=[ws_ep])
        pub = _Publisher(cam_bus, ServiceConfig(instance="camera-pc"))
        rec = _Receiver(ws_bus, ServiceConfig(instance="workstation"))
        for s in (pub, rec):
            s.run_in_thread()
        wait_until(
            lambda: pub.out.matching(), timeout=20, what="the workstation subscriber seen from the camera PC"
        )
        for i in range(3):
            pub.out.put(Ack(ok=True, detail=str(i)))
        assert [rec.inbox.recv(10).detail for _ in range(3)] == ["0", "1", "2"]
        tool = bus(mode="client", connect=[ws_ep])  # `weaksight status` on the workstation
        rows = wait_until(
            lambda: (r := collect_status(tool, 3.0)) and len(r) >= 2 and r, what="both services"
        )
        by = {r["service"]: r for r in rows}
        assert by["segmenter-sim"]["messages_out"] == 3 and by["labeler-sim"]["messages_in"] == 3
        for s in (pub, rec):
            s.stop()
    finally:
        for b in reversed(open_):
            b.close()


@pytest.mark.parametrize(
    "launch",
    ["local.toml", "multi-host/camera-pc.toml", "multi-host/gpu-box.toml", "multi-host/workstation.toml"],
)
def test_launch_file_service_commands_are_valid(launch: str) -> None:
    """Each `service = ...` command of a launch file, run with --print-config: flags and --set values accepted."""
    from typer.testing import CliRunner

    from weaksight.cli import app

    la = Launcher.from_file(DEPLOY / launch, python="PY")
    for c in la.children:
        cmd = c.spec.command
        if c.spec.router or cmd[1:3] != ["-m", "weaksight.cli"]:
            continue
        res = CliRunner().invoke(app, [*cmd[3:], "--print-config"])
        if "could not load" in res.output:
            pytest.skip(f"{cmd[3]} CLI not loadable yet: {res.output.strip()[:200]}")
        assert res.exit_code == 0, f"{launch} {c.spec.name}: {res.output}"
        assert f"[{cmd[3]}]" in res.stdout


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_unit_files_pass_systemd_analyze(tmp_path: Path) -> None:
    units = {
        "weaksight-router.service": "weaksight-router.service",
        "weaksight@.service": "weaksight@segmenter.service",
    }
    paths = []
    for src, name in units.items():
        (tmp_path / name).write_text((DEPLOY / "systemd" / src).read_text())
        paths.append(str(tmp_path / name))
    res = subprocess.run(["systemd-analyze", "verify", *paths], capture_output=True, text=True, timeout=60)
    # expected on a build machine: the venv is not at /opt/weaksight; RestartSteps needs systemd >= 254
    allowed = ("is not executable", "RestartSteps", "RestartMaxDelaySec")
    problems = [ln for ln in res.stderr.splitlines() if ln.strip() and not any(a in ln for a in allowed)]
    assert problems == [], "\n".join(problems)
