"""The paper's conditional clustering on an organised image grid (numpy + OpenCV + numba; no KD-tree, no Zenoh).

`segment_blocks` runs the stages, each in its own module:

1. cells.py   - s x s pixel cells ("voxels") about `cell_size_m` wide: mean 3D point and intensity;
2. normals.py - normals from neighbouring-cell differences (one-sided across depth jumps);
3. planes.py  - RANSAC removal of large planes, then support planes (walls, boards); (refined) a plane
                under a board gives back what stands on the board in its plane (faces.py);
   relief.py  - (refined) removed cells that rise clearly above their plane's scatter come back (a chain,
                a flat cloth on the table);
   appearance.py - (refined) ... and removed cells whose colour is not their plane's (a cloth on a bin's
                floor, too flat for any height test under a dot pattern);
4. connect.py - the connectability test on every horizontal and vertical cell pair: the paper's rule
                C = C_d AND (C_s OR C_c), or the refined rule beside it;
   colour.py  - (refined, optional) colour cuts: no links across a chromaticity edge;
5. grow.py    - connected components of the cell graph, size and support filters (under a dot pattern also
                stripes and what is left of the removed planes);
   fragments.py - (refined) fragment merging; stacks.py - (dot patterns) stacks split by colour;
6. pixels.py  - back to pixel masks that follow depth edges to the pixel (sparse.py: over the gaps between
                dots; appearance.py: masks lose the pixels of their support's colour).

What differs between "paper" and "refined" is one `ConditionalMethod` object, chosen once per frame from the
config (`method_for`). The cell loops have numba kernels (`cache=True`) with the same results as the numpy
code beside them (checked by the tests); without numba the numpy code runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from services.segmenter import grow as G
from services.segmenter.appearance import colour_relief_cells, trim_to_colour
from services.segmenter.appearance import warm_up as warm_up_appearance
from services.segmenter.cells import Cells, choose_block_px, make_cells, min_valid_share
from services.segmenter.colour import colour_cuts
from services.segmenter.connect import paper_links, refined_links
from services.segmenter.faces import release_over
from services.segmenter.fragments import merge_fragments
from services.segmenter.fragments import warm_up as warm_up_fragments
from services.segmenter.jit import HAVE_NUMBA, njit
from services.segmenter.normals import block_normals, smooth_normals
from services.segmenter.pixels import _pixels_kernel, label_windows, pixel_labels
from services.segmenter.planes import Plane, ransac_planes
from services.segmenter.planes import warm_up as warm_up_planes
from services.segmenter.relief import relief_cells
from services.segmenter.relief import warm_up as warm_up_relief
from services.segmenter.sparse import fill_sparse
from services.segmenter.stacks import split_two_colours
from services.segmenter.stacks import warm_up as warm_up_stacks

if TYPE_CHECKING:
    from services.segmenter.core import Clock, SegmenterConfig

__all__ = ["HAVE_NUMBA", "BlockResult", "Plane", "choose_block_px", "method_for", "segment_blocks"]


@dataclass
class BlockResult:
    labels: np.ndarray  # (H, W) uint16 pixel labels 1..K (0 = none), sorted by size
    block: int  # block side in pixels
    planes: list[Plane]
    num_clusters_raw: int
    num_dropped: int
    num_truncated: int
    timings_ms: dict[str, float]
    cells: dict[str, np.ndarray] | None = (
        None  # per-cell arrays for inspection (labels before filtering, ...)
    )
    slices: list | None = None  # per label: pixel window (slice, slice) that holds its mask
    hole_close_px: int | None = None  # the masks' closing kernel for this frame, if not the config's


class ConditionalMethod(Protocol):
    """What a variant of the conditional clustering decides; everything else is shared."""

    name: str

    def normals(self, cells: Cells, usable: np.ndarray, cfg: SegmenterConfig) -> tuple:
        """Cell normals over the `usable` cells."""

    def after_planes(
        self, cells: Cells, active: np.ndarray, nrm: tuple, cfg: SegmenterConfig
    ) -> tuple[tuple, np.ndarray] | None:
        """(normals, intensity) to use once the planes are gone, or None to keep the first ones."""

    def relief(
        self, p_ok: np.ndarray, idx_ok: np.ndarray, on_plane: np.ndarray, planes: list[Plane],
        grid_shape: tuple[int, int], cfg: SegmenterConfig,
    ) -> np.ndarray | None:  # fmt: skip
        """(h, w) removed cells to take back from the planes (relief.py), or None."""

    def links(
        self, cells: Cells, nrm: tuple, inten: np.ndarray, cfg: SegmenterConfig, active: np.ndarray | None = None
    ) -> tuple:  # fmt: skip
        """(eh, dh, ev, dv): connectable and distance-ok cell pairs (connect.py); pairs with a cell outside
        `active` may come back False (grow and merge_fragments use pairs of active cells only)."""

    def merge(
        self, cl: G.Clusters, cells: Cells, active: np.ndarray, dh: np.ndarray, dv: np.ndarray, fx: float,
        cfg: SegmenterConfig,
    ) -> G.Clusters:  # fmt: skip
        """Clusters after merging (or not)."""

    def keep(
        self, kept: G.Kept, n: int, cells: Cells, planes: list[Plane], cfg: SegmenterConfig,
        relief: np.ndarray | None = None,
    ) -> G.Kept:  # fmt: skip
        """Clusters kept after the size limits (`relief`: the cells taken back from the planes)."""


class PaperMethod:
    """The paper literally: one-cell normals, its rule, no merging, no support filter."""

    name = "paper"

    def normals(self, cells: Cells, usable: np.ndarray, cfg: SegmenterConfig) -> tuple:
        return block_normals(cells.pts, usable, cfg.distance_threshold_m, step=1, compiled=cfg.compiled)

    def after_planes(self, cells: Cells, active: np.ndarray, nrm: tuple, cfg: SegmenterConfig) -> None:
        return None

    def relief(self, *_: object) -> None:
        return None

    def links(
        self, cells: Cells, nrm: tuple, inten: np.ndarray, cfg: SegmenterConfig, active: np.ndarray | None = None
    ) -> tuple:  # fmt: skip
        return paper_links(cells.pts, nrm, inten, cfg, compiled=cfg.compiled)

    def merge(self, cl: G.Clusters, *_: object) -> G.Clusters:
        return cl

    def keep(self, kept: G.Kept, *_: object) -> G.Kept:
        return kept


class RefinedMethod:
    """Wider, smoothed normals recomputed without the planes, the refined rule, fragment merging and the
    support-plane filter (each switchable in the config)."""

    name = "refined"

    def normals(self, cells: Cells, usable: np.ndarray, cfg: SegmenterConfig) -> tuple:
        nrm = block_normals(
            cells.pts, usable, cfg.distance_threshold_m, step=cfg.normal_step_blocks, compiled=cfg.compiled,
            grazing=_grazing(cells, cfg),
        )  # fmt: skip
        return smooth_normals(nrm, cfg.normal_smoothing_blocks, compiled=cfg.compiled)

    def after_planes(
        self, cells: Cells, active: np.ndarray, nrm: tuple, cfg: SegmenterConfig
    ) -> tuple[tuple, np.ndarray]:
        # normals again without the removed planes, so that an object's base cells are not bent towards the
        # table; removed cells drop out of every later test (their NaNs also switch off the far tests)
        return self.normals(cells, active, cfg), np.where(active, cells.intensity, np.nan).astype(np.float32)

    def relief(
        self, p_ok: np.ndarray, idx_ok: np.ndarray, on_plane: np.ndarray, planes: list[Plane],
        grid_shape: tuple[int, int], cfg: SegmenterConfig,
    ) -> np.ndarray:  # fmt: skip
        return relief_cells(p_ok, idx_ok, on_plane, planes, grid_shape, cfg)

    def links(
        self, cells: Cells, nrm: tuple, inten: np.ndarray, cfg: SegmenterConfig, active: np.ndarray | None = None
    ) -> tuple:  # fmt: skip
        eh, dh, ev, dv = refined_links(
            cells.pts, nrm, inten, cfg, compiled=cfg.compiled, grazing=_grazing(cells, cfg), active=active
        )
        eh, ev = colour_cuts(cells.rgb, eh, ev, cfg)
        return eh, dh, ev, dv

    def merge(
        self, cl: G.Clusters, cells: Cells, active: np.ndarray, dh: np.ndarray, dv: np.ndarray, fx: float,
        cfg: SegmenterConfig,
    ) -> G.Clusters:  # fmt: skip
        return merge_fragments(cl, cells, active, dh, dv, fx, cfg) if cfg.merge_fragments else cl

    def keep(
        self, kept: G.Kept, n: int, cells: Cells, planes: list[Plane], cfg: SegmenterConfig,
        relief: np.ndarray | None = None,
    ) -> G.Kept:  # fmt: skip
        if not cfg.support_filter:
            return kept
        kept = G.stripe_filter(kept, n, cells, cfg)  # (before the support vote: stripes do not vote)
        kept = G.remnant_filter(G.support_filter(kept, n, cells, planes, cfg), n, cells, planes, cfg, relief)
        return G.flat_support_filter(kept, n, cells, cfg, planes)


def _grazing(cells: Cells, cfg: SegmenterConfig) -> float:
    """Grazing steps under a dot pattern only: there a shelf's board seen at a grazing angle falls apart in
    stripes without them; on a dense sensor's frames (a D435's far, noisy table) they join noise into blobs."""
    return cfg.grazing_steps if cells.dots else 0.0


METHODS: dict[str, ConditionalMethod] = {"paper": PaperMethod(), "refined": RefinedMethod()}


def method_for(cfg: SegmenterConfig) -> ConditionalMethod:
    try:
        return METHODS[cfg.method]
    except KeyError:
        raise ValueError(
            f"method: {cfg.method!r} is not a conditional method ({', '.join(METHODS)})"
        ) from None


def _stack_kernel(idx, px, py, pz, nx, ny, nz):
    """The usable cells' centres and normals as (N, 3) rows: np.stack([c.ravel()[idx] ...], 1) of both."""
    p = np.empty((idx.shape[0], 3), px.dtype)
    q = np.empty((idx.shape[0], 3), nx.dtype)
    for r in range(idx.shape[0]):
        i = idx[r]
        p[r, 0], p[r, 1], p[r, 2] = px[i], py[i], pz[i]
        q[r, 0], q[r, 1], q[r, 2] = nx[i], ny[i], nz[i]
    return p, q


