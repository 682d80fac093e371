"""Scoring recognised proposals against ground truth: the paper's per-category table plus bootstrap intervals.

`SystemScorer` takes, frame by frame, a ProposalSet and a system's class (and confidence) per proposal, paints
the masks (most confident last, `common.metrics.paint`) and accumulates both the paper's counts
(`SemanticAccumulator`) and the per-test-object counts the bootstrap resamples (evaluation/bootstrap.py).
The demo, `weaksight eval semantic` and `weaksight eval curve` all score through it.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from common.categories import CATEGORIES
from common.messages import ProposalSet
from common.metrics import paint
from evaluation.bootstrap import LEVEL, N_BOOT, FrameGeometry, UnitCounts, bootstrap_ci

Predictions = dict[tuple[str, int], tuple[dict[int, str], dict[int, float]]]
GT_CACHE_FRAMES = 8
GroundTruth = Callable[[str, int], tuple[np.ndarray, np.ndarray]]


class SystemScorer:
    def __init__(self, class_names: list[str] | None = None):
        self.names = list(class_names or CATEGORIES)
        self.units = UnitCounts(len(self.names))
        self.missing = 0

    def add(
        self,
        pset: ProposalSet,
        classes: dict[int, str] | None,
        scores: dict[int, float] | None,
        gt_inst: np.ndarray,
        gt_cat: np.ndarray,
        instance_names: dict[int, str] | None = None,
        geom: FrameGeometry | None = None,
    ) -> None:
        """`classes` None: the system gave no answer for this frame (counted as predicting nothing).
        `geom`: the frame's FrameGeometry when several systems score the same frame (built here if not)."""
        if classes is None:
            self.missing += 1
        C = len(self.names)
        if geom is None:
            geom = FrameGeometry.build(pset, gt_inst, gt_cat, C)
        if geom is None:  # more proposals than the geometry holds: paint the masks
            cat, inst, pcls = paint(pset, classes or {}, scores or {})
            self.units.add_frame(
                pset.video, pset.frame_index, gt_inst, gt_cat, inst, cat, pcls, instance_names
            )
            return
        ids = {}
        for i, name in (classes or {}).items():
            if name not in self.names:
                raise ValueError(f"classes[{i}]: {name!r} is not one of {self.names}")
            ids[i] = self.names.index(name) + 1
        self.units.add_painted(geom, ids, scores or {}, instance_names)

    def summary(self, n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0) -> dict[str, Any]:
        s = self.units.accumulator(self.names).summary()  # the paper's table: sums over the test objects
        s["frames_without_result"] = self.missing
        u = self.units
        s["test_objects"] = u.objects
        s["bootstrap"] = {
            "unit": "test object (one object in one test video, all its frames)",
            "units": len(u.keys),
            "replicates": n_boot,
            "level": level,
        }
        if u.keys:
            inst, pix = u.instance, u.pixel
            s["ci95"] = {
                "instance": bootstrap_ci(inst, n_boot, level, seed),
                "pixel": bootstrap_ci(pix, n_boot, level, seed),
            }
            # the same procedural instance in several videos, resampled together: a wider, stricter interval
            s["ci95_by_instance"] = {
                "instance": bootstrap_ci(inst, n_boot, level, seed, u.clusters["instance"]),
                "distinct_instances": len(set(u.clusters["instance"])),
            }
        return s


class GroundTruthCache:
    """Ground-truth maps and instance names of test videos, read once per frame."""

    def __init__(self, videos: dict[str, Path]):
        from common.dataset import VideoReader

        self.videos = videos
        self._readers: dict[str, Any] = {}
        # a few frames only: several systems are scored in one pass over the frames, and a whole test set's
        # maps would hold hundreds of MB
        self._maps: OrderedDict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._names: dict[str, dict[int, str]] = {}
        self._reader = VideoReader

    def reader(self, video: str):
        if video not in self._readers:
            if video not in self.videos:
                raise KeyError(f"video: {video!r} is not one of the test videos")
            self._readers[video] = self._reader(self.videos[video])
        return self._readers[video]

    def __call__(self, video: str, index: int) -> tuple[np.ndarray, np.ndarray]:
        key = (video, index)
        if key in self._maps:
            self._maps.move_to_end(key)
        else:
            fr = self.reader(video)[index]
            if fr.instance is None or fr.category is None:
                raise ValueError(f"{video} frame {index}: no instance/category ground truth")
            self._maps[key] = (fr.instance, fr.category)
            while len(self._maps) > GT_CACHE_FRAMES:
                self._maps.popitem(last=False)
        return self._maps[key]

    def instance_names(self, video: str) -> dict[int, str]:
        """GT instance id -> the procedural instance it shows (same object in several videos, same name)."""
        if video not in self._names:
            man = self.reader(video).manifest
            self._names[video] = {int(i["id"]): str(i.get("instance", i["id"])) for i in man.instances}
        return self._names[video]


def score_sets(
    sets: Iterable[ProposalSet],
    preds: Predictions,
    gt: GroundTruth | GroundTruthCache,
    n_boot: int = N_BOOT,
    seed: int = 0,
) -> dict[str, Any]:
    """Score one system's predictions {(video, frame): (classes, scores)} on the given proposal sets."""
    sc = SystemScorer()
    names = gt.instance_names if isinstance(gt, GroundTruthCache) else (lambda v: None)
    for ps in sets:
        key = (ps.video, ps.frame_index)
        classes, scores = preds.get(key, (None, None))
        gi, gc = gt(ps.video, ps.frame_index)
        sc.add(ps, classes, scores, gi, gc, names(ps.video))
    return sc.summary(n_boot, seed=seed)


def headline(s: dict[str, Any]) -> dict[str, Any]:
    """Mean instance-wise F with its interval, pixel F, and the number of test objects of one summary."""
    ci = s.get("ci95", {})
    return {
        "instance_f": s["mean"]["instance"]["f"],
        "instance_f_ci95": ci.get("instance", {}).get("f"),
        "pixel_f": s["mean"]["pixel"]["f"],
        "pixel_f_ci95": ci.get("pixel", {}).get("f"),
        "test_objects": s.get("test_objects"),
    }
