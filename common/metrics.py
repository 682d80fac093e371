"""Evaluation metrics for segmentation and semantic maps (numpy + scipy; every function takes label images).

Two families, both class-agnostic (segmentation) and per category (recognised semantic maps):

- The paper's protocol: instance-wise precision / recall / F, where a prediction is a true positive when its
  IoU with a ground-truth object exceeds 0.5 (one-to-one matching), and pixel-wise precision / recall / F
  over pixels. Counts are summed over frames (micro average) before dividing.
- The unseen-object-segmentation protocol (UOIS-Net, UCN, MSMFormer on OCID / OSD): per image, Hungarian
  matching of ground-truth and predicted objects maximising pair F; overlap P/R/F from the matched pixel
  intersections; boundary P/R/F from 1-pixel boundary maps dilated by a disk of radius
  ceil(0.003 x image diagonal); %75 = share of ground-truth objects whose matched pair F exceeds 0.75.
  Per-image values are averaged over images. Empty cases: no prediction but objects P=1, R=0, F=0;
  predictions but no objects P=0, R=1, F=0; neither: all 1.

Label images: (H, W) integer arrays, 0 = background, any positive id = one object (ids need not be
contiguous). Category maps: (H, W) integer category ids, 0 = background.

Longer than 500 lines because the per-category segmentation view (`category_segmentation_counts`: how each
unmatched object was lost, missed / split / merged) runs on this module's matching (`_compact`,
`_iou_assignment`, `_pair_f_assignment`); a module of its own would have to export those private helpers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from common.categories import category_id
from common.masks import rle_decode
from common.messages import ProposalSet

UOIS_BOUNDARY_TH = 0.003
UOIS_CONFIDENT_F = 0.75
INSTANCE_IOU = 0.5


def _f(p: float, r: float) -> float:
    return 0.0 if p + r <= 0 else 2 * p * r / (p + r)


@dataclass
class PRF:
    """Precision / recall / F from counts, with the empty-case conventions above."""

    tp: float = 0.0
    num_pred: float = 0.0
    num_gt: float = 0.0

    @property
    def precision(self) -> float:
        if self.num_pred == 0:
            return 1.0  # nothing predicted, nothing wrong
        return self.tp / self.num_pred

    @property
    def recall(self) -> float:
        if self.num_gt == 0:
            return 1.0
        return self.tp / self.num_gt

    @property
    def f(self) -> float:
        if self.num_pred == 0 and self.num_gt == 0:
            return 1.0
        return _f(self.precision, self.recall) if self.tp > 0 else 0.0

    def __iadd__(self, other: PRF) -> PRF:
        self.tp += other.tp
        self.num_pred += other.num_pred
        self.num_gt += other.num_gt
        return self

    def as_dict(self) -> dict:
        return {
            "precision": self.precision,
            "recall": self.recall,
            "f": self.f,
            "tp": self.tp,
            "num_pred": self.num_pred,
            "num_gt": self.num_gt,
        }


def _check_pair(gt: np.ndarray, pred: np.ndarray, what: str = "labels") -> None:
    if gt.shape != pred.shape or gt.ndim != 2:
        raise ValueError(
            f"{what}: ground truth {gt.shape} and prediction {pred.shape} must be equal 2-D shapes"
        )


def _compact(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map object ids to 1..n (0 stays background); returns (compact labels, original ids)."""
    lab = np.asarray(labels)
    if lab.dtype.kind not in "iub":
        raise ValueError(f"labels: expected an integer label image, got {lab.dtype}")
    lab = lab.astype(np.int64, copy=False)
    if lab.size and lab.min() < 0:
        raise ValueError(f"labels: negative id {int(lab.min())}")
    top = int(lab.max()) if lab.size else 0
    if top < 4 * lab.size:
        present = np.bincount(lab.ravel(), minlength=top + 1) > 0
        present[0] = False
        ids = np.flatnonzero(present)
        lut = np.zeros(top + 1, np.int64)
        lut[ids] = np.arange(1, len(ids) + 1)
        return lut[lab], ids
    ids, inv = np.unique(lab, return_inverse=True)
    if ids[0] == 0:
        return inv.reshape(lab.shape), ids[1:]
    return inv.reshape(lab.shape) + 1, ids


