"""Reader for the Boreas layout (one folder per sequence, as `aws s3 sync s3://boreas` writes it).

Layout read (checked against utiasASRL/pyboreas and its DATA_REFERENCE.md)::

    ROOT/<seq>/lidar/<timestamp>.bin          float32 N×6 (x, y, z, intensity, laser id, time); we keep
                                              x, y, z, intensity
    ROOT/<seq>/camera/<timestamp>.png         rectified images
    ROOT/<seq>/applanix/lidar_poses.csv       one row per scan: GPSTime,easting,northing,altitude,
                                              vel_east,vel_north,vel_up,roll,pitch,heading,angvel_z,…
    ROOT/<seq>/calib/T_camera_lidar.txt       4×4, LiDAR → camera
    ROOT/<seq>/calib/P_camera.txt             rectified projection (3×4 or 4×4), or, when it is absent,
    ROOT/<seq>/calib/camera0_intrinsics.yaml  a ``P`` / ``projection_matrix`` entry (3×4 or 4×4, nested
                                              or ROS ``{data: [...]}``) or MATLAB's focal_length /
                                              principal_points / image_size

Timestamps are microseconds (file names and GPSTime); ``Frame.timestamp`` is seconds. One frame per
LiDAR scan: its pose is the lidar_poses.csv row with the same GPSTime (nearest within 10 ms), its image
the camera frame nearest in time (scans without an image within ``max_image_gap_s`` are left out and
counted in ``meta["dropped_no_image"]``).

Pose: x = easting, y = northing, z = altitude (metres). Yaw is the ENU yaw of the LiDAR's x axis,
from pyboreas' convention C_enu_lidar = roll(r)·pitch(p)·yaw(heading) with its passive elementary
rotations, which is −heading for a level vehicle. Assumption, checked on pyboreas' demo poses: the
velocity columns show the Boreas LiDAR's x axis is mounted about 45° from the direction of travel
(T_applanix_lidar), so yaw is the sensor's yaw, not the direction of travel.
The intrinsics' image size is that of the sequence's first image as stored.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from sensordata.frame import Dataset, Run
from sensordata.geometry import Calibration, Intrinsics
from sensordata.readers.common import (
    DatasetLayoutError,
    integer_stems,
    nearest_indices,
    orthonormalize_rotation,
    projection_to_intrinsics,
    read_float_bin,
    read_matrix_txt,
    require_dir,
    require_file,
    sorted_files,
    xyzi,
)
from sensordata.readers.synthtown import read_image_rgb

LAYOUT = (
    "ROOT/<seq>/{lidar/*.bin, camera/*.png, applanix/lidar_poses.csv, calib/T_camera_lidar.txt, "
    "calib/P_camera.txt}"
)
MICROSECONDS = 1e6
POSE_MATCH_TOLERANCE_US = 10_000
POSE_COLUMNS = ("GPSTime", "easting", "northing", "altitude", "roll", "pitch", "heading")


def _roll(r: float) -> np.ndarray:
    c, s = np.cos(r), np.sin(r)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def _pitch(p: float) -> np.ndarray:
    c, s = np.cos(p), np.sin(p)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _yaw(y: float) -> np.ndarray:
    c, s = np.cos(y), np.sin(y)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def sensor_yaw(roll: float, pitch: float, heading: float) -> float:
    """ENU yaw of the sensor's x axis from a Boreas pose row's roll, pitch, heading (radians)."""
    C_enu_sensor = _roll(roll) @ _pitch(pitch) @ _yaw(heading)
    return float(np.arctan2(C_enu_sensor[1, 0], C_enu_sensor[0, 0]))


def read_poses_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``applanix/<sensor>_poses.csv`` → (int64 GPSTime µs, N×4 x, y, z, yaw)."""
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        fields = [f.strip() for f in reader.fieldnames or []]
        missing = [c for c in POSE_COLUMNS if c not in fields]
        if missing:
            raise DatasetLayoutError(f"{path}: header lacks {missing}; got {fields}")
        stamps, poses = [], []
        for line_no, row in enumerate(reader, start=2):
            row = {k.strip(): v for k, v in row.items() if k is not None}
            try:
                values = {c: float(row[c]) for c in POSE_COLUMNS}
                stamp = row["GPSTime"].strip()
                stamps.append(int(stamp) if stamp.isdigit() else round(float(stamp)))
            except (TypeError, ValueError) as exc:
                raise DatasetLayoutError(f"{path}:{line_no}: bad row: {exc}") from exc
            yaw = sensor_yaw(values["roll"], values["pitch"], values["heading"])
            poses.append([values["easting"], values["northing"], values["altitude"], yaw])
    return np.array(stamps, dtype=np.int64), np.array(poses, dtype=np.float64).reshape(-1, 4)


