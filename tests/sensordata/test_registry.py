"""`open_dataset(path)`: one registry of layouts, tried in order, with an error that lists them."""

from __future__ import annotations

import pytest

from sensordata.registry import FORMATS, DatasetFormat, detect_format, open_dataset, register_format
from tests.helpers.datasets import write_tiny_dataset


def test_unknown_layouts_are_refused_with_what_was_looked_for(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"manifest\.json") as err:
        open_dataset(tmp_path)
    for fmt in FORMATS:
        assert fmt.describe in str(err.value)


def test_synthtown_is_detected_first(tmp_path):
    root = write_tiny_dataset(tmp_path / "town")
    assert detect_format(root).name == "synthtown"
    assert open_dataset(root).database_runs


def test_a_format_is_registered_once():
    with pytest.raises(ValueError, match="already registered"):
        register_format(DatasetFormat("synthtown", lambda p: False, open_dataset, "again"))
