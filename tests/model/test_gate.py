"""The camera-only block and the sensor-quality block gate (model/gate.py: camera_block, block_gate)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from model.augment import darken_image
from model.batch import collate
from model.checkpoint import build_model
from model.config import load_config
from model.embedder import Embedder
from model.gate import quality_features
from model.network import block_columns, descriptor_dim
from model.preprocess import prepare_frame
from sensordata.degrade import jpeg_recompress, limit_range, motion_blur, occlude_region, occlude_sector
from tests.helpers.model import TINY

GATED = {
    **TINY,
    "camera_block": True,
    "block_gate": True,
    "missing_sensor_path": True,
    "block_weights": {"f_gfm": 0.5, "2d": 1.0, "3d": 1.0, "cam": 1.0},
}


def _embedder(overrides: dict = GATED) -> Embedder:
    torch.manual_seed(0)
    config = load_config("prfusion++", overrides)
    return Embedder(build_model(config), config, "test")


def test_camera_block_is_a_fourth_block():
    config = load_config("prfusion++", GATED)
    assert config.descriptor_blocks == ("f_gfm", "2d", "3d", "cam")
    assert descriptor_dim(config) == 4 * config.channels


@pytest.mark.parametrize(
    ("variant", "overrides", "message"),
    [
        ("prfusion++", {"block_gate": True}, "needs block_weights"),
        ("late-fusion", {"camera_block": True}, "fusion head"),
        ("points", {"lidar_block": True}, "fusion head"),
        ("image-gem", {"block_gate": True, "block_weights": {"2d": 1.0}}, "fusion head"),
        ("prfusion++", {**GATED, "gate_features": 3}, "gate_features 3"),
    ],
)
def test_gate_and_camera_block_configs_are_checked(variant, overrides, message):
    with pytest.raises(ValueError, match=message):
        load_config(variant, overrides)


def _batch(frames, calib, cfg, **drop):
    prepared = [
        prepare_frame(None if drop.get("camera") else img, None if drop.get("lidar") else pts, calib, cfg)
        for img, pts in frames
    ]
    return collate(prepared)


def test_an_untrained_gate_keeps_every_block_and_drops_a_missing_sensors(frames, calib):
    model = _embedder().model
    cfg = model.preprocess_config
    assert model.block_gate is not None
    with torch.no_grad():
        full = model.block_gate(_batch(frames, calib, cfg))
        no_lidar = model.block_gate(_batch(frames, calib, cfg, lidar=True))
        no_camera = model.block_gate(_batch(frames, calib, cfg, camera=True))
    blocks = list(model.config.descriptor_blocks)
    assert torch.all(full == 1.0)
    assert torch.all(no_lidar[:, blocks.index("3d")] == 0) and torch.all(
        no_lidar[:, blocks.index("cam")] == 1
    )
    assert torch.all(no_camera[:, blocks.index("cam")] == 0) and torch.all(
        no_camera[:, blocks.index("3d")] == 1
    )


def test_quality_features_see_what_a_degraded_sensor_lost(frames, calib):
    """A short-range scan reaches less far, an occluded one covers less azimuth, a dark image is darker."""
    cfg = load_config("prfusion++", GATED).preprocess
    image, points = frames[0]
    variants = [
        (image, points),
        (image, limit_range(points, 12.0)),
        (image, occlude_sector(points, 180.0, 0.0)),
        (darken_image(image, np.random.default_rng(0)), points),
        (motion_blur(image, 15), points),
    ]
    feats = quality_features(_batch(variants, calib, cfg), cfg.max_range_m, cfg.max_tokens_3d)
    full, short, occluded, dark, blurred = feats
    max_range, covered, brightness, sharpness = 2, 3, 5, 7
    assert short[max_range] < full[max_range] and short[0] < full[0]
    assert occluded[covered] < full[covered]
    assert dark[brightness] < full[brightness]
    assert blurred[sharpness] < full[sharpness]


def test_quality_features_see_a_blotch_and_jpeg_blocks(frames, calib):
    """On a detailed image, a lens blotch leaves flat pixels (of one dark colour, below the horizon too) and
    heavy JPEG 8x8 block edges."""
    cfg = load_config("prfusion++", GATED).preprocess
    points = frames[0][1]
    rng = np.random.default_rng(1)
    detailed = cv2.GaussianBlur(rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8), (3, 3), 0)
    variants = [detailed, occlude_region(detailed, 0.4, rng), jpeg_recompress(detailed, 5)]
    feats = quality_features(
        _batch([(v, points) for v in variants], calib, cfg), cfg.max_range_m, cfg.max_tokens_3d
    )
    flat, blocky = 8, 9
    assert feats[1, flat] > feats[0, flat] + 0.2
    assert feats[2, blocky] > feats[0, blocky] + 0.2
    assert torch.all(feats[:, 10:12] == 1)  # both sensors present
    constant, dark_flat, flat_cells_low = 12, 13, 14  # gate_features 2
    for column in (constant, dark_flat, flat_cells_low):
        assert feats[0, column] < 0.01 and feats[1, column] > 0.3


def test_gated_descriptors_do_not_depend_on_the_batch(frames, calib):
    emb = _embedder()
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    together = emb.embed(images, points, [calib] * 3)
    alone = np.concatenate([emb.embed([i], [p], [calib]) for i, p in zip(images, points, strict=True)])
    assert np.allclose(together, alone, atol=1e-5)
    assert np.allclose(np.linalg.norm(together, axis=1), 1.0, atol=1e-5)


def test_a_camera_only_query_has_no_lidar_block(frames, calib):
    emb = _embedder()
    images = [f[0] for f in frames]
    camera_only = emb.embed(images, [None] * 3, [calib] * 3)
    cols = block_columns(emb.config)
    assert np.all(camera_only[:, cols["3d"]] == 0)
    assert np.all(np.linalg.norm(camera_only[:, cols["cam"]], axis=1) > 0.1)
    assert emb.sensors_used(True, False) == ("camera",)


def test_darken_image_darkens_and_stays_uint8(frames):
    image = frames[0][0]
    dark = darken_image(image, np.random.default_rng(3))
    assert dark.dtype == np.uint8 and dark.shape == image.shape
    assert dark.mean() < 0.8 * image.mean()


def test_gate_loss_pulls_the_gate_towards_the_block_that_separates_places(calib):
    """Block "cam" puts each frame's positive at 0 and its negatives far; block "3d" is noise: one step on the
    gate's own loss raises cam's multiplier above 3d's."""
    from model.config import TrainingConfig
    from model.train import gate_loss
    from tests.helpers.frames import synthetic_frame

    model = _embedder().model
    cfg = model.preprocess_config
    frames = [synthetic_frame(s) for s in range(4)]
    batch = _batch(frames, calib, cfg)
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [200.0, 0.0], [201.0, 0.0]])
    cols = block_columns(model.config)
    c = model.config.channels
    descriptors = torch.randn(4, 4 * c, generator=torch.Generator().manual_seed(0))
    place = torch.zeros(4, c)
    place[:2, 0] = 1.0
    place[2:, 1] = 1.0
    descriptors[:, cols["cam"]] = place
    optimizer = torch.optim.SGD(model.block_gate.parameters(), lr=1.0)
    blocks = list(model.config.descriptor_blocks)
    loss = gate_loss(model, batch, descriptors, xy, TrainingConfig())
    assert loss.item() > 0
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        gate = model.block_gate(batch)
    assert torch.all(gate[:, blocks.index("cam")] > gate[:, blocks.index("3d")])