def _yaml_projection(data: dict) -> np.ndarray | None:
    for key in ("P", "projection_matrix", "P_camera"):
        if key in data:
            value = data[key]
            values = np.asarray(value["data"] if isinstance(value, dict) else value, dtype=np.float64)
            return values.reshape(-1, 4)[:3]
    if "focal_length" in data and "principal_points" in data:
        (fx, fy), (cx, cy) = data["focal_length"], data["principal_points"]
        return np.array([[fx, 0.0, cx, 0.0], [0.0, fy, cy, 0.0], [0.0, 0.0, 1.0, 0.0]], dtype=np.float64)
    return None


def _read_yaml(path: Path) -> dict:
    import yaml  # PyYAML ships in requirements.lock; imported here so other readers do not need it

    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DatasetLayoutError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetLayoutError(f"{path}: expected a YAML mapping, got {type(data).__name__}")
    return data


def boreas_calibration(calib_dir: Path, first_image: Path) -> Calibration:
    """The sequence's rig from ``calib/`` (see the module doc for which files are accepted)."""
    what = f"Boreas calibration {calib_dir}"
    T_camera_lidar = read_matrix_txt(
        require_file(calib_dir / "T_camera_lidar.txt", what, LAYOUT), (4, 4), what
    )
    yaml_file = calib_dir / "camera0_intrinsics.yaml"
    yaml_data = _read_yaml(yaml_file) if yaml_file.is_file() else {}
    if (calib_dir / "P_camera.txt").is_file():
        P = read_matrix_txt(calib_dir / "P_camera.txt", (3, 4), what)
    else:
        P = _yaml_projection(yaml_data)
        if P is None:
            raise FileNotFoundError(
                f"{what}: no P_camera.txt and no projection (P / projection_matrix / focal_length + "
                f"principal_points) in {yaml_file}"
            )
    K, offset = projection_to_intrinsics(P)
    height, width = read_image_rgb(first_image).shape[:2]  # the images as stored (rectified)
    T_rect = np.eye(4)
    T_rect[:3, 3] = offset
    intrinsics = Intrinsics(
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=width, height=height
    )
    return Calibration(intrinsics=intrinsics, T_cam_lidar=T_rect @ orthonormalize_rotation(T_camera_lidar))


def _load_frame(images: list[Path], scans: list[Path], i: int) -> tuple[np.ndarray, np.ndarray]:
    scan = read_float_bin(scans[i], 6, "float32", "Boreas lidar")
    return read_image_rgb(images[i]), xyzi(scan, scan[:, 3])


