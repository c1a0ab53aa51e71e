"""`open_dataset(path)`: one entry point for every dataset layout the project reads.

Each layout registers a `DatasetFormat`: a name, a cheap detector that looks only at marker files,
and a reader. Formats are tried in registration order; the first whose detector accepts the path
reads it. To add a reader, write it under `sensordata/readers/` and register it here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sensordata.frame import Dataset


@dataclass(frozen=True)
class DatasetFormat:
    """One on-disk layout: ``detect(path)`` says whether ``read(path)`` applies."""

    name: str
    detect: Callable[[Path], bool]
    read: Callable[[Path], Dataset]
    describe: str  # what the detector looks for, for the error message


FORMATS: list[DatasetFormat] = []


def register_format(fmt: DatasetFormat) -> DatasetFormat:
    """Add a layout to `open_dataset` (after the ones already registered)."""
    if any(f.name == fmt.name for f in FORMATS):
        raise ValueError(f"dataset format {fmt.name!r} is already registered")
    FORMATS.append(fmt)
    return fmt


def detect_format(path: str | Path) -> DatasetFormat:
    """The registered format that reads ``path``, or FileNotFoundError listing what was looked for."""
    path = Path(path)
    for fmt in FORMATS:
        if fmt.detect(path):
            return fmt
    expected = ", ".join(f.describe for f in FORMATS)
    raise FileNotFoundError(f"{path}: not a dataset we can read: expected {expected}")


def open_dataset(path: str | Path) -> Dataset:
    """A dataset directory in any registered layout, opened lazily (frames load when indexed)."""
    path = Path(path)
    return detect_format(path).read(path)


def _read_synthtown(path: Path) -> Dataset:
    from sensordata.readers.synthtown import read_synthtown

    return read_synthtown(path)


def _is_kitti_sequence(path: Path) -> bool:
    return path.parent.name == "sequences" and (path / "calib.txt").is_file()


def _read_kitti_sequence(path: Path) -> Dataset:
    from sensordata.readers.kitti import read_kitti

    return read_kitti(path.parent.parent, path.name)


def _read_kitti(path: Path) -> Dataset:
    from sensordata.readers.kitti import read_kitti

    return read_kitti(path)


def _read_oxford(path: Path) -> Dataset:
    from sensordata.readers.oxford import read_oxford

    return read_oxford(path)


def _is_boreas(path: Path) -> bool:
    return path.is_dir() and any((p / "lidar").is_dir() and (p / "applanix").is_dir() for p in path.iterdir())


def _read_boreas(path: Path) -> Dataset:
    from sensordata.readers.boreas import read_boreas

    return read_boreas(path)


register_format(
    DatasetFormat(
        "synthtown", lambda p: (p / "manifest.json").is_file(), _read_synthtown, "a SynthTown manifest.json"
    )
)
register_format(
    DatasetFormat("kitti-sequence", _is_kitti_sequence, _read_kitti_sequence, "a KITTI sequences/NN folder")
)
register_format(
    DatasetFormat("kitti", lambda p: (p / "sequences").is_dir(), _read_kitti, "a KITTI sequences/ folder")
)
register_format(
    DatasetFormat(
        "oxford",
        lambda p: (p / "oxford").is_dir() or p.name == "oxford",
        _read_oxford,
        "an Oxford benchmark oxford/ folder",
    )
)
register_format(
    DatasetFormat("boreas", _is_boreas, _read_boreas, "Boreas sequence folders (lidar/, applanix/)")
)
