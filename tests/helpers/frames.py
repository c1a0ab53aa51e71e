"""The one synthetic frame of the tests: a block-coloured image and a scan mostly in front of the camera,
as arrays or encoded the way a client uploads them."""

from __future__ import annotations

import cv2
import numpy as np


def synthetic_frame(seed: int, n_points: int = 3000, size: tuple[int, int] = (320, 240)):
    """(H×W×3 uint8 RGB image of colour blocks, distinct per seed; N×4 float32 scan around the rig)."""
    rng = np.random.default_rng(seed)
    width, height = size
    image = np.zeros((height, width, 3), np.uint8)
    for _ in range(12):
        x0, y0 = rng.integers(0, width - 20), rng.integers(0, height - 20)
        image[y0 : y0 + rng.integers(10, 80), x0 : x0 + rng.integers(10, 80)] = rng.integers(0, 255, 3)
    xyz = rng.normal(size=(n_points, 3)) * np.array([15.0, 15.0, 2.0])
    xyz[:, 0] = np.abs(xyz[:, 0]) + 2.0  # mostly in front of the camera
    intensity = rng.uniform(0, 1, size=(n_points, 1))
    return image, np.concatenate([xyz, intensity], axis=1).astype(np.float32)


def encoded_frame(seed: int, n_points: int = 3000, size: tuple[int, int] = (320, 240)) -> tuple[bytes, bytes]:
    """`synthetic_frame` as upload bytes: a PNG and a float32 N×4 .bin."""
    image, points = synthetic_frame(seed, n_points, size)
    ok, png = cv2.imencode(".png", image[..., ::-1])
    assert ok
    return png.tobytes(), points.tobytes()
