"""Object tracks: world points from poses, linking by 3D position across frames, per-track means."""

from __future__ import annotations

import numpy as np
import pytest

from common.tracks import TrackMemory, link_tracks, match_frame, track_mean, track_sizes, world_points


def test_world_points_applies_camera_to_world_pose():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    T[:3, 3] = [1.0, 2.0, 3.0]
    w = world_points(np.array([[1.0, 0.0, 0.5]]), T[None])
    np.testing.assert_allclose(w, [[1.0, 3.0, 3.5]])
    with pytest.raises(ValueError, match="poses"):
        world_points(np.zeros((2, 3)), np.zeros((1, 4, 4)))


def test_link_tracks_follows_static_objects_across_frames():
    # video a: two objects 1 m apart seen in three frames (centroids jitter by 1 cm), one object seen once;
    # video b: an object at the same world point as a's first: another video, another track
    videos = ["a"] * 7 + ["b"] * 2
    frames = [0, 0, 1, 1, 2, 2, 2, 0, 1]
    world = np.array(
        [[0, 0, 0], [1, 0, 0], [0.01, 0, 0], [1.01, 0, 0], [0, 0.01, 0], [0.99, 0, 0], [5, 5, 5], [0, 0, 0],
         [0.005, 0, 0]],
        float,
    )  # fmt: skip
    t = link_tracks(videos, frames, world, radius=0.03)
    assert t.tolist() == [0, 1, 0, 1, 0, 1, 2, 3, 3]
    assert track_sizes(t).tolist() == [3, 3, 3, 3, 3, 3, 1, 2, 2]


def test_link_tracks_one_proposal_per_track_per_frame_and_radius():
    # two proposals of one frame near one track: the nearer joins, the other starts a track
    t = link_tracks(["v"] * 3, [0, 1, 1], np.array([[0, 0, 0], [0.02, 0, 0], [0.01, 0, 0]], float), 0.03)
    assert t.tolist() == [0, 1, 0]
    # beyond the radius: separate tracks; no pose (NaN): a track of its own
    world = np.array([[0, 0, 0], [0.05, 0, 0], [np.nan, np.nan, np.nan]])
    assert link_tracks(["v"] * 3, [0, 1, 1], world, 0.03).tolist() == [0, 1, 2]
    # the distance is to the track's running mean: a drift of 2 cm per frame (means 0, 1, 2 cm) is linked
    # until it is 4 cm from the mean, then a new track takes over
    drift = np.array([[0.02 * k, 0, 0] for k in range(5)])
    assert link_tracks(["v"] * 5, range(5), drift, 0.035).tolist() == [0, 0, 0, 1, 1]
    with pytest.raises(ValueError, match="radius"):
        link_tracks(["v"], [0], np.zeros((1, 3)), 0.0)


def test_track_mean_broadcasts_each_tracks_mean():
    V = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.2, 0.8]])
    m = track_mean(V, np.array([0, 0, 1, 0]))
    np.testing.assert_allclose(m, [[0.4, 0.6], [0.4, 0.6], [0.5, 0.5], [0.4, 0.6]])
    w = track_mean(V, np.array([0, 0, 1, 0]), weights=np.array([3.0, 1.0, 1.0, 0.0]))
    np.testing.assert_allclose(w[0], [0.75, 0.25])


