"""Bin and shelf scenes beside the table top: walls on two or three sides, objects leaning on walls, stacked,
lying flat, thin sticks in bundles (what waste-sorting robots see in trays, bins and shelves).

Both layouts have a floor whose top is z = 0 (a bin's bottom, a shelf's board; named "table" so the renderer
textures it and casts shadows on it) and vertical walls as axis-aligned boxes; the open side faces -y, where
the camera is (`camera_arc`). Placement keeps the objects' footprint hulls apart (as on the table top), inside
the walls; a leaning object is tilted about an axis parallel to its wall until its top rests against it; a
stacked object lies on top of a flat-topped one (its lowest point above the other's highest); a bundle is
4-7 thin dowels of one wooden instance tied into one object (one ground-truth instance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.camera import ArcConfig
from synth.meshes import Mesh, lathe, merge, rotation_x, rotation_z
from synth.objects import InstanceSpec, build_mesh
from synth.scene import PlacedObject, Scene, SceneConfig, StaticPart, _box, _hull, polygons_overlap

LAYOUTS = ("tabletop", "bin", "shelf")
FLAT_TOPPED = ("wood_blocks", "sponges", "metal_objects", "cloth")  # what another object can be stacked on


@dataclass
class LayoutConfig:
    layout: str = "bin"
    width_m: tuple[float, float] = (0.50, 0.70)  # inner size along x
    depth_m: tuple[float, float] = (0.36, 0.48)  # inner size along y
    wall_height_m: tuple[float, float] = (0.12, 0.24)  # bin walls; a shelf's compartment is taller
    wall_thickness_m: float = 0.015
    three_walls_probability: float = 0.6  # else two (the back and one side)
    lean_probability: float = 0.45
    stack_probability: float = 0.2
    bundle_probability: float = 0.6  # per scene: one wooden instance becomes a bundle of thin sticks
    wall_gap_m: float = 0.0005
    max_tries: int = 400

    @classmethod
    def shelf(cls) -> LayoutConfig:
        return cls(layout="shelf", width_m=(0.6, 0.8), depth_m=(0.32, 0.42), wall_height_m=(0.30, 0.38))


def camera_arc(layout: str) -> ArcConfig:
    """Where a camera looks into a bin (from above the open side) or a shelf (from in front, a little above)."""
    if layout == "bin":
        return ArcConfig(arc_deg=40, arc_jitter_deg=8, elevation_min_deg=45, elevation_max_deg=70,
                         distance_min_m=0.5, distance_max_m=0.65, azimuth_deg=-90.0)  # fmt: skip
    if layout == "shelf":
        return ArcConfig(arc_deg=40, arc_jitter_deg=8, elevation_min_deg=10, elevation_max_deg=25,
                         distance_min_m=0.5, distance_max_m=0.65, azimuth_deg=-90.0)  # fmt: skip
    return ArcConfig()


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _inside(rng: np.random.Generator, coords: np.ndarray, lo: float, hi: float) -> float:
    """A shift that puts the span of `coords` at a random place within [lo, hi] (centred if it is wider)."""
    a, b = coords.min(), coords.max()
    room = (hi - lo) - (b - a)
    return float(lo - a + (rng.uniform(0, room) if room > 0 else room / 2))


def bundle_mesh(spec: InstanceSpec, rng: np.random.Generator) -> Mesh:
    """4-7 thin dowels (radius 4-8 mm, 15-30 cm) side by side in one or two layers, lying along x."""
    r = rng.uniform(0.004, 0.008)
    length = rng.uniform(0.15, 0.30)
    prof = [(0, 0), (r, 0), (r, 0), (r, length), (r, length), (0, length)]
    stick = lathe(prof, int(spec.params.get("sides", 8))).transformed(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]))
    n = int(rng.integers(4, 8))
    bottom = (n + 1) // 2
    parts = []
    for k in range(n):
        row, col = (0, k) if k < bottom else (1, k - bottom)
        y = (2 * col + row - (bottom - 1)) * r * 1.002
        z = row * r * np.sqrt(3) * 1.002
        shift = rng.uniform(-0.015, 0.015)  # the sticks' ends are not flush
        parts.append(stick.translated([shift, y, z]))
    return merge(parts).rest_on_ground()


def _static(rng: np.random.Generator, c: LayoutConfig, w: float, d: float, hw: float, walls: list[str]):
    t = c.wall_thickness_m
    if c.layout == "bin":
        colours = [(0.25, 0.35, 0.55), (0.55, 0.55, 0.52), (0.18, 0.45, 0.30), (0.70, 0.50, 0.20), (0.3, 0.3, 0.32)]
        base = (0.0, 0.0, 0.0)
        floor_c = wall_c = colours[rng.integers(len(colours))]
        floor_tex = "noise"
    else:
        woods = [(0.60, 0.45, 0.30), (0.78, 0.70, 0.55), (0.85, 0.84, 0.80), (0.45, 0.33, 0.22)]
        floor_c = wall_c = woods[rng.integers(len(woods))]
        base = (0.0, 0.0, rng.uniform(0.35, 0.8))  # the board's height above the room floor
        floor_tex = "wood" if floor_c[0] > floor_c[2] + 0.15 else "noise"
    floor = _box([-w / 2 - t, -d / 2, -t], [w / 2 + t, d / 2 + t, 0.0])
    boxes = {
        "back": _box([-w / 2 - t, d / 2, 0.0], [w / 2 + t, d / 2 + t, hw]),
        "left": _box([-w / 2 - t, -d / 2, 0.0], [-w / 2, d / 2, hw]),
        "right": _box([w / 2, -d / 2, 0.0], [w / 2 + t, d / 2, hw]),
    }
    parts = [StaticPart("table", [floor], floor_c, floor_tex)]
    parts.append(StaticPart("walls", [boxes[k] for k in walls], tuple(0.92 * x for x in wall_c), "plain"))
    if c.layout == "shelf":  # the board above, and the cabinet below (set back under the board)
        top = _box([-w / 2 - t, -d / 2, hw], [w / 2 + t, d / 2 + t, hw + 0.02])
        below = [_box([-w / 2 - t, -d / 2 + 0.05, -base[2]], [w / 2 + t, d / 2 + t, -t])]
        parts.append(StaticPart("boards", [top, *below], tuple(0.85 * x for x in wall_c), "plain"))
    r = 3.0
    room = _box([-r, -r, -max(base[2], t) - 0.001], [r, r, 2.6])
    parts.append(StaticPart("room", [room], (0.42, 0.40, 0.38), "room", inside=True, color2=(0.78, 0.76, 0.70)))
    return parts


def _place(specs, meshes, rng, c, w, d, walls):  # noqa: ANN001, ANN202 - build_layout_scene's helper
    """{index: (hull, mesh, R, t, touching)} for every object, or None if they do not fit."""
    faces = {"back": (1, 1, d / 2), "left": (0, -1, -w / 2), "right": (0, 1, w / 2)}
    lo_xy, hi_xy = np.array([-w / 2, -d / 2 + 0.01]), np.array([w / 2, d / 2])
    order = sorted(range(len(specs)), key=lambda i: -np.ptp(meshes[i].vertices[:, :2], axis=0).prod())
    placed: dict[int, tuple[np.ndarray, Mesh, np.ndarray, np.ndarray, list[int]]] = {}  # hull, mesh, R, t, touch
    for i in order:
        m0 = meshes[i]
        ext = np.ptp(m0.vertices, axis=0)
        ok = False
        for _attempt in range(c.max_tries):
            mode = rng.random()
            R = rotation_z(rng.uniform(0, 2 * np.pi))
            touching: list[int] = []
            base_z = 0.0
            if mode < c.lean_probability and ext[2] > 0.04:
                R = rotation_z(rng.uniform(-0.2, 0.2))
                wall = walls[rng.integers(len(walls))]
                ax, side, coord = faces[wall]
                toward = np.zeros(3)
                toward[ax] = side
                if specs[i].category == "wood_blocks" and ext[2] < 0.5 * min(ext[0], ext[1]):
                    R = R @ rotation_x(np.pi / 2)  # a flat block (a book) stands on its long edge
                along = 1 - ax  # the object's longest horizontal side runs along the wall
                m_r = m0.transformed(R)
                e = np.ptp(m_r.vertices, axis=0)
                if (e[0] > e[1]) != (along == 0):
                    R = rotation_z(np.pi / 2) @ R
                R = _rodrigues(np.cross([0.0, 0.0, 1.0], toward), rng.uniform(np.deg2rad(8), np.deg2rad(25))) @ R
                v = m0.vertices @ R.T
                t = np.zeros(3)
                t[2] = -v[:, 2].min()
                t[ax] = coord - side * c.wall_gap_m - (v[:, ax].max() if side > 0 else v[:, ax].min())
                t[along] = _inside(rng, v[:, along], lo_xy[along], hi_xy[along])
                touching = [-1]  # against a wall (not an object id)
            elif mode < c.lean_probability + c.stack_probability and placed:
                bases = [k for k in placed if specs[k].category in FLAT_TOPPED and not placed[k][4]]
                if not bases:
                    continue
                k = bases[rng.integers(len(bases))]
                hk, mk = placed[k][0], placed[k][1]
                v = m0.vertices @ R.T
                centre = hk.mean(0) + rng.normal(0, 0.01, 2)
                t = np.array([centre[0], centre[1], mk.vertices[:, 2].max() + 0.0005 - v[:, 2].min()])
                t[:2] -= (v[:, :2].min(0) + v[:, :2].max(0)) / 2
                base_z = mk.vertices[:, 2].max()
                touching = [k]
            else:
                v = m0.vertices @ R.T
                t = np.zeros(3)
                t[0] = _inside(rng, v[:, 0], lo_xy[0], hi_xy[0])
                t[1] = _inside(rng, v[:, 1], lo_xy[1], hi_xy[1])
            mesh = m0.transformed(R, t)
            hull = _hull(mesh.vertices[:, :2])
            if np.any(hull < lo_xy - 1e-6) or np.any(hull > hi_xy + 1e-6):
                continue
            clash = [
                k for k in placed
                if polygons_overlap(hull, placed[k][0], 0.0)
                and not (base_z > 0 and (k in touching or placed[k][1].vertices[:, 2].max() < base_z))
            ]  # fmt: skip
            if clash:
                continue
            placed[i] = (hull, mesh, R, t, touching)
            ok = True
            break
        if not ok:
            return None
    return placed


def build_layout_scene(
    specs: list[InstanceSpec], rng: np.random.Generator, config: LayoutConfig | None = None
) -> Scene:
    """Place the instances (ids 1..N in the given order) in a bin or a shelf compartment."""
    c = config or LayoutConfig()
    if c.layout not in ("bin", "shelf"):
        raise ValueError(f"layout: expected 'bin' or 'shelf', got {c.layout!r}")
    w0, d0, hw = rng.uniform(*c.width_m), rng.uniform(*c.depth_m), rng.uniform(*c.wall_height_m)
    walls = ["back", "left", "right"] if rng.random() < c.three_walls_probability else ["back", str(rng.choice(["left", "right"]))]
    meshes = [build_mesh(s) for s in specs]
    wooden = [i for i, s in enumerate(specs) if s.category == "wood_blocks"]
    if wooden and rng.random() < c.bundle_probability:
        meshes[wooden[0]] = bundle_mesh(specs[wooden[0]], rng)
    for grow in (1.0, 1.15, 1.3, 1.5):  # a crowded bin grows rather than failing
        w, d = w0 * grow, d0 * grow
        placed = _place(specs, meshes, rng, c, w, d, walls)
        if placed is not None:
            break
    else:
        raise RuntimeError(f"num_objects: could not place {len(specs)} objects in the {c.layout}; use fewer")
    objects = []
    for i, spec in enumerate(specs):
        _, mesh, R, t, touching = placed[i]
        objects.append(PlacedObject(i + 1, spec, mesh, R, t, [k + 1 for k in touching if k >= 0]))
    for o in objects:
        for k in o.touching:
            if o.instance_id not in objects[k - 1].touching:
                objects[k - 1].touching.append(o.instance_id)
    return Scene(objects, _static(rng, c, w, d, hw, walls), SceneConfig(), layout=c.layout, walls=walls)
