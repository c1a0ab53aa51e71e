"""The tiny model config of the model tests (no trained weights needed)."""

from __future__ import annotations

TINY = {
    "channels": 32,
    "image_backbone": {"widths": [8, 16, 32]},
    "point_backbone": {"point_width": 16, "voxel_width": 16, "knn": 4, "message_layers": 1},
    "preprocess": {"max_points": 4000, "max_tokens_3d": 96},
    "diffusion": {"k": 5, "key_dim": 8},
    "gfm_tokens_2d": 4,
    "gfm_tokens_3d": 4,
    # Untrained stand-ins: with the default zero-initialised fusion branches every fusion module would
    # start as the identity, and the tests of what LFM / GFM / NDM do would see nothing.
    "fusion_zero_init": False,
}
