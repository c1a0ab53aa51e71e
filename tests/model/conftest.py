"""Fixtures of the model tests."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from model_testdata import synthetic_frame

from synth.rig import SYNTHTOWN_CALIBRATION

# The harness tests' tiny SynthTown-layout dataset (evaluation_testdata.write_tiny_dataset).
sys.path.append(str(Path(__file__).resolve().parents[1] / "evaluation"))


@pytest.fixture
def calib():
    return SYNTHTOWN_CALIBRATION


@pytest.fixture
def frames():
    return [synthetic_frame(s) for s in range(3)]
