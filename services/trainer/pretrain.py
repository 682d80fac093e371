"""Pretraining: the Depth-Net on virtual depth views of CAD meshes, and the RGB-Net on synthetic renders.

Depth-Net (paper, section "Pretraining of Multi-modal DCNN"): every mesh gives 30 virtual depth maps; the
loss is the average negative log likelihood over all views (each view is one training example with its
mesh's label), and at test time a mesh's class is the argmax of the average of its views' softmax outputs.

Views folder format (what ``weaksight synth views --meshes DIR --out DIR`` writes)::

    views/<class>/<mesh_name>.npz        key "depth": (V, H, W) float32 metres, 0 = no reading (V = 30)
    views/<class>/<mesh_name>.npy        the same array uncompressed (memory-mapped when read)
    views/train/<class>/...              optional: an explicit split (ModelNet40 ships train / test)
    views/test/<class>/...

Without train/ and test/ subfolders, `held_out_fraction` of each class's meshes (by a seeded shuffle) are
held out. Nothing is loaded up front: a mini-batch draws `batch_size / views_per_draw` meshes and
`views_per_draw` of their views (a compressed file is decompressed once per draw, not once per view), so
ModelNet40's ~290K views never have to fit in memory.

RGB-Net: ImageNet weights cannot be downloaded here. When the user has torchvision's VGG16 file the
recognizer's importer loads it (`rgb_init = "imagenet"`); otherwise `pretrain_rgb_synthetic` trains the RGB
stream on procedural 2-D renders of many shape x colour x texture categories (`rgb_init = "synthetic"`), a
modest stand-in that teaches edges, colours and textures, not ImageNet semantics.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.trainer.steps import ProgressFn, Steps

VIEWS_PER_MESH = 30  # the paper: 3 rolls x 10 yaws on a hemisphere
VIEW_DEPTH_SCALE = 0.001  # views are stored in metres and fed as millimetre crops, like the camera's
PAPER_WEIGHT_DECAY = 5e-4


@dataclass(frozen=True)
class PretrainConfig:
    """Paper (ModelNet40): batch 128, lr 0.01 divided by 10 every 10K iterations, 30K iterations,
    momentum 0.9, weight decay 5e-4."""

    batch_size: int = 128
    lr: float = 0.01
    lr_step: int = 10_000
    lr_gamma: float = 0.1
    iterations: int = 30_000
    momentum: float = 0.9
    weight_decay: float = PAPER_WEIGHT_DECAY
    held_out_fraction: float = 0.2
    views_per_draw: int = 8  # views taken from each mesh drawn into a mini-batch (see the module docstring)
    flip_prob: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("batch_size", "iterations", "lr_step"):
            if getattr(self, name) < 1:
                raise ValueError(f"pretrain.{name}: {getattr(self, name)} must be >= 1")
        if self.lr <= 0:
            raise ValueError(f"pretrain.lr: {self.lr} must be > 0")
        if not 0.0 <= self.held_out_fraction < 1.0:
            raise ValueError(f"pretrain.held_out_fraction: {self.held_out_fraction} is not in [0, 1)")


PRETRAIN_PRESETS: dict[str, PretrainConfig] = {
    "paper": PretrainConfig(),
    "cpu": PretrainConfig(batch_size=32, lr=0.01, lr_step=150, iterations=200),
}


# ---------------------------------------------------------------------------------------------- views


@dataclass
class MeshViews:
    label: int
    name: str
    path: Path

    def load(self) -> np.ndarray:
        return _load_views_file(str(self.path))


@functools.lru_cache(maxsize=32)
def _load_views_file(path: str) -> np.ndarray:
    if path.endswith(".npz"):
        with np.load(path) as z:
            if "depth" not in z:
                raise ValueError(f"views file {path}: no 'depth' array (keys: {list(z.keys())})")
            return z["depth"]
    return np.load(path, mmap_mode="r")


@dataclass
class ViewSet:
    classes: list[str]
    train: list[MeshViews]
    test: list[MeshViews]


def _scan(folder: Path) -> dict[str, list[Path]]:
    out: dict[str, list[Path]] = {}
    for cdir in sorted(p for p in folder.iterdir() if p.is_dir()):
        files = sorted([*cdir.glob("*.npy"), *cdir.glob("*.npz")])
        if files:
            out[cdir.name] = files
    return out


def load_views(folder: str | Path, held_out_fraction: float = 0.2, seed: int = 0) -> ViewSet:
    """Index a views folder (see the module docstring); checks each array's shape and dtype."""
    root = Path(folder)
    if not root.is_dir():
        raise ValueError(f"views: {str(root)!r} is not a directory")
    if (root / "train").is_dir() and (root / "test").is_dir():
        tr, te = _scan(root / "train"), _scan(root / "test")
        classes = sorted(set(tr) | set(te))
        train = [MeshViews(classes.index(c), p.stem, p) for c in tr for p in tr[c]]
        test = [MeshViews(classes.index(c), p.stem, p) for c in te for p in te[c]]
    else:
        found = _scan(root)
        classes = sorted(found)
        rng = np.random.default_rng([seed, 31337])
        train, test = [], []
        for c in classes:
            files = found[c]
            n_test = int(len(files) * held_out_fraction)
            if len(files) >= 2 and held_out_fraction > 0:
                n_test = max(1, n_test)
            order = rng.permutation(len(files))
            for rank, i in enumerate(order):
                (test if rank < n_test else train).append(
                    MeshViews(classes.index(c), files[i].stem, files[i])
                )
    if len(classes) < 2:
        raise ValueError(
            f"views: {str(root)!r} has {len(classes)} class folder(s) with .npy files; need >= 2"
        )
    for m in train[:1] + test[:1]:
        a = m.load()
        if a.ndim != 3 or a.dtype != np.float32:
            raise ValueError(
                f"views file {m.path}: expected (V, H, W) float32 metres, got {a.shape} {a.dtype}"
            )
    return ViewSet(classes, train, test)


