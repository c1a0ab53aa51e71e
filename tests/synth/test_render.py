"""Ray-cast sensors: ray geometry, LiDAR intensity, and scan/image agreement through calib.json."""

from __future__ import annotations

import numpy as np
import pytest

from sensordata.geometry import project_points
from synth.conditions import condition_for
from synth.mesh import Material, MeshBuilder, box, ground_quad
from synth.render import LidarSpec, Renderer, camera_rays_lidar_frame
from synth.rig import LIDAR_HEIGHT_M, SYNTHTOWN_CALIBRATION
from synth.runs import Route, plan_database
from synth.town import Town, plan_route, rng_for


def _wall_scene(reflectivity: float = 0.6) -> Renderer:
    """Ground at z=0 and a 40 m wide, 10 m high wall facing the origin at x = 10 m."""
    b = MeshBuilder()
    b.add(
        *ground_quad(np.array([[-50, -50], [50, -50], [50, 50], [-50, 50]]), 0.0), Material.ROAD, (0.2,) * 3
    )
    v, f, _ = box((10.1, 0.0), (0.2, 40.0), 0.0, 10.0)
    b.add(v, f, Material.FACADE, (0.7, 0.6, 0.5), reflectivity=reflectivity)
    return Renderer(b.build())


POSE = np.array([0.0, 0.0, LIDAR_HEIGHT_M, 0.0])


