"""The rollback / status CLI against a recognizer node over a real Zenoh session (loopback, no scouting)."""

from __future__ import annotations

import json
import time

import torch
from fixtures.net import loopback_config
from typer.testing import CliRunner

from common.bus import ZenohBus
from common.model.checkpoint import checkpoint_to_bytes
from common.model.nets import build_model
from services.recognizer.cli import app
from services.recognizer.core import DEFAULT_VERSION_UNTRAINED, RecognizerConfig
from services.recognizer.node import RecognizerNode, RecognizerNodeConfig

torch.set_num_threads(1)


def test_rollback_and_status_cli_over_zenoh(endpoint: str) -> None:
    ep = endpoint
    bus_cfg = loopback_config(listen=[ep])
    cfg = RecognizerNodeConfig(
        instance="zrec", bus=bus_cfg, net=RecognizerConfig(arch="lite"), fetch_deployed_on_start=False
    )
    node = RecognizerNode(ZenohBus(bus_cfg), cfg)
    node.core.activate(
        node.core.load_slot(checkpoint_to_bytes(build_model("lite", ["x", "y"]), {"version": "v0005"}))
    )
    node.run_in_thread()
    runner = CliRunner()
    flags = ["--connect", ep, "--no-multicast"]
    try:
        time.sleep(0.5)
        res = runner.invoke(app, ["status", "--instance", "zrec", *flags])
        assert res.exit_code == 0, res.output
        info = json.loads(res.output.strip().splitlines()[-1])
        assert info["model_version"] == "v0005" and info["previous"] == DEFAULT_VERSION_UNTRAINED
        res = runner.invoke(app, ["rollback", "--instance", "zrec", *flags])
        assert res.exit_code == 0, res.output
        assert f"staged rollback to {DEFAULT_VERSION_UNTRAINED}" in res.output
        node.core._current()  # what the next batch does
        assert node.core.active.version == DEFAULT_VERSION_UNTRAINED and node.core.active.is_default
    finally:
        node.stop()
        time.sleep(0.3)
        node.bus.close()
