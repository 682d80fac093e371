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
from scipy.optimize import linear_sum_assignment

from common.masks import rle_decode
from common.messages import ProposalSet
from common.metrics import INSTANCE_IOU, PRF, SemanticAccumulator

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
    frames: int = 0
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

    def accumulator(self, class_names: list[str] | None = None) -> SemanticAccumulator:
        """The paper's counts (the sums over units) as a SemanticAccumulator, for its summary()."""
        acc = SemanticAccumulator(self.num_classes, class_names)
        inst, pix = self.instance.sum(0), self.pixel.sum(0)
        for c in range(1, self.num_classes + 1):
            acc.instance[c] = PRF(*(float(v) for v in inst[c - 1]))
            acc.pixel[c] = PRF(*(float(v) for v in pix[c - 1]))
        acc.frames = self.frames
        return acc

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
        """One frame: GT instance / category maps and the painted prediction (common.metrics.paint).

        Everything comes from two histograms over the pixels ((gt object, predicted object) and (gt object,
        gt category, predicted category)), so the counts are those of common.metrics' functions (matching:
        the same Hungarian assignment on the same IoU matrix) at a fraction of their cost."""
        C = self.num_classes
        k = C + 1
        gi, gids_all = _small_ids(gt_inst)
        pi, pids_all = _small_ids(pred_inst)
        g = _categories(gt_cat, C)
        p = _categories(pred_cat, C)
        G, P = len(gids_all), len(pids_all)
        inter_full = np.bincount(gi * P + pi, minlength=G * P).reshape(G, P)
        gpix = np.bincount((gi * k + g) * k + p, minlength=G * k * k).reshape(G, k, k)
        col_class = [0] + [pred_classes.get(int(x), 0) for x in pids_all[1:]]
        self._add_counts(video, frame, inter_full, gpix, gids_all, col_class, instance_names, iou_threshold)

    def add_painted(
        self,
        geom: FrameGeometry,
        classes: dict[int, int],
        scores: dict[int, float],
        instance_names: dict[int, str] | None = None,
        iou_threshold: float = INSTANCE_IOU,
    ) -> None:
        """One frame from its FrameGeometry and a system's {proposal index: category id} and confidences:
        the same counts as painting the masks (most confident last) and calling add_frame."""
        J = len(geom.indices)
        k = self.num_classes + 1
        cls = np.array([classes.get(i, 0) for i in geom.indices], np.int64)
        painted = cls > 0
        # painting order: ascending confidence, stable, so a later proposal wins a tie
        order = sorted(range(J), key=lambda j: scores.get(geom.indices[j], 0.0))
        pos = np.empty(J, np.int64)
        pos[order] = np.arange(J)
        cand = np.where(geom.cells & painted[None, :], pos[None, :], -1)  # (K, J)
        owner = np.where(cand.max(1, initial=-1) >= 0, cand.argmax(1) if J else 0, -1)  # (K,)
        G = len(geom.gids)
        inter_full = np.zeros((G, J + 1), np.int64)
        gpix = np.zeros((G, k, k), np.int64)
        for cell in range(geom.H.shape[0]):
            o = int(owner[cell])
            h = geom.H[cell]
            inter_full[:, o + 1] += h.sum(1)
            gpix[:, :, 0 if o < 0 else cls[o]] += h
        col_class = [0] + cls.tolist()
        self._add_counts(
            geom.video, geom.frame, inter_full, gpix, geom.gids, col_class, instance_names, iou_threshold
        )

    def _add_counts(
        self,
        video: str,
        frame: int,
        inter_full: np.ndarray,
        gpix: np.ndarray,
        gids_all: np.ndarray,
        col_class: list[int],
        instance_names: dict[int, str] | None,
        iou_threshold: float,
    ) -> None:
        """inter_full (G, P): pixels of gt object row x predicted object column (row / column 0: none);
        gpix (G, k, k): pixels per gt object row, gt category, predicted category; col_class: the class of
        each predicted object column (0: none)."""
        C = self.num_classes
        names = instance_names or {}
        G, P = inter_full.shape

        def obj_unit(row: int) -> int:
            gid = int(gids_all[row])
            return self.unit(f"{video}/{gid}", {"instance": names.get(gid, f"{video}/{gid}"), "video": video})

        bg = self.unit(f"{video}/{frame}/background", {"instance": f"{video}/background", "video": video})
        # the majority category of each ground-truth object (category 0 only if it has no object pixels)
        table = gpix.sum(2)
        table[:, 0] = np.where(table[:, 1:].sum(1) > 0, 0, table[:, 0])
        gt_class = table.argmax(1)
        g_rows = [r for r in range(1, G) if table[r].sum() > 0]
        p_cols = [c for c in range(1, P) if inter_full[:, c].sum() > 0 and col_class[c] > 0]
        inst = self._inst
        for r in g_rows:
            if 1 <= gt_class[r] <= C:
                inst[obj_unit(r)][gt_class[r] - 1, GT] += 1
        matched: dict[int, int] = {}
        if g_rows and p_cols:
            inter = inter_full[np.ix_(g_rows, p_cols)]
            ga, pa = inter_full[g_rows].sum(1), inter_full[:, p_cols].sum(0)
            union = ga[:, None] + pa[None, :] - inter
            iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
            rows, cols = linear_sum_assignment(iou, maximize=True)
            matched = {
                p_cols[c]: g_rows[r] for r, c in zip(rows, cols, strict=False) if iou[r, c] > iou_threshold
            }
        for col in p_cols:
            c = col_class[col]
            if not 1 <= c <= C:
                continue
            r = matched.get(col)
            if r is None and G > 1 and inter_full[1:, col].max() > 0:
                r = 1 + int(np.argmax(inter_full[1:, col]))  # the object it overlaps most
            u = bg if r is None else obj_unit(r)
            inst[u][c - 1, PRED] += 1
            if col in matched and gt_class[r] == c:
                inst[u][c - 1, TP] += 1
        for r in range(G):
            j = gpix[r]
            if r > 0 and not j.any():
                continue
            cnt = self._pix[bg if r == 0 else obj_unit(r)]
            cnt[:, TP] += np.diag(j)[1:]
            cnt[:, PRED] += j[:, 1:].sum(0)
            cnt[:, GT] += j[1:, :].sum(1)
        self.frames += 1


