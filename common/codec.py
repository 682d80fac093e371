"""msgpack codec for the message contract, with numpy arrays and optional image compression.

Wire format of a message (schema version 2): a msgpack map, the *header*,
``{"kind": "Frame", "schema_version": 2, ...fields}``, then, for large raw arrays, a *data section*: their
bytes laid out one after another, the section and every array starting on a 64-byte boundary.
Every numpy array in the header is a map ``{"$nd": "raw"|"png"|"jpeg", "dtype": "<u2", "shape": [H, W], ...}``:
* raw arrays of at least OUT_OF_LINE_BYTES carry ``"offset": int``: their C-order bytes lie at
  ``data_start + offset``, where ``data_start`` is the header's length rounded up to 64. The reader wraps
  them with ``np.frombuffer`` on the payload: no copy on either side beyond the one into the payload;
* smaller raw arrays carry ``"data": bytes`` inline;
* png/jpeg hold one image in ``"data"`` that decodes to exactly that shape and dtype. Only arrays that look
  like images are compressed: (H, W, 3) uint8 by the colour codec, (H, W) uint16 by the depth codec (PNG
  only: lossless), (H, W) uint8 label maps by PNG when colour or depth compression is on.

Decoding never trusts the sender: sizes and offsets are checked before anything is allocated.
"""

from __future__ import annotations

import io
import math
from typing import Any, Literal, TypeVar

import cv2
import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from common.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message

M = TypeVar("M", bound=Message)

ColorCodec = Literal["raw", "png", "jpeg"]
DepthCodec = Literal["raw", "png"]

MAX_MESSAGE_BYTES = 512 * 1024 * 1024
MAX_ARRAY_BYTES = 256 * 1024 * 1024
MIN_IMAGE_SIDE = 16  # smaller arrays are not worth compressing
OUT_OF_LINE_BYTES = 1024  # raw arrays this large go to the data section (smaller: the padding costs more)
ALIGN = 64  # data section and arrays start on cache-line boundaries, so frombuffer views are aligned
ALLOWED_DTYPES = {
    np.dtype(t).str
    for t in (
        np.bool_,
        np.int8,
        np.uint8,
        np.int16,
        np.uint16,
        np.int32,
        np.uint32,
        np.int64,
        np.uint64,
        np.float16,
        np.float32,
        np.float64,
    )
} | {
    np.dtype(t).newbyteorder(">").str
    for t in (np.int16, np.uint16, np.int32, np.uint32, np.float32, np.float64)
}

ENCODING_PREFIX = "application/msgpack;weaksight"


class CodecError(ValueError):
    """A message that cannot be decoded; the text names the field and the offending value."""


def encoding_for(cls: type[Message] | Message) -> str:
    """Zenoh encoding string of a message type: ``application/msgpack;weaksight/Frame/1``."""
    return f"{ENCODING_PREFIX}/{cls.kind}/{SCHEMA_VERSION}"


