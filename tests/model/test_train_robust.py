"""Modality-robust training on a tiny config: modality dropout, sensor degradations, the pretrained branch's
learning rate, and a run interrupted mid-epoch that resumes to exactly the weights of an uninterrupted one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import model.train as train_mod
from model.augment import degrade_image, degrade_points
from model.config import TrainingConfig, load_config
from model.data import TownFrames
from model.network import PlaceNet
from model.train import make_batch, parameter_groups, train, training_settings
from sensordata.registry import open_dataset
from tests.helpers.datasets import write_tiny_dataset
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY

ROBUST = {**TINY, "missing_sensor_path": True}


@pytest.fixture
def tiny_town(tmp_path, monkeypatch) -> TownFrames:
    """Every training and validation town is the harness's tiny dataset; resume states go under tmp_path."""
    town = TownFrames.load(open_dataset(write_tiny_dataset(tmp_path / "tiny")), progress=False)
    monkeypatch.setattr(train_mod, "load_town", lambda seed, frames: town)
    monkeypatch.setattr(train_mod, "REPO_ROOT", tmp_path)
    return town


def _settings(**changes) -> TrainingConfig:
    return TrainingConfig(
        **{
            "train_seeds": (1,),
            "val_seed": 2,
            "eval_seeds": (3,),
            "epochs": 2,
            "steps_per_epoch": 3,
            "pairs": 2,
            "daylight_epochs": 1,
            "modality_dropout": 0.5,
            "sensor_degradation": 0.5,
            **changes,
        }
    )


def test_point_degradation_removes_points_and_keeps_columns():
    _, points = synthetic_frame(0, 5000)
    rng = np.random.default_rng(0)
    kept = [len(degrade_points(points, rng)) for _ in range(20)]
    assert all(0 <= n < len(points) for n in kept)
    assert degrade_points(points, rng).shape[1] == 4


def test_image_degradation_keeps_shape_and_type_and_changes_the_image():
    image, _ = synthetic_frame(0)
    rng = np.random.default_rng(0)
    for _ in range(10):
        out = degrade_image(image, rng)
        assert out.shape == image.shape and out.dtype == np.uint8
        assert not np.array_equal(out, image)


def test_modality_dropout_removes_one_sensor_per_dropped_frame(tiny_town):
    config = load_config("prfusion++", ROBUST)
    pre = PlaceNet(config).preprocess_config
    idx = np.arange(len(tiny_town))
    settings = _settings(modality_dropout=0.6)
    batch, _, faults = make_batch(tiny_town, idx, pre, True, settings, np.random.default_rng(0))
    missing = ~batch.has_image | ~batch.has_points
    assert missing.any() and not missing.all()
    assert not (~batch.has_image & ~batch.has_points).any()
    assert not batch.has_calib[missing].any()
    assert torch.count_nonzero(batch.images[~batch.has_image]) == 0
    assert torch.all(faults[~batch.has_points, 0]) and torch.all(faults[~batch.has_image, 1])


def test_fault_targets_trust_the_blocks_of_the_sound_sensor():
    from model.train import fault_targets

    faults = torch.tensor([[True, False], [False, True], [False, False], [True, True]])
    target = fault_targets(("f_gfm", "2d", "3d", "cam"), faults)
    want = [
        [0.5, 0.5, 0.2, 1.8],  # LiDAR faulty: its own block down, the camera's up, the fused ones halfway
        [0.5, 0.5, 1.8, 0.2],
        [1.0, 1.0, 1.0, 1.0],
        [1.0, 1.0, 1.0, 1.0],  # both faulty: nothing to prefer
    ]
    assert torch.allclose(target, torch.tensor(want))


def test_without_dropout_and_degradation_batches_sample_as_before(tiny_town):
    """Off, the new settings draw nothing from the generator: the shipped recipe's batches are unchanged."""
    pre = PlaceNet(load_config("prfusion++", TINY)).preprocess_config
    idx = np.arange(6)
    off = _settings(modality_dropout=0.0, sensor_degradation=0.0)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    make_batch(tiny_town, idx, pre, True, off, rng_a)
    for i in idx:  # the pre-issue-20 draws: calib dropout, then the augmentations
        rng_b.random()
        train_mod.augment_points(tiny_town.points[i], tiny_town.calib, rng_b)
        train_mod.augment_image(tiny_town.images[i], rng_b)
    assert rng_a.random() == rng_b.random()


def test_without_jitter_a_batch_carries_the_faults_and_nothing_else(tiny_town):
    """jitter=False (what model.gate_fit --no-jitter embeds): a frame the recipe left sound is the sensor's
    frame exactly, and dropout and degradations still happen and are labelled."""
    from model.batch import collate
    from model.preprocess import prepare_frame

    pre = PlaceNet(load_config("prfusion++", ROBUST)).preprocess_config
    idx = np.arange(len(tiny_town))
    settings = _settings(modality_dropout=0.3, sensor_degradation=0.6, night_augment=0.5)
    batch, _, faults = make_batch(tiny_town, idx, pre, True, settings, np.random.default_rng(4), jitter=False)
    sound = ~faults.any(dim=1)
    assert sound.any() and faults.any()
    for row in torch.nonzero(sound).flatten().tolist():
        i = idx[row]
        raw = collate([prepare_frame(tiny_town.images[i], tiny_town.points[i], tiny_town.calib, pre)])
        assert torch.equal(batch.images[row], raw.images[0])
        assert torch.equal(batch.token_xyz[row][batch.token_mask[row]], raw.token_xyz[0][raw.token_mask[0]])
    jittered, _, _ = make_batch(tiny_town, idx, pre, True, settings, np.random.default_rng(4))
    assert not torch.equal(jittered.images[sound], batch.images[sound])


