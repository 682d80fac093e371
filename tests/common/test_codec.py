"""The msgpack codec: property-based round trips and a clear CodecError on every kind of bad input."""

from __future__ import annotations

import io

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.codec import (
    ALIGN,
    ALLOWED_DTYPES,
    MAX_ARRAY_BYTES,
    MIN_IMAGE_SIDE,
    Codec,
    CodecError,
    encoding_for,
)
from common.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    CameraIntrinsics,
    Frame,
    ProposalResult,
    SemanticResult,
)

K = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
RAW, PNG, JPEG = Codec(), Codec("png", "png"), Codec("jpeg", "png", jpeg_quality=95)
DTYPES = sorted(ALLOWED_DTYPES)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def frame(color: np.ndarray, depth: np.ndarray, **kw) -> Frame:
    h, w = color.shape[:2]
    k = (
        K
        if (h, w) == (K.height, K.width)
        else CameraIntrinsics(width=w, height=h, fx=50, fy=50, cx=w / 2, cy=h / 2)
    )
    return Frame(camera_id="cam0", seq=kw.pop("seq", 3), intrinsics=k, color=color, depth=depth, **kw)


def carry(a: np.ndarray, b: np.ndarray) -> SemanticResult:
    """Any two arrays in one message: the maps of a SemanticResult have no shape or dtype of their own."""
    return SemanticResult(
        camera_id="c",
        seq=0,
        model_version="v",
        model_is_default=True,
        classes=[],
        label_map=a,
        confidence_map=b,
    )


def arrays_of(dtype: str, max_side: int = 12) -> st.SearchStrategy[np.ndarray]:
    shapes = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=max_side)
    return hnp.arrays(np.dtype(dtype), shapes)


def header(payload: bytes) -> dict:
    """The payload's msgpack header alone (large raw arrays follow it out of line)."""
    return msgpack.Unpacker(io.BytesIO(payload), raw=False).unpack()


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit (NaNs included), same dtype and shape."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


# --- round trips ---------------------------------------------------------------------------------


@FAST
@given(data=st.data(), dtype=st.sampled_from(DTYPES))
def test_raw_round_trip_every_dtype_and_shape(data, dtype):
    a = data.draw(arrays_of(dtype), label="color")
    b = data.draw(arrays_of(dtype), label="depth")
    out = RAW.decode(RAW.encode(carry(a, b)), SemanticResult)
    assert same(out.label_map, a) and same(out.confidence_map, b)


@FAST
@given(dtype=st.sampled_from(DTYPES), shape=st.lists(st.integers(0, 3), min_size=1, max_size=5))
def test_empty_arrays_round_trip(dtype, shape):
    shape[0] = 0  # at least one zero-length axis
    a = np.zeros(shape, dtype=dtype)
    out = RAW.decode(RAW.encode(carry(a, a)), SemanticResult)
    assert out.label_map.shape == tuple(shape) and out.label_map.dtype == a.dtype and out.label_map.size == 0


@FAST
@given(arr=hnp.arrays(np.float32, (7, 9)), step=st.integers(2, 3))
def test_non_contiguous_arrays_round_trip(arr, step):
    view = arr[::step, ::-1]
    out = RAW.decode(RAW.encode(carry(view, arr.T)), SemanticResult)
    assert same(out.label_map, np.ascontiguousarray(view))
    assert same(out.confidence_map, np.ascontiguousarray(arr.T))


