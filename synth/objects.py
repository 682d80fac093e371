"""Procedural instances of the paper's ten industrial categories, and the instance catalogue (`World`).

Every instance is a JSON-able spec (id, category, params); `build_mesh(spec)` turns it into a mesh in its
resting pose (lowest point at z = 0, centred in x, y). Colours and sizes deliberately overlap across
categories (blue gloves, blue cloth, blue pipes; pipes as long as bottles) so no single cue separates them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from common.categories import CATEGORIES
from synth.meshes import (
    Mesh,
    box,
    ellipsoid,
    heightfield,
    hollow_cylinder,
    lathe,
    merge,
    rotation_x,
    rotation_y,
    rotation_z,
    sweep_tube,
    torus,
)

# Linear-ish RGB in [0, 1]; shared by all categories so that colours overlap.
PALETTE: dict[str, tuple[float, float, float]] = {
    "white": (0.86, 0.86, 0.84),
    "clear": (0.72, 0.78, 0.80),
    "grey": (0.50, 0.51, 0.52),
    "dark_grey": (0.22, 0.22, 0.23),
    "black": (0.05, 0.05, 0.06),
    "silver": (0.70, 0.71, 0.73),
    "steel": (0.45, 0.47, 0.50),
    "rust": (0.45, 0.22, 0.10),
    "brass": (0.70, 0.55, 0.25),
    "red": (0.75, 0.12, 0.10),
    "orange": (0.90, 0.45, 0.08),
    "yellow": (0.92, 0.80, 0.15),
    "green": (0.18, 0.55, 0.22),
    "dark_green": (0.10, 0.30, 0.15),
    "blue": (0.15, 0.30, 0.75),
    "light_blue": (0.45, 0.65, 0.88),
    "pink": (0.90, 0.50, 0.60),
    "brown": (0.45, 0.28, 0.14),
    "beige": (0.80, 0.68, 0.50),
    "pale_wood": (0.78, 0.62, 0.40),
}

# Which palette colours each category draws from (with overlaps on purpose).
CATEGORY_COLOURS: dict[str, tuple[str, ...]] = {
    "bottles": ("clear", "white", "blue", "light_blue", "green", "brown", "red", "orange", "yellow"),
    "cans": ("silver", "red", "blue", "green", "yellow", "white", "black", "orange"),
    "chains": ("steel", "silver", "rust", "dark_grey", "yellow", "brass"),
    "cloth": ("white", "blue", "light_blue", "yellow", "green", "red", "pink", "grey", "beige"),
    "gloves": ("blue", "light_blue", "white", "yellow", "orange", "black", "green", "grey"),
    "metal_objects": ("silver", "steel", "rust", "dark_grey", "yellow", "blue", "red", "green", "brass"),
    "pipe_joints": ("grey", "white", "orange", "black", "brass", "steel", "blue", "green", "dark_grey"),
    "plastic_pipe": ("grey", "white", "orange", "green", "blue", "black", "light_blue", "red"),
    "sponges": ("yellow", "green", "pink", "blue", "orange", "beige", "dark_green", "white"),
    "wood_blocks": ("pale_wood", "brown", "beige", "red", "green", "blue", "yellow", "orange"),
}

CATEGORY_TEXTURES: dict[str, tuple[str, ...]] = {
    "bottles": ("label", "plain", "stripes", "label"),
    "cans": ("label", "stripes", "label", "brushed"),
    "chains": ("brushed", "noise", "plain"),
    "cloth": ("weave", "stripes", "noise", "weave"),
    "gloves": ("noise", "plain", "weave", "stripes"),
    "metal_objects": ("brushed", "noise", "plain", "stripes"),
    "pipe_joints": ("plain", "noise", "label", "brushed"),
    "plastic_pipe": ("label", "plain", "stripes", "noise"),
    "sponges": ("pores", "pores", "noise", "weave"),
    "wood_blocks": ("grain", "grain", "noise", "stripes"),
}

# How shiny (specular) each category tends to be: metal and cans are shiny, cloth and sponges matte.
CATEGORY_SHINE: dict[str, tuple[float, float]] = {
    "bottles": (0.3, 0.7),
    "cans": (0.5, 0.95),
    "chains": (0.4, 0.9),
    "cloth": (0.0, 0.05),
    "gloves": (0.05, 0.4),
    "metal_objects": (0.3, 0.9),
    "pipe_joints": (0.1, 0.6),
    "plastic_pipe": (0.1, 0.5),
    "sponges": (0.0, 0.05),
    "wood_blocks": (0.0, 0.15),
}


@dataclass(frozen=True)
class InstanceSpec:
    """One physical object of the catalogue: `params` holds its shape and its material."""

    id: str
    category: str
    params: dict = field(hash=False, compare=False)

    def to_dict(self) -> dict:
        return {"id": self.id, "category": self.category, "params": self.params}


def _f(x) -> float:
    return round(float(x), 5)


def _material(rng: np.random.Generator, category: str) -> dict:
    names = CATEGORY_COLOURS[category]
    c1 = names[rng.integers(len(names))]
    c2 = names[rng.integers(len(names))]

    def jitter(c: str) -> list[float]:
        return [
            _f(np.clip(v * rng.uniform(0.85, 1.15) + rng.normal(0, 0.03), 0.02, 0.98)) for v in PALETTE[c]
        ]

    lo, hi = CATEGORY_SHINE[category]
    tex = CATEGORY_TEXTURES[category]
    axis = rng.normal(size=3)
    return {
        "color": jitter(c1),
        "color2": jitter(c2 if c2 != c1 else "white"),
        "color_names": [c1, c2],
        "texture": tex[rng.integers(len(tex))],
        "freq": _f(rng.uniform(40, 160)),
        "axis": [_f(a) for a in axis / np.linalg.norm(axis)],
        "phase": _f(rng.uniform(0, 2 * np.pi)),
        "contrast": _f(rng.uniform(0.25, 0.7)),
        "shine": _f(rng.uniform(lo, hi)),
        "noise_seed": int(rng.integers(1 << 30)),
    }


# --- shape parameters per category -------------------------------------------------------------------


def _p_bottles(rng):
    h = rng.uniform(0.12, 0.32)
    return {
        "height": _f(h),
        "radius": _f(h * rng.uniform(0.14, 0.26)),
        "neck": _f(rng.uniform(0.25, 0.45)),
        "lying": bool(rng.random() < 0.55),
        "squash": _f(rng.uniform(0.7, 1.0)),
    }


def _p_cans(rng):
    h = rng.uniform(0.07, 0.19)
    return {
        "height": _f(h),
        "radius": _f(rng.uniform(0.028, 0.06)),
        "lying": bool(rng.random() < 0.4),
        "crush": _f(rng.uniform(0.0, 0.35) if rng.random() < 0.5 else 0.0),
        "dent_seed": int(rng.integers(1 << 30)),
    }


def _p_chains(rng):
    return {
        "links": int(rng.integers(5, 14)),
        "link_length": _f(rng.uniform(0.025, 0.055)),
        "wire": _f(rng.uniform(0.003, 0.007)),
        "curve": _f(rng.uniform(-2.5, 2.5)),
        "wiggle_seed": int(rng.integers(1 << 30)),
    }


def _p_cloth(rng):
    return {
        "width": _f(rng.uniform(0.14, 0.34)),
        "depth": _f(rng.uniform(0.12, 0.30)),
        "crumple": _f(rng.uniform(0.01, 0.05)),
        "folds": int(rng.integers(2, 7)),
        "shape_seed": int(rng.integers(1 << 30)),
    }


def _p_gloves(rng):
    return {
        "length": _f(rng.uniform(0.18, 0.30)),
        "width": _f(rng.uniform(0.07, 0.11)),
        "thickness": _f(rng.uniform(0.015, 0.03)),
        "spread": _f(rng.uniform(0.0, 0.35)),
        "curl": _f(rng.uniform(0.0, 0.5)),
        "cuff": _f(rng.uniform(0.2, 0.45)),
    }


def _p_metal(rng):
    kind = ("bracket", "plate", "nut", "angle")[rng.integers(4)]
    return {
        "kind": kind,
        "length": _f(rng.uniform(0.05, 0.25)),
        "width": _f(rng.uniform(0.03, 0.10)),
        "thickness": _f(rng.uniform(0.003, 0.012)),
        "nut_size": _f(rng.uniform(0.025, 0.07)),
    }


def _p_joints(rng):
    kind = ("elbow", "tee", "flange")[rng.integers(3)]
    r = rng.uniform(0.018, 0.05)
    return {
        "kind": kind,
        "radius": _f(r),
        "wall": _f(r * rng.uniform(0.12, 0.25)),
        "arm": _f(rng.uniform(1.5, 3.5) * r),
        "bend": _f(rng.uniform(0.9, 1.3) * r * 1.5),
        "angle": _f(rng.choice([np.pi / 2, np.pi / 4, 2 * np.pi / 3])),
    }


def _p_pipe(rng):
    return {
        "length": _f(rng.uniform(0.10, 0.36)),
        "radius": _f(rng.uniform(0.012, 0.05)),
        "wall": _f(rng.uniform(0.002, 0.006)),
    }


def _p_sponges(rng):
    return {
        "size": [_f(rng.uniform(0.06, 0.15)), _f(rng.uniform(0.05, 0.10)), _f(rng.uniform(0.02, 0.05))],
        "bumpiness": _f(rng.uniform(0.001, 0.004)),
        "scourer": bool(rng.random() < 0.4),
        "shape_seed": int(rng.integers(1 << 30)),
    }


def _p_wood(rng):
    kind = "dowel" if rng.random() < 0.25 else "block"
    return {
        "kind": kind,
        "size": [_f(rng.uniform(0.05, 0.26)), _f(rng.uniform(0.03, 0.10)), _f(rng.uniform(0.02, 0.08))],
        "sides": int(rng.choice([6, 8, 24])),
    }


# --- mesh builders -----------------------------------------------------------------------------------


def _lay_down(m: Mesh) -> Mesh:
    """Lie a z-up object of revolution on its side (axis along x)."""
    return m.transformed(rotation_y(np.pi / 2))


def _m_bottles(p):
    h, r, nk = p["height"], p["radius"], p["neck"]
    rn = r * nk
    prof = [
        (0, 0),
        (0.85 * r, 0),
        (r, 0.03 * h),
        (r, 0.62 * h),
        (0.8 * r, 0.72 * h),
        (rn * 1.1, 0.82 * h),
        (rn, 0.86 * h),
        (rn, 0.9 * h),
        (rn * 1.25, 0.9 * h),
        (rn * 1.25, h),
        (0, h),
    ]
    m = lathe(prof, 40).scaled([1.0, p["squash"], 1.0])
    return _lay_down(m) if p["lying"] else m


def _m_cans(p):
    h, r = p["height"], p["radius"]
    rng = np.random.default_rng(p["dent_seed"])
    k, ph = rng.integers(2, 5), rng.uniform(0, 2 * np.pi, 3)
    crush = p["crush"]

    def dent(theta, z):
        return 1.0 - crush * 0.3 * (np.sin(k * theta + ph[0]) * np.sin(np.pi * z / h + ph[1]) * 0.5 + 0.5)

    prof = [(0, 0), (0.85 * r, 0), (r, 0.06 * h), (r, 0.5 * h), (r, 0.92 * h), (0.88 * r, h), (0, h)]
    m = lathe(prof, 40, dent).scaled([1.0, 1.0 - 0.4 * crush, 1.0 - 0.3 * crush])
    return _lay_down(m) if p["lying"] else m


def _m_chains(p):
    rng = np.random.default_rng(p["wiggle_seed"])
    n, ll, w = p["links"], p["link_length"], p["wire"]
    pitch = ll - 2 * w  # consecutive links interlock
    s = np.arange(n) * pitch
    heading = p["curve"] * s / max(s[-1], 1e-6) + rng.normal(0, 0.15, n).cumsum() * 0.5
    links = []
    pos = np.zeros(2)
    for i in range(n):
        ring = torus(ll / 4, w, 18, 8).scaled([1.6, 0.8, 1.0])  # elongated link, long axis x
        if i % 2 == 1:
            ring = ring.transformed(rotation_x(np.pi / 2))  # alternate links stand up
            z = ll * 0.8 / 4 + w
        else:
            z = w
        links.append(ring.transformed(rotation_z(heading[i]), [pos[0], pos[1], z]))
        pos = pos + pitch * np.array([np.cos(heading[i]), np.sin(heading[i])])
    return merge(links)


def _smooth_noise(rng, rows, cols, blobs):
    y, x = np.mgrid[0:rows, 0:cols] / max(rows, cols)
    out = np.zeros((rows, cols))
    for _ in range(blobs):
        cx, cy, s = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.08, 0.3)
        out += rng.uniform(0.3, 1.0) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return out


def _m_cloth(p):
    rng = np.random.default_rng(p["shape_seed"])
    rows = cols = 28
    hgt = _smooth_noise(rng, rows, cols, p["folds"] * 2)
    # Sharp ridges where the cloth folds over itself.
    y, x = np.mgrid[0:rows, 0:cols] / cols
    for _ in range(p["folds"]):
        a, c = rng.uniform(0, np.pi), rng.uniform(0.2, 0.8)
        d = np.abs(np.cos(a) * x + np.sin(a) * y - c)
        hgt += rng.uniform(0.4, 1.0) * np.exp(-d / 0.05)
    hgt = p["crumple"] * hgt / hgt.max() + 0.002
    warp = np.stack([_smooth_noise(rng, rows, cols, 4) - 0.5, _smooth_noise(rng, rows, cols, 4) - 0.5], -1)
    warp *= 0.25 * min(p["width"], p["depth"])
    return heightfield(p["width"], p["depth"], hgt, warp)


def _m_gloves(p):
    L, W, T = p["length"], p["width"], p["thickness"]
    palm_l = L * 0.45
    parts = [ellipsoid([palm_l / 2, W / 2, T / 2], 24, 12).translated([0, 0, T / 2])]
    # cuff behind the palm
    cuff_l = L * p["cuff"]
    parts.append(
        ellipsoid([cuff_l / 2 + 0.01, W * 0.45, T * 0.45], 20, 10).translated(
            [-palm_l / 2 - cuff_l / 2 + 0.01, 0, T * 0.45]
        )
    )
    finger_l = L * 0.35
    # Fingers and thumb grow from points inside the palm so the glove is one connected piece.
    for i, off in enumerate(np.linspace(-0.3, 0.3, 4)):
        ang = off * p["spread"]
        fl = finger_l * (0.8 if i in (0, 3) else 1.0)
        base = np.array([0.35 * palm_l, off * W])
        c = base + 0.45 * fl * np.array([np.cos(ang), np.sin(ang)])
        f = ellipsoid([fl / 2, W * 0.11, T * 0.32], 16, 8)
        parts.append(f.transformed(rotation_z(ang), [c[0], c[1], T * 0.32]))
    thumb_l = finger_l * 0.8
    ta = 0.9 + p["spread"]
    c = np.array([-0.05 * palm_l, 0.36 * W]) + 0.45 * thumb_l * np.array([np.cos(ta), np.sin(ta)])
    thumb = ellipsoid([thumb_l / 2, W * 0.13, T * 0.33], 16, 8)
    parts.append(thumb.transformed(rotation_z(ta), [c[0], c[1], T * 0.33]))
    m = merge(parts)
    if p["curl"] > 0:  # lift the finger tips a little: a glove that was dropped, not laid flat
        v = m.vertices.copy()
        xs = np.clip((v[:, 0] - palm_l / 4) / L, 0, None) / 0.6
        v[:, 2] += p["curl"] * 0.05 * xs**2
        m = Mesh(v, m.triangles)
    return m


def _m_metal(p):
    k, L, W, t = p["kind"], p["length"], p["width"], p["thickness"]
    if k == "plate":
        return box([L, W, t], 1).translated([0, 0, t / 2])
    if k == "nut":
        s = p["nut_size"]
        h = s * 0.8
        prof = [
            (s * 0.28, 0),
            (s / 2, 0),
            (s / 2, 0),
            (s / 2, h),
            (s / 2, h),
            (s * 0.28, h),
            (s * 0.28, h),
            (s * 0.28, 0),
        ]
        return lathe(prof, 6)
    if k == "angle":  # L-profile section: one flange on the table, one standing up
        t2 = max(t, 0.004)
        return merge(
            [
                box([L, W, t2]).translated([0, 0, t2 / 2]),
                box([L, t2, W]).translated([0, W / 2 - t2 / 2, W / 2]),
            ]
        )
    # bracket: short L with a hole-less second leg at an angle
    leg = W * 0.9
    base = box([L * 0.5, W, t]).translated([0, 0, t / 2])
    up = box([t, W, leg]).translated([L * 0.25 - t / 2, 0, leg / 2])
    return merge([base, up])


def _m_joints(p):
    k, r, w = p["kind"], p["radius"], p["wall"]
    if k == "flange":
        disc_r = r * 1.9
        h = r * 0.35
        prof = [
            (r - w, 0),
            (disc_r, 0),
            (disc_r, 0),
            (disc_r, h),
            (disc_r, h),
            (r, h),
            (r, h),
            (r, h + p["arm"]),
            (r, h + p["arm"]),
            (r - w, h + p["arm"]),
            (r - w, h + p["arm"]),
            (r - w, 0),
        ]
        return lathe(prof, 36)
    if k == "tee":
        main = (
            hollow_cylinder(r, r - w, 2 * p["arm"], 32)
            .translated([0, 0, -p["arm"]])
            .transformed(rotation_y(np.pi / 2))
        )
        branch = hollow_cylinder(r, r - w, p["arm"], 32).transformed(rotation_x(-np.pi / 2))
        return merge([main, branch])
    # elbow: an arc of the given angle with straight stubs
    R, a = p["bend"], p["angle"]
    s = np.linspace(0, a, 16)
    arc = np.stack([R * np.sin(s), R * (1 - np.cos(s)), np.zeros_like(s)], 1)
    d0 = np.array([-1.0, 0, 0])
    d1 = np.array([np.cos(a), np.sin(a), 0])
    stub = r * 0.8
    path = np.concatenate([[arc[0] + d0 * stub], arc, [arc[-1] + d1 * stub]])
    return sweep_tube(path, r, r - w, 28)


def _m_pipe(p):
    return _lay_down(hollow_cylinder(p["radius"], p["radius"] - p["wall"], p["length"], 36))


def _m_sponges(p):
    sx, sy, sz = p["size"]
    m = box([sx, sy, sz], 8)
    rng = np.random.default_rng(p["shape_seed"])
    v = m.vertices.copy()
    # Rounded, slightly squashed foam: pull corners in, add bumps.
    v *= 1.0 - 0.08 * (np.abs(v / (np.array([sx, sy, sz]) / 2)) ** 4).sum(1, keepdims=True) / 3
    k = rng.normal(size=(3, 3)) * 60
    ph = rng.uniform(0, 2 * np.pi, 3)
    v += p["bumpiness"] * np.sin(v @ k + ph).sum(1, keepdims=True) / 3 * np.sign(v)
    return Mesh(v, m.triangles).translated([0, 0, -v[:, 2].min()])


def _m_wood(p):
    sx, sy, sz = p["size"]
    if p["kind"] == "dowel":
        r = min(sy, sz) / 2
        prof = [(0, 0), (r, 0), (r, 0), (r, sx), (r, sx), (0, sx)]
        return _lay_down(lathe(prof, p["sides"]))
    return box([sx, sy, sz], 1).translated([0, 0, sz / 2])


CATEGORY_PARAMS: dict[str, Callable[[np.random.Generator], dict]] = {
    "bottles": _p_bottles,
    "cans": _p_cans,
    "chains": _p_chains,
    "cloth": _p_cloth,
    "gloves": _p_gloves,
    "metal_objects": _p_metal,
    "pipe_joints": _p_joints,
    "plastic_pipe": _p_pipe,
    "sponges": _p_sponges,
    "wood_blocks": _p_wood,
}
CATEGORY_MESHES: dict[str, Callable[[dict], Mesh]] = {
    "bottles": _m_bottles,
    "cans": _m_cans,
    "chains": _m_chains,
    "cloth": _m_cloth,
    "gloves": _m_gloves,
    "metal_objects": _m_metal,
    "pipe_joints": _m_joints,
    "plastic_pipe": _m_pipe,
    "sponges": _m_sponges,
    "wood_blocks": _m_wood,
}
assert set(CATEGORY_PARAMS) == set(CATEGORIES)


def make_instance(category: str, index: int, rng: np.random.Generator) -> InstanceSpec:
    if category not in CATEGORY_PARAMS:
        raise ValueError(f"category: unknown class {category!r}; known: {', '.join(CATEGORIES)}")
    params = CATEGORY_PARAMS[category](rng)
    params["material"] = _material(rng, category)
    return InstanceSpec(id=f"{category}-{index:03d}", category=category, params=params)


def build_mesh(spec: InstanceSpec) -> Mesh:
    """The instance's mesh in its resting pose: lowest point on z = 0, centred in x, y, metres."""
    return _cached_mesh(spec.category, json.dumps(spec.params, sort_keys=True)).copy()


