"""An exported descriptor graph (``prfusion export onnx`` DIR) on onnxruntime's CPU provider, torch-free.

Two users: the vehicle's extractor (onboard/), and the service's inference workers, which run the
queries the graph was traced for on it (``PRFUSION_ONNX_DIR``; ``Embedder.use_graph``): onnxruntime's
fused CPU kernels are faster than eager torch's op-by-op dispatch (docs/BENCHMARKS.md § "The served
default").

The graph was traced on query frames with both sensors (model/export.py), so it answers exactly those:
a frame with a sensor missing, or a map frame of a ``gate_queries_only`` model, takes other branches of
the network that the trace did not record (``accepts``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from model.preprocess import PreparedFrame, PreprocessConfig, collate_arrays

PREPROCESS_FORMAT = "prfusion-onnx-preprocess/1"  # model/export.py writes it


class ExportedGraph:
    """``DIR/model.onnx`` and ``DIR/preprocess.json``.

    ``threads``: onnxruntime intra-op threads (None: its default, one per core). Runs are sequential and
    deterministic: the same frames give the same bytes every time.
    """

    def __init__(self, directory: str | Path, threads: int | None = None):
        self.directory = Path(directory)
        spec_path = self.directory / "preprocess.json"
        try:
            self.spec: dict = json.loads(spec_path.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(
                f"{self.directory} is not a `prfusion export onnx` directory ({spec_path}: {err})"
            ) from err
        if self.spec.get("format") != PREPROCESS_FORMAT:
            raise ValueError(f"{spec_path} is not {PREPROCESS_FORMAT!r}")
        self.config = PreprocessConfig.from_dict(self.spec["preprocess"])
        self.variant: str = self.spec["variant"]
        self.checkpoint_sha256: str = self.spec["checkpoint_sha256"]
        self.descriptor_dim: int = int(self.spec["descriptor"]["dim"])
        options = ort.SessionOptions()
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.inter_op_num_threads = 1
        if threads is not None:
            options.intra_op_num_threads = threads
        self.session = ort.InferenceSession(
            str(self.directory / self.spec["onnx"]["file"]), options, providers=["CPUExecutionProvider"]
        )
        self._input_names = {i.name for i in self.session.get_inputs()}

    @staticmethod
    def accepts(frame: PreparedFrame) -> bool:
        """Whether the graph computes this frame's descriptor: a query with both sensors."""
        return frame.has_image and frame.has_points and not frame.is_map

    def run(self, frames: Sequence[PreparedFrame]) -> np.ndarray:
        """B×dim float32 descriptors of prepared frames, in one graph run."""
        feeds = {k: v for k, v in collate_arrays(frames).items() if k in self._input_names}
        return self.session.run(None, feeds)[0]


__all__ = ["PREPROCESS_FORMAT", "ExportedGraph"]