@pytest.mark.parametrize("codec", [RAW, PNG, JPEG], ids=["raw", "png", "jpeg"])
def test_large_frame_round_trip(codec):
    """A 1080x1920 frame (a full-HD RGB-D pair, ~10 MB raw)."""
    h, w = 1080, 1920
    yy, xx = np.mgrid[0:h, 0:w]
    color = np.dstack([(xx * 255 // w), (yy * 255 // h), ((xx + yy) % 256)]).astype(np.uint8)
    depth = (500 + xx + 2 * yy).astype(np.uint16)
    out = codec.decode(codec.encode(frame(color, depth)), Frame)
    assert same(out.depth, depth)  # depth is lossless in every codec
    if codec is JPEG:
        assert np.abs(out.color.astype(int) - color).mean() < 3.0
    else:
        assert same(out.color, color)


def smooth_image(seed: int, h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (max(2, h // 8), max(2, w // 8), 3), dtype=np.uint8)
    import cv2

    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


@FAST
@given(
    seed=st.integers(0, 2**16),
    depth=hnp.arrays(np.uint16, st.tuples(st.integers(MIN_IMAGE_SIDE, 80), st.integers(MIN_IMAGE_SIDE, 80))),
)
def test_png_is_lossless_jpeg_within_tolerance(seed, depth):
    color = smooth_image(seed, *depth.shape)
    labels = (color[..., 0] // 32).astype(np.uint8)
    msg = SemanticResult(
        camera_id="c", seq=0, model_version="v", model_is_default=True, classes=["a"], label_map=labels
    )
    for codec in (PNG, JPEG):
        out = codec.decode(codec.encode(frame(color, depth)), Frame)
        assert same(out.depth, depth), "16-bit depth must survive PNG bit for bit"
        lm = codec.decode(codec.encode(msg), SemanticResult).label_map
        assert same(lm, labels), "label maps are PNG (lossless) whenever compression is on"
        if codec is PNG:
            assert same(out.color, color)
        else:
            assert out.color.shape == color.shape and out.color.dtype == np.uint8
            assert np.abs(out.color.astype(int) - color).mean() < 4.0  # quality 95 on a smooth image


def test_compression_applies_only_where_it_pays():
    color = smooth_image(0, 64, 64)
    depth = np.full((64, 64), 1000, np.uint16)
    body = header(JPEG.encode(frame(color, depth)))
    assert body["color"]["$nd"] == "jpeg" and body["depth"]["$nd"] == "png"
    tiny = header(JPEG.encode(frame(color[:8, :8], depth[:8, :8])))
    assert tiny["color"]["$nd"] == "raw" and tiny["depth"]["$nd"] == "raw"  # smaller than MIN_IMAGE_SIDE
    floaty = header(JPEG.encode(carry(color.astype(np.float32), depth.astype(np.float32))))
    assert floaty["label_map"]["$nd"] == "raw" and floaty["confidence_map"]["$nd"] == "raw"
    assert len(PNG.encode(frame(color, depth))) < len(RAW.encode(frame(color, depth))) / 2


@FAST
@given(
    seq=st.integers(0, 2**53),
    stamp=st.floats(0, 2e9),
    video=st.text(max_size=20),
    pose=st.none() | st.just(np.eye(4).tolist()),
)
def test_message_fields_round_trip(seq, stamp, video, pose):
    f = frame(
        np.zeros((2, 2, 3), np.uint8),
        np.zeros((2, 2), np.uint16),
        seq=seq,
        stamp=stamp,
        video=video,
        pose=pose,
    )
    out = RAW.decode(RAW.encode(f), Frame)
    assert (out.seq, out.stamp, out.video, out.pose, out.intrinsics) == (
        seq,
        stamp,
        video,
        pose,
        f.intrinsics,
    )


def test_every_message_type_has_a_versioned_encoding():
    for name, cls in MESSAGE_TYPES.items():
        assert encoding_for(cls) == f"application/msgpack;weaksight/{name}/{SCHEMA_VERSION}"


def test_semantic_result_round_trip_with_nested_models():
    msg = SemanticResult(
        camera_id="c",
        seq=1,
        model_version="m1",
        model_is_default=False,
        classes=["bottles", "cans"],
        results=[
            ProposalResult(proposal_id="c/v/1/0", index=0, class_index=1, class_name="cans", probability=0.9)
        ],
        cloud=np.arange(10, dtype=np.float32).reshape(2, 5),
    )
    out = PNG.decode(PNG.encode(msg), SemanticResult)
    assert out.results == msg.results and same(out.cloud, msg.cloud)


def test_unknown_fields_are_ignored_by_readers():
    """The versioning rule: a newer writer's additive field does not break this reader."""
    body = msgpack.unpackb(RAW.encode(frame(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.uint16))))
    body["a_field_from_the_future"] = {"x": 1}
    out = RAW.decode(msgpack.packb(body), Frame)
    assert out.seq == 3


# --- bad input -------------------------------------------------------------------------------------


def good_body() -> dict:
    return msgpack.unpackb(RAW.encode(frame(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.uint16))))


@FAST
@given(cut=st.integers(0, 400))
def test_truncated_msgpack_is_a_codec_error(cut):
    data = RAW.encode(frame(np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.uint16)))
    cut = min(cut, len(data) - 1)
    with pytest.raises(CodecError, match="message: not valid msgpack"):
        RAW.decode(data[:cut], Frame)


@FAST
@given(junk=st.binary(max_size=200))
def test_arbitrary_bytes_never_raise_anything_but_codec_error(junk):
    try:
        RAW.decode(junk, Frame)
    except CodecError:
        pass


def mutate(path: list[str], value) -> bytes:
    body = good_body()
    d = body
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value
    return msgpack.packb(body)


BAD = [
    (["schema_version"], 1, r"schema_version: 1 is not supported"),
    (["schema_version"], "1", r"schema_version: '1' is not supported"),
    (["kind"], "Nope", r"kind: unknown message kind 'Nope'"),
    (["seq"], "abc", r"Frame\.seq: .*\(value 'abc'\)"),
    (["seq"], -5, r"Frame\.seq: .*greater than or equal to 0"),
    (["camera_id"], 12, r"Frame\.camera_id"),
    (["intrinsics", "fx"], -1.0, r"Frame\.intrinsics\.fx"),
    (["intrinsics", "width"], 10**9, r"Frame\.intrinsics\.width"),
    (["depth_scale"], "far", r"Frame\.depth_scale"),
    (["color", "$nd"], "webp", r"array\.\$nd: unknown array codec 'webp'"),
    (["color", "dtype"], "|O", r"array\.dtype: '\|O' is not an allowed dtype"),
    (["color", "dtype"], 7, r"array\.dtype: 7"),
    (["color", "shape"], [-1, 4], r"array\.shape: \[-1, 4\] is not a list of non-negative ints"),
    (["color", "shape"], "4x4", r"array\.shape: '4x4'"),
    (["color", "shape"], [1] * 9, r"array\.shape: .* is not a list"),
    (["color", "shape"], [True, 4, 3], r"array\.shape"),
    (["color", "shape"], [10**12, 10**12, 3], r"array\.shape: .* claims .* bytes, over the"),
    (["color", "shape"], [4, 4, 4], r"array\.data: 48 bytes for shape \[4, 4, 4\]"),
    (["color", "data"], "text", r"array\.data: expected bytes, got str"),
    (["depth", "$nd"], "png", r"array\.data: png image header says None"),
]


@pytest.mark.parametrize("path,value,pattern", BAD, ids=[f"{'.'.join(p)}={v!r}"[:40] for p, v, _ in BAD])
def test_bad_field_names_the_field(path, value, pattern):
    with pytest.raises(CodecError, match=pattern):
        RAW.decode(mutate(path, value), Frame)


def test_wrong_message_kind_for_the_stream():
    msg = SemanticResult(camera_id="c", seq=0, model_version="v", model_is_default=True, classes=[])
    with pytest.raises(CodecError, match="kind: expected Frame, got 'SemanticResult'"):
        RAW.decode(RAW.encode(msg), Frame)


def test_not_a_map_at_top_level():
    with pytest.raises(CodecError, match="expected a map at top level, got list"):
        RAW.decode(msgpack.packb([1, 2, 3]), Frame)


def test_500_mb_claimed_by_the_array_header_is_refused_before_allocation():
    body = good_body()
    body["color"] = {"$nd": "raw", "dtype": "|u1", "shape": [500_000_000], "data": b"\0" * 16}
    with pytest.raises(CodecError, match=f"claims 500000000 bytes, over the {MAX_ARRAY_BYTES}-byte limit"):
        RAW.decode(msgpack.packb(body), Frame)


def test_500_mb_claimed_by_a_msgpack_bin_header_is_refused():
    # bin32 header (0xc6) claiming 500 MB followed by 10 bytes: must not try to read/allocate 500 MB
    body = msgpack.packb({"kind": "Frame", "schema_version": SCHEMA_VERSION, "x": b"abc"})
    forged = body[: body.index(b"\xc4\x03")] + b"\xc6" + (500_000_000).to_bytes(4, "big") + b"abcdefghij"
    with pytest.raises(CodecError, match="not valid msgpack"):
        RAW.decode(forged, Frame)


def test_image_whose_header_lies_about_its_shape():
    body = header(PNG.encode(frame(smooth_image(1, 32, 32), np.ones((32, 32), np.uint16))))
    body["color"]["shape"] = [16, 64, 3]
    with pytest.raises(CodecError, match=r"array\.data: png image header says \(32, 32\), the array header"):
        PNG.decode(msgpack.packb(body), Frame)
    body["color"]["shape"] = [32, 32, 1]  # right size, wrong channels: caught after decoding
    with pytest.raises(CodecError, match=r"array\.data: png image is \(32, 32, 3\) uint8, header says"):
        PNG.decode(msgpack.packb(body), Frame)


def test_image_bomb_is_refused_before_decoding():
    """A few hundred bytes of PNG / JPEG that would decode to a 16000 x 16000 image: refused from its header."""
    import cv2

    for ext, kind in ((".png", "png"), (".jpg", "jpeg")):
        ok, buf = cv2.imencode(ext, np.zeros((8, 8, 3), np.uint8))
        data = bytearray(buf.tobytes())
        if kind == "png":
            data[16:24] = (16000).to_bytes(4, "big") * 2
        else:
            i = next(i for i in range(2, len(data)) if data[i] == 0xFF and data[i + 1] == 0xC0)
            data[i + 5 : i + 9] = (16000).to_bytes(2, "big") * 2
        body = good_body()
        body["color"] = {"$nd": kind, "dtype": "|u1", "shape": [4, 4, 3], "data": bytes(data)}
        with pytest.raises(CodecError, match=f"{kind} image header says \\(16000, 16000\\)"):
            RAW.decode(msgpack.packb(body), Frame)


def test_invalid_codec_settings_name_the_setting():
    with pytest.raises(ValueError, match="color codec: 'gif'"):
        Codec("gif")
    with pytest.raises(ValueError, match="depth codec: 'jpeg'.*lossless"):
        Codec("raw", "jpeg")


# --- zero-copy layout ------------------------------------------------------------------------------


def test_large_raw_arrays_are_views_of_the_payload_and_equal_the_inline_path():
    color = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    payload = RAW.encode(frame(color, depth))
    head = header(payload)
    assert "offset" in head["color"] and "data" not in head["color"]  # out of line
    assert head["color"]["offset"] % ALIGN == 0 and head["depth"]["offset"] % ALIGN == 0
    out = RAW.decode(payload, Frame)
    assert same(out.color, color) and same(out.depth, depth)
    buf = np.frombuffer(payload, np.uint8)
    assert np.shares_memory(out.color, buf) and np.shares_memory(out.depth, buf), "decoded without a copy"
    # the same message with every array inline (the layout small arrays use) decodes to the same arrays
    inline = dict(head)
    for name, a in (("color", color), ("depth", depth)):
        inline[name] = {"$nd": "raw", "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    old = RAW.decode(msgpack.packb(inline), Frame)
    assert same(old.color, out.color) and same(old.depth, out.depth)


def test_a_decoded_frame_lets_go_of_its_payload_without_the_garbage_collector():
    """The payload is freed as soon as the message is: a reference cycle in the decoder once kept every
    received frame's payload alive until the collector ran (tens of 2.6 MB buffers, fresh pages each)."""
    import gc
    import sys

    color = np.zeros((48, 64, 3), np.uint8)
    payload = RAW.encode(frame(color, np.zeros((48, 64), np.uint16)))
    base = sys.getrefcount(payload)
    gc.disable()
    try:
        out = RAW.decode(payload, Frame)
        assert np.shares_memory(out.color, np.frombuffer(payload, np.uint8))
        assert sys.getrefcount(payload) > base  # the views hold it
        del out
        assert sys.getrefcount(payload) == base
    finally:
        gc.enable()


def test_small_raw_arrays_stay_inline():
    payload = RAW.encode(frame(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.uint16)))
    assert "data" in header(payload)["color"] and len(payload) == len(msgpack.packb(header(payload)))


def _out_of_line_payload() -> tuple[dict, bytes, int]:
    payload = RAW.encode(frame(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.uint16)))
    u = msgpack.Unpacker(io.BytesIO(payload), raw=False)
    head = u.unpack()
    return head, payload, u.tell()


@pytest.mark.parametrize(
    "field,value,pattern",
    [
        ("offset", -64, r"array\.offset: -64 is not a non-negative multiple of 64"),
        ("offset", 3, r"array\.offset: 3 is not"),
        ("offset", "0", r"array\.offset: '0'"),
        ("offset", 10**9, r"array\.offset: 1000000000 \+ 9216 bytes runs past the payload"),
        ("$nd", "png", r"array\.offset: only raw arrays are stored out of line"),
    ],
)
def test_bad_offsets_are_refused_naming_the_field(field, value, pattern):
    head, payload, n = _out_of_line_payload()
    head["color"][field] = value
    forged = msgpack.packb(head)
    forged += bytes(-(-len(forged) // ALIGN) * ALIGN - len(forged)) + payload[-(-n // ALIGN) * ALIGN :]
    with pytest.raises(CodecError, match=pattern):
        RAW.decode(forged, Frame)


def test_truncated_data_section_is_refused():
    _, payload, _ = _out_of_line_payload()
    with pytest.raises(CodecError, match=r"array\.offset: .* runs past the payload"):
        RAW.decode(payload[:-100], Frame)


def test_trailing_bytes_with_no_array_referring_to_them_are_refused():
    data = RAW.encode(frame(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.uint16))) + b"junk"
    with pytest.raises(CodecError, match="not valid msgpack: 4 bytes after the header"):
        RAW.decode(data, Frame)


def _root(a: np.ndarray) -> object:
    """The object whose memory `a` finally views (the payload for a zero-copy decode)."""
    base = a
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    return base


def test_encoding_a_frame_copies_its_arrays_once():
    import tracemalloc

    color = np.random.default_rng(1).integers(0, 256, (540, 960, 3), dtype=np.uint8)
    depth = np.random.default_rng(2).integers(0, 5000, (540, 960), dtype=np.uint16)
    msg = frame(color, depth)
    RAW.encode(msg)  # warm: first-call allocations (msgpack, pydantic) are not the frame's
    tracemalloc.start()
    payload = RAW.encode(msg)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # the payload itself is the one copy; a tobytes() per array, or packb's growing buffer, would double it
    assert len(payload) >= color.nbytes + depth.nbytes
    assert peak < 1.1 * len(payload), f"encode peaked at {peak} bytes for a {len(payload)}-byte payload"


def test_frames_received_over_the_bus_are_views_of_the_payload():
    from common.bus import Delivery, MemoryBus

    bus = MemoryBus()
    sub = bus.subscribe("cam/frame", Frame, Delivery.LATEST, depth=1)
    pub = bus.publisher("cam/frame", Frame, Delivery.LATEST)
    color = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    size = pub.put(frame(color, depth))
    env = sub.recv_envelope(timeout=1.0)
    assert env is not None and env.size == size
    out = env.msg
    assert same(out.color, color) and same(out.depth, depth)
    # inbox and decode handed the arrays through without a copy: both view the one received payload
    root = _root(out.color)
    assert isinstance(root, bytes) and len(root) == size and _root(out.depth) is root
    bus.close()
