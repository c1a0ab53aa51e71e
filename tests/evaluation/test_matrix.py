"""The robustness matrix's cells: which are queried, which equal clean by construction, which are n/a."""

from __future__ import annotations

import json

from evaluation.matrix import build_matrix, cell_dir, cell_status, columns, main, run_order


def _column(label):
    return next(c for c in columns() if c.label == label)


def test_cells_a_model_cannot_use_are_not_queried():
    assert cell_status("prfusion++", _column("no-lidar")) == "n/a"
    assert cell_status("image-gem", _column("no-lidar")) == "same as clean"
    assert cell_status("image-gem", _column("no-camera")) == "n/a"
    assert cell_status("image-gem", _column("lidar-beams=8")) == "same as clean"
    assert cell_status("image-gem", _column("lidar-drop=0.9")) == "measure"  # the one check cell
    assert cell_status("points", _column("cam-jpeg=5")) == "same as clean"
    assert cell_status("late-fusion", _column("cam-jpeg=5")) == "measure"
    order = [c.label for c in run_order()]
    assert order[:3] == ["clean", "hard tier", "lidar-beams=8"] and "no-lidar" not in order
    assert len(columns()) == 2 + 2 * 9 + 2


def test_table_from_cell_reports(tmp_path, capsys):
    for model, label, ar1 in [
        ("image-gem", "clean", 82.5),
        ("image-gem", "cam-jpeg=5", 40.0),
        ("prfusion++", "clean", 99.6),
        ("prfusion++", "lidar-beams=8", 70.0),
    ]:
        target = cell_dir(tmp_path, model, _column(label))
        target.mkdir(parents=True)
        report = {"AR@1": ar1, "query_count": 240, "database_size": 120, "dataset": {"path": "town"}}
        (target / "report.json").write_text(json.dumps(report))
    matrix = build_matrix(tmp_path, ["image-gem", "prfusion++"])
    gem, fused = matrix["rows"]["image-gem"], matrix["rows"]["prfusion++"]
    assert gem["cam-jpeg=5"]["AR@1"] == 40.0 and gem["lidar-beams=8"]["AR@1"] == 82.5
    assert gem["lidar-beams=8"]["note"].startswith("= clean") and gem["no-camera"]["AR@1"] is None
    assert fused["no-lidar"]["note"] == "n/a (needs both sensors)"
    assert fused["cam-jpeg=5"]["note"].startswith("not measured")
    assert main(["table", "--out", str(tmp_path)]) == 0
    table = (tmp_path / "matrix.md").read_text()
    assert "| prfusion++ | 99.6 |" in table and (tmp_path / "matrix.png").stat().st_size > 0
