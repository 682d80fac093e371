"""A fast offline probe of feature recipes: segment a generated dataset once, then score a checkpoint's
features in a minute instead of a whole demo.

`segment_pool` runs the segmenter core on every frame of a `generate_dataset` folder and keeps each proposal's
crops, its ground truth (majority category, clean or not, GT instance), its video and its world-frame centroid
(camera-frame centroid through the frame's pose). `probe` computes a checkpoint's [fc7_RGB, fc7_D] features
on the pool and scores, on the clean proposals of the test videos (unseen instances), the accuracy of

- ``svm``: the R-CNN-style baseline (linear SVM on the manual labels only),
- ``gpc``: the labeler's one-vs-rest EP-GPC on the manual labels (predictive argmax),
- ``knn``: 1-nearest manual label by cosine similarity of the block-normalised features,
- ``gp_labels``: GP labels at tau on the training pool as the demo makes them (precision, count).

The manual labels are drawn like the demo's human: `labels_per_category` clean training proposals per category
at random (seeded). Proposal-level accuracy on clean test objects is a proxy of instance-wise F, not the same
figure: use it to rank recipes, and the demo to report.

    python -m evaluation.feature_probe segment DATA_DIR POOL.npz
    python -m evaluation.feature_probe probe POOL.npz CHECKPOINT [--labels 5] [--seeds 0,1,2]
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.categories import CATEGORIES

OFFLINE_BUDGET_MS = 60_000.0  # offline: a frame on a loaded machine must not time out
CLEAN_IOU = 0.5  # the demo's human labels proposals that are clearly one object


@dataclass
class ProposalPool:
    """Proposals of a dataset with their crops and ground truth (arrays of length N)."""

    rgb: np.ndarray  # (N, S, S, 3) uint8
    depth: np.ndarray  # (N, S, S) uint16
    depth_scale: float
    category: np.ndarray  # (N,) int64, -1 = mostly background
    clean: np.ndarray  # (N,) bool
    instance: np.ndarray  # (N,) int64 GT instance id within its video (0 = none)
    video: np.ndarray  # (N,) str
    split: np.ndarray  # (N,) str: train / test
    frame: np.ndarray  # (N,) int64
    centroid_world: np.ndarray  # (N, 3) float32 (camera frame when the frame has no pose)
    extent: np.ndarray  # (N, 3) float32 metres
    video_category: np.ndarray  # (N,) int64: the capture category of a one-category video, else -1

    def __len__(self) -> int:
        return len(self.category)

    def save(self, path: str | Path) -> None:
        np.savez(path, **{k: v for k, v in self.__dict__.items()})

    @classmethod
    def load(cls, path: str | Path) -> ProposalPool:
        z = np.load(path, allow_pickle=False)
        d = {k: z[k] for k in z.files}
        d["depth_scale"] = float(d["depth_scale"])
        return cls(**d)

    def subset(self, idx: np.ndarray) -> ProposalPool:
        return ProposalPool(**{k: (v if k == "depth_scale" else v[idx]) for k, v in self.__dict__.items()})


def shrink_crops(rgb: np.ndarray, depth: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """One crop pair at `side` px (area-averaged colour, nearest depth: no invented depth at edges)."""
    import cv2

    if rgb.shape[0] <= side:
        return rgb, depth
    return (
        cv2.resize(rgb, (side, side), interpolation=cv2.INTER_AREA),
        cv2.resize(depth, (side, side), interpolation=cv2.INTER_NEAREST),
    )


def segment_pool(data_dir: str | Path, progress: bool = True, crop_side: int = 112) -> ProposalPool:
    """Segment every frame of a generated dataset (train/ and test/ videos) into a ProposalPool; crops are
    kept at `crop_side` px (the lite nets read 64) so a 10K-proposal pool fits in memory."""
    from common.dataset import VideoReader, find_videos, frame_from_video
    from common.masks import rle_decode
    from evaluation.truth import proposal_truth
    from services.segmenter.core import Segmenter, SegmenterConfig

    root = Path(data_dir)
    seg = Segmenter(SegmenterConfig(time_budget_ms=OFFLINE_BUDGET_MS))  # offline: no frame may time out
    cols: dict[str, list] = {k: [] for k in ProposalPool.__dataclass_fields__ if k != "depth_scale"}
    scale = 0.001
    t0 = time.perf_counter()
    for split in ("train", "test"):
        for vdir in find_videos(root / split):
            reader = VideoReader(vdir)
            cats = reader.manifest.extra.get("video_categories") or []
            vcat = CATEGORIES.index(cats[0]) if len(cats) == 1 else -1
            for i in range(len(reader)):
                frame, _ = frame_from_video(reader, i, vdir.name)
                vf = reader[i]
                ps = seg.process(frame)
                scale = ps.depth_scale
                pose = np.asarray(ps.pose, np.float64) if ps.pose is not None else np.eye(4)
                for p in ps.proposals:
                    t = proposal_truth(rle_decode(p.mask), vf.instance, vf.category)
                    c = np.asarray(p.centroid, np.float64)
                    r, d = shrink_crops(p.rgb_crop, p.depth_crop, crop_side)
                    cols["rgb"].append(r)
                    cols["depth"].append(d)
                    cols["category"].append(-1 if t.category is None else CATEGORIES.index(t.category))
                    cols["clean"].append(t.is_clean(CLEAN_IOU))
                    cols["instance"].append(t.instance_id)
                    cols["video"].append(vdir.name)
                    cols["split"].append(split)
                    cols["frame"].append(i)
                    cols["centroid_world"].append((pose[:3, :3] @ c + pose[:3, 3]).astype(np.float32))
                    cols["extent"].append(np.asarray(p.extent, np.float32))
                    cols["video_category"].append(vcat)
            if progress:
                n = len(cols["category"])
                print(
                    f"segmented {split}/{vdir.name}: {n} proposals so far, {time.perf_counter() - t0:.0f} s"
                )
    arr = {k: np.asarray(v) for k, v in cols.items()}
    return ProposalPool(depth_scale=scale, **arr)


def pick_manual(pool: ProposalPool, per_category: int, seed: int) -> np.ndarray:
    """Indices of `per_category` random clean training proposals per category (the demo's human)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(len(CATEGORIES)):
        cand = np.flatnonzero((pool.split == "train") & pool.clean & (pool.category == k))
        out.extend(rng.permutation(cand)[:per_category].tolist())
    return np.asarray(sorted(out), np.int64)


def pool_features(checkpoint: str | Path, pool: ProposalPool) -> tuple[np.ndarray, tuple[int, int]]:
    from services.recognizer.core import Recognizer, RecognizerConfig

    rec = Recognizer(RecognizerConfig(checkpoint=str(checkpoint), batch_size=64))
    x = rec.features(pool.rgb, pool.depth, pool.depth_scale).astype(np.float32)
    return x, rec.active.model.feature_dims


def _block_normalise(x: np.ndarray, dims: tuple[int, ...]) -> np.ndarray:
    out, s = np.empty_like(x), 0
    for d in dims:
        b = x[:, s : s + d]
        out[:, s : s + d] = b / (np.linalg.norm(b, axis=1, keepdims=True) + 1e-12)
        s += d
    return out / np.sqrt(len(dims))


def score_features(
    x: np.ndarray, dims: tuple[int, ...], pool: ProposalPool, manual: np.ndarray, tau: float = 0.7
) -> dict[str, Any]:
    """Accuracy of svm / gpc / knn on clean test proposals, and GP-label figures on the training pool."""
    from services.labeler.baseline import LinearSVMBaseline
    from services.labeler.core import LabelerSettings
    from services.labeler.gpc import OneVsRestGPC
    from services.labeler.propagation import propagate
    from services.labeler.propagation_run import gpc_config

    C = len(CATEGORIES)
    y = pool.category[manual]
    test = np.flatnonzero((pool.split == "test") & pool.clean)
    yt = pool.category[test]
    out: dict[str, Any] = {"n_test": int(len(test)), "n_manual": int(len(manual))}
    svm = LinearSVMBaseline(C, block_dims=dims).fit(x[manual], y)
    out["svm"] = float((svm.predict(x[test])[0] == yt).mean())
    xn = _block_normalise(x, dims)
    out["knn"] = float((y[(xn[test] @ xn[manual].T).argmax(1)] == yt).mean())
    gpc = OneVsRestGPC(C, dims, config=gpc_config(LabelerSettings(gpc_max_iter=60)))
    gpc.fit(x[manual], y, optimize=True)
    P = gpc.predict_proba(x)
    out["gpc"] = float((P[test].argmax(1) == yt).mean())
    per = np.zeros(C)
    for k in range(C):
        sel = yt == k
        per[k] = float((P[test][sel].argmax(1) == k).mean()) if sel.any() else np.nan
    out["gpc_per_category"] = {c: round(float(v), 3) for c, v in zip(CATEGORIES, per, strict=True)}
    tr = np.setdiff1d(np.flatnonzero(pool.split == "train"), manual)
    for name, allowed in (
        ("open", None),
        ("controlled", pool.video_category[tr][:, None] == np.arange(C)[None, :]),
    ):
        res = propagate(P[tr], tau=tau, allowed=allowed)
        a = res.assigned
        ok = res.labels[a] == pool.category[tr][a]
        out[f"gp_{name}_labels"] = int(a.sum())
        out[f"gp_{name}_share"] = float(a.mean())
        out[f"gp_{name}_precision"] = float(ok.mean()) if a.any() else None
    out["_P"] = P
    return out


def probe(
    pool: ProposalPool, checkpoint: str | Path, labels_per_category: int = 5, seeds: tuple[int, ...] = (0,)
) -> dict[str, Any]:
    t0 = time.perf_counter()
    x, dims = pool_features(checkpoint, pool)
    t_feat = time.perf_counter() - t0
    runs = []
    for s in seeds:
        r = score_features(x, dims, pool, pick_manual(pool, labels_per_category, s))
        r.pop("_P")
        runs.append(r)
    keys = ("svm", "knn", "gpc", "gp_open_precision", "gp_open_share", "gp_controlled_precision")
    mean = {k: float(np.mean([r[k] for r in runs if r[k] is not None])) for k in keys}
    return {"mean": mean, "runs": runs, "feature_seconds": round(t_feat, 1), "n": len(pool)}


def finetune_probe(
    pool: ProposalPool,
    checkpoint: str | Path,
    P: np.ndarray,
    manual: np.ndarray,
    preset_name: str = "cpu",
    iterations_scale: float = 1.0,
    tau: float = 0.7,
    controlled: bool = True,
    eta: float = 1.0,
    overrides: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The demo's train step offline: GP labels at tau (+ the manual ones) -> the trainer's Finetuner from
    the checkpoint -> fused-net accuracy on the clean test proposals; returns the loss curves too."""
    from dataclasses import replace

    import torch

    from common.model.checkpoint import load_checkpoint
    from services.labeler.propagation import propagate
    from services.recognizer.core import Recognizer, RecognizerConfig
    from services.trainer.finetune import CropData, Finetuner, preset, split_validation

    C = len(CATEGORIES)
    tr = np.setdiff1d(np.flatnonzero(pool.split == "train"), manual)
    allowed = (pool.video_category[tr][:, None] == np.arange(C)[None, :]) if controlled else None
    res = propagate(P[tr], tau=tau, allowed=allowed)
    gp = tr[res.assigned]
    idx = np.concatenate([manual, gp])
    labels = np.concatenate([pool.category[manual], res.labels[res.assigned]]).astype(np.int64)
    sources = ["manual"] * len(manual) + ["gp"] * len(gp)
    data = CropData(
        pool.rgb[idx],
        pool.depth[idx],
        labels,
        np.asarray([1.0 if s == "manual" else eta for s in sources], np.float32),
        sources,
        [str(i) for i in idx],
        list(CATEGORIES),
        pool.depth_scale,
    )
    cfg = preset(preset_name).scaled(iterations_scale)
    if overrides:
        cfg = replace(cfg, steps=tuple(replace(s, **overrides.get(s.name, {})) for s in cfg.steps))
    train_idx, _ = split_validation(data, cfg)
    model, _ = load_checkpoint(checkpoint)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    fr = Finetuner(model, data.subset(train_idx), cfg).run()
    secs = time.perf_counter() - t0
    from common.model.checkpoint import save_checkpoint

    tmp = Path("/tmp") / f"feature_probe_{int(t0 * 1000)}.pt"
    save_checkpoint(model, tmp, {"version": "probe", "kind": "finetune"})
    rec = Recognizer(RecognizerConfig(checkpoint=str(tmp), batch_size=64))
    test = np.flatnonzero((pool.split == "test") & pool.clean)
    probs = rec.classify_crops(pool.rgb[test], pool.depth[test], pool.depth_scale)
    tmp.unlink()
    gp_ok = res.labels[res.assigned] == pool.category[gp]
    return {
        "acc": float((probs.argmax(1) == pool.category[test]).mean()),
        "gp_labels": int(len(gp)),
        "gp_precision": float(gp_ok.mean()) if len(gp) else None,
        "seconds": round(secs, 1),
        "losses": fr.losses,
    }


def main(argv: list[str]) -> None:
    if argv[:1] == ["segment"]:
        pool = segment_pool(argv[1])
        pool.save(argv[2])
        print(f"{len(pool)} proposals ({int((pool.split == 'train').sum())} train) -> {argv[2]}")
    elif argv[:1] == ["probe"]:
        labels, seeds = 5, (0, 1, 2)
        rest = argv[3:]
        if "--labels" in rest:
            labels = int(rest[rest.index("--labels") + 1])
        if "--seeds" in rest:
            seeds = tuple(int(s) for s in rest[rest.index("--seeds") + 1].split(","))
        r = probe(ProposalPool.load(argv[1]), argv[2], labels, seeds)
        print(json.dumps(r["mean"], indent=1))
        print(json.dumps([r["runs"][0]["gpc_per_category"]]))
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