def test_gate_features_2_reads_the_three_detail_statistics_too(frames, calib):
    """A gate_features 2 gate has 15 inputs and answers to the last three; a version-1 gate ignores them (so
    checkpoints stored before the setting existed keep their descriptors)."""
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    for version, inputs in ((1, 12), (2, 15)):
        model = _embedder({**GATED, "gate_features": version}).model
        gate = model.block_gate
        assert gate.mlp[0].in_features == inputs
        torch.nn.init.normal_(gate.mlp[2].weight)  # a gate that is not the identity
        feats = quality_features(
            _batch(list(zip(images, points, strict=True)), calib, model.preprocess_config),
            model.preprocess_config.max_range_m,
            model.preprocess_config.max_tokens_3d,
        )
        moved = feats.clone()
        moved[:, 12:] += 1.0
        with torch.no_grad():
            same = torch.equal(
                gate.weigh(feats, *[torch.ones(3, dtype=torch.bool)] * 2),
                gate.weigh(moved, *[torch.ones(3, dtype=torch.bool)] * 2),
            )
        assert same == (version == 1)


def test_a_stored_config_without_gate_features_reads_the_first_set():
    from model.config import ModelConfig

    stored = load_config("prfusion++", GATED).to_dict()
    del stored["gate_features"]
    assert ModelConfig.from_stored(stored).gate_features == 1


