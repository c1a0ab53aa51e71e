"""Preprocessing shared by training and serving: one frame in, fixed-size numeric arrays out.

Everything here is deterministic and independent of the order of the LiDAR points: points are put
in a canonical order (by voxel, then coordinates) before anything is capped or summed, so a
permuted scan gives bit-identical arrays. The network sees three point levels:
points -> 1 m voxels (per-voxel PointNet) -> coarser token voxels (F3D tokens, each with its xyz).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from sensordata.geometry import Calibration, project_points

# Points tried against a rig to see whether any projects into the image (fit_rig).
_PROJECTION_SAMPLE = 20_000


@dataclass(frozen=True)
class PreprocessConfig:
    image_width: int = 160
    image_height: int = 120
    image_mean: tuple[float, float, float] = (0.45, 0.45, 0.45)
    image_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    feature_stride: int = 8
    max_range_m: float = 60.0
    voxel_size_m: float = 1.0
    token_voxel_size_m: float = 4.0
    max_points: int = 16384
    max_tokens_3d: int = 384

    @classmethod
    def from_dict(cls, data: dict) -> PreprocessConfig:
        fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**fields)

    @property
    def feature_grid(self) -> tuple[int, int]:
        """(rows, cols) of the image feature map the CNN produces."""
        return self.image_height // self.feature_stride, self.image_width // self.feature_stride


@dataclass
class FramePoints:
    """A scan as the point backbone consumes it (one frame; batching lives in model/batch.py)."""

    point_feats: np.ndarray  # P×6 float32: offset to its voxel centroid / voxel, intensity, z/3, range/max
    point_voxel: np.ndarray  # P int64: row in voxel_feats
    voxel_feats: np.ndarray  # M×4 float32: voxel centroid offset to its token centroid / token voxel, log n
    voxel_token: np.ndarray  # M int64: row in token_xyz
    token_xyz: np.ndarray  # N×3 float32: centroid of the token's points, LiDAR frame (metres)
    token_feats: np.ndarray  # N×4 float32: xyz / max_range, log n


@dataclass
class PreparedFrame:
    image: np.ndarray  # 3×H×W float32, normalised
    points: FramePoints
    token_cell: np.ndarray  # N int64: feature-grid cell (row * cols + col) of each token, -1 if unseen
    has_calib: bool
    # False: that sensor is missing; the arrays are zero stand-ins the network replaces or ignores.
    has_image: bool = True
    has_points: bool = True
    # True: a map (enrolment) frame; a model with config gate_queries_only gates only queries.
    is_map: bool = False


def preprocess_image(image: np.ndarray, cfg: PreprocessConfig) -> np.ndarray:
    """H×W×3 uint8 RGB of any size -> 3×h×w float32 (area-resized, normalised)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be H×W×3 RGB, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"image {image.shape[1]}×{image.shape[0]} is too small (need at least 8×8)")
    resized = cv2.resize(image, (cfg.image_width, cfg.image_height), interpolation=cv2.INTER_AREA)
    mean = np.asarray(cfg.image_mean, dtype=np.float32)
    std = np.asarray(cfg.image_std, dtype=np.float32)
    normalised = (resized.astype(np.float32) / 255.0 - mean) / std
    return np.ascontiguousarray(normalised.transpose(2, 0, 1))


def clean_points(points: np.ndarray, max_range_m: float) -> np.ndarray:
    """N×3 or N×4 -> M×4 float64 (x, y, z, intensity): finite rows within range, input order kept."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"points must be N×3 or N×4, got shape {points.shape}")
    # One mask, one copy: finiteness on the input dtype (a cast to float64 keeps it), the range from
    # x² + y² + z² summed in that order in float64 (what np.linalg.norm computes, bit for bit).
    xyz = points[:, :3].astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        rng = _row_norm(xyz)
        keep = (rng <= max_range_m) & (rng > 1e-3)
    if points.shape[1] == 4:
        keep &= np.isfinite(points[:, 3])
    # Row gathers go through take/compress: numpy's boolean and fancy row indexing of a 2-D array is
    # several times slower, and a scan is tens of thousands of rows.
    out = np.zeros((int(np.count_nonzero(keep)), 4))
    out[:, :3] = np.compress(keep, xyz, axis=0)
    if points.shape[1] == 4:
        out[:, 3] = np.compress(keep, points[:, 3])
    return out


_BITS = 15  # bits per voxel coordinate in a packed key: ±16384 cells (±1.6 km even at 0.1 m voxels)
_OFFSET = 1 << (_BITS - 1)


def _group(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique rows in lexicographic order, inverse index, and counts.

    Rows of small non-negative-after-offset integers are packed into one int64 so that np.unique
    runs on a 1-D array (several times faster than ``axis=0``); packing preserves lexicographic order.
    """
    keys = np.asarray(keys, dtype=np.int64)
    packed = np.zeros(len(keys), dtype=np.int64)
    for col in range(keys.shape[1]):
        shifted = keys[:, col] + (_OFFSET if col >= keys.shape[1] - 3 else 0)
        if shifted.min(initial=0) < 0 or shifted.max(initial=0) >= (1 << _BITS):
            raise ValueError("voxel coordinates out of range; is max_range_m / voxel_size_m too large?")
        packed = (packed << _BITS) | shifted
    _, first, inverse, counts = np.unique(packed, return_index=True, return_inverse=True, return_counts=True)
    return keys.take(first, axis=0), inverse.reshape(-1), counts


