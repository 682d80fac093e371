"""The contract's bounds (common/limits.py, common/messages.py): each field's limit refuses nonsense with the
field named; a sender's attachment is believed only as far as it is plausible; refusals are counted by reason
in the service status."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from common import limits as L
from common.bus import Delivery, MemoryBus, MemoryNetwork, StreamStats
from common.codec import Codec, CodecError
from common.config import ServiceConfig
from common.inbox import FifoInbox, LatestInbox, NewestInbox
from common.messages import (
    CameraIntrinsics,
    FeatureReply,
    FeatureRequest,
    Frame,
    JobClaim,
    LabelEvent,
    ModelAnnouncement,
    Proposal,
    ProposalAck,
    ProposalSet,
    RLEMask,
    ServiceStatus,
)
from common.service import Service
from synth.proposals import make_proposal, make_set

K = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
CODEC = Codec()


def frame(**over) -> dict:
    f = dict(camera_id="c", seq=1, intrinsics=K, color=np.zeros((48, 64, 3), np.uint8))
    f["depth"] = np.zeros((48, 64), np.uint16)
    return f | over


def proposal(**over) -> dict:
    return dict(make_proposal(0, (2, 2, 20, 20))) | over


FRAME_BAD = [
    ({"seq": -1}, "seq"),
    ({"seq": 2**64}, "seq"),
    ({"depth_scale": 0.0}, "depth_scale"),
    ({"depth_scale": math.inf}, "depth_scale"),
    ({"depth_scale": math.nan}, "depth_scale"),
    ({"stamp": math.nan}, "stamp"),
    ({"pose": [[0.0] * 4] * 3}, "pose"),
    ({"pose": [[math.nan] * 4] * 4}, "pose"),
    ({"intrinsics": K.model_copy(update={"width": 2**31}).model_dump()}, "width"),
    ({"intrinsics": {**K.model_dump(), "height": -1}}, "height"),
    ({"intrinsics": {**K.model_dump(), "cx": math.inf}}, "cx"),
    ({"color": np.zeros((48, 64), np.uint8)}, "color"),
    ({"color": np.zeros((48, 64, 3), np.float32)}, "color"),
    ({"depth": np.zeros((48, 60), np.uint16)}, "depth"),
    ({"depth": np.zeros((48, 64), np.float32)}, "depth"),
    ({"camera_id": "x" * (L.MAX_NAME + 1)}, "camera_id"),
]


@pytest.mark.parametrize("over,field", FRAME_BAD, ids=[f for _, f in FRAME_BAD])
def test_frame_bounds_name_the_field(over, field):
    with pytest.raises(ValidationError, match=field):
        Frame(**frame(**over))
    Frame(**frame())  # the unmodified frame is fine


PROPOSAL_BAD = [
    ({"centroid": (0.0, math.nan, 1.0)}, "centroid"),
    ({"centroid": (0.0, 0.0, 1e9)}, "centroid"),
    ({"extent": (0.1, -1.0, 0.1)}, "extent"),
    ({"score": math.inf}, "score"),
    ({"num_points": -1}, "num_points"),
    ({"box": (-1, 0, 4, 4)}, "box"),
    ({"rgb_crop": np.zeros((1, 1, 3), np.uint8), "depth_crop": np.zeros((1, 1), np.uint16)}, "rgb_crop"),
    ({"rgb_crop": np.zeros((32, 30, 3), np.uint8)}, "rgb_crop"),
    ({"depth_crop": np.zeros((16, 16), np.uint16)}, "depth_crop"),
    ({"depth_crop": np.zeros((32, 32), np.float32)}, "depth_crop"),
    ({"points": np.full((5, 3), np.nan, np.float32)}, "points"),
    ({"points": np.zeros((5, 2), np.float32)}, "points"),
    ({"mask": {"size": (48, 64), "counts": np.array([5, 6], np.uint32)}}, "counts"),
    ({"mask": {"size": (48, 64), "counts": np.array([48 * 64 + 5, -5], np.int64)}}, "counts"),
    ({"mask": {"size": (16000, 16000), "counts": np.array([16000**2], np.uint64)}}, "size"),
]


@pytest.mark.parametrize("over,field", PROPOSAL_BAD, ids=[f for _, f in PROPOSAL_BAD])
def test_proposal_bounds_name_the_field(over, field):
    with pytest.raises(ValidationError, match=field):
        Proposal(**proposal(**over))


def test_proposal_set_is_consistent_with_its_image():
    good = make_proposal(0, (2, 2, 20, 20))
    make_set([good])  # (48, 64)
    with pytest.raises(ValidationError, match="image_size"):
        ProposalSet(camera_id="c", seq=0, image_size=(16000, 16000))
    with pytest.raises(ValidationError, match=r"mask\.size"):
        make_set([good], image_size=(96, 128))
    with pytest.raises(ValidationError, match="image_size"):
        ProposalSet(camera_id="c", seq=0, image_size=(48, 64), intrinsics=K.model_copy(update={"width": 32}))
    far = make_proposal(0, (2, 2, 20, 20)).model_copy(update={"box": (2, 2, 200, 20)})
    with pytest.raises(ValidationError, match=r"proposals\.0\.box"):
        make_set([far])
    with pytest.raises(ValidationError, match="proposals"):
        ProposalSet(camera_id="c", seq=0, image_size=(48, 64), proposals=[good] * (L.MAX_PROPOSALS + 1))
    with pytest.raises(ValidationError, match="depth_scale"):
        ProposalSet(camera_id="c", seq=0, image_size=(48, 64), depth_scale=math.inf)
    ProposalSet(camera_id="c", seq=0, image_size=(0, 0), status="error", error="bad frame")  # error sets


def test_the_83_byte_giant_proposal_set_is_refused_at_decode():
    """The issue's attack: a tiny set claiming a 16000 x 16000 image never reaches np.zeros(h * w)."""
    body = {
        "kind": "ProposalSet",
        "schema_version": 2,
        "camera_id": "c",
        "seq": 0,
        "image_size": [16000, 16000],
    }
    data = msgpack.packb(body)
    assert len(data) < 100
    with pytest.raises(CodecError, match=r"ProposalSet\.image_size"):
        CODEC.decode(data, ProposalSet)


