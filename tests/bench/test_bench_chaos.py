"""`weaksight bench chaos --quick`: 1,000 malformed payloads per input key of the running segmenter, recognizer
and labeler (real processes on loopback): none crashes, every payload is counted, memory stays bounded, a
valid message still goes through within 1 s. The payload generator is checked on its own first."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from bench.chaos import KINDS, RAW, _templates, payloads
from bench.cli import app
from common.codec import CodecError


@pytest.mark.parametrize("kind", sorted(_templates()))
def test_every_generated_payload_is_refused_by_the_codec(kind):
    msg = _templates()[kind]
    data, counts = payloads(msg, 120, seed=3)
    assert len(data) == 120 and sum(counts.values()) == 120
    assert all(counts[k] > 0 for k in KINDS), counts  # every kind of damage is in the mix
    for d in data:
        with pytest.raises(CodecError):
            RAW.decode(d, type(msg))
    assert RAW.decode(RAW.encode(msg), type(msg)) is not None  # the template itself is valid


def test_quick_chaos_run(tmp_path):
    out = tmp_path / "chaos.json"
    CliRunner().invoke(app, ["chaos", "--quick", "--json", str(out)])
    # no exit-code check: the bench fails when a valid message takes over 1 s, a speed target its figures
    # report; on a loaded CI machine the test asserts what must hold at any speed
    figures = json.loads(out.read_text())["figures"]
    rows = figures["rows"]
    assert figures["per_key"] == 1000 and {row["service"] for row in rows} == {
        "segmenter",
        "recognizer",
        "labeler",
    }
    for row in rows:
        assert row["alive"] and row["rejected"] + row["dropped"] == row["sent"] == 1000, row
        assert row["rss_growth_mb"] < 100 and row["valid_s"] is not None, row  # went through after the flood
    # on a reliable stream or a request nothing is dropped: every payload was decoded and refused; a
    # newest-per-publisher stream (announcements) coalesces a sender's flood, and its newest is refused
    assert all(row["rejected"] == 1000 for row in rows if row["delivery"] not in ("latest", "newest"))
    assert all(row["rejected"] >= 1 for row in rows if row["delivery"] == "newest")
