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


def match_frame(points: np.ndarray, means: np.ndarray, radius: float) -> np.ndarray:
    """One frame's points (m, 3) to track means (T, 3): the track index of each point, -1 for none.

    Greedy on the smallest distance first, at most one point per track (one frame sees an object once), and
    only within ``radius``.
    """
    P = np.asarray(points, np.float64).reshape(-1, 3)
    M = np.asarray(means, np.float64).reshape(-1, 3)
    out = np.full(len(P), -1, np.int64)
    if not len(P) or not len(M):
        return out
    d = np.linalg.norm(P[:, None, :] - M[None, :, :], axis=-1)  # (m, T)
    taken = np.zeros(len(M), bool)
    for flat in np.argsort(d, axis=None, kind="stable"):
        i, t = divmod(int(flat), d.shape[1])
        if d[i, t] > radius:
            break
        if out[i] < 0 and not taken[t]:
            out[i] = t
            taken[t] = True
    return out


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
            if sums:
                means = np.stack(sums) / np.array(counts, np.float64)[:, None]
                for i, t in enumerate(match_frame(W[members], means, radius)):
                    if t >= 0:
                        out[members[i]] = ids[t]
                        sums[t] = sums[t] + W[members[i]]
                        counts[t] += 1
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


DEFAULT_MAX_GAP_FRAMES = 30  # a live track not seen for this many frames is forgotten
# live fusion links wider than the labeler's 3 cm: a moving camera sees another side of the object and its
# visible centroid moves with it. Demo seed-0 test videos: 3 cm gave 2.1 tracks per object, 5 cm 1.5, both
# 99.9% pure (one instance per track)
FUSION_RADIUS_M = 0.05


def _check_track_args(radius: float, max_gap_frames: int) -> tuple[float, int]:
    if not radius > 0:
        raise ValueError(f"radius: must be > 0 metres, got {radius}")
    if max_gap_frames < 1:
        raise ValueError(f"max_gap_frames: must be >= 1, got {max_gap_frames}")
    return radius, max_gap_frames


class TrackMemory:
    """Online tracks of one live stream: each frame's proposals are linked as they arrive (causal).

    The same rule as `link_tracks` (running mean of the world centroids, `match_frame`), one frame at a time,
    and each track keeps the sum of its views' evidence (class probabilities). `update` returns, per proposal,
    the mean evidence of its track over every view so far, this one included: a static object seen from many
    viewpoints is classified by all of them, not by the one view in front of the camera now.
    """

    def __init__(self, radius: float = DEFAULT_RADIUS_M, max_gap_frames: int = DEFAULT_MAX_GAP_FRAMES):
        self.radius, self.max_gap_frames = _check_track_args(radius, max_gap_frames)
        self.reset()

    def reset(self) -> None:
        self.points = np.zeros((0, 3))  # per track: sum of world centroids
        self.evidence: np.ndarray | None = None  # per track: sum of evidence (T, C)
        self.views = np.zeros(0, np.int64)
        self.last_seen = np.zeros(0, np.int64)
        self.ids = np.zeros(0, np.int64)
        self.next_id = 0
        self.frames = 0

    def __len__(self) -> int:
        return len(self.ids)

    def update(self, world: np.ndarray, evidence: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame: world centroids (m, 3), evidence (m, C) -> track ids (m,), fused evidence (m, C), views (m,).

        A proposal without a finite world point (no pose) is not tracked: id -1, its own evidence, 1 view.
        """
        W = np.asarray(world, np.float64).reshape(-1, 3)
        E = np.asarray(evidence, np.float64)
        if E.ndim != 2 or len(E) != len(W):
            raise ValueError(f"evidence: expected shape ({len(W)}, C), got {E.shape}")
        if self.evidence is None or self.evidence.shape[1] != E.shape[1]:
            self.reset()
            self.evidence = np.zeros((0, E.shape[1]))
        frame = self.frames
        self.frames += 1
        keep = frame - self.last_seen < self.max_gap_frames
        if not keep.all():
            self.points, self.evidence = self.points[keep], self.evidence[keep]
            self.views, self.last_seen, self.ids = self.views[keep], self.last_seen[keep], self.ids[keep]
        ids = np.full(len(W), -1, np.int64)
        fused = E.copy()
        views = np.ones(len(W), np.int64)
        ok = np.flatnonzero(np.isfinite(W).all(1))
        if not len(ok):
            return ids, fused, views
        match = match_frame(W[ok], self.points / np.maximum(self.views, 1)[:, None], self.radius)
        new = match < 0
        n_new = int(new.sum())
        if n_new:
            first = len(self.ids)
            self.points = np.vstack([self.points, np.zeros((n_new, 3))])
            self.evidence = np.vstack([self.evidence, np.zeros((n_new, E.shape[1]))])
            self.views = np.concatenate([self.views, np.zeros(n_new, np.int64)])
            self.last_seen = np.concatenate([self.last_seen, np.zeros(n_new, np.int64)])
            self.ids = np.concatenate([self.ids, np.arange(self.next_id, self.next_id + n_new)])
            self.next_id += n_new
            match[new] = np.arange(first, first + n_new)
        self.points[match] += W[ok]
        self.evidence[match] += E[ok]
        self.views[match] += 1
        self.last_seen[match] = frame
        ids[ok] = self.ids[match]
        views[ok] = self.views[match]
        fused[ok] = self.evidence[match] / self.views[match][:, None]
        return ids, fused, views


class StreamTracks:
    """A `TrackMemory` per stream (a camera), restarted whenever the stream's context changes.

    The context is what makes views comparable: the same video, and evidence from the same model version (a
    hot-swapped model's probabilities are not averaged with its predecessor's). Views without a pose are not
    tracked. Shared by the live recognizer and the evaluation, so both systems of a comparison fuse alike.
    """

    def __init__(self, radius: float = DEFAULT_RADIUS_M, max_gap_frames: int = DEFAULT_MAX_GAP_FRAMES):
        self.radius, self.max_gap_frames = _check_track_args(radius, max_gap_frames)
        self.streams: dict[str, tuple[object, TrackMemory]] = {}

    def update(
        self,
        stream: str,
        context: object,
        centroids: np.ndarray,
        pose: np.ndarray | None,
        evidence: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame centroids (m, 3), camera-to-world pose (4, 4) or None, evidence (m, C): as `TrackMemory`."""
        E = np.asarray(evidence, np.float64)
        m = len(E)
        if pose is None:
            return np.full(m, -1, np.int64), E.copy(), np.ones(m, np.int64)
        T = np.asarray(pose, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pose: expected a 4x4 camera-to-world matrix, got shape {T.shape}")
        world = world_points(np.asarray(centroids, np.float64).reshape(m, 3), np.broadcast_to(T, (m, 4, 4)))
        held = self.streams.get(stream)
        if held is None or held[0] != context:
            held = (context, TrackMemory(self.radius, self.max_gap_frames))
            self.streams[stream] = held
        return held[1].update(world, E)
