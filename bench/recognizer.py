"""`weaksight bench recognizer`: throughput and latency of the paper and lite nets, peak memory, and (optional)
the accuracy the lite input size costs, measured on synthetic ground-truth crops.

Throughput: proposals/s of preprocessing (224x224 crops -> network input) plus the fused forward pass, at each
batch size. Frame latency: `Recognizer.recognize` on one 540x960 frame with `frame_proposals` proposals
(validation, batching, softmax, label / confidence maps). Peak memory: the process's peak RSS after each arch
(lite runs first, so its figure is its own) and, on CUDA, the allocator's peak.
"""

from __future__ import annotations

import resource
import time
from typing import Any

import numpy as np
import torch

from common.model.preprocess import prepare_batch
from services.recognizer.core import Recognizer, RecognizerConfig
from synth.proposals import grid_set

CROP = 224  # the segmenter's crop size
FRAME_SIZE = (540, 960)
LITE_TARGET_PER_S = 200.0  # the target for the lite two-stream net on a 2-core CPU


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_throughput(rec: Recognizer, batch: int, iters: int, seed: int = 0) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (batch, CROP, CROP, 3), dtype=np.uint8)
    depth = rng.integers(500, 1500, (batch, CROP, CROP)).astype(np.uint16)
    model = rec.active.model
    dtype = next(model.parameters()).dtype
    times = []
    with torch.inference_mode():
        for i in range(iters + 1):  # the first is warm-up
            t0 = time.perf_counter()
            r, d = prepare_batch(rgb, depth, 0.001, model.input_size)
            p = torch.softmax(model(r.to(rec.device, dtype), d.to(rec.device, dtype)).float(), 1)
            p.cpu()
            _sync(rec.device)
            if i:
                times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return {"batch_ms": t * 1e3, "proposals_per_s": batch / t, "iters": iters}


def bench_frame(rec: Recognizer, num_proposals: int, iters: int) -> dict[str, float]:
    pset = grid_set(num_proposals, FRAME_SIZE, CROP)
    rec.recognize(pset)  # warm-up
    times, maps = [], []
    for _ in range(iters):
        t0 = time.perf_counter()
        res = rec.recognize(pset)
        _sync(rec.device)
        times.append(time.perf_counter() - t0)
        maps.append(res.timings_ms["maps"])
    t = float(np.median(times))
    return {"frame_ms": t * 1e3, "frames_per_s": 1 / t, "maps_ms": float(np.median(maps))}


