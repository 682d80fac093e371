"""Hand-made RGB-D scenes with exact ground truth (boxes, cylinders and spheres on a table), ray-cast in numpy.

Used by the segmenter's tests and benchmark where a known answer matters more than realism (the synthetic
world in `synth` is the realistic one). Every shape is solved analytically per pixel ray.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.messages import CameraIntrinsics, Frame


@dataclass
class Shape:
    kind: str  # "box" | "cylinder" | "sphere"
    center: tuple[float, float, float]  # world, metres (z up, table top at z = 0)
    size: tuple[float, float, float]  # box: full sizes; cylinder: (radius, radius, height); sphere: (r, r, r)
    color: tuple[int, int, int]  # RGB 0-255
    yaw_deg: float = 0.0
    tilt_deg: float = 0.0  # rotation about the box's local x axis (boxes only)
    roll_deg: float = 0.0  # rotation about the box's local y axis (boxes only)


@dataclass
class Scene:
    shapes: list[Shape] = field(default_factory=list)
    table_color: tuple[int, int, int] = (150, 140, 120)
    table_half_size: tuple[float, float] = (0.6, 0.45)
    floor_z: float = -0.75
    floor_color: tuple[int, int, int] = (90, 90, 100)
    camera_distance_m: float = 0.9
    camera_elevation_deg: float = 50.0
    camera_azimuth_deg: float = 0.0


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world rotation for an OpenCV camera (x right, y down, z forward)."""
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def _rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_y(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rot_x(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def render(
    scene: Scene,
    width: int = 960,
    height: int = 540,
    fx: float | None = None,
    noise_m: float = 0.0,
    seed: int = 0,
    seq: int = 0,
) -> tuple[Frame, np.ndarray]:
    """Render a scene; returns the Frame and the (H, W) uint16 instance map (shape i -> id i + 1)."""
    fx = fx if fx is not None else 0.55 * width * 960 / 960
    intr = CameraIntrinsics(width=width, height=height, fx=fx, fy=fx, cx=(width - 1) / 2, cy=(height - 1) / 2)
    el, az = np.deg2rad(scene.camera_elevation_deg), np.deg2rad(scene.camera_azimuth_deg)
    eye = scene.camera_distance_m * np.array([-np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.sin(el)])
    rot = _look_at(eye, np.zeros(3))
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_c = np.stack([(u - intr.cx) / fx, (v - intr.cy) / fx, np.ones_like(u)], axis=-1).reshape(-1, 3)
    rays = rays_c @ rot.T  # world directions, scaled so that t = camera depth
    n_pix = rays.shape[0]
    best_t = np.full(n_pix, np.inf)
    best_id = np.zeros(n_pix, np.int32)
    best_n = np.zeros((n_pix, 3))
    best_col = np.zeros((n_pix, 3))

    def take(t: np.ndarray, normal: np.ndarray, ident: int, color: np.ndarray) -> None:
        hit = (t > 1e-6) & (t < best_t)
        best_t[hit] = t[hit]
        best_id[hit] = ident
        best_n[hit] = normal[hit]
        best_col[hit] = color[hit] if color.ndim == 2 else color

    # table top (z = 0, bounded) and floor
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -eye[2] / rays[:, 2]
        hit = eye[None, :2] + t[:, None] * rays[:, :2]
        on_table = (np.abs(hit[:, 0]) <= scene.table_half_size[0]) & (
            np.abs(hit[:, 1]) <= scene.table_half_size[1]
        )
        up = np.tile([0.0, 0.0, 1.0], (n_pix, 1))
        take(np.where(on_table, t, np.inf), up, 0, np.asarray(scene.table_color, float))
        t = (scene.floor_z - eye[2]) / rays[:, 2]
        take(t, up, 0, np.asarray(scene.floor_color, float))

    for ident, sh in enumerate(scene.shapes, start=1):
        c = np.asarray(sh.center, float)
        col = np.asarray(sh.color, float)
        if sh.kind == "box":
            r = _rot_z(sh.yaw_deg) @ _rot_x(sh.tilt_deg) @ _rot_y(sh.roll_deg)
            o = r.T @ (eye - c)
            d = rays @ r  # local directions (R^T d for every row)
            half = np.asarray(sh.size, float) / 2
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-half - o) / d
                t2 = (half - o) / d
            tlo, thi = np.minimum(t1, t2), np.maximum(t1, t2)
            tlo = np.nan_to_num(tlo, nan=-np.inf)
            thi = np.nan_to_num(thi, nan=np.inf)
            tmin, tmax = tlo.max(axis=1), thi.min(axis=1)
            axis = tlo.argmax(axis=1)
            ok = (tmax >= tmin) & (tmin > 0)
            n_local = np.zeros((n_pix, 3))
            n_local[np.arange(n_pix), axis] = -np.sign(d[np.arange(n_pix), axis])
            take(np.where(ok, tmin, np.inf), n_local @ r.T, ident, col)
        elif sh.kind == "cylinder":
            rad, height_ = sh.size[0], sh.size[2]
            o = eye - c
            a = rays[:, 0] ** 2 + rays[:, 1] ** 2
            b = 2 * (o[0] * rays[:, 0] + o[1] * rays[:, 1])
            cc = o[0] ** 2 + o[1] ** 2 - rad**2
            disc = b**2 - 4 * a * cc
            with np.errstate(invalid="ignore", divide="ignore"):
                t_side = (-b - np.sqrt(disc)) / (2 * a)
            z_side = o[2] + t_side * rays[:, 2]
            ok_side = (disc >= 0) & (np.abs(z_side) <= height_ / 2)
            p = o[None, :] + t_side[:, None] * rays
            n_side = np.stack([p[:, 0], p[:, 1], np.zeros(n_pix)], axis=1) / rad
            take(np.where(ok_side, t_side, np.inf), n_side, ident, col)
            with np.errstate(invalid="ignore", divide="ignore"):
                t_cap = (height_ / 2 - o[2]) / rays[:, 2]
            pc = o[None, :2] + t_cap[:, None] * rays[:, :2]
            ok_cap = (pc**2).sum(axis=1) <= rad**2
            take(np.where(ok_cap, t_cap, np.inf), up, ident, col)
        elif sh.kind == "sphere":
            rad = sh.size[0]
            o = eye - c
            a = (rays**2).sum(axis=1)
            b = 2 * rays @ o
            cc = o @ o - rad**2
            disc = b**2 - 4 * a * cc
            with np.errstate(invalid="ignore"):
                t_s = (-b - np.sqrt(disc)) / (2 * a)
            p = o[None, :] + t_s[:, None] * rays
            take(np.where(disc >= 0, t_s, np.inf), p / rad, ident, col)
        else:
            raise ValueError(f"shape.kind: unknown shape {sh.kind!r}; use box, cylinder or sphere")

    # Lambertian shading from a light above and behind the camera
    light = np.array([-0.3, -0.2, 1.0])
    light /= np.linalg.norm(light)
    shade = 0.55 + 0.45 * np.clip(best_n @ light, 0, 1)
    rgb = np.clip(best_col * shade[:, None], 0, 255)
    rng = np.random.default_rng(seed)
    z = best_t.copy()
    valid = np.isfinite(z) & (z < 4.0)
    if noise_m > 0:
        z = z + rng.normal(0, noise_m, z.shape) * np.where(valid, z, 0) ** 2
    depth = np.where(valid, np.round(z * 1000.0), 0).clip(0, 65535).astype(np.uint16)
    rgb = rgb + rng.normal(0, 1.5, rgb.shape)
    color = np.clip(rgb, 0, 255).astype(np.uint8).reshape(height, width, 3)
    inst = np.where(valid, best_id, 0).astype(np.uint16).reshape(height, width)
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = eye
    frame = Frame(
        camera_id="test",
        seq=seq,
        intrinsics=intr,
        depth_scale=0.001,
        color=color,
        depth=depth.reshape(height, width),
        pose=pose.tolist(),
        video="testscene",
        frame_index=seq,
        source="testscenes",
    )
    return frame, inst


def tabletop_scene(num_objects: int = 6, seed: int = 0) -> Scene:
    """A random but well-separated table top: boxes, cans and balls of distinct colours."""
    rng = np.random.default_rng(seed)
    shapes: list[Shape] = []
    placed: list[tuple[float, float, float]] = []
    tries = 0
    while len(shapes) < num_objects and tries < 2000:
        tries += 1
        kind = ("box", "cylinder", "sphere")[len(shapes) % 3]
        x, y = rng.uniform(-0.3, 0.3), rng.uniform(-0.22, 0.22)
        if kind == "box":
            size = tuple(float(s) for s in rng.uniform([0.05, 0.05, 0.04], [0.14, 0.12, 0.15]))
            rad = 0.5 * float(np.hypot(size[0], size[1]))
            center = (x, y, size[2] / 2)
        elif kind == "cylinder":
            r, h = float(rng.uniform(0.03, 0.05)), float(rng.uniform(0.08, 0.16))
            size, rad, center = (r, r, h), r, (x, y, h / 2)
        else:
            r = float(rng.uniform(0.03, 0.05))
            size, rad, center = (r, r, r), r, (x, y, r)
        if any(np.hypot(x - px, y - py) < rad + pr + 0.03 for px, py, pr in placed):
            continue
        placed.append((x, y, rad))
        color = tuple(int(c) for c in rng.integers(30, 230, 3))
        shapes.append(Shape(kind, center, size, color, yaw_deg=float(rng.uniform(0, 90))))
    return Scene(shapes=shapes)


def touching_boxes(
    color_a: tuple[int, int, int], color_b: tuple[int, int, int], roll_deg: float = 0.0
) -> Scene:
    """Two 10 cm cubes side by side, in contact along their shared face; the second one may be rolled about
    the contact normal, so that every face meeting across the contact turns by `roll_deg`."""
    a = Shape("box", (0.0, -0.05, 0.05), (0.1, 0.1, 0.1), color_a)
    b = Shape(
        "box",
        (0.0, 0.05, 0.05 + 0.05 * abs(np.sin(np.deg2rad(roll_deg)))),
        (0.1, 0.1, 0.1),
        color_b,
        roll_deg=roll_deg,
    )
    return Scene(shapes=[a, b])


def chain_links(
    start: tuple[float, float] = (-0.15, 0.05),
    links: int = 9,
    pitch_m: float = 0.03,
    yaw_deg: float = 0.0,
    color: tuple[int, int, int] = (120, 122, 128),
    wire_m: float = 0.008,
) -> list[Shape]:
    """A chain lying on the table as boxes: flat links (4 x 1.8 cm, `wire_m` thick) alternating with upright
    ones (`wire_m` wide, 2.2 cm tall), so that most of it rises less than a centimetre (render gives each
    link its own id: the chain is ids 1..links when it comes first)."""
    a = np.deg2rad(yaw_deg)
    out = []
    for i in range(links):
        x, y = start[0] + i * pitch_m * np.cos(a), start[1] + i * pitch_m * np.sin(a)
        if i % 2 == 0:
            out.append(Shape("box", (x, y, wire_m / 2), (0.04, 0.018, wire_m), color, yaw_deg=yaw_deg))
        else:
            out.append(Shape("box", (x, y, 0.011), (0.04, wire_m, 0.022), color, yaw_deg=yaw_deg))
    return out
