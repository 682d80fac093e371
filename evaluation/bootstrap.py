"""Confidence intervals for the paper's per-category scores: a percentile bootstrap over test objects.

The paper's mean instance-wise F is a function of per-category counts (true positives, predictions, ground
truth objects) summed over the test frames. Frames of one video are not independent samples (the same object
is seen in every frame), so the resampling unit is a *test object*: one physical object placed in one test
video, with all its frames. Every count is attributed to exactly one unit:

* a ground-truth object counts (num_gt, and tp when matched by a prediction of its category) for its unit;
* a prediction counts (num_pred) for the ground-truth object it matches (IoU > 0.5), else for the object it
  overlaps most, else for the frame's *background unit* (a prediction on the table or the floor);
* pixel-wise: a pixel counts for the object it belongs to in the ground truth, else for the background unit.

Summed over all units the counts equal `common.metrics.SemanticAccumulator`'s, so the bootstrap's point
estimate is the reported mean. Units can also be grouped into clusters before resampling (``clusters``): the
same procedural instance placed in several test videos forms one cluster ("bootstrap over instances"), or all
units of a video one cluster ("over videos"); fewer, larger clusters give honest, wider intervals when units
inside a cluster are alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common.metrics import INSTANCE_IOU, instance_categories, match_instances, overlap_table

N_BOOT = 2000  # bootstrap replicates: the interval's ends move by well under a point between seeds
LEVEL = 0.95
TP, PRED, GT = 0, 1, 2  # last axis of a counts array


def prf_arrays(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Precision, recall, F and 'present' of counts (..., C, 3), with common.metrics.PRF's conventions:
    nothing predicted -> P = 1, nothing to find -> R = 1, F = 0 unless tp > 0; present = gt or pred > 0."""
    tp, pr, gt = counts[..., TP], counts[..., PRED], counts[..., GT]
    with np.errstate(invalid="ignore", divide="ignore"):
        p = np.where(pr > 0, tp / np.where(pr > 0, pr, 1), 1.0)
        r = np.where(gt > 0, tp / np.where(gt > 0, gt, 1), 1.0)
        f = np.where(tp > 0, 2 * p * r / np.where(p + r > 0, p + r, 1), 0.0)
    present = (gt > 0) | (pr > 0)
    return p, r, f, present


