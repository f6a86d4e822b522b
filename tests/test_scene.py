"""core.scene: obstacle geometry against brute force, lines of sight against ray marching, and its sources."""

from __future__ import annotations

import json

import numpy as np
import pytest

import config
from core.scene import Scene, SceneError, load_scene_file, procedural_scene, scene_from_config

SCENE = Scene(cylinders=[[0.0, 0.0, 1.0, 3.0], [5.0, 2.0, 0.5, 2.0]], boxes=[[3.0, -4.0, 4.0, 2.0, 0.6, 5.0]],
              no_fly=[[[10.0, 10.0], [14.0, 10.0], [12.0, 15.0]], [[-8, -8], [-4, -8], [-4, -4], [-6, -6.5], [-8, -4]]])
SOLIDS = Scene(cylinders=SCENE.cylinders, boxes=SCENE.boxes)


def _segments(seed: int, n: int = 200):
    rng = np.random.default_rng(seed)
    a = np.column_stack([rng.uniform(-10, 16, n), rng.uniform(-10, 16, n), rng.uniform(-6, 1, n)])
    return a, a + rng.normal(0.0, 4.0, (n, 3))


def _marched(scene: Scene, a, b, samples: int = 2001) -> np.ndarray:
    """(n, samples) signed distance at dense points along each segment."""
    t = np.linspace(0.0, 1.0, samples)
    return scene.signed_distance(a[:, None] + t[None, :, None] * (b - a)[:, None])


def test_signed_distance_of_a_cylinder_and_a_box_by_hand():
    cyl = Scene(cylinders=[[0.0, 0.0, 1.0, 3.0]])
    assert cyl.signed_distance([2.0, 0.0, -1.0]) == pytest.approx(1.0)
    assert cyl.signed_distance([0.0, 0.0, -5.0]) == pytest.approx(2.0)  # above the top (3 m high)
    assert cyl.signed_distance([2.0, 0.0, -4.0]) == pytest.approx(np.sqrt(2.0))  # beside the top's rim
    assert cyl.signed_distance([0.5, 0.0, -1.0]) == pytest.approx(-0.5)
    box = Scene(boxes=[[0.0, 0.0, 4.0, 2.0, np.pi / 2, 5.0]])  # 4 m along east, 2 m along north
    assert box.signed_distance([0.0, 3.0, -1.0]) == pytest.approx(1.0)
    assert box.signed_distance([2.0, 0.0, -1.0]) == pytest.approx(1.0)
    assert Scene().signed_distance(np.zeros((4, 3))).tolist() == [np.inf] * 4


@pytest.mark.parametrize("seed", [0, 1])
def test_segment_distance_matches_dense_sampling(seed):
    a, b = _segments(seed)
    brute = np.maximum(_marched(SCENE, a, b), 0.0).min(axis=1)
    exact = SCENE.segment_distance(a, b)
    assert exact.shape == (len(a),)
    # Never above the sampled minimum, and below it by no more than the sampling step can hide.
    step = np.linalg.norm(b - a, axis=1) / 2000
    assert np.all(exact <= brute + 1e-9)
    assert np.all(exact >= brute - step)
    assert (brute == 0).sum() > 5 and (brute > 0.5).sum() > 50  # both kinds are exercised


def test_segment_distance_broadcasts_over_candidates_and_steps():
    a, b = _segments(2, 24)
    flat = SCENE.segment_distance(a, b)
    assert np.array_equal(SCENE.segment_distance(a.reshape(4, 6, 3), b.reshape(4, 6, 3)), flat.reshape(4, 6))
    path = np.stack([a, b], axis=1).reshape(4, 6, 2, 3)
    assert np.allclose(SCENE.path_distance(path), flat.reshape(4, 6))


