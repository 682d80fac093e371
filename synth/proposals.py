"""Small synthetic proposals for tests and benchmarks (no segmenter needed).

`fake_proposal_set` gives each proposal a category; its crops are a category-specific colour and depth
level plus noise, and `fake_projection` maps them with fixed random matrices to two small feature blocks,
so proposals of one category cluster in feature space and a GPC can learn them from a few labels.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from common.categories import CATEGORIES
from common.masks import rle_encode
from common.messages import Proposal, ProposalSet


def make_proposal(
    i: int,
    box: tuple[int, int, int, int],
    seed: int = 0,
    image_size: tuple[int, int] = (48, 64),
    crop: int = 32,
    **over: Any,
) -> Proposal:
    """A box-shaped proposal with random crops (depth 0.7-0.9 m) and 50 camera-frame points."""
    h, w = image_size
    rng = np.random.default_rng(seed + i)
    mask = np.zeros((h, w), bool)
    x0, y0, x1, y1 = box
    mask[y0:y1, x0:x1] = True
    fields: dict[str, Any] = dict(
        proposal_id=f"cam0/v/0/{i}",
        index=i,
        box=box,
        mask=rle_encode(mask),
        centroid=(0.0, 0.0, 0.8),
        extent=(0.1, 0.1, 0.1),
        num_points=int(mask.sum()),
        rgb_crop=rng.integers(0, 255, (crop, crop, 3), dtype=np.uint8),
        depth_crop=rng.integers(700, 900, (crop, crop)).astype(np.uint16),
        points=(rng.normal(0, 0.05, (50, 3)) + [0, 0, 0.8]).astype(np.float32),
    )
    fields.update(over)
    return Proposal(**fields)


def make_set(
    proposals: list[Proposal], seq: int = 0, pose: Any = None, image_size: tuple[int, int] = (48, 64)
) -> ProposalSet:
    return ProposalSet(
        camera_id="cam0", seq=seq, image_size=image_size, proposals=proposals, pose=pose, depth_scale=0.001
    )


def grid_set(
    num: int, image_size: tuple[int, int] = (540, 960), crop: int = 224, seq: int = 0
) -> ProposalSet:
    """`num` non-overlapping box proposals laid out on a grid over a full-size frame."""
    h, w = image_size
    cols = int(np.ceil(np.sqrt(num * w / h)))
    rows = int(np.ceil(num / cols))
    bw, bh = w // cols, h // rows
    props = []
    for i in range(num):
        r, c = divmod(i, cols)
        box = (c * bw + 4, r * bh + 4, (c + 1) * bw - 4, (r + 1) * bh - 4)
        props.append(make_proposal(i, box, seed=seq * 1000, image_size=image_size, crop=crop))
    return make_set(props, seq=seq, image_size=image_size)


CROP = 16
IMAGE = (48, 64)


def fake_proposal_set(
    seq: int,
    n: int = 4,
    camera: str = "cam0",
    video: str = "vid0",
    seed: int = 0,
    classes: tuple[str, ...] = CATEGORIES,
    crop: int = CROP,
) -> tuple[ProposalSet, list[str]]:
    """A ProposalSet of n proposals and each one's true category."""
    rng = np.random.default_rng(seed * 100_003 + seq)
    props, truth = [], []
    h, w = IMAGE
    for i in range(n):
        c = int(rng.integers(len(classes)))
        base = np.array([(37 * c) % 256, (91 * c + 40) % 256, (151 * c + 80) % 256], np.float32)
        rgb = np.clip(base + rng.normal(0, 12, (crop, crop, 3)), 0, 255).astype(np.uint8)
        depth = np.clip(500 + 60 * c + rng.normal(0, 10, (crop, crop)), 1, 65535).astype(np.uint16)
        x0, y0 = int(rng.integers(0, w - 10)), int(rng.integers(0, h - 10))
        mask = np.zeros(IMAGE, bool)
        mask[y0 : y0 + 8, x0 : x0 + 8] = True
        props.append(
            Proposal(
                proposal_id=f"{camera}/{video}/{seq}/{i}",
                index=i,
                box=(x0, y0, x0 + 8, y0 + 8),
                mask=rle_encode(mask),
                centroid=(0.0, 0.0, 0.5 + 0.06 * c),
                extent=(0.05, 0.05, 0.05),
                num_points=64,
                rgb_crop=rgb,
                depth_crop=depth,
                score=float(rng.uniform(0.5, 1.0)),
            )
        )
        truth.append(classes[c])
    pset = ProposalSet(
        camera_id=camera, seq=seq, video=video, frame_index=seq, image_size=IMAGE, proposals=props
    )
    return pset, truth


def fake_projection(
    dim: int = 64, seed: int = 7, crop: int = CROP
) -> Callable[[np.ndarray, np.ndarray, float], np.ndarray]:
    """Fixed random projections of the crops to two blocks of `dim` features (RGB, depth), as float16."""
    rng = np.random.default_rng(seed)
    W_rgb = rng.normal(0, 1.0 / np.sqrt(crop * crop * 3), (crop * crop * 3, dim)).astype(np.float32)
    W_d = rng.normal(0, 1.0 / np.sqrt(crop * crop), (crop * crop, dim)).astype(np.float32)

    def fn(rgb: np.ndarray, depth: np.ndarray, depth_scale: float) -> np.ndarray:
        r = rgb.reshape(len(rgb), -1).astype(np.float32) / 255.0
        d = depth.reshape(len(depth), -1).astype(np.float32) * depth_scale
        return np.concatenate([np.tanh(r @ W_rgb), np.tanh(d @ W_d)], axis=1).astype(np.float16)

    return fn
