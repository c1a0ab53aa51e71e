"""The descriptor network as an ONNX graph for vehicles (CLI: `prfusion export onnx`, tools/export.py).

Writes ``DIR/model.onnx`` (opset 18, dynamic batch / point / voxel / token sizes; inputs named like
``model.batch.Batch``'s fields) and ``DIR/preprocess.json`` (everything the torch-free on-board
extractor, ``onboard/``, needs to turn a frame into those inputs: image size and normalisation, voxel
sizes, caps, the rig if the model fuses locally, the descriptor layout and the checkpoint's sha256).

The graph is exported with ``LocalFusion.compact_windows`` off (every window padded alike) and
``PointBackbone.segment_sums`` on: scatter means as segment sums over the
voxel-sorted points instead of ``index_add_``, whose ScatterND(reduction=add) onnxruntime's CPU kernel
computes wrongly on 2 threads when indices repeat (``check_graph`` refuses such a graph).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.backbones import PointBackbone
from model.batch import Batch, collate
from model.embedder import Embedder
from model.fusion import LocalFusion
from model.graph import PREPROCESS_FORMAT, ExportedGraph
from model.network import block_columns
from model.preprocess import PreparedFrame, prepare_frame
from sensordata.geometry import Calibration

OPSET = 18
INPUT_NAMES = (
    "images",
    "point_feats",
    "point_voxel",
    "voxel_feats",
    "voxel_token",
    "token_xyz",
    "token_feats",
    "token_mask",
    "token_cell",
    "has_calib",
)


class BatchInputs(nn.Module):
    """PlaceNet with the Batch fields as separate tensors: what an ONNX graph's inputs can be."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(
        self,
        images: torch.Tensor,
        point_feats: torch.Tensor,
        point_voxel: torch.Tensor,
        voxel_feats: torch.Tensor,
        voxel_token: torch.Tensor,
        token_xyz: torch.Tensor,
        token_feats: torch.Tensor,
        token_mask: torch.Tensor,
        token_cell: torch.Tensor,
        has_calib: torch.Tensor,
    ) -> torch.Tensor:
        return self.net(
            Batch(
                images,
                point_feats,
                point_voxel,
                voxel_feats,
                voxel_token,
                token_xyz,
                token_feats,
                token_mask,
                token_cell,
                has_calib,
            )
        )


def _example_frames(embedder: Embedder, calib: Calibration | None) -> list[PreparedFrame]:
    """Two different synthetic frames (tracing needs real sizes; the graph does not depend on them)."""
    rng = np.random.default_rng(0)
    frames = []
    for m in (3000, 5000):
        image = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
        ang, rad = rng.uniform(-np.pi / 4, np.pi / 4, m), rng.uniform(2.0, 50.0, m)
        z = rng.uniform(-1.8, 4.0, m)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), z, rng.random(m)], axis=1)
        frames.append(embedder.prepare(image, pts.astype(np.float32), calib))
    return frames


def _dynamic_shapes() -> tuple:
    batch, points, voxels, tokens = (torch.export.Dim(n) for n in ("batch", "points", "voxels", "tokens"))
    return (
        {0: batch},  # images
        {0: points},  # point_feats
        {0: points},  # point_voxel
        {0: voxels},  # voxel_feats
        {0: voxels},  # voxel_token
        {0: batch, 1: tokens},  # token_xyz
        {0: batch, 1: tokens},  # token_feats
        {0: batch, 1: tokens},  # token_mask
        {0: batch, 1: tokens},  # token_cell
        {0: batch},  # has_calib
    )