MAX_GEOMETRY_PROPOSALS = 62  # proposals per frame the int64 cover mask holds


@dataclass
class FrameGeometry:
    """What scoring a frame needs that no system's answer changes, computed once: the image split into
    *cells* (pixels covered by the same set of proposals), each cell's pixels per ground-truth object and
    category. A system's classes and confidences then decide each cell's owner (the covering proposal painted
    last) without touching the image again."""

    video: str
    frame: int
    indices: list[int]  # proposal.index of column j
    gids: np.ndarray  # (G,) gt object id per row, row 0 = background
    cells: np.ndarray  # (K, J) bool: proposal j covers cell k (cell 0: covered by none)
    H: np.ndarray  # (K, G, C + 1) pixels per cell, gt object row, gt category

    @classmethod
    def build(
        cls, pset: ProposalSet, gt_inst: np.ndarray, gt_cat: np.ndarray, num_classes: int
    ) -> FrameGeometry | None:
        """None when the frame has more proposals than the cover mask holds (score it by painting)."""
        J = len(pset.proposals)
        if J > MAX_GEOMETRY_PROPOSALS:
            return None
        k = num_classes + 1
        gi, gids = _small_ids(gt_inst)
        g = _categories(gt_cat, num_classes)
        G = len(gids)
        cover = np.zeros(gi.shape[0], np.int64)
        for j, p in enumerate(pset.proposals):
            m = rle_decode(p.mask)
            if m.shape != np.asarray(gt_inst).shape:
                raise ValueError(f"proposal {p.proposal_id}: mask {m.shape} != ground truth {gt_inst.shape}")
            cover[m.ravel()] |= np.int64(1) << np.int64(j)
        covered = np.flatnonzero(cover)
        vals, inv = np.unique(cover[covered], return_inverse=True)
        K = len(vals) + 1
        H = np.bincount(((inv + 1) * G + gi[covered]) * k + g[covered], minlength=K * G * k).reshape(K, G, k)
        H[0] = np.bincount(gi * k + g, minlength=G * k).reshape(G, k) - H[1:].sum(0)
        cells = np.zeros((K, J), bool)
        if J:
            cells[1:] = ((vals[:, None] >> np.arange(J, dtype=np.int64)[None, :]) & 1).astype(bool)
        return cls(pset.video, pset.frame_index, [p.index for p in pset.proposals], gids, cells, H)


def _categories(cat: np.ndarray, num_classes: int) -> np.ndarray:
    c = np.asarray(cat).astype(np.int64, copy=False).ravel()
    if c.size and (c.max() > num_classes or c.min() < 0):
        raise ValueError(f"category maps: ids outside [0, {num_classes}]")
    return c


def _small_ids(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat row index per pixel and the ids they stand for (row 0 = id 0, background): the ids themselves
    when they are small (synthetic and segmenter ids are), else a compaction by np.unique."""
    lab = np.asarray(labels)
    if lab.dtype.kind not in "iub":
        raise ValueError(f"labels: expected an integer label image, got {lab.dtype}")
    flat = lab.astype(np.int64, copy=False).ravel()
    if flat.size and flat.min() < 0:
        raise ValueError(f"labels: negative id {int(flat.min())}")
    top = int(flat.max(initial=0))
    if top < 4096:
        return flat, np.arange(top + 1)
    ids, inv = np.unique(np.concatenate([[0], flat]), return_inverse=True)
    return inv[1:], ids
