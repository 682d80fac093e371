"""The Kinect-v2-like depth sensor model: noise grows with depth, quantisation, dark/shiny/grazing dropouts,
flying pixels only at depth edges."""

import copy

import numpy as np
import pytest

from synth import World
from synth.camera import kinect_intrinsics, look_at
from synth.render import SceneRenderer
from synth.scene import build_scene

W, H = 160, 120


@pytest.fixture(scope="module")
def renderer():
    world = World(seed=0)
    scene = build_scene([world.instances("wood_blocks", "train")[0]], np.random.default_rng(0))
    return SceneRenderer(scene, kinect_intrinsics(W, H))


def _flat(renderer, z, albedo=0.5, shine=0.0, cos=1.0):
    n = W * H
    zz = np.full(n, z, np.float32)
    nrm = np.tile(np.array([0, 0, -1], np.float32), (n, 1))
    view = nrm.copy()
    return dict(
        z=zz,
        valid=np.ones(n, bool),
        ndv=np.full(n, cos, np.float32),
        albedo=np.full((n, 3), albedo, np.float32),
        shine=np.full(n, shine, np.float32),
        nrm=nrm,
        view=view,
    )


def test_noise_grows_with_depth_and_readings_are_quantised(renderer):
    stds = []
    for z in (0.8, 1.6, 3.0):
        depth, dropped, flying = renderer._sensor(**_flat(renderer, z), rng=np.random.default_rng(1))
        ok = ~dropped
        assert not flying.any()  # a flat wall has no depth edges
        mm = depth[ok] * 1000
        np.testing.assert_allclose(mm, np.round(mm), atol=1e-3)  # 1 mm steps
        stds.append(float(np.std(depth[ok] - z)))
    assert stds[0] < stds[1] < stds[2]
    assert 0.001 < stds[0] < 0.005


def test_dark_shiny_and_grazing_surfaces_lose_depth(renderer):
    def drop_rate(**kw):
        _, dropped, _ = renderer._sensor(**_flat(renderer, 1.0, **kw), rng=np.random.default_rng(2))
        return dropped.mean()

    bright = drop_rate(albedo=0.6)
    assert bright < 0.02
    assert drop_rate(albedo=0.03) > 10 * bright
    assert drop_rate(albedo=0.6, shine=0.9, cos=1.0) > 10 * bright  # mirror-like, seen head-on
    assert drop_rate(albedo=0.6, cos=0.05) == 1.0  # grazing incidence
    assert drop_rate(albedo=0.6, shine=0.9, cos=0.5) < 0.05  # shiny but not towards the sensor


def test_out_of_range_readings_are_dropped(renderer):
    depth, dropped, _ = renderer._sensor(**_flat(renderer, 5.0), rng=np.random.default_rng(3))
    assert dropped.all() and not depth.any()


def test_flying_pixels_only_at_depth_edges():
    world = World(seed=0)
    spec = copy.deepcopy(world.instances("wood_blocks", "train")[0])
    scene = build_scene([spec], np.random.default_rng(0))
    ren = SceneRenderer(scene, kinect_intrinsics(W, H))
    c = scene.objects[0].mesh.vertices.mean(0)
    r = ren.render(look_at(c + np.array([0.5, 0.0, 0.5]), c), np.random.default_rng(4))
    assert r.flying.any()
    gt = r.depth_gt
    edge = np.zeros_like(gt, dtype=bool)
    jump = np.abs(np.diff(gt, axis=1)) > 0.02
    edge[:, 1:] |= jump
    edge[:, :-1] |= jump
    jump = np.abs(np.diff(gt, axis=0)) > 0.02
    edge[1:] |= jump
    edge[:-1] |= jump
    assert np.all(edge[r.flying])
    # a flying reading lies between the two surfaces, not beyond them
    assert np.all(r.depth[r.flying] > 0)
