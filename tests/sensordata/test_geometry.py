"""sensordata/geometry.py against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sensordata.geometry import (
    Calibration,
    Intrinsics,
    calibration_error,
    perturb_calibration,
    perturb_extrinsics,
    pose_distance,
    project_points,
    rotation_about_axis,
    transform_points,
    voxel_quantize,
)
from sensordata.rigs import SYNTHTOWN_CALIBRATION

# SynthTown rig: 320×240, 90° horizontal FOV → fx = fy = 160, cx = 159.5, cy = 119.5;
# camera 0.3 m ahead of and 0.2 m below the LiDAR, looking along LiDAR +x.
FX, CX, CY = 160.0, 159.5, 119.5


def test_synthtown_rig_values():
    k = SYNTHTOWN_CALIBRATION.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == pytest.approx((FX, FX, CX, CY, 320, 240))


def test_points_project_to_hand_computed_pixels():
    points = np.array(
        [
            [10.3, 0.0, -0.2],  # 10 m straight ahead of the camera → principal point
            [10.3, -1.0, -0.2],  # 1 m to the right (LiDAR −y) → u = 160·1/10 + 159.5
            [10.3, 0.0, 0.8],  # 1 m up (LiDAR +z) → v = −160·1/10 + 119.5
            [5.3, 2.0, -1.2],  # 5 m ahead, 2 m left, 1 m down → (−64 + 159.5, 32 + 119.5)
        ]
    )
    uv, depth, valid = project_points(points, SYNTHTOWN_CALIBRATION)
    np.testing.assert_allclose(uv, [[159.5, 119.5], [175.5, 119.5], [159.5, 103.5], [95.5, 151.5]], atol=1e-9)
    np.testing.assert_allclose(depth, [10.0, 10.0, 10.0, 5.0], atol=1e-12)
    assert valid.all()


def test_points_behind_or_outside_the_camera_are_invalid():
    points = np.array(
        [
            [-5.0, 0.0, 0.0],  # behind the camera
            [0.3, 0.0, -0.2],  # at the camera centre (depth 0)
            [0.35, 0.0, -0.2],  # depth 0.05 < min_depth 0.1
            [1.3, -5.0, -0.2],  # in front but u = 160·5 + 159.5, far right of the image
            [10.3, 0.0, 8.0],  # above the top edge: v = −160·8.2/10 + 119.5 < 0
            [10.3 + 0.0, -(319 - CX) * 10.0 / FX, -0.2],  # exactly on the last column u = 319
        ]
    )
    uv, depth, valid = project_points(points, SYNTHTOWN_CALIBRATION)
    assert valid.tolist() == [False, False, False, False, False, True]
    assert depth[0] == pytest.approx(-5.3)
    assert np.isnan(uv[0]).all()  # no pixel for a point behind the camera
    assert uv[5, 0] == pytest.approx(319.0)


def test_projection_with_a_rotated_rig():
    # camera yawed 90° left of the LiDAR: it looks along LiDAR +y, so LiDAR x is to its right.
    R_cam_lidar = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = R_cam_lidar
    T[:3, 3] = [0.0, 0.5, 0.0]  # camera origin 0.5 m below the LiDAR (camera y down)
    calib = Calibration(Intrinsics(100.0, 120.0, 50.0, 40.0, 101, 81), T)
    uv, depth, valid = project_points(np.array([[2.0, 8.0, 1.0]]), calib)
    # camera coordinates: x = 2, y = −1 + 0.5 = −0.5, z = 8 → u = 100·2/8 + 50, v = 120·(−0.5)/8 + 40
    np.testing.assert_allclose(uv, [[75.0, 32.5]])
    assert depth[0] == pytest.approx(8.0) and valid[0]


def test_transform_points_is_rotation_then_translation():
    T = np.eye(4)
    T[:3, :3] = rotation_about_axis(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    T[:3, 3] = [1.0, 2.0, 3.0]
    np.testing.assert_allclose(
        transform_points(T, np.array([[1.0, 0.0, 0.0]])), [[1.0, 3.0, 3.0]], atol=1e-12
    )


def test_voxel_quantize_cells_counts_and_negative_floor():
    points = np.array(
        [[0.5, 0.5, 0.5], [-0.1, 0.0, 0.0], [1.0, 0.0, 0.0], [0.9, 0.1, 0.2], [-1.0, -0.01, 2.5]]
    )
    coords, inverse = voxel_quantize(points, 1.0)
    # −0.1 floors to −1 (not 0, as truncation would give); −1.0 is the start of cell −1
    np.testing.assert_array_equal(coords, [[-1, -1, 2], [-1, 0, 0], [0, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(inverse, [2, 1, 3, 2, 0])
    np.testing.assert_array_equal(np.bincount(inverse), [1, 1, 2, 1])
    assert coords.dtype == np.int64


def test_voxel_quantize_fine_grid_and_order_invariance():
    points = np.array([[-0.26, 0.0, 0.0], [-0.25, 0.0, 0.0], [-0.24, 0.0, 0.0], [0.24, 0.0, 0.0]])
    coords, inverse = voxel_quantize(points, 0.25)
    np.testing.assert_array_equal(coords[:, 0], [-2, -1, 0])
    np.testing.assert_array_equal(inverse, [0, 1, 1, 2])

    rng = np.random.default_rng(3)
    cloud = rng.uniform(-5, 5, size=(500, 3))
    perm = rng.permutation(len(cloud))
    coords_a, inverse_a = voxel_quantize(cloud, 0.7)
    coords_b, inverse_b = voxel_quantize(cloud[perm], 0.7)
    np.testing.assert_array_equal(coords_a, coords_b)  # same voxels, same order
    np.testing.assert_array_equal(inverse_a[perm], inverse_b)  # each point keeps its voxel
    np.testing.assert_array_equal(coords_a[inverse_a], np.floor(cloud / 0.7).astype(np.int64))


def test_voxel_quantize_rejects_non_positive_size():
    with pytest.raises(ValueError, match="positive"):
        voxel_quantize(np.zeros((3, 3)), 0.0)


def test_pose_distance_is_planar_and_broadcasts():
    assert pose_distance(np.array([0.0, 0.0, 100.0, 1.0]), np.array([3.0, 4.0, -5.0, 2.0])) == pytest.approx(
        5.0
    )
    db = np.array([[0.0, 0.0], [6.0, 8.0], [-3.0, 4.0]])
    np.testing.assert_allclose(pose_distance(db, np.array([0.0, 0.0])), [0.0, 10.0, 5.0])
    pairwise = pose_distance(db[:, None, :], db[None, :, :])
    assert pairwise.shape == (3, 3)
    assert pairwise[1, 2] == pytest.approx(math.hypot(9.0, 4.0))


def test_calibration_error_of_a_known_perturbation():
    T_true = SYNTHTOWN_CALIBRATION.T_cam_lidar
    T_meas = T_true.copy()
    T_meas[:3, :3] = rotation_about_axis(np.array([0.0, 1.0, 0.0]), math.radians(1.0)) @ T_true[:3, :3]
    T_meas[:3, 3] = T_true[:3, 3] + np.array([0.06, 0.0, -0.08])  # |t_e| = 0.1 m
    t_e, r_e = calibration_error(T_true, T_meas)
    assert t_e == pytest.approx(0.1, abs=1e-12)
    assert r_e == pytest.approx(math.radians(1.0), rel=1e-6)
    assert calibration_error(T_true, T_true) == pytest.approx((0.0, 0.0), abs=1e-7)
    # the error is R̂ Rᵀ (left-multiplied), so it does not depend on the true rotation
    T_flip = T_true.copy()
    T_flip[:3, :3] = rotation_about_axis(np.array([1.0, 0.0, 0.0]), 0.3) @ T_true[:3, :3]
    assert calibration_error(T_true, T_flip)[1] == pytest.approx(0.3)


@pytest.mark.parametrize(("t_e", "r_e_deg"), [(0.1, 1.0), (0.0, 5.0), (0.5, 0.0), (2.0, 30.0), (0.3, 179.0)])
def test_perturb_extrinsics_gives_exactly_the_requested_error(t_e, r_e_deg):
    T_true = SYNTHTOWN_CALIBRATION.T_cam_lidar
    for seed in range(5):
        T = perturb_extrinsics(T_true, t_e, math.radians(r_e_deg), np.random.default_rng(seed))
        got_t, got_r = calibration_error(T_true, T)
        assert got_t == pytest.approx(t_e, abs=1e-12)
        assert got_r == pytest.approx(math.radians(r_e_deg), abs=1e-6)
        Calibration(SYNTHTOWN_CALIBRATION.intrinsics, T)  # still a valid rigid transform
    assert not np.allclose(
        perturb_extrinsics(T_true, 0.1, 0.02, np.random.default_rng(0)),
        perturb_extrinsics(T_true, 0.1, 0.02, np.random.default_rng(1)),
    )  # the direction of the error is random


def test_perturb_calibration_keeps_intrinsics_and_is_seeded():
    a = perturb_calibration(SYNTHTOWN_CALIBRATION, 0.2, 0.05, np.random.default_rng(7))
    b = perturb_calibration(SYNTHTOWN_CALIBRATION, 0.2, 0.05, np.random.default_rng(7))
    assert a.intrinsics == SYNTHTOWN_CALIBRATION.intrinsics
    np.testing.assert_array_equal(a.T_cam_lidar, b.T_cam_lidar)


def test_intrinsics_scaled_keeps_pixel_centres_consistent():
    k = SYNTHTOWN_CALIBRATION.intrinsics
    half = k.scaled(0.5, 0.5)
    assert (half.fx, half.fy, half.cx, half.cy, half.width, half.height) == pytest.approx(
        (80.0, 80.0, 79.5, 59.5, 160, 120)
    )
    # a point's pixel in the resized image is its full-size pixel mapped by (u + 0.5)·s − 0.5
    p = np.array([[7.0, 1.3, 0.4]])
    uv_full, _, _ = project_points(p, SYNTHTOWN_CALIBRATION)
    uv_half, _, _ = project_points(p, Calibration(half, SYNTHTOWN_CALIBRATION.T_cam_lidar))
    np.testing.assert_allclose(uv_half, (uv_full + 0.5) * 0.5 - 0.5, atol=1e-9)
    wide = k.scaled(2.0, 1.5)
    assert (wide.width, wide.height, wide.cx, wide.cy) == pytest.approx((640, 360, 319.5, 179.5))


def test_calibration_validation_and_dict_round_trip():
    d = SYNTHTOWN_CALIBRATION.to_dict()
    back = Calibration.from_dict(d)
    np.testing.assert_array_equal(back.T_cam_lidar, SYNTHTOWN_CALIBRATION.T_cam_lidar)
    assert back.intrinsics == SYNTHTOWN_CALIBRATION.intrinsics
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="orthonormal"):
        Calibration(SYNTHTOWN_CALIBRATION.intrinsics, scaled)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="det"):
        Calibration(SYNTHTOWN_CALIBRATION.intrinsics, mirrored)
    with pytest.raises(ValueError, match="4x4"):
        Calibration(SYNTHTOWN_CALIBRATION.intrinsics, np.eye(3))