_stack_kernel = njit(_stack_kernel)


def _union(a: np.ndarray | None, b: np.ndarray) -> np.ndarray:
    return b if a is None else a | b


def segment_blocks(
    z: np.ndarray,
    valid: np.ndarray,
    color: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    cfg: SegmenterConfig,
    rng: np.random.Generator,
    clock: Clock,
) -> BlockResult:
    """Cluster one frame; `z` in metres (0 = invalid), `color` (H, W, 3) uint8 RGB."""
    method = method_for(cfg)
    timings: dict[str, float] = {}
    cells = make_cells(z, valid, color, fx, fy, cx, cy, cfg)
    h, w = cells.shape
    timings["cells"] = clock.lap()

    nrm = method.normals(cells, cells.ok, cfg)
    timings["normals"] = clock.lap()

    idx_ok = np.flatnonzero(cells.ok)
    if cfg.compiled and HAVE_NUMBA:
        p_ok, n_ok = _stack_kernel(idx_ok, *(c.ravel() for c in cells.pts), *(c.ravel() for c in nrm))
    else:
        p_ok = np.stack([c.ravel()[idx_ok] for c in cells.pts], 1)
        n_ok = np.stack([c.ravel()[idx_ok] for c in nrm], 1)
    planes, on_plane, plane_id = ransac_planes(p_ok, n_ok, (h, w), idx_ok, cfg, rng, cells.dots)
    released = None
    if cfg.method == "refined":
        released = release_over(p_ok, on_plane, plane_id, planes, idx_ok, (h, w), cfg)
    active = np.zeros(h * w, bool)
    active[idx_ok[~on_plane]] = True
    active = active.reshape(h, w)
    relief = method.relief(p_ok, idx_ok, on_plane, planes, (h, w), cfg)
    if released is not None and released.any():  # (no per-pixel plane test for them either)
        grid = np.zeros(h * w, bool)
        grid[idx_ok[released]] = True
        relief = _union(relief, grid.reshape(h, w))
    tint = None
    if cfg.method == "refined" and cfg.colour_relief_sigmas > 0:
        tint = colour_relief_cells(cells, p_ok, idx_ok, plane_id, planes, relief, cfg)
        relief = _union(relief, tint.cells)
    if relief is not None and relief.any():
        active |= relief
    else:
        relief = None
    timings["planes"] = clock.lap()
    inten = cells.intensity
    again = method.after_planes(cells, active, nrm, cfg)
    if again is not None:
        nrm, inten = again
        timings["normals"] += clock.lap()

    eh, dh, ev, dv = method.links(cells, nrm, inten, cfg, active)
    clusters = G.grow(cells, active, eh, ev, cfg.compiled)
    num_raw = clusters.n - 1
    clusters = method.merge(clusters, cells, active, dh, dv, fx, cfg)
    if cfg.method == "refined" and cfg.two_colour_min > 0 and cells.dots and cells.rgb is not None:
        lab2, n2 = split_two_colours(clusters.lab, clusters.n, cells.rgb, cfg, cells.pts, planes)
        if n2 > clusters.n:
            clusters = G.Clusters(
                lab2, n2, G._sizes(lab2, clusters.weights, n2, cfg.compiled), clusters.weights
            )
    timings["cluster"] = clock.lap()

    kept = method.keep(G.size_filter(clusters, cells, fx, cfg), clusters.n, cells, planes, cfg, relief)
    lb, num_dropped, truncated = G.rank(clusters, kept.keep, cfg)
    timings["filter"] = clock.lap()

    exempt = relief & (lb > 0) if relief is not None else None  # low relief: no per-pixel plane test
    labels = pixel_labels(z, lb, cells.zb, cells.s, planes, cells.pts, fx, fy, cx, cy, cfg, exempt)
    close_px = None
    if min_valid_share(cells.share, cfg) < cfg.min_block_valid_share:  # sparse depth (refined)
        close_px = max(cfg.hole_close_px, cfg.sparse_close_px)  # the gaps between dots, not just specks
        labels = fill_sparse(labels, valid, lb, cells.s, cfg.sparse_fill_px, color, cfg.sparse_guided_px,
                             cfg.sparse_edge_step)  # fmt: skip
    if tint is not None and cells.dots:
        removed = np.full(h * w, -1, np.int32)
        removed[idx_ok] = plane_id  # (the cells taken back too: relief.py's and the colour relief's)
        labels = trim_to_colour(labels, color, lb, tint, cells.s, cfg, removed.reshape(h, w))
    elif tint is not None and tint.cells.any():
        labels = trim_to_colour(labels, color, lb, tint, cells.s, cfg)
    slices = label_windows(lb, cells.s)  # a label's pixels lie within one cell of its cells
    timings["pixels"] = clock.lap()
    kept_cells = None
    if cfg.keep_cells:
        kept_cells = {"clusters": clusters.lab, "sizes": clusters.sizes, "active": active, "kept": lb}
    return BlockResult(
        labels, cells.s, planes, num_raw, num_dropped, truncated, timings, kept_cells, slices, close_px
    )


