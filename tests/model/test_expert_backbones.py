"""expert_backbones: PRFusion++ fused on the frozen backbones of the two single-sensor models."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from model.batch import collate
from model.checkpoint import init_checkpoint
from model.config import TrainingConfig, load_config
from model.network import PlaceNet, block_columns
from model.preprocess import prepare_frame
from model.train import set_train_mode, warm_start
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY

LITE0 = {**TINY, "image_backbone_kind": "efficientnet-lite0", "image_cut_stride": 16}
# Without the gate, so the blocks can be compared with the single-sensor models' descriptors directly.
UNGATED = {**LITE0, "block_gate": False, "gate_queries_only": False, "normalize_descriptor": False}


def _batch(config):
    frames = [synthetic_frame(s) for s in range(2)]
    return collate([prepare_frame(i, p, SYNTHTOWN_CALIBRATION, config.preprocess) for i, p in frames])


@pytest.fixture(scope="module")
def experts(tmp_path_factory):
    """Untrained image-gem-lite0 and points checkpoints of the tiny size, and the fused network warm-started
    from them as the shipped config's init_from does."""
    root = tmp_path_factory.mktemp("experts")
    init_checkpoint(root / "image.pt", "image-gem-lite0", LITE0, seed=1)
    init_checkpoint(root / "points.pt", "points", TINY, seed=2)
    config = load_config("prfusion++-expert-backbones", UNGATED)
    torch.manual_seed(3)
    net = PlaceNet(config)
    warm_start(
        net,
        (
            f"{root / 'image.pt'}|image_backbone.=image_backbone.,gem_2d.=gem_image.",
            f"{root / 'points.pt'}|point_backbone.=point_backbone.,gem_3d.=gem_lidar.",
        ),
    )
    image = PlaceNet(load_config("image-gem-lite0", LITE0))
    image.load_state_dict(torch.load(root / "image.pt", weights_only=True)["state_dict"])
    points = PlaceNet(load_config("points", TINY))
    points.load_state_dict(torch.load(root / "points.pt", weights_only=True)["state_dict"])
    return net.eval(), image.eval(), points.eval()


def test_one_backbone_per_sensor_and_the_blocks_are_the_single_sensor_descriptors(experts):
    net, image, points = experts
    assert net.image_expert is None and net.lidar_backbone is None
    config = net.config
    batch = _batch(config)
    with torch.no_grad():
        fused = net(batch)
        want_image, want_lidar = image(batch), points(batch)
    columns, weights = block_columns(config), config.block_weights
    got_image = fused[:, columns["image"]] / weights["image"]
    got_lidar = fused[:, columns["lidar"]] / weights["lidar"]
    assert torch.allclose(got_image, F.normalize(want_image, dim=1), atol=1e-6)
    assert torch.allclose(got_lidar, F.normalize(want_lidar, dim=1), atol=1e-6)


def test_the_backbones_and_their_pools_stay_frozen_while_fusion_learns(experts):
    net = experts[0]
    set_train_mode(net, TrainingConfig(image_bn_adapt=True))
    try:
        assert net.training and not net.image_backbone.training and not net.point_backbone.training
        norms = [m for m in net.image_backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
        assert norms and not any(m.training for m in norms)
        net.zero_grad(set_to_none=True)
        net(_batch(net.config)).pow(2).sum().backward()
        frozen = [net.image_backbone, net.point_backbone, net.gem_image, net.gem_lidar]
        assert all(p.grad is None and not p.requires_grad for m in frozen for p in m.parameters())
        fusion = [p for m in net.fusion_modules() for p in m.parameters()]
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in fusion)
    finally:
        net.eval()


def test_expert_backbones_needs_both_own_blocks():
    with pytest.raises(ValueError, match="expert_backbones"):
        load_config("prfusion++-expert-backbones", {**UNGATED, "lidar_block": False})
