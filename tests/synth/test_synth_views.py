"""Virtual depth views from CAD models (the paper's Depth-Net pretraining data)."""

import numpy as np
import pytest
from fixtures.paths import REPO_ROOT

from synth import World, virtual_depth_views
from synth.meshes import box, merge, to_open3d
from synth.views import (
    VirtualCameraConfig,
    camera_poses,
    hidden_point_removal,
    project_to_depth,
    sample_surface,
)

SHARED_DATA = REPO_ROOT / ".." / "shared" / "data"
CAD_SUFFIXES = {".off", ".ply", ".obj", ".stl"}


def test_hidden_point_removal_removes_a_box_hidden_behind_another():
    rng = np.random.default_rng(0)
    # a wall in front of the camera (camera at the origin, looking along +z)
    front = box([0.4, 0.4, 0.1]).translated([0, 0, 1.0])
    back = box([0.1, 0.1, 0.1]).translated([0, 0, 1.5])  # a small box right behind it
    pf, pb = sample_surface(front, 20000, rng), sample_surface(back, 3000, rng)
    pts = np.concatenate([pf, pb])
    vis = hidden_point_removal(pts, np.zeros(3))
    vis_back = np.count_nonzero(vis >= len(pf))
    facing = np.count_nonzero(pf[:, 2] < 0.951)  # the front face of the wall, towards the camera
    vis_front = np.count_nonzero(pf[vis[vis < len(pf)], 2] < 0.951)
    assert vis_back <= 0.01 * len(pb)
    assert vis_front >= 0.9 * facing
    # Sanity: with the wall gone, the small box's front is visible.
    vis2 = hidden_point_removal(pb, np.zeros(3))
    assert len(vis2) > 0.1 * len(pb)


def test_thirty_cameras_on_the_papers_euler_grid():
    poses = camera_poses()
    assert len(poses) == 30
    c = VirtualCameraConfig()
    elevations = []
    for T in poses:
        R, t = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.norm(t) == pytest.approx(c.camera_distance_m)
        np.testing.assert_allclose(R[:, 2], -t / np.linalg.norm(t), atol=1e-9)  # looks at the model centre
        elevations.append(round(np.degrees(np.arcsin(t[2] / np.linalg.norm(t))), 6))
    # roll 270 / 240 / 210 deg -> horizontal, 30 and 60 deg above the model, ten yaws each
    assert sorted(set(elevations)) == [0.0, 30.0, 60.0]
    assert all(elevations.count(e) == 10 for e in (0.0, 30.0, 60.0))


def test_projection_has_the_stated_intrinsics():
    # the last point is behind the second, on its ray
    pts = np.array([[0.0, 0.0, 1.0], [0.1, -0.2, 2.0], [-0.3, 0.1, 1.5], [0.15, -0.3, 3.0]])
    d = project_to_depth(pts)  # f = 500, centre (250, 250), 500x500
    assert d.shape == (500, 500)
    assert d[250, 250] == pytest.approx(1.0)
    assert d[round(250 - 0.2 / 2 * 500), round(250 + 0.1 / 2 * 500)] == pytest.approx(2.0)  # nearer wins
    assert d[round(250 + 0.1 / 1.5 * 500), round(250 - 0.3 / 1.5 * 500)] == pytest.approx(1.5)
    assert np.count_nonzero(d) == 3


def test_virtual_views_of_a_box_land_where_the_intrinsics_say(tmp_path):
    """A cube seen head-on (roll 270, yaw 0) spans the image as f = 500, c = 250 predicts, at 224/500 scale."""
    cfg = VirtualCameraConfig()
    cube = to_open3d(box([1.0, 1.0, 1.0], 4))
    views = virtual_depth_views(cube, num_points=20000, noise_std=0.0, seed=0, config=cfg)
    assert views.shape == (30, 224, 224) and views.dtype == np.float32
    v = views[0]
    half = cfg.object_radius_m / np.sqrt(3)  # the cube scaled to the bounding-sphere radius
    near = cfg.camera_distance_m - half  # the face towards the camera
    cols = np.nonzero((v > 0).any(0))[0]
    scale = cfg.out_size_px / cfg.map_size_px
    expect_left = (cfg.centre_px[0] - cfg.focal_px * half / near) * scale
    expect_right = (cfg.centre_px[0] + cfg.focal_px * half / near) * scale
    assert abs(cols.min() - expect_left) <= 2 and abs(cols.max() - expect_right) <= 2
    assert np.median(v[v > 0]) == pytest.approx(near, abs=0.01)
    assert views[15][views[15] > 0].min() < near  # from above, the cube's top edge is nearer than its face


