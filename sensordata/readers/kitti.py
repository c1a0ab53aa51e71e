"""Reader for the KITTI odometry layout, mapped onto `sensordata.frame.Dataset` / `Run` / `Frame`.

Layout read (the official odometry download, colour + velodyne + calib + poses)::

    ROOT/sequences/NN/image_2/000000.png     left colour camera (image_3 with camera=3)
    ROOT/sequences/NN/velodyne/000000.bin    float32 N×4 (x, y, z, reflectance), LiDAR frame
    ROOT/sequences/NN/calib.txt              lines "P0: …" … "P3: …" (3×4), "Tr: …" (3×4, velo → cam0)
    ROOT/sequences/NN/times.txt              one timestamp (s since the sequence start) per frame
    ROOT/poses/NN.txt  or  ROOT/sequences/NN/poses.txt
                                             one 3×4 row-major camera-0 pose (cam0 → world) per frame

Calibration: intrinsics from P2 (P3), extrinsics T_cam2_velo = [I | K⁻¹ P2[:, 3]] · Tr, i.e. the
rectified cam0 → cam2 baseline offset is applied after Tr (for odometry P2 that offset is almost
exactly (P2[0, 3] / fx, 0, 0)). Tr's rotation is re-orthonormalised (it is printed with 10 digits).

Poses: KITTI's world frame is camera 0 at frame 0 (x right, y down, z forward). We use the *LiDAR*
pose T_w_velo = T_w_cam0 · Tr and express it in a ground frame with LiDAR-style axes at the same origin:
x = forward (cam z), y = left (−cam x), z = up (−cam y); yaw is the heading of the LiDAR's x axis in
that ground plane (radians, counter-clockwise from x). The first camera is assumed level.

Database / query choice: by default one sequence is split by time, the first ``database_seconds``
(170 s, as in the KITTI-00 protocol of MinkLoc3D-style / LCDNet-style evaluations) are the database
run and the rest are the query run; queries with no database frame within the threshold are skipped
by the metrics. With ``database_seconds=None`` the sequence is one database run and every sequence in
``query_sequences`` is a query run (KITTI gives each sequence its own origin, so only do this with
sequences whose poses share a frame).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np

from sensordata.frame import Dataset, Run
from sensordata.geometry import R_CAM_LIDAR, Calibration, Intrinsics
from sensordata.readers.common import (
    DatasetLayoutError,
    first_existing,
    orthonormalize_rotation,
    projection_to_intrinsics,
    read_float_bin,
    require_dir,
    require_file,
    sorted_files,
    xyzi,
)
from sensordata.readers.synthtown import read_image_rgb

LAYOUT = "ROOT/sequences/NN/{image_2,velodyne,calib.txt,times.txt} and ROOT/poses/NN.txt"
KITTI00_DATABASE_SECONDS = 170.0


def parse_calib_txt(path: Path) -> dict[str, np.ndarray]:
    """KITTI ``calib.txt`` → {"P0".."P3", "Tr"} as 3×4 arrays ("Tr_velo_to_cam" is accepted as "Tr")."""
    matrices: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DatasetLayoutError(f"{path}:{line_no}: expected 'KEY: 12 numbers', got {line!r}")
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError as exc:
            raise DatasetLayoutError(f"{path}:{line_no}: {exc}") from exc
        if values.size == 12:
            matrices["Tr" if key.strip() == "Tr_velo_to_cam" else key.strip()] = values.reshape(3, 4)
    return matrices


def velo_to_cam0(calib: dict[str, np.ndarray]) -> np.ndarray:
    """calib.txt's Tr as a 4×4 rigid transform (rotation re-orthonormalised)."""
    if "Tr" not in calib:
        raise DatasetLayoutError(f"calib.txt lacks the 'Tr' (velo → cam0) line (has {sorted(calib)})")
    T = np.eye(4)
    T[:3, :] = calib["Tr"]
    return orthonormalize_rotation(T)


