"""Small helpers the real-dataset readers (KITTI, Oxford/PointNetVLAD, Boreas) share.

They exist so every reader reports a missing or malformed file the same way (which path, what layout
was expected) and matches sensors by timestamp the same way.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np


class DatasetLayoutError(ValueError):
    """A dataset directory does not have the layout a reader expects; the message names the file."""


def require_dir(path: Path, what: str, layout: str) -> Path:
    """``path`` if it is a directory, else an error naming it and the expected layout."""
    if not path.is_dir():
        raise FileNotFoundError(f"{what}: directory {path} is missing (expected layout: {layout})")
    return path


def require_file(path: Path, what: str, layout: str) -> Path:
    """``path`` if it is a file, else an error naming it and the expected layout."""
    if not path.is_file():
        raise FileNotFoundError(f"{what}: file {path} is missing (expected layout: {layout})")
    return path


def first_existing(candidates: Iterable[Path]) -> Path | None:
    """The first candidate that exists, or None."""
    for candidate in candidates:
        if candidate.exists():
            return candidate
    return None


def sorted_files(directory: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Files in ``directory`` with one of ``suffixes`` (lower-case, with dot), sorted by name."""
    return sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in suffixes)


def integer_stems(files: list[Path], what: str) -> np.ndarray:
    """The integer timestamps that name ``files`` (e.g. Boreas/RobotCar microseconds), as int64."""
    try:
        return np.array([int(p.stem) for p in files], dtype=np.int64)
    except ValueError as exc:
        raise DatasetLayoutError(f"{what}: file names must be integer timestamps, {exc}") from exc


def nearest_indices(sorted_times: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``times``, the index of the nearest entry of ascending ``sorted_times`` and the gap.

    On an exact tie between two neighbours the earlier one wins, so matching is deterministic.
    """
    sorted_times = np.asarray(sorted_times)
    times = np.asarray(times)
    if len(sorted_times) == 0:
        raise ValueError("cannot match timestamps against an empty list")
    right = np.clip(np.searchsorted(sorted_times, times, side="left"), 0, len(sorted_times) - 1)
    left = np.clip(right - 1, 0, len(sorted_times) - 1)
    gap_left = np.abs(times - sorted_times[left])
    gap_right = np.abs(sorted_times[right] - times)
    take_left = gap_left <= gap_right
    index = np.where(take_left, left, right)
    return index, np.where(take_left, gap_left, gap_right)


def orthonormalize_rotation(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block replaced by the nearest rotation (SVD).

    Published extrinsics are printed with limited digits, so R·Rᵀ can miss the identity by more than
    `Calibration`'s tolerance; the correction is tiny (far below the calibration's own accuracy).
    """
    T = np.array(T, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    return T


def read_matrix_txt(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """A whitespace-separated matrix file whose leading rows form ``shape`` (extra rows are ignored)."""
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DatasetLayoutError(f"{what}: {path} is not a whitespace-separated matrix: {exc}") from exc
    if values.shape[0] < shape[0] or values.shape[1] != shape[1]:
        raise DatasetLayoutError(f"{what}: {path} holds a {values.shape} matrix, expected {shape}")
    return values[: shape[0]]


def projection_to_intrinsics(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3×4 rectified projection P = K [I | t] into K (3×3) and the camera offset t (3,).

    The offset moves points from the reference camera into this camera (e.g. KITTI's P2 baseline):
    t = K⁻¹ · P[:, 3], which is (P[0, 3] / fx, 0, 0) when only the x entry is non-zero.
    """
    K = np.array(P[:3, :3], dtype=np.float64)
    if abs(K[2, 2]) < 1e-12 or abs(K[0, 0]) < 1e-12 or abs(K[1, 1]) < 1e-12:
        raise DatasetLayoutError(f"projection matrix {P.tolist()} has no valid focal lengths")
    K = K / K[2, 2]
    offset = np.linalg.solve(K, np.asarray(P[:3, 3], dtype=np.float64) / P[2, 2])
    return K, offset


def read_float_bin(path: Path, columns: int, dtype: str, what: str) -> np.ndarray:
    """A raw little-endian float ``.bin`` of ``columns`` values per point → N×columns array."""
    if not path.is_file():
        raise FileNotFoundError(f"{what}: point cloud {path} is missing")
    raw = np.fromfile(path, dtype=np.dtype(dtype).newbyteorder("<"))
    if raw.size % columns:
        raise DatasetLayoutError(
            f"{what}: {path} holds {raw.size} values, not a multiple of {columns} "
            f"(expected N×{columns} {dtype})"
        )
    return raw.reshape(-1, columns)


def xyzi(points: np.ndarray, intensity: np.ndarray | None = None) -> np.ndarray:
    """N×≥3 points (+ optional intensity column) → the frame type's N×4 float32 (x, y, z, intensity)."""
    out = np.zeros((len(points), 4), dtype=np.float32)
    out[:, :3] = points[:, :3]
    if intensity is not None:
        out[:, 3] = intensity
    return out
