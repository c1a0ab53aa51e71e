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
from model.batch import Batch, presence
from model.config import ModelConfig
from model.efficientnet import PretrainedImageBackbone
from model.fusion import GlobalFusion, LocalFusion, NeuralDiffusion
from model.gate import BlockGate
from model.layers import GeM
from model.preprocess import PreprocessConfig


def block_columns(config: ModelConfig) -> dict[str, slice]:
    """Column range of each named descriptor block."""
    c = config.channels
    return {name: slice(i * c, (i + 1) * c) for i, name in enumerate(config.descriptor_blocks)}


def descriptor_dim(config: ModelConfig) -> int:
    return config.channels * len(config.descriptor_blocks)


def _point_backbone(config: ModelConfig) -> PointBackbone:
    pb = config.point_backbone
    return PointBackbone(
        config.channels,
        point_width=pb.point_width,
        voxel_width=pb.voxel_width,
        knn=pb.knn,
        message_layers=pb.message_layers,
    )


class PlaceNet(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c = config.channels
        self.head = config.head
        self.preprocess_config: PreprocessConfig = config.preprocess
        self.descriptor_dim = descriptor_dim(config)
        grid = self.preprocess_config.feature_grid
        if config.uses_images:
            if config.image_backbone_kind == "efficientnet-lite0":
                self.image_backbone = PretrainedImageBackbone(c, config.image_cut_stride, grid)
            else:
                backbone = config.image_backbone
                self.image_backbone = ImageBackbone(list(backbone.widths), backbone.out_norm)
            self.gem_2d = GeM()
            self.fc_2d = nn.Linear(c, c) if config.descriptor_fc else nn.Identity()
        if config.uses_points:
            self.point_backbone = _point_backbone(config)
            self.gem_3d = GeM()
            self.fc_3d = nn.Linear(c, c) if config.descriptor_fc else nn.Identity()
        self.gem_cam = self.fc_cam = self.block_gate = None
        if config.camera_block:
            # The camera's own block: the image features pooled before fusion mixes the LiDAR into them.
            self.gem_cam = GeM()
            self.fc_cam = nn.Linear(c, c)
            nn.init.eye_(self.fc_cam.weight)  # starts as the plain GeM pool, as an image-gem's descriptor
            nn.init.zeros_(self.fc_cam.bias)
        self.lidar_backbone = self.gem_lidar = None
        if config.lidar_block:
            # The LiDAR's own block: a second point backbone that fusion never touches (the points model's),
            # or with expert_backbones the frozen point backbone's features before fusion.
            self.lidar_backbone = None if config.expert_backbones else _point_backbone(config)
            self.gem_lidar = GeM()
        self.image_expert = self.gem_image = None
        if config.image_block:
            # The camera's own block: a second image backbone that fusion never touches (image-gem-lite0's),
            # or with expert_backbones the frozen image backbone's features before fusion.
            self.image_expert = (
                None if config.expert_backbones else PretrainedImageBackbone(c, config.image_cut_stride, grid)
            )
            self.gem_image = GeM()
        if config.expert_backbones:  # the single-sensor models' backbones and pooling, kept as they are
            for module in (self.image_backbone, self.point_backbone, self.gem_image, self.gem_lidar):
                module.requires_grad_(False)
        if config.block_gate:
            pre = self.preprocess_config
            self.block_gate = BlockGate(
                config.descriptor_blocks,
                pre.max_range_m,
                pre.max_tokens_3d,
                gate_features=config.gate_features,
            )
        self.missing_2d = self.missing_3d = None
        if self.head == "fusion" and config.missing_sensor_path:
            # Learned stand-ins for a missing sensor: one token per image-grid cell, one 3D token.
            self.missing_2d = nn.Parameter(0.02 * torch.randn(1, grid[0] * grid[1], c))
            self.missing_3d = nn.Parameter(0.02 * torch.randn(1, 1, c))
        self.gfm_in = self.gfm_out = self.lfm = self.ndm = None
        if self.head == "fusion":
            att = config.attention
            if config.gfm:
                gfm = dict(
                    tokens_2d=config.gfm_tokens_2d,
                    tokens_3d=config.gfm_tokens_3d,
                    gate=config.gfm_gate,
                    merge=config.gfm_merge,
                    unit_tokens=config.gfm_unit_tokens,
                )
                self.gfm_in = GlobalFusion(c, att, **gfm)
                self.gfm_out = GlobalFusion(c, att, **gfm)
            if config.lfm:
                self.lfm = LocalFusion(c, att, grid, config.lfm_window)
            if config.ndm:
                nd = config.diffusion
                self.ndm = NeuralDiffusion(c, nd.k, nd.key_dim, nd.solver, nd.steps)
            if config.fusion_zero_init:
                self._zero_fusion_branches()

    def train(self, mode: bool = True) -> PlaceNet:
        super().train(mode)
        if self.config.expert_backbones:  # frozen: inference behaviour in training too
            self.image_backbone.eval()
            self.point_backbone.eval()
        return self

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
        f2d = self.image_backbone(batch.images)[0] if self.config.uses_images else None
        knn = None
        if self.config.uses_points and self.lidar_backbone is not None and self.point_backbone.layers:
            # Both point backbones read the same token graph (the same k): build it once.
            knn = self.point_backbone.neighbours(batch)
        f3d = self.point_backbone(batch, knn) if self.config.uses_points else None
        f_image, f_lidar = f2d, f3d  # the backbones' features, before a stand-in or fusion replaces them
        has_calib = batch.has_calib
        if self.missing_2d is not None and self.missing_3d is not None:
            has_image, has_points = presence(batch)
            f2d = torch.where(has_image[:, None, None], f2d, self.missing_2d.expand_as(f2d))
            stand_in = self.missing_3d * mask[..., None]
            f3d = torch.where(has_points[:, None, None], f3d, stand_in)
            # The LFM needs both sensors: a frame missing one gets no local fusion.
            has_calib = has_calib & has_image & has_points
        f_cam = f2d
        if self.head == "fusion":
            if self.gfm_in is not None:
                f2d, f3d, _ = self.gfm_in(f2d, f3d, mask)
            if self.lfm is not None:
                f2d, f3d = self.lfm(f2d, f3d, batch.token_cell, mask, has_calib)
            if self.ndm is not None:
                f2d = self.ndm(f2d)
            if self.gfm_out is not None:
                f2d, f3d, f_gfm = self.gfm_out(f2d, f3d, mask)
                if self.config.descriptor_gfm:
                    parts.append(f_gfm)
        if f2d is not None:
            parts.append(self.fc_2d(self.gem_2d(f2d)))
        if f3d is not None:
            parts.append(self.fc_3d(self.gem_3d(f3d, mask)))
        if self.gem_cam is not None and self.fc_cam is not None:
            parts.append(self.fc_cam(self.gem_cam(f_cam)))
        if self.gem_lidar is not None:
            if self.lidar_backbone is not None:
                f_lidar = self.lidar_backbone(batch, knn)
            lidar = self.gem_lidar(f_lidar, mask)
            parts.append(torch.where(presence(batch)[1][:, None], lidar, torch.zeros_like(lidar)))
        if self.gem_image is not None:
            if self.image_expert is not None:
                f_image = self.image_expert(batch.images)[0]
            image = self.gem_image(f_image)
            parts.append(torch.where(presence(batch)[0][:, None], image, torch.zeros_like(image)))
        if self.head == "late" and (batch.has_image is not None or batch.has_points is not None):
            # A missing sensor's block is zero, so the (normalised) descriptor is the present block alone,
            # unit length like any other: docs/MODEL.md § "Queries with one sensor missing".
            has_image, has_points = presence(batch)
            parts = [parts[0] * has_image[:, None], parts[1] * has_points[:, None]]
        weights = self.config.block_weights
        if weights is not None:
            names = self.config.descriptor_blocks
            parts = [
                weights.get(name, 0.0) * F.normalize(part, dim=1)
                for name, part in zip(names, parts, strict=True)
            ]
        if self.block_gate is not None:
            gate = self.block_gate(batch)
            if self.config.gate_queries_only and batch.is_map is not None:
                gate = torch.where(batch.is_map[:, None], self.block_gate.fixed(*presence(batch)), gate)
            parts = [part * gate[:, b : b + 1] for b, part in enumerate(parts)]
        descriptor = torch.cat(parts, dim=1)
        if self.config.normalize_descriptor:
            descriptor = F.normalize(descriptor, dim=1)
        return descriptor
