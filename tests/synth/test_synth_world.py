"""The procedural catalogue: categories, instance split, resting poses, overlapping cues, scene layout."""

import numpy as np
import pytest

from common.categories import CATEGORIES
from synth import World, build_mesh
from synth.scene import _hull, build_scene, polygons_overlap


@pytest.fixture(scope="module")
def world():
    return World(seed=0)


def test_every_category_has_disjoint_train_and_test_instances(world):
    for cat in CATEGORIES:
        train, test = world.instances(cat, "train"), world.instances(cat, "test")
        assert len(train) >= 10 and len(test) >= 3
        assert not {s.id for s in train} & {s.id for s in test}
        assert all(s.category == cat for s in train + test)
    total_test = sum(len(world.instances(c, "test")) for c in CATEGORIES)
    total = sum(len(world.instances(c, "all")) for c in CATEGORIES)
    assert 0.2 < total_test / total < 0.4  # the paper: 60 of 207-217


def test_split_is_fixed_by_seed_and_differs_across_seeds():
    a, b, c = World(seed=3), World(seed=3), World(seed=4)
    ids = lambda w: [s.id for s in w.instances("cans", "test")]  # noqa: E731
    assert ids(a) == ids(b)
    assert a.instances("cans", "test")[0].params == b.instances("cans", "test")[0].params
    assert a.instances("cans", "all")[0].params != c.instances("cans", "all")[0].params


def test_meshes_rest_on_the_table_in_metres(world):
    for cat in CATEGORIES:
        for spec in world.instances(cat, "all")[:8]:
            v = build_mesh(spec).vertices
            assert abs(v[:, 2].min()) < 1e-9, spec.id
            ext = np.ptp(v, axis=0)
            assert 0.01 < ext.max() < 0.5, (spec.id, ext)


def test_no_single_cue_separates_pipes_from_bottles(world):
    def longest(cat):
        return [np.ptp(build_mesh(s).vertices, axis=0).max() for s in world.instances(cat, "all")]

    pipes, bottles = longest("plastic_pipe"), longest("bottles")
    # size ranges overlap
    assert min(pipes) < max(bottles) and min(bottles) < max(pipes)
    # colour names are shared by several categories
    colours = {
        c: {s.params["material"]["color_names"][0] for s in world.instances(c, "all")} for c in CATEGORIES
    }
    for name in ("blue", "yellow", "white"):
        assert sum(name in v for v in colours.values()) >= 4, name


def test_unknown_category_and_split_raise_clear_errors(world):
    with pytest.raises(ValueError, match="category"):
        world.instances("teapots", "train")
    with pytest.raises(ValueError, match="split"):
        world.instances("cans", "validation")


def test_scenes_have_no_overlap_and_some_touching(world):
    import open3d as o3d

    from synth.views import sample_surface

    touching_close = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        specs = [world.instances(c, "test")[0] for c in CATEGORIES[seed : seed + 6]]
        scene = build_scene(specs, rng)
        objs = scene.objects
        hulls = [_hull(o.mesh.vertices[:, :2]) for o in objs]
        for i in range(len(objs)):
            assert abs(objs[i].mesh.vertices[:, 2].min()) < 1e-9  # on the table top
            half = np.array(scene.config.table_size_m) / 2
            assert np.all(np.abs(objs[i].mesh.vertices[:, :2]) < half)  # and not over its edge
            for j in range(i + 1, len(objs)):
                assert not polygons_overlap(hulls[i], hulls[j], 0.0), (seed, i, j)
        for o in objs:
            for k in o.touching:
                rc = o3d.t.geometry.RaycastingScene()
                other = objs[k - 1].mesh
                rc.add_triangles(
                    o3d.core.Tensor(other.vertices.astype(np.float32)),
                    o3d.core.Tensor(other.triangles.astype(np.uint32)),
                )
                pts = sample_surface(o.mesh, 4000, np.random.default_rng(0)).astype(np.float32)
                if rc.compute_distance(o3d.core.Tensor(pts)).numpy().min() < 0.006:
                    touching_close += 1
    assert touching_close >= 2  # some objects really are in contact (within sampling resolution)