@pytest.mark.parametrize("seed", [3, 4])
def test_sight_blocked_matches_ray_marching(seed):
    rng = np.random.default_rng(seed)
    n = 600
    near = np.concatenate([SOLIDS.cylinders[:, :2], SOLIDS.boxes[:, :2]])[rng.integers(0, 3, n)]
    a = np.column_stack([near + rng.normal(0.0, 3.0, (n, 2)), rng.uniform(-6, 0, n)])
    b = np.column_stack([near + rng.normal(0.0, 3.0, (n, 2)), rng.uniform(-6, 0, n)])
    marched = _marched(SOLIDS, a, b)
    blocked = SCENE.sight_blocked(a, b)  # the no-fly polygons never block a view
    differ = blocked != (marched < 0).any(axis=1)
    # Only rays that graze a surface (within what the samples can resolve) may differ from the marching.
    assert differ.sum() <= 3 and np.all(np.abs(marched.min(axis=1)[differ]) < 1e-2)
    assert 100 < blocked.sum() < n - 100
    assert np.array_equal(SCENE.sight_blocked(a.reshape(20, 30, 3), b.reshape(20, 30, 3)), blocked.reshape(20, 30))


def test_sight_of_joints_behind_a_tree():
    tree = Scene(cylinders=[[5.0, 0.0, 0.3, 8.0]])
    camera = np.array([0.0, 0.0, -2.0])
    joints = np.array([[10.0, 0.0, -1.0], [10.0, 2.0, -1.0], [10.0, 0.0, -20.0]])  # behind, beside, far above the top
    assert tree.sight_blocked(camera, joints).tolist() == [True, False, False]


def test_a_table_error_names_the_key_and_the_index():
    with pytest.raises(SceneError, match=r"scene.cylinders\[1\]: 'radius_m' must be > 0"):
        scene_from_config(config.load(overrides={"scene.cylinders": [
            {"north_m": 1, "east_m": 2, "radius_m": 0.3, "height_m": 3}, {"north_m": 1, "east_m": 2, "radius_m": 0, "height_m": 3}]}))
    with pytest.raises(SceneError, match=r"scene.boxes\[0\]: missing 'height_m'"):
        scene_from_config(config.load(overrides={"scene.boxes": [{"north_m": 1, "east_m": 2, "length_m": 3, "width_m": 1}]}))
    with pytest.raises(SceneError, match=r"scene.no_fly\[0\]: 'vertices_ne_m' must be >= 3"):
        scene_from_config(config.load(overrides={"scene.no_fly": [{"vertices_ne_m": [[0, 0], [1, 1]]}]}))
    with pytest.raises(SceneError, match=r"scene.cylinders\[0\]: unknown key\(s\) 'radius'"):
        scene_from_config(config.load(overrides={"scene.cylinders": [{"north_m": 1, "east_m": 2, "radius": 1, "height_m": 3}]}))
    with pytest.raises(config.ConfigError, match="scene.procedural"):
        config.load(overrides={"scene.procedural": "forest"})
    with pytest.raises(config.ConfigError, match="safety.obstacle_margin_m"):
        config.load(overrides={"safety.obstacle_margin_m": -1.0})


def test_a_config_files_scene_file_is_beside_it_and_its_errors_name_the_file(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "place.json").write_text(json.dumps({"cylinders": [{"north_m": 9, "east_m": 3, "radius_m": 0.3, "height_m": 8}],
                                                 "boxes": [{"north_m": 0, "east_m": 20, "length_m": 10, "width_m": 4, "height_m": 6}]}))
    (site / "my.toml").write_text('[scene]\nfile = "place.json"\n')
    scene = scene_from_config(config.load(site / "my.toml"))
    assert scene.cylinders.tolist() == [[9, 3, 0.3, 8]] and scene.boxes.tolist() == [[0, 20, 10, 4, 0, 6]]
    (site / "place.json").write_text('{"cylinders": [{"north_m": 9}]}')
    with pytest.raises(SceneError, match=rf"scene.file': {site / 'place.json'}.cylinders\[0\]: missing"):
        scene_from_config(config.load(site / "my.toml"))
    (site / "place.json").write_text("{not json")
    with pytest.raises(SceneError, match="not valid JSON"):
        scene_from_config(config.load(site / "my.toml"))
    with pytest.raises(SceneError, match="scene file not found"):
        load_scene_file(site / "none.json")


