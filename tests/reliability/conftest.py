"""Fixtures of the reliability suite: the tiny untrained checkpoint of the service tests."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from service_testdata import TINY_MODEL

from model.checkpoint import init_checkpoint


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny-prfusion++.pt"
    init_checkpoint(path, "prfusion++", overrides=TINY_MODEL, seed=0)
    return path
