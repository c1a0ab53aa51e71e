"""The ImageNet-pretrained image branch: the wheel's weights map onto model/efficientnet.py one to one,
classify real photographs, and a config using the branch builds and runs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from model.batch import collate
from model.config import load_config
from model.efficientnet import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    EfficientNetLite0,
    PretrainedImageBackbone,
    blocks_for_stride,
    load_imagenet_state_dict,
)
from model.network import PlaceNet
from model.preprocess import prepare_frame
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY


@pytest.fixture(scope="module")
def classifier() -> EfficientNetLite0:
    net = EfficientNetLite0()
    net.load_imagenet()
    return net.eval()


def test_every_key_of_the_weights_file_is_used_with_its_shape():
    file_state = load_imagenet_state_dict()
    own = EfficientNetLite0().state_dict()
    assert set(file_state) == set(own)
    assert all(file_state[k].shape == own[k].shape for k in own)
    assert any(k.startswith("_blocks.15._depthwise_conv") for k in own)


@pytest.mark.parametrize(("stride", "blocks", "channels"), [(8, 5, 40), (16, 11, 112)])
def test_truncated_network_takes_the_first_blocks_of_the_file(stride, blocks, channels):
    assert blocks_for_stride(stride) == blocks
    backbone = PretrainedImageBackbone(32, stride, (15, 20))
    file_state = load_imagenet_state_dict()
    for key, value in backbone.body.state_dict().items():
        assert torch.equal(value, file_state[key]), key
    assert backbone.proj.in_channels == channels
    assert not any(k.startswith(f"_blocks.{blocks}.") for k in backbone.body.state_dict())


def _imagenet_input(image: np.ndarray) -> torch.Tensor:
    """Centre square crop, 224×224, the weights' [-1, 1] normalisation."""
    h, w = image.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    crop = cv2.resize(image[top : top + side, left : left + side], (224, 224), interpolation=cv2.INTER_AREA)
    x = (crop.astype(np.float32) / 255.0 - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)
    return torch.from_numpy(x.transpose(2, 0, 1).copy())[None]


@pytest.mark.parametrize(("photo", "classes"), [("chelsea", range(281, 286)), ("coffee", [967])])
def test_loaded_network_classifies_a_photograph(classifier, photo, classes):
    """chelsea: a tabby cat (ImageNet 281-285); coffee: a cup of espresso (967). scikit-image (the dev
    extra) ships the photographs."""
    skimage_data = pytest.importorskip("skimage.data")
    with torch.no_grad():
        logits = classifier(_imagenet_input(getattr(skimage_data, photo)()))
    assert int(logits.argmax()) in classes


def test_tf_same_padding_gives_ceil_of_input_over_stride():
    backbone = EfficientNetLite0(blocks=blocks_for_stride(16)).eval()
    with torch.no_grad():
        out = backbone.features(torch.zeros(1, 3, 120, 160))
    assert out.shape[-2:] == (8, 10)


@pytest.mark.parametrize("cut_stride", [8, 16])
def test_config_with_the_pretrained_branch_builds_and_runs(cut_stride):
    overrides = {**TINY, "image_backbone_kind": "efficientnet-lite0", "image_cut_stride": cut_stride}
    config = load_config("prfusion++-robust", overrides)
    net = PlaceNet(config).eval()
    pre = net.preprocess_config
    batch = collate([prepare_frame(*synthetic_frame(s), SYNTHTOWN_CALIBRATION, pre) for s in range(2)])
    with torch.no_grad():
        tokens, grid = net.image_backbone(batch.images)
        descriptors = net(batch)
    assert grid == pre.feature_grid
    assert tokens.shape == (2, grid[0] * grid[1], TINY["channels"])
    assert descriptors.shape == (2, net.descriptor_dim)
    assert torch.isfinite(descriptors).all()


def test_body_batchnorm_keeps_imagenet_statistics_in_training():
    backbone = PretrainedImageBackbone(32, 8, (15, 20)).train()
    before = backbone.body._bn0.running_mean.clone()
    backbone(torch.randn(4, 3, 120, 160))
    assert torch.equal(backbone.body._bn0.running_mean, before)
    assert backbone.proj.training