def kitti_calibration(calib: dict[str, np.ndarray], camera: int, width: int, height: int) -> Calibration:
    """The rig of colour camera ``camera`` (2 or 3) and the Velodyne from parsed calib.txt matrices."""
    p_key = f"P{camera}"
    missing = [k for k in (p_key, "Tr") if k not in calib]
    if missing:
        raise DatasetLayoutError(f"calib.txt lacks {missing} (has {sorted(calib)})")
    K, offset = projection_to_intrinsics(calib[p_key])
    T_cam0_velo = velo_to_cam0(calib)
    T_cam_cam0 = np.eye(4)
    T_cam_cam0[:3, 3] = offset
    intrinsics = Intrinsics(
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=width, height=height
    )
    return Calibration(intrinsics=intrinsics, T_cam_lidar=T_cam_cam0 @ T_cam0_velo)


def read_poses_txt(path: Path) -> np.ndarray:
    """KITTI poses file → N×4×4 camera-0 → world transforms."""
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetLayoutError(f"{path}: not a KITTI poses file (12 numbers a line): {exc}") from exc
    if rows.shape[1] != 12:
        raise DatasetLayoutError(f"{path}: {rows.shape[1]} numbers a line, expected 12 (3×4 row-major)")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = rows.reshape(-1, 3, 4)
    return T


def planar_lidar_poses(T_world_cam0: np.ndarray, T_cam0_velo: np.ndarray) -> np.ndarray:
    """Camera-0 poses → N×4 (x, y, z, yaw) of the LiDAR in the ground frame described in the module doc."""
    T_world_velo = T_world_cam0 @ T_cam0_velo
    R_ground_cam = R_CAM_LIDAR.T  # camera axes → LiDAR-style (x fwd, y left, z up) axes
    position = T_world_velo[:, :3, 3] @ R_ground_cam.T
    forward = T_world_velo[:, :3, 0] @ R_ground_cam.T
    yaw = np.arctan2(forward[:, 1], forward[:, 0])
    return np.column_stack([position, yaw])


def _load_frame(image_files: list[Path], scan_files: list[Path], i: int) -> tuple[np.ndarray, np.ndarray]:
    scan = read_float_bin(scan_files[i], 4, "float32", "KITTI velodyne")
    return read_image_rgb(image_files[i]), xyzi(scan, scan[:, 3])


class _Sequence:
    """One KITTI sequence's files, calibration and planar poses (nothing decoded but one image size)."""

    def __init__(self, root: Path, sequence: str, camera: int) -> None:
        self.name = sequence
        seq_dir = require_dir(root / "sequences" / sequence, f"KITTI sequence {sequence}", LAYOUT)
        image_dir = require_dir(seq_dir / f"image_{camera}", f"KITTI sequence {sequence}", LAYOUT)
        scan_dir = require_dir(seq_dir / "velodyne", f"KITTI sequence {sequence}", LAYOUT)
        self.image_files = sorted_files(image_dir, (".png", ".jpg", ".jpeg"))
        self.scan_files = sorted_files(scan_dir, (".bin",))
        times_file = require_file(seq_dir / "times.txt", f"KITTI sequence {sequence}", LAYOUT)
        calib_file = require_file(seq_dir / "calib.txt", f"KITTI sequence {sequence}", LAYOUT)
        poses_file = first_existing([root / "poses" / f"{sequence}.txt", seq_dir / "poses.txt"])
        if poses_file is None:
            raise FileNotFoundError(
                f"KITTI sequence {sequence}: no ground-truth poses at {root / 'poses' / f'{sequence}.txt'} "
                f"or {seq_dir / 'poses.txt'} (place recognition needs poses; sequences 11-21 have none)"
            )
        self.times = np.loadtxt(times_file, dtype=np.float64, ndmin=1).reshape(-1)
        T_world_cam0 = read_poses_txt(poses_file)
        counts = {
            "images": len(self.image_files),
            "scans": len(self.scan_files),
            "times": len(self.times),
            "poses": len(T_world_cam0),
        }
        if len(set(counts.values())) != 1 or counts["images"] == 0:
            raise DatasetLayoutError(f"KITTI sequence {sequence} at {seq_dir}: frame counts differ {counts}")
        for image_file, scan_file in zip(self.image_files, self.scan_files, strict=True):
            if image_file.stem != scan_file.stem:
                raise DatasetLayoutError(f"KITTI {sequence}: image {image_file} pairs with scan {scan_file}")
        height, width = read_image_rgb(self.image_files[0]).shape[:2]
        matrices = parse_calib_txt(calib_file)
        self.calib = kitti_calibration(matrices, camera, width, height)
        self.poses = planar_lidar_poses(T_world_cam0, velo_to_cam0(matrices))

    def run(self, name: str, role: str, indices: np.ndarray, condition: str) -> Run:
        """A lazily loaded run over the frames ``indices`` of this sequence."""
        images = [self.image_files[i] for i in indices]
        scans = [self.scan_files[i] for i in indices]
        return Run(
            name=name,
            condition=condition,
            role=role,
            poses=self.poses[indices],
            timestamps=self.times[indices],
            loader=partial(_load_frame, images, scans),
            calib=self.calib,
            frame_ids=[f.stem for f in images],
        )