class Codec:
    def __init__(
        self, color: ColorCodec = "raw", depth: DepthCodec = "raw", jpeg_quality: int = 90, png_level: int = 1
    ):
        if color not in ("raw", "png", "jpeg"):
            raise ValueError(f"color codec: {color!r} is not one of raw, png, jpeg")
        if depth not in ("raw", "png"):
            raise ValueError(f"depth codec: {depth!r} is not one of raw, png (depth must stay lossless)")
        self.color, self.depth = color, depth
        self.jpeg_quality, self.png_level = jpeg_quality, png_level

    # --- encoding -------------------------------------------------------------------------------
    def encode(self, msg: Message) -> bytes:
        body = {"kind": msg.kind}
        body.update(_fields(msg))
        section: list[memoryview] = []  # large raw arrays, in the order their offsets were given
        size = 0

        def default(obj: Any) -> Any:
            nonlocal size
            if isinstance(obj, np.ndarray):
                packed = self._pack_array(obj)
                data = packed.get("data")
                if packed["$nd"] == "raw" and len(data) >= OUT_OF_LINE_BYTES:
                    del packed["data"]
                    packed["offset"] = size
                    section.append(data)
                    size = _aligned(size + len(data))
                return packed
            return self._default(obj)

        header = msgpack.packb(body, default=default, use_bin_type=True)
        if not section:
            return header
        # one copy of every array, straight into the payload (packb would copy, grow and copy again)
        parts: list[bytes | memoryview] = [header, bytes(_aligned(len(header)) - len(header))]
        for data in section:
            parts += [data, bytes(_aligned(len(data)) - len(data))]
        return b"".join(parts)

    def _default(self, obj: Any) -> Any:
        if isinstance(obj, BaseModel):
            return _fields(obj)
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, tuple | set):
            return list(obj)
        raise TypeError(f"cannot encode {type(obj).__name__}")

    def _pack_array(self, a: np.ndarray) -> dict:
        kind = "raw"
        img = a.ndim >= 2 and min(a.shape[:2]) >= MIN_IMAGE_SIDE
        if img and a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and self.color != "raw":
            kind = self.color
        elif img and a.dtype == np.uint16 and a.ndim == 2 and self.depth == "png":
            kind = "png"
        elif img and a.dtype == np.uint8 and a.ndim == 2 and (self.color != "raw" or self.depth != "raw"):
            kind = "png"
        if kind == "raw":
            shape = list(a.shape)  # before ascontiguousarray, which turns a 0-d array into shape (1,)
            a = np.ascontiguousarray(a)
            # a memoryview is packed as bin without an extra copy
            data = memoryview(a).cast("B") if a.size else b""
            return {"$nd": "raw", "dtype": a.dtype.str, "shape": shape, "data": data}
        # cvtColor is ~2x faster than handing OpenCV a reversed-channel view (which it copies slowly)
        src = np.ascontiguousarray(a)
        if src.ndim == 3:
            src = cv2.cvtColor(src, cv2.COLOR_RGB2BGR)
        if kind == "jpeg":
            ok, buf = cv2.imencode(".jpg", src, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", src, self._png_params(a))
        if not ok:
            raise CodecError(f"could not {kind}-encode an array of shape {a.shape}")
        return {"$nd": kind, "dtype": a.dtype.str, "shape": list(a.shape), "data": buf.tobytes()}

    def _png_params(self, a: np.ndarray) -> list[int]:
        params = [cv2.IMWRITE_PNG_COMPRESSION, self.png_level]
        if self.png_level > 1:
            return params  # asked for small files: zlib's full search with adaptive filters
        if a.dtype == np.uint16:
            # 16-bit depth: adaptive filters + LZ77 cost ~37 ms per 540x960 frame here; Huffman-only without
            # filters ~15 ms to encode, ~6 ms to decode, for ~15% more bytes (profiled, docs/PROTOCOL.md)
            return params + [
                cv2.IMWRITE_PNG_STRATEGY,
                cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
                cv2.IMWRITE_PNG_FILTER,
                cv2.IMWRITE_PNG_FILTER_NONE,
            ]
        if a.ndim == 2:
            return params + [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]  # label maps: long runs
        return params

    # --- decoding -------------------------------------------------------------------------------
    def decode(self, data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
        if len(data) > MAX_MESSAGE_BYTES:
            raise CodecError(f"message: {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")
        if not isinstance(data, bytes):
            data = bytes(data)  # the arrays below are views of it: it must not change under them
        refs: list[dict] = []

        def hook(obj: dict) -> Any:
            if "$nd" not in obj:
                return obj
            if "offset" in obj and "data" not in obj:
                refs.append(obj)  # resolved once the header's length is known
                return obj
            return unpack_array(obj)

        try:
            # BytesIO over bytes shares the buffer; the unpacker reads only the header's chunks of it
            unpacker = msgpack.Unpacker(
                io.BytesIO(data),
                raw=False,
                strict_map_key=True,
                object_hook=hook,
                max_bin_len=MAX_ARRAY_BYTES,
                read_size=64 * 1024,
            )
            body = unpacker.unpack()
            header_len = unpacker.tell()
        except CodecError:
            raise
        except Exception as e:  # msgpack raises several unrelated types on garbage
            raise CodecError(f"message: not valid msgpack ({type(e).__name__}: {e})") from None
        if refs:
            _resolve_refs(body, refs, data, _aligned(header_len))
        elif header_len != len(data):
            raise CodecError(
                f"message: not valid msgpack: {len(data) - header_len} bytes after the header, no array refers to them"
            )
        if not isinstance(body, dict):
            raise CodecError(f"message: expected a map at top level, got {type(body).__name__}")
        kind = body.pop("kind", None)
        cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
        if cls is None:
            raise CodecError(f"kind: unknown message kind {kind!r}")
        if expected is not None and cls is not expected:
            raise CodecError(f"kind: expected {expected.kind}, got {kind!r}")
        version = body.get("schema_version")
        if version != SCHEMA_VERSION:
            raise CodecError(
                f"schema_version: {version!r} is not supported by this reader (schema version {SCHEMA_VERSION})"
            )
        try:
            return cls.model_validate(body)
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(p) for p in err["loc"])
            text = err["msg"]
            if text.startswith("Value error, ") and ": " in text:  # a whole-message check names its field
                field, _, text = text[len("Value error, ") :].partition(": ")
                loc = f"{loc}.{field}" if loc else field
            value = repr(err.get("input"))[:80]
            raise CodecError(f"{kind}.{loc}: {text} (value {value})") from None


def _aligned(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


def _resolve_refs(body: Any, refs: list[dict], data: bytes, start: int) -> None:
    """Replace every out-of-line array map in the decoded header by a view of its bytes in `data`."""
    _replace_refs(body, {id(ref): _view_array(ref, data, start) for ref in refs})


def _replace_refs(obj: Any, views: dict[int, np.ndarray]) -> Any:
    # a module-level function, not a recursive closure: a closure that calls itself is a reference cycle,
    # which kept `views` (so the arrays and the whole payload) alive until the garbage collector ran; a
    # receiver then held tens of 2.6 MB payloads and paid fresh pages for every frame (~1 ms, measured)
    if isinstance(obj, dict):
        if id(obj) in views:
            return views[id(obj)]
        for k, v in obj.items():
            if isinstance(v, dict | list):
                obj[k] = _replace_refs(v, views)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            if isinstance(v, dict | list):
                obj[i] = _replace_refs(v, views)
    return obj


def _view_array(obj: dict, data: bytes, start: int) -> np.ndarray:
    dt, shape, nbytes = _check_array_header(obj)
    if obj.get("$nd") != "raw":
        raise CodecError(f"array.offset: only raw arrays are stored out of line, not {obj.get('$nd')!r}")
    off = obj.get("offset")
    if not isinstance(off, int) or isinstance(off, bool) or off < 0 or off % ALIGN:
        raise CodecError(f"array.offset: {off!r} is not a non-negative multiple of {ALIGN}")
    if start + off + nbytes > len(data):
        raise CodecError(
            f"array.offset: {off} + {nbytes} bytes runs past the payload ({len(data) - start} data bytes)"
        )
    count = nbytes // dt.itemsize
    return np.frombuffer(data, dtype=dt, count=count, offset=start + off).reshape(shape)


def _fields(model: BaseModel) -> dict:
    # model_dump() deep-copies numpy arrays (milliseconds per frame); the codec only needs a shallow walk
    return {name: getattr(model, name) for name in type(model).model_fields}


def _check_array_header(obj: dict) -> tuple[np.dtype, list[int], int]:
    kind, dtype, shape = obj.get("$nd"), obj.get("dtype"), obj.get("shape")
    if kind not in ("raw", "png", "jpeg"):
        raise CodecError(f"array.$nd: unknown array codec {kind!r}")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise CodecError(f"array.dtype: {dtype!r} is not an allowed dtype")
    if (
        not isinstance(shape, list)
        or len(shape) > 8
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        raise CodecError(f"array.shape: {shape!r} is not a list of non-negative ints")
    dt = np.dtype(dtype)
    nbytes = math.prod(shape) * dt.itemsize  # python ints: a huge claimed shape cannot overflow
    if nbytes > MAX_ARRAY_BYTES:
        raise CodecError(f"array.shape: {shape} claims {nbytes} bytes, over the {MAX_ARRAY_BYTES}-byte limit")
    return dt, shape, nbytes


def unpack_array(obj: dict) -> np.ndarray:
    """An inline array map (``data`` present) as a numpy array."""
    dt, shape, nbytes = _check_array_header(obj)
    kind, dtype, data = obj["$nd"], obj["dtype"], obj.get("data")
    if not isinstance(data, bytes):
        raise CodecError(f"array.data: expected bytes, got {type(data).__name__}")
    if kind == "raw":
        if len(data) != nbytes:
            raise CodecError(f"array.data: {len(data)} bytes for shape {shape} {dtype} (needs {nbytes})")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    dims = _image_dims(data, kind)  # from the image's own header: a small payload may decode to gigabytes
    if dims is None or list(dims) != shape[:2]:
        raise CodecError(f"array.data: {kind} image header says {dims}, the array header says {shape}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CodecError(f"array.data: corrupt {kind} image for shape {shape}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])
    if list(img.shape) != shape or img.dtype != dt:
        raise CodecError(f"array.data: {kind} image is {img.shape} {img.dtype}, header says {shape} {dtype}")
    return img


def _image_dims(data: bytes, kind: str) -> tuple[int, int] | None:
    """(height, width) a PNG's IHDR or a JPEG's first SOF marker declares, without decoding; None if absent."""
    if kind == "png":
        if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            return None
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
    i = 2 if data[:2] == b"\xff\xd8" else len(data)
    while i + 9 <= len(data):  # walk the marker segments up to the frame header
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 5 : i + 7], "big"), int.from_bytes(data[i + 7 : i + 9], "big")
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


DEFAULT_CODEC = Codec()


def encode(msg: Message, codec: Codec | None = None) -> bytes:
    return (codec or DEFAULT_CODEC).encode(msg)


def decode(data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
    return DEFAULT_CODEC.decode(data, expected)
