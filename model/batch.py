"""Collating prepared frames into one padded batch of tensors for the network.

Points and voxels are ragged, so they are concatenated with global indices; 3D tokens are padded
to the largest frame with a mask. Every module masks padding, so a frame's descriptor does not
depend on what else is in its batch (to float tolerance).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from model.preprocess import PreparedFrame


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
    has_image: torch.Tensor  # B bool: False where the camera is missing (images row is a zero stand-in)
    has_points: torch.Tensor  # B bool: False where the LiDAR is missing (one zero token stands in)

    @property
    def size(self) -> int:
        return int(self.images.shape[0])

    def to(self, device: str | torch.device) -> Batch:
        return Batch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def collate(frames: Sequence[PreparedFrame]) -> Batch:
    if not frames:
        raise ValueError("cannot collate an empty list of frames")
    n_max = max(len(f.points.token_xyz) for f in frames)
    b = len(frames)
    token_xyz = np.zeros((b, n_max, 3), np.float32)
    token_feats = np.zeros((b, n_max, 4), np.float32)
    token_mask = np.zeros((b, n_max), bool)
    token_cell = np.full((b, n_max), -1, np.int64)
    point_voxel, voxel_token = [], []
    voxel_offset = 0
    for i, frame in enumerate(frames):
        p = frame.points
        n = len(p.token_xyz)
        token_xyz[i, :n] = p.token_xyz
        token_feats[i, :n] = p.token_feats
        token_mask[i, :n] = True
        token_cell[i, :n] = frame.token_cell
        point_voxel.append(p.point_voxel + voxel_offset)
        voxel_token.append(p.voxel_token + i * n_max)
        voxel_offset += len(p.voxel_feats)
    return Batch(
        images=torch.from_numpy(np.stack([f.image for f in frames])),
        point_feats=torch.from_numpy(np.concatenate([f.points.point_feats for f in frames])),
        point_voxel=torch.from_numpy(np.concatenate(point_voxel)),
        voxel_feats=torch.from_numpy(np.concatenate([f.points.voxel_feats for f in frames])),
        voxel_token=torch.from_numpy(np.concatenate(voxel_token)),
        token_xyz=torch.from_numpy(token_xyz),
        token_feats=torch.from_numpy(token_feats),
        token_mask=torch.from_numpy(token_mask),
        token_cell=torch.from_numpy(token_cell),
        has_calib=torch.tensor([f.has_calib for f in frames], dtype=torch.bool),
        has_image=torch.tensor([f.has_image for f in frames], dtype=torch.bool),
        has_points=torch.tensor([f.has_points for f in frames], dtype=torch.bool),
    )
