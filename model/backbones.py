"""The two modality backbones, small enough to run at tens of frames per second on 2 CPU cores.

Image: a plain CNN trained from scratch (no pretrained weights can be downloaded here), output
stride 8, c channels -> F2D (B×hw×c).
Points: per-voxel PointNet (point MLP, scatter-mean per 1 m voxel), a voxel MLP scatter-meaned
into coarser token voxels, then k-NN message passing over token centres -> F3D (B×N×c) + mask.
Scatter sums follow the canonical point order fixed in preprocessing, so they are order-independent.
"""

from __future__ import annotations

import torch
from torch import nn

from model.batch import Batch
from model.layers import gather_rows


def _conv_block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class ImageBackbone(nn.Module):
    """Three stride-2 stages (stride 8), each conv-stride-2 then conv; returns B×(h·w)×c and (h, w)."""

    def __init__(self, widths: list[int], out_norm: bool = False):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c_out in widths:
            layers += [_conv_block(c_in, c_out, 2), _conv_block(c_out, c_out, 1)]
            c_in = c_out
        self.body = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, c_in, 1)
        self.out_norm = nn.BatchNorm2d(c_in) if out_norm else nn.Identity()

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        fmap = self.out_norm(self.proj(self.body(images)))
        h, w = fmap.shape[-2:]
        return fmap.flatten(2).transpose(1, 2).contiguous(), (h, w)


def scatter_mean(
    values: torch.Tensor, index: torch.Tensor, size: int, segments: bool = False
) -> torch.Tensor:
    """Mean of ``values`` rows grouped by ``index`` into ``size`` rows (empty rows stay 0).

    ``segments``: ``index`` is non-decreasing (preprocessing orders points by voxel, voxels by token), so
    each group is one run summed as a difference of float64 prefix sums (within 1 ulp of float32). The
    exported graph uses it: ``index_add_`` exports as ScatterND(reduction=add), which onnxruntime's CPU
    kernel sums wrongly on 2 threads when indices repeat. Eager keeps ``index_add_`` (the shipped
    descriptors bit for bit).
    """
    if not segments:
        sums = values.new_zeros((size, values.shape[1])).index_add_(0, index, values)
        counts = values.new_zeros(size).index_add_(0, index, torch.ones_like(index, dtype=values.dtype))
        return sums / counts.clamp(min=1.0).unsqueeze(1)
    counts_long = torch.zeros(size, dtype=torch.long, device=index.device).scatter_add_(
        0, index, torch.ones_like(index)
    )
    counts = counts_long.to(values.dtype)
    ends = torch.cumsum(counts_long, 0)
    prefix = torch.cat(
        [values.new_zeros((1, values.shape[1]), dtype=torch.float64), torch.cumsum(values.double(), 0)]
    )
    sums = (prefix[ends] - prefix[ends - counts_long]).to(values.dtype)
    return sums / counts.clamp(min=1.0).unsqueeze(1)


def knn_indices(xyz: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    """B×N×k indices of each token's nearest valid tokens (itself included); padding never chosen
    while a frame has k valid tokens, and otherwise repeats the nearest valid ones."""
    dist = torch.cdist(xyz, xyz)
    dist = dist.masked_fill(~mask[:, None, :], float("inf"))
    k = min(k, xyz.shape[1])
    idx = dist.topk(k, dim=-1, largest=False).indices
    # Frames with fewer than k tokens: replace picks of padding by the token itself.
    picked_valid = torch.gather(mask[:, None, :].expand(-1, xyz.shape[1], -1), 2, idx)
    self_idx = torch.arange(xyz.shape[1], device=xyz.device)[None, :, None].expand_as(idx)
    return torch.where(picked_valid, idx, self_idx)


class MessagePassing(nn.Module):
    """h_i <- h_i + W_o max_j relu(W_m h_j + W_p (p_j - p_i)) over the k nearest tokens j."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.msg = nn.Linear(channels, channels)
        self.pos = nn.Linear(3, channels, bias=False)
        self.out = nn.Linear(channels, channels)

    def forward(self, h: torch.Tensor, offsets: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        """``offsets``: B×N×k×3 (p_j - p_i) / 10 m of each token's neighbours (``neighbour_offsets``)."""
        messages = gather_rows(self.msg(self.norm(h)), knn).add_(self.pos(offsets))
        # max_j relu(x_j) = relu(max_j x_j) exactly: one relu per token instead of one per neighbour.
        return h + self.out(torch.relu(messages.amax(dim=2)))


def neighbour_offsets(xyz: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
    """B×N×k×3 offsets (p_j - p_i) / 10 m from each token to its neighbours, for every message layer."""
    return (gather_rows(xyz, knn) - xyz.unsqueeze(2)) / 10.0


class PointBackbone(nn.Module):
    def __init__(self, channels: int, point_width: int, voxel_width: int, knn: int, message_layers: int):
        super().__init__()
        self.knn = knn
        self.point_mlp = nn.Sequential(nn.Linear(6, point_width), nn.ReLU(inplace=True))
        self.voxel_mlp = nn.Sequential(
            nn.Linear(point_width + 4, voxel_width),
            nn.ReLU(inplace=True),
            nn.Linear(voxel_width, voxel_width),
            nn.ReLU(inplace=True),
        )
        self.token_mlp = nn.Sequential(
            nn.Linear(voxel_width + 4, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels)
        )
        self.layers = nn.ModuleList(MessagePassing(channels) for _ in range(message_layers))
        self.norm = nn.LayerNorm(channels)
        # True while exporting (model/export.py): sums as segments of the sorted indices (scatter_mean).
        self.segment_sums = False

    def neighbours(self, batch: Batch) -> torch.Tensor:
        """B×N×knn indices of each token's nearest tokens: the k-NN graph the message layers share."""
        return knn_indices(batch.token_xyz, batch.token_mask, self.knn)

    def forward(self, batch: Batch, knn: torch.Tensor | None = None) -> torch.Tensor:
        """``knn``: this batch's ``neighbours``, when another backbone with the same k computed them."""
        b, n = batch.token_mask.shape
        point = self.point_mlp(batch.point_feats)
        voxel = scatter_mean(point, batch.point_voxel, batch.voxel_feats.shape[0], self.segment_sums)
        voxel = self.voxel_mlp(torch.cat([voxel, batch.voxel_feats], dim=1))
        token = scatter_mean(voxel, batch.voxel_token, b * n, self.segment_sums).view(b, n, -1)
        h = self.token_mlp(torch.cat([token, batch.token_feats], dim=-1))
        if self.layers:
            knn = self.neighbours(batch) if knn is None else knn
            offsets = neighbour_offsets(batch.token_xyz, knn)
            for layer in self.layers:
                h = layer(h, offsets, knn)
        return self.norm(h) * batch.token_mask.unsqueeze(-1)
