import numpy as np
import pytest
import torch

from model.augment import augment_image, augment_points
from model.data import PairSampler, TownFrames
from model.losses import batch_hard_triplet_loss, pairwise_distances
from model.recall import one_percent_n, recall_at_n, top1_hits
from sensordata.geometry import project_points


def test_batch_hard_triplet_loss_hand_computed():
    desc = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.5, 0.0], [3.0, 0.0]])
    pos = torch.tensor([[0.0, 0.0], [5.0, 0.0], [100.0, 0.0], [30.0, 0.0]])
    # anchor 0: positive 1 (d=1), negative 2 (d=0.5; 3 is 30 m away: neither) -> 1 - 0.5 + 0.2
    # anchor 1: positive 0 (d=1), negative 2 (d=0.5) -> 0.7; anchors 2, 3 have no positive
    stats = batch_hard_triplet_loss(desc, pos, margin=0.2)
    assert stats.valid_anchors == 2
    assert torch.isclose(stats.loss, torch.tensor(0.7))


def test_triplet_loss_zero_when_margin_met_and_gradient_finite():
    desc = torch.tensor([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]], requires_grad=True)
    pos = torch.tensor([[0.0, 0.0], [1.0, 0.0], [200.0, 0.0]])
    stats = batch_hard_triplet_loss(desc, pos)
    assert float(stats.loss.detach()) == 0.0
    stats.loss.backward()
    assert torch.all(torch.isfinite(desc.grad))


def test_pairwise_distances():
    x = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    assert torch.allclose(pairwise_distances(x), torch.tensor([[0.0, 5.0], [5.0, 0.0]]), atol=1e-5)


def test_recall_hand_computed():
    db_xy = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    db_desc = np.eye(3)
    q_xy = np.array([[5.0, 0.0], [195.0, 0.0], [1000.0, 0.0]])  # third has no positive: skipped
    q_desc = np.array([[0.9, 0.1, 0.0], [0.0, 1.0, 0.2], [1.0, 0.0, 0.0]])
    curve, n = recall_at_n(db_desc, db_xy, q_desc, q_xy, 25.0, 3)
    assert n == 2 and curve.tolist() == [50.0, 100.0, 100.0]
    assert one_percent_n(40) == 1 and one_percent_n(460) == 5
    hit, scored = top1_hits(db_desc, db_xy, q_desc, q_xy, 25.0)
    assert hit.tolist() == [True, False, False] and scored.tolist() == [True, True, False]


def _town():
    xy = np.array([[0, 0], [3, 0], [100, 0], [104, 0], [200, 0], [202, 0]], dtype=float)
    return TownFrames(
        "t",
        [None] * 6,
        [None] * 6,
        xy,
        np.array([0, 1, 0, 1, 0, 0]),
        ["a", "b"],
        ["database", "query"],
        ["sun", "night"],
        None,
    )


def test_pair_sampler_pairs_positives_from_another_run():
    sampler = PairSampler(_town(), positive_m=10.0, negative_m=50.0)
    assert 4 not in sampler.anchors and 5 not in sampler.anchors  # only run 0 near them
    idx = sampler.sample(2, np.random.default_rng(0))
    town = _town()
    for a, p in idx.reshape(-1, 2):
        assert town.run_id[a] != town.run_id[p]
        assert np.linalg.norm(town.xy[a] - town.xy[p]) <= 10.0
    anchors = idx[::2]
    assert np.linalg.norm(town.xy[anchors[0]] - town.xy[anchors[1]]) > 50.0


def test_pair_sampler_condition_filter_keeps_other_runs_out():
    """The daylight curriculum: with conditions=("sun", "overcast"), no pair touches the night run."""
    town = _town()
    town.run_id = np.array([0, 1, 2, 1, 0, 2])
    town.run_names, town.run_roles = ["a", "b", "c"], ["database", "query", "query"]
    town.run_conditions = ["sun", "night", "overcast"]
    sampler = PairSampler(town, positive_m=10.0, negative_m=50.0, conditions=("sun", "overcast"))
    assert set(sampler.anchors) == {4, 5}  # frames 0-3 have positives only in the night run
    idx = sampler.sample(1, np.random.default_rng(0))
    assert all(town.run_conditions[town.run_id[i]] != "night" for i in idx)
    assert len(PairSampler(town, positive_m=10.0, negative_m=50.0).anchors) == 6


