"""The typed request/reply protocols (common/protocols/): bad requests are refused naming the field, the
server keeps serving, selector parameters work as a body, and `weaksight schema` knows every message. The
typed Ack verbs (labeler_api.py, control.py): each client reads its verb's data model, the labeler's real
handlers answer them, and the wire is still the schema-2 `Ack` that older clients decode."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.labeler import fake_labeler, serve_labeler

from common.bus import MemoryBus, MemoryNetwork, Request
from common.messages import (
    MESSAGE_TYPES,
    Ack,
    CropPage,
    CropPageRequest,
    FeatureReply,
    FeatureRequest,
    JobReply,
    LabelEvent,
    ProposalSet,
    RegistryListing,
    WeightsChunk,
)
from common.protocols import control
from common.protocols import features as feature_protocol
from common.protocols import labeler_api as api
from common.protocols import registry as registry_protocol
from common.protocols.base import ProtocolError, Refused
from common.protocols.control import ControlClient, RecognizerState
from common.protocols.crops import CropClient
from common.protocols.features import FeatureClient
from common.protocols.jobs import JobQueueClient
from common.protocols.registry import RegistryClient, WeightsError


@pytest.fixture
def labeler(tmp_path):
    net = MemoryNetwork()
    server, client = MemoryBus(network=net), MemoryBus(network=net)
    lab, truth = fake_labeler(tmp_path / "s", sets=3, per_set=4)
    stop = serve_labeler(server, lab)
    yield lab, client
    stop()
    lab.close()


def test_job_queue_refuses_bad_requests_naming_the_field(labeler):
    lab, bus = labeler
    key = bus.keys.job_queue("heartbeat")
    rep = bus.request_one(key + "?trainer=t1", None, JobReply)  # no job_id: read from the selector
    assert not rep.ok and "JobHeartbeat.job_id" in rep.detail
    rep = bus.request_one(key + "?job_id=nope;trainer=t1", None, JobReply)
    assert not rep.ok and "unknown job 'nope'" in rep.detail
    [(_, data, err)] = bus.request_raw(key, b"\x93garbage", None)  # not msgpack: still a typed reply
    assert not err and not bus.codec.decode(data, JobReply).ok
    rep = bus.request_one(bus.keys.job_queue("claim") + "?trainer=t1;lease_s=-1", None, JobReply)
    assert not rep.ok and "JobClaim.lease_s" in rep.detail
    assert JobQueueClient(bus, "t1").claim() is None  # and it still serves: nothing queued


def test_crop_pages_by_ids_and_refusals(labeler):
    lab, bus = labeler
    ids = [r.proposal_id for r in lab.store.query()]
    lab.label(ids[:2], "cans")
    crops = CropClient(bus)
    pages = list(crops.pages(proposal_ids=ids, page=5))
    assert [p.offset for p in pages] == [0, 5, 10] and pages[-1].next_offset is None
    items = [i for p in pages for i in p.items]
    assert [i.proposal_id for i in items] == ids and items[0].label == "cans" and items[0].source == "manual"
    np.testing.assert_array_equal(items[3].rgb, lab.store.crops(lab.store.get(ids[3]))[0])
    with pytest.raises(Refused, match="give job_id or proposal_ids"):
        crops.page(CropPageRequest())
    with pytest.raises(Refused, match="unknown proposal 'x/y/0/0'"):
        crops.page(CropPageRequest(proposal_ids=["x/y/0/0"]))
    rep = bus.request_one(bus.keys.labeler_api("crops") + "?limit=9999;proposal_ids=a", None, CropPage)
    assert not rep.ok and "CropPageRequest.limit" in rep.detail
    rep = bus.request_one(bus.keys.labeler_api("crops") + f"?proposal_ids={ids[0]},{ids[1]}", None, CropPage)
    assert rep.ok and [i.proposal_id for i in rep.items] == ids[:2]


def test_weights_download_checks_size_and_sha_and_resolves_aliases():
    net = MemoryNetwork()
    server, bus = MemoryBus(network=net), MemoryBus(network=net)
    files = {"v0001": bytes(range(256)) * 40, "v0002": b"x" * 10_001}
    aliases = {"deployed": "v0002"}
    sha = {v: __import__("hashlib").sha256(b).hexdigest() for v, b in files.items()}
    chunk = 3000

    def on_chunk(version, req):
        v = aliases.get(version, version)
        if v not in files:
            raise ValueError(f"version: unknown {version!r}")
        blob = files[v]
        n = -(-len(blob) // chunk)
        if req.index >= n:
            raise ValueError(f"index: {req.index} is outside 0..{n - 1}")
        data = blob[req.index * chunk : (req.index + 1) * chunk]
        return WeightsChunk(
            version=v,
            index=req.index,
            num_chunks=n,
            chunk_bytes=chunk,
            size_bytes=len(blob),
            sha256=sha[v],
            data=data,
        )

    server.serve(server.keys.model_fetch("*"), registry_protocol.weights_server(server.codec, on_chunk))
    client = RegistryClient(bus)
    blob, rec = client.fetch_bytes(bus.keys.model_fetch("deployed"))
    assert blob == files["v0002"] and rec.version == "v0002" and rec.sha256 == sha["v0002"]
    blob, _ = client.fetch_bytes(bus.keys.model_fetch("v0001"))
    assert blob == files["v0001"]
    with pytest.raises(WeightsError, match="sha256"):
        client.fetch_bytes(bus.keys.model_fetch("v0001"), expected_sha256="0" * 64)
    with pytest.raises(Refused, match="unknown 'v0009'"):
        client.fetch_bytes(bus.keys.model_fetch("v0009"))
    rep = bus.request_one(bus.keys.model_fetch("v0001") + "?index=x", None, WeightsChunk)
    assert not rep.ok and "WeightsChunkRequest.index" in rep.detail
    with pytest.raises(ProtocolError, match="no reply"):
        RegistryClient(MemoryBus(network=MemoryNetwork())).fetch_bytes(bus.keys.model_fetch("v0001"))
    with pytest.raises(ProtocolError, match="no reply"):
        client.list()  # nobody serves the registry api here


def test_feature_server_answers_an_undecodable_request_with_an_error():
    net = MemoryNetwork()
    server, bus = MemoryBus(network=net), MemoryBus(network=net)

    def fn(m: FeatureRequest) -> FeatureReply:
        f = np.ones((len(m.rgb_crops), 4), np.float16)
        return FeatureReply(request_id=m.request_id, model_version="m1", features=f, block_dims=(2, 2))

    server.serve(server.keys.features("r"), feature_protocol.server(server.codec, fn, lambda: "m1"))
    feats, version, dims = FeatureClient(bus, "r")(
        np.zeros((3, 8, 8, 3), np.uint8), np.zeros((3, 8, 8), np.uint16), 0.001
    )
    assert feats.shape == (3, 4) and version == "m1" and dims == (2, 2)
    rep = bus.request_one(bus.keys.features("r"), None, FeatureReply)
    assert "FeatureRequest.rgb_crops" in rep.error and rep.model_version == "m1"


def test_every_protocol_message_is_in_the_schema():
    for kind in (
        "JobClaim",
        "JobHeartbeat",
        "JobComplete",
        "JobFail",
        "JobReply",
        "CropPageRequest",
        "CropPage",
    ):
        assert kind in MESSAGE_TYPES
    for kind in ("RegistryList", "RegistryListing", "RegistryVersion", "RegistryRecord"):
        assert kind in MESSAGE_TYPES
    assert "WeightsChunkRequest" in MESSAGE_TYPES and MESSAGE_TYPES["WeightsChunk"] is WeightsChunk
    assert RegistryListing.model_json_schema()["properties"]["models"]["type"] == "array"


def test_labeler_verbs_answer_their_typed_data(labeler):
    lab, bus = labeler
    c = api.LabelerApiClient(bus, timeout=10)
    rep = c.report()
    assert isinstance(rep, api.ReportData) and rep.n_proposals == 12 and rep.feature_model == "fake-v1"
    page = c.list(offset=2, limit=5)
    assert isinstance(page, api.ListData) and (page.total, page.offset, len(page.items)) == (12, 2, 5)
    ids = [i["proposal_id"] for i in c.list(limit=12).items]
    done = c.label(LabelEvent(proposal_ids=ids[:2], label="cans", user="tester"))
    assert isinstance(done, api.LabelData) and done.n == 2
    shown = c.show(ids[0])
    assert shown.item["proposal_id"] == ids[0] and shown.history[-1]["label"] == "cans"
    undone = c.undo(None, None, None)
    assert undone.event_id == done.event_id and sorted(undone.proposal_ids) == sorted(ids[:2])
    assert c.capture("vid0", "cans").model_dump(include={"video", "label", "captures"}) == {
        "video": "vid0",
        "label": "cans",
        "captures": 1,
    }
    assert c.jobs(None).jobs == [] and len(c.suggest(3, None).items) == 3
    again = c.ingest(ProposalSet(camera_id="synth", seq=0, video="vid0", image_size=(48, 64), proposals=[]))
    assert isinstance(again, api.IngestData) and again.new == [] and again.duplicate == []


def test_labeler_refusals_name_the_field_and_the_wire_is_still_ack(labeler):
    lab, bus = labeler
    c = api.LabelerApiClient(bus, timeout=10)
    with pytest.raises(Refused, match="source: 'gp' labels come only"):
        c.label(LabelEvent(proposal_ids=["a/b/0/0"], label="cans", source="gp", user="x"))
    with pytest.raises(Refused, match="user: a label must name its annotator"):
        c.label(LabelEvent(proposal_ids=["a/b/0/0"], label="cans", user=" "))
    with pytest.raises(Refused, match="unknown proposal"):
        c.show("x/y/0/0")
    # an older client asks with a plain Ack and reads the dict: the same keys, the same detail
    ids = [r.proposal_id for r in lab.store.query()]
    ack = bus.request_one(
        bus.keys.labeler_api("label"), LabelEvent(proposal_ids=ids[:3], label="cans", user="old"), Ack, 10
    )
    assert ack.ok and ack.detail == "labelled 3" and set(ack.data) == {"event_id", "n"} and ack.data["n"] == 3
    ack = bus.request_one(api.selector(bus.keys.labeler_api("list"), limit=1), None, Ack, 10)
    assert ack.ok and ack.data["total"] == 12 and len(ack.data["items"]) == 1
    assert c.report().labels  # and it still serves after the refusals


def test_labeler_server_checks_body_and_data_and_keeps_extra_fields():
    refused: list[str] = []
    handle = api.server(
        "ingest", lambda req: {"new": ["a"], "duplicate": [], "added_later": 7}, (), refused.append
    )
    req = Request(
        key="weaksight/labeler/api/ingest",
        params={},
        msg=LabelEvent(proposal_ids=["a"], label="cans"),
        payload=b"",
    )
    ack = handle(req)
    assert (
        not ack.ok
        and ack.detail == "ingest: the request body must be a ProposalSet"
        and refused == [ack.detail]
    )
    ok = handle(
        Request(key=req.key, params={}, msg=ProposalSet(camera_id="c", seq=0, image_size=(2, 2)), payload=b"")
    )
    assert ok.ok and ok.data == {"new": ["a"], "duplicate": [], "added_later": 7}
    assert api.IngestData.model_validate(ok.data).model_extra == {"added_later": 7}
    broken = api.server("label", lambda req: {"n": 1}, ())  # no event_id: a server bug, not a refusal
    with pytest.raises(ValueError, match="event_id"):
        broken(Request(key="k", params={}, msg=LabelEvent(proposal_ids=["a"], label="cans"), payload=b""))


def test_recognizer_control_client_and_server():
    net = MemoryNetwork()
    server, bus = MemoryBus(network=net), MemoryBus(network=net)
    state = {"version": "v0002", "previous": "v0001"}
    calls: list[tuple[str, dict]] = []

    def now() -> RecognizerState:
        return RecognizerState(
            instance="rec0",
            model_version=state["version"],
            model_is_default=False,
            previous=state["previous"],
            arch="lite",
            classes=["a", "b"],
        )

    def rollback(params) -> str:
        calls.append(("rollback", dict(params)))
        if state["previous"] is None:
            raise ValueError("rollback: no previous version")
        state["version"], state["previous"] = state["previous"], None
        return f"staged rollback to {state['version']}"

    def deploy(params) -> str:
        calls.append(("deploy", dict(params)))
        return f"fetching {params['version']}"

    server.serve(server.keys.recognizer_control("rec0"), control.server(now, rollback, deploy))
    c = ControlClient(bus, timeout=5)
    [st] = c.status("*")
    assert (
        st.ok
        and st.detail == "running v0002"
        and st.state.previous == "v0001"
        and st.state.classes == ["a", "b"]
    )
    [rb] = c.rollback("rec0")
    assert (
        rb.ok and rb.detail == "staged rollback to v0001" and rb.state.model_version == "v0002"
    )  # state before
    [again] = c.rollback("rec0")
    assert (
        not again.ok
        and again.detail == "rollback: no previous version"
        and again.state.model_version == "v0001"
    )
    [dep] = c.deploy("rec0", "v0007", fetch_key="k/v0007")
    assert (
        dep.ok
        and dep.detail == "fetching v0007"
        and calls[-1] == ("deploy", {"action": "deploy", "version": "v0007", "fetch_key": "k/v0007"})
    )
    [bad] = c.ask("rec0", "explode")
    assert not bad.ok and "action: unknown 'explode'" in bad.detail
    ack = bus.request_one(bus.keys.recognizer_control("rec0") + "?action=status", None, Ack)  # older tools
    assert ack.ok and ack.data["model_version"] == "v0001" and ack.data["instance"] == "rec0"
    with pytest.raises(Exception, match="no recognizer answered"):
        ControlClient(bus, timeout=0.2).status("nobody")