def bench_swap(
    arch: str = "lite", frames: int = 30, num_proposals: int = 10, threads: int = 1
) -> dict[str, Any]:
    """Hot swap under a stream: frame times while a new checkpoint loads in a background thread and is staged.

    Reports the median frame time with no load running, the slowest frame while loading, the frame on which
    the switch happened, and that every frame was answered by exactly one version (no frame lost)."""
    import threading

    from common.model.checkpoint import checkpoint_to_bytes
    from common.model.nets import build_model

    rec = Recognizer(RecognizerConfig(arch=arch, num_threads=threads))  # type: ignore[arg-type]
    blob = checkpoint_to_bytes(build_model(arch, list(rec.config.classes)), {"version": "bench-new"})  # type: ignore[arg-type]
    pset = grid_set(num_proposals, FRAME_SIZE, CROP)
    rec.recognize(pset)
    loading = threading.Event()
    load_s: list[float] = []

    def loader() -> None:
        loading.set()
        t0 = time.perf_counter()
        rec.stage(rec.load_slot(blob))
        load_s.append(time.perf_counter() - t0)
        loading.clear()

    times, versions, during = [], [], []
    th = None
    for i in range(frames):
        if i == frames // 3:
            th = threading.Thread(target=loader)
            th.start()
            loading.wait()
        busy = loading.is_set()
        t0 = time.perf_counter()
        res = rec.recognize(pset)
        times.append((time.perf_counter() - t0) * 1e3)
        versions.append(res.model_version)
        during.append(busy)
    if th is not None:
        th.join()
    k = versions.index("bench-new") if "bench-new" in versions else -1
    before = [t for t, b in zip(times[: frames // 3], during[: frames // 3], strict=True) if not b]
    return {
        "arch": arch,
        "frames": frames,
        "answered": len(versions),
        "switch_frame": k,
        "versions_in_order": k > 0
        and set(versions[:k]) == {versions[0]}
        and set(versions[k:]) == {"bench-new"},
        "median_frame_ms": float(np.median(before)) if before else float("nan"),
        "max_frame_ms_while_loading": max((t for t, b in zip(times, during, strict=True) if b), default=0.0),
        "switch_frame_ms": times[k] if k >= 0 else float("nan"),
        "load_s": load_s[0] if load_s else float("nan"),
        "checkpoint_mb": len(blob) / 2**20,
    }


def run_recognizer_bench(
    archs: tuple[str, ...] = ("lite", "paper"),
    batch_sizes: tuple[int, ...] = (1, 8, 32),
    lite_iters: int = 20,
    paper_iters: int = 1,
    frame_proposals: int = 10,
    threads: int = 1,
    device: str = "cpu",
    lite_input_size: int = 0,
    accuracy: bool = False,
    accuracy_sizes: tuple[int, ...] = (32, 64, 96),
    accuracy_kwargs: dict[str, Any] | None = None,
    quick: bool = False,
) -> dict[str, Any]:
    """Figures for every arch x batch size; a dict with "rows" (one per arch/batch), "frame", "memory".

    `quick`: a smoke run (3 lite iterations, the paper nets at batch 1 only), not the target figures.
    `accuracy`: also train the lite net at `accuracy_sizes` on synthetic crops (minutes; see accuracy.py).
    """
    if quick:
        lite_iters = min(lite_iters, 3)
    if threads:
        torch.set_num_threads(threads)
    rows: list[dict[str, Any]] = []
    frames: list[dict[str, Any]] = []
    memory: dict[str, Any] = {"baseline_rss_mb": _peak_rss_mb()}
    for arch in archs:
        if arch not in ("lite", "paper"):
            raise ValueError(f"archs: unknown arch {arch!r}")
        size = lite_input_size if arch == "lite" else 0
        t0 = time.perf_counter()
        rec = Recognizer(
            RecognizerConfig(arch=arch, device=device, batch_size=max(batch_sizes), input_size=size)
        )
        build_s = time.perf_counter() - t0
        if rec.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(rec.device)
        model = rec.active.model
        n_params = sum(p.numel() for p in model.parameters())
        iters = lite_iters if arch == "lite" else paper_iters
        for b in batch_sizes if not (quick and arch == "paper") else batch_sizes[:1]:
            r = bench_throughput(rec, b, iters)
            rows.append({"arch": arch, "input": model.input_size, "batch": b, **r})
        fr = bench_frame(rec, frame_proposals, max(1, iters // 4) if arch == "lite" else 1)
        frames.append({"arch": arch, "input": model.input_size, "proposals": frame_proposals, **fr})
        memory[arch] = {
            "params_m": n_params / 1e6,
            "weights_mb": n_params * 4 / 2**20,
            "peak_rss_mb": _peak_rss_mb(),
            "build_s": build_s,
        }
        if rec.device.type == "cuda":
            memory[arch]["cuda_peak_mb"] = torch.cuda.max_memory_allocated(rec.device) / 2**20
        del rec, model
    lite_best = max((r["proposals_per_s"] for r in rows if r["arch"] == "lite"), default=0.0)
    out: dict[str, Any] = {
        "lite_target_proposals_per_s": LITE_TARGET_PER_S,
        "lite_best_proposals_per_s": lite_best,
        "lite_meets_target": bool(lite_best >= LITE_TARGET_PER_S),
        "rows": rows,
        "frame": frames,
        "memory": memory,
        "settings": {
            "device": device,
            "threads": torch.get_num_threads(),
            "crop": CROP,
            "frame_size": FRAME_SIZE,
            "lite_iters": lite_iters,
            "paper_iters": paper_iters,
            "quick": quick,
        },
    }
    if "lite" in archs:
        out["swap"] = [bench_swap("lite", frames=12 if quick else 30, threads=threads or 1)]
    if accuracy:
        from evaluation.accuracy import lite_accuracy_vs_input_size

        out["accuracy"] = lite_accuracy_vs_input_size(sizes=accuracy_sizes, **(accuracy_kwargs or {}))
    return out
