"""docs/examples/semantic_subscriber.py: only zenoh + msgpack + numpy, and it decodes a published SemanticResult."""

from __future__ import annotations

import ast
import importlib.util
import json
import sys

import cv2
import numpy as np
import pytest
from fixtures.net import free_port, unique_prefix, wait_until
from transport_helpers import ROOT, listen_config, spawn

from common.bus import BusConfig, Delivery, ZenohBus
from common.codec import Codec
from common.messages import ProposalResult, SemanticResult

EXAMPLE = ROOT / "docs" / "examples" / "semantic_subscriber.py"
ALLOWED = {"zenoh", "msgpack", "numpy"}


def load_example():
    spec = importlib.util.spec_from_file_location("semantic_subscriber_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_imports_only_zenoh_msgpack_numpy_and_the_standard_library():
    tree = ast.parse(EXAMPLE.read_text())
    tops = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            tops |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            tops.add(node.module.split(".")[0])
    third_party = {m for m in tops if m not in sys.stdlib_module_names and m != "__future__"}
    assert third_party == ALLOWED, third_party
    assert not tops & {"weaksight", "common", "services", "cv2", "PIL"}


def semantic(seq: int, h: int = 48, w: int = 64) -> SemanticResult:
    yy, xx = np.mgrid[0:h, 0:w]
    label_map = np.zeros((h, w), np.uint8)
    label_map[5:20, 10:30] = 1
    label_map[25:40, 35:60] = 2
    label_map[(xx + yy) % 17 == 0] = 3  # something that is not a plain run
    return SemanticResult(
        camera_id="cam0",
        seq=seq,
        model_version="m-7",
        model_is_default=False,
        classes=["bottles", "cans", "pipe"],
        results=[
            ProposalResult(
                proposal_id=f"cam0/v/{seq}/0", index=0, class_index=0, class_name="bottles", probability=0.9,
                probabilities=[0.9, 0.05, 0.05], box=(10, 5, 30, 20),
            ),
            ProposalResult(proposal_id=f"cam0/v/{seq}/1", index=1, usable=False, reason="too few points"),
        ],
        label_map=label_map,
        confidence_map=(label_map * 60).astype(np.uint8),
        cloud=np.arange(50, dtype=np.float32).reshape(10, 5),
    )  # fmt: skip


@pytest.mark.parametrize("codec", [Codec(), Codec("png", "png")], ids=["raw", "png"])
def test_decode_matches_the_python_side(codec):
    ex = load_example()
    msg = semantic(3)
    out = ex.decode_semantic(codec.encode(msg))
    assert np.array_equal(out["label_map"], msg.label_map) and out["label_map"].dtype == np.uint8
    assert np.array_equal(out["confidence_map"], msg.confidence_map)
    assert np.array_equal(out["cloud"], msg.cloud)
    assert out["classes"] == msg.classes and out["results"][0]["class_name"] == "bottles"
    s = ex.summarise(out)
    assert s["label_pixels"]["background"] == int((msg.label_map == 0).sum())


@pytest.mark.parametrize("filt", ["NONE", "SUB", "UP", "AVG", "PAETH"])
@pytest.mark.parametrize("kind", ["gray8", "gray16", "rgb"])
def test_example_png_decoder_handles_every_filter(filt, kind):
    ex = load_example()
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (6, 8, 3), dtype=np.uint8), (40, 30))
    img = {"gray8": base[..., 0], "gray16": base[..., 0].astype(np.uint16) * 257 + 3, "rgb": base}[kind]
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_FILTER, getattr(cv2, f"IMWRITE_PNG_FILTER_{filt}")])
    dec = ex.decode_png(buf.tobytes())
    expected = img[..., ::-1] if kind == "rgb" else img  # cv2 takes BGR; a PNG holds RGB
    assert dec.dtype == img.dtype and np.array_equal(dec, expected)


def test_wrong_schema_version_is_refused():
    import io

    import msgpack

    ex = load_example()
    body = next(iter(msgpack.Unpacker(io.BytesIO(Codec().encode(semantic(0))), raw=False)))  # the header
    body["schema_version"] = 1
    with pytest.raises(ValueError, match="schema_version 1"):
        ex.decode_semantic(msgpack.packb(body))


@pytest.mark.timeout(90)
def test_example_subscriber_process_decodes_published_results():
    port, prefix = free_port(), unique_prefix()
    with ZenohBus(listen_config(port, prefix)) as raw_bus, ZenohBus(
        BusConfig(
            connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False, prefix=prefix, color_codec="png",
            depth_codec="png",
        )
    ) as png_bus:  # fmt: skip
        proc = spawn(
            [sys.executable, str(EXAMPLE), "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix,
             "--count", "2", "--json", "--timeout", "60"]
        )  # fmt: skip
        try:
            assert json.loads(proc.stdout.readline()) == {"subscribed": f"{prefix}/cam/*/semantic"}
            pubs = [
                b.publisher(b.keys.semantic("cam0"), SemanticResult, Delivery.RELIABLE)
                for b in (raw_bus, png_bus)
            ]
            wait_until(lambda: all(p.matching() for p in pubs), 20, what="both subscribers matched")
            sent = [semantic(1), semantic(2)]
            for p, m in zip(pubs, sent, strict=True):
                p.put(m)
            out, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, out
    lines = [json.loads(x) for x in out.strip().splitlines()]
    assert sorted(x["seq"] for x in lines) == [1, 2]  # two publishers: no order between them
    ref = load_example().summarise(load_example().decode_semantic(Codec().encode(sent[0])))
    for got in lines:
        assert got["classes"] == ["bottles", "cans", "pipe"] and got["model_version"] == "m-7"
        assert got["label_map_shape"] == [48, 64] and got["cloud_points"] == 10
        assert got["label_pixels"] == ref["label_pixels"]
        assert got["label_map_checksum"] == ref["label_map_checksum"]
        assert got["results"][0] == {
            "proposal_id": f"cam0/v/{got['seq']}/0", "usable": True, "class_index": 0, "class_name": "bottles",
            "probability": 0.9, "box": [10, 5, 30, 20],
        }  # fmt: skip
        assert got["results"][1]["usable"] is False
