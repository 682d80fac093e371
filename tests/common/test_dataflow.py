"""The ports every node declares (common/dataflow.py) are the keys it really uses, and `weaksight graph`
draws the edges the running system really has.

One in-memory network runs all five nodes, each on a recording bus: frames from the bridge go through the
segmenter to the recognizer and the labeler; a labelled job goes to the trainer, whose model the recognizer
fetches and the labeler recomputes its features with. Then every key each node subscribed, published,
served or asked is compared with its declaration, both ways.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from fixtures.net import wait_until
from fixtures.paths import REPO_ROOT
from fixtures.recording_bus import RecordingBus, Use

from common.bus import MemoryBus, MemoryNetwork
from common.dataflow import Port, keys_intersect
from common.messages import Ack, LabelEvent
from common.service import Service
from synth.proposals import fake_proposal_set
from weaksight.graph import NODES, NodeSpec, edges, node_class, nodes_of, render_mermaid, render_text

torch.set_num_threads(1)

# declared ports this run does not exercise, and why
NOT_EXERCISED = {("trainer", "query", "weaksight/labeler/queue/fail"): "only when a job fails"}


def covers(pattern: str, key: str) -> bool:
    """`pattern` names every key `key` names ('*' one chunk); a '*' in `key` needs a '*' in `pattern`."""
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == b or a == "*" for a, b in zip(p, k, strict=True))


def related(kind: str, declared: str, used: str) -> bool:
    if kind in ("subscribe", "token"):
        return declared == used
    if kind == "serve":  # one queryable on api/* serves the declared verbs api/list, api/show, ...
        return covers(declared, used) or covers(used, declared)
    return covers(declared, used)  # publish, query: a concrete key the declaration allows


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    from common.model.checkpoint import save_checkpoint
    from common.model.nets import build_model
    from services.bridge.node import BridgeConfig
    from services.labeler.node import LabelerConfig
    from services.recognizer.node import RecognizerNodeConfig
    from services.segmenter.node import SegmenterNodeConfig
    from services.trainer.node import TrainerConfig
    from services.trainer.registry import ModelRecord, ModelRegistry

    tmp = tmp_path_factory.mktemp("dataflow")
    trust = {"trusted_keys": [str(tmp / "registry" / "signing.pub")]}  # the registry's own key (made below)
    configs = {  # in start order: the registry first, the bridge last (everyone listens when frames come)
        "trainer": TrainerConfig(
            instance="t1",
            registry_dir=tmp / "registry",
            work_dir=tmp / "work",
            iterations_scale=0.03,
            heartbeat_s=0.2,
            poll_s=0.1,
            progress_bar=False,
        ),
        "labeler": LabelerConfig(
            instance="l1",
            store=tmp / "store",
            web=False,
            durability="normal",
            preset="cpu",
            model_trust=trust,
        ),
        "recognizer": RecognizerNodeConfig(instance="r1", model_trust=trust),
        "segmenter": SegmenterNodeConfig(instance="s1", outbox=tmp / "outbox", resend_after_s=0.5),
        "bridge": BridgeConfig(
            instance="b1", source="synthetic:frames=2,width=320,height=240,objects=3", rate_hz=0, linger_s=0
        ),
    }
    # a deployed model the recognizer fetches at start; its features make the job's base model
    reg = ModelRegistry(tmp / "registry")
    save_checkpoint(build_model("lite", ["x", "y", "z"]), tmp / "v1.pt", {"rgb_init": "random"})
    v1 = reg.promote(
        reg.register(tmp / "v1.pt", ModelRecord(version="", arch="lite", classes=["x", "y", "z"])).version
    )
    net = MemoryNetwork()
    nodes: dict[str, Service] = {}
    threads = []
    client = MemoryBus(network=net)
    try:
        for service, cfg in configs.items():
            nodes[service] = node_class(service)(RecordingBus(network=net), cfg)
            threads.append(nodes[service].run_in_thread())
            if service == "recognizer":
                wait_until(
                    lambda: v1.version in nodes["recognizer"]._slots, 60, what="the deployed model fetched"
                )
        lab, rec, seg = nodes["labeler"], nodes["recognizer"], nodes["segmenter"]
        wait_until(lambda: seg.counters["frames"] >= 1, 120, what="a frame segmented")
        wait_until(lambda: rec.counters.get("frames", 0) >= 1, 60, what="a proposal set recognised")
        wait_until(lambda: lab.counters.get("proposals_stored", 0) >= 1, 60, what="proposals stored")
        # a set the labeler never heard of: the segmenter's outbox resends it through ingest
        missed, _ = fake_proposal_set(99, n=2)
        missed.set_id = "missed"
        seg.outbox.add("missed", seg.keys.proposals("cam0"), client.codec.encode(missed))
        wait_until(lambda: seg.outbox.stats()["resent"] >= 1, 30, what="the outbox resent a set")

        # a labelled job for the trainer
        truth: dict[str, str] = {}
        for seq in range(6):
            pset, cats = fake_proposal_set(seq, n=5, classes=("bottles", "cans", "chains"))
            assert client.request_one(client.keys.labeler_api("ingest"), pset, Ack, 10).ok
            truth.update({p.proposal_id: c for p, c in zip(pset.proposals, cats, strict=True)})
        for pid, c in truth.items():
            ack = client.request_one(
                client.keys.labeler_api("label"), LabelEvent(proposal_ids=[pid], label=c, user="test"), Ack
            )
            assert ack.ok, ack.detail
        ack = client.request_one(client.keys.labeler_api("enqueue"), None, Ack, 10)
        assert ack.ok, ack.detail
        job_id = ack.data["job"]["job_id"]
        wait_until(lambda: lab.core.queue.get(job_id).state == "done", 240, 0.2, what="the job trained")
        wait_until(
            lambda: rec.counters.get("models_loaded", 0) >= 1, 60, what="the recognizer fetched the model"
        )
        wait_until(lambda: lab.counters.get("recomputes", 0) >= 1, 120, 0.2, what="features recomputed")
    finally:
        for n in nodes.values():
            n.stop()
        for t in threads:
            t.join(30)
        client.close()
    assert not any(t.is_alive() for t in threads)
    return configs, nodes


def _ports(service: str) -> tuple[Port, ...]:
    return node_class(service).ports + Service.common_ports


def _resolved(service: str, node: Service, port: Port) -> list[str]:
    return port.resolve(node.keys, node.config, node.instance, service)


def _undeclared(service: str, node: Service) -> list[Use]:
    out = []
    for use in node.bus.uses:  # type: ignore[attr-defined]
        ok = False
        for p in _ports(service):
            if p.kind != use.kind or not any(
                related(p.kind, k, use.key) for k in _resolved(service, node, p)
            ):
                continue
            if p.kind in ("publish", "subscribe"):
                if use.message is not p.message or use.delivery != p.delivery_for(node.config):
                    continue
            elif p.kind == "serve" and None not in (p.message, use.message) and use.message is not p.message:
                continue  # a typed protocol's server (common/protocols) decodes its body itself: no bus type
            ok = True
        if not ok:
            out.append(use)
    return out


def _unused(service: str, node: Service) -> list[tuple[str, str]]:
    uses = node.bus.uses  # type: ignore[attr-defined]
    out = []
    for p in _ports(service):
        for k in _resolved(service, node, p):
            if (service, p.kind, k) in NOT_EXERCISED:
                continue
            if not any(u.kind == p.kind and related(p.kind, k, u.key) for u in uses):
                out.append((p.kind, k))
    return out


@pytest.mark.parametrize("service", list(NODES))
def test_a_node_uses_exactly_the_keys_it_declares(system, service: str):
    _configs, nodes = system
    node = nodes[service]
    assert node.errors == 0, node.last_error
    assert _undeclared(service, node) == [], f"{service} uses keys its `ports` do not declare"
    assert _unused(service, node) == [], f"{service} declares ports it never used in this run"


def test_the_graph_has_the_edges_the_running_system_had(system):
    configs, nodes = system
    observed = set()
    for a, na in nodes.items():
        for b, nb in nodes.items():
            if a == b:
                continue
            for ua in na.bus.uses:  # type: ignore[attr-defined]
                want = {"publish": "subscribe", "query": "serve"}.get(ua.kind)
                for ub in nb.bus.uses:  # type: ignore[attr-defined]
                    if ub.kind == want and keys_intersect(ub.key, ua.key):
                        observed.add((a, b, "request" if want == "serve" else "stream"))
    specs = [NodeSpec(s, s, node_class(s), configs[s]) for s in nodes]
    es, _open = edges(specs)
    drawn = {(e.src, e.dst, "request" if e.delivery == "request" else "stream") for e in es}
    assert not any(e.mismatch for e in es)
    assert observed == drawn


# --- the graph of the launch files, and docs/ARCHITECTURE.md -------------------------------------------

ROOT = REPO_ROOT


@pytest.fixture(scope="module")
def local_nodes():
    return nodes_of([ROOT / "deploy" / "local.toml"])


def _doc_block(marker: str) -> str:
    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    after = doc.split(f"<!-- {marker} -->\n", 1)[1]
    body = after.split("```", 2)[1]
    return body.split("\n", 1)[1]  # without the fence's language line


def test_the_architecture_page_shows_what_weaksight_graph_prints(local_nodes):
    assert _doc_block("weaksight graph deploy/local.toml --mermaid") == render_mermaid(local_nodes)
    assert _doc_block("weaksight graph deploy/local.toml") == render_text(local_nodes, "deploy/local.toml")


def test_the_multi_host_files_together_wire_the_same_graph_as_the_local_one(local_nodes):
    hosts = nodes_of(sorted((ROOT / "deploy" / "multi-host").glob("*.toml")))
    assert sorted(n.service for n in hosts) == sorted(n.service for n in local_nodes)
    service = {n.name: n.service for n in hosts}

    def wiring(nodes, name_of):
        es, _ = edges(nodes)
        assert not any(e.mismatch for e in es), [e for e in es if e.mismatch]
        return sorted((name_of(e.src), name_of(e.dst), e.message, e.what) for e in es)

    assert wiring(hosts, service.get) == wiring(local_nodes, lambda n: n)


def test_weaksight_graph_command(tmp_path: Path):
    from typer.testing import CliRunner

    from weaksight.cli import app

    res = CliRunner().invoke(app, ["graph", str(ROOT / "deploy" / "local.toml"), "--dot"])
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith("digraph") and '"bridge" -> "segmenter"' in res.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[[service]]\nname = "x"\nservice = "nosuch"\n')
    res = CliRunner().invoke(app, ["graph", str(bad)])
    assert res.exit_code == 2 and "nosuch" in res.output
