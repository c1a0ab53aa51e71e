import numpy as np
import pytest

from model.preprocess import (
    PreprocessConfig,
    canonical_order,
    clean_points,
    preprocess_image,
    preprocess_points,
    project_tokens,
)
from sensordata.geometry import Calibration, project_points
from tests.helpers.frames import synthetic_frame

CFG = PreprocessConfig(max_points=2000, max_tokens_3d=64)


def test_image_resized_and_normalised():
    image = np.full((240, 320, 3), 255, np.uint8)
    out = preprocess_image(image, CFG)
    assert out.shape == (3, 120, 160) and out.dtype == np.float32
    assert np.allclose(out, (1.0 - 0.45) / 0.25)


def test_image_must_be_rgb_uint8():
    with pytest.raises(ValueError, match="RGB"):
        preprocess_image(np.zeros((10, 10), np.uint8), CFG)
    with pytest.raises(ValueError, match="uint8"):
        preprocess_image(np.zeros((10, 10, 3), np.float32), CFG)


def test_clean_points_drops_non_finite_and_far_points_and_pads_intensity():
    pts = np.array([[1, 0, 0], [np.nan, 0, 0], [100, 0, 0], [0, 2, 0]], np.float32)
    out = clean_points(pts, 60.0)
    assert out.shape == (2, 4) and np.all(out[:, 3] == 0)


def test_point_order_does_not_change_anything():
    _, pts = synthetic_frame(0, 5000)
    a = preprocess_points(pts, CFG)
    b = preprocess_points(pts[np.random.default_rng(1).permutation(len(pts))], CFG)
    for name in vars(a):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _five_key_order(points: np.ndarray, voxel: float) -> np.ndarray:
    cells = np.floor(points[:, :3] / voxel).astype(np.int64)
    return np.lexsort(
        (points[:, 3], points[:, 2], points[:, 1], points[:, 0], cells[:, 2], cells[:, 1], cells[:, 0])
    )


def test_canonical_order_is_the_five_key_order_with_and_without_ties():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-30, 30, (3000, 3)), rng.uniform(0, 1, (3000, 1))], axis=1)
    assert np.array_equal(canonical_order(pts, 1.0), _five_key_order(pts, 1.0))
    # points sharing cell and x (a quantised scan) must still be ordered by y, z, intensity
    tied = pts.copy()
    tied[:, 0] = np.round(tied[:, 0])
    tied[::2, 1] = np.round(tied[::2, 1])
    assert np.array_equal(canonical_order(tied, 1.0), _five_key_order(tied, 1.0))
    shuffled = tied[rng.permutation(len(tied))]
    assert np.array_equal(shuffled[canonical_order(shuffled, 1.0)], tied[canonical_order(tied, 1.0)])


def test_canonical_order_with_duplicate_rows_and_past_the_composite_key():
    """Exact duplicate rows may trade indices but give the same rows; a scan too long for the one-int64
    (cell, x-rank) key takes the two-key path and the same order."""
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.uniform(-30, 30, (2000, 3)), rng.uniform(0, 1, (2000, 1))], axis=1)
    doubled = np.concatenate([pts, pts[:700]])[rng.permutation(2700)]
    assert np.array_equal(doubled[canonical_order(doubled, 1.0)], doubled[_five_key_order(doubled, 1.0)])
    long = np.concatenate([rng.uniform(-30, 30, (2**18 + 5, 3)), rng.uniform(0, 1, (2**18 + 5, 1))], axis=1)
    assert np.array_equal(canonical_order(long, 1.0), _five_key_order(long, 1.0))
    assert canonical_order(long[:0], 1.0).shape == (0,)


def test_caps_are_respected_and_keep_nearest_tokens():
    _, pts = synthetic_frame(0, 5000)
    out = preprocess_points(pts, CFG)
    assert len(out.point_feats) <= CFG.max_points
    assert len(out.token_xyz) == CFG.max_tokens_3d
    uncapped = preprocess_points(pts, PreprocessConfig(max_points=2000, max_tokens_3d=10_000))
    kept_range = np.linalg.norm(out.token_xyz, axis=1).max()
    all_ranges = np.sort(np.linalg.norm(uncapped.token_xyz, axis=1))
    assert kept_range <= all_ranges[CFG.max_tokens_3d] + 4.0  # within one token voxel of the cut


def test_voxel_structure_is_consistent():
    _, pts = synthetic_frame(2, 3000)
    out = preprocess_points(pts, CFG)
    assert out.point_voxel.max() == len(out.voxel_feats) - 1
    assert out.voxel_token.max() == len(out.token_xyz) - 1
    # every point's offset to its 1 m voxel centroid stays within the voxel
    assert np.all(np.abs(out.point_feats[:, :3]) <= 1.0)


def test_empty_scan_gives_one_zero_token():
    out = preprocess_points(np.zeros((0, 4), np.float32), CFG)
    assert out.token_xyz.shape == (1, 3)


def test_project_tokens_matches_geometry_projection(calib: Calibration):
    xyz = np.array([[10.0, 0.0, 0.0], [10.0, 5.0, 1.0], [-10.0, 0.0, 0.0], [10.0, -30.0, 0.0]])
    cells = project_tokens(xyz, calib, CFG)
    rows, cols = CFG.feature_grid
    uv, _, valid = project_points(xyz, calib)
    assert cells[2] == -1 and cells[3] == -1 and not valid[2]
    for i in (0, 1):
        col, row = cells[i] % cols, cells[i] // cols
        # cell centre in full-resolution pixels is within one cell of the true projection
        assert abs((col + 0.5) * 320 / cols - 0.5 - uv[i, 0]) <= 320 / cols
        assert abs((row + 0.5) * 240 / rows - 0.5 - uv[i, 1]) <= 240 / rows
    assert cells[0] == (rows // 2) * cols + cols // 2 or cells[0] == (rows // 2) * cols + cols // 2 - 1
    assert np.all(project_tokens(xyz, None, CFG) == -1)
