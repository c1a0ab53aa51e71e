"""The descriptor model as the service uses it: load a checkpoint, turn frames into descriptors.

``embed`` is deterministic (eval mode, no random token sampling, canonical point order) and
micro-batches internally, so any number of frames can be passed.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from model.batch import collate
from model.checkpoint import DEFAULT_CHECKPOINT, build_model, file_sha256, read_checkpoint
from model.config import CAMERA, LIDAR, ModelConfig
from model.preprocess import FramePoints, PreparedFrame, PreprocessConfig, prepare_frame
from sensordata.geometry import Calibration

if TYPE_CHECKING:
    from model.graph import ExportedGraph

# Arithmetic of the forward pass: "fp32", or "bf16" autocast (matmuls and convolutions in bfloat16, on
# CPUs with AMX / AVX-512-BF16 markedly faster; descriptors drift from fp32 by ~1e-3, docs/BENCHMARKS.md).
PRECISIONS = ("fp32", "bf16")

log = logging.getLogger("prfusion.model")


def native_bf16(device: str) -> bool:
    """Whether ``device`` computes bfloat16 in hardware. On a CPU without AVX-512-BF16 or AMX (e.g. an
    AVX2-only AMD EPYC) oneDNN emulates it and a bf16 forward pass runs ~8x slower than fp32."""
    if torch.device(device).type != "cpu":
        return True
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch build without oneDNN
        return False


_BLANK_IMAGE = np.zeros((8, 8, 3), np.uint8)
_NO_POINTS = np.zeros((0, 4), np.float32)


class Embedder:
    """Frames (image, points, rig) -> descriptors, for one checkpoint."""

    def __init__(
        self,
        model: torch.nn.Module,
        config: ModelConfig,
        checkpoint_sha256: str,
        device: str = "cpu",
        meta: dict | None = None,
        checkpoint_path: Path | None = None,
        precision: str = "fp32",
    ):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.precision = precision
        if precision == "bf16" and not native_bf16(device):
            log.warning(
                "precision bf16 on a CPU without native bfloat16 (AVX-512-BF16 / AMX): the forward pass runs "
                "several times slower than fp32 here; set PRFUSION_PRECISION=fp32 (docs/BENCHMARKS.md)"
            )
        self.model = model.to(device).eval()
        self.config = config
        self.device = device
        self.meta = meta or {}
        self.checkpoint_path = checkpoint_path
        self.variant: str = config.variant
        self.descriptor_dim: int = int(model.descriptor_dim)
        self.checkpoint_sha256: str = checkpoint_sha256
        self.uses_calibration: bool = config.uses_calibration
        # Forward passes of at most 8 frames: per-frame network cost is near its lowest from 2 to 8 on the
        # 2-core CPU and rises beyond (docs/experiments/2026-12-14-network-speed.md).
        self.max_batch: int = 8
        self.preprocess_config: PreprocessConfig = config.preprocess
        self.graph: ExportedGraph | None = None  # use_graph: an onnxruntime export for two-sensor queries
        self._uses_images = config.uses_images
        self._uses_points = config.uses_points
        # The sensor sets it answers from, the full set first (ModelConfig.sensor_sets).
        self.sensor_sets: tuple[tuple[str, ...], ...] = config.sensor_sets
        # True: a map (enrolment) frame gets another descriptor than the same frame as a query (config
        # gate_queries_only), so callers must say which a frame is (``is_map``).
        self.map_frames_differ: bool = config.gate_queries_only  # needs block_gate (ModelConfig)

    @classmethod
    def load(
        cls, checkpoint: str | Path | None = None, device: str = "cpu", precision: str = "fp32"
    ) -> Embedder:
        """Load a checkpoint (None: the served default, model.checkpoint.DEFAULT_CHECKPOINT)."""
        path = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        payload = read_checkpoint(path)
        model = build_model(payload["config"])
        missing, unexpected = model.load_state_dict(payload["state_dict"], strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{path}: weights do not match its config "
                f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
            )
        return cls(model, payload["config"], file_sha256(path), device, payload.get("meta"), path, precision)

    def lfm_applied(self, calib: Calibration | None) -> bool:
        """Whether local (calibrated) fusion runs for a frame: False is PRFusion++'s no-rig fallback."""
        return self.uses_calibration and calib is not None

    def sensors_used(self, has_image: bool, has_points: bool) -> tuple[str, ...]:
        """The sensors a frame's descriptor comes from: those sent that this model reads. ValueError when
        the model cannot answer without a sensor that is missing."""
        sent = tuple(name for name, has in ((CAMERA, has_image), (LIDAR, has_points)) if has)
        if sent not in self.sensor_sets:
            missing = " and ".join(name for name in (CAMERA, LIDAR) if name not in sent) or "nothing"
            answers = "; ".join(" + ".join(s) for s in self.sensor_sets)
            raise ValueError(
                f"model {self.variant} cannot answer without the {missing}: it answers from {answers}"
            )
        reads = {CAMERA: self._uses_images, LIDAR: self._uses_points}
        return tuple(name for name in sent if reads[name])

    def prepare(
        self,
        image: np.ndarray | None,
        points: np.ndarray | None,
        calib: Calibration | None,
        is_map: bool = False,
    ) -> PreparedFrame:
        """Shared preprocessing of one frame; unused modalities are replaced by a blank stand-in, and a
        missing sensor (None) is flagged for the network (``sensors_used`` says whether it can answer).
        ``is_map``: an enrolment frame, which a ``map_frames_differ`` model describes ungated."""
        self.sensors_used(image is not None, points is not None)
        image = image if self._uses_images else _BLANK_IMAGE
        points = points if self._uses_points else _NO_POINTS
        calib = calib if self.uses_calibration else None
        frame = prepare_frame(image, points, calib, self.preprocess_config)
        return dataclasses.replace(frame, is_map=True) if is_map else frame

    def use_graph(self, directory: str | Path, threads: int | None = None) -> None:
        """Answer the frames an export of this checkpoint computes (``prfusion export onnx``; queries with
        both sensors, model/graph.py) on onnxruntime; the others stay in torch. Descriptors agree with
        torch's to float rounding (``prfusion export onnx`` reports the largest difference)."""
        if self.precision != "fp32":
            raise ValueError(f"an exported graph computes in fp32, not in {self.precision}")
        if torch.device(self.device).type != "cpu":
            raise ValueError(f"an exported graph runs on the CPU, not on device {self.device}")
        from model.graph import ExportedGraph

        graph = ExportedGraph(directory, threads)
        if graph.checkpoint_sha256 != self.checkpoint_sha256:
            source = self.checkpoint_path or "CHECKPOINT"
            raise ValueError(
                f"{directory} holds an export of checkpoint {graph.checkpoint_sha256[:12]}… "
                f"({graph.variant}), but the model is {self.checkpoint_sha256[:12]}… ({self.variant}); "
                "export it again: "
                f"prfusion export onnx --checkpoint {source} --out {directory}"
            )
        self.graph = graph

    @property
    def runtime(self) -> str:
        """What computes the descriptors: "torch", or "onnxruntime" (two-sensor queries; the rest torch)."""
        return "onnxruntime" if self.graph is not None else "torch"

    def embed_prepared(self, frames: Sequence[PreparedFrame]) -> np.ndarray:
        out = np.zeros((len(frames), self.descriptor_dim), dtype=np.float32)
        graph = self.graph
        on_graph = [i for i, f in enumerate(frames) if graph is not None and graph.accepts(f)]
        in_torch = [i for i, f in enumerate(frames) if graph is None or not graph.accepts(f)]
        passes: list[tuple[list[int], Callable[[Sequence[PreparedFrame]], np.ndarray]]] = [
            (in_torch, self._forward)
        ]
        if graph is not None:
            passes.append((on_graph, graph.run))
        for indices, forward in passes:
            for start in range(0, len(indices), self.max_batch):
                chunk = indices[start : start + self.max_batch]
                out[chunk] = forward([frames[i] for i in chunk])
        return out

    @torch.inference_mode()
    def _forward(self, frames: Sequence[PreparedFrame]) -> np.ndarray:
        """One eager forward pass of at most ``max_batch`` frames."""
        bf16 = self.precision == "bf16"
        batch = collate(frames).to(self.device)
        with torch.autocast(torch.device(self.device).type, dtype=torch.bfloat16, enabled=bf16):
            descriptors = self.model(batch)
        if bf16:  # unit length again in fp32 (the last normalisation ran in bfloat16)
            descriptors = torch.nn.functional.normalize(descriptors.float(), dim=1)
        return descriptors.float().cpu().numpy()

    def embed(
        self,
        images: Sequence[np.ndarray | None],
        points: Sequence[np.ndarray | None],
        calibs: Sequence[Calibration | None],
        is_map: bool | Sequence[bool] = False,
    ) -> np.ndarray:
        """(B, descriptor_dim) float32 descriptors. images: H×W×3 uint8 RGB; points: N×3/N×4 in the
        LiDAR frame; calibs: each frame's rig or None (LFM skipped for that frame). An image or a scan may
        be None (that sensor missing) where ``sensor_sets`` allows it. ``is_map``: enrolment frames (one
        flag for all, or one per frame), described as the map is when ``map_frames_differ``."""
        if not (len(images) == len(points) == len(calibs)):
            raise ValueError(
                f"embed needs as many images, point clouds and calibrations; got "
                f"{len(images)}, {len(points)}, {len(calibs)}"
            )
        flags = [is_map] * len(images) if isinstance(is_map, bool) else list(is_map)
        if len(flags) != len(images):
            raise ValueError(f"embed got {len(flags)} is_map flags for {len(images)} frames")
        prepared = [
            self.prepare(i, p, c, m) for i, p, c, m in zip(images, points, calibs, flags, strict=True)
        ]
        return self.embed_prepared(prepared)


__all__ = ["PRECISIONS", "Embedder", "FramePoints", "PreparedFrame"]
