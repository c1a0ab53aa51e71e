"""Every config in model/configs/ builds, runs and survives a checkpoint (as timm tests every registered
model); the typed config rejects what the old hand-written validator rejected."""

from __future__ import annotations

import json

import pytest
import torch

from model.batch import collate
from model.checkpoint import read_checkpoint, save_checkpoint
from model.config import (
    CONFIG_DIR,
    VARIANTS,
    AttentionConfig,
    ModelConfig,
    TrainingConfig,
    discover_variants,
    load_config,
)
from model.embedder import Embedder
from model.network import PlaceNet, descriptor_dim
from model.preprocess import prepare_frame
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY

# Smaller still than TINY where it costs nothing: an image of 64×48 and a few hundred points.
SMALL = {**TINY, "preprocess": {**TINY["preprocess"], "image_width": 64, "image_height": 48}}


def _batch(config: ModelConfig, calib):
    frames = []
    for seed in range(2):
        image, points = synthetic_frame(seed, n_points=600)
        frames.append(prepare_frame(image, points, calib if seed == 0 else None, config.preprocess))
    return collate(frames)


def test_variants_are_the_json_files():
    assert VARIANTS == discover_variants() == tuple(sorted(p.stem for p in CONFIG_DIR.glob("*.json")))
    documented = {"image-gem", "points", "late-fusion", "prfusion", "prfusion++", "prfusion++-paper"}
    assert documented <= set(VARIANTS)


@pytest.mark.parametrize("variant", VARIANTS)
def test_config_builds_runs_and_round_trips_through_a_checkpoint(variant, tmp_path, calib):
    raw = json.loads((CONFIG_DIR / f"{variant}.json").read_text())
    assert raw["variant"] == variant  # the file name is the variant's name
    config = load_config(variant, SMALL)
    assert ModelConfig.from_dict(config.to_dict()) == config
    torch.manual_seed(0)
    model = PlaceNet(config).eval()
    batch = _batch(config, calib)
    with torch.no_grad():
        before = model(batch)
    assert before.shape == (2, descriptor_dim(config)) and torch.all(torch.isfinite(before))
    save_checkpoint(tmp_path / f"{variant}.pt", model, config, {"note": "test"})
    payload = read_checkpoint(tmp_path / f"{variant}.pt")
    assert payload["config"] == config
    loaded = Embedder.load(tmp_path / f"{variant}.pt")
    with torch.no_grad():
        after = loaded.model(batch)
    assert torch.equal(before, after)


def test_the_default_is_the_papers_network_by_its_own_name():
    assert ModelConfig().variant == "prfusion++-paper"
    paper = load_config("prfusion++-paper")
    assert paper == ModelConfig()
    gated = ModelConfig(variant="prfusion++", gfm_gate=True, fusion_zero_init=True)
    assert load_config("prfusion++") == gated


def test_unknown_keys_are_named():
    with pytest.raises(ValueError, match=r"unknown config keys \['chanels'\]"):
        load_config("prfusion++", {"chanels": 64})
    with pytest.raises(ValueError, match=r"unknown config keys \['head'\] in attention"):
        load_config("prfusion++", {"attention": {"head": 2}})
    with pytest.raises(ValueError, match=r"unknown config keys \['max_point'\] in preprocess"):
        load_config("prfusion++", {"preprocess": {"max_point": 10}})


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"channels": "128"}, "channels must be an integer"),
        ({"gfm": 1}, "gfm must be a bool"),
        ({"head": "fused"}, "head must be one of"),
        ({"attention": {"metric": "cosine"}}, "attention.metric must be one of"),
        ({"preprocess": {"max_range_m": "far"}}, "preprocess.max_range_m must be a number"),
        ({"image_backbone": {"widths": 128}}, "image_backbone.widths must be a list"),
        ({"lfm_window": [1, 1, 1]}, "lfm_window must have 2 entries"),
        ({"block_weights": {"2d": "high"}}, "block_weights"),
        ({"training": {"epochs": 2.5}}, "training.epochs must be an integer"),
        ({"attention": {"heads": 3}}, "divisible by heads"),
        ({"image_backbone": {"widths": [8, 16, 64]}}, "widths"),
    ],
)
def test_wrong_values_are_refused_with_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        load_config("prfusion++", {**TINY, **overrides})


def test_direct_construction_is_checked_too():
    with pytest.raises(ValueError, match="metric must be one of"):
        AttentionConfig(metric="cosine")
    with pytest.raises(ValueError, match="validation/evaluation"):
        TrainingConfig(train_seeds=(2002,))
    assert TrainingConfig(lr=1).lr == 1.0 and isinstance(TrainingConfig(lr=1).lr, float)


def test_configs_are_frozen():
    config = load_config("prfusion++")
    with pytest.raises(AttributeError):
        config.channels = 64
    assert config.merged({"channels": 64, "image_backbone": {"widths": [16, 32, 64]}}).channels == 64


def test_a_checkpoint_without_a_training_section_takes_its_recorded_settings(tmp_path):
    config = load_config("points", SMALL)
    model = PlaceNet(config)
    path = tmp_path / "old.pt"
    save_checkpoint(path, model, config, {"settings": {"epochs": 10, "lr": 0.002, "retired_key": 1}})
    payload = torch.load(path, weights_only=True)
    del payload["config"]["training"]
    torch.save(payload, path)
    training = read_checkpoint(path)["config"].training
    assert training.epochs == 10 and training.lr == 0.002 and training.pairs == TrainingConfig().pairs


def test_keys_a_stored_config_predates_take_the_behaviour_it_was_trained_with():
    stored = load_config("prfusion++", SMALL).to_dict()
    for key in ("gfm_merge", "gfm_gate", "fusion_zero_init", "training"):
        del stored[key]
    old = ModelConfig.from_stored(stored)
    assert old.gfm_merge == "add" and not old.gfm_gate and not old.fusion_zero_init
    assert ModelConfig.from_dict(stored).gfm_merge == "context"  # today's default, for new configs
