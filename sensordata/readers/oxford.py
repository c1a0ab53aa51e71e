"""Reader for Oxford RobotCar as prepared for PointNetVLAD / MinkLoc++ (the "benchmark_datasets" layout).

Layout read::

    ROOT/oxford/<run>/pointcloud_20m/<timestamp>.bin        float64 4096×3, normalised to [−1, 1]
    ROOT/oxford/<run>/pointcloud_locations_20m.csv          header timestamp,northing,easting
    images, matched to each cloud by nearest timestamp, from the first folder that exists of
      IMAGES/<run>/stereo/centre/<timestamp>.png|jpg        (``images=IMAGES``, the MinkLoc++ layout)
      IMAGES/<run>/<timestamp>.png|jpg
      ROOT/oxford/<run>/stereo/centre/<timestamp>.png|jpg   (images stored beside the clouds)

``ROOT`` may also be the ``oxford`` folder itself. Timestamps are RobotCar's microseconds since the
epoch (``Frame.timestamp`` is in seconds). Positions: x = easting, y = northing (metres, UTM); the
prepared data has no heading, so yaw is 0, and no altitude, so z is 0.

The clouds are *not* metric LiDAR scans: PointNetVLAD removed the ground, down-sampled each 20 m
submap to 4096 points and normalised it to [−1, 1] (``point_scale`` rescales them), and they are
accumulated over many 2-D LiDAR sweeps, so there is no camera–LiDAR calibration: ``Calibration`` is
None (PRFusion without local fusion only) and the intensity column is 0.

Protocol (PointNetVLAD ``generate_test_sets``): the database of a run is all its submaps, its queries
are the submaps inside the four 150 m test regions (``test_regions_only=True``). The benchmark evaluates
every run against every other; one Dataset here holds ``database_run`` (default: the first run by name)
and the query runs (default: all the others); build one Dataset per database run for the full matrix.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from functools import partial
from pathlib import Path

import numpy as np

from sensordata.frame import Dataset, Run
from sensordata.readers.common import (
    DatasetLayoutError,
    integer_stems,
    nearest_indices,
    read_float_bin,
    require_dir,
    require_file,
    sorted_files,
    xyzi,
)
from sensordata.readers.synthtown import read_image_rgb

LAYOUT = "ROOT/oxford/<run>/pointcloud_20m/<timestamp>.bin + ROOT/oxford/<run>/pointcloud_locations_20m.csv"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MICROSECONDS = 1e6

# PointNetVLAD's Oxford test regions: (northing, easting) centres, ±150 m boxes (generate_test_sets.py).
TEST_REGION_CENTRES = np.array(
    [
        [5735712.768124, 620084.402381],
        [5735611.299219, 620540.270327],
        [5735237.358209, 620543.094379],
        [5734749.303802, 619932.693364],
    ]
)
TEST_REGION_HALF_WIDTH_M = 150.0


def in_test_regions(northing: np.ndarray, easting: np.ndarray) -> np.ndarray:
    """True where a submap lies strictly inside one of PointNetVLAD's Oxford test boxes."""
    north = np.asarray(northing, dtype=np.float64)[:, None]
    east = np.asarray(easting, dtype=np.float64)[:, None]
    inside = (np.abs(north - TEST_REGION_CENTRES[:, 0]) < TEST_REGION_HALF_WIDTH_M) & (
        np.abs(east - TEST_REGION_CENTRES[:, 1]) < TEST_REGION_HALF_WIDTH_M
    )
    return inside.any(axis=1)


