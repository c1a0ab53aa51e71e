"""The SynthTown on-disk layout (docs/ARCHITECTURE.md): paths, and byte-stable writers for each file.

Everything that writes a dataset goes through here so the reader and the generator cannot drift apart,
and so the same arrays always give the same bytes (fixed PNG compression, fixed float formatting).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from sensordata.geometry import Calibration

# Bump whenever a change of synth/ alters rendered bytes: it is written into every manifest, and caches
# of renders (model/data.py) are keyed by it. It lives here, with the layout, so that a reader of the
# data can check it without importing the generator.
GENERATOR_VERSION = "synthtown-2"
MANIFEST_NAME = "manifest.json"
CALIB_NAME = "calib.json"
POSES_NAME = "poses.csv"
IMAGES_DIR = "images"
POINTS_DIR = "points"
POSES_HEADER = "frame,x,y,z,yaw,timestamp"
# Fixed PNG settings, so the same image always gives the same bytes. Level 1 + run-length strategy
# encodes faster than the default and, on these noisy renders, smaller.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def frame_id(index: int) -> str:
    """File stem of frame ``index`` (000000, 000001, ...)."""
    return f"{index:06d}"


def image_path(run_dir: Path, frame: str) -> Path:
    return Path(run_dir) / IMAGES_DIR / f"{frame}.png"


def points_path(run_dir: Path, frame: str) -> Path:
    return Path(run_dir) / POINTS_DIR / f"{frame}.bin"


def encode_png(image_rgb: np.ndarray) -> bytes:
    """RGB uint8 H×W×3 → PNG bytes (deterministic)."""
    image_rgb = np.asarray(image_rgb)
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"image must be H×W×3 uint8 RGB, got {image_rgb.dtype} {image_rgb.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), PNG_PARAMS)
    if not ok:
        raise RuntimeError("OpenCV failed to encode a PNG")
    return buf.tobytes()


def write_frame(run_dir: Path, index: int, image: np.ndarray, points: np.ndarray) -> None:
    """Write one frame's image (PNG, RGB) and scan (float32 N×4 .bin) under ``run_dir``."""
    run_dir = Path(run_dir)
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be N×4 (x, y, z, intensity), got shape {points.shape}")
    fid = frame_id(index)
    img_file, pts_file = image_path(run_dir, fid), points_path(run_dir, fid)
    img_file.parent.mkdir(parents=True, exist_ok=True)
    pts_file.parent.mkdir(parents=True, exist_ok=True)
    img_file.write_bytes(encode_png(image))
    pts_file.write_bytes(np.ascontiguousarray(points, dtype="<f4").tobytes())


def write_poses(run_dir: Path, poses: np.ndarray, timestamps: np.ndarray) -> None:
    """Write ``poses.csv`` (frame,x,y,z,yaw,timestamp; metres, radians, seconds)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(poses) != len(timestamps):
        raise ValueError(f"{len(poses)} poses but {len(timestamps)} timestamps")
    lines = [POSES_HEADER]
    for i, ((x, y, z, yaw), t) in enumerate(zip(poses, timestamps, strict=True)):
        lines.append(f"{frame_id(i)},{x:.6f},{y:.6f},{z:.6f},{yaw:.6f},{t:.6f}")
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    (Path(run_dir) / POSES_NAME).write_text("\n".join(lines) + "\n")


def write_calib(directory: Path, calib: Calibration) -> None:
    Path(directory).mkdir(parents=True, exist_ok=True)
    (Path(directory) / CALIB_NAME).write_text(json.dumps(calib.to_dict(), indent=2) + "\n")


def write_manifest(
    directory: Path,
    town_seed: int,
    runs: list[dict],
    positive_threshold_m: float = 25.0,
    extra: dict | None = None,
) -> None:
    """Write ``manifest.json``; ``runs`` are ``{"name", "condition", "role"}`` dicts (extra keys kept)."""
    for run in runs:
        missing = {"name", "condition", "role"} - set(run)
        if missing:
            raise ValueError(f"manifest run {run} lacks {sorted(missing)}")
        if run["role"] not in ("database", "query"):
            raise ValueError(f"run {run['name']}: role must be 'database' or 'query', got {run['role']!r}")
    manifest = {"town_seed": int(town_seed), "positive_threshold_m": positive_threshold_m, "runs": runs}
    manifest.update(extra or {})
    Path(directory).mkdir(parents=True, exist_ok=True)
    (Path(directory) / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2) + "\n")