def read_kitti(
    root: str | Path,
    sequence: str = "00",
    *,
    database_seconds: float | None = KITTI00_DATABASE_SECONDS,
    query_sequences: tuple[str, ...] | list[str] = (),
    camera: int = 2,
    stride: int = 1,
    condition: str = "",
    positive_threshold_m: float = 25.0,
) -> Dataset:
    """Open KITTI odometry ``sequence`` under ``root`` lazily as a Dataset (see the module doc).

    ``database_seconds``: split the sequence by time into ``NN-database`` (t < the limit) and
    ``NN-query`` runs; None makes the whole sequence the database and each of ``query_sequences``
    a query run. ``stride`` keeps every stride-th frame. ``condition`` labels every run.
    """
    root = Path(root)
    if camera not in (2, 3):
        raise ValueError(f"camera must be 2 (left colour) or 3 (right colour), got {camera}")
    if stride < 1:
        raise ValueError(f"stride must be ≥ 1, got {stride}")
    sequence = _sequence_name(sequence)
    base = _Sequence(root, sequence, camera)
    kept = np.arange(0, len(base.times), stride)
    runs: list[Run] = []
    if database_seconds is not None:
        if query_sequences:
            raise ValueError("give either database_seconds (time split) or query_sequences, not both")
        is_database = base.times[kept] < database_seconds
        if not is_database.any() or is_database.all():
            raise ValueError(
                f"KITTI {sequence}: database_seconds={database_seconds} leaves an empty database or query "
                f"run (the sequence spans {base.times[0]:.1f}–{base.times[-1]:.1f} s)"
            )
        runs.append(base.run(f"{sequence}-database", "database", kept[is_database], condition))
        runs.append(base.run(f"{sequence}-query", "query", kept[~is_database], condition))
    else:
        runs.append(base.run(f"{sequence}-database", "database", kept, condition))
        for other_name in query_sequences:
            other = _Sequence(root, _sequence_name(other_name), camera)
            other_kept = np.arange(0, len(other.times), stride)
            runs.append(other.run(f"{other.name}-query", "query", other_kept, condition))
    return Dataset(
        name=f"kitti-{sequence}",
        runs=runs,
        calib=base.calib,
        positive_threshold_m=positive_threshold_m,
        meta={"source": "kitti-odometry", "root": str(root), "camera": camera, "stride": stride},
    )


def _sequence_name(sequence: str | int) -> str:
    """KITTI names sequences with two digits ("0" or 0 → "00")."""
    text = str(sequence)
    return f"{int(text):02d}" if text.isdigit() else text
