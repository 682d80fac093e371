"""Small fake proposals and features for tests, the kill -9 check and quick demos (no segmenter, no recognizer).

Each fake proposal belongs to a category; its crops are a category-specific colour and depth level plus
noise, and `fake_feature_fn` projects them with fixed random matrices to two small blocks (default 2 x 64-d),
so proposals of one category cluster in feature space and a GPC can learn them from a few labels.
"""

from __future__ import annotations

import numpy as np

from common.categories import CATEGORIES
from common.masks import rle_encode
from common.messages import Proposal, ProposalSet
from services.labeler.features import FeatureFn, static_feature_fn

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


def fake_feature_fn(dim: int = 64, version: str = "fake-v1", seed: int = 7, crop: int = CROP) -> FeatureFn:
    rng = np.random.default_rng(seed)
    W_rgb = rng.normal(0, 1.0 / np.sqrt(crop * crop * 3), (crop * crop * 3, dim)).astype(np.float32)
    W_d = rng.normal(0, 1.0 / np.sqrt(crop * crop), (crop * crop, dim)).astype(np.float32)

    def fn(rgb: np.ndarray, depth: np.ndarray, depth_scale: float) -> np.ndarray:
        r = rgb.reshape(len(rgb), -1).astype(np.float32) / 255.0
        d = depth.reshape(len(depth), -1).astype(np.float32) * depth_scale
        return np.concatenate([np.tanh(r @ W_rgb), np.tanh(d @ W_d)], axis=1).astype(np.float16)

    return static_feature_fn(fn, version, (dim, dim))


def fake_labeler(root, sets: int = 12, per_set: int = 5, video_of=lambda seq: "vid0"):
    """A Labeler on `root` that ingested `sets` fake proposal sets; returns (labeler, true class per id)."""
    from services.labeler.core import Labeler, LabelerSettings

    lab = Labeler(root, LabelerSettings(gpc_max_iter=5, durability="normal"), feature_fn=fake_feature_fn())
    truth: dict[str, str] = {}
    for s in range(sets):
        pset, tr = fake_proposal_set(s, n=per_set, video=video_of(s))
        lab.ingest(pset)
        truth.update({p.proposal_id: c for p, c in zip(pset.proposals, tr, strict=True)})
    return lab, truth


def label_per_class(lab, truth: dict[str, str], k: int = 2) -> list[str]:
    """What a person does: label the first k proposals of each category; returns the labelled ids."""
    manual: list[str] = []
    for pid in truth:
        if sum(truth[m] == truth[pid] for m in manual) < k:
            manual.append(pid)
    for pid in manual:
        lab.label([pid], truth[pid])
    return manual
