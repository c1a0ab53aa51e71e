"""The checkpoints in model/checkpoints/ load with today's code and give finite descriptors of their
documented size: a config key added later must not strand a shipped model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.checkpoint import CHECKPOINT_DIR, DEFAULT_CHECKPOINT
from model.config import LEGACY_DEFAULTS, ModelConfig
from model.embedder import Embedder
from sensordata.rigs import SYNTHTOWN_CALIBRATION

EXPECTED_DIM = {
    "image-gem": 128,
    "image-gem-lite0": 128,
    "points": 128,
    "late-fusion": 256,
    "prfusion": 384,
    "prfusion++": 384,
    "prfusion++-robust": 512,
    "prfusion++-robust-lidar": 640,
    "prfusion++-robust-experts": 768,
}


SHIPPED = sorted(p.stem for p in CHECKPOINT_DIR.glob("*.pt"))


def test_every_shipped_checkpoint_has_a_documented_size():
    assert sorted(EXPECTED_DIM) == SHIPPED


@pytest.mark.parametrize("variant", SHIPPED)
def test_shipped_checkpoint_loads_and_embeds(variant):
    embedder = Embedder.load(DEFAULT_CHECKPOINT.parent / f"{variant}.pt")
    assert embedder.variant == variant
    assert embedder.descriptor_dim == EXPECTED_DIM[variant]
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    points = np.concatenate(
        [rng.uniform(-30, 30, size=(4000, 3)), rng.uniform(0, 1, size=(4000, 1))], axis=1
    ).astype(np.float32)
    descriptor = embedder.embed([image], [points], [SYNTHTOWN_CALIBRATION])
    assert descriptor.shape == (1, EXPECTED_DIM[variant])
    assert np.all(np.isfinite(descriptor))
    assert np.linalg.norm(descriptor[0]) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.parametrize("variant", SHIPPED)
def test_stored_config_reads_back_as_stored(variant):
    """The typed config of a shipped checkpoint keeps every stored value; the keys it predates take the
    behaviour it was trained with (LEGACY_DEFAULTS), not today's defaults."""
    stored = torch.load(CHECKPOINT_DIR / f"{variant}.pt", map_location="cpu", weights_only=True)["config"]
    typed = ModelConfig.from_stored(stored).to_dict()
    typed_training = typed.pop("training")
    stored = dict(stored)
    stored_training = stored.pop("training", None)  # the first five recorded their recipe in meta only
    assert typed == {**LEGACY_DEFAULTS, **stored}
    if stored_training is not None:  # training keys added since keep their defaults
        assert {key: typed_training[key] for key in stored_training} == stored_training


def test_the_experts_blocks_are_the_shipped_single_sensor_models():
    """prfusion++-robust-experts' "image" and "lidar" blocks are image-gem-lite0's and points' descriptors
    (composed by warm start, never fused), and its map frames take the fixed block weights."""
    from model.network import block_columns

    experts = Embedder.load(CHECKPOINT_DIR / "prfusion++-robust-experts.pt")
    assert experts.map_frames_differ
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    points = np.concatenate(
        [rng.uniform(-30, 30, size=(4000, 3)), rng.uniform(0, 1, size=(4000, 1))], axis=1
    ).astype(np.float32)
    columns = block_columns(experts.config)
    described = experts.embed([image], [points], [SYNTHTOWN_CALIBRATION], is_map=True)[0]
    for block, single in (("image", "image-gem-lite0"), ("lidar", "points")):
        alone = Embedder.load(CHECKPOINT_DIR / f"{single}.pt").embed(
            [image], [points], [SYNTHTOWN_CALIBRATION]
        )[0]
        part = described[columns[block]]
        assert np.allclose(part / np.linalg.norm(part), alone, atol=1e-5), block
    weights = experts.config.block_weights
    norms = {name: float(np.linalg.norm(described[cols])) for name, cols in columns.items()}
    ratio = norms["image"] / norms["lidar"]
    assert ratio == pytest.approx(weights["image"] / weights["lidar"], rel=1e-4)  # ungated map frame
