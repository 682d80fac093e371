"""The paper's virtual depth maps from CAD models (its Depth-Net pretraining data, section "Pretraining").

Per model: sample 40,000 points uniformly on the surface, add white noise, place 30 virtual cameras (roll
270/240/210 deg, pitch 0, yaw 0-324 deg in steps of 36), move the points into each camera's frame, remove hidden
points (Katz et al.'s HPR, open3d), project with focal length 500 and centre (250, 250) into a 500x500 depth
map and resize it to 224x224.

Camera convention: OpenCV (x right, y down, z forward). A camera with Euler angles (roll, pitch, yaw) has
rotation Rz(yaw) Ry(pitch) Rx(roll); roll 270 looks horizontally, 240 from 30 deg above and 210 from 60 deg
above the model (a hemisphere, as the paper's figure), always at the model's centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from synth.meshes import Mesh, read_off, rotation_x, rotation_y, rotation_z


@dataclass
class VirtualCameraConfig:
    rolls_deg: tuple[float, ...] = (270.0, 240.0, 210.0)
    pitch_deg: float = 0.0
    yaw_step_deg: float = 36.0  # 0, 36, ..., 324: ten per roll
    focal_px: float = 500.0
    centre_px: tuple[float, float] = (250.0, 250.0)
    map_size_px: int = 500
    out_size_px: int = 224
    # Models come in any unit (ModelNet has none): each is scaled to this bounding-sphere radius and seen from
    # this distance, so the object fills most of the 500x500 map (half field of view atan(250/500) = 26.6 deg).
    object_radius_m: float = 0.5
    camera_distance_m: float = 1.25
    hpr_radius_factor: float = 100.0  # spherical-flip radius / cloud extent (open3d's advice)
    rotation_order: str = field(default="zyx")


def camera_rotations(config: VirtualCameraConfig | None = None) -> list[np.ndarray]:
    """The 30 camera-to-world rotations, in the order (roll, yaw) row-major."""
    c = config or VirtualCameraConfig()
    out = []
    for roll in c.rolls_deg:
        for yaw in np.arange(0.0, 360.0 - 1e-9, c.yaw_step_deg):
            out.append(
                rotation_z(np.deg2rad(yaw))
                @ rotation_y(np.deg2rad(c.pitch_deg))
                @ rotation_x(np.deg2rad(roll))
            )
    return out


def camera_poses(config: VirtualCameraConfig | None = None) -> list[np.ndarray]:
    """Camera-to-world 4x4s: each camera `camera_distance_m` from the origin, looking at it."""
    c = config or VirtualCameraConfig()
    poses = []
    for R in camera_rotations(c):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -c.camera_distance_m * R[:, 2]  # optical axis through the origin
        poses.append(T)
    return poses


def sample_surface(mesh: Mesh, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform (area-weighted) surface samples, deterministic given rng."""
    v, f = mesh.vertices, mesh.triangles
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        raise ValueError("mesh: has no surface area (empty or degenerate)")
    tri = rng.choice(len(f), size=num_points, p=area / area.sum())
    r1, r2 = rng.random(num_points), rng.random(num_points)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


