"""Fixtures of the place-store tests: tiny descriptors, a factory of records (from tests/helpers/index.py)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from index.types import PlaceRecord
from tests.helpers.index import brute_force, make_records, unit_vectors


@pytest.fixture
def records() -> Callable[..., list[PlaceRecord]]:
    return make_records


@pytest.fixture
def brute() -> Callable[..., list[tuple[str, float]]]:
    return brute_force


@pytest.fixture
def vectors() -> Callable[..., np.ndarray]:
    return unit_vectors
