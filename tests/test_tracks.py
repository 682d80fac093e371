"""Object tracks: world points from poses, linking by 3D position across frames, per-track means."""

from __future__ import annotations

import numpy as np
import pytest

from common.tracks import link_tracks, track_mean, track_sizes, world_points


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
