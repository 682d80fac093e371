"""How a proposal's arrays become blob bytes and back: RGB crop (PNG), depth crop (16-bit PNG), mask (msgpack
RLE), point sample (little-endian float32 rows + a uint64 row count)."""

from __future__ import annotations

import cv2
import msgpack
import numpy as np

from common.messages import RLEMask
from services.labeler.store.base import LabelerError


def encode_rgb(a: np.ndarray) -> bytes:
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise LabelerError(f"rgb_crop: expected (S, S, 3) uint8, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise LabelerError(f"rgb_crop: could not PNG-encode {a.shape}")
    return buf.tobytes()


def encode_depth(a: np.ndarray) -> bytes:
    if a.ndim != 2 or a.dtype != np.uint16:
        raise LabelerError(f"depth_crop: expected (S, S) uint16, got {a.shape} {a.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(a), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise LabelerError(f"depth_crop: could not PNG-encode {a.shape}")
    return buf.tobytes()


def decode_rgb(b: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])


def decode_depth(b: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)


def encode_mask(m: RLEMask) -> bytes:
    counts = np.asarray(m.counts, dtype="<u4")
    return msgpack.packb({"size": [int(m.size[0]), int(m.size[1])], "counts": counts.tobytes()})


def decode_mask(b: bytes) -> RLEMask:
    d = msgpack.unpackb(b)
    return RLEMask(size=tuple(d["size"]), counts=np.frombuffer(d["counts"], dtype="<u4").copy())


def encode_points(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f4").tobytes() + np.array([a.shape[0]], "<u8").tobytes()


def decode_points(b: bytes) -> np.ndarray:
    n = int(np.frombuffer(b[-8:], "<u8")[0])
    return np.frombuffer(b[:-8], "<f4").reshape(n, 3).copy()
