"""What the lite net's input size costs in accuracy: train the lite two-stream net from scratch at several input
sizes on the same synthetic ground-truth crops (train videos of one category each, as the paper's controlled
capture) and test on mixed videos of unseen instances. A small, fixed budget: the figures compare sizes with
each other; they are not the accuracy of a fully trained model."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from common.categories import CATEGORIES
from common.gtprops import gt_proposal_set
from common.model.nets import build_model
from common.model.preprocess import prepare_batch


def synthetic_crops(
    split: str, videos: list[list[str] | None], frames: int, objects: int, seed: int, crop: int = 224
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb (N,S,S,3), depth (N,S,S), label (N,) 0-based category) from synthetic videos with ground truth."""
    from synth import iter_video_frames
    from synth.objects import World

    world = World(seed=0)
    rgbs, deps, labels = [], [], []
    for v, cats in enumerate(videos):
        K, _man, it = iter_video_frames(
            split=split, categories=cats, num_objects=objects, num_frames=frames, seed=seed + v, world=world
        )
        for f in it:
            pset, ids = gt_proposal_set(f, K, crop_size=crop)
            for p, cid in zip(pset.proposals, ids, strict=True):
                if cid <= 0:
                    continue
                rgbs.append(p.rgb_crop)
                deps.append(p.depth_crop)
                labels.append(cid - 1)
    return np.stack(rgbs), np.stack(deps), np.asarray(labels, np.int64)


def train_and_test(
    size: int,
    train: tuple[np.ndarray, np.ndarray, np.ndarray],
    test: tuple[np.ndarray, np.ndarray, np.ndarray],
    epochs: int,
    batch: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
) -> dict[str, float]:
    torch.manual_seed(seed)
    model = build_model("lite", list(CATEGORIES), input_size=size)
    xr, xd = prepare_batch(train[0], train[1], 0.001, size)
    y = torch.from_numpy(train[2])
    tr, td = prepare_batch(test[0], test[1], 0.001, size)
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=5e-4)
    g = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    model.train()
    for _ in range(epochs):
        perm = torch.randperm(len(y), generator=g)
        for i in range(0, len(y), batch):
            idx = perm[i : i + batch]
            r, d = xr[idx], xd[idx]
            if torch.rand(1, generator=g).item() < 0.5:  # the only augmentation: a horizontal flip
                r, d = r.flip(3), d.flip(3)
            loss = F.cross_entropy(model(r, d), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    train_s = time.perf_counter() - t0
    model.eval()
    with torch.inference_mode():
        train_acc = float((model(xr, xd).argmax(1) == y).float().mean())
        pred = torch.cat([model(tr[i : i + 64], td[i : i + 64]).argmax(1) for i in range(0, len(tr), 64)])
        test_acc = float((pred == torch.from_numpy(test[2])).float().mean())
        t1 = time.perf_counter()
        n = min(len(tr), 32)
        for _ in range(5):
            model(tr[:n], td[:n])
        fwd_per_s = 5 * n / (time.perf_counter() - t1)
    return {
        "input_size": size,
        "train_acc": train_acc,
        "test_acc": test_acc,
        "train_s": train_s,
        "forward_per_s_b32": fwd_per_s,
    }


def lite_accuracy_vs_input_size(
    sizes: tuple[int, ...] = (32, 64, 96),
    train_frames: int = 8,
    train_objects: int = 4,
    test_videos: int = 2,
    test_frames: int = 8,
    test_objects: int = 6,
    epochs: int = 25,
    seed: int = 0,
) -> dict[str, Any]:
    from rich.progress import Progress

    with Progress(transient=True) as prog:
        task = prog.add_task("synthetic crops", total=2)
        t0 = time.perf_counter()
        train = synthetic_crops("train", [[c] for c in CATEGORIES], train_frames, train_objects, seed)
        prog.advance(task)
        test = synthetic_crops("test", [None] * test_videos, test_frames, test_objects, seed + 100)
        prog.advance(task)
        data_s = time.perf_counter() - t0
        task = prog.add_task("train lite nets", total=len(sizes))
        rows = []
        for s in sizes:
            prog.update(task, description=f"train lite net at {s}x{s}")
            rows.append(train_and_test(s, train, test, epochs, seed=seed))
            prog.advance(task)
    return {
        "rows": rows,
        "train_crops": int(len(train[2])),
        "test_crops": int(len(test[2])),
        "epochs": epochs,
        "data_s": data_s,
        "note": "lite net from scratch on synthetic GT crops; compares input sizes under one small budget",
    }
