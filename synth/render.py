"""CPU, headless rendering of a scene with open3d's RaycastingScene, and a Kinect-v2-like depth sensor model.

Per frame: the objects' rays are cast once with open3d (only inside the objects' projected bounding boxes), the
scenery (axis-aligned boxes) is intersected analytically, and table pixels near the objects cast one shadow ray.
Colour is shaded from interpolated vertex normals and a per-instance procedural texture evaluated in the
object's own coordinates (so it moves with the object); everything else is vectorised numpy.
"""

from __future__ import annotations

import ctypes
import os
import sys
import time
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from common.dataset import Intrinsics
from synth.scene import Scene
from synth.structured_light import StructuredLightConfig, structured_light_depth


@dataclass
class SensorConfig:
    """Kinect v2 time-of-flight depth: figures follow published characterisations (noise grows with depth
    and incidence angle, flying pixels at depth edges, no return from black or mirror-like surfaces)."""

    min_range_m: float = 0.5
    max_range_m: float = 4.5
    noise_base_m: float = 0.0012  # sigma at the sensor, growing as noise_quad_m * z^2
    noise_quad_m: float = 0.0012
    noise_angle_gain: float = 0.6  # sigma *= 1 + gain * tan^2(incidence), capped below
    noise_angle_cap: float = 4.0
    quantisation_m: float = 0.001  # the PNG is millimetres
    dropout_rate: float = 0.003  # random missing pixels anywhere
    grazing_cos: float = 0.12  # below this cos(incidence) the return is lost
    dark_albedo: float = 0.12  # albedo luminance below which returns weaken
    dark_dropout: float = 0.85  # drop probability for a black surface (scaled by darkness)
    shiny_threshold: float = 0.5  # materials shinier than this lose depth near the mirror direction
    shiny_mirror_cos: float = 0.93
    shiny_dropout: float = 0.8
    clump_cells: int = 12  # dropouts clump: probabilities are modulated by a field of this cell size (px)
    flying_edge_m: float = 0.02  # a depth jump above this between neighbours is an edge
    flying_probability: float = 0.45
    colour_noise: float = 2.0  # sigma in 8-bit levels


@dataclass
class LightConfig:
    ambient: float = 0.32
    diffuse: float = 0.62
    headlight: float = 0.14
    specular: float = 0.55
    specular_power: float = 40.0
    shadows: bool = True  # objects cast shadows on the table (one occlusion ray per table pixel near them)


@dataclass
class RenderResult:
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 metres after the sensor model, 0 = no reading
    depth_gt: np.ndarray  # (H, W) float32 metres, exact, 0 = nothing hit
    instance: np.ndarray  # (H, W) uint16
    category: np.ndarray  # (H, W) uint8
    dropped: np.ndarray  # (H, W) bool: the sensor model removed a reading here
    flying: np.ndarray  # (H, W) bool: the sensor model moved this reading between two surfaces

    def depth_mm(self) -> np.ndarray:
        return np.round(self.depth * 1000.0).astype(np.uint16)


_MALLOPT_DONE = False


def _keep_freed_memory() -> None:
    """Ask glibc to keep freed memory instead of returning it to the OS after every frame.

    A 540x960 frame allocates ~40 MB of temporaries; with glibc's default trim threshold they go back to the
    kernel on free and come back as ~9,000 zeroed page faults per frame (~40 ms of system time, measured).
    Set WEAKSIGHT_SYNTH_MALLOPT=0 to leave the allocator alone."""
    global _MALLOPT_DONE
    if _MALLOPT_DONE or os.environ.get("WEAKSIGHT_SYNTH_MALLOPT", "1") == "0" or sys.platform != "linux":
        return
    _MALLOPT_DONE = True
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    libc.mallopt(M_TRIM_THRESHOLD, 512 << 20)
    libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's maximum on 64-bit


# --- procedural textures -----------------------------------------------------------------------------


