"""Rig (calibration) files: the calib.json format of `Calibration.to_dict`, and the rigs shipped with
the package.

The service's default rig is a setting (``PRFUSION_RIG``) naming such a file; the shipped default is
the SynthTown rig, so a client that sends no rig gets the geometry the shipped checkpoints trained on.
"""

from __future__ import annotations

import json
from pathlib import Path

from sensordata.geometry import Calibration

RIG_FILES_DIR = Path(__file__).resolve().parent / "rig_files"
SYNTHTOWN_RIG_FILE = RIG_FILES_DIR / "synthtown.json"


class RigFileError(ValueError):
    """A rig file is missing or not a valid calibration; the message names the file."""


def read_calibration(path: str | Path) -> Calibration:
    """The calibration in a calib.json-format file (intrinsics + 4×4 ``T_cam_lidar``)."""
    path = Path(path)
    try:
        return Calibration.from_dict(json.loads(path.read_text()))
    except FileNotFoundError as exc:
        raise RigFileError(f"rig file {path} does not exist") from exc
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise RigFileError(f"rig file {path} is not a valid calibration: {exc}") from exc


def write_calibration(path: str | Path, calib: Calibration) -> None:
    """Write ``calib`` in the format `read_calibration` reads (floats round-trip exactly)."""
    Path(path).write_text(json.dumps(calib.to_dict(), indent=2) + "\n")


SYNTHTOWN_CALIBRATION = read_calibration(SYNTHTOWN_RIG_FILE)