def test_modality_dropout_is_refused_for_a_model_that_needs_both_sensors():
    import argparse

    args = argparse.Namespace(modality_dropout=0.3)
    with pytest.raises(ValueError, match="either sensor alone"):
        training_settings(load_config("prfusion++"), args)
    assert training_settings(load_config("prfusion++-robust"), args).modality_dropout == 0.3
    assert training_settings(load_config("late-fusion"), args).modality_dropout == 0.3


def test_pretrained_body_gets_its_own_learning_rate():
    net = PlaceNet(load_config("prfusion++-robust", TINY))
    groups = parameter_groups(net, _settings(image_lr_scale=0.1))
    body = {id(p) for p in net.image_backbone.body.parameters()}
    scaled = [g for g in groups if {id(p) for p in g["params"]} == body]
    assert len(scaled) == 1 and scaled[0]["lr"] == pytest.approx(0.1 * TrainingConfig().lr)
    assert sum(len(g["params"]) for g in groups) == len(list(net.parameters()))
    cnn = PlaceNet(load_config("prfusion++", TINY))
    assert len(parameter_groups(cnn, _settings(image_lr_scale=0.1))) == 1


def test_interrupted_run_resumes_mid_epoch_to_the_same_weights(tiny_town, tmp_path, monkeypatch):
    config = load_config("prfusion++", ROBUST)
    settings = _settings(checkpoint_every=1)
    whole = tmp_path / "whole.pt"
    meta = train(config, whole, settings, False, "test")
    assert meta["epochs_done"] == 2 and len(meta["history"]) == 2

    calls = {"n": 0}
    real = train_mod.block_losses

    def interrupt_at_step_5(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:  # epoch 2, step 2: the state saved after step 1 of epoch 2 is the last one
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    cut = tmp_path / "cut.pt"
    monkeypatch.setattr(train_mod, "block_losses", interrupt_at_step_5)
    with pytest.raises(KeyboardInterrupt):
        train(config, cut, settings, False, "test")
    state = torch.load(train_mod.resume_path(cut), weights_only=True)
    assert state["epoch"] == 0 and state["partial"]["epoch"] == 1 and state["partial"]["step"] == 1
    monkeypatch.setattr(train_mod, "block_losses", real)
    resumed = train(config, cut, settings, True, "test")
    assert resumed["epochs_done"] == 2
    assert [h["loss"] for h in resumed["history"]] == [h["loss"] for h in meta["history"]]
    a = torch.load(whole, weights_only=True)["state_dict"]
    b = torch.load(cut, weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_warm_start_loads_what_matches_and_names_the_rest(tmp_path):
    from model.checkpoint import init_checkpoint
    from model.train import warm_start

    source = tmp_path / "pp.pt"
    init_checkpoint(source, "prfusion++", TINY, seed=4)
    gated = {
        **TINY,
        "camera_block": True,
        "block_gate": True,
        "block_weights": {"f_gfm": 1, "2d": 1, "3d": 1},
    }
    torch.manual_seed(9)
    net = PlaceNet(load_config("prfusion++", gated))
    report = warm_start(net, (str(source),))
    stored = torch.load(source, map_location="cpu", weights_only=False)["state_dict"]
    own = net.state_dict()
    assert report["loaded"] and all(torch.equal(own[k], stored[k]) for k in report["loaded"])
    assert {k.split(".")[0] for k in report["fresh"]} == {"block_gate", "fc_cam", "gem_cam"}
    # A prefix rename: an image-only checkpoint's pool starts the camera block, and nothing else is taken.
    gem = tmp_path / "gem.pt"
    init_checkpoint(gem, "image-gem", TINY, seed=5)
    renamed = warm_start(net, (str(source), f"{gem}|image_backbone.=image_backbone.,gem_2d.=gem_cam."))
    gem_state = torch.load(gem, map_location="cpu", weights_only=False)["state_dict"]
    own = net.state_dict()
    assert torch.equal(own["gem_cam.p"], gem_state["gem_2d.p"])
    assert all(torch.equal(own[k], v) for k, v in gem_state.items() if k.startswith("image_backbone."))
    assert torch.equal(own["gem_2d.p"], stored["gem_2d.p"])
    assert "gem_cam.p" in renamed["loaded"]


def test_image_bn_adapt_puts_the_pretrained_bodys_batchnorm_in_training_mode():
    from model.train import set_train_mode

    net = PlaceNet(load_config("prfusion++-robust", TINY))
    norms = [m for m in net.image_backbone.body.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    set_train_mode(net, _settings())
    assert not any(m.training for m in norms)
    set_train_mode(net, _settings(image_bn_adapt=True))
    assert all(m.training for m in norms) and net.training
