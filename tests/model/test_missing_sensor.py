"""Descriptors with one sensor missing: which models answer, and what the descriptor then is."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.checkpoint import build_model
from model.config import load_config
from model.embedder import Embedder
from model.network import block_columns
from tests.helpers.model import TINY

BOTH, CAMERA, LIDAR = ("camera", "lidar"), ("camera",), ("lidar",)


def _embedder(variant: str, **overrides) -> Embedder:
    torch.manual_seed(0)
    config = load_config(variant, {**TINY, **overrides})
    return Embedder(build_model(config), config, "test")


@pytest.mark.parametrize(
    ("variant", "overrides", "answers"),
    [
        ("image-gem", {}, (BOTH, CAMERA)),
        ("points", {}, (BOTH, LIDAR)),
        ("late-fusion", {}, (BOTH, CAMERA, LIDAR)),
        ("prfusion", {}, (BOTH,)),
        ("prfusion++", {}, (BOTH,)),
        ("prfusion++", {"missing_sensor_path": True}, (BOTH, CAMERA, LIDAR)),
    ],
)
def test_which_sensor_sets_each_model_answers(variant, overrides, answers):
    assert load_config(variant, overrides).sensor_sets == answers


def test_a_model_that_needs_a_sensor_says_which(frames, calib):
    image, points = frames[0]
    with pytest.raises(ValueError, match="cannot answer without the lidar"):
        _embedder("prfusion++").embed([image], [None], [calib])
    with pytest.raises(ValueError, match="cannot answer without the camera"):
        _embedder("image-gem").embed([None], [points], [None])
    assert _embedder("image-gem").sensors_used(True, True) == ("camera",)
    assert _embedder("points").sensors_used(True, True) == ("lidar",)
    assert _embedder("prfusion++").sensors_used(True, True) == BOTH


def test_late_fusion_with_one_sensor_is_the_present_block_alone(frames, calib):
    """The missing block is zero and the descriptor unit length: its present block is the full descriptor's
    block, renormalised (the blocks are pooled independently)."""
    emb = _embedder("late-fusion")
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    full = emb.embed(images, points, [calib] * 3)
    camera = emb.embed(images, [None] * 3, [calib] * 3)
    lidar = emb.embed([None] * 3, points, [calib] * 3)
    cols = block_columns(emb.config)
    for one, present, absent in ((camera, "2d", "3d"), (lidar, "3d", "2d")):
        assert np.all(one[:, cols[absent]] == 0)
        expected = full[:, cols[present]] / np.linalg.norm(full[:, cols[present]], axis=1, keepdims=True)
        np.testing.assert_allclose(one[:, cols[present]], expected, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(one, axis=1), 1.0, atol=1e-5)


def test_fused_model_with_missing_sensor_path_answers_and_mixed_batches_agree(frames, calib):
    emb = _embedder("prfusion++", missing_sensor_path=True)
    (im0, pt0), (im1, pt1), (im2, pt2) = frames
    mixed = emb.embed([im0, None, im2], [None, pt1, pt2], [calib] * 3)
    parts = ((im0, None), (None, pt1), (im2, pt2))
    alone = np.concatenate([emb.embed([image], [points], [calib]) for image, points in parts])
    np.testing.assert_allclose(mixed, alone, atol=1e-5)
    assert np.all(np.isfinite(mixed))
    full = emb.embed([im0, im1], [pt0, pt1], [calib] * 2)
    assert not np.allclose(full[0], mixed[0], atol=1e-3) and not np.allclose(full[1], mixed[1], atol=1e-3)


def test_a_frame_missing_a_sensor_gets_no_local_fusion(frames, calib):
    """The LFM needs both sensors: a camera-only frame with a rig gives the same descriptor as without."""
    emb = _embedder("prfusion++", missing_sensor_path=True)
    image, _ = frames[0]
    np.testing.assert_array_equal(emb.embed([image], [None], [calib]), emb.embed([image], [None], [None]))


def test_evaluation_query_modes_degrade_or_remove_the_query_sensor(frames):
    from model.evaluate import query_frame

    image, points = frames[0]
    no_lidar = query_frame(image, points, "no-lidar", 0)
    assert no_lidar[0] is image and no_lidar[1] is None
    assert query_frame(image, points, "no-camera", 0)[0] is None
    mild = query_frame(image, points, "lidar-mild", 3)[1]
    assert 0.2 * len(points) < len(mild) < 0.5 * len(points)
    np.testing.assert_array_equal(mild, query_frame(image, points, "lidar-mild", 3)[1])
    severe = query_frame(image, points, "lidar-severe", 3)[1]
    assert len(severe) < len(mild) and np.linalg.norm(severe[:, :3], axis=1).max() <= 25.0
