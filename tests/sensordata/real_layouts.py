"""Writers of tiny fixtures in the real dataset layouts (KITTI odometry, Oxford/PointNetVLAD, Boreas).

Each writer returns what it wrote (arrays, transforms) so tests compare the reader against the truth
rather than against a second implementation of the reader.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sensordata.geometry import R_CAM_LIDAR


def write_png(path: Path, image_rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))


def solid_image(index: int, height: int = 12, width: int = 16) -> np.ndarray:
    """A small image whose colour encodes ``index`` (so a test can tell which file a frame got)."""
    image = np.zeros((height, width, 3), dtype=np.uint8)
    image[..., 0] = 10 * index % 256
    image[..., 1] = 255 - index
    image[0, 0] = (255, 0, 0)  # red corner: catches an RGB/BGR swap
    return image


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _line(key: str, matrix: np.ndarray) -> str:
    return key + ": " + " ".join(f"{v:.12e}" for v in np.asarray(matrix).reshape(-1))


# ------------------------------------------------------------------------------------------- KITTI
@dataclass
class KittiFixture:
    root: Path
    P2: np.ndarray  # 3×4
    Tr: np.ndarray  # 3×4 velo → cam0
    lidar_in_cam0: np.ndarray  # LiDAR centre in camera-0 coordinates
    ground_yaw: np.ndarray  # per frame, the yaw the reader must report
    ground_forward_m: np.ndarray  # per frame, camera-0 forward travel (ground x of cam0)
    times: np.ndarray
    scans: list[np.ndarray] = field(default_factory=list)
    images: list[np.ndarray] = field(default_factory=list)


def write_kitti(
    root: Path,
    sequence: str = "00",
    n: int = 6,
    dt: float = 0.5,
    cam2_offset: tuple[float, float, float] = (0.06, -0.0002, 0.004),  # like the real P2: mostly x
) -> KittiFixture:
    """KITTI odometry layout: a car driving forward 2 m a frame and turning 0.1 rad a frame."""
    seq_dir = root / "sequences" / sequence
    fx, fy, cx, cy = 700.0, 710.0, 8.0, 6.0
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    cam2_offset = np.asarray(cam2_offset, dtype=np.float64)
    P2 = np.hstack([K, (K @ cam2_offset)[:, None]])
    P0 = np.hstack([K, np.zeros((3, 1))])
    lidar_in_cam0 = np.array([0.01, -0.08, -0.27])
    R = R_CAM_LIDAR @ rot_z(0.02)  # a slightly yawed mount, so a transposed rotation would be caught
    Tr = np.hstack([R, lidar_in_cam0[:, None]])  # the LiDAR origin maps to its centre in cam0
    lines = [_line("P0", P0), _line("P1", P0), _line("P2", P2), _line("P3", P0), _line("Tr", Tr)]
    seq_dir.mkdir(parents=True, exist_ok=True)
    (seq_dir / "calib.txt").write_text("\n".join(lines) + "\n")

    times = np.arange(n) * dt
    (seq_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    yaws, forwards, pose_rows = [], [], []
    position_ground = np.zeros(3)
    for i in range(n):
        yaw = 0.1 * i
        R_ground_cam0 = rot_z(yaw) @ R_CAM_LIDAR.T  # cam0 axes expressed in the ground frame
        R_world_cam0 = R_CAM_LIDAR @ R_ground_cam0  # world = camera 0 at frame 0
        t_world_cam0 = R_CAM_LIDAR @ position_ground
        pose_rows.append(np.hstack([R_world_cam0, t_world_cam0[:, None]]).reshape(-1))
        yaws.append(yaw)
        forwards.append(position_ground.copy())
        position_ground = position_ground + 2.0 * np.array([np.cos(yaw), np.sin(yaw), 0.0])
    (root / "poses").mkdir(parents=True, exist_ok=True)
    (root / "poses" / f"{sequence}.txt").write_text(
        "".join(" ".join(f"{v:.12e}" for v in row) + "\n" for row in pose_rows)
    )
    fixture = KittiFixture(root, P2, Tr, lidar_in_cam0, np.array(yaws), np.array(forwards), times)
    rng = np.random.default_rng(0)
    for i in range(n):
        scan = rng.normal(size=(40 + i, 4)).astype(np.float32)
        image = solid_image(i)
        (seq_dir / "velodyne").mkdir(parents=True, exist_ok=True)
        scan.tofile(seq_dir / "velodyne" / f"{i:06d}.bin")
        write_png(seq_dir / "image_2" / f"{i:06d}.png", image)
        fixture.scans.append(scan)
        fixture.images.append(image)
    return fixture


# ------------------------------------------------------------------------------------------ Oxford
OXFORD_IN_REGION = (5735712.768124, 620084.402381)  # centre of PointNetVLAD's first test box
OXFORD_OUTSIDE = (5736500.0, 621500.0)


@dataclass
class OxfordFixture:
    root: Path
    runs: list[str]
    stamps: dict[str, list[int]]
    northing: dict[str, list[float]]
    easting: dict[str, list[float]]
    clouds: dict[str, list[np.ndarray]]
    image_stamps: dict[str, list[int]]


def write_oxford(root: Path, images_root: Path | None = None, with_orphan: bool = True) -> OxfordFixture:
    """Two runs in the benchmark_datasets layout: 3 submaps in a test box and 2 outside each.

    Images lie beside the clouds (``<run>/stereo/centre``) or under ``images_root/<run>/stereo/centre``;
    with ``with_orphan`` the last submap's nearest image is 1.5 s away (the reader must drop it).
    """
    runs = ["2014-05-19-13-20-57", "2014-06-24-14-20-41"]
    rng = np.random.default_rng(1)
    fixture = OxfordFixture(root, runs, {}, {}, {}, {}, {})
    for r, run in enumerate(runs):
        run_dir = root / "oxford" / run
        (run_dir / "pointcloud_20m").mkdir(parents=True, exist_ok=True)
        base = 1_400_000_000_000_000 + r * 10_000_000_000
        stamps = [base + k * 2_000_000 for k in range(5)]
        places = [OXFORD_IN_REGION] * 3 + [OXFORD_OUTSIDE] * 2
        north = [p[0] + 10.0 * k for k, p in enumerate(places)]
        east = [p[1] - 5.0 * k for k, p in enumerate(places)]
        rows = ["timestamp,northing,easting"] + [
            f"{t},{n:.6f},{e:.6f}" for t, n, e in zip(stamps, north, east, strict=True)
        ]
        (run_dir / "pointcloud_locations_20m.csv").write_text("\n".join(rows) + "\n")
        clouds = []
        for t in stamps:
            cloud = rng.uniform(-1.0, 1.0, size=(4096, 3))
            cloud.astype("<f8").tofile(run_dir / "pointcloud_20m" / f"{t}.bin")
            clouds.append(cloud)
        image_dir = (images_root / run if images_root else run_dir) / "stereo" / "centre"
        image_stamps = [t + 30_000 * (1 if k % 2 else -1) for k, t in enumerate(stamps)]
        if with_orphan:
            image_stamps[-1] = stamps[-1] + 1_500_000  # the last cloud's nearest image is 1.5 s away
        for k, t in enumerate(image_stamps):
            write_png(image_dir / f"{t}.png", solid_image(k + 10 * r))
        fixture.stamps[run], fixture.northing[run], fixture.easting[run] = stamps, north, east
        fixture.clouds[run], fixture.image_stamps[run] = clouds, image_stamps
    return fixture


# ------------------------------------------------------------------------------------------ Boreas
@dataclass
class BoreasFixture:
    root: Path
    sequences: list[str]
    P: np.ndarray  # 3×4
    T_camera_lidar: np.ndarray
    scans: dict[str, list[np.ndarray]]
    scan_stamps: dict[str, list[int]]
    poses: dict[str, np.ndarray]  # per scan: easting, northing, altitude, heading


def write_boreas(root: Path, n: int = 5, p_in_yaml: bool = False) -> BoreasFixture:
    """Two sequences in the Boreas layout; the last scan of each has no camera frame within 0.1 s."""
    sequences = ["boreas-2021-01-26-10-59", "boreas-2021-08-05-13-34"]
    P = np.array([[650.0, 0.0, 8.5, 0.0], [0.0, 640.0, 5.5, 0.0], [0.0, 0.0, 1.0, 0.0]])
    R = R_CAM_LIDAR @ rot_z(0.05)
    T_camera_lidar = np.eye(4)
    T_camera_lidar[:3, :3] = R
    T_camera_lidar[:3, 3] = [-0.04, -0.81, -0.2]
    rng = np.random.default_rng(2)
    fixture = BoreasFixture(root, sequences, P, T_camera_lidar, {}, {}, {})
    for s, seq in enumerate(sequences):
        seq_dir = root / seq
        for sub in ("lidar", "camera", "applanix", "calib"):
            (seq_dir / sub).mkdir(parents=True, exist_ok=True)
        np.savetxt(seq_dir / "calib" / "T_camera_lidar.txt", T_camera_lidar)
        for other in ("T_applanix_lidar.txt", "T_radar_lidar.txt"):  # pyboreas' Calib reads them too
            np.savetxt(seq_dir / "calib" / other, np.eye(4))
        if p_in_yaml:
            (seq_dir / "calib" / "camera0_intrinsics.yaml").write_text(
                "P: " + str(np.vstack([P, [0, 0, 0, 1]]).tolist()) + "\n"
            )
        else:
            np.savetxt(seq_dir / "calib" / "P_camera.txt", np.vstack([P, [0.0, 0.0, 0.0, 1.0]]))
        base = 1_611_000_000_000_000 + s * 1_000_000_000_000
        stamps = [base + k * 300_000 + 17 for k in range(n)]  # 300 ms apart: gaps are unambiguous
        scans, poses, rows = [], [], []
        header = (
            "GPSTime,easting,northing,altitude,vel_east,vel_north,vel_up,roll,pitch,heading,"
            "angvel_z,angvel_y,angvel_x"
        )
        for k, t in enumerate(stamps):
            scan = rng.normal(size=(30 + k, 6)).astype(np.float32)
            scan[:, 4] = 77.0  # laser id: must not end up as intensity
            scan.tofile(seq_dir / "lidar" / f"{t}.bin")
            scans.append(scan)
            pose = np.array([623000.0 + 3.0 * k + s, 4848000.0 - 2.0 * k, 150.0 + 0.1 * k, 0.3 * k - 0.4])
            poses.append(pose)
            e, nth, alt, heading = pose
            rows.append(f"{t},{e:.6f},{nth:.6f},{alt:.6f},1,0,0,0,0,{heading:.9f},0,0,0")
        # an extra pose row between scans (as 200 Hz-derived files may have); the reader must skip it
        rows.insert(2, f"{stamps[1] + 50_000},0,0,0,0,0,0,0,0,0,0,0,0")
        (seq_dir / "applanix" / "lidar_poses.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
        camera_stamps = [t + 20_000 for t in stamps[:-1]] + [stamps[-1] + 400_000]
        for k, t in enumerate(camera_stamps):
            write_png(seq_dir / "camera" / f"{t}.png", solid_image(k + 10 * s, height=11, width=17))
        fixture.scans[seq], fixture.scan_stamps[seq], fixture.poses[seq] = scans, stamps, np.array(poses)
    return fixture
