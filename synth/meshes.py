"""Small numpy mesh toolkit for the procedural objects: lathe, tube sweep, box, ellipsoid, merge.

Meshes stay plain numpy (vertices float64 (N, 3), triangles int32 (M, 3)) so that building them is
deterministic and fast; `to_open3d` converts at the edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) int32

    def copy(self) -> Mesh:
        return Mesh(self.vertices.copy(), self.triangles.copy())

    def transformed(self, rotation: np.ndarray, translation: np.ndarray | None = None) -> Mesh:
        v = self.vertices @ np.asarray(rotation, dtype=float).T
        if translation is not None:
            v = v + np.asarray(translation, dtype=float)
        return Mesh(v, self.triangles.copy())

    def translated(self, offset) -> Mesh:
        return Mesh(self.vertices + np.asarray(offset, dtype=float), self.triangles.copy())

    def scaled(self, factors) -> Mesh:
        return Mesh(self.vertices * np.asarray(factors, dtype=float), self.triangles.copy())

    def rest_on_ground(self) -> Mesh:
        """Centre in x, y (bounding box) and put the lowest point at z = 0: the object's resting pose."""
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        return self.translated([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])

    def vertex_normals(self) -> np.ndarray:
        v, f = self.vertices, self.triangles
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
        n = np.zeros_like(v)
        for k in range(3):
            np.add.at(n, f[:, k], fn)
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.maximum(norm, 1e-12)

    def area(self) -> float:
        v, f = self.vertices, self.triangles
        return float(
            0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
        )


def merge(meshes: list[Mesh]) -> Mesh:
    verts, tris, offset = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        tris.append(m.triangles + offset)
        offset += len(m.vertices)
    return Mesh(np.concatenate(verts), np.concatenate(tris).astype(np.int32))


def _grid_triangles(rows: int, cols: int, wrap_cols: bool) -> np.ndarray:
    """Two triangles per quad of a rows x cols vertex grid (row-major), optionally wrapping columns."""
    ncols = cols if wrap_cols else cols - 1
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(ncols), indexing="ij")
    r, c = r.ravel(), c.ravel()
    c1 = (c + 1) % cols
    a, b, d, e = r * cols + c, r * cols + c1, (r + 1) * cols + c, (r + 1) * cols + c1
    return np.concatenate([np.stack([a, b, e], 1), np.stack([a, e, d], 1)]).astype(np.int32)


def lathe(profile_rz, segments: int = 48, radius_fn=None) -> Mesh:
    """Revolve a (r, z) profile about the z axis. Points with r = 0 close the surface.

    radius_fn(theta, z) -> factor lets a caller dent or squash the surface (crushed cans)."""
    p = np.asarray(profile_rz, dtype=float)
    theta = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    r = p[:, 0][:, None] * np.ones_like(theta)[None]
    z = p[:, 1][:, None] * np.ones_like(theta)[None]
    if radius_fn is not None:
        r = r * radius_fn(theta[None], z)
    v = np.stack([r * np.cos(theta)[None], r * np.sin(theta)[None], z], -1).reshape(-1, 3)
    return Mesh(v, _grid_triangles(len(p), segments, wrap_cols=True))


def hollow_cylinder(r_out: float, r_in: float, length: float, segments: int = 40) -> Mesh:
    """A tube along z from 0 to length with wall thickness r_out - r_in (a pipe)."""
    prof = [(r_in, 0.0), (r_out, 0.0), (r_out, length), (r_in, length), (r_in, 0.0)]
    # Duplicate corner rings so normals stay sharp at the rims.
    prof = [prof[0], prof[1], prof[1], prof[2], prof[2], prof[3], prof[3], prof[4]]
    return lathe(prof, segments)


