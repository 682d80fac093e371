"""What `weaksight bench chaos` floods and how it checks each service afterwards (bench/chaos.py runs it)."""

from __future__ import annotations

import time
from typing import Any

from common.bus import Delivery
from common.messages import (
    Ack,
    FeatureReply,
    JobReply,
    LabelEvent,
    Message,
    ModelAnnouncement,
    ProposalSet,
    SemanticResult,
)

SETTLE_S = 120.0  # how long the services may take to count a flood that is still in their inboxes
VALID_SEQ = 10**6


def flood_plan(bus: Any) -> dict[str, tuple[str, str, list[tuple[str, str]]]]:
    """key -> (message type, 'stream' | 'query', [(service, delivery)] that take it)."""
    from bench.chaos import CAMERA

    k = bus.keys
    return {
        k.frame(CAMERA): ("Frame", "stream", [("segmenter", "latest")]),
        k.proposals(CAMERA): ("ProposalSet", "stream", [("recognizer", "latest"), ("labeler", "reliable")]),
        k.model_announce(): (
            "ModelAnnouncement",
            "stream",
            [("recognizer", "newest"), ("labeler", "newest")],
        ),
        k.features("chaos-recognizer"): ("FeatureRequest", "query", [("recognizer", "request")]),
        k.labeler_api("ingest"): ("ProposalSet", "query", [("labeler", "request")]),
        k.labeler_api("label"): ("LabelEvent", "query", [("labeler", "request")]),
        k.job_queue("claim"): ("JobClaim", "query", [("labeler", "request")]),
    }


def _counted(st: Any, key: str) -> tuple[int, int]:
    """(rejected at decode, never decoded): overwritten (keep-newest) or coalesced (newest per publisher)."""
    c = st.counters
    gone = c.get(f"in.{key}.dropped", 0) + c.get(f"in.{key}.coalesced", 0)
    return int(c.get(f"in.{key}.rejected", 0)), int(gone)


def after_flood(svc, plan, n, before, rss0, tmpl, sent_kinds, wait, rss_mb) -> list[dict[str, Any]]:
    """Per (service, key): counted, alive, memory, and a valid message through after the flood."""
    from bench.chaos import VALID_WITHIN_S

    # 1. every payload counted (a reliable inbox may still be draining: give it time)
    def settled() -> bool:
        for key, (_m, _h, targets) in plan.items():
            for name, _d in targets:
                r, d = _counted(svc.status(name), key)
                r0, d0 = _counted(before[name], key)
                if (r - r0) + (d - d0) < n:
                    return False
        return True

    settle_s = wait(settled, SETTLE_S)
    after = {name: svc.status(name) for name in svc.NAMES}
    rss = {name: rss_mb(p.pid) for name, p in svc.procs.items()}
    valid = _valid_checks(svc, plan, tmpl, wait)
    rows = []
    for key, (msg_kind, _how, targets) in plan.items():
        for name, delivery in targets:
            r, d = _counted(after[name], key)
            r0, d0 = _counted(before[name], key)
            alive = svc.procs[name].poll() is None
            growth = round(rss[name] - rss0[name], 1)
            v = valid.get((name, key))
            row = {
                "service": name,
                "key": key.split("/", 1)[1],
                "message": msg_kind,
                "delivery": delivery,
                "sent": n,
                "rejected": r - r0,
                "dropped": d - d0,
                "alive": alive,
                "rss_growth_mb": growth,
                "valid_s": None if v is None else round(v, 3),
                "settle_s": None if settle_s is None else round(settle_s, 2),
            }
            row["ok"] = bool(
                alive
                and row["rejected"] + row["dropped"] == n
                and growth < 100
                and v is not None
                and v <= VALID_WITHIN_S
            )
            rows.append(row)
    return rows


