"""``python -m evaluation.matrix offline``: the matrix's cells in process, in the HTTP run's layout."""

from __future__ import annotations

import json

import pytest

from evaluation.matrix import main
from evaluation.paired import main as paired_main
from model.checkpoint import init_checkpoint
from model.embedder import Embedder
from model.evaluate import embed_town, score
from sensordata.registry import open_dataset
from tests.helpers.datasets import write_tiny_dataset
from tests.helpers.service import TINY_MODEL


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("town"))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    paths = {}
    for name, overrides in (
        ("image-gem", {}),
        ("points", {}),
        ("late-fusion", {}),
        ("prfusion++", {}),  # no missing-sensor path: refuses one-sensor queries
    ):
        paths[name] = root / f"{name}.pt"
        init_checkpoint(paths[name], name, overrides={**TINY_MODEL, **overrides}, seed=0)
    return paths


def test_offline_cells_read_as_an_http_run(town, checkpoints, tmp_path, capsys):
    out = tmp_path / "matrix"
    models = [f"--model={name}={path}" for name, path in checkpoints.items()]
    argv = ["offline", *models, "--dataset", str(town), "--hard-dataset", str(town), "--out", str(out)]
    assert main([*argv, "--threads", "1"]) == 0
    assert "cells embedded in process" in capsys.readouterr().out
    assert main(["table", "--out", str(out)]) == 0
    matrix = json.loads((out / "matrix.json").read_text())
    rows = matrix["rows"]
    assert set(rows) == set(checkpoints)
    assert rows["image-gem"]["lidar-range=20"]["note"].startswith("= clean")
    assert rows["points"]["no-lidar"]["note"] == "n/a (no input left)"
    assert rows["prfusion++"]["no-camera"]["note"] == "n/a (refused: needs both sensors)"
    late = rows["late-fusion"]["no-lidar"]
    assert late["queries"] == 8 and 0.0 <= late["AR@1"] <= 100.0
    assert matrix["database_size"]["clean"] == 6 and matrix["in_process"] is True

    # the clean cell is model.evaluate's figure for that checkpoint and town
    embedder = Embedder.load(checkpoints["prfusion++"])
    expected = score(embedder, embed_town(embedder, open_dataset(town)))["ar1_exact"]
    assert rows["prfusion++"]["clean"]["AR@1"] == pytest.approx(expected, abs=1e-3)

    # each cell keeps its queries' top-1 hits, so `evaluation.paired --matrix` compares models query by query
    clean = json.loads((out / "cells" / "prfusion++" / "clean" / "report.json").read_text())
    assert 0 < len(clean["hits"]) <= clean["query_count"]  # a query with no positive is not scored
    assert paired_main(["--reference", "prfusion++", "--matrix", str(out)]) == 0
    assert "| late-fusion |" in capsys.readouterr().out

    # a second run finds every cell reported and embeds nothing
    assert main([*argv, "--threads", "1"]) == 0
    assert "0 cells embedded" in capsys.readouterr().out
