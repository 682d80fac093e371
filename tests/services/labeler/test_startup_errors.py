"""Start-up mistakes end in one clear line and exit code 2, never a traceback: a store path that is a file,
a corrupt labeler.db, a port out of range."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from services.labeler.cli import app as labeler_app
from services.labeler.core import Labeler
from services.labeler.store import DB_NAME, LabelerError

RUNNER = CliRunner()


def one_clear_line(result, *words: str) -> None:
    text = result.output.strip()
    assert result.exit_code == 2, text
    assert "Traceback" not in text and len(text.splitlines()) == 1, text
    for w in words:
        assert w in text, text


def test_a_store_path_that_is_a_file(tmp_path):
    f = tmp_path / "store"
    f.write_text("not a folder")
    with pytest.raises(LabelerError, match="is a file, not a store folder"):
        Labeler(f)
    one_clear_line(RUNNER.invoke(labeler_app, ["serve-web", "--store", str(f), "--port", "0"]), "is a file")


def test_a_corrupt_labeler_db(tmp_path):
    (tmp_path / DB_NAME).write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(LabelerError, match="not a readable labeler database"):
        Labeler(tmp_path)
    one_clear_line(RUNNER.invoke(labeler_app, ["report", "--store", str(tmp_path)]), "labeler database")


def test_port_out_of_range(tmp_path):
    one_clear_line(
        RUNNER.invoke(labeler_app, ["serve-web", "--store", str(tmp_path), "--port", "99999"]), "99999"
    )


def test_the_run_command_fails_at_setup_in_one_line(tmp_path):
    f = tmp_path / "store"
    f.write_text("x")
    args = [
        "run",
        "--no-multicast",
        "--set",
        f"store={f}",
        "--set",
        "web=false",
        "--listen",
        "tcp/127.0.0.1:0",
    ]
    one_clear_line(RUNNER.invoke(labeler_app, args), "labeler: cannot start", "is a file")
    bad_port = RUNNER.invoke(labeler_app, ["run", "--set", "web_port=99999"])  # the config's own check
    assert bad_port.exit_code == 2 and "Traceback" not in bad_port.output
    assert "labeler.web_port: Input should be less than or equal to 65535 (got 99999)" in bad_port.output
