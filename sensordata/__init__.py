"""The sensor-data layer, below everything else: frame / run / dataset types, calibration and
projection geometry, rig files, and every dataset reader behind `open_dataset(path)`.

It imports nothing of the project's other packages; the generator (`synth/`), the model, the service
and the evaluation all build on it.
"""

from sensordata.frame import CONDITIONS, Dataset, Frame, Run
from sensordata.geometry import Calibration, Intrinsics
from sensordata.registry import open_dataset

__all__ = ["CONDITIONS", "Calibration", "Dataset", "Frame", "Intrinsics", "Run", "open_dataset"]