def _dirs(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.random.default_rng(seed)
    d = r.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d, r.uniform(0, 2 * np.pi, n)


def _noise(p: np.ndarray, seed: int, freq: float, octaves: int = 4) -> np.ndarray:
    """Cheap band-limited noise in [-1, 1]: a sum of random plane waves."""
    d, ph = _dirs(seed, octaves)
    amps = 0.6 ** np.arange(octaves)
    f = freq * 1.9 ** np.arange(octaves)
    return (np.sin((p @ d.T) * f + ph) * amps).sum(1) / amps.sum()


def texture_albedo(p_local: np.ndarray, m: dict) -> np.ndarray:
    """Albedo (n, 3) in [0, 1] at object-local points for one instance's material."""
    c1 = np.asarray(m["color"], dtype=np.float32)
    c2 = np.asarray(m["color2"], dtype=np.float32)
    axis = np.asarray(m["axis"], dtype=float)
    f, ph, k, seed, tex = m["freq"], m["phase"], m["contrast"], m["noise_seed"], m["texture"]
    s = p_local @ axis
    if tex == "stripes":
        w = (np.sin(f * s + ph) > 0.2).astype(np.float32)
    elif tex == "label":
        # a printed band with bars of "text" on it
        centre = _noise(np.zeros((1, 3)), seed, 1.0)[0] * 0.02
        band = np.abs(s - centre) < 0.02 + 0.03 * k
        perp = np.cross(axis, [0.0, 0.0, 1.0] if abs(axis[2]) < 0.9 else [1.0, 0.0, 0.0])
        t = p_local @ (perp / np.linalg.norm(perp))
        text = (np.sin(900 * t) > 0.3) & (np.sin(500 * s + ph) > -0.2) & (np.abs(s - centre) < 0.012)
        w = band.astype(np.float32)
        w[text] = 0.15
    elif tex == "weave":
        d, _ = _dirs(seed, 2)
        w = 0.5 + 0.5 * np.sign(np.sin(3 * f * (p_local @ d[0])) * np.sin(3 * f * (p_local @ d[1])))
        w = w * k * 0.6 + 0.2 * (_noise(p_local, seed, f) > 0.3)
    elif tex == "pores":
        w = (_noise(p_local, seed, 6 * f, 3) > 0.35).astype(np.float32) * 0.8
        w = w + (_noise(p_local, seed + 1, 0.5 * f) > 0.4) * 0.2
        return np.clip(c1[None] * (1.0 - 0.55 * w[:, None]), 0, 1)
    elif tex == "grain":
        n = _noise(p_local, seed, 0.4 * f, 3)
        w = 0.5 + 0.5 * np.sin(3 * f * (p_local @ np.cross(axis, [0, 0, 1.0]) + 0.01 * n) + ph)
        return np.clip(c1[None] * (1.0 - 0.35 * k * w[:, None]) + 0.03 * n[:, None], 0, 1)
    elif tex == "brushed":
        n = _noise(p_local * np.array([1.0, 1.0, 1.0]) + 10 * s[:, None] * axis, seed, 4 * f, 3)
        return np.clip(c1[None] * (1.0 + 0.12 * n[:, None]), 0, 1)
    elif tex == "noise":
        w = 0.5 + 0.5 * _noise(p_local, seed, f)
        w = w * k
    else:  # plain
        return np.clip(c1[None] * (1.0 + 0.04 * _noise(p_local, seed, f)[:, None]), 0, 1)
    w = np.clip(w, 0, 1)[:, None]
    return c1[None] * (1 - w) + c2[None] * w


def _texture_image(color, texture: str, seed: int, size_m: tuple[float, float], res_m: float) -> np.ndarray:
    """A precomputed (rows, cols, 3) albedo image over x, y for the static scenery (looked up per pixel)."""
    nx, ny = max(2, int(round(size_m[0] / res_m))), max(2, int(round(size_m[1] / res_m)))
    x, y = np.meshgrid((np.arange(nx) + 0.5) * res_m, (np.arange(ny) + 0.5) * res_m)
    p = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    c = np.asarray(color, dtype=np.float32)[None]
    if texture == "wood":
        n = _noise(p, seed, 8.0, 3)
        w = 0.5 + 0.5 * np.sin(120 * p[:, 1] + 6 * n)
        img = c * (1 - 0.18 * w[:, None]) + 0.02 * n[:, None]
    elif texture in ("noise", "room"):
        img = c * (1 + 0.10 * _noise(p, seed, 30.0)[:, None])
    else:
        img = c + 0.0 * p[:, :1]
    return np.clip(img, 0, 1).astype(np.float32).reshape(ny, nx, 3)


# --- renderer ----------------------------------------------------------------------------------------


class SceneRenderer:
    """Holds one static table-top; `render(pose)` gives one frame.

    Objects are ray cast with open3d (only the rays inside their projected bounding boxes); the scenery (table,
    legs, room) is made of axis-aligned boxes and intersected analytically in numpy, which is several times
    faster than casting every pixel's ray through open3d."""

    texture_res_m: float = 0.004
    floor_tile_m: float = 1.0
    _bank_slack: int = 65536

    def _gauss(self, rng: np.random.Generator, n: int) -> np.ndarray:
        off = int(rng.integers(0, len(self._gauss_bank) - n + 1))
        return self._gauss_bank[off : off + n]

    def _uniform(self, rng: np.random.Generator, n: int) -> np.ndarray:
        off = int(rng.integers(0, len(self._unif_bank) - n + 1))
        return self._unif_bank[off : off + n]

    def __init__(
        self,
        scene: Scene,
        intrinsics: Intrinsics,
        *,
        light_seed: int = 0,
        sensor: SensorConfig | StructuredLightConfig | None = None,
        light: LightConfig | None = None,
    ):
        _keep_freed_memory()
        self.scene = scene
        self.K = intrinsics
        self.sensor = sensor or SensorConfig()
        self.light = light or LightConfig()
        self.light_seed = light_seed
        self.n_obj = len(scene.objects)
        self.rc = o3d.t.geometry.RaycastingScene()
        self._tris, self._vnormals, self._verts = [], [], []
        for obj in scene.objects:
            gid = self.rc.add_triangles(
                o3d.core.Tensor(obj.mesh.vertices.astype(np.float32)),
                o3d.core.Tensor(obj.mesh.triangles.astype(np.uint32)),
            )
            assert gid == len(self._tris)
            self._tris.append(obj.mesh.triangles)
            self._vnormals.append(obj.mesh.vertex_normals().astype(np.float32))
            self._verts.append(obj.mesh.vertices)
        # part index -> instance / category id; index -1 (nothing hit) maps to the last slot (background)
        n_parts = self.n_obj + len(scene.static)
        self._inst_lut = np.zeros(n_parts + 1, dtype=np.uint16)
        self._cat_lut = np.zeros(n_parts + 1, dtype=np.uint8)
        for i, obj in enumerate(scene.objects):
            self._inst_lut[i], self._cat_lut[i] = obj.instance_id, obj.category_id
        self._tex = []
        for i, part in enumerate(scene.static):
            if part.name == "table":
                lo, hi = part.boxes[0]
                self._tex.append(
                    (
                        lo,
                        _texture_image(
                            part.color, part.texture, light_seed + i, (hi - lo)[:2], self.texture_res_m
                        ),
                    )
                )
            elif part.texture == "room":
                t = self.floor_tile_m
                self._tex.append(
                    (
                        None,
                        _texture_image(part.color, part.texture, light_seed + i, (t, t), self.texture_res_m),
                    )
                )
            else:
                self._tex.append((None, None))
        self._build_atlas()
        # Pixel rays in the camera frame with z = 1, so the ray parameter t is the z-depth.
        u, v = np.meshgrid(
            np.arange(intrinsics.width, dtype=np.float32), np.arange(intrinsics.height, dtype=np.float32)
        )
        self._dirs_cam = np.stack(
            [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1
        ).reshape(-1, 3)
        self._dirs_planar = np.ascontiguousarray(self._dirs_cam.T)
        self._inv_len = (1.0 / np.linalg.norm(self._dirs_cam, axis=1)).astype(np.float32)
        # Per-frame randomness is drawn as a random offset into fixed banks: drawing 2M fresh normals per frame
        # would cost more than the whole ray cast (still deterministic given the frame's rng).
        n = intrinsics.width * intrinsics.height
        br = np.random.default_rng([light_seed, 7])
        self._gauss_bank = br.standard_normal(n + self._bank_slack, dtype=np.float32)
        self._unif_bank = br.random(n + self._bank_slack, dtype=np.float32)
        if isinstance(self.sensor, StructuredLightConfig):  # the projector's fixed dot pattern
            self._pattern = np.random.default_rng([light_seed, 11]).random((intrinsics.height, intrinsics.width),
                                                                           dtype=np.float32)  # fmt: skip
        lr = np.random.default_rng([light_seed, 99])
        az, el = lr.uniform(0, 2 * np.pi), np.deg2rad(lr.uniform(45, 80))
        self.light_dir = np.array(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], dtype=np.float32
        )

    wall_gradient_rows: int = 64

    def _build_atlas(self) -> None:
        """All scenery textures in one image, so one cv2.remap colours every scenery pixel."""
        regions = []  # (part index, role, image)
        for k, sp in enumerate(self.scene.static):
            lo, img = self._tex[k]
            if img is None:
                regions.append((k, "plain", np.asarray(sp.color, dtype=np.float32).reshape(1, 1, 3)))
            elif lo is not None:
                regions.append((k, "table", img))
            else:
                regions.append((k, "floor", img))
                z = np.linspace(0.0, 1.0, self.wall_gradient_rows, dtype=np.float32)
                grad = np.asarray(sp.color2, dtype=np.float32)[None, None] * (0.8 + 0.2 * z)[:, None, None]
                regions.append((k, "wall", grad))
        width = max(img.shape[1] for _, _, img in regions)
        atlas = np.zeros((sum(img.shape[0] for _, _, img in regions), width, 3), dtype=np.float32)
        self._atlas_regions = []
        y = 0
        for k, role, img in regions:
            atlas[y : y + img.shape[0], : img.shape[1]] = img
            self._atlas_regions.append((k, role, y, img.shape[0], img.shape[1]))
            y += img.shape[0]
        self._atlas = atlas

    # -- geometry --

    def _object_roi(self, pose: np.ndarray) -> np.ndarray:
        """Pixel indices inside the projected bounding rectangles of the objects (where object rays can hit)."""
        H, W = self.K.height, self.K.width
        mask = np.zeros((H, W), dtype=bool)
        R, t = pose[:3, :3], pose[:3, 3]
        for v in self._verts:
            pc = (v - t) @ R
            pc = pc[pc[:, 2] > 1e-3]
            if len(pc) == 0:
                continue
            u = self.K.fx * pc[:, 0] / pc[:, 2] + self.K.cx
            w = self.K.fy * pc[:, 1] / pc[:, 2] + self.K.cy
            u0, u1 = int(max(0, np.floor(u.min()) - 2)), int(min(W, np.ceil(u.max()) + 3))
            v0, v1 = int(max(0, np.floor(w.min()) - 2)), int(min(H, np.ceil(w.max()) + 3))
            if u0 < u1 and v0 < v1:
                mask[v0:v1, u0:u1] = True
        return np.flatnonzero(mask.ravel())

    def _project_roi(self, pose: np.ndarray, points: np.ndarray) -> np.ndarray | None:
        """Flat pixel indices of the bounding rectangle of points projected into the image (None: all)."""
        H, W = self.K.height, self.K.width
        R, t = pose[:3, :3], pose[:3, 3]
        pc = (points - t) @ R
        if np.any(pc[:, 2] <= 1e-3):
            return None
        u = self.K.fx * pc[:, 0] / pc[:, 2] + self.K.cx
        w = self.K.fy * pc[:, 1] / pc[:, 2] + self.K.cy
        u0, u1 = int(max(0, np.floor(u.min()) - 2)), int(min(W, np.ceil(u.max()) + 3))
        v0, v1 = int(max(0, np.floor(w.min()) - 2)), int(min(H, np.ceil(w.max()) + 3))
        if u0 >= u1 or v0 >= v1:
            return np.zeros(0, dtype=np.int64)
        return (np.arange(v0, v1)[:, None] * W + np.arange(u0, u1)[None]).ravel()

    def _shadow_test(self, hit: dict, pose: np.ndarray):
        """(pixel indices, blocked) for table pixels that may lie in an object's shadow, else None."""
        if not self.n_obj or self.light_dir[2] <= 0.05:
            return None
        table = [self.n_obj + i for i, sp in enumerate(self.scene.static) if sp.name == "table"]
        if not table:
            return None
        verts = np.concatenate(self._verts)
        # where the objects' shadows fall on the table plane (z = 0), plus the objects themselves
        ground = verts - (verts[:, 2:3] / self.light_dir[2]) * self.light_dir[None]
        roi = self._project_roi(np.asarray(pose, dtype=float), np.concatenate([verts, ground]))
        if roi is None:
            roi = np.arange(len(hit["t"]))
        idx = roi[hit["part"][roi] == table[0]]
        if len(idx) == 0:
            return None
        o, dp, t = hit["origin"], hit["dirs_planar"], hit["t"][idx]
        rays = np.empty((len(idx), 6), dtype=np.float32)
        for k in range(3):
            rays[:, k] = o[k] + dp[k, idx] * t
        rays[:, 2] += 1e-4  # off the table surface
        rays[:, 3:] = self.light_dir
        blocked = self.rc.test_occlusions(o3d.core.Tensor(rays)).numpy().astype(bool)
        return idx, blocked

    # face codes for axis-aligned scenery: 2 * axis + (normal points to +axis); 6 = not scenery
    _FACE_NORMALS = np.array(
        [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1], [0, 0, 0]], dtype=np.float32
    )

    def _slab(self, o, inv, lo, hi, idx):
        """Ray/box entry for the rays idx (1-D float32 arrays): (t entry or inf, face code)."""
        tn = np.full(len(idx), -np.inf, dtype=np.float32)
        tf = np.full(len(idx), np.inf, dtype=np.float32)
        face = np.zeros(len(idx), dtype=np.int8)
        for ax in range(3):
            iv = inv[ax][idx]
            t1 = (np.float32(lo[ax]) - o[ax]) * iv
            t2 = (np.float32(hi[ax]) - o[ax]) * iv
            near, far = np.minimum(t1, t2), np.maximum(t1, t2)
            # entering through the face whose normal opposes the ray direction
            better = near > tn
            np.copyto(tn, near, where=better)
            np.copyto(face, (iv < 0).view(np.int8) + np.int8(2 * ax), where=better)
            np.minimum(tf, far, out=tf)
        hit = (tn <= tf) & (tn > 0)
        return np.where(hit, tn, np.float32(np.inf)), face

    def cast(self, pose: np.ndarray) -> dict[str, np.ndarray]:
        """Per pixel: z-depth t (inf = nothing), part index (objects first, then scenery; -1 = nothing), the
        unit world normal (not yet turned towards the camera), ray directions and origin."""
        pose = np.asarray(pose, dtype=np.float64)
        R, o = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
        dp = R @ self._dirs_planar  # (3, N), rows contiguous
        dx, dy, dz = dp
        n = dp.shape[1]
        t = np.full(n, np.inf, dtype=np.float32)
        part = np.full(n, -1, dtype=np.int32)
        face = np.full(n, 6, dtype=np.int8)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv = 1.0 / dp
            for pi, sp in enumerate(self.scene.static):
                k = self.n_obj + pi
                if sp.inside:  # the room: where the ray leaves the box, through the face it runs towards
                    lo, hi = sp.boxes[0]
                    tr = np.full(n, np.inf, dtype=np.float32)
                    fr = np.zeros(n, dtype=np.int8)
                    for ax in range(3):
                        pos = dp[ax] > 0
                        ta = (np.where(pos, np.float32(hi[ax]), np.float32(lo[ax])) - o[ax]) * inv[ax]
                        closer = ta < tr
                        np.copyto(tr, ta, where=closer)
                        np.copyto(
                            fr, (~pos).view(np.int8) + np.int8(2 * ax), where=closer
                        )  # normal opposes the ray
                    closer = tr < t
                    np.copyto(t, tr, where=closer)
                    np.copyto(face, fr, where=closer)
                    part[closer] = k
                    continue
                for lo, hi in sp.boxes:
                    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)  # no float64 promotion below
                    if sp.name == "table" and o[2] > hi[2]:
                        # the top face as a plane over all rays; sides only for rays that pass its edges
                        t0 = (hi32[2] - o[2]) * inv[2]
                        x0, y0 = o[0] + t0 * dx, o[1] + t0 * dy
                        top = (
                            (t0 > 0)
                            & (x0 >= lo32[0])
                            & (x0 <= hi32[0])
                            & (y0 >= lo32[1])
                            & (y0 <= hi32[1])
                            & (t0 < t)
                        )
                        np.copyto(t, t0, where=top)
                        face[top] = 5
                        part[top] = k
                        t1 = (lo32[2] - o[2]) * inv[2]
                        x1, y1 = o[0] + t1 * dx, o[1] + t1 * dy
                        sub = np.flatnonzero(
                            ~top
                            & (dz < 0)
                            & (x1 >= lo32[0])
                            & (x1 <= hi32[0])
                            & (y1 >= lo32[1])
                            & (y1 <= hi32[1])
                        )
                    else:
                        corners = np.array(
                            [
                                [a, b, c]
                                for a in (lo[0], hi[0])
                                for b in (lo[1], hi[1])
                                for c in (lo[2], hi[2])
                            ]
                        )
                        sub = self._project_roi(pose, corners)
                        sub = np.arange(n) if sub is None else sub
                    if len(sub) == 0:
                        continue
                    ts, fs = self._slab(o, inv, lo, hi, sub)
                    ok = ts < t[sub]
                    idx = sub[ok]
                    t[idx], face[idx], part[idx] = ts[ok], fs[ok], k
        normal = np.take(self._FACE_NORMALS, face.astype(np.intp), axis=0)  # np.take: 6x faster than []
        d = np.ascontiguousarray(dp.T)
        # Objects: cast only inside their image footprint.
        roi = self._object_roi(pose) if self.n_obj else np.zeros(0, dtype=np.int64)
        if len(roi):
            rays = np.empty((len(roi), 6), dtype=np.float32)
            rays[:, :3] = o
            rays[:, 3:] = d[roi]
            ans = self.rc.cast_rays(o3d.core.Tensor(rays))
            th = ans["t_hit"].numpy()
            closer = th < t[roi]
            idx = roi[closer]
            gid = ans["geometry_ids"].numpy()[closer].astype(np.int64)
            prim = ans["primitive_ids"].numpy()[closer].astype(np.int64)
            uv = ans["primitive_uvs"].numpy()[closer]
            t[idx], part[idx] = th[closer], gid
            for g in np.unique(gid):
                sel = gid == g
                tri = self._tris[g][prim[sel]]
                vn = self._vnormals[g]
                a, b = uv[sel, 0:1], uv[sel, 1:2]
                nn = vn[tri[:, 0]] * (1 - a - b) + vn[tri[:, 1]] * a + vn[tri[:, 2]] * b
                normal[idx[sel]] = nn / np.maximum(np.sqrt((nn * nn).sum(1)), 1e-9)[:, None]
        return {
            "t": t,
            "part": part,
            "face": face,
            "normal": normal,
            "dirs": d,
            "dirs_planar": dp,
            "origin": o,
            "roi": roi,
        }

    # -- shading --

    def _albedo(self, hit: dict) -> tuple[np.ndarray, np.ndarray]:
        """Albedo and shininess per pixel. Scenery pixels get atlas coordinates and one cv2.remap colours them
        all; objects get their procedural texture in their ROI."""
        H, W = self.K.height, self.K.width
        t, part, o, face = hit["t"], hit["part"], hit["origin"], hit["face"]
        n = len(t)
        tf = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
        dp = hit["dirs_planar"]
        px, py, pz = (o[k] + dp[k] * tf for k in range(3))
        shine = np.zeros(n, dtype=np.float32)
        inv_res = np.float32(1.0 / self.texture_res_m)
        mx = np.zeros(n, dtype=np.float32)
        my = np.zeros(n, dtype=np.float32)
        masks: dict[int, np.ndarray] = {}
        for k, role, y0, h, w in self._atlas_regions:
            if k not in masks:
                masks[k] = part == self.n_obj + k
            mask = masks[k]
            sp = self.scene.static[k]
            if role == "plain":
                np.copyto(my, np.float32(y0), where=mask)
            elif role == "table":
                lo = sp.boxes[0][0]
                np.copyto(mx, np.clip((px - np.float32(lo[0])) * inv_res, 0, w - 1), where=mask)
                np.copyto(my, np.clip((py - np.float32(lo[1])) * inv_res, 0, h - 1) + y0, where=mask)
            elif role == "floor":
                floor = mask & (face == 5)
                # wrap into the tile with floor(), several times faster than np.mod on float32
                u, v = px * inv_res, py * inv_res
                u -= np.floor(u * np.float32(1.0 / w)) * np.float32(w)
                v -= np.floor(v * np.float32(1.0 / h)) * np.float32(h)
                np.copyto(mx, np.minimum(u, w - 1), where=floor)
                np.copyto(my, np.minimum(v, h - 1) + y0, where=floor)
            else:  # walls: a vertical gradient
                z0, z1 = sp.boxes[0][0][2], sp.boxes[0][1][2]
                wall = mask & (face != 5)
                zf = np.clip((pz - np.float32(z0)) * np.float32((h - 1) / (z1 - z0)), 0, h - 1)
                np.copyto(my, zf + y0, where=wall)
        albedo = cv2.remap(self._atlas, mx.reshape(H, W), my.reshape(H, W), cv2.INTER_NEAREST).reshape(n, 3)
        roi = hit["roi"]
        if len(roi):
            pr = part[roi]
            for k in np.unique(pr[(pr >= 0) & (pr < self.n_obj)]):
                idx = roi[pr == k]
                obj = self.scene.objects[k]
                mat = obj.spec.params["material"]
                p = np.stack([px[idx], py[idx], pz[idx]], 1)
                albedo[idx] = texture_albedo((p - obj.translation) @ obj.rotation, mat)
                shine[idx] = mat["shine"]
        miss = part < 0
        if miss.any():
            albedo[miss] = 0.0
        return albedo, shine

    def render(
        self, pose: np.ndarray, rng: np.random.Generator | None = None, noise: bool = True
    ) -> RenderResult:
        H, W = self.K.height, self.K.width
        clock = time.perf_counter
        t_start = clock()
        hit = self.cast(pose)
        t_cast = clock()
        t, part = hit["t"], hit["part"]
        valid = np.isfinite(t)
        part_i = part.astype(np.intp)
        inst = np.take(self._inst_lut, part_i)  # part -1 indexes the background slot
        cat = np.take(self._cat_lut, part_i)
        depth_gt = np.where(valid, t, 0.0).astype(np.float32)
        albedo, shine = self._albedo(hit)
        d = hit["dirs"]
        nrm = hit["normal"]  # unit length already
        view = d * -self._inv_len[:, None]
        ndv = np.einsum("ij,ij->i", nrm, view)
        back = ndv < 0
        nrm[back] *= -1  # thin sheets are seen from both sides
        ndv = np.abs(ndv)
        L = self.light
        ndl = np.maximum(nrm @ self.light_dir, 0)
        if L.shadows:
            lit = self._shadow_test(hit, pose)
            if lit is not None:
                idx, blocked = lit
                ndl[idx[blocked]] = 0.0
        shade = (L.ambient * 255.0) + (L.diffuse * 255.0) * ndl + (L.headlight * 255.0) * ndv
        color = albedo * shade[:, None]
        shiny = np.flatnonzero(shine > 0)
        if len(shiny):
            ns, vs = nrm[shiny], view[shiny]
            refl = 2 * ndl[shiny, None] * ns - self.light_dir[None]
            rdv = np.maximum(np.einsum("ij,ij->i", refl, vs), 0)
            color[shiny] += (255.0 * L.specular * shine[shiny] * rdv**L.specular_power)[:, None]
        if not valid.all():
            color[~valid] = 0.0
        t_shade = clock()
        depth = depth_gt
        flying = np.zeros(H * W, dtype=bool)
        if noise:
            rng = rng if rng is not None else np.random.default_rng(0)
            if isinstance(self.sensor, StructuredLightConfig):
                depth, dropped, flying = structured_light_depth(
                    self.sensor, depth_gt, valid, ndv, albedo, shine, (H, W), self.K.fx, self._pattern, rng
                )
            else:
                depth, dropped, flying = self._sensor(depth_gt, valid, ndv, albedo, shine, nrm, view, rng)
            # luminance noise, the same on the three channels (cheap, and what a Bayer sensor mostly shows)
            color += (self._gauss(rng, H * W) * self.sensor.colour_noise + 0.5)[:, None]
        else:
            dropped = valid & ((depth_gt < self.sensor.min_range_m) | (depth_gt > self.sensor.max_range_m))
            depth = np.where(dropped, 0.0, depth_gt).astype(np.float32)
            color += 0.5
        np.clip(color, 0, 255, out=color)
        color8 = color.astype(np.uint8)
        t_end = clock()
        self.last_timing_ms = {
            "cast": 1000 * (t_cast - t_start),
            "shade": 1000 * (t_shade - t_cast),
            "sensor": 1000 * (t_end - t_shade),
            "total": 1000 * (t_end - t_start),
        }
        return RenderResult(
            color=color8.reshape(H, W, 3),
            depth=depth.reshape(H, W),
            depth_gt=depth_gt.reshape(H, W),
            instance=inst.reshape(H, W),
            category=cat.reshape(H, W),
            dropped=dropped.reshape(H, W),
            flying=flying.reshape(H, W),
        )

    def _sensor(self, z, valid, ndv, albedo, shine, nrm, view, rng):
        c = self.sensor
        H, W = self.K.height, self.K.width
        n = H * W
        cos_i = np.clip(ndv, 1e-3, 1.0)
        tan2 = np.minimum(c.noise_angle_gain * (1.0 / (cos_i * cos_i) - 1.0), c.noise_angle_cap)
        sigma = (c.noise_base_m + c.noise_quad_m * z * z) * (1.0 + tan2)
        depth = z + self._gauss(rng, n) * sigma
        # Dropout probabilities, clumped by a coarse random field (Kinect holes come in blobs).
        lum = albedo @ np.array([0.3, 0.5, 0.2], dtype=np.float32)
        p = c.dropout_rate + c.dark_dropout * np.clip((c.dark_albedo - lum) * (1.0 / c.dark_albedo), 0, 1)
        shiny = np.flatnonzero(shine > c.shiny_threshold)
        if len(shiny):  # the sensor's own illumination mirrored straight back saturates the pixel
            mirror = 2 * ndv[shiny] ** 2 - 1  # cos of the angle between view and its reflection
            p[shiny] += np.where(mirror > c.shiny_mirror_cos, c.shiny_dropout * shine[shiny], 0.0)
        gh, gw = -(-H // c.clump_cells), -(-W // c.clump_cells)
        field = rng.uniform(0.0, 2.0, (gh, gw)).astype(np.float32)
        field = np.repeat(np.repeat(field, c.clump_cells, 0), c.clump_cells, 1)[:H, :W].ravel()
        dropped = valid & ((self._uniform(rng, n) < p * field) | (cos_i < c.grazing_cos))
        # Flying pixels: at depth edges a ToF pixel mixes the near and the far surface.
        zi = z.reshape(H, W)
        best = np.zeros((H, W), dtype=np.float32)
        for src, dst in (
            ((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
            ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
            ((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
            ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
        ):
            diff = zi[src] - zi[dst]
            b = best[dst]
            np.copyto(b, diff, where=np.abs(diff) > np.abs(b))
        best = best.ravel()
        edge = valid & (np.abs(best) > c.flying_edge_m) & (z + best > 0)
        cand = np.flatnonzero(edge & ~dropped)
        fly = cand[rng.random(len(cand)) < c.flying_probability]
        depth[fly] = z[fly] + rng.uniform(0.15, 0.85, len(fly)).astype(np.float32) * best[fly]
        flying = np.zeros(n, dtype=bool)
        flying[fly] = True
        depth = np.round(depth * (1.0 / c.quantisation_m)) * c.quantisation_m
        dropped |= valid & ((depth < c.min_range_m) | (depth > c.max_range_m))
        flying &= ~dropped
        depth = np.where(valid & ~dropped, depth, 0.0).astype(np.float32)
        return depth, dropped, flying
