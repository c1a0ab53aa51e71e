"""Reader for the SynthTown on-disk layout (docs/ARCHITECTURE.md), which is also what `prfusion eval` reads.

Only the manifest, calib.json and poses.csv are read up front; images and scans are read when a frame
is asked for, so opening a large dataset is instant.
"""

from __future__ import annotations

import csv
import json
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from sensordata.frame import Dataset, Run
from sensordata.geometry import Calibration
from sensordata.synthtown_layout import (
    CALIB_NAME,
    MANIFEST_NAME,
    POSES_HEADER,
    POSES_NAME,
    image_path,
    points_path,
)


class SynthTownFormatError(ValueError):
    """The directory is not a valid SynthTown dataset; the message says which file is wrong."""


def read_image_rgb(path: Path) -> np.ndarray:
    """PNG/JPEG → H×W×3 uint8 RGB."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path} (missing or not an image)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_points_bin(path: Path) -> np.ndarray:
    """float32 N×4 (x, y, z, intensity) .bin → N×4 float32 array."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing point cloud {path}")
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise SynthTownFormatError(f"{path}: {raw.size} floats is not a multiple of 4 (expected N×4 float32)")
    return raw.reshape(-1, 4).astype(np.float32, copy=False)


def _load_frame(run_dir: Path, frame_ids: list[str], i: int) -> tuple[np.ndarray, np.ndarray]:
    fid = frame_ids[i]
    return read_image_rgb(image_path(run_dir, fid)), read_points_bin(points_path(run_dir, fid))


def read_poses_csv(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """poses.csv → (frame ids, N×4 poses x,y,z,yaw, N timestamps)."""
    path = Path(path)
    if not path.is_file():
        raise SynthTownFormatError(f"missing {path}")
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        expected = POSES_HEADER.split(",")
        if reader.fieldnames is None or [f.strip() for f in reader.fieldnames] != expected:
            raise SynthTownFormatError(f"{path}: header must be {POSES_HEADER!r}, got {reader.fieldnames}")
        ids, poses, stamps = [], [], []
        for line_no, row in enumerate(reader, start=2):
            try:
                frame = row["frame"].strip()
                ids.append(f"{int(frame):06d}" if frame.isdigit() else frame)
                poses.append([float(row[k]) for k in ("x", "y", "z", "yaw")])
                stamps.append(float(row["timestamp"]))
            except (TypeError, ValueError) as exc:
                raise SynthTownFormatError(f"{path}:{line_no}: bad row {row}: {exc}") from exc
    return ids, np.asarray(poses, dtype=np.float64).reshape(-1, 4), np.asarray(stamps, dtype=np.float64)


def read_synthtown(directory: str | Path) -> Dataset:
    """Open a SynthTown dataset directory lazily. ``Dataset.name`` is the directory's basename."""
    directory = Path(directory)
    manifest_file, calib_file = directory / MANIFEST_NAME, directory / CALIB_NAME
    if not manifest_file.is_file():
        raise SynthTownFormatError(f"{directory} is not a SynthTown dataset: {MANIFEST_NAME} is missing")
    if not calib_file.is_file():
        raise SynthTownFormatError(f"{directory}: {CALIB_NAME} is missing")
    try:
        manifest = json.loads(manifest_file.read_text())
        calib = Calibration.from_dict(json.loads(calib_file.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise SynthTownFormatError(f"{directory}: invalid manifest.json or calib.json: {exc}") from exc
    if not isinstance(manifest.get("runs"), list) or not manifest["runs"]:
        raise SynthTownFormatError(f"{manifest_file}: 'runs' must be a non-empty list")

    runs = []
    for entry in manifest["runs"]:
        try:
            name, condition, role = entry["name"], entry["condition"], entry["role"]
        except (KeyError, TypeError) as exc:
            raise SynthTownFormatError(f"{manifest_file}: run entry {entry!r} lacks {exc}") from exc
        if role not in ("database", "query"):
            raise SynthTownFormatError(f"{manifest_file}: run {name}: role {role!r} is not database/query")
        run_dir = directory / name
        if not run_dir.is_dir():
            raise SynthTownFormatError(f"{directory}: manifest lists run {name!r} but {run_dir} is missing")
        ids, poses, stamps = read_poses_csv(run_dir / POSES_NAME)
        runs.append(
            Run(
                name=name,
                condition=condition,
                role=role,
                poses=poses,
                timestamps=stamps,
                loader=partial(_load_frame, run_dir, ids),
                calib=calib,
                frame_ids=ids,
            )
        )
    meta = {k: v for k, v in manifest.items() if k != "positive_threshold_m"}  # incl. the raw run entries
    return Dataset(
        name=directory.resolve().name,
        runs=runs,
        calib=calib,
        positive_threshold_m=float(manifest.get("positive_threshold_m", 25.0)),
        meta=meta,
    )
