"""The real-layout readers against the datasets' own toolkits (pykitti, asrl-pyboreas): the same poses,
timestamps, points, images and calibration from a fixture written in the layout the toolkit documents.

Where our convention differs from the toolkit's on purpose, the test converts the toolkit's answer by
the rule the reader's module doc states (KITTI: the LiDAR pose in a ground frame with LiDAR axes;
Boreas: poses as x, y, z and yaw of the sensor's x axis), so the comparison is exact.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pykitti
from pyboreas.data.calib import Calib
from pyboreas.data.sensors import Camera, Lidar

from sensordata.geometry import R_CAM_LIDAR
from sensordata.readers.boreas import read_boreas
from sensordata.readers.kitti import read_kitti
from tests.sensordata.real_layouts import write_boreas, write_kitti


def test_kitti_reader_matches_pykitti(tmp_path):
    # pykitti applies only the x entry of P2's offset (T2[0, 3] = P2[0, 3] / fx): a fixture whose P2
    # offset is a pure x baseline, as in the odometry calib files, makes both definitions one.
    write_kitti(tmp_path, "00", n=5, cam2_offset=(0.06, 0.0, 0.0))
    toolkit = pykitti.odometry(str(tmp_path), "00")
    dataset = read_kitti(tmp_path, "00", database_seconds=None)
    (run,) = dataset.runs
    assert len(run) == len(toolkit) == 5

    np.testing.assert_array_equal(run.timestamps, [t.total_seconds() for t in toolkit.timestamps])
    k = run.calib.intrinsics
    np.testing.assert_allclose(k.matrix(), toolkit.calib.K_cam2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(run.calib.T_cam_lidar, toolkit.calib.T_cam2_velo, rtol=0, atol=1e-9)

    for i in range(len(run)):
        T_world_velo = toolkit.poses[i] @ toolkit.calib.T_cam0_velo
        position = R_CAM_LIDAR.T @ T_world_velo[:3, 3]  # camera-0 world axes -> ground (x fwd, y left, z up)
        forward = R_CAM_LIDAR.T @ T_world_velo[:3, 0]
        np.testing.assert_allclose(run.poses[i, :3], position, rtol=0, atol=1e-9)
        np.testing.assert_allclose(run.poses[i, 3], np.arctan2(forward[1], forward[0]), rtol=0, atol=1e-12)
        frame = run[i]
        np.testing.assert_array_equal(frame.points, toolkit.get_velo(i))
        np.testing.assert_array_equal(frame.image, np.asarray(toolkit.get_cam2(i)))
        assert (k.width, k.height) == toolkit.get_cam2(i).size


def test_boreas_reader_matches_pyboreas(tmp_path):
    fixture = write_boreas(tmp_path, n=4)
    dataset = read_boreas(tmp_path)
    for run in dataset.runs:
        seq_dir = tmp_path / run.name
        calib = Calib(str(seq_dir / "calib"))
        k = run.calib.intrinsics
        np.testing.assert_allclose(k.matrix(), calib.P0[:3, :3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.calib.T_cam_lidar, calib.T_camera_lidar, rtol=0, atol=1e-12)
        assert len(run) == len(fixture.scan_stamps[run.name]) - 1  # the last scan has no camera frame
        cameras = sorted((seq_dir / "camera").glob("*.png"))
        for i, frame_id in enumerate(run.frame_ids):
            lidar = Lidar(str(seq_dir / "lidar" / f"{frame_id}.bin"))
            lidar.init_pose()  # the applanix/lidar_poses.csv row of this scan, as T_enu_lidar
            assert int(frame_id) == lidar.timestamp_micro  # the same scan, by its µs file name
            # seconds: ours is µs / 1e6, pyboreas' µs * 1e-6, which can differ in the last bit
            np.testing.assert_allclose(run.timestamps[i], lidar.timestamp, rtol=0, atol=1e-6)
            np.testing.assert_allclose(run.poses[i, :3], lidar.pose[:3, 3], rtol=0, atol=1e-9)
            C = lidar.pose[:3, :3]
            np.testing.assert_allclose(run.poses[i, 3], np.arctan2(C[1, 0], C[0, 0]), rtol=0, atol=1e-12)
            frame = run[i]
            points = lidar.load_data()  # N×6 float64, with the scan's time added to the last column
            np.testing.assert_array_equal(frame.points, points[:, :4].astype(np.float32))
            nearest = min(cameras, key=lambda p: abs(Camera(str(p)).timestamp_micro - lidar.timestamp_micro))
            np.testing.assert_array_equal(frame.image, Camera(str(nearest)).load_data())
            assert (k.width, k.height) == (frame.image.shape[1], frame.image.shape[0])


def test_toolkit_fixtures_use_the_documented_file_names(tmp_path):
    """The fixtures hold the files each toolkit opens by name (pykitti: sequences/NN/{calib,times}.txt,
    poses/NN.txt; pyboreas: calib/{P_camera,T_camera_lidar,T_applanix_lidar,T_radar_lidar}.txt)."""
    write_kitti(tmp_path / "kitti", "00", n=2)
    write_boreas(tmp_path / "boreas", n=2)
    kitti = Path(tmp_path / "kitti")
    assert {p.relative_to(kitti).as_posix() for p in kitti.rglob("*.txt")} == {
        "sequences/00/calib.txt",
        "sequences/00/times.txt",
        "poses/00.txt",
    }
    calib_dir = next((tmp_path / "boreas").iterdir()) / "calib"
    assert {p.name for p in calib_dir.iterdir()} == {
        "P_camera.txt",
        "T_camera_lidar.txt",
        "T_applanix_lidar.txt",
        "T_radar_lidar.txt",
    }
