"""Training augmentations, applied to raw frames before the shared preprocessing.

Yaw rotation of the scan also rotates the rig's extrinsics (T' = T R^-1), so every point still
projects onto the same pixel and the calibrated LFM sees consistent geometry.
"""

from __future__ import annotations

import cv2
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


def darken_image(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Dusk or night: a gamma of 1.3-2.5 and a gain of 0.2-0.7 crush the shadows, then the sensor noise a
    dark exposure brings (σ 2-8 grey levels)."""
    img = image.astype(np.float32) / 255.0
    img = np.power(img, rng.uniform(1.3, 2.5)) * rng.uniform(0.2, 0.7)
    img = img * 255.0 + rng.normal(0.0, rng.uniform(2.0, 8.0), size=img.shape).astype(np.float32)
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


# Sensor degradations used as training augmentation (issue 20). The parameters are this file's own, drawn
# per frame, and deliberately not those of any evaluation tier: a model trained on them should hold up
# under degradations it has not seen exactly.
POINT_DEGRADATIONS = ("beams", "range", "sector", "drop")
IMAGE_DEGRADATIONS = ("dark", "blur", "blotch")


def degrade_points(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A cheaper or obstructed LiDAR: one to four of fewer beams (every 2nd-4th elevation band kept), a
    shorter range (12-40 m), an occluded azimuth sector (30-140 deg) and random point loss (30-80 %)."""
    pts = np.asarray(points, dtype=np.float32)
    chosen = [name for name in POINT_DEGRADATIONS if rng.random() < 0.5]
    if not chosen:
        chosen = [POINT_DEGRADATIONS[int(rng.integers(len(POINT_DEGRADATIONS)))]]
    horizontal = np.hypot(pts[:, 0], pts[:, 1])
    keep = np.ones(len(pts), dtype=bool)
    if "beams" in chosen:
        elevation_deg = np.degrees(np.arctan2(pts[:, 2], horizontal))
        band = np.floor(elevation_deg / rng.uniform(0.3, 1.0)).astype(np.int64)
        keep &= band % int(rng.integers(2, 5)) == 0
    if "range" in chosen:
        keep &= np.linalg.norm(pts[:, :3], axis=1) <= rng.uniform(12.0, 40.0)
    if "sector" in chosen:
        azimuth = np.arctan2(pts[:, 1], pts[:, 0])
        centre, half_width = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(30.0, 140.0)) / 2
        keep &= np.abs(np.angle(np.exp(1j * (azimuth - centre)))) > half_width
    if "drop" in chosen:
        keep &= rng.random(len(pts)) >= rng.uniform(0.3, 0.8)
    return pts[keep]


def degrade_image(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera in bad conditions: one to three of underexposure (gain 0.12-0.5, gamma 1.2-2), defocus blur
    (sigma 1.5-4 px at 320 px width) and a dirt blotch (radius 10-45 % of the width, opaque or letting up
    to 40 % through, its edge anywhere from a soft fade over the radius to a hard rim, as dried mud leaves
    it)."""
    img = np.asarray(image).astype(np.float32)
    chosen = [name for name in IMAGE_DEGRADATIONS if rng.random() < 0.5]
    if not chosen:
        chosen = [IMAGE_DEGRADATIONS[int(rng.integers(len(IMAGE_DEGRADATIONS)))]]
    h, w = img.shape[:2]
    if "dark" in chosen:
        img = 255.0 * (img / 255.0) ** rng.uniform(1.2, 2.0) * rng.uniform(0.12, 0.5)
    if "blur" in chosen:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(1.5, 4.0) * w / 320.0)
    if "blotch" in chosen:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy, radius = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.1, 0.45) * w
        # Half the blotches are opaque (dried mud hides what is behind it), the rest let 0-40 % through.
        opacity = 1.0 if rng.random() < 0.5 else rng.uniform(0.6, 1.0)
        fade = rng.uniform(0.05, 1.0)  # edge width / radius
        edge = (1.0 - np.hypot(xx - cx, yy - cy) / radius) / fade + 0.5
        alpha = np.clip(edge, 0.0, 1.0)[..., None] * opacity
        dirt = np.array([70.0, 55.0, 40.0], np.float32) * rng.uniform(0.3, 1.0)
        img = img * (1 - alpha) + dirt * alpha
    return np.clip(img, 0, 255).astype(np.uint8)