QUERIES_ONLY = {**GATED, "gate_queries_only": True}


def _skewed(emb: Embedder) -> Embedder:
    """The embedder with a gate that no longer outputs 1 everywhere (an untrained one does)."""
    assert emb.model.block_gate is not None
    with torch.no_grad():
        emb.model.block_gate.mlp[2].bias.copy_(torch.tensor([1.5, -1.0, 0.5, -2.0]))
    return emb


def test_gate_queries_only_leaves_map_frames_ungated(frames, calib):
    """A map frame takes the fixed block_weights (the gate's output 1), a query the gate's multipliers;
    in one batch together each is described as if alone."""
    emb = _skewed(_embedder(QUERIES_ONLY))
    ungated = _embedder(QUERIES_ONLY)  # same weights, untrained gate: multipliers 1 for every frame
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    assert emb.map_frames_differ and not _embedder().map_frames_differ
    as_map = emb.embed(images, points, [calib] * 3, is_map=True)
    as_query = emb.embed(images, points, [calib] * 3)
    assert np.allclose(as_map, ungated.embed(images, points, [calib] * 3), atol=1e-5)
    assert not np.allclose(as_map, as_query, atol=1e-3)
    mixed = emb.embed(images, points, [calib] * 3, is_map=[True, False, True])
    assert np.allclose(mixed[[0, 2]], as_map[[0, 2]], atol=1e-5)
    assert np.allclose(mixed[1], as_query[1], atol=1e-5)


def test_without_gate_queries_only_map_and_query_frames_are_alike(frames, calib):
    emb = _skewed(_embedder())
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    as_map = emb.embed(images, points, [calib] * 3, is_map=True)
    assert np.allclose(as_map, emb.embed(images, points, [calib] * 3), atol=1e-6)


def test_gate_queries_only_map_frame_without_a_sensor_drops_its_blocks(frames, calib):
    emb = _skewed(_embedder(QUERIES_ONLY))
    images = [f[0] for f in frames]
    as_map = emb.embed(images, [None] * 3, [calib] * 3, is_map=True)
    assert np.all(as_map[:, block_columns(emb.config)["3d"]] == 0)


def test_image_block_is_an_efficientnet_of_its_own_and_needs_a_camera(frames, calib):
    overrides = {
        **GATED,
        "image_backbone_kind": "efficientnet-lite0",
        "image_block": True,
        "block_weights": {"f_gfm": 0.5, "2d": 1.0, "3d": 1.0, "cam": 1.0, "image": 1.0},
    }
    emb = _embedder(overrides)
    assert emb.config.descriptor_blocks == ("f_gfm", "2d", "3d", "cam", "image")
    assert emb.model.image_expert is not emb.model.image_backbone
    points = [f[1] for f in frames]
    lidar_only = emb.embed([None] * 3, points, [calib] * 3)
    assert np.all(lidar_only[:, block_columns(emb.config)["image"]] == 0)
    with pytest.raises(ValueError, match="image_backbone_kind must match"):
        load_config("prfusion++", {**overrides, "image_backbone_kind": "cnn"})
    with pytest.raises(ValueError, match="gate_queries_only needs block_gate"):
        load_config("prfusion++", {**TINY, "gate_queries_only": True})
