"""Link the proposals of one video into tracks of the same physical object, by world-frame centroid.

On a table top the objects stay still while the camera moves, so a proposal's centroid in the world frame
(the segmenter's camera-frame centroid through the bridge's camera-to-world pose) stays put from frame to
frame, up to the shift of the visible surface (a fraction of the object's size). Tracks are built frame by
frame: each frame's proposals are matched one-to-one to the existing tracks (Hungarian on the distance to the
track's mean centroid, at most `max_distance_m`); the unmatched ones start new tracks. Two proposals of one
frame never share a track.

Used for self-supervised positives (the same object seen from two viewpoints) and available to propagation
(a track votes for one label).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

TRACK_MAX_DISTANCE_M = 0.04  # a visible-surface centroid moves by less than this for a table-top object


def world_centroid(centroid_cam: Sequence[float], pose: np.ndarray | Sequence | None) -> np.ndarray:
    """A camera-frame point through a 4x4 camera-to-world pose (identity when the frame has none)."""
    c = np.asarray(centroid_cam, np.float64).reshape(3)
    if pose is None:
        return c
    T = np.asarray(pose, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"pose: expected a 4x4 camera-to-world matrix, got shape {T.shape}")
    return T[:3, :3] @ c + T[:3, 3]


def link_tracks(
    frames: Sequence[int], centroids: np.ndarray, max_distance_m: float = TRACK_MAX_DISTANCE_M
) -> np.ndarray:
    """Track id (0..T-1) for each proposal of one video, given its frame index and world centroid (N, 3)."""
    from scipy.optimize import linear_sum_assignment

    frames = np.asarray(frames, np.int64)
    X = np.asarray(centroids, np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) != len(frames):
        raise ValueError(f"centroids: expected shape ({len(frames)}, 3), got {X.shape}")
    if not max_distance_m > 0:
        raise ValueError(f"max_distance_m: must be > 0, got {max_distance_m}")
    out = np.full(len(frames), -1, np.int64)
    sums: list[np.ndarray] = []
    counts: list[int] = []
    for f in np.unique(frames):
        idx = np.flatnonzero(frames == f)
        if sums:
            means = np.stack(sums) / np.asarray(counts, np.float64)[:, None]
            d = np.linalg.norm(X[idx, None, :] - means[None, :, :], axis=2)
            rows, cols = linear_sum_assignment(np.where(d <= max_distance_m, d, 1e6))
            for r, c in zip(rows, cols, strict=True):
                if d[r, c] <= max_distance_m:
                    out[idx[r]] = c
        for i in idx:
            if out[i] < 0:
                out[i] = len(sums)
                sums.append(np.zeros(3))
                counts.append(0)
            sums[out[i]] = sums[out[i]] + X[i]
            counts[out[i]] += 1
    return out


def link_videos(
    videos: Sequence[str],
    frames: Sequence[int],
    centroids: np.ndarray,
    max_distance_m: float = TRACK_MAX_DISTANCE_M,
) -> np.ndarray:
    """Global track ids over several videos (tracks never cross a video)."""
    videos = np.asarray(videos)
    frames = np.asarray(frames, np.int64)
    X = np.asarray(centroids, np.float64)
    out = np.full(len(videos), -1, np.int64)
    base = 0
    for v in dict.fromkeys(videos.tolist()):
        idx = np.flatnonzero(videos == v)
        t = link_tracks(frames[idx], X[idx], max_distance_m)
        out[idx] = t + base
        base += int(t.max()) + 1 if len(t) else 0
    return out