def test_virtual_views_of_procedural_meshes_from_ply(tmp_path):
    import open3d as o3d

    world = World(seed=0)
    spec = world.instances("pipe_joints", "train")[0]
    path = tmp_path / "joint.ply"
    o3d.io.write_triangle_mesh(str(path), to_open3d(world.mesh(spec)))
    a = virtual_depth_views(path, num_points=8000, seed=1)
    b = virtual_depth_views(path, num_points=8000, seed=1)
    np.testing.assert_array_equal(a, b)  # deterministic
    assert a.shape == (30, 224, 224)
    filled = (a > 0).mean(axis=(1, 2))
    assert np.all(filled > 0.01)  # the object is seen by every camera
    assert a[a > 0].min() > 0.5 and a.max() < 2.0  # metres around the 1.25 m camera distance


def test_bad_mesh_inputs_raise(tmp_path):
    with pytest.raises(FileNotFoundError):
        virtual_depth_views(tmp_path / "missing.off")
    with pytest.raises(ValueError, match="num_points"):
        virtual_depth_views(merge([box([1, 1, 1])]), num_points=10)


def test_shared_data_has_no_cad_models():
    """The issue asks to run on real CAD models in ../shared/data if present: there are none (RGB-D only)."""
    if not SHARED_DATA.is_dir():
        pytest.skip("no ../shared/data")
    cads = [p for p in SHARED_DATA.rglob("*") if p.suffix.lower() in CAD_SUFFIXES]
    if cads:  # if someone adds CAD models, exercise them
        views = virtual_depth_views(cads[0], num_points=5000)
        assert views.shape == (30, 224, 224) and (views > 0).any()
    else:
        assert any(SHARED_DATA.rglob("*.png"))  # real RGB-D frames, but no meshes


CUBE_OFF = """{head}
# a unit cube, quads (fanned into triangles by the reader)
{verts}
4 0 1 2 3
4 4 5 6 7
4 0 1 5 4
4 2 3 7 6
4 1 2 6 5
4 0 3 7 4
"""
CUBE_VERTS = "\n".join(f"{x} {y} {z}" for z in (0, 1) for x, y in ((0, 0), (1, 0), (1, 1), (0, 1)))


@pytest.mark.parametrize("head", ["OFF\n8 6 0", "OFF8 6 0", "off 8 6 0"])
def test_off_reader_accepts_modelnet40_first_lines(tmp_path, head):
    from synth.meshes import read_off

    p = tmp_path / "cube.off"
    p.write_text(CUBE_OFF.format(head=head, verts=CUBE_VERTS))
    m = read_off(p)
    assert m.vertices.shape == (8, 3) and m.triangles.shape == (12, 3)
    views = virtual_depth_views(p, num_points=5000, seed=0)
    assert views.shape == (30, 224, 224) and (views > 0).any()


@pytest.mark.parametrize(
    "text,why",
    [
        ("PLY\n", "does not start with OFF"),
        ("OFF\n8 6 0\n0 0 0\n", "not a valid OFF"),
        ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "face index"),
    ],
)
def test_off_reader_names_what_is_wrong(tmp_path, text, why):
    from synth.meshes import read_off

    p = tmp_path / "bad.off"
    p.write_text(text)
    with pytest.raises(ValueError, match=why):
        read_off(p)


def test_views_skips_and_lists_unreadable_meshes(tmp_path):
    import json

    from typer.testing import CliRunner

    from synth.cli import app

    for cls in ("cans", "bottles"):
        (tmp_path / "m" / cls).mkdir(parents=True)
        (tmp_path / "m" / cls / "good.off").write_text(CUBE_OFF.format(head="OFF8 6 0", verts=CUBE_VERTS))
    (tmp_path / "m" / "cans" / "broken.off").write_text("OFF\n99 1 0\n")
    args = ["views", "--meshes", str(tmp_path / "m"), "--out", str(tmp_path / "v"), "--num-points", "3000"]
    r = CliRunner().invoke(app, [*args, "--no-preview"])
    assert r.exit_code == 0, r.output
    assert "skipped 1 unreadable meshes" in r.output and "broken.off" in r.output
    index = json.loads((tmp_path / "v" / "index.json").read_text())
    assert index["files"] == {"bottles": ["bottles/good.npz"], "cans": ["cans/good.npz"]}
    assert len(index["skipped"]) == 1 and "broken.off" in index["skipped"][0]
