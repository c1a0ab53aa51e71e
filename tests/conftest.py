"""Fixtures shared by every suite: the tiny untrained checkpoint behind each real service and the
SynthTown rig. Helpers (frames, a live server, datasets) are the package ``tests.helpers``."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.checkpoint import init_checkpoint
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from tests.helpers.service import TINY_MODEL


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny-prfusion++.pt"
    init_checkpoint(path, "prfusion++", overrides=TINY_MODEL, seed=0)
    return path


@pytest.fixture
def calib():
    return SYNTHTOWN_CALIBRATION
