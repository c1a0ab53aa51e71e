"""PlaceNet assembly: zero-initialised fusion branches and the experimental descriptor switches."""

import pytest
import torch

from model.batch import collate
from model.config import load_config
from model.network import PlaceNet
from model.preprocess import prepare_frame
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY


def _net(variant: str, **overrides) -> PlaceNet:
    torch.manual_seed(0)
    config = load_config(variant, {**TINY, "normalize_descriptor": False, **overrides})
    return PlaceNet(config).eval()


def _batch(net: PlaceNet):
    frames = [synthetic_frame(s) for s in range(2)]
    pre = net.preprocess_config
    return collate([prepare_frame(img, pts, SYNTHTOWN_CALIBRATION, pre) for img, pts in frames])


def _with_backbones_of(target: PlaceNet, source: PlaceNet) -> PlaceNet:
    shared = {
        k: v
        for k, v in source.state_dict().items()
        if k.split(".")[0] in ("image_backbone", "point_backbone", "gem_2d", "gem_3d")
    }
    target.load_state_dict(shared, strict=False)
    return target


def test_zero_initialised_fusion_starts_as_late_fusion():
    """With fusion_zero_init every GFM / LFM / NDM branch is the identity at initialisation: the 2D and
    3D blocks of an untrained PRFusion++ equal late fusion's with the same backbones."""
    late = _net("late-fusion")
    batch = _batch(late)
    with torch.no_grad():
        expected = late(batch)
        zero = _with_backbones_of(_net("prfusion++", fusion_zero_init=True), late)
        active = _with_backbones_of(_net("prfusion++", fusion_zero_init=False), late)
        c = TINY["channels"]
        assert torch.allclose(zero(batch)[:, c:], expected, atol=1e-6)
        assert not torch.allclose(active(batch)[:, c:], expected, atol=1e-3)


def test_zero_initialised_fusion_branches_still_learn():
    """Zero last layers are not dead: a few optimiser steps move every one of them (the first GFM's
    attention output only once the MLPs behind it have left zero)."""
    net = _net("prfusion++", fusion_zero_init=True).train()
    layers = [net.ndm.w_x] + [
        layer
        for module in (net.gfm_in, net.gfm_out, net.lfm)
        for layer in (module.attention.out, module.mlp_2d.fc2, module.mlp_3d.fc2)
    ]
    assert all(float(layer.weight.detach().abs().sum()) == 0.0 for layer in layers)
    optimizer = torch.optim.SGD(net.parameters(), lr=0.1)
    batch = _batch(net)
    for _ in range(3):
        optimizer.zero_grad()
        net(batch).pow(2).sum().backward()
        optimizer.step()
    assert all(float(layer.weight.detach().abs().sum()) > 0.0 for layer in layers)


def test_descriptor_fc_and_image_out_norm_switches_add_their_layers():
    plain = _net("late-fusion")
    switched = _net(
        "late-fusion", descriptor_fc=True, image_backbone={**TINY["image_backbone"], "out_norm": True}
    )
    assert isinstance(switched.fc_2d, torch.nn.Linear) and isinstance(switched.fc_3d, torch.nn.Linear)
    assert isinstance(switched.image_backbone.out_norm, torch.nn.BatchNorm2d)
    assert isinstance(plain.fc_2d, torch.nn.Identity)
    assert isinstance(plain.image_backbone.out_norm, torch.nn.Identity)
    batch = _batch(plain)
    with torch.no_grad():
        assert switched(batch).shape == plain(batch).shape


def test_block_weights_make_squared_distance_the_weighted_sum_of_unit_block_distances():
    """With block_weights each block is unit-normalised and scaled: |a - b|^2 = sum_i w_i^2 |â_i - b̂_i|^2,
    whatever norm the network gave each block (the same weights as the unweighted net's blocks)."""
    weights = {"f_gfm": 0.25, "2d": 0.5, "3d": 1.0}
    plain = _net("prfusion++")
    weighted = _net("prfusion++", block_weights=weights)
    weighted.load_state_dict(plain.state_dict())
    batch = _batch(plain)
    c = TINY["channels"]
    with torch.no_grad():
        raw, out = plain(batch), weighted(batch)
    expected = 0.0
    for i, name in enumerate(("f_gfm", "2d", "3d")):
        block = torch.nn.functional.normalize(raw[:, i * c : (i + 1) * c], dim=1)
        assert torch.allclose(out[:, i * c : (i + 1) * c].norm(dim=1), torch.full((2,), weights[name]))
        expected = expected + weights[name] ** 2 * (block[0] - block[1]).pow(2).sum()
    assert torch.allclose((out[0] - out[1]).pow(2).sum(), expected, atol=1e-5)


def test_block_weights_name_only_the_variants_blocks():
    with pytest.raises(ValueError, match="block_weights"):
        load_config("late-fusion", {**TINY, "block_weights": {"f_gfm": 1.0}})
    with pytest.raises(ValueError, match="weight 0"):
        load_config("points", {**TINY, "block_weights": {"3d": 0.0}})


def test_evaluate_reweighing_matches_a_network_built_with_those_block_weights():
    """`model.evaluate --block-weights` re-weighs stored embeddings exactly as the config key would."""
    from model.evaluate import weigh_blocks
    from model.network import block_columns

    weights = {"f_gfm": 0.2, "2d": 0.3, "3d": 1.0}
    plain = _net("prfusion++", normalize_descriptor=True)
    weighted = _net("prfusion++", normalize_descriptor=True, block_weights=weights)
    weighted.load_state_dict(plain.state_dict())
    batch = _batch(plain)
    with torch.no_grad():
        raw, expected = plain(batch).numpy(), weighted(batch).numpy()
    reweighed = weigh_blocks(raw, block_columns(plain.config), weights)
    assert abs(reweighed - expected).max() < 1e-5