def warm_up_kernels() -> None:
    """Compile (or load from numba's cache) every kernel on a tiny input."""
    if not HAVE_NUMBA:
        return
    from services.segmenter.core import SegmenterConfig
    from services.segmenter.proposals import _close_gaps, _cluster_points, _rle_kernel

    warm_up_planes()
    G.warm_up()
    v = np.zeros(4, np.float32)
    _stack_kernel(np.arange(2), v, v, v, v, v, v)
    warm_up_fragments()
    warm_up_relief()
    warm_up_appearance()
    warm_up_stacks()
    z = np.ones((4, 4), np.float32)
    paper_links((z, z, z), (z, z, z), z, SegmenterConfig(method="paper"))
    refined_links((z, z, z), (z, z, z), z, SegmenterConfig(method="refined"))
    block_normals((z, z, z), np.ones((4, 4), bool), 0.02)
    smooth_normals(block_normals((z, z, z), np.ones((4, 4), bool), 0.02), 1)
    make_cells(z, z > 0, np.zeros((4, 4, 3), np.uint8), 1.0, 1.0, 0.0, 0.0, SegmenterConfig(block_px=1))
    _rle_kernel(np.ones((2, 2), bool), 1, 1, 4, 4, np.zeros(16, np.uint32))
    _rle_kernel(np.ones((4, 4), bool)[1:3, 1:3], 1, 1, 4, 4, np.zeros(16, np.uint32))  # a view of a mask
    _cluster_points(z > 0, z, z[0], z[0], np.empty((3, 16), np.float32), np.empty((2, 3), np.float32))
    lb = np.ones((2, 2), np.uint16)
    b = np.ones((2, 2), bool)
    _close_gaps(
        b,
        b,
        lb,
        b.astype(np.float32),
        np.ones((3, 3), np.uint8),
        np.float32(0.02),
        b.copy(),
        np.empty(4, np.int64),
    )
    pl = np.zeros((1, 4))
    _pixels_kernel(z, lb, np.ones((2, 2), np.float32), b, b, b, 2, np.float32(0.02), np.float32(0.005), pl, 0.01,
                   1.0, 1.0, 0.0, 0.0, np.zeros((4, 4), np.uint16))  # fmt: skip
