"""The KITTI, Oxford (PointNetVLAD) and Boreas readers against tiny fixtures written in those layouts."""

from __future__ import annotations

import numpy as np
import pytest

from sensordata.geometry import R_CAM_LIDAR, project_points
from sensordata.readers.boreas import read_boreas, sensor_yaw
from sensordata.readers.common import DatasetLayoutError, nearest_indices
from sensordata.readers.kitti import read_kitti
from sensordata.readers.oxford import in_test_regions, read_oxford
from tests.sensordata.real_layouts import (
    OXFORD_IN_REGION,
    rot_z,
    solid_image,
    write_boreas,
    write_kitti,
    write_oxford,
)


def _kitti_pixel(P2: np.ndarray, Tr: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """KITTI's own projection: P2 · Tr · [x y z 1]ᵀ, dehomogenised."""
    h = P2 @ np.vstack([Tr, [0.0, 0.0, 0.0, 1.0]]) @ np.append(xyz, 1.0)
    return h[:2] / h[2]


# ------------------------------------------------------------------------------------------- KITTI
def test_kitti_calibration_projects_like_p2_times_tr(tmp_path):
    fx = write_kitti(tmp_path)
    calib = read_kitti(tmp_path, "00", database_seconds=1.0).calib
    assert calib.intrinsics.fx == pytest.approx(700.0) and calib.intrinsics.cy == pytest.approx(6.0)
    assert (calib.intrinsics.width, calib.intrinsics.height) == (16, 12)
    points = np.array([[10.0, 0.5, -0.3], [6.0, -0.2, 0.2], [25.0, 1.0, 0.5]])
    uv, depth, _ = project_points(points, calib)
    expected = np.array([_kitti_pixel(fx.P2, fx.Tr, p) for p in points])
    np.testing.assert_allclose(uv, expected, atol=1e-6)
    # the P2 baseline (0.06 m) is applied: cam2 depth = cam0 depth + P2[2,3] offset
    cam0 = points @ fx.Tr[:, :3].T + fx.Tr[:, 3]
    np.testing.assert_allclose(depth, cam0[:, 2] + 0.004, atol=1e-9)


def test_kitti_poses_are_lidar_positions_in_a_ground_frame(tmp_path):
    fx = write_kitti(tmp_path, n=6)
    ds = read_kitti(tmp_path, "00", database_seconds=None)
    (run,) = ds.runs
    for i in range(len(run)):
        x, y, z, yaw = run.poses[i]
        lidar_offset = rot_z(fx.ground_yaw[i]) @ R_CAM_LIDAR.T @ fx.lidar_in_cam0
        expected = fx.ground_forward_m[i] + lidar_offset
        np.testing.assert_allclose([x, y, z], expected, atol=1e-9)
        assert yaw == pytest.approx(fx.ground_yaw[i] + 0.02)  # the mount's 0.02 rad yaw is included
    assert run.poses[1, 0] - run.poses[0, 0] == pytest.approx(2.0, abs=0.05)  # drives 2 m forward
    assert run.poses[3, 1] > 0.3  # turning left moves the car to +y


def test_kitti_time_split_and_lazy_frames(tmp_path):
    fx = write_kitti(tmp_path, n=6, dt=0.5)
    ds = read_kitti(tmp_path, 0, database_seconds=1.2)
    assert [r.name for r in ds.runs] == ["00-database", "00-query"]
    assert [r.role for r in ds.runs] == ["database", "query"]
    assert len(ds.run("00-database")) == 3 and len(ds.run("00-query")) == 3
    query = ds.run("00-query")
    assert query.frame_ids == ["000003", "000004", "000005"]
    frame = query[1]
    np.testing.assert_array_equal(frame.points, fx.scans[4])
    np.testing.assert_array_equal(frame.image, fx.images[4])
    assert frame.timestamp == pytest.approx(2.0) and frame.calib is ds.calib


def test_kitti_stride_and_missing_scan_only_fails_when_loaded(tmp_path):
    write_kitti(tmp_path, n=6)
    ds = read_kitti(tmp_path, "00", database_seconds=None, stride=2)
    assert ds.runs[0].frame_ids == ["000000", "000002", "000004"]
    (tmp_path / "sequences/00/velodyne/000004.bin").unlink()  # after opening: loading is lazy
    ds.runs[0][0]
    with pytest.raises(FileNotFoundError, match=r"000004\.bin"):
        ds.runs[0][2]


def test_kitti_errors_name_the_missing_or_inconsistent_file(tmp_path):
    write_kitti(tmp_path, n=4)
    (tmp_path / "poses/00.txt").rename(tmp_path / "poses/00.bak")
    with pytest.raises(FileNotFoundError, match=r"poses/00\.txt"):
        read_kitti(tmp_path, "00")
    (tmp_path / "poses/00.bak").rename(tmp_path / "sequences/00/poses.txt")  # the alternative location
    assert len(read_kitti(tmp_path, "00", database_seconds=None).runs[0]) == 4
    (tmp_path / "sequences/00/times.txt").write_text("0\n0.1\n0.2\n")
    with pytest.raises(DatasetLayoutError, match="counts differ"):
        read_kitti(tmp_path, "00")
    with pytest.raises(FileNotFoundError, match="sequences/07"):
        read_kitti(tmp_path, "07")


# ------------------------------------------------------------------------------------------ Oxford
def test_oxford_database_all_submaps_queries_in_test_regions(tmp_path):
    fx = write_oxford(tmp_path)
    ds = read_oxford(tmp_path)
    db, query = ds.database_runs[0], ds.query_runs[0]
    assert (db.name, query.name) == (fx.runs[0], fx.runs[1])
    assert ds.calib is None and db.calib is None
    assert len(db) == 4  # 5 submaps, the last has no image within 1 s
    assert ds.meta["dropped_no_image"] == {fx.runs[0]: 1, fx.runs[1]: 0}
    assert len(query) == 3  # only the three inside PointNetVLAD's test box
    np.testing.assert_allclose(query.poses[:, 0], fx.easting[fx.runs[1]][:3])
    np.testing.assert_allclose(query.poses[:, 1], fx.northing[fx.runs[1]][:3])
    assert query.frame_ids == [str(t) for t in fx.stamps[fx.runs[1]][:3]]
    assert query.timestamps[0] == pytest.approx(fx.stamps[fx.runs[1]][0] / 1e6)


def test_oxford_frame_points_and_nearest_image(tmp_path):
    fx = write_oxford(tmp_path)
    ds = read_oxford(tmp_path, test_regions_only=False, point_scale=10.0)
    run = ds.run(fx.runs[1])
    frame = run[1]
    assert frame.points.shape == (4096, 4) and frame.points.dtype == np.float32
    np.testing.assert_allclose(frame.points[:, :3], fx.clouds[fx.runs[1]][1] * 10.0, rtol=1e-6)
    assert not frame.points[:, 3].any()  # no intensity in the prepared clouds
    np.testing.assert_array_equal(frame.image, solid_image(1 + 10))  # image k of run 1
    assert tuple(frame.image[0, 0]) == (255, 0, 0)


def test_oxford_images_root_roles_and_missing_images(tmp_path):
    images = tmp_path / "minkloc_images"
    fx = write_oxford(tmp_path / "bench", images_root=images, with_orphan=False)
    with pytest.raises(FileNotFoundError, match="no images"):
        read_oxford(tmp_path / "bench")
    ds = read_oxford(tmp_path / "bench" / "oxford", images=images, database_run=fx.runs[1])
    assert ds.database_runs[0].name == fx.runs[1] and len(ds.database_runs[0]) == 5
    blind = read_oxford(tmp_path / "bench", require_images=False)
    assert blind.runs[0][0].image.shape == (8, 8, 3)
    with pytest.raises(ValueError, match="both"):
        read_oxford(tmp_path / "bench", images=images, database_run=fx.runs[0], query_runs=[fx.runs[0]])


def test_oxford_test_region_box():
    n, e = OXFORD_IN_REGION
    inside = in_test_regions(np.array([n, n + 149.0, n + 151.0, n]), np.array([e, e, e, e - 150.0]))
    assert inside.tolist() == [True, True, False, False]  # strict ±150 m box, as PointNetVLAD


def test_oxford_bad_csv_header_is_reported(tmp_path):
    fx = write_oxford(tmp_path)
    csv_file = tmp_path / "oxford" / fx.runs[0] / "pointcloud_locations_20m.csv"
    csv_file.write_text("time,north,east\n1,2,3\n")
    with pytest.raises(DatasetLayoutError, match="timestamp,northing,easting"):
        read_oxford(tmp_path)


# ------------------------------------------------------------------------------------------ Boreas
def test_boreas_frames_poses_and_intensity_column(tmp_path):
    fx = write_boreas(tmp_path, n=5)
    ds = read_boreas(tmp_path, conditions={fx.sequences[0]: "snow"})
    db, query = ds.runs
    assert (db.name, db.role, db.condition) == (fx.sequences[0], "database", "snow")
    assert (query.role, query.condition) == ("query", "")
    assert len(db) == 4 and ds.meta["dropped_no_image"][fx.sequences[0]] == 1
    truth = fx.poses[fx.sequences[1]]
    np.testing.assert_allclose(query.poses[:, :3], truth[:4, :3])
    np.testing.assert_allclose(query.poses[:, 3], -truth[:4, 3])  # level vehicle: yaw = −heading
    frame = query[2]
    scan = fx.scans[fx.sequences[1]][2]
    np.testing.assert_array_equal(frame.points, scan[:, :4])  # x, y, z, intensity; not the laser id
    np.testing.assert_array_equal(frame.image, solid_image(2 + 10, height=11, width=17))
    assert frame.timestamp == pytest.approx(fx.scan_stamps[fx.sequences[1]][2] / 1e6)


@pytest.mark.parametrize("p_in_yaml", [False, True])
def test_boreas_calibration_projects_like_p_times_t(tmp_path, p_in_yaml):
    fx = write_boreas(tmp_path, n=3, p_in_yaml=p_in_yaml)
    calib = read_boreas(tmp_path).calib
    assert (calib.intrinsics.width, calib.intrinsics.height) == (17, 11)
    points = np.array([[8.0, 0.3, 0.1], [20.0, -1.0, 0.4]])
    h = (fx.P @ fx.T_camera_lidar @ np.hstack([points, np.ones((2, 1))]).T).T
    uv, _, _ = project_points(points, calib)
    np.testing.assert_allclose(uv, h[:, :2] / h[:, 2:], atol=1e-6)


def test_boreas_errors(tmp_path):
    fx = write_boreas(tmp_path, n=3)
    (tmp_path / fx.sequences[1] / "calib" / "P_camera.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"P_camera\.txt"):
        read_boreas(tmp_path)
    ds = read_boreas(tmp_path, queries=[])
    assert [r.name for r in ds.runs] == [fx.sequences[0]]
    poses = tmp_path / fx.sequences[0] / "applanix" / "lidar_poses.csv"
    poses.write_text(poses.read_text().replace("heading", "yaw"))
    with pytest.raises(DatasetLayoutError, match="heading"):
        read_boreas(tmp_path, queries=[])


def test_sensor_yaw_follows_pyboreas_convention():
    assert sensor_yaw(0.0, 0.0, 0.7) == pytest.approx(-0.7)
    # roll and pitch do not move the x axis's heading for small angles by more than second order
    assert sensor_yaw(0.05, -0.03, 0.7) == pytest.approx(-0.7, abs=5e-3)


def test_nearest_indices_prefers_the_earlier_on_ties():
    index, gap = nearest_indices(np.array([0, 10, 20]), np.array([-5, 5, 14, 16, 30]))
    assert index.tolist() == [0, 0, 1, 2, 2]
    assert gap.tolist() == [5, 5, 4, 4, 10]


# ------------------------------------------------------------------------- layout detection (eval)
def test_open_dataset_detects_each_real_layout(tmp_path):
    from sensordata.registry import open_dataset

    write_kitti(tmp_path / "kitti", n=4, dt=60.0)
    write_oxford(tmp_path / "bench")
    write_boreas(tmp_path / "boreas", n=3)
    kitti = open_dataset(tmp_path / "kitti")
    assert kitti.meta["source"] == "kitti-odometry" and [r.role for r in kitti.runs] == ["database", "query"]
    assert open_dataset(tmp_path / "kitti" / "sequences" / "00").name == "kitti-00"
    assert open_dataset(tmp_path / "bench").meta["source"] == "oxford-pointnetvlad"
    assert open_dataset(tmp_path / "bench" / "oxford").calib is None
    assert open_dataset(tmp_path / "boreas").meta["source"] == "boreas"
