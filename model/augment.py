"""Training augmentations, applied to raw frames before the shared preprocessing.

Yaw rotation of the scan also rotates the rig's extrinsics (T' = T R^-1), so every point still
projects onto the same pixel and the calibrated LFM sees consistent geometry.
"""

from __future__ import annotations

import numpy as np

from sensordata.geometry import Calibration, rotation_about_axis


def augment_image(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness / contrast / per-channel gain jitter, and Gaussian noise half of the time."""
    img = image.astype(np.float32)
    mean = img.mean()
    contrast = rng.uniform(0.7, 1.3)
    img = (img - mean) * contrast + mean * rng.uniform(0.6, 1.4)
    img *= rng.uniform(0.9, 1.1, size=3).astype(np.float32)
    if rng.random() < 0.5:
        img += rng.normal(0.0, rng.uniform(2.0, 12.0), size=img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def augment_points(
    points: np.ndarray,
    calib: Calibration | None,
    rng: np.random.Generator,
    max_yaw_rad: float = np.radians(5.0),
    dropout: float = 0.1,
    jitter_m: float = 0.02,
) -> tuple[np.ndarray, Calibration | None]:
    """Random point dropout, xyz jitter and a small yaw rotation (with the rig kept consistent)."""
    pts = np.asarray(points, dtype=np.float32)
    keep = rng.random(len(pts)) >= dropout
    pts = pts[keep].copy()
    pts[:, :3] += rng.normal(0.0, jitter_m, size=(len(pts), 3)).astype(np.float32)
    yaw = rng.uniform(-max_yaw_rad, max_yaw_rad)
    R = rotation_about_axis(np.array([0.0, 0.0, 1.0]), yaw)
    pts[:, :3] = (pts[:, :3].astype(np.float64) @ R.T).astype(np.float32)
    if calib is not None:
        R4 = np.eye(4)
        R4[:3, :3] = R.T
        calib = Calibration(calib.intrinsics, calib.T_cam_lidar @ R4)
    return pts, calib
