"""Object tracks in a video: the proposals of one physical object across frames, linked by 3D position.

The objects of a table-top video stay put while the camera moves, so each proposal's 3D centroid (camera
frame, from the segmenter) taken to the world frame by the frame's camera pose (the bridge publishes it)
lands near the same world point in every frame that sees the object. Linking frame by frame on that point
gives tracks; the labeler combines GP evidence along a track (the same object seen from many views is far
stronger evidence than one view) and the features work can use track mates as positive pairs.

Pure numpy: no store, no bus.

Linking (`link_tracks`), per video, frames in order: every open track has the running mean of its members'
world centroids; a frame's proposals are matched to tracks greedily by smallest distance, at most one
proposal per track per frame, and only within ``radius`` metres; the rest start new tracks. Proposals without
a pose (non-finite world point) are tracks of their own.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

DEFAULT_RADIUS_M = 0.03  # link when the world centroid is this close to the track's mean (metres)


def world_points(points: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) to the world frame with camera-to-world poses (N, 4, 4); NaN poses stay NaN."""
    p = np.asarray(points, np.float64)
    T = np.asarray(poses, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {p.shape}")
    if T.shape != (len(p), 4, 4):
        raise ValueError(f"poses: expected shape ({len(p)}, 4, 4), got {T.shape}")
    return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]


def link_tracks(
    videos: Sequence[str] | np.ndarray,
    frames: Sequence[int] | np.ndarray,
    world: np.ndarray,
    radius: float = DEFAULT_RADIUS_M,
) -> np.ndarray:
    """Track id (N,) int64 of every proposal; ids are 0..T-1 in order of first appearance."""
    vids = np.asarray(videos)
    fr = np.asarray(frames, np.int64)
    W = np.asarray(world, np.float64)
    N = len(vids)
    if fr.shape != (N,) or W.shape != (N, 3):
        raise ValueError(f"frames/world: expected shapes ({N},) and ({N}, 3), got {fr.shape} and {W.shape}")
    if not radius > 0:
        raise ValueError(f"radius: must be > 0 metres, got {radius}")
    out = np.full(N, -1, np.int64)
    ok = np.isfinite(W).all(1)
    next_id = 0
    # videos in order of first appearance, frames in order within each
    _, first = np.unique(vids, return_index=True)
    for v in vids[np.sort(first)]:
        sel = np.flatnonzero((vids == v) & ok)
        sums: list[np.ndarray] = []  # per track of this video: sum of members' points, count, global id
        counts: list[int] = []
        ids: list[int] = []
        for f in np.unique(fr[sel]):
            members = sel[fr[sel] == f]
            taken: set[int] = set()
            if sums:
                means = np.stack(sums) / np.array(counts, np.float64)[:, None]
                d = np.linalg.norm(W[members][:, None, :] - means[None, :, :], axis=-1)  # (m, T)
                for flat in np.argsort(d, axis=None, kind="stable"):
                    i, t = divmod(int(flat), d.shape[1])
                    if d[i, t] > radius:
                        break
                    if out[members[i]] >= 0 or t in taken:
                        continue
                    out[members[i]] = ids[t]
                    sums[t] = sums[t] + W[members[i]]
                    counts[t] += 1
                    taken.add(t)
            for i in members:
                if out[i] < 0:
                    out[i] = next_id
                    sums.append(W[i].copy())
                    counts.append(1)
                    ids.append(next_id)
                    next_id += 1
    for i in np.flatnonzero(out < 0):  # no pose: a track of its own
        out[i] = next_id
        next_id += 1
    # renumber in order of first appearance
    _, first_pos, inv = np.unique(out, return_index=True, return_inverse=True)
    rank = np.empty(len(first_pos), np.int64)
    rank[np.argsort(first_pos, kind="stable")] = np.arange(len(first_pos))
    return rank[inv]


def track_mean(values: np.ndarray, tracks: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Per-track (weighted) mean of values (N, C), broadcast back to every member (N, C)."""
    V = np.asarray(values, np.float64)
    t = np.asarray(tracks, np.int64)
    if V.ndim != 2 or t.shape != (V.shape[0],):
        raise ValueError(f"values/tracks: expected (N, C) and (N,), got {V.shape} and {t.shape}")
    w = np.ones(len(t)) if weights is None else np.asarray(weights, np.float64)
    T = int(t.max()) + 1 if len(t) else 0
    num = np.zeros((T, V.shape[1]))
    np.add.at(num, t, V * w[:, None])
    den = np.bincount(t, weights=w, minlength=T)
    return (num / np.maximum(den, 1e-300)[:, None])[t]


def track_sizes(tracks: np.ndarray) -> np.ndarray:
    """Number of members of each proposal's track (N,)."""
    t = np.asarray(tracks, np.int64)
    return np.bincount(t)[t] if len(t) else np.zeros(0, np.int64)