def test_pair_sampler_rejects_town_without_positives():
    town = _town()
    town.run_id[:] = 0
    with pytest.raises(ValueError, match="no frame has a positive"):
        PairSampler(town)


def test_yaw_augmentation_keeps_projection_consistent(calib):
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(5, 30, 500), rng.uniform(-10, 10, 500), rng.uniform(-1, 3, 500), rng.random(500)]
    ).astype(np.float32)
    out, new_calib = augment_points(pts, calib, rng, max_yaw_rad=0.2, dropout=0.0, jitter_m=0.0)
    assert not np.allclose(out[:, :3], pts[:, :3], atol=1e-3)
    uv_old, _, _ = project_points(pts[:, :3], calib)
    uv_new, _, _ = project_points(out[:, :3], new_calib)
    assert np.allclose(uv_old, uv_new, atol=1e-2)


def test_image_augmentation_changes_pixels_keeps_shape():
    image = np.full((24, 32, 3), 128, np.uint8)
    out = augment_image(image, np.random.default_rng(0))
    assert out.shape == image.shape and out.dtype == np.uint8 and not np.array_equal(out, image)


def test_block_losses_score_each_modality_block_on_its_own():
    from model.config import TrainingConfig
    from model.train import block_losses

    torch.manual_seed(0)
    xy = torch.tensor([[0.0, 0.0], [3.0, 0.0], [100.0, 0.0], [103.0, 0.0]])
    desc = torch.randn(4, 8)
    blocks = [slice(0, 4), slice(4, 8)]
    off = TrainingConfig(block_loss_weight=0.0)
    on = TrainingConfig(block_loss_weight=0.5)
    assert float(block_losses(desc, xy, blocks, off)) == 0.0
    assert float(block_losses(desc, xy, blocks[:1], on)) == 0.0  # one block: the main loss already
    expected = sum(
        float(batch_hard_triplet_loss(torch.nn.functional.normalize(desc[:, b], dim=1), xy).loss)
        for b in blocks
    )
    assert expected > 0.0
    assert float(block_losses(desc, xy, blocks, on)) == pytest.approx(0.5 * expected)
    # Scaling one block (as the fused descriptor's weighting does) leaves its own loss unchanged.
    scaled = desc.clone()
    scaled[:, :4] *= 0.01
    assert float(block_losses(scaled, xy, blocks, on)) == pytest.approx(0.5 * expected, rel=1e-5)


def test_fusion_lr_scale_puts_every_fusion_parameter_and_only_those_in_a_slower_group():
    from model.config import TrainingConfig, load_config
    from model.network import PlaceNet
    from model.train import parameter_groups
    from tests.helpers.model import TINY

    net = PlaceNet(load_config("prfusion++", TINY))
    assert len(parameter_groups(net, TrainingConfig())) == 1  # the default: one rate, old states resume
    rest, fusion = parameter_groups(net, TrainingConfig(fusion_lr_scale=0.1))
    assert fusion["lr"] == pytest.approx(0.1 * TrainingConfig().lr) and "lr" not in rest
    names = {id(p): n for n, p in net.named_parameters()}
    fusion_names = {names[id(p)] for p in fusion["params"]}
    assert fusion_names and all(n.split(".")[0] in ("gfm_in", "gfm_out", "lfm", "ndm") for n in fusion_names)
    assert {names[id(p)] for p in rest["params"]} == set(names.values()) - fusion_names
    baseline = PlaceNet(load_config("late-fusion", TINY))
    assert len(parameter_groups(baseline, TrainingConfig(fusion_lr_scale=0.1))) == 1
