"""Fixtures of the model tests."""

from __future__ import annotations

import pytest

from tests.helpers.frames import synthetic_frame


@pytest.fixture
def frames():
    return [synthetic_frame(s) for s in range(3)]
