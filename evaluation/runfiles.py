"""What a demo run keeps for offline evaluation (`weaksight eval curve RUN`, re-scoring): the test ProposalSets
and semantic results it captured from the bus, the manual labels, and each stored proposal's ground truth.

Layout under ``<run>/eval/``::

    test_sets.msgpack   msgpack list of codec-encoded ProposalSets (crops as PNG, point samples dropped)
    semantic.msgpack    msgpack list of codec-encoded SemanticResults (maps and clouds dropped)
    labels.json         {"manual": {proposal_id: category}, "captures": {video: category}, ...}
    truth.json          {proposal_id: [category or null, iou, clean]} for the stored training proposals
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgpack

from common.codec import Codec, decode
from common.messages import ProposalSet, SemanticResult

EVAL_DIR = "eval"
TEST_SETS = "test_sets.msgpack"
SEMANTIC = "semantic.msgpack"
LABELS = "labels.json"
TRUTH = "truth.json"
_CODEC = Codec(color="png", depth="png")  # lossless: the crops decode to exactly what the services saw


def save_messages(path: Path, msgs: Sequence[Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(msgpack.packb([_CODEC.encode(m) for m in msgs], use_bin_type=True))
    tmp.replace(path)


def load_messages(path: Path, cls: type) -> list[Any]:
    if not path.exists():
        raise FileNotFoundError(f"{path}: not found (written by `weaksight demo` in its output folder)")
    return [decode(b, cls) for b in msgpack.unpackb(path.read_bytes(), raw=False)]


def slim_set(ps: ProposalSet) -> ProposalSet:
    """A ProposalSet without the point samples (only the 3-D cloud uses them; they dominate the size)."""
    return ps.model_copy(update={"proposals": [p.model_copy(update={"points": None}) for p in ps.proposals]})


def slim_result(s: SemanticResult) -> SemanticResult:
    return s.model_copy(update={"label_map": None, "confidence_map": None, "cloud": None})


def save_run(
    out: Path,
    test_sets: Sequence[ProposalSet],
    semantic: Sequence[SemanticResult],
    labels: dict[str, Any],
    truth: dict[str, Any],
) -> Path:
    d = Path(out) / EVAL_DIR
    save_messages(d / TEST_SETS, [slim_set(p) for p in test_sets])
    save_messages(d / SEMANTIC, [slim_result(s) for s in semantic])
    (d / LABELS).write_text(json.dumps(labels, indent=1))
    (d / TRUTH).write_text(json.dumps(truth))
    return d


def load_test_sets(run: Path) -> list[ProposalSet]:
    return load_messages(Path(run) / EVAL_DIR / TEST_SETS, ProposalSet)


def load_semantic(run: Path) -> list[SemanticResult]:
    return load_messages(Path(run) / EVAL_DIR / SEMANTIC, SemanticResult)


def load_json(run: Path, name: str) -> dict[str, Any]:
    p = Path(run) / EVAL_DIR / name
    if not p.exists():
        raise FileNotFoundError(f"{p}: not found (written by `weaksight demo` in its output folder)")
    return json.loads(p.read_text())