def read_locations_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pointcloud_locations_*.csv`` → (int64 timestamps µs, northing, easting)."""
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        fields = [f.strip() for f in reader.fieldnames or []]
        if not {"timestamp", "northing", "easting"} <= set(fields):
            raise DatasetLayoutError(f"{path}: header must contain timestamp,northing,easting; got {fields}")
        stamps, north, east = [], [], []
        for line_no, row in enumerate(reader, start=2):
            row = {k.strip(): v for k, v in row.items() if k is not None}
            try:
                stamps.append(int(float(row["timestamp"])))
                north.append(float(row["northing"]))
                east.append(float(row["easting"]))
            except (TypeError, ValueError) as exc:
                raise DatasetLayoutError(f"{path}:{line_no}: bad row {row}: {exc}") from exc
    return np.array(stamps, dtype=np.int64), np.array(north), np.array(east)


def _oxford_dir(root: Path) -> Path:
    """ROOT/oxford, or ROOT itself when it already is the folder of runs."""
    if (root / "oxford").is_dir():
        return root / "oxford"
    if root.is_dir() and any(any(p.glob("pointcloud_locations_*.csv")) for p in root.iterdir() if p.is_dir()):
        return root
    raise FileNotFoundError(f"Oxford: no run folders under {root / 'oxford'} or {root} (expected {LAYOUT})")


def _image_dir(run: str, run_dir: Path, images: Path | None) -> Path | None:
    candidates = [run_dir / "stereo" / "centre"]
    if images is not None:
        candidates = [images / run / "stereo" / "centre", images / run]
    for candidate in candidates:
        if candidate.is_dir() and sorted_files(candidate, IMAGE_SUFFIXES):
            return candidate
    return None


def _load_frame(
    clouds: list[Path], images: list[Path] | None, point_scale: float, i: int
) -> tuple[np.ndarray, np.ndarray]:
    cloud = read_float_bin(clouds[i], 3, "float64", "Oxford pointcloud_20m") * point_scale
    image = read_image_rgb(images[i]) if images is not None else np.zeros((8, 8, 3), dtype=np.uint8)
    return image, xyzi(cloud)


def _read_run(
    oxford: Path,
    run: str,
    role: str,
    *,
    submaps: str,
    images: Path | None,
    require_images: bool,
    max_image_gap_s: float,
    test_regions_only: bool,
    point_scale: float,
    condition: str,
    dropped: dict[str, int],
) -> Run:
    run_dir = require_dir(oxford / run, f"Oxford run {run}", LAYOUT)
    csv_file = require_file(run_dir / f"pointcloud_locations_{submaps}.csv", f"Oxford run {run}", LAYOUT)
    cloud_dir = require_dir(run_dir / f"pointcloud_{submaps}", f"Oxford run {run}", LAYOUT)
    stamps, northing, easting = read_locations_csv(csv_file)
    keep = np.ones(len(stamps), dtype=bool)
    if test_regions_only and role == "query":
        keep &= in_test_regions(northing, easting)
    clouds = [cloud_dir / f"{t}.bin" for t in stamps]
    for cloud in clouds:
        require_file(cloud, f"Oxford run {run} (listed in {csv_file.name})", LAYOUT)

    image_files: list[Path] | None = None
    image_dir = _image_dir(run, run_dir, images)
    if image_dir is None:
        if require_images:
            where = f"{images}/{run}/stereo/centre or {images}/{run}" if images else run_dir / "stereo/centre"
            raise FileNotFoundError(
                f"Oxford run {run}: no images in {where}; pass images=<MinkLoc++ image root> "
                "or require_images=False for LiDAR-only use (blank 8×8 images)"
            )
    else:
        candidates = sorted_files(image_dir, IMAGE_SUFFIXES)
        image_stamps = integer_stems(candidates, f"Oxford images {image_dir}")
        order = np.argsort(image_stamps, kind="stable")
        nearest, gap = nearest_indices(image_stamps[order], stamps)
        matched = gap <= max_image_gap_s * MICROSECONDS
        dropped[run] = int(np.count_nonzero(keep & ~matched))
        keep &= matched
        image_files = [candidates[order[j]] for j in nearest]

    index = np.flatnonzero(keep)
    if len(index) == 0:
        raise DatasetLayoutError(f"Oxford run {run}: no submaps left after the test-region / image filters")
    poses = np.column_stack([easting[index], northing[index], np.zeros(len(index)), np.zeros(len(index))])
    kept_images = [image_files[i] for i in index] if image_files is not None else None
    return Run(
        name=run,
        condition=condition,
        role=role,
        poses=poses,
        timestamps=stamps[index] / MICROSECONDS,
        loader=partial(_load_frame, [clouds[i] for i in index], kept_images, point_scale),
        calib=None,
        frame_ids=[str(stamps[i]) for i in index],
    )


def read_oxford(
    root: str | Path,
    *,
    database_run: str | None = None,
    query_runs: Sequence[str] | None = None,
    images: str | Path | None = None,
    submaps: str = "20m",
    test_regions_only: bool = True,
    require_images: bool = True,
    max_image_gap_s: float = 1.0,
    point_scale: float = 1.0,
    conditions: Mapping[str, str] | None = None,
    positive_threshold_m: float = 25.0,
) -> Dataset:
    """Open the PointNetVLAD Oxford benchmark under ``root`` lazily (see the module doc).

    ``submaps`` picks ``pointcloud_<submaps>`` / ``pointcloud_locations_<submaps>.csv`` (``"20m"`` for
    evaluation, ``"20m_10overlap"`` for training). A cloud whose nearest image is more than
    ``max_image_gap_s`` away is left out (counted in ``meta["dropped_no_image"]``). ``conditions``
    labels runs by name (RobotCar runs carry no condition labels of their own).
    """
    oxford = _oxford_dir(Path(root))
    all_runs = sorted(
        p.name for p in oxford.iterdir() if (p / f"pointcloud_locations_{submaps}.csv").is_file()
    )
    if not all_runs:
        raise FileNotFoundError(f"Oxford: no run under {oxford} has pointcloud_locations_{submaps}.csv")
    database_run = database_run or all_runs[0]
    if query_runs is None:
        query_runs = [r for r in all_runs if r != database_run]
    if database_run in query_runs:
        raise ValueError(f"run {database_run} cannot be both the database and a query run")
    conditions = dict(conditions or {})
    dropped: dict[str, int] = {}
    options = {
        "submaps": submaps,
        "images": Path(images) if images is not None else None,
        "require_images": require_images,
        "max_image_gap_s": max_image_gap_s,
        "test_regions_only": test_regions_only,
        "point_scale": point_scale,
        "dropped": dropped,
    }
    runs = [
        _read_run(oxford, database_run, "database", condition=conditions.get(database_run, ""), **options)
    ]
    for name in query_runs:
        runs.append(_read_run(oxford, name, "query", condition=conditions.get(name, ""), **options))
    return Dataset(
        name="oxford",
        runs=runs,
        calib=None,
        positive_threshold_m=positive_threshold_m,
        meta={
            "source": "oxford-pointnetvlad",
            "root": str(oxford),
            "normalised_points": True,
            "point_scale": point_scale,
            "dropped_no_image": dropped,
        },
    )
