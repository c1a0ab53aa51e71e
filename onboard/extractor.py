"""The vehicle-side extractor: a frame in, the model's descriptor out, through onnxruntime."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.graph import ExportedGraph
from model.preprocess import PreparedFrame, fit_rig, prepare_frame
from sensordata.geometry import Calibration

_BLANK_IMAGE = np.zeros((8, 8, 3), np.uint8)  # as model/embedder.py: unused modalities get a stand-in
_NO_POINTS = np.zeros((0, 4), np.float32)


class Extractor:
    """One exported checkpoint (a ``prfusion export onnx`` directory) on onnxruntime's CPU provider.

    ``threads``: onnxruntime intra-op threads (None: its default, one per core). Runs are sequential and
    deterministic: the same frame gives the same bytes every time.
    """

    def __init__(self, directory: str | Path, threads: int | None = None):
        self.graph = ExportedGraph(directory, threads)
        self.directory = self.graph.directory
        self.spec = self.graph.spec
        self.config = self.graph.config
        self.rig = Calibration.from_dict(self.spec["rig"]) if self.spec["rig"] else None
        self.variant: str = self.graph.variant
        self.checkpoint_sha256: str = self.graph.checkpoint_sha256
        self.descriptor_dim: int = self.graph.descriptor_dim
        self.session = self.graph.session

    def rig_for(self, image_rgb: np.ndarray, points_xyzi: np.ndarray) -> Calibration | None:
        """The rig the network gets for this frame: the exported rig fitted to the image (None: no LFM),
        as the service chooses it for rig_id "default" (model.preprocess.fit_rig)."""
        if self.rig is None or not self.spec["uses_calibration"]:
            return None
        image = np.asarray(image_rgb)
        return fit_rig(self.rig, (int(image.shape[1]), int(image.shape[0])), np.asarray(points_xyzi))[0]

    def prepare(self, image_rgb: np.ndarray, points_xyzi: np.ndarray) -> PreparedFrame:
        """The server's preprocessing of one frame (model/preprocess.py), unused modalities blanked."""
        calib = self.rig_for(image_rgb, points_xyzi)
        image = image_rgb if self.spec["uses_images"] else _BLANK_IMAGE
        points = points_xyzi if self.spec["uses_points"] else _NO_POINTS
        return prepare_frame(image, points, calib, self.config)

    def run(self, frames: list[PreparedFrame]) -> np.ndarray:
        """B×dim float32 descriptors of prepared frames, in one graph run."""
        return self.graph.run(frames)

    def descriptor(self, image_rgb: np.ndarray, points_xyzi: np.ndarray) -> np.ndarray:
        """The descriptor (dim float32) of one frame: H×W×3 uint8 RGB, N×4 (or N×3) LiDAR points."""
        return self.run([self.prepare(image_rgb, points_xyzi)])[0]

    def descriptors(self, images: list[np.ndarray], points: list[np.ndarray]) -> np.ndarray:
        """Several frames in one batch (B×dim)."""
        return self.run([self.prepare(i, p) for i, p in zip(images, points, strict=True)])
