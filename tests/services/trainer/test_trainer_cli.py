"""The trainer CLI end to end on tiny inputs: synth-job -> finetune -> registry; pretrain on a views folder."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from typer.testing import CliRunner

from services.trainer.cli import app

torch.set_num_threads(1)
runner = CliRunner()


def _json(out: str) -> dict:
    return json.loads(out[out.index("{") :])


def test_finetune_from_a_bundle_and_registry_commands(tmp_path: Path):
    b, reg = tmp_path / "job", tmp_path / "reg"
    r = runner.invoke(app, ["synth-job", "--out", str(b), "--classes", "3", "--per-class", "6"])
    assert r.exit_code == 0, r.output
    args = [
        "finetune",
        "--bundle",
        str(b),
        "--registry",
        str(reg),
        "--work",
        str(tmp_path / "w"),
        "--iterations-scale",
        "0.03",
        "--rgb-init",
        "random",
        "--device",
        "cpu",
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    out = _json(r.output)
    assert out["version"] == "v0001" and out["rgb_init"] == "random" and "val_acc" in out["metrics"]
    # the same job again is idempotent: same version, nothing registered twice
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and _json(r.output)["version"] == "v0001", r.output
    # another job gives the next version
    r = runner.invoke(
        app, ["synth-job", "--out", str(tmp_path / "job2"), "--classes", "3", "--per-class", "6"]
    )
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, [args[0], "--bundle", str(tmp_path / "job2")] + args[3:])
    assert r.exit_code == 0 and _json(r.output)["version"] == "v0002", r.output
    r = runner.invoke(app, ["registry", "list", "--registry", str(reg)])
    assert r.exit_code == 0 and "v0001" in r.output and "v0002" in r.output
    r = runner.invoke(app, ["registry", "show", "deployed", "--registry", str(reg)])
    assert r.exit_code == 0 and _json(r.output)["version"] == "v0002"
    r = runner.invoke(app, ["registry", "rollback", "--registry", str(reg)])
    assert r.exit_code == 0 and _json(r.output)["deployed"] == "v0001"
    r = runner.invoke(app, ["registry", "show", "v0077", "--registry", str(reg)])
    assert r.exit_code == 2 and "v0077" in r.output


def test_pretrain_command_on_a_views_folder(tmp_path: Path):
    from test_trainer_pretrain import write_views  # the same folder, the module pytest imported

    views = write_views(tmp_path / "views", meshes=3, views=6)
    out = tmp_path / "depth.pt"
    r = runner.invoke(
        app,
        [
            "pretrain",
            "--views",
            str(views),
            "--out",
            str(out),
            "--iterations",
            "6",
            "--batch",
            "8",
            "--held-out",
            "0.34",
        ],
    )
    assert r.exit_code == 0, r.output
    res = _json(r.output)
    assert {"view_acc", "model_acc"} <= set(res) and out.exists()
    r = runner.invoke(app, ["pretrain", "--views", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "views" in r.output


def test_keygen_writes_a_key_pair_once(tmp_path: Path):
    key = tmp_path / "keys" / "signing.key"
    res = runner.invoke(app, ["keygen", str(key)])
    assert res.exit_code == 0, res.output
    assert key.is_file() and (tmp_path / "keys" / "signing.pub").read_text().startswith("ed25519 ")
    again = runner.invoke(app, ["keygen", str(key)])
    assert again.exit_code == 2 and "already exists" in again.output
