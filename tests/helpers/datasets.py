"""Tokens and the tiny SynthTown-layout dataset the harness tests share."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sensordata.rigs import SYNTHTOWN_CALIBRATION
from sensordata.synthtown_layout import write_calib, write_frame, write_manifest, write_poses

OPERATOR_TOKEN = "operator-token-eval-0123456789"
READER_TOKEN = "reader-token-eval-0123456789"


def _frame(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    image = np.zeros((48, 64, 3), np.uint8)
    for _ in range(6):
        x0, y0 = rng.integers(0, 54), rng.integers(0, 38)
        image[y0 : y0 + 10, x0 : x0 + 10] = rng.integers(0, 255, 3)
    xyz = rng.normal(size=(400, 3)) * np.array([12.0, 12.0, 2.0])
    xyz[:, 0] = np.abs(xyz[:, 0]) + 2.0
    return image, np.column_stack([xyz, rng.uniform(0, 1, 400)]).astype(np.float32)


def write_tiny_dataset(root: Path) -> Path:
    """A 6-frame database every 30 m along x and two 4-frame query runs; one query is 900 m away."""
    write_calib(root, SYNTHTOWN_CALIBRATION)
    runs = {
        "database": ("sun", [[30.0 * i, 0.0, 0.0, 0.0] for i in range(6)]),
        "query_sun": (
            "sun",
            [[2.0, 1.0, 0.0, 0.1], [61.0, -1.0, 0.0, 0.0], [121.0, 0.0, 0.0, 0.0], [900, 0, 0, 0]],
        ),
        "query_night": (
            "night",
            [[29.0, 2.0, 0.0, 0.0], [90.0, 0.0, 0.0, 0.0], [152.0, 1.0, 0.0, 0.0], [0, 3, 0, 0]],
        ),
    }
    for r, (name, (_, poses)) in enumerate(runs.items()):
        for i, pose in enumerate(poses):
            # a query frame looks like the database frame nearest to it (plus noise), others at random
            nearest = int(np.clip(round(pose[0] / 30.0), 0, 5)) if pose[0] < 500 else 99
            if name == "query_night" and i == 1:
                nearest = 0  # looks like db0, 90 m away: a likely miss at rank 1
            image, points = _frame(nearest if r else i)
            write_frame(root / name, i, image, points + np.float32(0.01 * r))
        write_poses(root / name, np.array(poses, dtype=float), np.arange(len(poses)) * 1.0)
    write_manifest(
        root,
        3,
        [
            {"name": name, "condition": cond, "role": "database" if name == "database" else "query"}
            for name, (cond, _) in runs.items()
        ],
    )
    return root
