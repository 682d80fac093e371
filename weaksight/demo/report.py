"""Scoring and the paper's results table for the demo (and `weaksight eval semantic`).

Both systems are scored on the same proposals of the same test frames: weaksight's classes come from the
semantic stream the live recognizer published; the R-CNN-style baseline classifies the same proposals with a
linear SVM trained on the manual labels only, on the features of the same pretrained (not fine-tuned) nets
the GPC used. A prediction map paints the proposals' masks, most confident last; the paper's instance-wise
P/R/F counts a detection of class c as true when it overlaps a ground-truth object of class c by IoU > 0.5.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from common.categories import CATEGORIES
from common.messages import SemanticResult
from common.metrics import SemanticAccumulator, paint
from common.report import console, print_table

if TYPE_CHECKING:
    from weaksight.demo.flow import Demo


def baseline_predictions(demo: Demo) -> dict[tuple[str, int], tuple[dict[int, str], dict[int, float]]]:
    """The linear SVM on manual labels, applied to every test proposal (pretrained-net features)."""
    from services.labeler.baseline import LinearSVMBaseline
    from services.recognizer.core import Recognizer, RecognizerConfig

    rec = Recognizer(RecognizerConfig(checkpoint=str(demo.pretrained), device=demo.cfg.device))
    man = demo.manual_crops
    xm = rec.features(
        np.stack([m["rgb"] for m in man]), np.stack([m["depth"] for m in man]), man[0]["depth_scale"]
    )
    ym = np.array([CATEGORIES.index(m["label"]) for m in man])
    net = rec.active.model
    svm = LinearSVMBaseline(len(CATEGORIES), block_dims=(net.rgb.feature_dim, net.depth.feature_dim))
    svm.fit(xm.astype(np.float32), ym)
    out = {}
    for ps in demo.test_sets:
        if not ps.proposals:
            out[(ps.video, ps.frame_index)] = ({}, {})
            continue
        x = rec.features(
            np.stack([p.rgb_crop for p in ps.proposals]),
            np.stack([p.depth_crop for p in ps.proposals]),
            ps.depth_scale,
        )
        pred, score = svm.predict(x.astype(np.float32))
        out[(ps.video, ps.frame_index)] = (
            {p.index: CATEGORIES[int(k)] for p, k in zip(ps.proposals, pred, strict=True)},
            {p.index: float(s) for p, s in zip(ps.proposals, score, strict=True)},
        )
    return out


def ours_predictions(
    sem: list[SemanticResult],
) -> dict[tuple[str, int], tuple[dict[int, str], dict[int, float]]]:
    out = {}
    for s in sem:
        cls = {r.index: r.class_name for r in s.results if r.usable}
        sc = {r.index: r.probability for r in s.results if r.usable}
        out[(s.video, s.frame_index)] = (cls, sc)
    return out


def score(demo: Demo, preds: dict) -> dict:
    acc = SemanticAccumulator(len(CATEGORIES), list(CATEGORIES))
    missing = 0
    for ps in demo.test_sets:
        key = (ps.video, ps.frame_index)
        if key not in preds:
            missing += 1
            classes, scores = {}, {}
        else:
            classes, scores = preds[key]
        cat, inst, pcls = paint(ps, classes, scores)
        gi, gc = demo.gt(ps.video, ps.frame_index)
        acc.add(gi, gc, cat, inst, pcls)
    s = acc.summary()
    s["frames_without_result"] = missing
    return s


def write_ply(path: Path, cloud: np.ndarray) -> None:
    """ASCII PLY of an (N, 5) semantic cloud: x y z, class colour, class and confidence as properties."""
    from services.recognizer.overlay import class_color

    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(cloud)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property int label",
        "property float confidence",
        "end_header",
    ]
    for x, y, z, k, p in cloud:
        r, g, b = class_color(int(k))
        lines.append(f"{x:.4f} {y:.4f} {z:.4f} {r} {g} {b} {int(k)} {p:.3f}")
    path.write_text("\n".join(lines) + "\n")


def compact(prf: str) -> str:
    """'42.9% / 53.6% / 17.1%' -> '43/54/17' for a terminal-width table."""
    return "/".join(
        str(round(float(x.strip().rstrip("%")))) if x.strip() != "-" else "-" for x in prf.split("/")
    )


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f}%"


def instances_in_videos(demo: Demo) -> dict[str, dict[str, int]]:
    """Distinct physical objects per category that appear in the training / test videos."""
    from common.dataset import VideoReader

    seen: dict[str, dict[str, set]] = {"train": {}, "test": {}}
    for split, videos in (("train", demo.train_videos), ("test", demo.test_videos)):
        for v in videos:
            for inst in VideoReader(v).manifest.instances:
                seen[split].setdefault(inst["category"], set()).add(inst.get("instance", inst["id"]))
    return {split: {c: len(seen[split].get(c, ())) for c in CATEGORIES} for split in seen}


def table_rows(demo: Demo, ours: dict, base: dict) -> list[dict[str, Any]]:
    r = demo.result
    inst = instances_in_videos(demo)
    r["instances_in_videos"] = inst
    per_video_props: dict[str, int] = {}
    for _pid, (video, _idx, _m) in demo.proposal_meta.items():
        per_video_props[video] = per_video_props.get(video, 0) + 1
    rows = []
    for cat in CATEGORIES:
        unl = sum(n for v, n in per_video_props.items() if v.startswith(cat + "_"))
        prop = r["propagation"]["per_category"][cat]
        oi, op = ours["per_category"][cat]["instance"], ours["per_category"][cat]["pixel"]
        bi, bp = base["per_category"][cat]["instance"], base["per_category"][cat]["pixel"]
        rows.append(
            {
                "category": cat,
                "instances (train/test)": f"{inst['train'][cat]}/{inst['test'][cat]}",
                "unlabelled T.E.": unl,
                "labelled T.E.": r["labelling"]["per_category"][cat],
                "GP labelled T.E.": prop["gp_labels"],
                "GP label precision": pct(prop["precision"]),
                "SVM inst P/R/F": f"{pct(bi['precision'])} / {pct(bi['recall'])} / {pct(bi['f'])}",
                "ours inst P/R/F": f"{pct(oi['precision'])} / {pct(oi['recall'])} / {pct(oi['f'])}",
                "SVM pix P/R/F": f"{pct(bp['precision'])} / {pct(bp['recall'])} / {pct(bp['f'])}",
                "ours pix P/R/F": f"{pct(op['precision'])} / {pct(op['recall'])} / {pct(op['f'])}",
            }
        )
    om, bm = ours["mean"], base["mean"]
    rows.append(
        {
            "category": "overall/ave.",
            "instances (train/test)": f"{sum(inst['train'].values())}/{sum(inst['test'].values())}",
            "unlabelled T.E.": sum(per_video_props.values()),
            "labelled T.E.": r["labelling"]["manual_labels"],
            "GP labelled T.E.": r["propagation"]["gp_labels"],
            "GP label precision": pct(r["propagation"]["gp_precision"]),
            "SVM inst P/R/F": " / ".join(pct(bm["instance"][k]) for k in ("precision", "recall", "f")),
            "ours inst P/R/F": " / ".join(pct(om["instance"][k]) for k in ("precision", "recall", "f")),
            "SVM pix P/R/F": " / ".join(pct(bm["pixel"][k]) for k in ("precision", "recall", "f")),
            "ours pix P/R/F": " / ".join(pct(om["pixel"][k]) for k in ("precision", "recall", "f")),
        }
    )
    return rows


def markdown(rows: list[dict[str, Any]], result: dict) -> str:
    cols = list(rows[0])
    out = ["# weaksight demo results", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    live = result.get("live", {})
    out += [
        "",
        f"Live test replay: {live.get('frames_sent')} frames published at {live.get('publish_fps')} fps, "
        f"{live.get('semantic_results')} semantic results at {live.get('results_per_s', 0):.1f} results/s, "
        f"median latency {live.get('latency_ms_median') or 0:.0f} ms (p90 {live.get('latency_ms_p90') or 0:.0f} ms).",
        "",
        f"Instance-wise F (mean over categories): weaksight {pct(result['scores']['ours']['mean']['instance']['f'])}, "
        f"SVM baseline {pct(result['scores']['baseline']['mean']['instance']['f'])}.",
    ]
    return "\n".join(out) + "\n"


def save_eval_files(demo: Demo) -> None:
    """Keep what offline evaluation needs (evaluation/runfiles.py): test sets, semantic stream, labels, truth."""
    from evaluation.runfiles import save_run

    c = demo.cfg
    truth = {}
    for pid in demo.proposal_meta:
        t = demo.truth_of(pid)
        if t is not None:
            truth[pid] = [t.category, round(t.iou, 4), t.is_clean(c.clean_iou)]
    prop = demo.result.get("propagation", {})
    labels = {
        "manual": demo.manual,
        "controlled": prop.get("controlled"),
        "pretrained": str(demo.pretrained),
        "pretrained_version": getattr(demo, "pretrained_version", None),
        "model_version": getattr(demo, "model_version", None),
        "tau": c.tau,
        "eta": c.eta,
        "arch": c.arch,
        "clean_iou": c.clean_iou,
        "seed": c.seed,
    }
    save_run(demo.out, demo.test_sets, demo.semantic, labels, truth)


def score_and_report(demo: Demo) -> None:
    out = demo.out
    save_eval_files(demo)
    ours_p = ours_predictions(demo.semantic)
    base_p = baseline_predictions(demo)
    ours, base = score(demo, ours_p), score(demo, base_p)
    demo.result["scores"] = {"ours": ours, "baseline": base}
    chance = 1.0 / len(CATEGORIES)
    demo.result["chance_level"] = chance
    rows = table_rows(demo, ours, base)
    demo.result["table"] = rows
    stats_cols = [
        "category",
        "instances (train/test)",
        "unlabelled T.E.",
        "labelled T.E.",
        "GP labelled T.E.",
        "GP label precision",
    ]
    print_table("weaksight demo: training data (the paper's table, upper half)", rows, stats_cols)
    short = [{"category": r["category"], **{k: compact(r[k]) for k in r if "P/R/F" in k}} for r in rows]
    print_table(
        "detection + recognition on the test videos, P/R/F in % (the paper's table, lower half)", short
    )
    (out / "results.json").write_text(json.dumps(demo.result, indent=1, default=str))
    (out / "results.md").write_text(markdown(rows, demo.result))
    # pictures: semantic overlays of a few test frames, and one frame's 3D semantic cloud
    from common.dataset import VideoReader
    from services.recognizer.overlay import draw_overlay

    pics = out / "overlays"
    pics.mkdir(exist_ok=True)
    with_cloud = None
    step = max(1, len(demo.semantic) // 6)
    for s in demo.semantic[::step][:6]:
        fr = VideoReader(demo.videos[s.video])[s.frame_index]
        img = draw_overlay(fr.color, s)
        cv2.imwrite(str(pics / f"{s.video}_{s.frame_index:04d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    for s in demo.semantic:
        if (
            s.cloud is not None
            and len(s.cloud)
            and (with_cloud is None or len(s.cloud) > len(with_cloud.cloud))
        ):
            with_cloud = s
    if with_cloud is not None:
        write_ply(out / "semantic_cloud.ply", np.asarray(with_cloud.cloud))
        demo.result["cloud"] = {
            "video": with_cloud.video,
            "frame": with_cloud.frame_index,
            "points": len(with_cloud.cloud),
        }
    console.print(f"wrote {out / 'results.json'}, {out / 'results.md'}, {pics}/ and the semantic cloud PLY")
