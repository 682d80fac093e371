"""The typed request/reply protocols (common/protocols/): bad requests are refused naming the field, the
server keeps serving, selector parameters work as a body, and `weaksight schema` knows every message."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.labeler import fake_labeler, serve_labeler

from common.bus import MemoryBus, MemoryNetwork
from common.messages import (
    MESSAGE_TYPES,
    CropPage,
    CropPageRequest,
    FeatureReply,
    FeatureRequest,
    JobReply,
    RegistryListing,
    WeightsChunk,
)
from common.protocols import features as feature_protocol
from common.protocols import registry as registry_protocol
from common.protocols.base import ProtocolError, Refused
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
