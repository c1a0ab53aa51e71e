"""Tiny configs and synthetic frames shared by the model tests (no trained weights needed)."""

from __future__ import annotations

import numpy as np

TINY = {
    "channels": 32,
    "image_backbone": {"widths": [8, 16, 32]},
    "point_backbone": {"point_width": 16, "voxel_width": 16, "knn": 4, "message_layers": 1},
    "preprocess": {"max_points": 4000, "max_tokens_3d": 96},
    "diffusion": {"k": 5, "key_dim": 8},
    "gfm_tokens_2d": 4,
    "gfm_tokens_3d": 4,
    # Untrained stand-ins: with the default zero-initialised fusion branches every fusion module would
    # start as the identity, and the tests of what LFM / GFM / NDM do would see nothing.
    "fusion_zero_init": False,
}


def synthetic_frame(seed: int, n_points: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """A random 320×240 image and a street-like scan: ground ring plus a few vertical walls."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    ang = rng.uniform(-np.pi, np.pi, n_points)
    rad = rng.uniform(2.0, 50.0, n_points)
    z = np.where(rng.random(n_points) < 0.5, -1.8, rng.uniform(-1.8, 6.0, n_points))
    points = np.stack([rad * np.cos(ang), rad * np.sin(ang), z, rng.random(n_points)], axis=1)
    return image, points.astype(np.float32)
