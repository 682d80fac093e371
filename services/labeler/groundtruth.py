"""Known true classes of stored proposals from a video's ground-truth maps (the synthetic world, or any video
folder with ``instance/`` and ``category/`` PNGs), for the propagation precision report.

A proposal gets the category of the ground-truth instance its mask overlaps best when that overlap
(intersection over union) is at least ``min_iou`` (0.5: the paper's "overlap exceeds 50%" rule), else
``None`` (background, or a fragment no category can claim). Proposals are matched to video folders by their
``video`` field (the folder's name or its path relative to the dataset root) and ``frame_index``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from common.dataset import VideoReader, find_videos
from common.masks import rle_decode
from services.labeler.store import LabelerError, ProposalStore

MATCH_IOU = 0.5  # an instance "is" the proposal above this overlap


def _frame_truth(
    reader: VideoReader, index: int, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray] | None:
    if index < 0 or index >= len(reader):
        return None
    f = reader[index]
    if f.instance is None or f.category is None:
        return None
    inst, cat = f.instance, f.category
    if inst.shape != size:  # the bridge may have scaled the frames the proposals came from
        inst = cv2.resize(inst, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
        cat = cv2.resize(cat, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return inst, cat


def ground_truth_from_videos(
    store: ProposalStore, dataset: str | Path, min_iou: float = MATCH_IOU
) -> dict[str, str | None]:
    """{proposal_id: true class or None} for every stored proposal whose video has ground truth."""
    root = Path(dataset)
    videos = find_videos(root)
    if not videos:
        raise LabelerError(f"ground truth: no video folders under {root}")
    by_name: dict[str, Path] = {}
    for v in videos:
        by_name[v.name] = v
        by_name[str(v.relative_to(root)) if v != root else v.name] = v
    out: dict[str, str | None] = {}
    for video in store.videos():
        folder = by_name.get(video)
        if folder is None:
            continue
        reader = VideoReader(folder)
        if not reader.has_ground_truth:
            continue
        names = reader.manifest.categories or list(store.classes)
        cache: dict[int, tuple[np.ndarray, np.ndarray] | None] = {}
        for rec in store.query(video=video):
            if rec.frame_index not in cache:
                cache[rec.frame_index] = _frame_truth(reader, rec.frame_index, rec.image_size)
            truth = cache[rec.frame_index]
            if truth is None:
                continue
            inst, cat = truth
            m = rle_decode(store.mask(rec))
            ids, inter = np.unique(inst[m], return_counts=True)
            best, best_iou = None, 0.0
            for i, n in zip(ids, inter, strict=True):
                if i == 0:
                    continue
                iou = n / (m.sum() + (inst == i).sum() - n)
                if iou > best_iou:
                    best, best_iou = int(i), float(iou)
            label = None
            if best is not None and best_iou >= min_iou:
                cids, counts = np.unique(cat[m & (inst == best)], return_counts=True)
                cid = int(cids[np.argmax(counts)])
                if cid > 0:
                    name = names[cid - 1]
                    label = name if name in store.classes else None
            out[rec.proposal_id] = label
    return out
