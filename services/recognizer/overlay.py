"""Pictures for a person: colour frames with the semantic map blended in and class names drawn on.

`draw_overlay` renders one frame; `overlay_stream` writes the live semantic stream
of a running system, pairing each SemanticResult with its Frame by (camera, seq).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.messages import Frame, SemanticResult

# tab10, RGB: one colour per class index (repeats after ten)
PALETTE = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    np.uint8,
)
ALPHA = 0.45  # weight of the class colour over the image
UNUSABLE_RGB = (160, 160, 160)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def class_color(k: int) -> tuple[int, int, int]:
    return tuple(int(c) for c in PALETTE[k % len(PALETTE)])


def _text(img: np.ndarray, text: str, org: tuple[int, int], rgb: tuple[int, int, int], scale: float) -> None:
    """Text with a dark backing box so it reads on any background (img is BGR)."""
    (tw, th), base = cv2.getTextSize(text, FONT, scale, 1)
    x, y = org
    y = max(y, th + 2)
    cv2.rectangle(img, (x, y - th - 2), (x + tw + 2, y + base), (0, 0, 0), -1)
    cv2.putText(img, text, (x + 1, y), FONT, scale, rgb[::-1], 1, cv2.LINE_AA)


def draw_overlay(color: np.ndarray, result: SemanticResult, alpha: float = ALPHA) -> np.ndarray:
    """(H, W, 3) RGB frame + SemanticResult -> (H, W, 3) BGR image ready for cv2.imwrite."""
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"color: expected an (H, W, 3) uint8 RGB image, got {color.shape} {color.dtype}")
    img = color.astype(np.float32)
    if result.label_map is not None:
        lm = np.asarray(result.label_map)
        if lm.shape != color.shape[:2]:
            raise ValueError(f"label_map: shape {lm.shape} does not match the frame {color.shape[:2]}")
        fg = lm > 0
        colours = PALETTE[(lm.astype(np.int64) - 1) % len(PALETTE)].astype(np.float32)
        img[fg] = (1 - alpha) * img[fg] + alpha * colours[fg]
        # class borders, so neighbouring objects of one class stay apart
        edges = cv2.morphologyEx(lm, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        img[edges & fg] = colours[edges & fg]
    out = cv2.cvtColor(img.clip(0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    scale = max(0.4, min(color.shape[:2]) / 900)
    for r in result.results:
        if r.box is None:
            continue
        x0, y0, x1, y1 = r.box
        if r.usable:
            rgb = class_color(r.class_index)
            label = f"{r.class_name} {r.probability:.2f}"
        else:
            rgb = UNUSABLE_RGB
            label = f"unusable: {r.reason[:40]}"
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), rgb[::-1], 1)
        _text(out, label, (x0, y0 - 3), rgb, scale)
    head = f"{result.camera_id} seq {result.seq}  model {result.model_version}"
    if result.model_is_default:
        head += "  (DEFAULT, untrained: classes are not meaningful)"
    _text(out, head, (4, int(22 * scale / 0.5)), (255, 255, 255), scale)
    return out


def overlay_stream(
    bus: Any, camera: str, out_dir: str | Path, count: int = 10, timeout_s: float = 30.0, buffer: int = 64
) -> list[Path]:
    """Write overlays of the live semantic stream of `camera` ('*' for all) until `count` images or timeout."""
    from common.bus import Delivery

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames_sub = bus.subscribe(bus.keys.frame(camera), Frame, Delivery.LATEST, depth=buffer)
    sem_sub = bus.subscribe(bus.keys.semantic(camera), SemanticResult, Delivery.LATEST, depth=buffer)
    frames: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
    pending: list[SemanticResult] = []
    written: list[Path] = []
    deadline = time.monotonic() + timeout_s
    try:
        while len(written) < count and time.monotonic() < deadline:
            while (f := frames_sub.recv(0.0)) is not None:
                frames[(f.camera_id, f.seq)] = f.color
                while len(frames) > buffer:
                    frames.popitem(last=False)
            r = sem_sub.recv(0.1)
            if r is not None:
                pending.append(r)
            for r in list(pending):
                color = frames.get((r.camera_id, r.seq))
                if color is None:
                    continue
                pending.remove(r)
                path = out / f"{r.camera_id}_{r.seq:06d}.png"
                cv2.imwrite(str(path), draw_overlay(color, r))
                written.append(path)
            pending = pending[-buffer:]
    finally:
        frames_sub.close()
        sem_sub.close()
    return written
