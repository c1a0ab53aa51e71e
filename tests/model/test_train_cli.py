import argparse

import pytest

from evaluation.model_bench import cost_ratios
from model.config import TrainingConfig, load_config
from model.train import add_arguments, training_settings


def _args(*argv):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["--config", "prfusion++", "--out", "x.pt", *argv])


def test_cli_overrides_reach_the_settings():
    s = training_settings(load_config("prfusion++"), _args("--epochs", "2", "--train-seeds", "11,12"))
    assert s.epochs == 2 and s.train_seeds == (11, 12) and s.margin == 0.2
    assert s.positive_m == 10.0 and s.negative_m == 50.0 and s.lr == 1e-3


def test_the_recipe_defaults_and_their_cli_switches():
    """Session 5's recipe is the default; `--daylight-epochs 0 --block-loss-weight 0` is the one before it
    (what the ablation table was trained with)."""
    s = training_settings(load_config("prfusion++"), _args())
    assert s.daylight_epochs == 3 and s.block_loss_weight == 0.5
    old = training_settings(
        load_config("prfusion++"), _args("--daylight-epochs", "0", "--block-loss-weight", "0")
    )
    assert old.daylight_epochs == 0 and old.block_loss_weight == 0.0
    assert s.fusion_lr_scale == 1.0
    slow = training_settings(load_config("prfusion++"), _args("--fusion-lr-scale", "0.1"))
    assert slow.fusion_lr_scale == 0.1


def test_training_on_an_evaluation_town_is_refused():
    with pytest.raises(ValueError, match="validation/evaluation"):
        training_settings(load_config("prfusion++"), _args("--train-seeds", "1001,3001"))
    with pytest.raises(ValueError, match="validation/evaluation"):
        training_settings(load_config("prfusion++"), _args("--train-seeds", str(TrainingConfig().val_seed)))


def test_cost_ratios_against_late_fusion():
    rows = [{"variant": "late-fusion", "fps_b16": 100.0}, {"variant": "prfusion++", "fps_b16": 40.0}]
    ratios = cost_ratios(rows)
    assert ratios["prfusion++/late-fusion"] == {"here_b16": 0.4, "paper_a100": round(40 / 95, 3)}


def test_out_whose_sidecar_would_overwrite_the_config_is_refused(tmp_path):
    from model.train import check_paths

    config = tmp_path / "exp.json"
    with pytest.raises(ValueError, match="sidecar over the config"):
        check_paths(str(config), tmp_path / "exp.pt")
    check_paths(str(tmp_path / "exp.config.json"), tmp_path / "exp.pt")
    check_paths("prfusion++", tmp_path / "prfusion++.pt")


def test_equally_named_checkpoints_in_different_folders_keep_separate_resume_states(tmp_path, monkeypatch):
    from model.train import resume_path

    shipped, second_seed = tmp_path / "checkpoints" / "prfusion++.pt", tmp_path / "seeds" / "prfusion++.pt"
    assert resume_path(shipped) != resume_path(second_seed)
    monkeypatch.chdir(tmp_path)
    assert resume_path(shipped) == resume_path(shipped.relative_to(tmp_path))  # the same file, however named
    assert resume_path(shipped).name.startswith("prfusion++-")
