"""The sensor bridge: every source layout, the options, the node on an in-memory bus, and its CLI."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from common.bus import Delivery, MemoryBus, MemoryNetwork
from common.dataset import Intrinsics, Manifest, VideoFrame, VideoWriter
from common.messages import Frame
from services.bridge.core import SourceError, open_source, replay, scale_intrinsics
from services.bridge.node import BridgeConfig, BridgeNode
from services.bridge.readers.shared_data import shared_data_dir
from services.bridge.readers.tum import TUM_DEPTH_SCALE, TUM_INTRINSICS

K = Intrinsics(width=32, height=24, fx=30.0, fy=31.0, cx=15.5, cy=11.5)
SHARED = shared_data_dir()
SYNTH = "synthetic:frames=2,width=64,height=48,objects=1"


def write_video(root: Path, n: int = 5, camera: str = "camX", scale: float = 0.001) -> list[VideoFrame]:
    rng = np.random.default_rng(len(str(root)))
    frames = []
    with VideoWriter(root, K, Manifest(camera_id=camera, fps=6.0, depth_scale=scale)) as w:
        for i in range(n):
            f = VideoFrame(
                index=i,
                color=rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                depth=rng.integers(1, 4000, (24, 32), dtype=np.uint16),
                pose=np.eye(4) + i,
            )
            w.write(f)
            frames.append(f)
    return frames


# --- recorded folders ------------------------------------------------------------------------------


def test_video_folder_frames_are_exact(tmp_path):
    ref = write_video(tmp_path / "v", scale=0.0005)
    frames = list(open_source(f"folder:{tmp_path / 'v'}", camera_id="c9"))
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4] and [f.frame_index for f in frames] == [0, 1, 2, 3, 4]
    for f, r in zip(frames, ref, strict=True):
        assert f.camera_id == "c9" and f.video == "v" and f.depth_scale == 0.0005
        assert np.array_equal(f.color, r.color) and np.array_equal(f.depth, r.depth)
        assert np.allclose(f.pose, r.pose)
        assert (f.intrinsics.fx, f.intrinsics.cy, f.intrinsics.width) == (30.0, 11.5, 32)


def test_dataset_folder_plays_every_video(tmp_path):
    write_video(tmp_path / "train" / "a", 2)
    write_video(tmp_path / "test" / "b", 3)
    src = open_source(f"folder:{tmp_path}")
    assert len(src) == 5 and src.fps == 6.0
    assert [(f.video, f.frame_index) for f in src] == [("test/b", 0), ("test/b", 1), ("test/b", 2)] + [
        ("train/a", 0),
        ("train/a", 1),
    ]


def test_start_stop_stride_max_frames_and_loop(tmp_path):
    write_video(tmp_path / "v", 6)
    spec = f"folder:{tmp_path / 'v'}"
    assert [f.frame_index for f in open_source(spec, start=1, stop=5, stride=2)] == [1, 3]
    assert len(open_source(spec, start=1, stop=5, stride=2)) == 2
    looped = list(open_source(spec, stride=3, loop=True, max_frames=5))
    assert [f.frame_index for f in looped] == [0, 3, 0, 3, 0] and [f.seq for f in looped] == [0, 1, 2, 3, 4]
    assert open_source(spec, stride=2).fps == 3.0  # the native rate follows the temporal downsampling


def test_resize_scales_images_and_intrinsics(tmp_path):
    ref = write_video(tmp_path / "v", 1)[0]
    f = next(iter(open_source(f"folder:{tmp_path / 'v'}", resize=0.5)))
    assert f.color.shape == (12, 16, 3) and f.depth.shape == (12, 16)
    k = f.intrinsics
    assert (k.width, k.height, k.fx, k.fy) == (16, 12, 15.0, 15.5)
    assert (k.cx, k.cy) == (7.5, 5.5)  # the centre pixel stays the centre pixel: (c + 0.5) * s - 0.5
    assert set(np.unique(f.depth)) <= set(np.unique(ref.depth)), "depth is resized by nearest neighbour"


def test_scale_intrinsics_round_trip():
    k = scale_intrinsics(scale_intrinsics(K, 64, 48), 32, 24)
    assert (k.fx, k.fy, k.cx, k.cy) == (K.fx, K.fy, K.cx, K.cy)


def write_tum(root: Path) -> tuple[np.ndarray, np.ndarray]:
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    color = np.full((48, 64, 3), (10, 20, 30), np.uint8)
    depth = np.full((48, 64), 5000, np.uint16)  # 1 m
    rgb_lines, depth_lines = ["# color images", "# file: x", "# timestamp filename"], ["# depth"]
    for i, t in enumerate([100.000, 100.033, 100.066, 100.500]):
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), cv2.cvtColor(color + i, cv2.COLOR_RGB2BGR))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    for i, t in enumerate([100.005, 100.040, 100.070, 100.300]):  # no depth within 20 ms of 100.500
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), depth + i)
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n100.001 1 2 3 0 0 0 1\n100.034 1 2 3 0 0 0.7071068 0.7071068\n"
    )
    return color, depth


def test_tum_layout(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    color, depth = write_tum(root)
    frames = list(open_source(f"tum:{root}"))
    assert len(frames) == 3, "the colour image without depth within 20 ms is skipped"
    f0, f1, f2 = frames
    assert f0.depth_scale == TUM_DEPTH_SCALE and float(f0.depth[0, 0]) * f0.depth_scale == pytest.approx(1.0)
    assert np.array_equal(f1.color, color + 1) and np.array_equal(f1.depth, depth + 1)
    k = f0.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy) == TUM_INTRINSICS["freiburg1"] and (k.width, k.height) == (64, 48)
    assert np.allclose(f0.pose, [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
    assert np.allclose(
        np.asarray(f1.pose)[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6
    )  # 90 deg yaw
    assert f2.pose is None  # no ground truth within 20 ms
    assert [f.video for f in frames] == [root.name] * 3
    assert len(list(open_source(str(root)))) == 3  # a bare path is sniffed


def test_tum_bad_lines_name_the_file_and_line(tmp_path):
    root = tmp_path / "seq"
    write_tum(root)
    (root / "rgb.txt").write_text("100.0\n")
    with pytest.raises(SourceError, match=r"rgb\.txt:1: expected 'timestamp filename'"):
        open_source(f"tum:{root}")


# --- the real samples in ../shared/data ------------------------------------------------------------

needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"no shared samples at {SHARED}")


@needs_shared
def test_shared_realsense_tabletop():
    frames = list(open_source("shared:realsense-tabletop"))
    params = json.loads((SHARED / "realsense-tabletop" / "camera_params.json").read_text())
    assert len(frames) == 9
    f = frames[4]
    assert f.color.shape == (480, 640, 3) and f.depth.dtype == np.uint16 and f.depth_scale == 0.001
    assert (f.intrinsics.fx, f.intrinsics.cx) == (params["fx"], params["x_offset"])
    bgr = cv2.imread(str(SHARED / "realsense-tabletop" / "000004-color.png"))
    assert np.array_equal(f.color, bgr[..., ::-1]), "colour is RGB on the bus"
    d = f.depth[f.depth > 0] * f.depth_scale
    assert 0.3 < np.median(d) < 2.0, "a table top about a metre away"


@needs_shared
def test_shared_d435_variants():
    transparent = list(open_source("shared:d435-transparent"))
    opaque = list(open_source("shared:d435-transparent#opaque"))
    both = open_source("shared:d435-transparent#all")
    assert len(transparent) == len(opaque) == 4 and len(both) == 8
    assert all(f.video.endswith("-transparent") for f in transparent)
    t, o = transparent[0], opaque[0]
    assert t.color.shape == (720, 1280, 3) and (t.intrinsics.fx, t.intrinsics.cx) == (921, 642)
    assert (t.depth == 0).mean() > (o.depth == 0).mean(), "transparent objects leave more depth holes"


def test_unknown_shared_name_lists_the_known_ones():
    with pytest.raises(SourceError, match="is not a sample folder"):
        open_source("shared:no-such-sample")


# --- synthetic and live ------------------------------------------------------------------------------


def test_synthetic_source_and_loop_replays_the_cache():
    frames = list(open_source(SYNTH, loop=True, max_frames=4))
    assert [f.frame_index for f in frames] == [0, 1, 0, 1]
    assert frames[0].color.shape == (48, 64, 3) and frames[0].pose is not None
    assert np.array_equal(frames[0].depth, frames[2].depth)
    assert frames[0].video.startswith("synth-")


def test_synthetic_fallback_without_the_synth_package(monkeypatch):
    monkeypatch.setitem(sys.modules, "synth", None)  # import fails as if not installed
    frames = list(open_source("synthetic:frames=3,width=80,height=60", max_frames=3))
    assert len(frames) == 3 and frames[0].video.startswith("tabletop")
    d = frames[0].depth * frames[0].depth_scale
    assert frames[0].color.shape == (60, 80, 3) and 0.5 < d.mean() < 2.0
    assert (frames[0].depth < np.median(frames[0].depth) - 50).any(), "boxes stand out of the table"


def test_synthetic_option_errors():
    with pytest.raises(SourceError, match="unknown option 'colour'"):
        open_source("synthetic:colour=red")
    with pytest.raises(SourceError, match="frames='many' is not an integer"):
        open_source("synthetic:frames=many")


def test_realsense_without_a_camera_is_a_clear_error():
    try:
        import open3d as o3d

        if o3d.t.io.RealSenseSensor.enumerate_devices():
            pytest.skip("a RealSense camera is attached")
    except Exception:
        pass
    with pytest.raises(SourceError, match="realsense: no RealSense camera is attached|open3d is not usable"):
        open_source("realsense")


@pytest.mark.parametrize(
    "spec,msg",
    [
        ("nosuch:x", "unknown kind 'nosuch'"),
        ("folder:/definitely/not/here", "is not a directory"),
        ("tum:/tmp", "has no rgb.txt"),
        ("/definitely/not/here", "does not exist"),
    ],
)
def test_bad_specs(spec, msg):
    with pytest.raises(SourceError, match=msg):
        open_source(spec)


@pytest.mark.parametrize(
    "kw,msg", [({"stride": 0}, "stride"), ({"resize": 0}, "resize"), ({"start": 3, "stop": 2}, "stop")]
)
def test_bad_options(kw, msg):
    with pytest.raises(SourceError, match=msg):
        open_source(SYNTH, **kw)


def test_replay_helper_yields_frames(tmp_path):
    write_video(tmp_path / "v", 3)
    assert [f.seq for f in replay(f"folder:{tmp_path / 'v'}", camera_id="r")] == [0, 1, 2]


def test_mismatched_depth_and_colour_is_skipped_and_counted(tmp_path):
    write_video(tmp_path / "v", 2)
    cv2.imwrite(str(tmp_path / "v" / "depth" / "000000.png"), np.zeros((10, 10), np.uint16))
    src = open_source(f"folder:{tmp_path / 'v'}")
    assert [f.frame_index for f in src] == [1]
    assert src.bad_frames == 1 and "does not match colour" in src.last_bad


# --- the node --------------------------------------------------------------------------------------


def run_node(cfg: BridgeConfig, net: MemoryNetwork, sub) -> BridgeNode:
    node = BridgeNode(MemoryBus(cfg.bus, net), cfg)
    t = node.run_in_thread()
    t.join(30)
    assert not t.is_alive(), "the bridge exits when a finite source is done"
    return node


def test_node_publishes_at_the_set_rate(tmp_path):
    write_video(tmp_path / "v", 6)
    net = MemoryNetwork()
    with MemoryBus(network=net) as listener:
        sub = listener.subscribe(listener.keys.frame("camR"), Frame, Delivery.RELIABLE, depth=64)
        cfg = BridgeConfig(source=f"folder:{tmp_path / 'v'}", camera_id="camR", rate_hz=25, linger_s=0)
        t0 = time.monotonic()
        node = run_node(cfg, net, sub)
        elapsed = time.monotonic() - t0
        got = [sub.recv(1) for _ in range(6)]
    assert [f.seq for f in got] == list(range(6)) and all(f.camera_id == "camR" for f in got)
    assert elapsed >= 5 / 25 * 0.9, "paced at 25 frames/s"
    st = node.status()
    assert st.messages_out == 6 and st.counters["frames"] == 6 and st.counters["rate_hz"] == 25
    assert st.state == "stopped" and st.errors == 0


def test_node_native_rate_and_compression(tmp_path):
    write_video(tmp_path / "v", 2)
    net = MemoryNetwork()
    with MemoryBus(network=net) as listener:
        sub = listener.subscribe(listener.keys.frame("cam0"), Frame, Delivery.RELIABLE, depth=8)
        cfg = BridgeConfig.model_validate(
            {
                "source": f"folder:{tmp_path / 'v'}",
                "rate_hz": None,
                "delivery": "reliable",
                "linger_s": 0,
                "bus": {"color_codec": "png", "depth_codec": "png"},
            }
        )
        node = run_node(cfg, net, sub)
        f = sub.recv(1)
    assert node.rate_hz == 6.0  # the manifest's fps
    assert f.depth.dtype == np.uint16 and f.color.shape == (24, 32, 3)


def test_config_rejects_bad_values():
    from common.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=r"bridge\.camera_id: .*not a valid key chunk.*'a/b'"):
        load_config(BridgeConfig, "bridge", overrides={"camera_id": "a/b"})
    with pytest.raises(ConfigError, match=r"bridge\.rate_hz"):
        load_config(BridgeConfig, "bridge", overrides={"rate_hz": -1})
    with pytest.raises(ConfigError, match=r"bridge\.delivery"):
        load_config(BridgeConfig, "bridge", overrides={"delivery": "sometimes"})


# --- CLI ---------------------------------------------------------------------------------------------


def test_umbrella_mounts_the_bridge_and_prints_config():
    from weaksight.cli import app

    r = CliRunner().invoke(
        app,
        ["bridge", "run", "--source", SYNTH, "--rate", "3", "--camera-id", "c2", "--color-codec", "jpeg",
         "--stride", "2", "--print-config"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert (
        'source = "synthetic:' in r.output and "rate_hz = 3.0" in r.output and 'camera_id = "c2"' in r.output
    )
    assert 'color_codec = "jpeg"' in r.output and "stride = 2" in r.output


def test_cli_refuses_bad_flags_with_the_field_name():
    from services.bridge.cli import app

    r = CliRunner().invoke(app, ["run", "--source", SYNTH, "--resize", "9", "--print-config"])
    assert r.exit_code == 2 and "bridge.resize" in r.output


def test_cli_missing_camera_fails_at_start():
    from services.bridge.cli import app

    r = CliRunner().invoke(app, ["run", "--source", "folder:/definitely/not/here", "--no-multicast"])
    assert r.exit_code == 2 and "cannot start: folder: /definitely/not/here is not a directory" in r.output


def test_cli_probe(tmp_path):
    from services.bridge.cli import app

    write_video(tmp_path / "v", 3)
    r = CliRunner().invoke(app, ["probe", f"folder:{tmp_path / 'v'}", "--frames", "2"])
    assert r.exit_code == 0, r.output
    assert "3 frames per pass at 6 fps" in r.output and r.output.count("seq ") == 2


def test_a_corrupt_frame_is_skipped_and_counted_and_the_stream_goes_on(tmp_path):
    """The issue's case: a corrupt PNG stopped a folder bridge after 3 frames; every later video must play."""
    write_video(tmp_path / "data" / "a", 5)
    write_video(tmp_path / "data" / "b", 2)
    (tmp_path / "data" / "a" / "color" / "000003.png").write_bytes(b"not a png")
    net = MemoryNetwork()
    with MemoryBus(network=net) as listener:
        sub = listener.subscribe(listener.keys.frame("cam0"), Frame, Delivery.RELIABLE, depth=16)
        cfg = BridgeConfig(source=f"folder:{tmp_path / 'data'}", rate_hz=0, linger_s=0)
        node = run_node(cfg, net, sub)
        got = [sub.recv(0.5) for _ in range(6)]
    assert [(f.video, f.frame_index) for f in got] == [
        ("a", 0),
        ("a", 1),
        ("a", 2),
        ("a", 4),
        ("b", 0),
        ("b", 1),
    ]
    st = node.status()
    assert st.counters["bad_frames"] == 1 and st.skipped == 1 and "000003.png" in st.last_error
    assert st.counters["frames"] == 6 and node.exit_code == 0