def test_geojson_points_rectangles_and_no_fly_zones(tmp_path):
    doc = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [3.0, 9.0]}, "properties": {"radius_m": 0.4, "height_m": 7}},
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [0, 4], [2, 4], [2, 0], [0, 0]]]},
         "properties": {"height_m": 5}},
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [[[10, 10], [12, 10], [11, 13]]]}, "properties": {"no_fly": True}},
    ]}
    path = tmp_path / "place.geojson"
    path.write_text(json.dumps(doc))
    scene = load_scene_file(path)
    assert scene.cylinders.tolist() == [[9.0, 3.0, 0.4, 7.0]]
    assert np.allclose(scene.boxes, [[2.0, 1.0, 4.0, 2.0, 0.0, 5.0]])  # first side along north: yaw 0
    assert scene.no_fly[0].tolist() == [[10, 10], [10, 12], [13, 11]]
    doc["features"][1]["geometry"]["coordinates"] = [[[0, 0], [0, 4], [3, 5], [2, 0]]]
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="feature 1: a box polygon must be a rectangle"):
        load_scene_file(path)


def test_procedural_places_are_seeded_and_keep_the_walk_and_home_clear():
    park = procedural_scene("park", seed=0)
    assert np.array_equal(park.cylinders, procedural_scene("park", seed=0).cylinders)
    assert not np.array_equal(park.cylinders, procedural_scene("park", seed=1).cylinders)
    # The subject starts at (7, 0) and walks south (heading pi): no tree within 2 m of that line nor 3 m of home.
    assert np.all(np.abs(park.cylinders[:, 1]) >= 2.0 - 1e-9)
    assert np.all(np.hypot(park.cylinders[:, 0], park.cylinders[:, 1]) >= 3.0)
    street = procedural_scene("street", seed=0)
    assert len(street.boxes) > 6 and len(street.cylinders) > 4
    walk = np.column_stack([np.linspace(7, -35, 200), np.zeros(200), np.full(200, -1.0)])
    assert street.signed_distance(walk).min() > 3.0 and park.signed_distance(walk).min() > 1.5
    assert scene_from_config(config.load()).empty


def test_the_grove_and_the_hedge_line_the_walk_close_and_leave_it_and_home_free():
    walk = np.column_stack([np.linspace(7, -30, 200), np.zeros(200), np.full(200, -1.0)])
    grove = procedural_scene("grove", seed=0)
    lateral = np.abs(grove.cylinders[:, 1])
    assert len(grove.cylinders) > 10 and np.all((lateral >= 1.5) & (lateral <= 2.5))
    assert np.any(grove.cylinders[:, 1] > 0) and np.any(grove.cylinders[:, 1] < 0)  # both sides of the walk
    assert np.all(np.hypot(grove.cylinders[:, 0], grove.cylinders[:, 1]) > 3.0)
    assert 0.9 < grove.signed_distance(walk).min() < 2.5
    hedge = procedural_scene("hedge")
    assert len(hedge.boxes) == 2 and np.all(hedge.boxes[:, 5] == 1.1)
    np.testing.assert_allclose(hedge.signed_distance(walk).min(), 1.4, atol=1e-9)  # 1.6 m off the line, 0.4 m wide
    above = walk + [0.0, 1.6, -0.2]  # 1.2 m up over the hedge (1.1 m high): 0.1 m clear
    np.testing.assert_allclose(hedge.signed_distance(above).min(), 0.1, atol=1e-9)
    assert scene_from_config(config.load().with_overrides({"scene.procedural": "hedge"})).num_obstacles == 2
