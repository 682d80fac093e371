"""Small synthetic proposals for tests and benchmarks (no segmenter needed)."""

from __future__ import annotations

from typing import Any

import numpy as np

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