def hidden_point_removal(points: np.ndarray, camera: np.ndarray, radius_factor: float = 100.0) -> np.ndarray:
    """Indices of the points visible from `camera` (Katz, Tal and Basri 2007, via open3d)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)))
    extent = np.linalg.norm(np.ptp(points, axis=0))
    dist = np.linalg.norm(points - camera, axis=1).max()
    _, idx = pcd.hidden_point_removal(np.asarray(camera, dtype=float), radius_factor * max(extent, dist))
    return np.sort(np.asarray(idx, dtype=np.int64))


def project_to_depth(
    points_cam: np.ndarray, focal: float = 500.0, centre=(250.0, 250.0), size: int = 500
) -> np.ndarray:
    """Z-buffer projection of camera-frame points: d [u v 1]^T = K p (the paper's eq. 2); 0 = empty."""
    p = np.asarray(points_cam, dtype=np.float64)
    p = p[p[:, 2] > 1e-6]
    u = np.round(focal * p[:, 0] / p[:, 2] + centre[0]).astype(np.int64)
    v = np.round(focal * p[:, 1] / p[:, 2] + centre[1]).astype(np.int64)
    keep = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    u, v, z = u[keep], v[keep], p[keep, 2]
    depth = np.full(size * size, np.inf)
    np.minimum.at(depth, v * size + u, z)
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(size, size).astype(np.float32)


def resize_depth(depth: np.ndarray, size: int) -> np.ndarray:
    """Area-resize that averages only valid (non-zero) readings, so sparse projections do not fade to 0."""
    valid = (depth > 0).astype(np.float32)
    s = cv2.resize(depth * valid, (size, size), interpolation=cv2.INTER_AREA)
    w = cv2.resize(valid, (size, size), interpolation=cv2.INTER_AREA)
    out = np.where(w > 1e-6, s / np.maximum(w, 1e-6), 0.0)
    return out.astype(np.float32)


def _load_mesh(mesh) -> Mesh:
    if isinstance(mesh, Mesh):
        return mesh
    import open3d as o3d

    if isinstance(mesh, str | Path):
        path = Path(mesh)
        if not path.exists():
            raise FileNotFoundError(f"mesh: no such file {path}")
        if path.suffix.lower() == ".off":  # our own reader: open3d refuses ModelNet40's 'OFF<n> <m> <k>'
            return read_off(path)
        m = o3d.io.read_triangle_mesh(str(path))
        if len(m.triangles) == 0:
            raise ValueError(f"mesh: {path} has no triangles (unreadable or a point cloud)")
        mesh = m
    if isinstance(mesh, o3d.geometry.TriangleMesh):
        return Mesh(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.triangles, dtype=np.int32))
    raise TypeError(f"mesh: expected an open3d TriangleMesh, a path or a Mesh, got {type(mesh).__name__}")


def normalise(points: np.ndarray, radius: float) -> np.ndarray:
    """Centre on the bounding-box centre and scale to the given bounding-sphere radius."""
    c = (points.min(0) + points.max(0)) / 2
    p = points - c
    r = np.linalg.norm(p, axis=1).max()
    return p * (radius / max(r, 1e-12))


def virtual_depth_views(
    mesh,
    *,
    num_points: int = 40000,
    noise_std: float = 0.002,
    seed: int = 0,
    config: VirtualCameraConfig | None = None,
) -> np.ndarray:
    """(30, 224, 224) float32 depth maps in metres (0 = no point) of one CAD model, the paper's 30 cameras.

    noise_std is the white noise (metres, after scaling the model to `object_radius_m`) added to the points."""
    c = config or VirtualCameraConfig()
    if num_points < 100:
        raise ValueError(f"num_points: need at least 100, got {num_points}")
    if noise_std < 0:
        raise ValueError(f"noise_std: must be >= 0, got {noise_std}")
    m = _load_mesh(mesh)
    rng = np.random.default_rng(seed)
    pts = normalise(m.vertices, 1.0)
    scale_mesh = Mesh(pts, m.triangles)
    pts = sample_surface(scale_mesh, num_points, rng)
    pts = pts * c.object_radius_m + rng.normal(0.0, noise_std, pts.shape)
    views = []
    for T in camera_poses(c):
        R, t = T[:3, :3], T[:3, 3]
        cam = (pts - t) @ R  # world -> camera: R^T (p - t)
        vis = hidden_point_removal(cam, np.zeros(3), c.hpr_radius_factor)
        d = project_to_depth(cam[vis], c.focal_px, c.centre_px, c.map_size_px)
        views.append(resize_depth(d, c.out_size_px))
    return np.stack(views).astype(np.float32)
