"""The sensor-quality block gate (config ``block_gate``): per frame, how much each descriptor block counts.

Why: a fused descriptor whose blocks all carry LiDAR information is only as good as the LiDAR; when the scan
is short-ranged, occluded or thinned the query should rank by the blocks that still see the place. The gate
reads cheap statistics of what each sensor delivered (how many 3D tokens, how far they reach, how much of
the azimuth they cover; the image's brightness, contrast and sharpness), and a small MLP turns them into one
multiplier per block, ``2 sigmoid(z)`` in (0, 2), 1 at initialisation (its last layer starts at zero, so an
untrained gate is the plain ``block_weights`` descriptor). It acts on the unit-normalised blocks before the
whole descriptor is normalised, so a database frame (both sensors clean) and a query rank by the same
blocks in proportion to what the query's sensors are worth. A block built from a sensor the frame does not
have at all is dropped outright (multiplier 0), as late fusion drops it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from model.batch import Batch, presence

AZIMUTH_SECTORS = 16
FAR_M = 20.0  # tokens beyond this horizontal range count as "far" coverage
QUALITY_FEATURES = 12
# The sensors each descriptor block is built from; a block not named (f_GFM, the fused 2D) needs both.
BLOCK_SENSORS = {"3d": ("lidar",), "cam": ("camera",), "lidar": ("lidar",)}


def block_sensors(name: str) -> tuple[str, ...]:
    return BLOCK_SENSORS.get(name, ("lidar", "camera"))


FLAT_GRADIENT = 0.02  # a pixel whose grey-level steps are all below this (of [-1, 1]-ish input) is flat


def quality_features(batch: Batch, max_range_m: float, max_tokens: int) -> torch.Tensor:
    """B×12 statistics of each frame's sensor data, each roughly in [0, 1] or [-1, 1]."""
    has_image, has_points = presence(batch)
    mask = (batch.token_mask & has_points[:, None]).to(batch.token_xyz.dtype)
    count = mask.sum(dim=1)
    denom = count.clamp(min=1.0)
    x, y = batch.token_xyz[..., 0], batch.token_xyz[..., 1]
    horizontal = torch.sqrt(x * x + y * y + 1e-12) / max_range_m
    mean_range = (horizontal * mask).sum(dim=1) / denom
    max_range = (horizontal * mask).amax(dim=1)
    sector = ((torch.atan2(y, x) + math.pi) * (AZIMUTH_SECTORS / (2 * math.pi))).long()
    sector = sector.clamp(0, AZIMUTH_SECTORS - 1)
    one_hot = torch.nn.functional.one_hot(sector, AZIMUTH_SECTORS).to(mask.dtype)
    covered = ((one_hot * mask[..., None]).amax(dim=1)).mean(dim=1)
    far = mask * (horizontal * max_range_m > FAR_M).to(mask.dtype)
    far_covered = ((one_hot * far[..., None]).amax(dim=1)).mean(dim=1)
    images = batch.images
    grey = images.mean(dim=1)
    brightness = grey.mean(dim=(1, 2))
    contrast = grey.flatten(1).std(dim=1)
    step_x = (grey[:, :, 1:] - grey[:, :, :-1]).abs()[:, :-1, :]
    step_y = (grey[:, 1:, :] - grey[:, :-1, :]).abs()[:, :, :-1]
    sharpness = step_x.mean(dim=(1, 2)) + step_y.mean(dim=(1, 2))
    # Blur, a blotch on the lens and heavy JPEG blocking all leave large areas without detail.
    flat = ((step_x < FLAT_GRADIENT) & (step_y < FLAT_GRADIENT)).to(images.dtype).mean(dim=(1, 2))
    # 8x8-aligned steps against all steps: JPEG's block edges.
    blocky = step_x[:, :, 7::8].mean(dim=(1, 2)) / (step_x.mean(dim=(1, 2)) + 1e-6)
    image_ok = has_image.to(images.dtype)
    return torch.stack(
        [
            count / max_tokens,
            mean_range,
            max_range,
            covered,
            far_covered,
            brightness * image_ok,
            contrast * image_ok,
            sharpness * image_ok,
            flat * image_ok,
            (blocky - 1.0).clamp(-1.0, 3.0) * image_ok,
            image_ok,
            has_points.to(images.dtype),
        ],
        dim=1,
    )


class BlockGate(nn.Module):
    """Quality statistics -> one multiplier per descriptor block (see the module docstring)."""

    def __init__(self, blocks: tuple[str, ...], max_range_m: float, max_tokens: int, hidden: int = 32):
        super().__init__()
        self.max_range_m = max_range_m
        self.max_tokens = max_tokens
        self.mlp = nn.Sequential(
            nn.Linear(QUALITY_FEATURES, hidden), nn.ReLU(), nn.Linear(hidden, len(blocks))
        )
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)
        # A block built from one sensor only is dropped when the frame lacks that sensor.
        only = [block_sensors(name) for name in blocks]
        self.register_buffer("needs_image", torch.tensor([o == ("camera",) for o in only]), persistent=False)
        self.register_buffer("needs_points", torch.tensor([o == ("lidar",) for o in only]), persistent=False)

    def forward(self, batch: Batch) -> torch.Tensor:
        """B×blocks multipliers."""
        feats = quality_features(batch, self.max_range_m, self.max_tokens)
        return self.weigh(feats, *presence(batch))

    def weigh(self, feats: torch.Tensor, has_image: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
        """B×blocks multipliers from precomputed ``quality_features``: what `model.gate_fit` fits the gate
        through without running the network again."""
        weights = 2.0 * torch.sigmoid(self.mlp(feats))
        dropped = (self.needs_image[None, :] & ~has_image[:, None]) | (
            self.needs_points[None, :] & ~has_points[:, None]
        )
        return weights.masked_fill(dropped, 0.0)