def _valid_checks(svc, plan, tmpl, wait) -> dict[tuple[str, str], float | None]:
    """Seconds from sending one valid message to seeing it processed, per (service, key)."""
    from bench.chaos import CAMERA, VALID_WAIT_S

    bus, k, out = svc.bus, svc.bus.keys, {}
    # a frame -> the segmenter's ProposalSet
    sets = bus.subscribe(k.proposals(CAMERA), ProposalSet, Delivery.RELIABLE, depth=64)
    semantic = bus.subscribe(k.semantic(CAMERA), SemanticResult, Delivery.RELIABLE, depth=64)
    time.sleep(0.3)  # let the subscriptions reach the services
    frame = _scene_frame()
    t0 = time.monotonic()
    bus.publisher(k.frame(CAMERA), type(frame), Delivery.LATEST).put(frame)
    out[("segmenter", k.frame(CAMERA))] = _seen(sets, lambda m: m.seq == frame.seq, t0, VALID_WAIT_S)
    # a proposal set -> a SemanticResult (recognizer) and stored proposals (labeler)
    pset = tmpl["ProposalSet"].model_copy(update={"seq": VALID_SEQ + 1})
    stored0 = svc.status("labeler").counters.get("proposals_stored", 0)
    t0 = time.monotonic()
    bus.publisher(k.proposals(CAMERA), ProposalSet).put(pset)
    out[("recognizer", k.proposals(CAMERA))] = _seen(semantic, lambda m: m.seq == pset.seq, t0, VALID_WAIT_S)
    got = wait(lambda: svc.status("labeler").counters.get("proposals_stored", 0) > stored0, VALID_WAIT_S)
    out[("labeler", k.proposals(CAMERA))] = None if got is None else time.monotonic() - t0
    # an announcement -> received by both
    key = k.model_announce()
    recv0 = {n: svc.status(n).counters.get(f"in.{key}.received", 0) for n in ("recognizer", "labeler")}
    t0 = time.monotonic()
    bus.publisher(key, ModelAnnouncement).put(tmpl["ModelAnnouncement"])
    for name in recv0:
        got = wait(
            lambda n=name: svc.status(n).counters.get(f"in.{key}.received", 0) > recv0[n], VALID_WAIT_S
        )
        out[(name, key)] = None if got is None else time.monotonic() - t0
    # requests: one valid each, answered without a refusal
    ingest = tmpl["ProposalSet"].model_copy(update={"seq": VALID_SEQ + 2, "video": "chaos-valid"})
    ingest.proposals = [p.model_copy(update={"proposal_id": "chaos/valid/0/0"}) for p in ingest.proposals]
    calls: list[tuple[str, str, Message, type, Any]] = [
        ("recognizer", k.features("chaos-recognizer"), tmpl["FeatureRequest"], FeatureReply, lambda r: not r.error),
        ("labeler", k.labeler_api("ingest"), ingest, Ack, lambda r: r.ok),
        ("labeler", k.labeler_api("label"), LabelEvent(proposal_ids=["chaos/valid/0/0"], label="cans", user="chaos"), Ack, lambda r: r.ok),
        ("labeler", k.job_queue("claim"), tmpl["JobClaim"], JobReply, lambda r: r.ok),
    ]  # fmt: skip
    for name, key, msg, reply_type, good in calls:
        t0 = time.monotonic()
        try:
            replies = bus.request(key, msg, reply_type, 5.0)
        except Exception:
            replies = []
        dt = time.monotonic() - t0
        out[(name, key)] = dt if replies and good(replies[0]) else None
    sets.close()
    semantic.close()
    return out


def _seen(sub, match, t0: float, limit: float) -> float | None:
    while time.monotonic() - t0 < limit:
        m = sub.recv(max(0.0, limit - (time.monotonic() - t0)))
        if m is not None and match(m):
            return time.monotonic() - t0
    return None


def _scene_frame():
    from bench.chaos import CAMERA
    from synth.testscenes import render, tabletop_scene

    frame, _ = render(tabletop_scene(3, seed=1), width=320, height=240, noise_m=0.001)
    return frame.model_copy(update={"camera_id": CAMERA, "seq": VALID_SEQ})
