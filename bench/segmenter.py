"""`weaksight bench segmenter`: per-frame time of the segmenter, per stage, against the DBSCAN baseline.

Frames: synthetic 540x960 table tops with ground truth, synthetic bins seen by the structured-light sensor
(27% of the pixels with depth, "sparse bin", target median <= 20 ms), (synth; services/segmenter/testscenes.py if the
synthetic world cannot render here) and the real frames in ../shared/data (the D435 table tops scaled to
540x960, the RealSense table tops at their own 480x640). Every method runs on the same frames in the same
process; the first call of each is a warm-up and not counted. Besides wall time, the CPU time of the process
per frame is reported (every thread, OpenCV's included): on a shared machine it is the figure least disturbed
by other processes, and the load average before and after the run says how shared it was. Synthetic frames are also timed at three
resolutions (scale 0.5, 1, 1.5 of 540x960: cost grows with the number of points). Reported: median and p90
of the total and of every stage, proposals per frame, and the DBSCAN / default ratio of medians.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.messages import CameraIntrinsics, Frame
from services.segmenter.core import Segmenter, SegmenterConfig

SHARED_DATA = Path(
    os.environ.get("WEAKSIGHT_SHARED_DATA", Path(__file__).resolve().parents[3] / "shared" / "data")
)
TARGET_MEDIAN_MS = 10.0  # synthetic 540x960 tabletop, the default method (issue 16)
TARGET_P90_MS = 14.0
TARGET_RATIO = 15.0  # DBSCAN / default, medians in the same run
TARGET_SPARSE_MEDIAN_MS = 20.0  # sparse bins: structured-light depth, 540x960


def sparse_bin_frames(n: int, seed: int = 0, valid_share: float = 0.27) -> list[Frame]:
    """n synthetic 540x960 bin frames seen by the structured-light sensor (a dot pattern, `valid_share`)."""
    from synth import World
    from synth.video import iter_video_frames

    frames: list[Frame] = []
    world, v = World(seed=0), 0
    while len(frames) < n:
        k, _, it = iter_video_frames(split="test", num_objects=6, num_frames=min(3, n - len(frames)),
                                     seed=seed + 7000 + v, world=world, layout="bin",
                                     sensor="structured_light", valid_share=valid_share)  # fmt: skip
        for f in it:
            frames.append(_frame(f.color, f.depth, k.fx, k.fy, k.cx, k.cy, f"bin{v}", len(frames)))
        v += 1
    return frames


def synthetic_frames(n: int, seed: int = 0) -> tuple[list[Frame], str]:
    """n synthetic 540x960 frames (several videos), and where they came from."""
    try:
        from common.dataset import VideoReader, frame_from_video
        from synth import generate_video

        frames: list[Frame] = []
        with tempfile.TemporaryDirectory() as tmp:
            v = 0
            while len(frames) < n:
                vdir = generate_video(
                    Path(tmp) / f"v{v}",
                    split="test",
                    num_frames=min(4, n - len(frames)),
                    seed=seed + v,
                    num_objects=6,
                )
                rd = VideoReader(vdir)
                frames += [frame_from_video(rd, i, f"v{v}")[0] for i in range(len(rd))]
                v += 1
        return frames[:n], "synth"
    except Exception as e:  # noqa: BLE001 - the bench must run without the synthetic world
        from synth.testscenes import render, tabletop_scene

        frames = [render(tabletop_scene(6, seed + i), noise_m=0.001, seed=i, seq=i)[0] for i in range(n)]
        return frames, f"testscenes (synth failed: {type(e).__name__}: {e})"


def _frame(
    color_rgb: np.ndarray, depth: np.ndarray, fx: float, fy: float, cx: float, cy: float, name: str, seq: int
) -> Frame:
    h, w = depth.shape
    return Frame(
        camera_id="bench",
        seq=seq,
        intrinsics=CameraIntrinsics(width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy),
        color=color_rgb,
        depth=depth,
        video=name,
        source=name,
    )


def real_frames(root: Path = SHARED_DATA) -> dict[str, list[Frame]]:
    """The shared real frames: {'d435 (540x960)': [...], 'realsense (480x640)': [...]} (absent folders skipped)."""
    out: dict[str, list[Frame]] = {}
    rs = root / "realsense-tabletop"
    if (rs / "camera_params.json").exists():
        k = json.loads((rs / "camera_params.json").read_text())
        frames = []
        for i, cpath in enumerate(sorted(rs.glob("*-color.png"))):
            color = cv2.imread(str(cpath), cv2.IMREAD_COLOR)
            depth = cv2.imread(str(cpath).replace("-color.png", "-depth.png"), cv2.IMREAD_UNCHANGED)
            if color is None or depth is None:
                continue
            frames.append(
                _frame(
                    color[..., ::-1].copy(),
                    depth.astype(np.uint16),
                    k["fx"],
                    k["fy"],
                    k["x_offset"],
                    k["y_offset"],
                    "realsense-tabletop",
                    i,
                )
            )
        if frames:
            out[f"realsense {frames[0].depth.shape[0]}x{frames[0].depth.shape[1]}"] = frames
    d4 = root / "d435-transparent"
    if d4.is_dir():
        frames = []
        scale = 0.75  # 1280x720 -> 960x540, the paper's QHD
        for i, dpath in enumerate(sorted(d4.glob("*-depth-mm.png"))):
            color = cv2.imread(str(dpath).replace("-depth-mm.png", "-rgb.jpg"), cv2.IMREAD_COLOR)
            depth = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
            if color is None or depth is None:
                continue
            color = cv2.resize(color, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (color.shape[1], color.shape[0]), interpolation=cv2.INTER_NEAREST)
            frames.append(
                _frame(
                    color[..., ::-1].copy(),
                    depth.astype(np.uint16),
                    921 * scale,
                    921 * scale,
                    642 * scale,
                    359 * scale,
                    "d435-transparent",
                    i,
                )
            )
        if frames:
            out[f"d435 {frames[0].depth.shape[0]}x{frames[0].depth.shape[1]}"] = frames
    return out


def rescale(frame: Frame, factor: float) -> Frame:
    if factor == 1.0:
        return frame
    k = frame.intrinsics
    w, h = int(round(k.width * factor)), int(round(k.height * factor))
    color = cv2.resize(frame.color, (w, h), interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)
    depth = cv2.resize(frame.depth, (w, h), interpolation=cv2.INTER_NEAREST)
    intr = CameraIntrinsics(
        width=w, height=h, fx=k.fx * factor, fy=k.fy * factor, cx=k.cx * factor, cy=k.cy * factor
    )
    return frame.model_copy(update={"color": color, "depth": depth, "intrinsics": intr})


def time_method(frames: list[Frame], cfg: SegmenterConfig, repeats: int = 1) -> dict[str, Any]:
    seg = Segmenter(cfg)
    seg.process(frames[0])  # warm-up (imports, caches)
    per_stage: dict[str, list[float]] = {}
    counts, statuses, cpu = [], {}, []
    for _ in range(repeats):
        for f in frames:
            t0 = time.process_time()
            ps = seg.process(f)
            cpu.append((time.process_time() - t0) * 1000.0)
            statuses[ps.status] = statuses.get(ps.status, 0) + 1
            counts.append(len(ps.proposals))
            for k, v in ps.timings_ms.items():
                per_stage.setdefault(k, []).append(v)
    tot = np.asarray(per_stage.get("total", [0.0]))
    return {
        "frames": len(tot),
        "median_ms": float(np.median(tot)),
        "p90_ms": float(np.percentile(tot, 90)),
        "cpu_median_ms": float(np.median(cpu)),
        "cpu_p90_ms": float(np.percentile(cpu, 90)),
        "proposals_mean": float(np.mean(counts)) if counts else 0.0,
        "status": statuses,
        "stages": {
            k: {"median_ms": round(float(np.median(v)), 3), "p90_ms": round(float(np.percentile(v, 90)), 3)}
            for k, v in per_stage.items()
            if k != "total"
        },
    }


def run_segmenter_bench(quick: bool = False, frames: int | None = None, repeats: int | None = None) -> dict:
    load_before = [round(x, 2) for x in os.getloadavg()]
    n = frames or (3 if quick else 12)
    reps = repeats or (1 if quick else 3)
    synth, synth_source = synthetic_frames(n)
    real = real_frames()
    budget = 60000.0  # the bench measures; it must not time out
    default = SegmenterConfig(time_budget_ms=budget)
    methods = {
        "refined": default,
        "paper": SegmenterConfig(method="paper", time_budget_ms=budget),
        "dbscan": SegmenterConfig(method="dbscan", time_budget_ms=budget),
    }
    rows: list[dict] = []
    stage_rows: list[dict] = []
    results: dict[str, dict] = {}

    def record(dataset: str, res: str, method: str, r: dict) -> None:
        results[f"{dataset}/{res}/{method}"] = r
        rows.append(
            {
                "frames": dataset,
                "size": res,
                "method": method,
                "n": r["frames"],
                "median ms": r["median_ms"],
                "p90 ms": r["p90_ms"],
                "cpu median ms": r["cpu_median_ms"],
                "cpu p90 ms": r["cpu_p90_ms"],
                "proposals": r["proposals_mean"],
            }
        )
        for st, v in r["stages"].items():
            stage_rows.append({"frames": dataset, "size": res, "method": method, "stage": st, **v})

    for name, cfg in methods.items():
        r = time_method(synth, cfg, reps if name != "dbscan" else 1)
        record("synthetic", "540x960", name, r)
    for factor in (0.5, 1.5):
        scaled = [rescale(f, factor) for f in synth]
        size = f"{scaled[0].depth.shape[0]}x{scaled[0].depth.shape[1]}"
        for name in ("refined", "dbscan"):
            if quick and name == "dbscan":
                continue
            r = time_method(scaled, methods[name], reps if name != "dbscan" else 1)
            record("synthetic", size, name, r)
    sparse = sparse_bin_frames(n)
    for name in ("refined", "dbscan"):
        record(
            "sparse bin", "540x960", name, time_method(sparse, methods[name], reps if name != "dbscan" else 1)
        )
    for label, fr in real.items():
        kind, size = label.split(" ")
        for name, cfg in methods.items():
            r = time_method(fr, cfg, reps if name != "dbscan" else 1)
            record(f"real {kind}", size, name, r)

    def ratio(dataset: str, size: str) -> float | None:
        a, b = results.get(f"{dataset}/{size}/dbscan"), results.get(f"{dataset}/{size}/refined")
        return round(a["median_ms"] / b["median_ms"], 2) if a and b and b["median_ms"] > 0 else None

    ratios = {
        key.rsplit("/", 1)[0]: ratio(*key.split("/")[:2]) for key in results if key.endswith("/refined")
    }
    main = results["synthetic/540x960/refined"]
    sparse_main = results["sparse bin/540x960/refined"]
    return {
        "rows": rows,
        "stages": stage_rows,
        "dbscan_over_refined": {k: v for k, v in ratios.items() if v is not None},
        "synthetic_source": synth_source,
        "real_sets": {k: len(v) for k, v in real.items()},
        "target_median_ms": TARGET_MEDIAN_MS,
        "target_p90_ms": TARGET_P90_MS,
        "target_ratio": TARGET_RATIO,
        "refined_median_ms_540x960": main["median_ms"],
        "refined_p90_ms_540x960": main["p90_ms"],
        "refined_cpu_median_ms_540x960": main["cpu_median_ms"],
        "meets_median_target": main["median_ms"] <= TARGET_MEDIAN_MS,
        "meets_p90_target": main["p90_ms"] <= TARGET_P90_MS,
        "meets_ratio_target": (ratios.get("synthetic/540x960") or 0) >= TARGET_RATIO,
        "sparse_bin_median_ms": sparse_main["median_ms"],
        "sparse_bin_cpu_median_ms": sparse_main["cpu_median_ms"],
        "meets_sparse_median_target": sparse_main["median_ms"] <= TARGET_SPARSE_MEDIAN_MS,
        "load_average": [round(x, 2) for x in os.getloadavg()],  # 1, 5, 15 min, after the run
        "load_average_before": load_before,
        "settings": {
            "frames": n,
            "repeats": reps,
            "cell_size_m": default.cell_size_m,
            "distance_threshold_m": default.distance_threshold_m,
            "normal_angle_deg": default.normal_angle_deg,
            "intensity_threshold": default.intensity_threshold,
            "dbscan_voxel_m": default.dbscan_voxel_m,
        },
    }
