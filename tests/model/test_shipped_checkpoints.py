"""The checkpoints in model/checkpoints/ load with today's code and give finite descriptors of their
documented size: a config key added later must not strand a shipped model."""

from __future__ import annotations

import numpy as np
import pytest

from model.checkpoint import DEFAULT_CHECKPOINT
from model.config import MAIN_VARIANTS
from model.embedder import Embedder
from sensordata.rigs import SYNTHTOWN_CALIBRATION

EXPECTED_DIM = {"image-gem": 128, "points": 128, "late-fusion": 256, "prfusion": 384, "prfusion++": 384}


@pytest.mark.parametrize("variant", MAIN_VARIANTS)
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