def views_to_input(views: np.ndarray, input_size: int, flip: np.ndarray | None = None) -> torch.Tensor:
    """(B, H, W) float metres -> the Depth-Net input, through the same preprocessing as camera crops."""
    from common.model.preprocess import prepare_depth

    mm = np.clip(np.rint(np.asarray(views, np.float64) / VIEW_DEPTH_SCALE), 0, 65535).astype(np.uint16)
    if flip is not None and flip.any():
        mm[flip] = mm[flip][:, :, ::-1]
    return prepare_depth(mm, VIEW_DEPTH_SCALE, input_size)


@torch.no_grad()
def evaluate_views(
    depth_net: nn.Module, meshes: list[MeshViews], input_size: int, batch: int = 60
) -> dict[str, float]:
    """Per-view accuracy and per-model accuracy (argmax of the mean softmax over a mesh's views)."""
    if not meshes:
        return {}
    was = depth_net.training
    depth_net.eval()
    view_ok = views = model_ok = 0
    for m in meshes:
        arr = np.asarray(m.load())
        probs = []
        for s in range(0, len(arr), batch):
            probs.append(F.softmax(depth_net.classify(views_to_input(arr[s : s + batch], input_size)), dim=1))
        p = torch.cat(probs)
        view_ok += int((p.argmax(1) == m.label).sum())
        views += len(p)
        model_ok += int(int(p.mean(0).argmax()) == m.label)
    depth_net.train(was)
    return {
        "view_acc": view_ok / views,
        "model_acc": model_ok / len(meshes),
        "test_meshes": float(len(meshes)),
    }


@torch.no_grad()
def _recalibrate_bn(
    net: nn.Module, views: ViewSet, pairs: np.ndarray, cfg: PretrainConfig, size: int, max_batches: int = 50
) -> None:
    """Cumulative BatchNorm statistics over training views (see finetune.recalibrate_batchnorm)."""
    bns = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns:
        return
    saved = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
    net.train()
    order = np.random.default_rng([cfg.seed, 99]).permutation(len(pairs))[: max_batches * cfg.batch_size]
    order.sort()  # grouped by mesh: each compressed file is read once
    for s in range(0, len(order), cfg.batch_size):
        sel = pairs[order[s : s + cfg.batch_size]]
        net(views_to_input(np.stack([np.asarray(views.train[i].load()[v]) for i, v in sel]), size))
    for bn, mom in zip(bns, saved, strict=True):
        bn.momentum = mom