def mean_over_present(values: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Mean over the category axis (last) of the categories present; 0 where none is (as the accumulator)."""
    n = present.sum(-1)
    s = np.where(present, values, 0.0).sum(-1)
    return np.where(n > 0, s / np.maximum(n, 1), 0.0)


def mean_scores(counts: np.ndarray) -> dict[str, float]:
    """Mean precision / recall / F over present categories of summed counts (C, 3)."""
    p, r, f, present = prf_arrays(np.asarray(counts, np.float64))
    return {k: float(mean_over_present(v, present)) for k, v in (("precision", p), ("recall", r), ("f", f))}


def group_units(counts: np.ndarray, clusters: Sequence[str] | None) -> np.ndarray:
    """Sum unit counts (U, C, 3) within clusters (one label per unit); None keeps every unit on its own."""
    if clusters is None:
        return np.asarray(counts, np.float64)
    if len(clusters) != len(counts):
        raise ValueError(f"clusters: {len(clusters)} labels for {len(counts)} units")
    names, inv = np.unique(np.asarray(clusters, dtype=object).astype(str), return_inverse=True)
    out = np.zeros((len(names),) + counts.shape[1:], np.float64)
    np.add.at(out, inv, counts)
    return out


def bootstrap_means(
    counts: np.ndarray, n_boot: int = N_BOOT, seed: int = 0, clusters: Sequence[str] | None = None
) -> dict[str, np.ndarray]:
    """Replicates (n_boot,) of mean precision / recall / F: units (or clusters) drawn with replacement."""
    units = group_units(np.asarray(counts, np.float64), clusters)
    n = len(units)
    if n == 0:
        raise ValueError("counts: no units to resample")
    rng = np.random.default_rng(seed)
    weights = np.zeros((n_boot, n))
    draws = rng.integers(0, n, size=(n_boot, n))
    np.add.at(weights, (np.repeat(np.arange(n_boot), n), draws.ravel()), 1.0)
    summed = (weights @ units.reshape(n, -1)).reshape((n_boot,) + units.shape[1:])
    p, r, f, present = prf_arrays(summed)
    return {k: mean_over_present(v, present) for k, v in (("precision", p), ("recall", r), ("f", f))}


def percentile_interval(replicates: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    if not 0 < level < 1:
        raise ValueError(f"level: must be in (0, 1), got {level}")
    a = (1 - level) / 2
    lo, hi = np.quantile(np.asarray(replicates, np.float64), [a, 1 - a])
    return float(lo), float(hi)


def bootstrap_ci(
    counts: np.ndarray,
    n_boot: int = N_BOOT,
    level: float = LEVEL,
    seed: int = 0,
    clusters: Sequence[str] | None = None,
) -> dict[str, list[float]]:
    """Percentile intervals {precision, recall, f: [lo, hi]} of the mean over categories."""
    reps = bootstrap_means(counts, n_boot, seed, clusters)
    return {k: list(percentile_interval(v, level)) for k, v in reps.items()}


# ---------------------------------------------------------------------------------------------------------
# attributing one frame's counts to test objects


@dataclass
class UnitCounts:
    """Per-unit instance-wise and pixel-wise counts (U, C, 3) of one system over a test set."""

    num_classes: int
    keys: list[str] = field(default_factory=list)
    clusters: dict[str, list[str]] = field(default_factory=dict)  # grouping name -> label per unit
    _index: dict[str, int] = field(default_factory=dict)
    _inst: list[np.ndarray] = field(default_factory=list)
    _pix: list[np.ndarray] = field(default_factory=list)

    def unit(self, key: str, clusters: dict[str, str]) -> int:
        i = self._index.get(key)
        if i is None:
            i = self._index[key] = len(self.keys)
            self.keys.append(key)
            for name, label in clusters.items():
                self.clusters.setdefault(name, []).append(label)
            self._inst.append(np.zeros((self.num_classes, 3)))
            self._pix.append(np.zeros((self.num_classes, 3)))
        return i

    @property
    def instance(self) -> np.ndarray:
        return np.stack(self._inst) if self._inst else np.zeros((0, self.num_classes, 3))

    @property
    def pixel(self) -> np.ndarray:
        return np.stack(self._pix) if self._pix else np.zeros((0, self.num_classes, 3))

    @property
    def objects(self) -> int:
        """Units that hold a ground-truth object (not background units)."""
        return int((self.instance[..., GT].sum(-1) > 0).sum()) if self.keys else 0

    def add_frame(
        self,
        video: str,
        frame: int,
        gt_inst: np.ndarray,
        gt_cat: np.ndarray,
        pred_inst: np.ndarray,
        pred_cat: np.ndarray,
        pred_classes: dict[int, int],
        instance_names: dict[int, str] | None = None,
        iou_threshold: float = INSTANCE_IOU,
    ) -> None:
        """One frame: GT instance / category maps and the painted prediction (common.metrics.paint)."""
        C = self.num_classes
        names = instance_names or {}
        gt_classes = instance_categories(gt_inst, gt_cat)

        def obj_unit(gid: int) -> int:
            phys = names.get(gid, f"{video}/{gid}")
            return self.unit(f"{video}/{gid}", {"instance": phys, "video": video})

        bg = self.unit(f"{video}/{frame}/background", {"instance": f"{video}/background", "video": video})
        inst = self._inst
        for gid, c in gt_classes.items():
            if 1 <= c <= C:
                inst[obj_unit(gid)][c - 1, GT] += 1
        inter, _, _, gids, pids = overlap_table(gt_inst, pred_inst)
        matched = {pid: gid for gid, pid, _ in match_instances(gt_inst, pred_inst, iou_threshold)}
        for j, pid in enumerate(pids.tolist()):
            c = pred_classes.get(int(pid), 0)
            if not 1 <= c <= C:
                continue
            gid = matched.get(pid)
            if gid is None and inter.shape[0] and inter[:, j].max() > 0:
                gid = int(gids[int(np.argmax(inter[:, j]))])
            u = bg if gid is None else obj_unit(gid)
            inst[u][c - 1, PRED] += 1
            if pid in matched and gt_classes.get(gid) == c:
                inst[u][c - 1, TP] += 1
        # pixels: joint histogram over (gt object, gt category, predicted category)
        gi = np.asarray(gt_inst).astype(np.int64).ravel()
        ids, comp = np.unique(gi, return_inverse=True)
        k = C + 1
        g = np.asarray(gt_cat).astype(np.int64).ravel()
        p = np.asarray(pred_cat).astype(np.int64).ravel()
        joint = np.bincount((comp * k + g) * k + p, minlength=len(ids) * k * k).reshape(len(ids), k, k)
        for row, gid in enumerate(ids.tolist()):
            u = bg if gid == 0 else obj_unit(int(gid))
            j = joint[row]
            cnt = self._pix[u]
            cnt[:, TP] += np.diag(j)[1:]
            cnt[:, PRED] += j[:, 1:].sum(0)
            cnt[:, GT] += j[1:, :].sum(1)
