"""Refitting a checkpoint's block gate on frozen blocks (model/gate_fit.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import model.train as train_mod
from model.batch import collate
from model.checkpoint import build_model, init_checkpoint, read_checkpoint
from model.config import load_config
from model.data import TownFrames
from model.embedder import Embedder
from model.gate import FEATURE_SETS, QUALITY_FEATURES, BlockGate
from model.gate_fit import (
    FitSettings,
    GateSet,
    _embed_batch,
    anchor_loss,
    fit,
    fit_towns,
    gated_descriptors,
    listwise_loss,
    main,
    median_top1_distance,
)
from model.network import block_columns
from model.preprocess import prepare_frame
from sensordata.registry import open_dataset
from tests.helpers.datasets import write_tiny_dataset
from tests.helpers.model import TINY

GATED = {
    **TINY,
    "camera_block": True,
    "block_gate": True,
    "missing_sensor_path": True,
    "block_weights": {"f_gfm": 0.5, "2d": 1.0, "3d": 1.0, "cam": 1.0},
    "training": {"train_seeds": [1], "val_seed": 2, "eval_seeds": [3], "modality_dropout": 0.3},
}


def _weights(config) -> torch.Tensor:
    return torch.tensor([config.block_weights.get(n, 0.0) for n in config.descriptor_blocks])


def _skewed_model(overrides: dict):
    """A tiny gated network whose gate is not 1 everywhere (an untrained one is)."""
    torch.manual_seed(0)
    model = build_model(load_config("prfusion++", overrides)).eval()
    torch.nn.init.normal_(model.block_gate.mlp[2].weight, std=0.5)
    return model


def _served_set(model, prepared) -> tuple:
    """The batch of ``prepared`` frames and the GateSet the fit would build from it (their is_map flags)."""
    batch = collate(prepared)
    blocks, feats, has_image, has_points = _embed_batch(model, batch)
    n = len(prepared)
    is_map = torch.tensor([f.is_map for f in prepared])
    s = GateSet(
        "t",
        blocks,
        feats,
        has_image,
        has_points,
        torch.zeros(n, 2),
        is_map,
        torch.zeros(n, 2, dtype=torch.bool),
    )
    return batch, s


def test_gated_descriptors_are_what_the_network_serves(frames, calib):
    """The fit optimises exactly the descriptor PlaceNet outputs, for any gate, with a sensor missing too."""
    model = _skewed_model(GATED)
    pre = model.preprocess_config
    prepared = [prepare_frame(img, pts, calib, pre) for img, pts in frames]
    prepared.append(prepare_frame(frames[0][0], None, calib, pre))
    batch, s = _served_set(model, prepared)
    with torch.no_grad():
        served = model(batch)
        refit = gated_descriptors(model.block_gate, _weights(model.config), s)
    assert torch.allclose(served, refit, atol=1e-5)


def test_queries_only_descriptors_are_what_the_network_serves_for_map_and_query_frames(frames, calib):
    """With gate_queries_only the fit sees map frames at the fixed weights and queries gated, as served."""
    model = _skewed_model({**GATED, "gate_queries_only": True})
    pre = model.preprocess_config
    flags = (True, False, True)
    prepared = [
        dataclasses.replace(prepare_frame(img, pts, calib, pre), is_map=m)
        for (img, pts), m in zip(frames, flags, strict=True)
    ]
    batch, s = _served_set(model, prepared)
    is_map = s.is_map
    weights = _weights(model.config)
    with torch.no_grad():
        served = model(batch)
        refit = gated_descriptors(model.block_gate, weights, s, queries_only=True)
        symmetric = gated_descriptors(model.block_gate, weights, s)
    assert torch.allclose(served, refit, atol=1e-5)
    assert not torch.allclose(served[is_map], symmetric[is_map], atol=1e-3)
    assert torch.allclose(served[~is_map], symmetric[~is_map], atol=1e-5)


def test_fit_towns_replaces_the_training_towns_only_when_asked():
    settings = load_config("prfusion++", GATED).training
    assert fit_towns(settings, None, None) is settings
    other = fit_towns(settings, "2101,2102", 2105)
    assert other.train_seeds == (2101, 2102) and other.val_seed == 2105
    assert other.frames == settings.frames and other.epochs == settings.epochs


def _two_block_set(n_places: int, copies: int, seed: int) -> GateSet:
    """Block "cam" names the place (plus a little noise), block "3d" is noise: a map of ``n_places`` frames
    and ``copies`` queries of each place."""
    g = torch.Generator().manual_seed(seed)
    place = torch.nn.functional.normalize(torch.randn(n_places, 16, generator=g), dim=1)
    ids = torch.cat([torch.arange(n_places), torch.arange(n_places).repeat(copies)])
    cam = torch.nn.functional.normalize(place[ids] + 0.3 * torch.randn(len(ids), 16, generator=g), dim=1)
    lidar = torch.nn.functional.normalize(torch.randn(len(ids), 16, generator=g), dim=1)
    n = len(ids)
    return GateSet(
        "synthetic",
        torch.stack([lidar, cam], dim=1),
        torch.rand(n, QUALITY_FEATURES, generator=g),
        torch.ones(n, dtype=torch.bool),
        torch.ones(n, dtype=torch.bool),
        torch.stack([ids.float() * 100.0, torch.zeros(n)], dim=1),
        torch.arange(n) < n_places,
        torch.zeros(n, 2, dtype=torch.bool),
    )


def test_the_fit_turns_up_the_block_that_tells_places_apart():
    train, val = _two_block_set(20, 3, 0), _two_block_set(20, 3, 1)
    gate = BlockGate(("3d", "cam"), 60.0, 96)
    weights = torch.ones(2)
    before = listwise_loss(gated_descriptors(gate, weights, train), train, 10.0, 0.05).item()
    fitted, _, history = fit(gate, weights, [train], val, FitSettings(100, 0.05, 10.0, 0.05))
    after = listwise_loss(gated_descriptors(fitted, weights, train), train, 10.0, 0.05).item()
    assert after < before
    with torch.no_grad():
        g = fitted.weigh(train.feats, train.has_image, train.has_points)
    assert g[:, 1].mean() > 1.5 * g[:, 0].mean()
    assert history[0]["step"] == 0 and history[-1]["step"] == 100
    assert max(h["val_r1"] for h in history) >= history[0]["val_r1"]


def test_standardised_loss_ignores_the_scale_of_a_querys_similarities():
    """A ranking does not change when a query's similarities are scaled; the standardised loss does not
    either, the raw one does (what let a gate lower the raw loss by spreading a query's weight)."""
    s = _two_block_set(20, 3, 0)
    desc = gated_descriptors(BlockGate(("3d", "cam"), 60.0, 96), torch.ones(2), s)
    scaled = torch.where(s.is_map[:, None], desc, 3.0 * desc)
    raw, raw_scaled = (listwise_loss(d, s, 10.0, 0.05).item() for d in (desc, scaled))
    z, z_scaled = (listwise_loss(d, s, 10.0, 0.25, standardise=True).item() for d in (desc, scaled))
    assert abs(raw - raw_scaled) > 1e-3
    assert z == pytest.approx(z_scaled, rel=1e-5)


def test_the_standardised_fit_turns_up_the_block_that_tells_places_apart():
    train, val = _two_block_set(20, 3, 0), _two_block_set(20, 3, 1)
    gate = BlockGate(("3d", "cam"), 60.0, 96)
    fitted, _, _ = fit(
        gate, torch.ones(2), [train], val, FitSettings(100, 0.05, 10.0, 0.25, standardise=True)
    )
    with torch.no_grad():
        g = fitted.weigh(train.feats, train.has_image, train.has_points)
    assert g[:, 1].mean() > 1.5 * g[:, 0].mean()


def test_the_anchor_is_zero_at_one_and_counts_only_what_the_gate_weighs():
    s = _two_block_set(10, 2, 0)
    gate = BlockGate(("3d", "cam"), 60.0, 96)
    ones = gate.weigh(s.feats, s.has_image, s.has_points)
    assert anchor_loss(gate, ones, s, queries_only=True).item() == 0.0
    skewed = ones.clone()
    skewed[s.is_map] = 0.1  # map frames: not gated under gate_queries_only, so not counted
    assert anchor_loss(gate, skewed, s, queries_only=True).item() == 0.0
    assert anchor_loss(gate, skewed, s, queries_only=False).item() > 0.0
    s.has_points[:] = False  # the "3d" block is dropped (multiplier 0): not a multiplier to anchor
    dropped = gate.weigh(s.feats, s.has_image, s.has_points)
    assert anchor_loss(gate, dropped, s, queries_only=True).item() == 0.0


def test_the_median_top1_distance_is_what_the_best_match_is_served_at():
    s = _two_block_set(10, 2, 0)
    desc = torch.nn.functional.normalize(
        torch.randn(len(s.xy), 8, generator=torch.Generator().manual_seed(0)), dim=1
    )
    desc[~s.is_map] = desc[s.is_map].repeat(2, 1)  # every query is its place's map frame exactly
    assert median_top1_distance(desc, s) == pytest.approx(0.0, abs=1e-3)
    desc[~s.is_map] = -desc[~s.is_map]
    assert median_top1_distance(desc, s) > 0.5


def test_the_anchor_keeps_the_standardised_fit_nearer_one():
    """Standardised, the loss cannot see the multipliers' common scale; the anchor holds it."""
    train, val = _two_block_set(20, 3, 0), _two_block_set(20, 3, 1)
    gate = BlockGate(("3d", "cam"), 60.0, 96)
    free_fit = FitSettings(150, 0.05, 10.0, 0.25, queries_only=True, standardise=True)
    free, _, _ = fit(gate, torch.ones(2), [train], val, free_fit)
    held_fit = dataclasses.replace(free_fit, anchor_weight=1.0)
    held, _, history = fit(gate, torch.ones(2), [train], val, held_fit)
    with torch.no_grad():
        spread = [
            anchor_loss(gate, g.weigh(train.feats, train.has_image, train.has_points), train, True)
            for g in (free, held)
        ]
        g = held.weigh(train.feats, train.has_image, train.has_points)
    assert spread[1] < spread[0]
    assert g[:, 1].mean() > g[:, 0].mean()  # it still turns up the block that tells places apart
    assert history[-1]["val_top1"] > 0


def test_fitted_block_weights_favour_the_block_that_tells_places_apart():
    train, val = _two_block_set(20, 3, 0), _two_block_set(20, 3, 1)
    gate = BlockGate(("3d", "cam"), 60.0, 96)
    weights = torch.ones(2)
    standardised = FitSettings(100, 0.05, 10.0, 0.25, standardise=True)
    _, fixed, _ = fit(gate, weights, [train], val, standardised)
    _, fitted, _ = fit(gate, weights, [train], val, dataclasses.replace(standardised, fit_weights=True))
    assert torch.equal(fixed, weights)
    assert fitted[1] > fitted[0] and fitted.norm().item() == pytest.approx(weights.norm().item(), rel=1e-5)
    only_cam = torch.tensor([0.0, 1.0])
    _, kept, _ = fit(gate, only_cam, [train], val, FitSettings(25, 0.05, 10.0, 0.25, fit_weights=True))
    assert kept[0] == 0.0  # a block weighted 0 stays out


@pytest.fixture
def tiny_town(tmp_path, monkeypatch) -> TownFrames:
    town = TownFrames.load(open_dataset(write_tiny_dataset(tmp_path / "tiny")), progress=False)
    monkeypatch.setattr(train_mod, "load_town", lambda seed, frames: town)
    return town


def test_the_command_refits_the_gate_and_nothing_else(tiny_town, tmp_path):
    source, out = tmp_path / "gated.pt", tmp_path / "refit.pt"
    init_checkpoint(source, "prfusion++", GATED, seed=3)
    assert (
        main(
            [
                "--checkpoint",
                str(source),
                "--out",
                str(out),
                "--steps",
                "25",
                "--copies",
                "1",
                "--threads",
                "1",
                "--cache",
                str(tmp_path / "cache"),
            ]
        )
        == 0
    )
    before, after = read_checkpoint(source), read_checkpoint(out)
    changed = {k for k, v in after["state_dict"].items() if not torch.equal(v, before["state_dict"][k])}
    assert changed and all(k.startswith("block_gate.") for k in changed)
    record = after["meta"]["gate_fit"]
    assert record["steps"] == 25 and len(record["history"]) == 2 and record["from_sha256"]
    assert Embedder.load(out).descriptor_dim == 4 * TINY["channels"]
    # The second fit reads the embedded frames back instead of running the network again.
    assert len(list((tmp_path / "cache").iterdir())) == 1
    assert (
        main(
            [
                "--checkpoint",
                str(source),
                "--out",
                str(tmp_path / "again.pt"),
                "--steps",
                "25",
                "--copies",
                "1",
                "--threads",
                "1",
                "--cache",
                str(tmp_path / "cache"),
            ]
        )
        == 0
    )
    again = read_checkpoint(tmp_path / "again.pt")["state_dict"]
    assert all(torch.allclose(again[k], after["state_dict"][k], atol=1e-6) for k in changed)
    # Queries without the recipe's jitter are other frames: their own cache entry, recorded in the meta.
    args = ["--checkpoint", str(source), "--steps", "25", "--copies", "1", "--threads", "1", "--no-jitter"]
    args += ["--standardise", "--temperature", "0.25", "--anchor-weight", "0.01", "--fit-block-weights"]
    assert main([*args, "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "j.pt")]) == 0
    assert len(list((tmp_path / "cache").iterdir())) == 2
    refit = read_checkpoint(tmp_path / "j.pt")
    assert refit["meta"]["gate_fit"]["jitter"] is False and refit["meta"]["gate_fit"]["standardise"] is True
    # The fitted block weights are the served model's: its config carries them, the meta the ones before.
    assert refit["meta"]["block_weights_before"] == GATED["block_weights"]
    assert Embedder.load(tmp_path / "j.pt").model.config.block_weights == refit["config"].block_weights
    assert record["jitter"] is True and record["standardise"] is False


def test_the_command_refits_a_fresh_gate_on_the_second_feature_set(tiny_town, tmp_path):
    """--gate-features 2: the gate is rebuilt on the 15 statistics and the checkpoint records it, so the
    service builds the same gate when it loads the file."""
    source, out = tmp_path / "gated.pt", tmp_path / "refit2.pt"
    init_checkpoint(source, "prfusion++", GATED, seed=3)
    argv = ["--checkpoint", str(source), "--out", str(out), "--steps", "25", "--copies", "1"]
    assert main([*argv, "--threads", "1", "--gate-features", "2"]) == 0
    after = read_checkpoint(out)
    assert after["config"].gate_features == 2
    assert after["meta"]["gate_fit"]["gate_features"] == 2 and after["meta"]["gate_fit"]["fresh"]
    assert after["state_dict"]["block_gate.mlp.0.weight"].shape[1] == FEATURE_SETS[2]
    embedder = Embedder.load(out)
    assert embedder.model.block_gate.features == FEATURE_SETS[2]


def test_a_checkpoint_without_a_gate_is_refused(tmp_path):
    source = tmp_path / "plain.pt"
    init_checkpoint(source, "prfusion++", TINY, seed=0)
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(source), "--out", str(tmp_path / "x.pt")])
    assert not np.any([p.name == "x.pt" for p in tmp_path.iterdir()])


def test_a_config_composes_the_network_from_trained_checkpoints(tiny_town, tmp_path):
    """`--config` with init_from: the fused model's weights from one checkpoint, the LiDAR-only block from a
    points checkpoint (its descriptor, exactly), only the gate fitted."""
    import json

    fused, points = tmp_path / "fused.pt", tmp_path / "points.pt"
    init_checkpoint(fused, "prfusion++", GATED, seed=3)
    init_checkpoint(points, "points", TINY, seed=4)
    config = tmp_path / "composed.json"
    raw = {
        **json.loads(json.dumps(GATED)),
        "variant": "composed",
        "head": "fusion",
        "lidar_block": True,
        "block_weights": {**GATED["block_weights"], "lidar": 1.0},
    }
    raw["training"] = {
        **raw["training"],
        "init_from": [str(fused), f"{points}|point_backbone.=lidar_backbone.,gem_3d.=gem_lidar."],
    }
    config.write_text(json.dumps(raw))
    out = tmp_path / "composed.pt"
    args = ["--config", str(config), "--out", str(out), "--steps", "25", "--copies", "1", "--threads", "1"]
    assert main(args) == 0
    composed = Embedder.load(out)
    assert composed.config.descriptor_blocks == ("f_gfm", "2d", "3d", "cam", "lidar")
    assert json.loads(out.with_suffix(".json").read_text())["composed_from"] == raw["training"]["init_from"]
    image, pts = tiny_town.images[0], tiny_town.points[0]
    desc = composed.embed([image], [pts], [tiny_town.calib])
    lidar = desc[:, block_columns(composed.config)["lidar"]]
    alone = Embedder.load(points).embed([image], [pts], [tiny_town.calib])
    assert np.allclose(lidar / np.linalg.norm(lidar), alone, atol=1e-5)
    no_lidar = composed.embed([image], [None], [tiny_town.calib])
    assert np.all(no_lidar[:, block_columns(composed.config)["lidar"]] == 0)


def test_a_composition_that_leaves_more_than_the_gate_untrained_is_refused(tmp_path):
    import json

    config = tmp_path / "half.json"
    raw = {**json.loads(json.dumps(GATED)), "variant": "half", "lidar_block": True}
    raw["block_weights"] = {**GATED["block_weights"], "lidar": 1.0}
    fused = tmp_path / "fused.pt"
    init_checkpoint(fused, "prfusion++", GATED, seed=3)
    raw["training"] = {**raw["training"], "init_from": [str(fused)]}
    config.write_text(json.dumps(raw))
    with pytest.raises(SystemExit):
        main(["--config", str(config), "--out", str(tmp_path / "x.pt")])


def test_stale_images_come_from_another_place_and_are_labelled(tiny_town):
    from model.gate_fit import with_stale_images

    idx = np.arange(len(tiny_town))
    view, stale = with_stale_images(tiny_town, idx, 0.5, np.random.default_rng(0))
    assert stale.any() and not stale.all()
    for i in idx:
        same = view.images[i] is tiny_town.images[i]
        far = np.linalg.norm(tiny_town.xy - tiny_town.xy[i], axis=1) > 100.0
        assert same == (not stale[i] or not far.any())
    assert view.points is tiny_town.points and tiny_town.images[0] is not None
    untouched, none = with_stale_images(tiny_town, idx, 0.0, np.random.default_rng(0))
    assert untouched is tiny_town and not none.any()


def test_fault_targets_are_three_multipliers_and_reach_the_prior():
    from model.gate_fit import _three_floats
    from model.train import fault_targets

    assert _three_floats("0.05,0.5,1.8") == (0.05, 0.5, 1.8)
    for bad in ("0.1,0.5", "0.1,0.5,2.5"):
        with pytest.raises(Exception, match="three multipliers"):
            _three_floats(bad)
    blocks = ("3d", "cam", "2d")
    lidar_fault = torch.tensor([[True, False]])
    target = fault_targets(blocks, lidar_fault, (0.05, 0.5, 1.8))
    assert torch.allclose(target, torch.tensor([[0.05, 1.8, 0.5]]))