@dataclass
class PretrainResult:
    model: nn.Module
    classes: list[str]
    losses: list[float]
    metrics: dict[str, float]
    seconds: float


def pretrain_depth(
    views: ViewSet, arch: str = "lite", cfg: PretrainConfig | None = None, progress: ProgressFn | None = None
) -> PretrainResult:
    """Train the Depth-Net (with its fc8D head) on the views; returns a TwoStreamNet over the view classes."""
    from common.model.nets import build_model

    cfg = cfg or PRETRAIN_PRESETS["cpu"]
    torch.manual_seed(cfg.seed)
    model = build_model(arch, views.classes, depth_pretrain_classes=len(views.classes))
    net = model.depth
    net.train()
    opt = torch.optim.SGD(net.parameters(), lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    # every (mesh, view) pair is one example: the mean over a batch of views is the paper's average NLL
    if not views.train:
        raise ValueError("views: no training meshes")
    n_views = views.train[0].load().shape[0]
    pairs = np.array([(i, v) for i in range(len(views.train)) for v in range(n_views)], np.int64)
    rng = np.random.default_rng(cfg.seed)
    steps = Steps("pretrain-depth", cfg.iterations, opt, progress, sched)
    losses = steps.losses
    t0 = time.perf_counter()
    per = max(1, min(cfg.views_per_draw, n_views, cfg.batch_size))
    for it in range(cfg.iterations):
        meshes = rng.integers(0, len(views.train), size=-(-cfg.batch_size // per))
        arr_list, labels = [], []
        for i in meshes:
            a = views.train[i].load()
            for v in rng.choice(a.shape[0], size=min(per, a.shape[0]), replace=False):
                arr_list.append(np.asarray(a[v]))
                labels.append(views.train[i].label)
        arr = np.stack(arr_list[: cfg.batch_size])
        y = torch.tensor(labels[: cfg.batch_size], dtype=torch.long)
        x = views_to_input(arr, model.input_size, rng.random(len(arr)) < cfg.flip_prob)
        steps.step(it, F.cross_entropy(net.classify(x), y))
    _recalibrate_bn(net, views, pairs, cfg, model.input_size)
    metrics = evaluate_views(net, views.test, model.input_size)
    metrics["train_loss_last"] = float(np.mean(losses[-10:]))
    model.eval()
    return PretrainResult(model, views.classes, losses, metrics, time.perf_counter() - t0)


# ------------------------------------------------------------------------------------- synthetic RGB


SHAPES = ("disc", "square", "triangle", "ring", "cross", "bar", "star", "ellipse")
PALETTE = ((220, 40, 40), (40, 180, 60), (50, 80, 220), (230, 200, 40), (160, 160, 160), (120, 60, 20))
TEXTURES = ("flat", "stripes", "checker", "noise")


def synthetic_rgb_categories() -> list[tuple[str, int, str]]:
    """shape x colour x texture; 8 x 6 x 4 = 192 procedural categories."""
    return [(s, c, t) for s in SHAPES for c in range(len(PALETTE)) for t in TEXTURES]


def render_synthetic_rgb(category: tuple[str, int, str], side: int, rng: np.random.Generator) -> np.ndarray:
    """One masked object crop (black background, as proposal crops are) of a procedural category."""
    shape, colour, texture = category
    img = np.zeros((side, side, 3), np.uint8)
    mask = np.zeros((side, side), np.uint8)
    c = side / 2 + rng.uniform(-0.1, 0.1, 2) * side
    r = side * rng.uniform(0.25, 0.42)
    ang = rng.uniform(0, 360)
    ctr = (int(c[0]), int(c[1]))
    if shape == "disc":
        cv2.circle(mask, ctr, int(r), 255, -1)
    elif shape == "ring":
        cv2.circle(mask, ctr, int(r), 255, max(2, int(r * 0.35)))
    elif shape == "ellipse":
        cv2.ellipse(mask, ctr, (int(r), int(r * 0.5)), ang, 0, 360, 255, -1)
    else:
        n = {"square": 4, "triangle": 3, "star": 10, "cross": 12, "bar": 4}[shape]
        t = np.deg2rad(ang) + np.arange(n) * 2 * np.pi / n
        rad = np.full(n, r)
        if shape == "star":
            rad[1::2] *= 0.45
        pts = np.stack([c[0] + rad * np.cos(t), c[1] + rad * np.sin(t)], 1)
        if shape == "bar":
            pts = np.array([[-r, -r * 0.25], [r, -r * 0.25], [r, r * 0.25], [-r, r * 0.25]])
            rot = np.array([[np.cos(t[0]), -np.sin(t[0])], [np.sin(t[0]), np.cos(t[0])]])
            pts = pts @ rot.T + c
        if shape == "cross":
            a, b = r, r * 0.3
            pts = np.array(
                [
                    [-b, -a],
                    [b, -a],
                    [b, -b],
                    [a, -b],
                    [a, b],
                    [b, b],
                    [b, a],
                    [-b, a],
                    [-b, b],
                    [-a, b],
                    [-a, -b],
                    [-b, -b],
                ]
            )
            rot = np.array([[np.cos(t[0]), -np.sin(t[0])], [np.sin(t[0]), np.cos(t[0])]])
            pts = pts @ rot.T + c
        cv2.fillPoly(mask, [np.rint(pts).astype(np.int32)], 255)
    base = np.array(PALETTE[colour], np.float32) * rng.uniform(0.7, 1.15)
    tex = np.ones((side, side), np.float32)
    yy, xx = np.mgrid[0:side, 0:side].astype(np.float32)
    period = rng.uniform(4, 9)
    if texture == "stripes":
        tex = 0.6 + 0.4 * (np.sin((xx * np.cos(ang) + yy * np.sin(ang)) * 2 * np.pi / period) > 0)
    elif texture == "checker":
        tex = 0.6 + 0.4 * (((xx // period) + (yy // period)) % 2)
    elif texture == "noise":
        tex = cv2.GaussianBlur(rng.uniform(0.5, 1.1, (side, side)).astype(np.float32), (0, 0), 1.5)
    shade = 0.8 + 0.2 * (1 - (yy + xx) / (2 * side))  # a light from the top left
    col = base[None, None, :] * (tex * shade)[..., None] + rng.normal(0, 6, (side, side, 3))
    img[mask > 0] = np.clip(col, 0, 255).astype(np.uint8)[mask > 0]
    return img


@dataclass(frozen=True)
class RGBPretrainConfig:
    batch_size: int = 32
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = PAPER_WEIGHT_DECAY
    iterations: int = 150
    num_categories: int = 48  # a subset of the 192 (kept modest on a CPU)
    seed: int = 0


def pretrain_rgb_synthetic(
    model: nn.Module, cfg: RGBPretrainConfig | None = None, progress: ProgressFn | None = None
) -> dict[str, float]:
    """Train `model.rgb` (in place) with a temporary fc head on procedural renders; returns accuracy figures."""
    from common.model.preprocess import prepare_rgb

    cfg = cfg or RGBPretrainConfig()
    cats = synthetic_rgb_categories()
    rng = np.random.default_rng(cfg.seed)
    cats = [cats[i] for i in sorted(rng.permutation(len(cats))[: cfg.num_categories])]
    torch.manual_seed(cfg.seed)
    head = nn.Linear(model.rgb.feature_dim, len(cats))
    net = model.rgb
    net.train()
    params = list(net.parameters()) + list(head.parameters())
    opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    side = model.input_size
    steps = Steps("pretrain-rgb", cfg.iterations, opt, progress)
    losses = steps.losses
    for it in range(cfg.iterations):
        y = rng.integers(0, len(cats), cfg.batch_size)
        x = prepare_rgb(np.stack([render_synthetic_rgb(cats[k], side, rng) for k in y]), side)
        steps.step(it, F.cross_entropy(head(net(x)), torch.from_numpy(y)))
    net.eval()
    with torch.no_grad():
        y = rng.integers(0, len(cats), 128)
        x = prepare_rgb(np.stack([render_synthetic_rgb(cats[k], side, rng) for k in y]), side)
        acc = float((head(net(x)).argmax(1).numpy() == y).mean())
    return {
        "rgb_synthetic_acc": acc,
        "rgb_synthetic_categories": float(len(cats)),
        "rgb_synthetic_loss_last": float(np.mean(losses[-10:])),
    }
