#!/usr/bin/env python3
"""Subscribe to weaksight's semantic stream from another tool, with only zenoh + msgpack + numpy.

This file deliberately imports nothing from weaksight: it shows everything a reader in any language needs
(docs/PROTOCOL.md has the full contract).

    pip install eclipse-zenoh msgpack numpy
    python semantic_subscriber.py --connect tcp/10.0.0.2:7447            # a router or a peer
    python semantic_subscriber.py --connect tcp/127.0.0.1:7447 --camera cam0 --count 10 --json

Wire format of one SemanticResult sample on ``<prefix>/cam/<camera>/semantic``:

* Zenoh encoding ``application/msgpack;weaksight/SemanticResult/2`` (kind / schema major version).
* Payload: a msgpack map, the header ``{"kind": "SemanticResult", "schema_version": 2, "camera_id", "seq", ...}``,
  then the bytes of large raw arrays (each array map in the header says ``offset`` into that data section,
  which starts at the header's length rounded up to 64).
* Every numpy array is a map ``{"$nd": "raw"|"png"|"jpeg", "dtype": "<u2", "shape": [H, W], "data": bytes}``.
  raw: C-order bytes of that dtype; png: one PNG that decodes to exactly that shape and dtype.
* label_map: (H, W) uint8, 0 = background, k = classes[k - 1]; confidence_map: (H, W) uint8 (p x 255);
  cloud: (N, 5) float32 x, y, z, class k, p.
* Attachment: msgpack ``["ws1", publisher id, seq, sent_at]``: a gap in seq per publisher is a lost sample.
"""

from __future__ import annotations

import argparse
import io
import json
import struct
import sys
import time
import zlib

import msgpack
import numpy as np
import zenoh

SCHEMA_VERSION = 2  # the major version this reader understands
ENCODING = "application/msgpack;weaksight/SemanticResult/"


# --- arrays -------------------------------------------------------------------------------------------


