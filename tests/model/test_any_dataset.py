"""Every model tool reads what `open_dataset` reads, not SynthTown only: here a KITTI odometry layout."""

from __future__ import annotations

import argparse
import json

from model.checkpoint import init_checkpoint
from model.config import load_config
from model.evaluate import main as evaluate_main
from model.gfm_stats import main as gfm_stats_main
from model.network import PlaceNet
from model.train import add_arguments, load_towns, town_recall, training_settings
from tests.helpers.model import TINY
from tests.sensordata.real_layouts import write_kitti


def _kitti(tmp_path):
    write_kitti(tmp_path / "kitti", "00", n=8, dt=30.0)  # 0-90 s database, 120-210 s query (170 s split)
    return tmp_path / "kitti"


def test_evaluate_and_gfm_stats_take_a_kitti_root(tmp_path, capsys):
    kitti = _kitti(tmp_path)
    init_checkpoint(tmp_path / "full.pt", "prfusion++", TINY, seed=0)
    out = tmp_path / "rows.json"
    checkpoint = str(tmp_path / "full.pt")
    assert evaluate_main(["--dataset", str(kitti), "--checkpoints", checkpoint, "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["variant"] == "prfusion++"
    assert gfm_stats_main(["--dataset", str(kitti), "--checkpoints", checkpoint]) == 0
    assert "| full | gfm_in |" in capsys.readouterr().out


def test_train_reads_its_towns_by_path(tmp_path):
    kitti = _kitti(tmp_path)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        ["--config", "prfusion++", "--out", "x.pt", "--train-data", str(kitti), "--val-data", str(kitti)]
    )
    config = load_config("prfusion++")
    settings = training_settings(config, args)
    assert settings.train_data == (str(kitti),) and settings.val_data == str(kitti)
    (town,), val_town = load_towns(settings)
    assert len(town) == len(val_town) == 8 and town.run_roles == ["database", "query"]
    recall = town_recall(PlaceNet(load_config("prfusion++", TINY)), val_town, calibrated=True)
    assert set(recall["r1"]) == {""} and 0.0 <= recall["ar1"] <= 100.0  # KITTI runs carry no condition
