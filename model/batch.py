"""Collating prepared frames into one padded batch of tensors for the network.

Points and voxels are ragged, so they are concatenated with global indices; 3D tokens are padded
to the largest frame with a mask. Every module masks padding, so a frame's descriptor does not
depend on what else is in its batch (to float tolerance).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch

from model.preprocess import PreparedFrame, collate_arrays


@dataclass
class Batch:
    images: torch.Tensor  # B×3×H×W
    point_feats: torch.Tensor  # ΣP×6
    point_voxel: torch.Tensor  # ΣP, index into voxel rows
    voxel_feats: torch.Tensor  # ΣM×4
    voxel_token: torch.Tensor  # ΣM, index into the flattened B×N token grid
    token_xyz: torch.Tensor  # B×N×3
    token_feats: torch.Tensor  # B×N×4
    token_mask: torch.Tensor  # B×N bool, True for real tokens
    token_cell: torch.Tensor  # B×N int64 feature-grid cell, -1 for unseen or padding
    has_calib: torch.Tensor  # B bool: a rig was given (LFM runs only for these frames)
    # B bool: False where the camera / the LiDAR is missing (the images row is a zero stand-in / one zero
    # token stands in). None: every frame has both (the exported ONNX graph's inputs have no such flags).
    has_image: torch.Tensor | None = None
    has_points: torch.Tensor | None = None
    # B bool: True for map (enrolment) frames, which a gate_queries_only model does not gate. None: queries.
    is_map: torch.Tensor | None = None

    @property
    def size(self) -> int:
        return int(self.images.shape[0])

    def to(self, device: str | torch.device) -> Batch:
        return Batch(
            **{
                f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                for f in fields(self)
            }
        )


def presence(batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Per frame, whether it has its image and its points (a Batch without the flags has both)."""
    present = torch.ones_like(batch.has_calib)
    has_image = present if batch.has_image is None else batch.has_image
    has_points = present if batch.has_points is None else batch.has_points
    return has_image, has_points


def collate(frames: Sequence[PreparedFrame]) -> Batch:
    """The numpy batch of ``collate_arrays`` (shared with the on-board extractor) as tensors."""
    return Batch(**{name: torch.from_numpy(array) for name, array in collate_arrays(frames).items()})
