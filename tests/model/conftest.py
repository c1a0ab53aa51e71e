"""Fixtures of the model tests."""

from __future__ import annotations

import pytest
from model_testdata import synthetic_frame

from synth.rig import SYNTHTOWN_CALIBRATION


@pytest.fixture
def calib():
    return SYNTHTOWN_CALIBRATION


@pytest.fixture
def frames():
    return [synthetic_frame(s) for s in range(3)]
