"""COCO instances JSON export/import of the proposal store, and CSV label import.

Export (``export_coco``): one COCO *image* per frame (camera, video, seq) and one *annotation* per proposal:
``segmentation`` is uncompressed RLE over the full image (``{"size": [h, w], "counts": [...]}``, column-major
as pycocotools), ``bbox`` is [x, y, w, h], ``category_id`` is the category's 1-based id. Our extra fields on
every annotation: ``proposal_id``, ``score`` (segmenter objectness), ``source`` (manual | gp | import | null),
``confidence`` (GP probability for gp labels), ``gp_model_id``. Images carry ``weaksight`` provenance
(camera_id, video, seq, frame_index, stamp). Unlabelled proposals are exported with ``category_id: 0`` only
when asked (``include_unlabelled``), as most COCO tools reject an id outside ``categories``.

Import (``import_coco``): an annotation is matched to a stored proposal by ``proposal_id`` when it has one,
else by mask IoU (>= 0.5) against the stored proposals of the same frame (an image with ``weaksight``
provenance); its category becomes a label of source ``import`` (or, with ``as_ground_truth``, the known true
class used for the propagation precision report).

CSV (``read_label_csv``): a header ``proposal_id,label`` (optionally ``,confidence``), one row per label; an
empty label removes the label.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.masks import rle_decode, rle_from_coco, rle_to_coco
from services.labeler.store import LabelerError, ProposalStore

MATCH_IOU = 0.5  # an imported mask without proposal_id matches a stored proposal at this IoU


def _image_key(camera: str, video: str, seq: int) -> str:
    return f"{camera}/{video}/{seq}"


def export_coco(
    store: ProposalStore, include_unlabelled: bool = False, video: str | None = None
) -> dict[str, Any]:
    recs = store.query(video=video)
    images: dict[str, dict[str, Any]] = {}
    anns = []
    for r in recs:
        key = _image_key(r.camera_id, r.video, r.seq)
        img = images.get(key)
        if img is None:
            name = f"{r.video or r.camera_id}/{r.frame_index if r.frame_index >= 0 else r.seq:06d}.png"
            img = images[key] = {
                "id": len(images) + 1,
                "file_name": name,
                "height": r.image_size[0],
                "width": r.image_size[1],
                "weaksight": {
                    "camera_id": r.camera_id,
                    "video": r.video,
                    "seq": r.seq,
                    "frame_index": r.frame_index,
                    "stamp": r.stamp,
                },
            }
        if r.label is None and not include_unlabelled:
            continue
        x0, y0, x1, y1 = r.box
        anns.append(
            {
                "id": r.id,
                "image_id": img["id"],
                "category_id": store.classes.index(r.label) + 1 if r.label else 0,
                "segmentation": rle_to_coco(store.mask(r)),
                "area": r.area,
                "bbox": [x0, y0, x1 - x0, y1 - y0],
                "iscrowd": 0,
                "proposal_id": r.proposal_id,
                "score": r.score,
                "source": r.label_source,
                "confidence": r.label_confidence,
                "gp_model_id": r.gp_model_id,
            }
        )
    return {
        "info": {"description": "weaksight labeler export", "version": "1"},
        "categories": [
            {"id": i + 1, "name": c, "supercategory": "object"} for i, c in enumerate(store.classes)
        ],
        "images": list(images.values()),
        "annotations": anns,
    }


def write_coco(store: ProposalStore, path: str | Path, **kw: Any) -> dict[str, int]:
    data = export_coco(store, **kw)
    Path(path).write_text(json.dumps(data))
    return {"images": len(data["images"]), "annotations": len(data["annotations"])}


def _load_json(src: str | Path | dict) -> dict[str, Any]:
    if isinstance(src, dict):
        return src
    try:
        data = json.loads(Path(src).read_text())
    except json.JSONDecodeError as e:
        raise LabelerError(f"{src}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or "annotations" not in data or "categories" not in data:
        raise LabelerError(f"{src}: not a COCO instances file (needs 'annotations' and 'categories')")
    return data


def coco_labels(store: ProposalStore, src: str | Path | dict) -> list[tuple[str, str, float | None]]:
    """(proposal_id, class name, confidence) for every matched annotation of a COCO file."""
    data = _load_json(src)
    cats = {}
    for c in data["categories"]:
        if c.get("name") not in store.classes:
            raise LabelerError(
                f"categories: unknown class {c.get('name')!r}; known: {', '.join(store.classes)}"
            )
        cats[c["id"]] = c["name"]
    images = {im["id"]: im for im in data.get("images", [])}
    out, frames = [], {}
    for n, a in enumerate(data["annotations"]):
        cid = a.get("category_id")
        if cid == 0:
            continue  # an unlabelled proposal in our own export
        if cid not in cats:
            raise LabelerError(f"annotations[{n}].category_id: {cid!r} is not in categories")
        pid = a.get("proposal_id")
        if pid is None:
            pid = _match_by_mask(store, a, images.get(a.get("image_id")), frames, n)
        conf = a.get("confidence")
        out.append((pid, cats[cid], None if conf is None else float(conf)))
    return out


def _match_by_mask(store: ProposalStore, a: dict, img: dict | None, frames: dict, n: int) -> str:
    prov = (img or {}).get("weaksight")
    if not prov:
        raise LabelerError(
            f"annotations[{n}]: no proposal_id and its image has no weaksight provenance to match by"
        )
    seg = a.get("segmentation")
    if not isinstance(seg, dict):
        raise LabelerError(f"annotations[{n}].segmentation: only RLE masks can be matched (polygons are not)")
    key = _image_key(prov["camera_id"], prov["video"], prov["seq"])
    if key not in frames:
        recs = [
            r
            for r in store.query(video=prov["video"])
            if r.camera_id == prov["camera_id"] and r.seq == prov["seq"]
        ]
        frames[key] = [(r.proposal_id, rle_decode(store.mask(r))) for r in recs]
    m = rle_decode(rle_from_coco(seg))
    best, best_iou = None, 0.0
    for pid, pm in frames[key]:
        if pm.shape != m.shape:
            continue
        inter = np.logical_and(pm, m).sum()
        iou = inter / max(1, np.logical_or(pm, m).sum())
        if iou > best_iou:
            best, best_iou = pid, iou
    if best is None or best_iou < MATCH_IOU:
        raise LabelerError(
            f"annotations[{n}]: no stored proposal of frame {key} overlaps its mask (best IoU {best_iou:.2f})"
        )
    return best


def read_label_csv(src: str | Path, classes: Sequence[str]) -> list[tuple[str, str | None, float | None]]:
    """Parse a label CSV; every problem names the line and the value."""
    text = Path(src).read_text() if not isinstance(src, io.StringIO) else src.getvalue()
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise LabelerError(f"{src}: empty CSV (expected a header 'proposal_id,label[,confidence]')")
    header = [h.strip().lower() for h in rows[0]]
    if (
        header[:2] != ["proposal_id", "label"]
        or len(header) > 3
        or (len(header) == 3 and header[2] != "confidence")
    ):
        raise LabelerError(
            f"{src}: line 1: header must be 'proposal_id,label[,confidence]', got {','.join(rows[0])!r}"
        )
    out = []
    for ln, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise LabelerError(
                f"{src}: line {ln}: expected {len(header)} fields, got {len(row)} ({','.join(row)!r})"
            )
        pid, lab = row[0].strip(), row[1].strip() or None
        if not pid:
            raise LabelerError(f"{src}: line {ln}: empty proposal_id")
        if lab is not None and lab not in classes:
            raise LabelerError(f"{src}: line {ln}: unknown class {lab!r}; known: {', '.join(classes)}")
        conf = None
        if len(row) == 3 and row[2].strip():
            try:
                conf = float(row[2])
            except ValueError:
                raise LabelerError(f"{src}: line {ln}: confidence {row[2]!r} is not a number") from None
            if not 0.0 <= conf <= 1.0:
                raise LabelerError(f"{src}: line {ln}: confidence {conf} is not in [0, 1]")
        out.append((pid, lab, conf))
    return out


def import_labels(
    store: ProposalStore,
    items: Sequence[tuple[str, str | None, float | None]],
    source: str = "import",
    user: str = "",
    as_ground_truth: bool = False,
) -> dict[str, Any]:
    """Write parsed labels as one event (all or nothing: an unknown id fails the whole import)."""
    if not items:
        raise LabelerError("import: no labels in the file")
    if as_ground_truth:
        return {"ground_truth": store.set_ground_truth({p: lab for p, lab, _ in items})}
    confs = [c for _, _, c in items]
    ev = store.label_many(
        [(p, lab) for p, lab, _ in items],
        source=source,  # type: ignore[arg-type]
        confidence=None if all(c is None for c in confs) else confs,
        user=user,
        gp_model_id="imported" if source == "gp" else None,
        note="import",
    )
    return {"event_id": ev, "labelled": len(items)}


def import_file(
    store: ProposalStore, path: str | Path, user: str = "", as_ground_truth: bool = False
) -> dict[str, Any]:
    """A .csv or a COCO .json file, by extension."""
    p = Path(path)
    if not p.exists():
        raise LabelerError(f"import: {p} does not exist")
    if p.suffix.lower() == ".csv":
        items = read_label_csv(p, store.classes)
    elif p.suffix.lower() == ".json":
        items = [(a, b, c) for a, b, c in coco_labels(store, p)]
    else:
        raise LabelerError(f"import: {p}: expected a .csv or a COCO .json file")
    return import_labels(store, items, user=user, as_ground_truth=as_ground_truth)