def _dense_rank(values: np.ndarray) -> np.ndarray:
    """Rank of each value among the distinct values (equal values, equal rank), from one unstable sort."""
    order = np.argsort(values)
    ordered = values.take(order)
    fresh = np.concatenate([[False], ordered[1:] != ordered[:-1]])  # a value unlike the one before it
    rank = np.empty(len(values), np.int64)
    rank[order] = np.cumsum(fresh)
    return rank


def canonical_order(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Indices sorting points by (voxel cell, x, y, z, intensity): the same set gives the same rows in
    the same order (exact duplicate rows may swap indices, which changes no value).

    The cell is one packed int64 key whose order is the lexicographic order of (cx, cy, cz). Sorting
    by (cell, x) is much cheaper than by all five keys: one int64 key (cell, then x's rank among the
    scan's x values) and numpy's unstable sort, vectorised on AVX-512 and several times faster than
    a stable two-key lexsort. The few runs of points sharing cell and x (a float32 scan has one or two
    per frame) are then ordered by (y, z, intensity) among themselves.
    """
    cells = np.floor(points[:, :3] / voxel_size_m).astype(np.int64) + _OFFSET
    packed = (cells[:, 0] << (2 * _BITS)) | (cells[:, 1] << _BITS) | cells[:, 2]
    x = np.ascontiguousarray(points[:, 0])
    rank_bits = max(1, (len(points) - 1).bit_length())
    if len(points) and 3 * _BITS + rank_bits <= 63:  # the composite key fits an int64
        order = np.argsort((packed << rank_bits) | _dense_rank(x))
    else:
        order = np.lexsort((x, packed))
    cell_sorted, x_sorted = packed.take(order), x.take(order)
    tied = (cell_sorted[1:] == cell_sorted[:-1]) & (x_sorted[1:] == x_sorted[:-1])
    if tied.any():
        starts_run = np.concatenate([[True], ~tied])
        run_id = np.cumsum(starts_run) - 1
        run_len = np.bincount(run_id)
        in_tie = np.flatnonzero(run_len[run_id] > 1)
        members = order[in_tie]
        rest = np.lexsort((points[members, 3], points[members, 2], points[members, 1], run_id[in_tie]))
        order[in_tie] = members[rest]
    return order


def _row_norm(xyz: np.ndarray) -> np.ndarray:
    """Euclidean norm of each row of an N×3 float64 array: sqrt((x² + y²) + z²), what np.linalg.norm
    computes bit for bit, without its temporaries."""
    return np.sqrt(xyz[:, 0] * xyz[:, 0] + xyz[:, 1] * xyz[:, 1] + xyz[:, 2] * xyz[:, 2])


def _stable_argsort_ids(ids: np.ndarray, n: int) -> np.ndarray:
    """Stable argsort of integer ids in [0, n): a radix sort on 16-bit keys where they fit."""
    return np.argsort(ids.astype(np.int16) if n < 2**15 else ids, kind="stable")


def _segment_mean(values: np.ndarray, index: np.ndarray, n: int, counts: np.ndarray) -> np.ndarray:
    sums = np.stack(
        [np.bincount(index, weights=values[:, d], minlength=n) for d in range(values.shape[1])], 1
    )
    return sums / counts[:, None]


def _empty_points() -> FramePoints:
    """A scan with no usable point: one zero token, so every variant still produces a descriptor."""
    return FramePoints(
        point_feats=np.zeros((1, 6), np.float32),
        point_voxel=np.zeros(1, np.int64),
        voxel_feats=np.zeros((1, 4), np.float32),
        voxel_token=np.zeros(1, np.int64),
        token_xyz=np.zeros((1, 3), np.float32),
        token_feats=np.zeros((1, 4), np.float32),
    )


def preprocess_points(points: np.ndarray, cfg: PreprocessConfig) -> FramePoints:
    """Crop, order canonically, cap, and voxelise a scan at two levels (see module docstring).

    Caps are deterministic: beyond ``max_points`` an evenly strided subset of the canonical order is
    kept; beyond ``max_tokens_3d`` the tokens nearest the sensor are kept (ties: lexicographic).
    """
    pts = clean_points(points, cfg.max_range_m)
    if len(pts) == 0:
        return _empty_points()
    pts = pts.take(canonical_order(pts, cfg.voxel_size_m), axis=0)
    if len(pts) > cfg.max_points:
        keep = (np.arange(cfg.max_points, dtype=np.int64) * len(pts)) // cfg.max_points
        pts = pts.take(keep, axis=0)
    xyz = pts[:, :3]

    token_cells, point_token, _ = _group(np.floor(xyz / cfg.token_voxel_size_m).astype(np.int64))
    n_tokens = len(token_cells)
    if n_tokens > cfg.max_tokens_3d:
        counts = np.bincount(point_token, minlength=n_tokens)
        centroid = _segment_mean(xyz, point_token, n_tokens, counts)
        order = np.argsort(_row_norm(centroid), kind="stable")  # ties: lower index first
        kept = np.sort(order[: cfg.max_tokens_3d])
        new_id = np.full(n_tokens, -1, dtype=np.int64)
        new_id[kept] = np.arange(len(kept))
        keep_points = new_id[point_token] >= 0
        pts = np.compress(keep_points, pts, axis=0)
        xyz = pts[:, :3]
        point_token = new_id[point_token[keep_points]]
        n_tokens = len(kept)
    token_counts = np.bincount(point_token, minlength=n_tokens)
    token_xyz = _segment_mean(xyz, point_token, n_tokens, token_counts)

    cells0 = np.floor(xyz / cfg.voxel_size_m).astype(np.int64)
    voxel_keys = np.concatenate([point_token[:, None], cells0], axis=1)
    voxel_rows, point_voxel, voxel_counts = _group(voxel_keys)
    voxel_token = voxel_rows[:, 0]
    voxel_xyz = _segment_mean(xyz, point_voxel, len(voxel_rows), voxel_counts)

    # Points grouped by voxel (stable: canonical order kept inside a voxel), so each voxel's points are
    # one contiguous run: the exported graph sums them as segments (model/backbones.py scatter_mean).
    by_voxel = _stable_argsort_ids(point_voxel, len(voxel_rows))
    pts, point_voxel = pts.take(by_voxel, axis=0), point_voxel.take(by_voxel)
    xyz = pts[:, :3]

    # Features computed in float64 and rounded once, column block by column block, into float32.
    point_feats = np.empty((len(pts), 6), np.float32)
    point_feats[:, 0:3] = (xyz - voxel_xyz.take(point_voxel, axis=0)) / cfg.voxel_size_m
    point_feats[:, 3] = pts[:, 3]
    point_feats[:, 4] = xyz[:, 2] / 3.0
    point_feats[:, 5] = _row_norm(xyz) / cfg.max_range_m
    voxel_feats = np.empty((len(voxel_rows), 4), np.float32)
    voxel_feats[:, 0:3] = (voxel_xyz - token_xyz.take(voxel_token, axis=0)) / cfg.token_voxel_size_m
    voxel_feats[:, 3] = np.log1p(voxel_counts) / 3.0
    token_feats = np.empty((n_tokens, 4), np.float32)
    token_feats[:, 0:3] = token_xyz / cfg.max_range_m
    token_feats[:, 3] = np.log1p(token_counts) / 6.0
    return FramePoints(
        point_feats=point_feats,
        point_voxel=point_voxel.astype(np.int64),
        voxel_feats=voxel_feats,
        voxel_token=voxel_token.astype(np.int64),
        token_xyz=token_xyz.astype(np.float32),
        token_feats=token_feats,
    )


def project_tokens(token_xyz: np.ndarray, calib: Calibration | None, cfg: PreprocessConfig) -> np.ndarray:
    """Feature-grid cell of each 3D token seen by the camera (-1 otherwise, and for every token without
    a rig). The rig's intrinsics describe the image as recorded; they are rescaled to the feature grid."""
    rows, cols = cfg.feature_grid
    if calib is None or len(token_xyz) == 0:
        return np.full(len(token_xyz), -1, dtype=np.int64)
    k = calib.intrinsics
    grid_calib = Calibration(k.scaled(cols / k.width, rows / k.height), calib.T_cam_lidar)
    uv, depth, _ = project_points(np.asarray(token_xyz, dtype=np.float64), grid_calib)
    with np.errstate(invalid="ignore"):
        col = np.floor(uv[:, 0] + 0.5)
        row = np.floor(uv[:, 1] + 0.5)
        seen = (depth > 0.1) & (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    cells = np.full(len(token_xyz), -1, dtype=np.int64)
    cells[seen] = (row[seen] * cols + col[seen]).astype(np.int64)
    return cells


def fit_rig(
    calib: Calibration, image_size: tuple[int, int], points: np.ndarray
) -> tuple[Calibration | None, str]:
    """The rig adapted to the frame's image size (width, height, as recorded: before any resize), or
    None (with the reason) when it cannot be used.

    Shared by the service (service/frames.py) and the on-board extractor, so both hand the network the
    same rig for the same frame.
    """
    width, height = image_size
    k = calib.intrinsics
    if (width, height) != (k.width, k.height):
        sx, sy = width / k.width, height / k.height
        if abs(sx - sy) > 0.01 * max(sx, sy):
            return None, f"image {width}x{height} does not match the rig's {k.width}x{k.height} aspect ratio"
        calib = Calibration(k.scaled(sx, sy), calib.T_cam_lidar)
    xyz = points[:: max(1, len(points) // _PROJECTION_SAMPLE), :3]
    _uv, _depth, valid = project_points(xyz, calib)
    if not np.any(valid):
        return None, "no LiDAR point projects into the image with this rig"
    return calib, ""


def prepare_frame(
    image: np.ndarray | None, points: np.ndarray | None, calib: Calibration | None, cfg: PreprocessConfig
) -> PreparedFrame:
    """The whole shared preprocessing of one frame. ``image`` or ``points`` None: that sensor is missing
    (a zero image / the one-zero-token scan stand in, flagged so the network knows); a frame missing a
    sensor has no calibrated fusion, so its rig is dropped."""
    has_image, has_points = image is not None, points is not None
    frame_points = preprocess_points(points, cfg) if has_points else _empty_points()
    if not (has_image and has_points):
        calib = None
    return PreparedFrame(
        image=preprocess_image(image, cfg)
        if has_image
        else np.zeros((3, cfg.image_height, cfg.image_width), np.float32),
        points=frame_points,
        token_cell=project_tokens(frame_points.token_xyz, calib, cfg),
        has_calib=calib is not None,
        has_image=has_image,
        has_points=has_points,
    )


def collate_arrays(frames: Sequence[PreparedFrame]) -> dict[str, np.ndarray]:
    """Prepared frames as one padded batch of numpy arrays, keyed like ``model.batch.Batch``'s fields.

    Points and voxels are ragged, so they are concatenated with global indices (both stay
    non-decreasing, which the exported graph's segment sums need); 3D tokens are padded to the largest
    frame with a mask. Torch-free, so the on-board extractor (onboard/) feeds the ONNX graph with it.
    """
    if not frames:
        raise ValueError("cannot collate an empty list of frames")
    n_max = max(len(f.points.token_xyz) for f in frames)
    b = len(frames)
    token_xyz = np.zeros((b, n_max, 3), np.float32)
    token_feats = np.zeros((b, n_max, 4), np.float32)
    token_mask = np.zeros((b, n_max), bool)
    token_cell = np.full((b, n_max), -1, np.int64)
    point_voxel, voxel_token = [], []
    voxel_offset = 0
    for i, frame in enumerate(frames):
        p = frame.points
        n = len(p.token_xyz)
        token_xyz[i, :n] = p.token_xyz
        token_feats[i, :n] = p.token_feats
        token_mask[i, :n] = True
        token_cell[i, :n] = frame.token_cell
        point_voxel.append(p.point_voxel + voxel_offset)
        voxel_token.append(p.voxel_token + i * n_max)
        voxel_offset += len(p.voxel_feats)
    return {
        "images": np.stack([f.image for f in frames]),
        "point_feats": np.concatenate([f.points.point_feats for f in frames]),
        "point_voxel": np.concatenate(point_voxel),
        "voxel_feats": np.concatenate([f.points.voxel_feats for f in frames]),
        "voxel_token": np.concatenate(voxel_token),
        "token_xyz": token_xyz,
        "token_feats": token_feats,
        "token_mask": token_mask,
        "token_cell": token_cell,
        "has_calib": np.array([f.has_calib for f in frames], dtype=bool),
        "has_image": np.array([f.has_image for f in frames], dtype=bool),
        "has_points": np.array([f.has_points for f in frames], dtype=bool),
        "is_map": np.array([f.is_map for f in frames], dtype=bool),
    }