def _frames_along(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parallel-transport normal/binormal along a polyline (no twist)."""
    t = np.gradient(path, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.cross(t[0], ref)
    n /= np.linalg.norm(n)
    normals = [n]
    for i in range(1, len(path)):
        n = n - np.dot(n, t[i]) * t[i]
        n /= max(np.linalg.norm(n), 1e-12)
        normals.append(n)
    normals = np.array(normals)
    return normals, np.cross(t, normals)


def sweep_tube(path, r_out: float, r_in: float = 0.0, segments: int = 24) -> Mesh:
    """Sweep a circle (or annulus when r_in > 0) along a 3-D polyline, with closed ends."""
    path = np.asarray(path, dtype=float)
    nrm, bnm = _frames_along(path)
    theta = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    circle = np.cos(theta)[None, :, None] * nrm[:, None] + np.sin(theta)[None, :, None] * bnm[:, None]
    outer = (path[:, None] + r_out * circle).reshape(-1, 3)
    parts = [Mesh(outer, _grid_triangles(len(path), segments, wrap_cols=True))]
    if r_in > 0:
        inner = (path[:, None] + r_in * circle).reshape(-1, 3)
        parts.append(Mesh(inner, _grid_triangles(len(path), segments, wrap_cols=True)[:, ::-1].copy()))
        for end in (0, -1):
            ring = np.concatenate(
                [inner.reshape(len(path), segments, 3)[end], outer.reshape(len(path), segments, 3)[end]]
            )
            parts.append(Mesh(ring, _grid_triangles(2, segments, wrap_cols=True)))
    else:
        for end in (0, -1):
            ring = outer.reshape(len(path), segments, 3)[end]
            v = np.concatenate([path[end][None], ring])
            i = np.arange(segments)
            parts.append(
                Mesh(
                    v, np.stack([np.zeros(segments, int), 1 + i, 1 + (i + 1) % segments], 1).astype(np.int32)
                )
            )
    return merge(parts)


def box(size, subdivisions: int = 1) -> Mesh:
    """Axis-aligned box centred at the origin; each face an (s+1)x(s+1) grid (so it can be displaced)."""
    sx, sy, sz = (float(s) / 2 for s in size)
    s = max(1, int(subdivisions))
    g = np.linspace(-1, 1, s + 1)
    a, b = np.meshgrid(g, g, indexing="ij")
    a, b = a.ravel(), b.ravel()
    one = np.ones_like(a)
    faces = []
    tri = _grid_triangles(s + 1, s + 1, wrap_cols=False)
    for axis in range(3):
        for sign in (-1.0, 1.0):
            coords = [None, None, None]
            u, w = [k for k in range(3) if k != axis]
            coords[axis] = sign * one
            coords[u], coords[w] = (a, b) if sign > 0 else (b, a)
            v = np.stack(coords, 1) * np.array([sx, sy, sz])
            faces.append(Mesh(v, tri.copy()))
    return merge(faces)


def ellipsoid(radii, segments: int = 24, rings: int = 12) -> Mesh:
    phi = np.linspace(0, np.pi, rings + 1)
    prof = np.stack([np.sin(phi), -np.cos(phi)], 1)
    m = lathe(prof, segments)
    return m.scaled(radii)


def torus(major: float, minor: float, segments: int = 24, tube_segments: int = 12) -> Mesh:
    """Torus in the xy plane about the origin."""
    u = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    path = np.stack([major * np.cos(u), major * np.sin(u), np.zeros_like(u)], 1)
    path = np.concatenate([path, path[:1]])
    return sweep_tube(path, minor, segments=tube_segments)


def heightfield(width: float, depth: float, heights: np.ndarray, warp: np.ndarray | None = None) -> Mesh:
    """A sheet over a (rows, cols) grid of heights; warp (rows, cols, 2) displaces x, y (crumples the outline)."""
    rows, cols = heights.shape
    x, y = np.meshgrid(np.linspace(-width / 2, width / 2, cols), np.linspace(-depth / 2, depth / 2, rows))
    if warp is not None:
        x, y = x + warp[..., 0], y + warp[..., 1]
    v = np.stack([x, y, heights], -1).reshape(-1, 3)
    return Mesh(v, _grid_triangles(rows, cols, wrap_cols=False))


def rotation_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rotation_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rotation_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def to_open3d(mesh: Mesh):
    """Legacy open3d TriangleMesh with vertex normals."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32))
    )
    m.vertex_normals = o3d.utility.Vector3dVector(mesh.vertex_normals())
    return m


def read_off(path) -> Mesh:
    """A mesh from an OFF file, including ModelNet40's common first line ``OFF<n> <m> <k>`` (the counts glued
    to the keyword, which open3d refuses); polygons are fanned into triangles. ValueError names the file."""
    from pathlib import Path

    path = Path(path)
    try:
        words = path.read_text(errors="replace").split("\n")
    except OSError as e:
        raise ValueError(f"mesh: cannot read {path} ({e.strerror or e})") from None
    lines = [w.split("#", 1)[0].strip() for w in words]
    lines = [w for w in lines if w]
    if not lines or not lines[0].upper().startswith("OFF"):
        raise ValueError(f"mesh: {path} does not start with OFF")
    head = lines[0][3:].split()  # 'OFF' alone, or 'OFF490 518 0'
    body = lines[1:]
    if not head:
        head, body = (body[0].split() if body else []), body[1:]
    try:
        nv, nf = int(head[0]), int(head[1])
        verts = np.array([[float(x) for x in body[i].split()[:3]] for i in range(nv)], dtype=float)
        tris: list[list[int]] = []
        for line in body[nv : nv + nf]:
            nums = [int(x) for x in line.split()]
            idx = nums[1 : 1 + nums[0]]
            tris += [[idx[0], idx[j], idx[j + 1]] for j in range(1, len(idx) - 1)]
    except (IndexError, ValueError):
        raise ValueError(f"mesh: {path} is not a valid OFF file (bad counts, vertex or face line)") from None
    if verts.shape != (nv, 3) or not np.isfinite(verts).all():
        raise ValueError(f"mesh: {path} has malformed vertices")
    faces = np.array(tris, dtype=np.int32).reshape(-1, 3)
    if len(faces) == 0 or faces.min() < 0 or faces.max() >= nv:
        raise ValueError(f"mesh: {path} has no faces or a face index outside its {nv} vertices")
    return Mesh(verts, faces)