def test_camera_rays_follow_the_rig():
    origin, dirs = camera_rays_lidar_frame(SYNTHTOWN_CALIBRATION)
    k = SYNTHTOWN_CALIBRATION.intrinsics
    np.testing.assert_allclose(origin, [0.3, 0.0, -0.2], atol=1e-9)  # CAMERA_IN_LIDAR_M
    grid = dirs.reshape(k.height, k.width, 3)
    centre = grid[k.height // 2, k.width // 2]
    assert centre[0] > 0.999  # optical axis = LiDAR x (forward)
    top_left = grid[0, 0]
    assert top_left[1] > 0.5 and top_left[2] > 0.3  # left (+y) and up (+z)
    # 90° horizontal field of view: the edge rays are ~45° off axis
    assert np.degrees(np.arctan2(grid[k.height // 2, 0, 1], grid[k.height // 2, 0, 0])) == pytest.approx(
        45, abs=0.5
    )


def test_lidar_pattern():
    spec = LidarSpec()
    d = spec.directions()
    assert d.shape == (32 * 1024, 3)
    el = np.degrees(np.arcsin(d[:, 2]))
    assert el.min() == pytest.approx(-25.0) and el.max() == pytest.approx(15.0)
    assert len(np.unique(np.round(el, 4))) == 32


def test_lidar_points_are_in_the_lidar_frame_with_material_intensity():
    renderer = _wall_scene(reflectivity=0.6)
    cond = condition_for("sun", rng_for(0))
    pts = renderer.lidar_scan(POSE, cond, rng_for(1))
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    wall = pts[(pts[:, 2] > -LIDAR_HEIGHT_M + 0.1) & (np.abs(pts[:, 1]) < 19.0)]
    assert len(wall) > 100
    np.testing.assert_allclose(wall[:, 0], 10.0, atol=0.06)  # range noise σ = 1 cm
    ground = pts[pts[:, 0] < 9.0]
    np.testing.assert_allclose(ground[:, 2], -LIDAR_HEIGHT_M, atol=0.06)
    # head-on beam: intensity = reflectivity × cos(0)
    head_on = wall[(np.abs(wall[:, 1]) < 0.1) & (np.abs(wall[:, 2]) < 0.5)]
    assert head_on[:, 3].max() == pytest.approx(0.6, abs=0.01)
    # oblique hits are dimmer
    oblique = wall[np.abs(wall[:, 1]) > 8.0]
    assert oblique[:, 3].max() < 0.6 * np.cos(np.arctan(8.0 / 10.0)) + 0.01


def test_sun_lights_the_wall_and_shadows_fall():
    renderer = _wall_scene()
    cond = condition_for("sun", rng_for(0))
    # sun behind the camera, high: the wall is lit and the ground behind the wall is in shadow
    from dataclasses import replace

    lit = replace(cond, sun_dir=np.array([-0.6, 0.0, 0.8]), noise_sigma=0.0)
    hits = renderer.camera_hits(POSE)
    colour = renderer.shade(hits, POSE, lit)
    assert np.isfinite(colour).all()
    behind = replace(cond, sun_dir=np.array([0.6, 0.0, 0.8]), noise_sigma=0.0)
    colour_behind = renderer.shade(hits, POSE, behind)
    wall = renderer.mesh.material[np.maximum(hits.prim, 0)] == Material.FACADE
    assert colour[wall & hits.hit].mean() > 1.5 * colour_behind[wall & hits.hit].mean()
    # ground in front of the wall is in the wall's shadow when the sun is behind it (low sun)
    low_behind = replace(cond, sun_dir=np.array([0.9, 0.0, 0.436]), noise_sigma=0.0)
    ground = (renderer.mesh.material[np.maximum(hits.prim, 0)] == Material.ROAD) & hits.hit
    near_wall = ground & (hits.points[:, 0] > 6.0)
    shaded = renderer.shade(hits, POSE, low_behind)
    open_sun = renderer.shade(hits, POSE, replace(low_behind, shadows=False))
    assert shaded[near_wall].mean() < 0.7 * open_sun[near_wall].mean()


@pytest.fixture(scope="module")
def town_drive():
    town = Town.from_seed(11)
    route = Route(plan_route(town.roads, 120.0, rng_for(11, "route")))
    run = plan_database(route, 30, condition_for("sun", rng_for(11, "db"), season="summer"))
    renderer = Renderer(town.scene_mesh("summer", "db"), town.lamps)
    return renderer, run


def test_scan_projects_onto_the_surfaces_the_camera_sees(town_drive):
    """Acceptance: LiDAR points projected with the calibration land inside the image, in front of the
    camera, at the depth the camera ray through that pixel hits."""
    renderer, run = town_drive
    k = SYNTHTOWN_CALIBRATION.intrinsics
    agree_share = []
    for i in (0, 10, 20):
        pose = run.poses[i]
        pts = renderer.lidar_scan(pose, run.condition, rng_for(i))
        uv, depth, valid = project_points(pts[:, :3], SYNTHTOWN_CALIBRATION)
        assert valid.sum() > 2000  # a good share of the scan is in the camera's view
        assert (depth[valid] > 0).all()
        hits = renderer.camera_hits(pose)
        cam_depth_img = _camera_depth(hits, pose).reshape(k.height, k.width)
        col = np.round(uv[valid, 0]).astype(int)
        row = np.round(uv[valid, 1]).astype(int)
        cam_depth = cam_depth_img[row, col]
        close = np.abs(cam_depth - depth[valid]) < np.maximum(0.3, 0.05 * depth[valid])
        agree_share.append(close.mean())
    assert min(agree_share) > 0.93, agree_share  # ~0.98 here; a 0.3 m / 3° calibration error gives ~0.4


def _camera_depth(hits, pose) -> np.ndarray:
    """Camera-frame z of each primary-ray hit (inf for sky)."""
    R_world = np.array(
        [[np.cos(pose[3]), -np.sin(pose[3]), 0], [np.sin(pose[3]), np.cos(pose[3]), 0], [0, 0, 1]]
    )
    p_lidar = (hits.points - pose[:3]) @ R_world  # world → LiDAR frame
    T = SYNTHTOWN_CALIBRATION.T_cam_lidar
    z = p_lidar @ T[2, :3] + T[2, 3]
    return np.where(hits.hit, z, np.inf)


def test_night_is_dark_and_rain_snow_lose_returns(town_drive):
    renderer, run = town_drive
    pose = run.poses[5]
    means, returns = {}, {}
    for name in ("sun", "night", "rain", "snow"):
        cond = condition_for(name, rng_for(11, name), season="summer")
        means[name] = renderer.camera_image(pose, cond, rng_for(1)).mean()
        returns[name] = len(renderer.lidar_scan(pose, cond, rng_for(2)))
    assert means["night"] < 0.5 * means["sun"]
    assert returns["rain"] < 0.95 * returns["sun"] and returns["snow"] < 0.95 * returns["sun"]
    assert abs(returns["night"] - returns["sun"]) < 0.01 * returns["sun"]  # night leaves the LiDAR alone


def test_same_inputs_same_pixels(town_drive):
    renderer, run = town_drive
    cond = condition_for("rain", rng_for(5))
    a = renderer.camera_image(run.poses[3], cond, rng_for(9))
    b = renderer.camera_image(run.poses[3], cond, rng_for(9))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8


def test_scan_degradations_by_condition():
    from synth.conditions import degrade_scan

    n = 200_000
    ranges = np.full(n, 80.0)
    intensity = np.full(n, 0.5)
    hit = np.ones(n, bool)
    sun = condition_for("sun", rng_for(1))
    rain = condition_for("rain", rng_for(1))
    snow = condition_for("snow", rng_for(1))
    r_sun, _, keep_sun = degrade_scan(ranges, intensity, hit, sun, rng_for(2))
    r_rain, i_rain, keep_rain = degrade_scan(ranges, intensity, hit, rain, rng_for(2))
    r_snow, _, keep_snow = degrade_scan(ranges, intensity, hit, snow, rng_for(2))
    assert keep_sun.mean() > 0.99
    # rain: base dropout + range-dependent loss at 80 m, noisier ranges, dimmer returns
    assert keep_rain.mean() == pytest.approx(1 - (rain.dropout + rain.dropout_per_100m * 0.8), abs=0.01)
    assert np.std(r_rain[keep_rain]) > 2 * np.std(r_sun[keep_sun])
    assert i_rain[keep_rain].mean() < 0.45
    # snow: fewer far returns, but flakes return close to the sensor
    near = keep_snow & (r_snow < 12.0)
    assert 0.01 < near.mean() < 0.03
    assert keep_snow.mean() < keep_sun.mean() - 0.1
    # misses stay misses unless a flake is hit
    _, _, keep_miss = degrade_scan(ranges, intensity, np.zeros(n, bool), sun, rng_for(3))
    assert not keep_miss.any()
