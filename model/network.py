"""PlaceNet: every variant's network, assembled from its config (model/config.py).

Fusion cascade (paper Fig. 2): backbones -> GFM -> (LFM) -> NDM -> GFM, descriptor
f = f_GFM || GeM(F2D) || GeM(F3D). Baselines reuse the same backbones and GeM heads, so variants
differ only in which modules the config switches on.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.backbones import ImageBackbone, PointBackbone
from model.batch import Batch
from model.config import descriptor_blocks, uses_images, uses_points
from model.efficientnet import PretrainedImageBackbone
from model.fusion import GlobalFusion, LocalFusion, NeuralDiffusion
from model.layers import GeM
from model.preprocess import PreprocessConfig


def block_columns(config: dict) -> dict[str, slice]:
    """Column range of each named descriptor block."""
    c = config["channels"]
    return {name: slice(i * c, (i + 1) * c) for i, name in enumerate(descriptor_blocks(config))}


def descriptor_dim(config: dict) -> int:
    return config["channels"] * len(descriptor_blocks(config))


class PlaceNet(nn.Module):
    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        c = config["channels"]
        self.head = config["head"]
        self.preprocess_config = PreprocessConfig.from_dict(config["preprocess"])
        self.descriptor_dim = descriptor_dim(config)
        grid = self.preprocess_config.feature_grid
        if uses_images(config):
            if config["image_backbone_kind"] == "efficientnet-lite0":
                self.image_backbone = PretrainedImageBackbone(c, config["image_cut_stride"], grid)
            else:
                self.image_backbone = ImageBackbone(**config["image_backbone"])
            self.gem_2d = GeM()
            self.fc_2d = nn.Linear(c, c) if config["descriptor_fc"] else nn.Identity()
        if uses_points(config):
            self.point_backbone = PointBackbone(c, **config["point_backbone"])
            self.gem_3d = GeM()
            self.fc_3d = nn.Linear(c, c) if config["descriptor_fc"] else nn.Identity()
        self.missing_2d = self.missing_3d = None
        if self.head == "fusion" and config["missing_sensor_path"]:
            # Learned stand-ins for a missing sensor: one token per image-grid cell, one 3D token.
            self.missing_2d = nn.Parameter(0.02 * torch.randn(1, grid[0] * grid[1], c))
            self.missing_3d = nn.Parameter(0.02 * torch.randn(1, 1, c))
        self.gfm_in = self.gfm_out = self.lfm = self.ndm = None
        if self.head == "fusion":
            att = config["attention"]
            if config["gfm"]:
                gate, merge, unit = config["gfm_gate"], config["gfm_merge"], config["gfm_unit_tokens"]
                gfm_args = (c, att, config["gfm_tokens_2d"], config["gfm_tokens_3d"], gate, merge, unit)
                self.gfm_in = GlobalFusion(*gfm_args)
                self.gfm_out = GlobalFusion(*gfm_args)
            if config["lfm"]:
                self.lfm = LocalFusion(c, att, grid, tuple(config["lfm_window"]))
            if config["ndm"]:
                nd = config["diffusion"]
                self.ndm = NeuralDiffusion(c, nd["k"], nd["key_dim"], nd["solver"], nd["steps"])
            if config["fusion_zero_init"]:
                self._zero_fusion_branches()

    def fusion_modules(self) -> list[nn.Module]:
        """The GFMs, LFM and NDM this config builds (none for the baselines)."""
        return [m for m in (self.gfm_in, self.lfm, self.ndm, self.gfm_out) if m is not None]

    def _zero_fusion_branches(self) -> None:
        """Zero the last layer of each fusion residual branch: at initialisation every fusion module is
        the identity on F2D / F3D (config ``fusion_zero_init``)."""
        last_layers = []
        for fusion in (self.gfm_in, self.gfm_out, self.lfm):
            if fusion is not None:
                last_layers += [fusion.attention.out, fusion.mlp_2d.fc2, fusion.mlp_3d.fc2]
        if self.ndm is not None:
            last_layers.append(self.ndm.w_x)
        for layer in last_layers:
            nn.init.zeros_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)

    def forward(self, batch: Batch) -> torch.Tensor:
        parts: list[torch.Tensor] = []
        mask = batch.token_mask
        f2d = self.image_backbone(batch.images)[0] if uses_images(self.config) else None
        f3d = self.point_backbone(batch) if uses_points(self.config) else None
        if self.missing_2d is not None and self.missing_3d is not None:
            f2d = torch.where(batch.has_image[:, None, None], f2d, self.missing_2d.expand_as(f2d))
            stand_in = self.missing_3d * mask[..., None]
            f3d = torch.where(batch.has_points[:, None, None], f3d, stand_in)
        if self.head == "fusion":
            if self.gfm_in is not None:
                f2d, f3d, _ = self.gfm_in(f2d, f3d, mask)
            if self.lfm is not None:
                calibrated = batch.has_calib & batch.has_image & batch.has_points
                f2d, f3d = self.lfm(f2d, f3d, batch.token_cell, mask, calibrated)
            if self.ndm is not None:
                f2d = self.ndm(f2d)
            if self.gfm_out is not None:
                f2d, f3d, f_gfm = self.gfm_out(f2d, f3d, mask)
                if self.config["descriptor_gfm"]:
                    parts.append(f_gfm)
        if f2d is not None:
            parts.append(self.fc_2d(self.gem_2d(f2d)))
        if f3d is not None:
            parts.append(self.fc_3d(self.gem_3d(f3d, mask)))
        if self.head == "late":
            # A missing sensor's block is zero, so the (normalised) descriptor is the present block alone,
            # unit length like any other: docs/MODEL.md § "Queries with one sensor missing".
            parts = [parts[0] * batch.has_image[:, None], parts[1] * batch.has_points[:, None]]
        weights = self.config["block_weights"]
        if weights is not None:
            names = descriptor_blocks(self.config)
            parts = [
                weights.get(name, 0.0) * F.normalize(part, dim=1)
                for name, part in zip(names, parts, strict=True)
            ]
        descriptor = torch.cat(parts, dim=1)
        if self.config["normalize_descriptor"]:
            descriptor = F.normalize(descriptor, dim=1)
        return descriptor