def scatter_add_nodes(model_path: str | Path) -> list[str]:
    """Names of the graph's ScatterND / ScatterElements nodes with reduction=add (ScatterND: wrong sums
    on onnxruntime's CPU kernel with repeated indices on 2 threads; ScatterElements: slow)."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    found = []
    for node in graph.node:
        if node.op_type in ("ScatterND", "ScatterElements"):
            reduction = next((a.s.decode() for a in node.attribute if a.name == "reduction"), "none")
            if reduction == "add" and (node.op_type == "ScatterND" or _is_float_scatter(node, graph)):
                found.append(f"{node.op_type}:{node.name}")
    return found


def _is_float_scatter(node, graph) -> bool:
    """Whether a ScatterElements adds floats (integer counts are exact and cheap; float rows are not)."""
    types = {vi.name: vi.type.tensor_type.elem_type for vi in list(graph.value_info) + list(graph.output)}
    return types.get(node.output[0]) in (1, 11)  # FLOAT, DOUBLE


def check_graph(model_path: str | Path) -> None:
    """Refuse a graph that sums with a scatter-add of float rows."""
    bad = scatter_add_nodes(model_path)
    if bad:
        raise RuntimeError(f"{model_path}: scatter-add nodes {bad}; onnxruntime sums them wrongly or slowly")


def preprocess_spec(embedder: Embedder, calib: Calibration | None) -> dict:
    """What the on-board extractor needs besides the graph (``DIR/preprocess.json``)."""
    config = embedder.config
    return {
        "format": PREPROCESS_FORMAT,
        "variant": embedder.variant,
        "checkpoint_sha256": embedder.checkpoint_sha256,
        "checkpoint_file": embedder.checkpoint_path.name if embedder.checkpoint_path else None,
        "preprocess": dataclasses.asdict(config.preprocess),
        "uses_images": config.uses_images,
        "uses_points": config.uses_points,
        "uses_calibration": config.uses_calibration,
        "rig": calib.to_dict() if calib is not None and config.uses_calibration else None,
        "descriptor": {
            "dim": embedder.descriptor_dim,
            "dtype": "float32",
            "l2_normalised": bool(config.normalize_descriptor),
            "blocks": {name: [cols.start, cols.stop] for name, cols in block_columns(config).items()}
            if config.descriptor_blocks
            else {},
        },
        "onnx": {"file": "model.onnx", "opset": OPSET, "inputs": list(INPUT_NAMES), "output": "descriptor"},
    }


def _set_export_mode(net: torch.nn.Module, exporting: bool) -> None:
    """Every point backbone sums by segments and the LFM pads every window alike while exporting."""
    for module in net.modules():
        if isinstance(module, PointBackbone):
            module.segment_sums = exporting
        elif isinstance(module, LocalFusion):
            module.compact_windows = not exporting  # data-dependent window counts do not export


def export_onnx(
    checkpoint: str | Path, out_dir: str | Path, calib: Calibration | None = None, verify: bool = True
) -> dict:
    """Export a checkpoint; returns the preprocess spec written beside the graph.

    ``calib`` is the rig the vehicle's frames come with (None: frames without a rig, no local fusion).
    ``verify`` runs the graph in onnxruntime on the example frames against eager torch.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    embedder = Embedder.load(checkpoint)
    net = embedder.model.eval()
    if embedder.config.head == "fusion":
        for solver_cfg in (embedder.config.attention, embedder.config.diffusion):
            if (solver_cfg.solver, solver_cfg.steps) != ("rk4", 1):
                raise ValueError(f"only the one-step rk4 exports (config has {solver_cfg})")
    frames = _example_frames(embedder, calib if embedder.uses_calibration else None)
    batch = collate(frames)
    inputs = tuple(getattr(batch, name) for name in INPUT_NAMES)
    wrapper = BatchInputs(net).eval()
    _set_export_mode(net, True)
    try:
        with torch.inference_mode(False), torch.no_grad():
            program = torch.onnx.export(
                wrapper,
                inputs,
                dynamo=True,
                opset_version=OPSET,
                input_names=list(INPUT_NAMES),
                output_names=["descriptor"],
                dynamic_shapes=_dynamic_shapes(),
                optimize=True,
                verbose=False,
            )
        model_path = out / "model.onnx"
        program.save(str(model_path), external_data=False)
    finally:
        _set_export_mode(net, False)
    check_graph(model_path)
    spec = preprocess_spec(embedder, calib)
    (out / "preprocess.json").write_text(json.dumps(spec, indent=2) + "\n")
    if verify:
        spec["verify_max_abs_diff"] = verify_export(out, embedder, frames)
    return spec


def verify_export(directory: Path, embedder: Embedder, frames: list[PreparedFrame]) -> float:
    """Max |ORT - eager| over the example frames (batched and one by one)."""
    graph = ExportedGraph(directory)
    return max(
        float(np.abs(graph.run(group) - embedder.embed_prepared(group)).max())
        for group in (frames, frames[:1], frames[1:])
    )


__all__ = ["INPUT_NAMES", "check_graph", "export_onnx", "prepare_frame", "scatter_add_nodes"]