def test_labeler_links_posed_proposals_and_labels_a_manual_labels_track(tmp_path):
    """Sets with a camera pose: proposals of one place across frames form a track; a person's label on one
    member labels the whole track (probability 1) whatever the GP says about the others."""
    from fixtures.labeler import fake_feature_fn

    from services.labeler.core import Labeler, LabelerSettings
    from services.labeler.tracks import PoseStore, proposal_tracks
    from synth.proposals import fake_proposal_set

    lab = Labeler(
        tmp_path, LabelerSettings(gpc_max_iter=3, durability="normal"), feature_fn=fake_feature_fn()
    )
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 1.0]
    truth: dict[str, str] = {}
    for s in range(6):
        ps, tr = fake_proposal_set(s, n=4)
        # fake centroids are (0, 0, 0.5 + 0.06 c): one place per category; keep one proposal per category
        keep, seen = [], set()
        for p, c in zip(ps.proposals, tr, strict=True):
            if c not in seen:
                seen.add(c)
                keep.append(p)
                truth[p.proposal_id] = c
        lab.ingest(ps.model_copy(update={"proposals": keep, "pose": pose.tolist() if s < 5 else None}))
    assert len(lab.poses.poses()) == 5 and isinstance(lab.poses, PoseStore)
    tracks, n_pose = proposal_tracks(lab.store, lab.poses)
    assert n_pose == sum(1 for pid in truth if not pid.startswith("cam0/vid0/5/"))
    posed = [pid for pid in truth if not pid.startswith("cam0/vid0/5/")]
    for a in posed:  # same category and posed <=> same track
        for b in posed:
            assert (tracks[a] == tracks[b]) == (truth[a] == truth[b])
    unposed = [pid for pid in truth if pid.startswith("cam0/vid0/5/")]
    assert len({tracks[p] for p in unposed}) == len(unposed)
    assert not {tracks[p] for p in unposed} & {tracks[p] for p in posed}
    # label one posed proposal of two categories: their tracks take the label, with confidence 1
    cats = sorted({truth[p] for p in posed})[:2]
    first = {c: next(p for p in posed if truth[p] == c) for c in cats}
    for c, pid in first.items():
        lab.label([pid], c)
    rep = lab.propagate(tau=0.7)
    assert rep["tracks"]["n_tracks"] >= len(set(truth.values())) and rep["rule"] == "exclusive"
    dec = lab.store.gp_decisions()
    for c, pid in first.items():
        mates = [p for p in posed if truth[p] == c and p != pid]
        assert mates and all(
            dec[m]["label"] == c and dec[m]["confidence"] == pytest.approx(1.0) for m in mates
        )
    lab.close()


def test_match_frame_nearest_first_one_point_per_track():
    means = np.array([[0, 0, 0], [1, 0, 0]], float)
    pts = np.array([[0.02, 0, 0], [0.01, 0, 0], [1.5, 0, 0]], float)
    # the nearer point takes track 0; the other has no free track within the radius; the far one none
    assert match_frame(pts, means, 0.03).tolist() == [-1, 0, -1]
    assert match_frame(np.zeros((0, 3)), means, 0.03).tolist() == []
    assert match_frame(pts, np.zeros((0, 3)), 0.03).tolist() == [-1, -1, -1]


def test_track_memory_fuses_the_views_of_each_object_causally():
    mem = TrackMemory(radius=0.03, max_gap_frames=2)
    a, b = [0.0, 0, 0], [1.0, 0, 0]
    ids, fused, views = mem.update(np.array([a, b]), np.array([[0.9, 0.1], [0.2, 0.8]]))
    assert ids.tolist() == [0, 1] and views.tolist() == [1, 1]
    np.testing.assert_allclose(fused, [[0.9, 0.1], [0.2, 0.8]])
    # next frame: object a (1 cm off) and b in the other order, and a proposal without a pose (NaN)
    ids, fused, views = mem.update(
        np.array([[1.0, 0.01, 0], [0.01, 0, 0], [np.nan, 0, 0]]),
        np.array([[0.6, 0.4], [0.3, 0.7], [0.5, 0.5]]),
    )
    assert ids.tolist() == [1, 0, -1] and views.tolist() == [2, 2, 1]
    np.testing.assert_allclose(fused, [[0.4, 0.6], [0.6, 0.4], [0.5, 0.5]])  # running means; NaN: its own
    # b unseen for max_gap_frames updates is forgotten: it comes back as a new track with one view
    mem.update(np.array([a]), np.array([[1.0, 0.0]]))
    mem.update(np.array([a]), np.array([[1.0, 0.0]]))
    ids, fused, views = mem.update(np.array([b, a]), np.array([[0.0, 1.0], [1.0, 0.0]]))
    assert ids.tolist() == [2, 0] and views.tolist() == [1, 5] and len(mem) == 2
    np.testing.assert_allclose(fused[1], [(0.9 + 0.3 + 1 + 1 + 1) / 5, (0.1 + 0.7) / 5])
    with pytest.raises(ValueError, match="evidence"):
        mem.update(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="radius"):
        TrackMemory(radius=0)