def test_feature_request_and_reply_bounds():
    rgb, dep = np.zeros((2, 16, 16, 3), np.uint8), np.zeros((2, 16, 16), np.uint16)
    FeatureRequest(rgb_crops=rgb, depth_crops=dep)
    with pytest.raises(ValidationError, match="depth_crops"):
        FeatureRequest(rgb_crops=rgb, depth_crops=dep[:1])
    with pytest.raises(ValidationError, match="proposal_ids"):
        FeatureRequest(rgb_crops=rgb, depth_crops=dep, proposal_ids=["a"])
    with pytest.raises(ValidationError, match="depth_scale"):
        FeatureRequest(rgb_crops=rgb, depth_crops=dep, depth_scale=-1)
    f = np.zeros((2, 8), np.float16)
    FeatureReply(request_id="r", model_version="v", features=f, block_dims=(4, 4))
    with pytest.raises(ValidationError, match="block_dims"):
        FeatureReply(request_id="r", model_version="v", features=f, block_dims=(4, 5))
    with pytest.raises(ValidationError, match="NaN"):
        FeatureReply(request_id="r", model_version="v", features=f + np.nan, block_dims=(4, 4))


def test_labels_announcements_and_claims_bounds():
    with pytest.raises(ValidationError, match="confidence"):
        LabelEvent(proposal_ids=["a"], label="cans", source="gp", confidence=math.nan)
    with pytest.raises(ValidationError, match="confidence"):
        LabelEvent(proposal_ids=["a"], label="cans", source="gp", confidence=1.5)
    ann = dict(version="v1", arch="lite", classes=["a"])
    ModelAnnouncement(**ann, metrics={"loss": math.nan})  # a reported figure may be NaN
    with pytest.raises(ValidationError, match="size_bytes"):
        ModelAnnouncement(**ann, size_bytes=-1)
    with pytest.raises(ValidationError, match="sha256"):
        ModelAnnouncement(**ann, sha256="not-hex")
    with pytest.raises(ValidationError, match="lease_s"):
        JobClaim(trainer="t", lease_s=math.inf)


def test_outbox_set_ids_and_acks_bounds():
    make_set([make_proposal(0, (2, 2, 20, 20))]).model_copy(update={"set_id": "a" * L.MAX_SET_ID})
    with pytest.raises(ValidationError, match="set_id"):
        ProposalSet(camera_id="c", seq=0, image_size=(48, 64), set_id="a" * (L.MAX_SET_ID + 1))
    ProposalAck(set_ids=["a" * 32] * L.MAX_ACK_IDS, labeler="l1")
    with pytest.raises(ValidationError, match="set_ids"):
        ProposalAck(set_ids=["a"] * (L.MAX_ACK_IDS + 1))
    with pytest.raises(ValidationError, match="set_ids"):
        ProposalAck(set_ids=["a" * (L.MAX_SET_ID + 1)])
    with pytest.raises(ValidationError, match="labeler"):
        ProposalAck(labeler="x" * (L.MAX_NAME + 1))
    with pytest.raises(ValidationError, match="stamp"):
        ProposalAck(stamp=math.nan)


