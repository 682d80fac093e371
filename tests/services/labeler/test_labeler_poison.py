"""A poison proposal (one whose crop every recognizer refuses) gets MAX_FEATURE_ATTEMPTS tries and is then
recorded as failed in the store; the rest of its batch gets features, and nothing is retried forever, not even
by the feature queue a restarted labeler rebuilds from the store."""

from __future__ import annotations

import numpy as np
from fixtures.labeler import fake_feature_fn
from fixtures.net import wait_until

import services.labeler.node as labeler_node
from common.bus import MemoryBus, MemoryNetwork
from common.limits import MAX_FEATURE_ATTEMPTS
from common.protocols.base import Refused
from services.labeler.core import Labeler, LabelerSettings
from services.labeler.node import LabelerConfig, LabelerNode
from synth.proposals import fake_proposal_set

POISON = 7  # a crop of all 7s is what this fake recognizer refuses


def refusing_fn():
    fn, calls = fake_feature_fn(), []

    def call(rgb, depth, scale):
        calls.append(len(rgb))
        if (rgb.reshape(len(rgb), -1) == POISON).all(axis=1).any():
            raise Refused("features: rgb_crops: crop refused by the recognizer")
        return fn(rgb, depth, scale)

    return call, calls


def test_a_poison_proposal_is_given_up_on_and_the_rest_get_features(tmp_path, monkeypatch):
    monkeypatch.setattr(labeler_node, "FEATURE_RETRY_S", 0.01)
    fn, calls = refusing_fn()
    core = Labeler(
        tmp_path / "s", LabelerSettings(durability="normal", features_on_ingest=False), feature_fn=fn
    )
    pset, _ = fake_proposal_set(0, n=4)
    bad = pset.proposals[2]
    pset.proposals[2] = bad.model_copy(update={"rgb_crop": np.full_like(bad.rgb_crop, POISON)})
    net = MemoryNetwork()
    node = LabelerNode(MemoryBus(network=net), LabelerConfig(store=tmp_path / "s", web=False), core=core)
    t = node.run_in_thread()
    try:
        node._ingest_many([pset])
        assert wait_until(lambda: node.counters.get("features_failed", 0) == 1, timeout=20)
        failed = core.store.feature_failed()
        assert [f["proposal_id"] for f in failed] == [bad.proposal_id]
        assert failed[0]["attempts"] == MAX_FEATURE_ATTEMPTS and "crop refused" in failed[0]["reason"]
        fm = core.features.current()
        ok = [r.id - 1 for r in core.store.query() if r.proposal_id != bad.proposal_id]
        assert fm is not None and fm.has(ok).all()
        n = len(calls)
        node.stop_event.wait(0.3)
        assert len(calls) == n, "a proposal given up on is not retried"
        assert core.report()["features_failed"] == 1
    finally:
        node.stop()
        t.join(10)
        node.bus.close()
    # a restart rebuilds the feature queue from the store (issue 15) but skips what was given up on
    core2 = Labeler(
        tmp_path / "s", LabelerSettings(durability="normal", features_on_ingest=False), feature_fn=fn
    )
    node2 = LabelerNode(MemoryBus(network=net), LabelerConfig(store=tmp_path / "s", web=False), core=core2)
    t2 = node2.run_in_thread()
    try:
        assert wait_until(lambda: "features_resumed" in node2.counters, timeout=20)
        assert node2.counters["features_resumed"] == 0
        assert node2.counters["features_resume_skipped_failed"] == 1
        n = len(calls)
        node2.stop_event.wait(0.3)
        assert len(calls) == n, "the poison proposal is not retried after a restart"
    finally:
        node2.stop()
        t2.join(10)
        node2.bus.close()