@lru_cache(maxsize=512)
def _cached_mesh(category: str, params_json: str) -> Mesh:
    return CATEGORY_MESHES[category](json.loads(params_json)).rest_on_ground()


@dataclass
class WorldConfig:
    instances_per_category: int = 22  # the paper: 217 objects over 10 categories
    test_fraction: float = 0.3  # the paper: 147 train / 60 test instances


class World:
    """The catalogue of procedural instances for the ten categories with a fixed train/test split by seed."""

    def __init__(self, seed: int = 0, config: WorldConfig | None = None):
        self.seed = int(seed)
        self.config = config or WorldConfig()
        if self.config.instances_per_category < 2:
            raise ValueError(
                f"instances_per_category: need at least 2 (one train, one test), got {self.config.instances_per_category}"
            )
        if not 0.0 < self.config.test_fraction < 1.0:
            raise ValueError(f"test_fraction: must be in (0, 1), got {self.config.test_fraction}")
        self._split: dict[str, dict[str, list[InstanceSpec]]] = {}
        for ci, cat in enumerate(CATEGORIES):
            rng = np.random.default_rng([self.seed, ci, 17])
            specs = [make_instance(cat, i, rng) for i in range(self.config.instances_per_category)]
            order = rng.permutation(len(specs))
            n_test = max(1, int(round(self.config.test_fraction * len(specs))))
            test = sorted((specs[i] for i in order[:n_test]), key=lambda s: s.id)
            train = sorted((specs[i] for i in order[n_test:]), key=lambda s: s.id)
            self._split[cat] = {"train": train, "test": test}

    def instances(self, category: str, split: str = "train") -> list[InstanceSpec]:
        if category not in self._split:
            raise ValueError(f"category: unknown class {category!r}; known: {', '.join(CATEGORIES)}")
        if split == "all":
            return sorted(self._split[category]["train"] + self._split[category]["test"], key=lambda s: s.id)
        if split not in ("train", "test"):
            raise ValueError(f"split: must be 'train', 'test' or 'all', got {split!r}")
        return list(self._split[category][split])

    def get(self, instance_id: str) -> InstanceSpec:
        cat = instance_id.rsplit("-", 1)[0]
        for s in self.instances(cat, "all"):
            if s.id == instance_id:
                return s
        raise ValueError(f"instance_id: no instance {instance_id!r} in this world")

    def mesh(self, spec: InstanceSpec | str) -> Mesh:
        return build_mesh(self.get(spec) if isinstance(spec, str) else spec)