def test_mask_rle_runs_must_cover_the_image_exactly():
    RLEMask(size=(4, 4), counts=np.array([3, 10, 3], np.uint32))
    with pytest.raises(ValidationError, match="sum to 16"):
        RLEMask(size=(4, 4), counts=np.array([3, 10], np.uint32))
    with pytest.raises(ValidationError, match="1-d integer"):
        RLEMask(size=(4, 4), counts=np.array([16.0]))


def test_reason_of_groups_list_indices_and_bounds_the_reasons():
    assert L.reason_of("ProposalSet.proposals.3.centroid.1: Input should be finite") == (
        "ProposalSet.proposals.*.centroid.*"
    )
    assert L.reason_of("message: not valid msgpack") == "message"
    c = L.ReasonCounter(limit=2)
    for r in ("a", "b", "c", "d", "a"):
        c.add(r)
    assert c.counts == {"a": 2, "b": 1, "other": 2} and c.total == 5


# --- attachments: a sender's word about itself --------------------------------------------------------


def att(pid: str, seq: int) -> bytes:
    return msgpack.packb(["ws1", pid, seq, 0.0])


# every inbox kind (common/inbox.py) shares the base's sequence accounting
INBOXES = {
    "latest": lambda depth, stats: LatestInbox(depth, stats),
    "newest": lambda depth, stats: NewestInbox(depth, stats),
    "fifo": lambda depth, stats: FifoInbox(depth, stats, None, 1 << 20),
}


@pytest.mark.parametrize("kind", sorted(INBOXES))
def test_an_implausible_sequence_jump_is_not_counted_as_lost(kind):
    stats = StreamStats()
    inbox = INBOXES[kind](4, stats)
    for seq in (0, 1, 5):  # a real gap of 3
        inbox.push(("k", b"", att("p", seq)))
    inbox.push(("k", b"", att("p", 10**12)))  # the spoofed attachment of the issue
    assert stats.lost == 3 and stats.seq_jumps == 1


@pytest.mark.parametrize("kind", sorted(INBOXES))
def test_invented_publisher_ids_do_not_grow_memory(kind):
    stats = StreamStats()
    inbox = INBOXES[kind](1, stats)
    for i in range(L.MAX_PUBLISHERS + 500):
        inbox.push(("k", b"", att(f"pub{i}" + "x" * 1000, 5)))
    assert len(inbox.last_seq) <= L.MAX_PUBLISHERS
    assert all(len(pid) <= 64 for pid, _key in inbox.last_seq)
    if kind == "newest":  # one slot per (key, publisher), at most `depth` of them
        assert inbox.pending() == 1 and stats.dropped == L.MAX_PUBLISHERS + 499
    inbox.close()


# --- refusals are counted in the status, by key and reason ---------------------------------------------


class _Echo(Service):
    name = "echo"

    def setup(self) -> None:
        self.sets = self.input(self.keys.proposals("c"), ProposalSet, Delivery.RELIABLE)
        self.serve(self.keys.labeler_api("ingest"), lambda req: None, ProposalSet)


def test_rejected_inputs_are_counted_by_key_and_reason_in_the_status():
    net = MemoryNetwork()
    node, other = _Echo(MemoryBus(network=net), ServiceConfig()), MemoryBus(network=net)
    node.start()
    key = node.keys.proposals("c")
    pub = other.publisher(key, ProposalSet)
    bad = msgpack.packb(
        {"kind": "ProposalSet", "schema_version": 2, "camera_id": "c", "seq": 0, "image_size": [-1, 5]}
    )
    for _ in range(3):
        pub._send(bad, att("x", 0))
    pub._send(b"\x00garbage", att("x", 1))
    pub.put(make_set([make_proposal(0, (2, 2, 20, 20))]))
    assert node.sets.recv(1.0) is not None  # the good one still goes through after the bad ones
    api = node.keys.labeler_api("ingest")
    for _ in range(2):
        assert other.request_raw(api, bad, 1.0)[0][2]  # an error reply
    st = node.status()
    assert isinstance(st, ServiceStatus)
    assert st.rejected == 6
    assert st.counters[f"in.{key}.rejected"] == 4 and st.counters[f"in.{api}.rejected"] == 2
    assert st.counters[f"in.{key}.received"] == 1
    assert st.rejected_reasons == {"ProposalSet.image_size.*": 5, "message": 1}
    node.shutdown()