class _Broken:
    """A reader that dies mid-stream (a camera unplugged): fatal, unlike one bad file."""

    fps, live, name = 5.0, False, "broken"

    def __init__(self, good):
        self.good = good

    def __len__(self) -> int:
        return 0

    def frames(self, start, stop, stride):
        yield from self.good.frames(0, 1, 1)
        raise RuntimeError("device disconnected")

    def close(self) -> None:
        pass


def test_a_fatal_source_error_exits_non_zero(tmp_path):
    from services.bridge.core import FrameSource

    write_video(tmp_path / "v", 2)
    src = open_source(f"folder:{tmp_path / 'v'}")
    cfg = BridgeConfig(source=f"folder:{tmp_path / 'v'}", rate_hz=0, linger_s=0)
    node = BridgeNode(MemoryBus(cfg.bus, MemoryNetwork()), cfg, FrameSource(_Broken(src.reader), src.options))
    t = node.run_in_thread()
    t.join(30)
    assert node.exit_code == 1 and "device disconnected" in node.status().last_error
    # the run command turns it into the process's exit status
    import typer

    from common import cli as common_cli

    class _Node:
        name, state, exit_code = "bridge", "stopped", 1

        @classmethod
        def from_config(cls, cfg):
            n = cls()
            n.bus = MemoryBus()
            n.run = lambda: None
            return n

    with pytest.raises(typer.Exit) as e:
        common_cli.run_node(_Node, cfg)
    assert e.value.exit_code == 1
