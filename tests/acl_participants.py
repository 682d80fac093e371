"""Run inside a network namespace by tests/weaksight/test_ops_acl.py: participants with their own certificates join the
secure router, the authorised ones do their job and the others try what the issue's attacker did (a label put,
a label request, a job claim, a model announcement, a rogue weights queryable). Prints one JSON line of what
arrived where.

    python tests/acl_participants.py ENDPOINT CLIENT_CONFIG_DIR STORE_DIR

The labeler is the real node (store, label API, job queue, status, liveliness) under the labeler identity;
the segmenter's proposals reach it, an annotator labels one, the trainer asks the real queue.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.bus import BusError, Delivery, ZenohBus  # noqa: E402
from common.messages import Ack, LabelEvent, ModelAnnouncement  # noqa: E402
from common.protocols.jobs import JobQueueClient  # noqa: E402
from services.labeler.api import RemoteLabeler  # noqa: E402
from services.labeler.node import LabelerConfig, LabelerNode  # noqa: E402
from synth.proposals import fake_proposal_set  # noqa: E402
from weaksight.ops.common import bus_config  # noqa: E402
from weaksight.ops.status import collect_status  # noqa: E402

WAIT_S = 1.5  # for what must not arrive


def main(endpoint: str, cfg_dir: Path, store: Path) -> dict:
    buses: list[ZenohBus] = []

    def join(identity: str) -> ZenohBus:
        cfg = bus_config([endpoint], None, "client", True, cfg_dir / f"client-{identity}.json5")
        buses.append(ZenohBus(cfg.model_copy(update={"query_timeout_s": 3.0})))
        return buses[-1]

    out: dict = {}
    try:
        join("nocert")
        out["nocert_joined"] = True
    except BusError:
        out["nocert_joined"] = False
    labeler, trainer, annotator, viewer = (join(i) for i in ("labeler", "trainer", "annotator", "viewer"))
    mallory = join("segmenter")  # a valid certificate, the wrong role for all of this
    k = labeler.keys
    node = LabelerNode(labeler, LabelerConfig(instance="ws", store=store, web=False, features=False))
    thread = node.run_in_thread()
    recognizer = join("recognizer")  # not the viewer: a session hears its own puts without the router
    anns = recognizer.subscribe(k.model_announce(), ModelAnnouncement, Delivery.RELIABLE)
    labels = viewer.subscribe(k.labels(), LabelEvent, Delivery.RELIABLE)
    trainer.serve(k.model_fetch("*"), lambda req: Ack(ok=True, detail="trainer weights"))
    mallory.serve(k.model_fetch("*"), lambda req: Ack(ok=True, detail="attacker weights"))
    time.sleep(1.0)  # declarations reach the router and come back to the publishers

    def put(bus: ZenohBus, key: str, msg) -> None:
        pub = bus.publisher(key, type(msg), Delivery.RELIABLE)
        deadline = time.time() + 3
        while not pub.matching() and time.time() < deadline:
            time.sleep(0.05)
        pub.put(msg)

    def drain(sub) -> list[str]:
        got, deadline = [], time.time() + WAIT_S
        while time.time() < deadline:
            m = sub.recv(0.1)
            if m is not None:
                got.append(getattr(m, "version", None) or getattr(m, "user", ""))
        return got

    def ask(bus: ZenohBus, key: str, body=None) -> list[str]:
        return [a.detail for a in bus.request(key, body, Ack, 3.0)]

    def outcome(fn) -> str:
        try:
            return str(fn())
        except BusError as e:
            return "no reply" if "no reply" in str(e) else f"refused: {e}"

    # the segmenter's job: proposals into the labeler's store
    pset = fake_proposal_set(0, n=2)[0]
    put(mallory, k.proposals("cam0"), pset)
    deadline = time.time() + 10
    while node.core.store.count() < 2 and time.time() < deadline:
        time.sleep(0.1)
    out["stored"] = node.core.store.count()
    pid = pset.proposals[0].proposal_id
    ann = dict(arch="lite", classes=["x"], sha256="ab" * 32, size_bytes=3)
    put(trainer, k.model_announce(), ModelAnnouncement(version="v0002", **ann))
    put(mallory, k.model_announce(), ModelAnnouncement(version="v6666", **ann, fetch_key="mallory/weights"))
    put(viewer, k.model_announce(), ModelAnnouncement(version="v7777", **ann))
    out["announcements"] = drain(anns)
    put(annotator, k.labels(), LabelEvent(proposal_ids=[pid], label="cans", source="gp", user="annotator"))
    put(mallory, k.labels(), LabelEvent(proposal_ids=[pid], label="cans", user="mallory"))
    out["label_api"] = {
        who: outcome(lambda b=b, who=who: RemoteLabeler(b, 3.0).label([pid], "cans", user=who)["n"])
        for who, b in [("segmenter", mallory), ("viewer", viewer), ("annotator", annotator)]
    }
    out["label_events"] = drain(labels)  # the labeler's own event for the annotator's label only
    out["labels_stored"] = [h["user"] for h in node.core.store.history(pid)]
    out["claims"] = {
        who: outcome(lambda b=b, who=who: JobQueueClient(b, who, 3.0).claim())
        for who, b in [("segmenter", mallory), ("annotator", annotator), ("trainer", trainer)]
    }
    out["weights"] = ask(recognizer, k.model_fetch("v0002"))
    out["status_seen_by_viewer"] = sorted(r["service"] for r in collect_status(viewer, 3.0))
    print(json.dumps(out), flush=True)
    node.stop()
    thread.join(10)
    for b in reversed(buses):
        b.close()
    return out


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3]))
