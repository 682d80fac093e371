"""Pictures of the synthetic world: a contact sheet of a video and a sheet of objects per category."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from common.categories import CATEGORIES
from common.dataset import VideoReader


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """uint16/float depth -> RGB (turbo); zero (no reading) is black."""
    d = depth.astype(np.float32)
    valid = d > 0
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.percentile(d[valid], 1)) if lo is None else lo
    hi = float(np.percentile(d[valid], 99)) if hi is None else hi
    n = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((n * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def colorize_ids(ids: np.ndarray) -> np.ndarray:
    """Distinct colours per id (golden-angle hues); 0 is black."""
    ids = ids.astype(np.int64)
    hue = ((ids * 0.618034) % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hue, np.full_like(hue, 200), np.full_like(hue, 230)], -1)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[ids == 0] = 0
    return rgb


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def video_contact_sheet(
    video_dir: str | Path, out_png: str | Path, *, rows: int = 4, tile_width: int = 320
) -> Path:
    """One row per sampled frame: colour | depth | instance ids | category ids."""
    r = VideoReader(video_dir)
    if len(r) == 0:
        raise ValueError(f"video_dir: {video_dir} has no frames")
    picks = np.unique(np.linspace(0, len(r) - 1, min(rows, len(r))).round().astype(int))
    names = {i["id"]: f"{i['id']}:{i['category']}" for i in r.manifest.instances}
    lines = []
    for i in picks:
        f = r[int(i)]
        lo = hi = None
        if f.instance is not None and np.any((f.instance > 0) & (f.depth > 0)):
            # colour the depth range around the objects, not the far walls
            z = f.depth[(f.instance > 0) & (f.depth > 0)].astype(np.float32)
            lo, hi = float(np.percentile(z, 1)) - 50.0, float(np.percentile(z, 99)) + 150.0
        tiles = [_label(f.color, f"frame {i}"), _label(colorize_depth(f.depth, lo, hi), "depth")]
        if f.instance is not None:
            tiles.append(_label(colorize_ids(f.instance), "instance"))
        if f.category is not None:
            tiles.append(_label(colorize_ids(f.category), "category"))
        h = int(round(f.color.shape[0] * tile_width / f.color.shape[1]))
        lines.append(
            np.concatenate(
                [cv2.resize(t, (tile_width, h), interpolation=cv2.INTER_NEAREST) for t in tiles], 1
            )
        )
    sheet = np.concatenate(lines, 0)
    legend = np.full((22, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(
        legend,
        "  ".join(names.values())[:200],
        (4, 15),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.4,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    sheet = np.concatenate([sheet, legend], 0)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), sheet[..., ::-1])
    return out


def category_sheet(
    out_png: str | Path, *, world=None, per_category: int = 6, tile: int = 160, split: str = "all"
) -> Path:
    """A grid: one row per category, one tile per instance, each object alone on the table seen from 45 deg."""
    from synth.camera import kinect_intrinsics, look_at
    from synth.objects import World
    from synth.render import SceneRenderer
    from synth.scene import build_scene

    world = world or World(0)
    K = kinect_intrinsics(tile, tile)
    rows = []
    for cat in CATEGORIES:
        tiles = []
        for spec in world.instances(cat, split)[:per_category]:
            scene = build_scene([spec], np.random.default_rng(0))
            ext = np.ptp(scene.objects[0].mesh.vertices, axis=0).max()
            c = scene.objects[0].mesh.vertices.mean(0)
            dist = max(0.25, 2.4 * ext)
            eye = c + dist * np.array([0.6, -0.45, 0.66])
            # K of a tile is wide; zoom so the object fills it
            Kz = K.__class__(K.width, K.height, K.fx * 2.2, K.fy * 2.2, K.cx, K.cy)
            img = SceneRenderer(scene, Kz, light_seed=1).render(look_at(eye, c), noise=False).color
            tiles.append(_label(img, spec.id.split("-")[-1]))
        while len(tiles) < per_category:
            tiles.append(np.zeros((tile, tile, 3), np.uint8))
        name = np.full((tile, 120, 3), 255, np.uint8)
        cv2.putText(name, cat, (4, tile // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([name, *tiles], 1))
    sheet = np.concatenate(rows, 0)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), sheet[..., ::-1])
    return out
