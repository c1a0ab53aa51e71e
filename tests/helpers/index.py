"""Tiny descriptors and records for the place-store tests (imported by conftest.py and by test modules:
a module name of its own, since every test folder has a conftest.py)."""

from __future__ import annotations

import numpy as np

from index.types import PlaceRecord

DIM = 16
SHA = "a" * 64


def unit_vectors(seed: int, n: int, dim: int = DIM) -> np.ndarray:
    rng = np.random.default_rng(seed)
    vectors = rng.standard_normal((n, dim)).astype(np.float32)
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def make_records(
    n: int, *, seed: int = 0, prefix: str = "p", sections: int = 2, start: int = 0, dim: int = DIM
) -> list[PlaceRecord]:
    """n records p0000.. with unit descriptors; section s{i % sections}; frame hash from the id."""
    vectors = unit_vectors(seed, n, dim)
    return [
        PlaceRecord(
            place_id=f"{prefix}{start + i:04d}",
            section=f"s{(start + i) % sections}",
            x=float(start + i),
            y=2.0 * (start + i),
            descriptor=vectors[i],
            frame_sha256=f"frame-{prefix}{start + i}",
            tags={"run": "db"},
        )
        for i in range(n)
    ]


def brute_force(database: dict[str, np.ndarray], query: np.ndarray, k: int) -> list[tuple[str, float]]:
    """Exact k nearest (place_id, L2) by numpy: the reference every index answer is checked against."""
    ids = sorted(database)
    matrix = np.stack([database[i] for i in ids]).astype(np.float64)
    distances = np.linalg.norm(matrix - query.astype(np.float64), axis=1)
    order = np.argsort(distances, kind="stable")[:k]
    return [(ids[j], float(distances[j])) for j in order]