def decode_png(data: bytes) -> np.ndarray:
    """A small PNG decoder (8/16-bit grey, grey+alpha, RGB, RGBA; non-interlaced) on zlib and numpy.

    Tools that have OpenCV or Pillow would call cv2.imdecode / PIL.Image.open instead."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat = 8, []
    width = height = depth = ctype = 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        tag, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        pos += 12 + n
        if tag == b"IHDR":
            width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if interlace:
                raise ValueError("interlaced PNG is not supported")
        elif tag == b"IDAT":
            idat.append(body)
        elif tag == b"IEND":
            break
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(ctype)
    if channels is None or depth not in (8, 16):
        raise ValueError(f"unsupported PNG colour type {ctype} / bit depth {depth}")
    bpp = channels * depth // 8  # bytes per pixel: the filters' left neighbour distance
    stride = width * bpp
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(height, stride + 1)
    out = np.zeros((height, stride), np.uint8)
    prev = np.zeros(stride, np.uint8)
    for y in range(height):
        ftype, line = raw[y, 0], raw[y, 1:]
        if ftype == 0:  # None
            row = line.copy()
        elif ftype == 1:  # Sub: a running sum along each byte lane
            row = np.cumsum(line.reshape(-1, bpp), axis=0, dtype=np.uint64).astype(np.uint8).reshape(-1)
        elif ftype == 2:  # Up
            row = line + prev
        else:  # Average, Paeth: depend on the reconstructed left byte, so go byte by byte
            row = _unfilter_sequential(int(ftype), line, prev, bpp)
        out[y] = row
        prev = row
    img = out.view(">u2").astype(np.uint16) if depth == 16 else out
    shape = (height, width) if channels == 1 else (height, width, channels)
    return img.reshape(shape)


def _unfilter_sequential(ftype: int, line: np.ndarray, prev: np.ndarray, bpp: int) -> np.ndarray:
    row = bytearray(len(line))
    ln, up = line.tolist(), prev.tolist()
    for i in range(len(ln)):
        a = row[i - bpp] if i >= bpp else 0
        b = up[i]
        if ftype == 3:
            row[i] = (ln[i] + ((a + b) >> 1)) & 0xFF
        elif ftype == 4:
            c = up[i - bpp] if i >= bpp else 0
            p = a + b - c
            pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
            pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            row[i] = (ln[i] + pred) & 0xFF
        else:
            raise ValueError(f"unknown PNG filter {ftype}")
    return np.frombuffer(bytes(row), np.uint8)


def decode_array(obj: dict, payload: bytes, data_start: int) -> np.ndarray:
    codec, dtype, shape = obj["$nd"], np.dtype(obj["dtype"]), list(obj["shape"])
    if codec == "raw" and "offset" in obj:  # out of line: a view of the payload, no copy
        count = int(np.prod(shape, dtype=np.int64))
        return np.frombuffer(payload, dtype, count=count, offset=data_start + obj["offset"]).reshape(shape)
    data = obj["data"]
    if codec == "raw":
        return np.frombuffer(data, dtype).reshape(shape)
    if codec == "png":
        img = decode_png(data)  # a standard PNG: colour comes out RGB, as on the Python side
        if list(img.shape) != shape or img.dtype != dtype:
            raise ValueError(f"png is {img.shape} {img.dtype}, header says {shape} {dtype}")
        return np.ascontiguousarray(img)
    raise ValueError(f"array codec {codec!r} needs an image library (jpeg is only used for colour frames)")


def _arrays(obj, payload: bytes, data_start: int):
    if isinstance(obj, dict):
        if "$nd" in obj:
            return decode_array(obj, payload, data_start)
        return {k: _arrays(v, payload, data_start) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_arrays(v, payload, data_start) for v in obj]
    return obj


def decode_semantic(payload: bytes) -> dict:
    """One SemanticResult payload -> a dict with numpy arrays. Unknown fields are kept and may be ignored."""
    # the header is the payload's first msgpack object; large raw arrays follow it, 64-byte aligned
    unpacker = msgpack.Unpacker(io.BytesIO(payload), raw=False)
    msg = unpacker.unpack()
    if msg.get("kind") != "SemanticResult":
        raise ValueError(f"not a SemanticResult: kind {msg.get('kind')!r}")
    if msg.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"schema_version {msg.get('schema_version')!r}: this reader knows {SCHEMA_VERSION}")
    data_start = -(-unpacker.tell() // 64) * 64
    return _arrays(msg, payload, data_start)


def summarise(msg: dict) -> dict:
    """What a dashboard would show: per-proposal classes and the pixel share of each class in the label map."""
    classes = msg["classes"]
    out = {
        "camera_id": msg["camera_id"],
        "seq": msg["seq"],
        "model_version": msg["model_version"],
        "model_is_default": msg["model_is_default"],
        "classes": classes,
        "results": [
            {
                k: r.get(k)
                for k in ("proposal_id", "usable", "class_index", "class_name", "probability", "box")
            }
            for r in msg.get("results", [])
        ],
    }
    lm = msg.get("label_map")
    if lm is not None:
        counts = np.bincount(lm.ravel(), minlength=len(classes) + 1)
        out["label_map_shape"] = list(lm.shape)
        out["label_pixels"] = {
            ("background" if k == 0 else classes[k - 1]): int(c) for k, c in enumerate(counts) if c
        }
        out["label_map_checksum"] = int(
            (lm.astype(np.int64) * np.arange(lm.size).reshape(lm.shape) % 9973).sum()
        )
    cloud = msg.get("cloud")
    if cloud is not None:
        out["cloud_points"] = int(cloud.shape[0])
    return out


# --- zenoh -----------------------------------------------------------------------------------------------


def open_session(connect: list[str], listen: list[str], mode: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect or listen:  # explicit endpoints: do not go looking for other peers
        conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", "-e", action="append", default=[], help="endpoint, e.g. tcp/10.0.0.2:7447")
    ap.add_argument("--listen", "-l", action="append", default=[])
    ap.add_argument("--mode", default="peer", choices=["peer", "client"])
    ap.add_argument("--prefix", default="weaksight")
    ap.add_argument("--camera", default="*", help="camera id, or * for every camera")
    ap.add_argument("--count", type=int, default=0, help="exit after this many results (0 = run forever)")
    ap.add_argument("--timeout", type=float, default=0, help="exit with status 1 after this many seconds")
    ap.add_argument("--json", action="store_true", help="print one JSON summary per result")
    a = ap.parse_args(argv)

    key = f"{a.prefix}/cam/{a.camera}/semantic"
    session = open_session(a.connect, a.listen, a.mode)
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(64))
    print(json.dumps({"subscribed": key}) if a.json else f"listening on {key}", flush=True)
    seen, t0 = 0, time.monotonic()
    try:
        while a.count == 0 or seen < a.count:
            if a.timeout and time.monotonic() - t0 > a.timeout:
                return 1
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            enc = str(sample.encoding)
            if not enc.startswith(ENCODING):
                print(f"skipping {sample.key_expr}: encoding {enc!r}", file=sys.stderr)
                continue
            try:
                msg = decode_semantic(sample.payload.to_bytes())
            except Exception as e:  # one bad sample must not stop a reader
                print(f"skipping a bad sample on {sample.key_expr}: {e}", file=sys.stderr)
                continue
            s = summarise(msg)
            seen += 1
            if a.json:
                print(json.dumps(s), flush=True)
            else:
                named = ", ".join(
                    f"{r['class_name'] or '?'} {r['probability']:.2f}" for r in s["results"] if r["usable"]
                )
                print(
                    f"{s['camera_id']} #{s['seq']} model {s['model_version']}: {named or 'no objects'}",
                    flush=True,
                )
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
