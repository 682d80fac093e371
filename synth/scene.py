"""A table-top scene: a room, a table and objects resting on it without interpenetration, some touching.

Objects sit in their resting pose (lowest point on the table top, z = 0 in world) with a random yaw.
Interpenetration is ruled out on the convex hulls of their footprints (a conservative test: hulls that do not
overlap in x, y cannot overlap in 3-D for objects standing on the same plane); touching objects are slid
towards a neighbour until their hulls are `touch_gap_m` apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull

from common.categories import category_id
from synth.meshes import Mesh, box, rotation_z
from synth.objects import InstanceSpec, build_mesh


@dataclass
class SceneConfig:
    table_size_m: tuple[float, float] = (1.4, 0.9)
    table_thickness_m: float = 0.04
    table_height_m: float = 0.75  # the floor is this far below the table top (z = 0)
    room_size_m: float = 6.0
    room_height_m: float = 2.8
    placement_half_extent_m: tuple[float, float] = (0.30, 0.22)  # where object centres may go
    touch_probability: float = 0.5  # chance each object is pushed against an already placed one
    touch_gap_m: float = 0.0005
    table_margin_m: float = 0.02  # objects keep this far from the table's edge
    max_tries: int = 300
    placement_growth: float = 1.0  # the area may double (up to the table's edges) for crowded tables


@dataclass
class PlacedObject:
    instance_id: int  # pixel value in the instance PNG (1..N)
    spec: InstanceSpec
    mesh: Mesh  # in world coordinates
    rotation: np.ndarray  # (3, 3) object-to-world
    translation: np.ndarray  # (3,)
    touching: list[int] = field(default_factory=list)

    @property
    def category_id(self) -> int:
        return category_id(self.spec.category)

    def pose(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation, self.translation
        return T


@dataclass
class StaticPart:
    """Static scenery as axis-aligned boxes, so the renderer can intersect it analytically (fast)."""

    name: str
    boxes: list[tuple[np.ndarray, np.ndarray]]  # (lo, hi) corners
    color: tuple[float, float, float]
    texture: str  # "wood", "noise", "plain", "room"
    inside: bool = False  # seen from inside (the room)
    color2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the room: the walls' colour (color = floor)

    @property
    def mesh(self) -> Mesh:
        from synth.meshes import merge

        return merge([box(hi - lo, 1).translated((lo + hi) / 2) for lo, hi in self.boxes])


@dataclass
class Scene:
    objects: list[PlacedObject]
    static: list[StaticPart]
    config: SceneConfig
    layout: str = "tabletop"  # or "bin", "shelf" (synth/layouts.py)
    walls: list[str] = field(default_factory=list)  # the walls of a bin or shelf: back, left, right

    @property
    def centre(self) -> np.ndarray:
        if not self.objects:
            return np.zeros(3)
        lo = np.min([o.mesh.vertices.min(0) for o in self.objects], axis=0)
        hi = np.max([o.mesh.vertices.max(0) for o in self.objects], axis=0)
        c = (lo + hi) / 2
        c[2] = 0.0
        return c


def _hull(points2d: np.ndarray) -> np.ndarray:
    h = ConvexHull(points2d)
    return points2d[h.vertices]


def polygons_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Separating-axis test for two convex polygons (counter-clockwise vertices); True if closer than gap."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([edges[:, 1], -edges[:, 0]], 1)
        axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
        pa, pb = a @ axes.T, b @ axes.T
        sep = np.maximum(pb.min(0) - pa.max(0), pa.min(0) - pb.max(0))
        if np.any(sep >= gap):
            return False
    return True


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)


def _static_parts(rng: np.random.Generator, c: SceneConfig) -> list[StaticPart]:
    tw, td = c.table_size_m
    table_colours = [
        (0.55, 0.40, 0.25),
        (0.62, 0.62, 0.60),
        (0.80, 0.80, 0.78),
        (0.20, 0.32, 0.25),
        (0.35, 0.35, 0.38),
    ]
    tc = table_colours[rng.integers(len(table_colours))]
    th, hh = c.table_thickness_m, c.table_height_m
    top = _box([-tw / 2, -td / 2, -th], [tw / 2, td / 2, 0.0])
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (tw / 2 - 0.05), sy * (td / 2 - 0.05)
            legs.append(_box([cx - 0.025, cy - 0.025, -hh], [cx + 0.025, cy + 0.025, -th]))
    r = c.room_size_m / 2
    room = _box([-r, -r, -hh], [r, r, c.room_height_m - hh])
    return [
        StaticPart("table", [top], tc, "wood" if tc[0] > tc[2] + 0.15 else "noise"),
        StaticPart("legs", legs, (0.3, 0.3, 0.32), "plain"),
        StaticPart("room", [room], (0.42, 0.40, 0.38), "room", inside=True, color2=(0.78, 0.76, 0.70)),
    ]


def build_scene(
    specs: list[InstanceSpec], rng: np.random.Generator, config: SceneConfig | None = None
) -> Scene:
    """Place the given instances on the table (ids 1..N in the given order)."""
    c = config or SceneConfig()
    meshes = [build_mesh(s) for s in specs]
    # Big objects first: they are the hardest to fit.
    order = sorted(range(len(specs)), key=lambda i: -np.ptp(meshes[i].vertices[:, :2], axis=0).prod())
    # idx -> (hull, xy, yaw, touching)
    placed: dict[int, tuple[np.ndarray, np.ndarray, float, list[int]]] = {}
    for i in order:
        local_xy = meshes[i].vertices[:, :2]
        ok = False
        for attempt in range(c.max_tries):
            # a crowded table: let the placement area grow towards the table's edges
            grow = 1.0 + c.placement_growth * attempt / c.max_tries
            hx, hy = grow * c.placement_half_extent_m[0], grow * c.placement_half_extent_m[1]
            yaw = rng.uniform(0, 2 * np.pi)
            hull0 = _hull(local_xy @ rotation_z(yaw)[:2, :2].T)
            touching: list[int] = []
            if placed and rng.random() < c.touch_probability:
                j = list(placed)[rng.integers(len(placed))]
                hj, xyj, _, _ = placed[j]
                ang = rng.uniform(0, 2 * np.pi)
                direction = np.array([np.cos(ang), np.sin(ang)])
                far = 2.0 * (np.abs(hull0).max() + np.abs(hj - xyj).max()) + 0.01
                lo, hi = 0.0, far  # lo overlaps, hi is free
                if not polygons_overlap(hull0 + xyj, hj, c.touch_gap_m):
                    lo = None
                if lo is not None:
                    for _ in range(30):
                        mid = (lo + hi) / 2
                        if polygons_overlap(hull0 + xyj + mid * direction, hj, c.touch_gap_m):
                            lo = mid
                        else:
                            hi = mid
                    xy = xyj + hi * direction
                    touching = [j]
                else:
                    xy = xyj
            else:
                xy = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])
            if abs(xy[0]) > hx * 1.3 or abs(xy[1]) > hy * 1.3:
                continue
            hull = hull0 + xy
            if np.any(np.abs(hull) > np.array(c.table_size_m) / 2 - c.table_margin_m):
                continue  # every object rests fully on the table top
            if any(polygons_overlap(hull, placed[k][0], c.touch_gap_m * 0.5) for k in placed):
                continue
            placed[i] = (hull, xy, yaw, touching)
            ok = True
            break
        if not ok:
            raise RuntimeError(
                f"num_objects: could not place {len(specs)} objects on the table without overlap "
                f"(placed {len(placed)}); use fewer objects"
            )
    objects = []
    for i, spec in enumerate(specs):
        _, xy, yaw, touching = placed[i]
        R = rotation_z(yaw)
        t = np.array([xy[0], xy[1], 0.0])
        objects.append(
            PlacedObject(i + 1, spec, meshes[i].transformed(R, t), R, t, [k + 1 for k in touching])
        )
    for o in objects:  # make "touching" symmetric for the manifest
        for k in o.touching:
            if o.instance_id not in objects[k - 1].touching:
                objects[k - 1].touching.append(o.instance_id)
    return Scene(objects=objects, static=_static_parts(rng, c), config=c)