def read_boreas_sequence(
    root: Path, sequence: str, role: str, condition: str, max_image_gap_s: float, stride: int
) -> tuple[Run, int]:
    """One sequence as a lazily loaded Run, and how many scans were left out for want of an image."""
    seq_dir = require_dir(root / sequence, f"Boreas sequence {sequence}", LAYOUT)
    what = f"Boreas sequence {sequence}"
    scans = sorted_files(require_dir(seq_dir / "lidar", what, LAYOUT), (".bin",))
    images = sorted_files(require_dir(seq_dir / "camera", what, LAYOUT), (".png", ".jpg", ".jpeg"))
    if not scans or not images:
        raise DatasetLayoutError(
            f"{what}: {len(scans)} lidar scans and {len(images)} camera images in {seq_dir}"
        )
    scan_stamps = integer_stems(scans, f"{what} lidar")
    image_stamps = integer_stems(images, f"{what} camera")
    scan_order, image_order = np.argsort(scan_stamps, kind="stable"), np.argsort(image_stamps, kind="stable")
    scans, scan_stamps = [scans[i] for i in scan_order], scan_stamps[scan_order]
    images, image_stamps = [images[i] for i in image_order], image_stamps[image_order]

    pose_file = require_file(seq_dir / "applanix" / "lidar_poses.csv", what, LAYOUT)
    pose_stamps, poses = read_poses_csv(pose_file)
    pose_order = np.argsort(pose_stamps, kind="stable")
    pose_index, pose_gap = nearest_indices(pose_stamps[pose_order], scan_stamps)
    if np.any(pose_gap > POSE_MATCH_TOLERANCE_US):
        worst = int(np.argmax(pose_gap))
        raise DatasetLayoutError(
            f"{what}: scan {scans[worst].name} has no row in {pose_file} within "
            f"{POSE_MATCH_TOLERANCE_US / 1000:.0f} ms (nearest is {pose_gap[worst] / 1000:.1f} ms away)"
        )
    image_index, image_gap = nearest_indices(image_stamps, scan_stamps)
    keep = np.zeros(len(scans), dtype=bool)
    keep[::stride] = True
    matched = image_gap <= max_image_gap_s * MICROSECONDS
    dropped = int(np.count_nonzero(keep & ~matched))
    index = np.flatnonzero(keep & matched)
    if len(index) == 0:
        raise DatasetLayoutError(f"{what}: no lidar scan has a camera image within {max_image_gap_s} s")
    run = Run(
        name=sequence,
        condition=condition,
        role=role,
        poses=poses[pose_order[pose_index[index]]],
        timestamps=scan_stamps[index] / MICROSECONDS,
        loader=partial(_load_frame, [images[image_index[i]] for i in index], [scans[i] for i in index]),
        calib=boreas_calibration(require_dir(seq_dir / "calib", what, LAYOUT), images[0]),
        frame_ids=[str(scan_stamps[i]) for i in index],
    )
    return run, dropped


def read_boreas(
    root: str | Path,
    *,
    database: str | None = None,
    queries: Sequence[str] | None = None,
    conditions: Mapping[str, str] | None = None,
    max_image_gap_s: float = 0.1,
    stride: int = 1,
    positive_threshold_m: float = 25.0,
) -> Dataset:
    """Open Boreas sequences under ``root`` lazily as a Dataset (see the module doc).

    ``database`` names the database sequence (default: the first sequence folder by name) and
    ``queries`` the query sequences (default: all the others). ``conditions`` maps sequence names to
    condition labels (e.g. ``{"boreas-2021-01-26-10-59": "snow"}``) for per-condition recall; Boreas
    itself does not label them in its files. ``stride`` keeps every stride-th scan.
    """
    root = Path(root)
    if stride < 1:
        raise ValueError(f"stride must be ≥ 1, got {stride}")
    require_dir(root, "Boreas root", LAYOUT)
    found = sorted(p.name for p in root.iterdir() if (p / "lidar").is_dir())
    if not found:
        raise FileNotFoundError(f"Boreas: no sequence folder with a lidar/ subfolder under {root} ({LAYOUT})")
    database = database or found[0]
    queries = [s for s in found if s != database] if queries is None else list(queries)
    if database in queries:
        raise ValueError(f"sequence {database} cannot be both the database and a query")
    conditions = dict(conditions or {})
    runs, dropped = [], {}
    for name, role in [(database, "database")] + [(q, "query") for q in queries]:
        run, dropped[name] = read_boreas_sequence(
            root, name, role, conditions.get(name, ""), max_image_gap_s, stride
        )
        runs.append(run)
    return Dataset(
        name="boreas",
        runs=runs,
        calib=runs[0].calib,
        positive_threshold_m=positive_threshold_m,
        meta={"source": "boreas", "root": str(root), "stride": stride, "dropped_no_image": dropped},
    )
