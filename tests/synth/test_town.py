"""The procedural town: irregular roads, repeated styles, buildings off the roads, drives that change."""

from __future__ import annotations

import numpy as np
import pytest

from synth.mesh import Material
from synth.town import (
    ROAD_HALF_WIDTH,
    SIDEWALK_HALF_WIDTH,
    STYLES,
    Town,
    plan_route,
    polyline_length,
    rng_for,
)


@pytest.fixture(scope="module")
def town() -> Town:
    return Town.from_seed(3)


def _distance_to_roads(points_xy: np.ndarray, town: Town) -> np.ndarray:
    """Distance from each point to the nearest road centre-line segment."""
    best = np.full(len(points_xy), np.inf)
    for poly in town.roads.polylines:
        a, b = poly[:-1], poly[1:]
        d = b - a
        t = np.clip(((points_xy[:, None] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
        closest = a + t[..., None] * d
        best = np.minimum(best, np.linalg.norm(points_xy[:, None] - closest, axis=-1).min(1))
    return best


def test_same_seed_same_town_other_seed_other_town(town):
    again = Town.from_seed(3)
    np.testing.assert_array_equal(town.static.vertices, again.static.vertices)
    np.testing.assert_array_equal(town.static.albedo, again.static.albedo)
    other = Town.from_seed(4)
    assert other.static.vertices.shape != town.static.vertices.shape or not np.array_equal(
        other.static.vertices, town.static.vertices
    )


def test_road_network_is_not_a_perfect_grid(town):
    roads = town.roads
    # jittered nodes: no two rows of nodes share an exact coordinate
    assert len(np.unique(np.round(roads.nodes[:, 0], 3))) == len(roads.nodes)
    curved = 0
    diagonal = 0
    for poly in roads.polylines:
        chord = np.linalg.norm(poly[-1] - poly[0])
        curved += polyline_length(poly) > chord * 1.02
        direction = (poly[-1] - poly[0]) / chord
        diagonal += 0.45 < abs(direction[0]) < 0.9  # neither along x nor along y
    assert curved >= 2
    assert diagonal >= 1
    degrees = np.bincount(np.array(roads.edges).ravel(), minlength=len(roads.nodes))
    assert degrees.min() >= 2 and len(set(degrees.tolist())) >= 3  # no dead ends; corners, T, X junctions


def test_buildings_repeat_a_few_styles_with_varied_geometry(town):
    m = town.static
    facade = m.material == Material.FACADE
    styles, counts = np.unique(m.style[facade], return_counts=True)
    assert set(styles.tolist()) <= set(range(len(STYLES)))
    assert len(styles) >= 3 and (counts >= 8 * 5).all()  # every style on several buildings
    heights = []
    for b in np.unique(m.object_id[facade]):
        verts = m.vertices[m.triangles[facade & (m.object_id == b)]].reshape(-1, 3)
        heights.append(verts[:, 2].max())
    assert len(heights) == town.n_buildings > 100
    assert np.std(heights) > 3.0 and max(heights) > 15.0 and min(heights) < 8.0


def test_buildings_stand_off_the_road_and_sidewalk(town):
    m = town.static
    walls = m.vertices[m.triangles[m.material == Material.FACADE]].reshape(-1, 3)[:, :2]
    assert _distance_to_roads(walls, town).min() > SIDEWALK_HALF_WIDTH - 1.0


def test_street_furniture_present(town):
    materials = set(np.unique(town.static.material).tolist())
    for needed in (
        Material.POLE,
        Material.LAMP,
        Material.SIGN,
        Material.FENCE,
        Material.MARKING,
        Material.TRUNK,
    ):
        assert int(needed) in materials, needed.name
    assert len(town.lamps) > 20
    assert (town.lamps[:, 2] > 5.0).all()


def test_parked_cars_move_between_drives(town):
    a = town.dynamic_mesh("summer", "drive_a")
    b = town.dynamic_mesh("summer", "drive_b")
    cars_a = a.vertices[a.triangles[a.material == Material.CAR_BODY]].reshape(-1, 3)
    cars_b = b.vertices[b.triangles[b.material == Material.CAR_BODY]].reshape(-1, 3)
    assert len(cars_a) > 0 and len(cars_b) > 0
    assert cars_a.shape != cars_b.shape or not np.allclose(cars_a, cars_b)
    # cars are parked on the road edge, not in the driving lanes
    d = _distance_to_roads(cars_a[:, :2], town)
    assert np.median(d) > 4.5 and d.max() < ROAD_HALF_WIDTH + 1.0


def test_foliage_follows_the_season(town):
    def foliage(season):
        m = town.dynamic_mesh(season, "x")
        sel = m.material == Material.FOLIAGE
        return sel.sum(), m.albedo[sel].mean(0)

    n_summer, c_summer = foliage("summer")
    n_winter, _ = foliage("winter")
    _, c_autumn = foliage("autumn")
    assert n_winter < 0.5 * n_summer
    assert c_summer[1] > c_summer[0]  # green
    assert c_autumn[0] > c_autumn[1] * 0.9 and c_autumn[0] > c_summer[0] + 0.2  # orange / red
    with pytest.raises(ValueError, match="season"):
        town.dynamic_mesh("monsoon", "x")


def test_route_follows_the_roads_and_is_long_enough(town):
    route = plan_route(town.roads, 400.0, rng_for(3, "route"))
    assert polyline_length(route) >= 400.0
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    assert steps.max() < 1.5  # dense, no jumps
    assert _distance_to_roads(route, town).max() < ROAD_HALF_WIDTH - 2.0
    # it covers distinct places rather than circling one block
    assert np.ptp(route, axis=0).max() > 80.0


def test_nothing_stands_in_the_driving_lanes(town):
    """Poles, trees, fences and parked cars keep out of every road's lanes (±5.4 m: the query lane
    offsets plus half a car), including near junctions where another road's kerb comes close."""
    mesh = town.scene_mesh("summer", "drive_a")
    solid = np.isin(
        mesh.material,
        [Material.POLE, Material.SIGN, Material.TRUNK, Material.FOLIAGE, Material.FENCE, Material.CAR_BODY],
    )
    verts = mesh.vertices[mesh.triangles[solid]].reshape(-1, 3)
    low = verts[verts[:, 2] < 2.5][:, :2]  # what a car or its camera could run into
    assert len(low) > 1000
    assert _distance_to_roads(low, town).min() > 5.4
