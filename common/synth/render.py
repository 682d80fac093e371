"""CPU, headless rendering of a scene with open3d's RaycastingScene, and a Kinect-v2-like depth sensor model.

Rays are cast once per frame; colour is shaded from interpolated vertex normals and a per-instance procedural
texture evaluated in the object's own coordinates (so it moves with the object), all vectorised in numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from common.dataset import Intrinsics
from common.synth.scene import Scene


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


def _static_albedo(p: np.ndarray, color, texture: str, seed: int) -> np.ndarray:
    c = np.asarray(color, dtype=np.float32)[None]
    if texture == "wood":
        n = _noise(p, seed, 8.0, 3)
        w = 0.5 + 0.5 * np.sin(120 * p[:, 1] + 6 * n)
        return np.clip(c * (1 - 0.18 * w[:, None]) + 0.02 * n[:, None], 0, 1)
    if texture == "noise":
        return np.clip(c * (1 + 0.10 * _noise(p, seed, 30.0)[:, None]), 0, 1)
    return c + np.zeros((len(p), 1), dtype=np.float32)


# --- renderer ----------------------------------------------------------------------------------------


class SceneRenderer:
    """Holds the raycasting scene of one static table-top; `render(pose)` gives one frame."""

    def __init__(
        self,
        scene: Scene,
        intrinsics: Intrinsics,
        *,
        light_seed: int = 0,
        sensor: SensorConfig | None = None,
        light: LightConfig | None = None,
    ):
        self.scene = scene
        self.K = intrinsics
        self.sensor = sensor or SensorConfig()
        self.light = light or LightConfig()
        self.rc = o3d.t.geometry.RaycastingScene()
        self._geom: dict[int, tuple[str, int]] = {}  # geometry id -> ("obj", index) | ("static", index)
        self._tris: dict[int, np.ndarray] = {}
        self._vnormals: dict[int, np.ndarray] = {}
        for i, obj in enumerate(scene.objects):
            gid = self._add(obj.mesh)
            self._geom[gid] = ("obj", i)
            self._tris[gid] = obj.mesh.triangles
            self._vnormals[gid] = obj.mesh.vertex_normals().astype(np.float32)
        for i, part in enumerate(scene.static):
            self._geom[self._add(part.mesh)] = ("static", i)
        self.num_geometries = len(self._geom)
        # Lookup tables from geometry id to instance/category id (invalid id -> last slot = background).
        self._inst_lut = np.zeros(self.num_geometries + 1, dtype=np.uint16)
        self._cat_lut = np.zeros(self.num_geometries + 1, dtype=np.uint8)
        for gid, (kind, i) in self._geom.items():
            if kind == "obj":
                self._inst_lut[gid] = scene.objects[i].instance_id
                self._cat_lut[gid] = scene.objects[i].category_id
        # Pixel rays in the camera frame with z = 1, so the ray parameter t is the z-depth.
        u, v = np.meshgrid(np.arange(intrinsics.width, dtype=np.float32), np.arange(intrinsics.height, dtype=np.float32))
        self._dirs_cam = np.stack(
            [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1
        ).reshape(-1, 3)
        lr = np.random.default_rng([light_seed, 99])
        az, el = lr.uniform(0, 2 * np.pi), np.deg2rad(lr.uniform(45, 80))
        self.light_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], dtype=np.float32)
        self.light_seed = light_seed

    def _add(self, mesh) -> int:
        return self.rc.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )

    def cast(self, pose: np.ndarray) -> dict[str, np.ndarray]:
        pose = np.asarray(pose, dtype=np.float32)
        R, t = pose[:3, :3], pose[:3, 3]
        d = self._dirs_cam @ R.T
        rays = np.concatenate([np.broadcast_to(t, d.shape), d], 1).astype(np.float32)
        ans = self.rc.cast_rays(o3d.core.Tensor(rays))
        return {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_ids", "primitive_uvs", "primitive_normals")} | {
            "dirs": d,
            "origin": t,
        }

    def render(self, pose: np.ndarray, rng: np.random.Generator | None = None, noise: bool = True) -> RenderResult:
        H, W = self.K.height, self.K.width
        hit = self.cast(pose)
        t_hit = hit["t_hit"]
        gids = hit["geometry_ids"].astype(np.int64)
        valid = np.isfinite(t_hit)
        gids = np.where(valid, gids, self.num_geometries)
        inst = self._inst_lut[gids]
        cat = self._cat_lut[gids]
        depth_gt = np.where(valid, t_hit, 0.0).astype(np.float32)

        d = hit["dirs"]
        normals = hit["primitive_normals"].astype(np.float32)
        albedo = np.zeros((H * W, 3), dtype=np.float32)
        shine = np.zeros(H * W, dtype=np.float32)
        points = hit["origin"][None] + d * depth_gt[:, None]
        uvs = hit["primitive_uvs"]
        prim = hit["primitive_ids"].astype(np.int64)
        for gid, (kind, i) in self._geom.items():
            m = gids == gid
            if not m.any():
                continue
            idx = np.flatnonzero(m)
            if kind == "obj":
                obj = self.scene.objects[i]
                tri = self._tris[gid][prim[idx]]
                vn = self._vnormals[gid]
                a, b = uvs[idx, 0:1], uvs[idx, 1:2]
                normals[idx] = vn[tri[:, 0]] * (1 - a - b) + vn[tri[:, 1]] * a + vn[tri[:, 2]] * b
                p_local = (points[idx] - obj.translation) @ obj.rotation
                mat = obj.spec.params["material"]
                albedo[idx] = texture_albedo(p_local, mat)
                shine[idx] = mat["shine"]
            else:
                part = self.scene.static[i]
                albedo[idx] = _static_albedo(points[idx], part.color, part.texture, self.light_seed + i)
        nrm = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
        view = -d / np.linalg.norm(d, axis=1, keepdims=True)
        ndv = (nrm * view).sum(1)
        flip = ndv < 0  # thin sheets are seen from both sides
        nrm[flip] *= -1
        ndv = np.abs(ndv)
        L = self.light
        ndl = np.clip(nrm @ self.light_dir, 0, None)
        refl = 2 * ndl[:, None] * nrm - self.light_dir[None]
        rdv = np.clip((refl * view).sum(1), 0, None)
        spec = L.specular * shine * rdv**L.specular_power
        shade = L.ambient + L.diffuse * ndl + L.headlight * ndv
        color = albedo * shade[:, None] + spec[:, None]
        color[~valid] = 0.0

        depth = depth_gt.copy()
        dropped = np.zeros(H * W, dtype=bool)
        flying = np.zeros(H * W, dtype=bool)
        color8f = color * 255.0
        if noise:
            rng = rng if rng is not None else np.random.default_rng(0)
            depth, dropped, flying = self._sensor(depth_gt, valid, ndv, albedo, shine, nrm, view, rng)
            s = self.sensor.colour_noise
            color8f = color8f + rng.standard_normal(color8f.shape, dtype=np.float32) * s
        else:
            out_of_range = valid & ((depth_gt < self.sensor.min_range_m) | (depth_gt > self.sensor.max_range_m))
            depth[out_of_range] = 0.0
            dropped = out_of_range
        color8 = np.clip(color8f + 0.5, 0, 255).astype(np.uint8)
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
        tan2 = (1 - cos_i**2) / cos_i**2
        sigma = (c.noise_base_m + c.noise_quad_m * z * z) * (1 + np.minimum(c.noise_angle_gain * tan2, c.noise_angle_cap))
        depth = z + rng.standard_normal(n, dtype=np.float32) * sigma
        # Dropout probabilities, clumped by a coarse random field (Kinect holes come in blobs).
        lum = albedo @ np.array([0.3, 0.5, 0.2], dtype=np.float32)
        p = np.full(n, c.dropout_rate, dtype=np.float32)
        p += c.dark_dropout * np.clip((c.dark_albedo - lum) / c.dark_albedo, 0, 1)
        refl = 2 * ndv[:, None] * nrm - view  # mirror direction of the sensor's own illumination
        mirror = (refl * view).sum(1)
        p += np.where((shine > c.shiny_threshold) & (mirror > c.shiny_mirror_cos), c.shiny_dropout * shine, 0.0)
        p = np.where(cos_i < c.grazing_cos, 1.0, p)
        gh, gw = -(-H // c.clump_cells), -(-W // c.clump_cells)
        field = rng.uniform(0.0, 2.0, (gh, gw)).astype(np.float32)
        field = np.repeat(np.repeat(field, c.clump_cells, 0), c.clump_cells, 1)[:H, :W].ravel()
        dropped = valid & (rng.random(n, dtype=np.float32) < np.clip(p * field, 0, 1))
        # Flying pixels: at depth edges a ToF pixel mixes the near and the far surface.
        zi = z.reshape(H, W)
        best = np.zeros((H, W), dtype=np.float32)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nb = np.roll(zi, (dy, dx), axis=(0, 1))
            diff = nb - zi
            best = np.where(np.abs(diff) > np.abs(best), diff, best)
        best = best.ravel()
        edge = valid & (np.abs(best) > c.flying_edge_m) & (z + best > 0)
        flying = edge & (rng.random(n, dtype=np.float32) < c.flying_probability) & ~dropped
        alpha = rng.uniform(0.15, 0.85, n).astype(np.float32)
        depth = np.where(flying, z + alpha * best, depth)
        depth = np.round(depth / c.quantisation_m) * c.quantisation_m
        out_of_range = (depth < c.min_range_m) | (depth > c.max_range_m)
        dropped = dropped | (valid & out_of_range)
        depth = np.where(valid & ~dropped, depth, 0.0).astype(np.float32)
        return depth, dropped, flying & ~dropped