def overlap_table(
    gt: np.ndarray, pred: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel intersections of every (gt object, pred object) pair in one bincount.

    Returns (inter (G, P), gt_area (G,), pred_area (P,), gt_ids, pred_ids).
    """
    _check_pair(gt, pred)
    g, gids = _compact(gt)
    p, pids = _compact(pred)
    ng, npr = len(gids), len(pids)
    joint = np.bincount((g * (npr + 1) + p).ravel(), minlength=(ng + 1) * (npr + 1)).reshape(ng + 1, npr + 1)
    inter = joint[1:, 1:]
    return inter, joint[1:, :].sum(1), joint[:, 1:].sum(0), gids, pids


def match_instances(
    gt: np.ndarray, pred: np.ndarray, iou_threshold: float = INSTANCE_IOU
) -> list[tuple[int, int, float]]:
    """One-to-one matches (gt id, pred id, IoU) with IoU > threshold (Hungarian on IoU)."""
    inter, ga, pa, gids, pids = overlap_table(gt, pred)
    return [(int(gids[r]), int(pids[c]), v) for r, c, v in _iou_assignment(inter, ga, pa, iou_threshold)]


def _iou_assignment(
    inter: np.ndarray, ga: np.ndarray, pa: np.ndarray, iou_threshold: float
) -> list[tuple[int, int, float]]:
    """(gt row, pred column, IoU) of the one-to-one Hungarian matching on IoU, kept above the threshold."""
    if inter.size == 0:
        return []
    union = ga[:, None] + pa[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    rows, cols = linear_sum_assignment(iou, maximize=True)
    return [
        (int(r), int(c), float(iou[r, c]))
        for r, c in zip(rows, cols, strict=False)
        if iou[r, c] > iou_threshold
    ]


def _pair_f_assignment(
    inter: np.ndarray, ga: np.ndarray, pa: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """UOIS matching: (pair F matrix, gt rows, pred columns) of the Hungarian matching maximising pair F."""
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = inter / pa[None, :]
        rec = inter / ga[:, None]
        fm = np.nan_to_num(2 * prec * rec / (prec + rec))
    rows, cols = linear_sum_assignment(fm, maximize=True)
    return fm, rows, cols


def instance_prf(gt: np.ndarray, pred: np.ndarray, iou_threshold: float = INSTANCE_IOU) -> PRF:
    """The paper's instance-wise counts for one frame (class-agnostic)."""
    _, ga, pa, _, _ = overlap_table(gt, pred)
    return PRF(len(match_instances(gt, pred, iou_threshold)), len(pa), len(ga))


def pixel_prf(gt: np.ndarray, pred: np.ndarray) -> PRF:
    """Class-agnostic pixel-wise counts: object pixels predicted as object pixels."""
    _check_pair(gt, pred)
    g, p = np.asarray(gt) > 0, np.asarray(pred) > 0
    return PRF(float(np.count_nonzero(g & p)), float(np.count_nonzero(p)), float(np.count_nonzero(g)))


# ---------------------------------------------------------------------------------------------------------
# UOIS overlap and boundary measures


def seg2bmap(seg: np.ndarray) -> np.ndarray:
    """1-pixel boundary map: a pixel differing from its right, lower or lower-right neighbour (DAVIS)."""
    seg = np.asarray(seg, bool)
    e = np.zeros_like(seg)
    s = np.zeros_like(seg)
    se = np.zeros_like(seg)
    e[:, :-1] = seg[:, 1:]
    s[:-1, :] = seg[1:, :]
    se[:-1, :-1] = seg[1:, 1:]
    b = (seg ^ e) | (seg ^ s) | (seg ^ se)
    b[-1, :] = seg[-1, :] ^ e[-1, :]
    b[:, -1] = seg[:, -1] ^ s[:, -1]
    b[-1, -1] = False
    return b


def disk(radius: int) -> np.ndarray:
    r = int(radius)
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return (x * x + y * y <= r * r).astype(np.uint8)


def boundary_radius(shape: tuple[int, int], bound_th: float = UOIS_BOUNDARY_TH) -> int:
    return int(bound_th if bound_th >= 1 else np.ceil(bound_th * np.hypot(shape[0], shape[1])))


def _window(masks: list[np.ndarray], pad: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """A window around the masks, padded so that boundaries and dilations inside it equal the full image's."""
    ys, xs = [], []
    for m in masks:
        rows = np.flatnonzero(m.any(1))
        cols = np.flatnonzero(m.any(0))
        if len(rows):
            ys += [rows[0], rows[-1]]
            xs += [cols[0], cols[-1]]
    if not ys:
        return slice(0, 0), slice(0, 0)
    h, w = shape
    return (
        slice(max(min(ys) - pad, 0), min(max(ys) + pad + 1, h)),
        slice(max(min(xs) - pad, 0), min(max(xs) + pad + 1, w)),
    )


def boundary_overlap(pred_mask: np.ndarray, gt_mask: np.ndarray, radius: int) -> tuple[int, int]:
    """(precision hits, recall hits): predicted boundary pixels near the gt boundary and vice versa."""
    fb, gb = seg2bmap(pred_mask), seg2bmap(gt_mask)
    k = disk(radius)
    gd = cv2.dilate(gb.astype(np.uint8), k).astype(bool)
    fd = cv2.dilate(fb.astype(np.uint8), k).astype(bool)
    return int(np.count_nonzero(fb & gd)), int(np.count_nonzero(gb & fd))


def uois_metrics(gt: np.ndarray, pred: np.ndarray, confident_f: float = UOIS_CONFIDENT_F) -> dict:
    """Overlap and boundary P/R/F and %75 for one image, as UOIS-Net's `multilabel_metrics`."""
    inter, ga, pa, gids, pids = overlap_table(gt, pred)
    ng, npr = len(gids), len(pids)
    base = {"num_pred": npr, "num_gt": ng}
    if npr == 0 and ng > 0:
        return base | _uois_values(1.0, 0.0, 1.0, 0.0, 0, ng)
    if npr > 0 and ng == 0:
        return base | _uois_values(0.0, 1.0, 0.0, 1.0, 0, 0) | {"confident_share": 0.0}
    if npr == 0 and ng == 0:
        return base | _uois_values(1.0, 1.0, 1.0, 1.0, 0, 0) | {"confident_share": 1.0}
    fm, rows, cols = _pair_f_assignment(inter, ga, pa)
    confident = int(np.count_nonzero(fm[rows, cols] > confident_f))
    tp = float(inter[rows, cols].sum())
    p_ov, r_ov = tp / pa.sum(), tp / ga.sum()

    radius = boundary_radius(gt.shape)
    pad = radius + 2
    gt_arr, pred_arr = np.asarray(gt), np.asarray(pred)
    bp_hits = br_hits = 0
    bp_den = br_den = 0
    for pid in pids:
        pm = pred_arr == pid
        win = _window([pm], pad, pm.shape)
        bp_den += int(np.count_nonzero(seg2bmap(pm[win])))
    for gid in gids:
        gm = gt_arr == gid
        win = _window([gm], pad, gm.shape)
        br_den += int(np.count_nonzero(seg2bmap(gm[win])))
    for r, c in zip(rows, cols, strict=False):
        gm, pm = gt_arr == gids[r], pred_arr == pids[c]
        win = _window([gm, pm], pad, gm.shape)
        a, b = boundary_overlap(pm[win], gm[win], radius)
        bp_hits += a
        br_hits += b
    p_b = bp_hits / bp_den if bp_den else 0.0
    r_b = br_hits / br_den if br_den else 0.0
    return base | _uois_values(p_ov, r_ov, p_b, r_b, confident, ng)


def _uois_values(p_ov: float, r_ov: float, p_b: float, r_b: float, confident: int, ng: int) -> dict:
    return {
        "overlap_precision": float(p_ov),
        "overlap_recall": float(r_ov),
        "overlap_f": float(_f(p_ov, r_ov)),
        "boundary_precision": float(p_b),
        "boundary_recall": float(r_b),
        "boundary_f": float(_f(p_b, r_b)),
        "confident": confident,
        "confident_share": confident / ng if ng else 1.0,
    }


UOIS_KEYS = (
    "overlap_precision",
    "overlap_recall",
    "overlap_f",
    "boundary_precision",
    "boundary_recall",
    "boundary_f",
    "confident_share",
)


@dataclass
class SegmentationAccumulator:
    """Sums the paper's counts and averages the UOIS measures over the frames added."""

    iou_threshold: float = INSTANCE_IOU
    instance: PRF = field(default_factory=PRF)
    pixel: PRF = field(default_factory=PRF)
    uois_sum: dict = field(default_factory=lambda: dict.fromkeys(UOIS_KEYS, 0.0))
    frames: int = 0

    def add(self, gt: np.ndarray, pred: np.ndarray) -> dict:
        inst = instance_prf(gt, pred, self.iou_threshold)
        pix = pixel_prf(gt, pred)
        u = uois_metrics(gt, pred)
        self.instance += inst
        self.pixel += pix
        for k in UOIS_KEYS:
            self.uois_sum[k] += u[k]
        self.frames += 1
        return {"instance": inst.as_dict(), "pixel": pix.as_dict(), "uois": u}

    def merge(self, other: SegmentationAccumulator) -> None:
        self.instance += other.instance
        self.pixel += other.pixel
        for k in UOIS_KEYS:
            self.uois_sum[k] += other.uois_sum[k]
        self.frames += other.frames

    def summary(self) -> dict:
        n = max(self.frames, 1)
        return {
            "frames": self.frames,
            "instance": self.instance.as_dict(),
            "pixel": self.pixel.as_dict(),
            "uois": {k: v / n for k, v in self.uois_sum.items()},
        }


# ---------------------------------------------------------------------------------------------------------
# per-category (semantic) versions


def instance_categories(instances: np.ndarray, categories: np.ndarray) -> dict[int, int]:
    """Majority category id of every object in an instance map (objects whose pixels are all 0 map to 0)."""
    _check_pair(instances, categories, "instances/categories")
    inst = np.asarray(instances).astype(np.int64).ravel()
    cat = np.asarray(categories).astype(np.int64).ravel()
    sel = inst > 0
    if not sel.any():
        return {}
    ids, inv = np.unique(inst[sel], return_inverse=True)
    ncat = int(cat.max()) + 1
    table = np.bincount(inv * ncat + cat[sel], minlength=len(ids) * ncat).reshape(len(ids), ncat)
    table[:, 0] = np.where(table[:, 1:].sum(1) > 0, 0, table[:, 0])
    return {int(i): int(c) for i, c in zip(ids, table.argmax(1), strict=False)}


def semantic_pixel_counts(gt_cat: np.ndarray, pred_cat: np.ndarray, num_classes: int) -> dict[int, PRF]:
    """Per category id 1..num_classes: pixels of that category predicted as it."""
    _check_pair(gt_cat, pred_cat, "category maps")
    g = np.asarray(gt_cat).astype(np.int64).ravel()
    p = np.asarray(pred_cat).astype(np.int64).ravel()
    if g.max(initial=0) > num_classes or p.max(initial=0) > num_classes:
        raise ValueError(f"category maps: ids above num_classes={num_classes}")
    k = num_classes + 1
    joint = np.bincount(g * k + p, minlength=k * k).reshape(k, k)
    return {
        c: PRF(float(joint[c, c]), float(joint[:, c].sum()), float(joint[c, :].sum())) for c in range(1, k)
    }


def semantic_instance_counts(
    gt_inst: np.ndarray,
    gt_cat: np.ndarray,
    pred_inst: np.ndarray,
    pred_classes: dict[int, int],
    num_classes: int,
    iou_threshold: float = INSTANCE_IOU,
) -> dict[int, PRF]:
    """Per category: a predicted object of class c is a true positive when it matches (IoU > threshold) a
    ground-truth object of class c. `pred_classes` maps predicted instance id -> category id (0 = none:
    the prediction is not counted for any category)."""
    gt_classes = instance_categories(gt_inst, gt_cat)
    out = {c: PRF() for c in range(1, num_classes + 1)}
    for c in gt_classes.values():
        if c in out:
            out[c].num_gt += 1
    pred_ids = np.unique(np.asarray(pred_inst))
    for pid in pred_ids[pred_ids > 0]:
        c = pred_classes.get(int(pid), 0)
        if c in out:
            out[c].num_pred += 1
    for gid, pid, _ in match_instances(gt_inst, pred_inst, iou_threshold):
        c = pred_classes.get(pid, 0)
        if c in out and gt_classes.get(gid) == c:
            out[c].tp += 1
    return out


def instances_from_semantic(pred_cat: np.ndarray) -> tuple[np.ndarray, dict[int, int]]:
    """Predicted objects from a semantic map alone: connected regions of one category (8-connected)."""
    pred = np.asarray(pred_cat)
    out = np.zeros(pred.shape, np.int32)
    classes: dict[int, int] = {}
    nxt = 1
    for c in np.unique(pred):
        if c == 0:
            continue
        n, lab = cv2.connectedComponents((pred == c).astype(np.uint8), connectivity=8, ltype=cv2.CV_32S)
        sel = lab > 0
        out[sel] = lab[sel] + nxt - 1
        for k in range(n - 1):
            classes[nxt + k] = int(c)
        nxt += n - 1
    return out, classes


@dataclass
class SemanticAccumulator:
    """Per-category instance-wise and pixel-wise P/R/F summed over frames (the paper's results table)."""

    num_classes: int
    class_names: list[str] | None = None
    iou_threshold: float = INSTANCE_IOU
    instance: dict = field(default_factory=dict)
    pixel: dict = field(default_factory=dict)
    frames: int = 0

    def __post_init__(self) -> None:
        if self.num_classes < 1:
            raise ValueError(f"num_classes: must be at least 1, got {self.num_classes}")
        if self.class_names is not None and len(self.class_names) != self.num_classes:
            raise ValueError(f"class_names: {len(self.class_names)} names for num_classes={self.num_classes}")
        self.instance = {c: PRF() for c in range(1, self.num_classes + 1)}
        self.pixel = {c: PRF() for c in range(1, self.num_classes + 1)}

    def add(
        self,
        gt_inst: np.ndarray,
        gt_cat: np.ndarray,
        pred_cat: np.ndarray,
        pred_inst: np.ndarray | None = None,
        pred_classes: dict[int, int] | None = None,
    ) -> None:
        """`pred_cat`: (H, W) category ids. Objects come from `pred_inst` + `pred_classes` when given,
        else from the connected regions of `pred_cat`."""
        if pred_inst is None:
            pred_inst, pred_classes = instances_from_semantic(pred_cat)
        elif pred_classes is None:
            pred_classes = instance_categories(pred_inst, pred_cat)
        for c, v in semantic_instance_counts(
            gt_inst, gt_cat, pred_inst, pred_classes, self.num_classes, self.iou_threshold
        ).items():
            self.instance[c] += v
        for c, v in semantic_pixel_counts(gt_cat, pred_cat, self.num_classes).items():
            self.pixel[c] += v
        self.frames += 1

    def name(self, c: int) -> str:
        return self.class_names[c - 1] if self.class_names else str(c)

    def summary(self) -> dict:
        """Per category plus the mean over categories that occur (in gt or prediction) and the micro total."""
        per = {}
        for c in range(1, self.num_classes + 1):
            per[self.name(c)] = {"instance": self.instance[c].as_dict(), "pixel": self.pixel[c].as_dict()}
        present = [c for c in per.values() if c["instance"]["num_gt"] or c["instance"]["num_pred"]]
        mean = {
            kind: {
                m: float(np.mean([c[kind][m] for c in present])) if present else 0.0
                for m in ("precision", "recall", "f")
            }
            for kind in ("instance", "pixel")
        }
        tot_i, tot_p = PRF(), PRF()
        for c in range(1, self.num_classes + 1):
            tot_i += self.instance[c]
            tot_p += self.pixel[c]
        return {
            "frames": self.frames,
            "per_category": per,
            "mean": mean,
            "total": {"instance": tot_i.as_dict(), "pixel": tot_p.as_dict()},
        }


LOST_COVER = 0.5  # an unmatched object is "missed" when proposals cover less than this share of it


def category_segmentation_counts(
    gt: np.ndarray,
    gt_cat: np.ndarray,
    pred: np.ndarray,
    iou_threshold: float = INSTANCE_IOU,
    confident_f: float = UOIS_CONFIDENT_F,
) -> dict[int, dict[str, float]]:
    """Class-agnostic segmentation scored per ground-truth category (one frame), as counts to sum.

    Per category id c of the ground-truth objects (majority of `gt_cat` under each): `num_gt` objects,
    `found` of them matched at IoU > threshold (the paper's one-to-one matching), `num_pred` proposals whose
    largest overlap is a c object (proposals on background only count for no category), UOIS pixels
    (`tp_px` matched intersection by the pair-F matching, `gt_px`, `pred_px` of the proposals matched to c
    objects or, unmatched, overlapping c objects most), `confident`
    objects with matched pair F > 0.75, and how each unmatched object was lost: `missed` (proposals cover
    under half of it), `split` (together they cover half, no single one does), `merged` (one proposal covers
    half of it but is too large: joined with a neighbour or the background)."""
    inter, ga, pa, gids, pids = overlap_table(gt, pred)
    classes = instance_categories(gt, gt_cat)
    gcat = np.array([classes.get(int(g), 0) for g in gids], np.int64)
    keys = (
        "num_gt",
        "found",
        "num_pred",
        "gt_px",
        "pred_px",
        "tp_px",
        "confident",
        "missed",
        "split",
        "merged",
    )
    out = {int(c): dict.fromkeys(keys, 0.0) for c in np.unique(gcat)}
    if len(gids) == 0:
        return out
    for c in out:
        out[c]["num_gt"] = float(np.count_nonzero(gcat == c))
        out[c]["gt_px"] = float(ga[gcat == c].sum())
    found = np.zeros(len(gids), bool)
    for r, _, _ in _iou_assignment(inter, ga, pa, iou_threshold):
        found[r] = True
    if len(pids):
        # instance counts: a proposal is the category of the object it overlaps most (an IoU > 0.5 match
        # always is); pixels: of the object the pair-F matching gave it, so that tp_px <= pred_px
        pcat = np.where(inter.max(0) > 0, gcat[inter.argmax(0)], -1)
        fm, rows, cols = _pair_f_assignment(inter, ga, pa)
        pcat_px = pcat.copy()
        pcat_px[cols] = gcat[rows]
    else:
        pcat = pcat_px = np.zeros(0, np.int64)
        rows = cols = np.zeros(0, np.int64)
    cover_all = inter.sum(1) / np.maximum(ga, 1)
    cover_best = inter.max(1, initial=0) / np.maximum(ga, 1)
    for c, d in out.items():
        of_c = gcat == c
        d["found"] = float(np.count_nonzero(found & of_c))
        d["num_pred"] = float(np.count_nonzero(pcat == c))
        d["pred_px"] = float(pa[pcat_px == c].sum())
        sel = of_c[rows]
        d["tp_px"] = float(inter[rows[sel], cols[sel]].sum())
        d["confident"] = float(np.count_nonzero(fm[rows[sel], cols[sel]] > confident_f)) if len(rows) else 0.0
        lost = of_c & ~found
        d["missed"] = float(np.count_nonzero(lost & (cover_all < LOST_COVER)))
        d["split"] = float(np.count_nonzero(lost & (cover_all >= LOST_COVER) & (cover_best < LOST_COVER)))
        d["merged"] = float(np.count_nonzero(lost & (cover_best >= LOST_COVER)))
    return out


@dataclass
class CategorySegmentationAccumulator:
    """`category_segmentation_counts` summed over frames (pixels pooled over frames, not averaged per image)."""

    class_names: tuple[str, ...] | list[str] | None = None
    counts: dict = field(default_factory=dict)

    def add(self, gt: np.ndarray, gt_cat: np.ndarray, pred: np.ndarray) -> None:
        self._absorb(category_segmentation_counts(gt, gt_cat, pred))

    def merge(self, other: CategorySegmentationAccumulator) -> None:
        self._absorb(other.counts)

    def _absorb(self, counts: dict[int, dict[str, float]]) -> None:
        for c, d in counts.items():
            acc = self.counts.setdefault(c, dict.fromkeys(d, 0.0))
            for k, v in d.items():
                acc[k] += v

    def name(self, c: int) -> str:
        if c == 0:
            return "uncategorised"
        return self.class_names[c - 1] if self.class_names and c <= len(self.class_names) else str(c)

    def summary(self) -> dict:
        """Per category name: instance P/R/F, overlap P/R/F, %75 and the lost objects' counts."""
        out = {}
        for c in sorted(self.counts):
            d = self.counts[c]
            ov = PRF(d["tp_px"], d["pred_px"], d["gt_px"])
            out[self.name(c)] = {
                "objects": d["num_gt"],
                "instance": PRF(d["found"], d["num_pred"], d["num_gt"]).as_dict(),
                "overlap": {"precision": ov.precision, "recall": ov.recall, "f": ov.f},
                "confident_share": d["confident"] / d["num_gt"] if d["num_gt"] else 1.0,
                "lost": {k: d[k] for k in ("missed", "split", "merged")},
            }
        return out


def paint(
    pset: ProposalSet, classes: dict[int, str], scores: dict[int, float]
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Category map, instance map and {instance id: category id} from proposal masks and their classes."""
    h, w = pset.image_size
    cat = np.zeros((h, w), np.uint8)
    inst = np.zeros((h, w), np.int32)
    pred_classes: dict[int, int] = {}
    for p in sorted(pset.proposals, key=lambda p: scores.get(p.index, 0.0)):
        name = classes.get(p.index)
        if name is None:
            continue
        m = rle_decode(p.mask)
        cid = category_id(name)
        cat[m] = cid
        inst[m] = p.index + 1
        pred_classes[p.index + 1] = cid
    return cat, inst, pred_classes
