"""The sensor-quality block gate (config ``block_gate``): per frame, how much each descriptor block counts.

Why: a fused descriptor whose blocks all carry LiDAR information is only as good as the LiDAR; when the scan
is short-ranged, occluded or thinned the query should rank by the blocks that still see the place. The gate
reads cheap statistics of what each sensor delivered (how many 3D tokens, how far they reach, how much of
the azimuth they cover; the image's brightness, contrast and sharpness; with ``gate_features`` 2 also how much
of the image is without detail where a street scene has detail), and a small MLP turns them into one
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
QUALITY_FEATURES = 15  # what quality_features computes; a gate reads the first FEATURE_SETS[version]
FEATURE_SETS = {1: 12, 2: 15}  # config gate_features -> how many; 1 is the first shipped gate's set
# The sensors each descriptor block is built from; a block not named (f_GFM, the fused 2D) needs both.
BLOCK_SENSORS = {"3d": ("lidar",), "cam": ("camera",), "lidar": ("lidar",), "image": ("camera",)}


def block_sensors(name: str) -> tuple[str, ...]:
    return BLOCK_SENSORS.get(name, ("lidar", "camera"))


FLAT_GRADIENT = 0.02  # a pixel whose grey-level steps are all below this (of [-1, 1]-ish input) is flat
CONSTANT_GRADIENT = 0.004  # ... and constant below this: one colour, as paint, mud or a cap leaves it
DARK_GREY = -0.5  # grey level (same scale) below which a flat pixel counts as dark
DETAIL_CELLS = (6, 8)  # rows x columns of the grid "flat cells" is counted on


def quality_features(batch: Batch, max_range_m: float, max_tokens: int) -> torch.Tensor:
    """B×15 statistics of each frame's sensor data, each roughly in [0, 1] or [-1, 1].

    The last three (``gate_features`` 2) are there because the flat share alone cannot see a blotch:
    SynthTown's clean frames are a third to two thirds flat already (sky, walls). A blotch is flat where the
    scene is not: below the horizon (the grid's lower two thirds, where sky is not), of one colour (rendered
    and real surfaces keep sensor-level variation), and dark."""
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
    flat_map = (step_x < FLAT_GRADIENT) & (step_y < FLAT_GRADIENT)
    flat = flat_map.to(images.dtype).mean(dim=(1, 2))
    # 8x8-aligned steps against all steps: JPEG's block edges.
    blocky = step_x[:, :, 7::8].mean(dim=(1, 2)) / (step_x.mean(dim=(1, 2)) + 1e-6)
    image_ok = has_image.to(images.dtype)
    constant = ((step_x < CONSTANT_GRADIENT) & (step_y < CONSTANT_GRADIENT)).to(images.dtype).mean(dim=(1, 2))
    dark_flat = (flat_map & (grey[:, :-1, :-1] < DARK_GREY)).to(images.dtype).mean(dim=(1, 2))
    rows, cols = DETAIL_CELLS
    h, w = flat_map.shape[1] // rows * rows, flat_map.shape[2] // cols * cols
    cells = flat_map[:, :h, :w].to(images.dtype).reshape(-1, rows, h // rows, cols, w // cols)
    cells = cells.mean(dim=(2, 4))
    flat_cells_low = (cells[:, rows // 3 :] > 0.9).to(images.dtype).mean(dim=(1, 2))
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
            constant * image_ok,
            dark_flat * image_ok,
            flat_cells_low * image_ok,
        ],
        dim=1,
    )


class BlockGate(nn.Module):
    """Quality statistics -> one multiplier per descriptor block (see the module docstring)."""

    def __init__(
        self,
        blocks: tuple[str, ...],
        max_range_m: float,
        max_tokens: int,
        hidden: int = 32,
        gate_features: int = 1,
    ):
        super().__init__()
        self.max_range_m = max_range_m
        self.max_tokens = max_tokens
        self.features = FEATURE_SETS[gate_features]  # how many of quality_features' columns it reads
        self.mlp = nn.Sequential(nn.Linear(self.features, hidden), nn.ReLU(), nn.Linear(hidden, len(blocks)))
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
        weights = 2.0 * torch.sigmoid(self.mlp(feats[:, : self.features]))
        return weights.masked_fill(self.dropped(has_image, has_points), 0.0)

    def dropped(self, has_image: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
        """B×blocks: True where the frame lacks the one sensor a block is built from."""
        return (self.needs_image[None, :] & ~has_image[:, None]) | (
            self.needs_points[None, :] & ~has_points[:, None]
        )

    def fixed(self, has_image: torch.Tensor, has_points: torch.Tensor) -> torch.Tensor:
        """The multipliers of a frame that is not gated (a map frame under gate_queries_only): 1, and 0 for
        a block whose sensor the frame lacks."""
        return (~self.dropped(has_image, has_points)).float()
