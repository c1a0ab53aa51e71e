"""evaluation/paired.py: query-by-query comparison of two models' reports, on hand-made answers."""

from __future__ import annotations

import json

import pytest

from evaluation.paired import PairedResult, compare, main, mcnemar_exact_p, pooled_hits, report_hits
from evaluation.report import top1_hits

DATABASE = [{"place_id": f"db{i}", "run": "db", "frame": str(i), "x": 30.0 * i, "y": 0.0} for i in range(4)]


def _report(town: str, top1: list[int | None]) -> dict:
    """Query k stands at database frame k's position (k = 0..3) plus one with no positive (x = 900 m);
    its first answer is database frame top1[k] (None: no answer)."""
    queries = []
    for k, answer in enumerate(top1):
        x = 30.0 * k + 1.0 if k < 4 else 900.0
        results = (
            []
            if answer is None
            else [{"place_id": f"db{answer}", "distance": 0.1, "x": 30.0 * answer, "y": 0.0}]
        )
        queries.append(
            {"run": "q_sun", "frame": str(k), "condition": "sun", "x": x, "y": 0.0, "results": results}
        )
    return {"positive_threshold_m": 25.0, "database": DATABASE, "queries": queries, "dataset": {"name": town}}


def test_top1_hits_skip_queries_without_a_positive_and_count_empty_answers_as_misses():
    hits = top1_hits(_report("a", [0, 2, None, 3, 0]))
    assert hits == {("a", "q_sun", str(k)): hit for k, hit in enumerate([True, False, False, True])}


def test_hits_files_of_model_evaluate_read_like_reports():
    """`python -m model.evaluate --hits` lists [dataset, run, frame, hit]; queries keep a report's keys."""
    report = _report("a", [0, 2, 2, 3, 0])
    listed = [[d, run, frame, hit] for (d, run, frame), hit in top1_hits(report).items()]
    assert report_hits({"dataset": "a", "hits": listed}) == report_hits(report) == top1_hits(report)
    assert sum(report_hits(report).values()) == 3 and len(listed) == 4  # the fifth has no positive


@pytest.mark.parametrize(
    ("wins", "losses", "p"),
    [(8, 2, 2 * (1 + 10 + 45) / 1024), (0, 4, 2 / 16), (3, 3, 1.0), (0, 0, 1.0), (20, 0, 2 / 2**20)],
)
def test_exact_mcnemar_by_hand(wins, losses, p):
    assert mcnemar_exact_p(wins, losses) == pytest.approx(p)
    assert mcnemar_exact_p(losses, wins) == pytest.approx(p)  # two-sided


def test_exact_mcnemar_for_many_disagreements():
    """Thousands of disagreements (a weak model over many towns) must not overflow."""
    assert mcnemar_exact_p(1100, 1100) == pytest.approx(1.0)
    assert 0.0 <= mcnemar_exact_p(2000, 10) < 1e-300
    assert mcnemar_exact_p(560, 500) == pytest.approx(0.0700, abs=1e-3)  # normal approx. + continuity


def test_wins_and_losses_count_only_the_queries_the_models_disagree_on():
    reference = pooled_hits([_report("a", [0, 1, 0, 3]), _report("b", [0, 0, 2, 3])])
    other = pooled_hits([_report("a", [0, 0, 2, 3]), _report("b", [1, 1, 2, 0])])
    # town a: ref right 0,1,3 / other right 0,2,3; town b: ref right 0,2,3 / other right 1,2
    r = compare(reference, other, "other")
    assert r == PairedResult("other", queries=8, reference_right=6, other_right=5, wins=3, losses=2)
    assert r.p_value == pytest.approx(1.0)


def test_reports_of_different_queries_are_refused():
    with pytest.raises(ValueError, match="different queries"):
        compare(pooled_hits([_report("a", [0, 1, 2, 3])]), pooled_hits([_report("a", [0, 1, 2])]), "short")
    with pytest.raises(ValueError, match="none of the reference's queries"):
        compare(pooled_hits([_report("a", [0, 1])]), pooled_hits([_report("b", [0, 1])]), "elsewhere")
    with pytest.raises(ValueError, match="two reports of one model"):
        pooled_hits([_report("a", [0]), _report("a", [0])])


def test_command_pools_towns_and_prints_one_row_per_other_model(tmp_path, capsys):
    paths = {}
    for label, answers in {"ref": ([0, 1, 2, 3], [0, 1, 2, 3]), "x": ([1, 1, 2, 3], [1, 0, 2, 3])}.items():
        for town, top1 in zip(("a", "b"), answers, strict=True):
            paths.setdefault(label, []).append(tmp_path / f"{label}-{town}.json")
            paths[label][-1].write_text(json.dumps(_report(town, top1)))
    args = [f"{label}={','.join(map(str, p))}" for label, p in paths.items()]
    assert main(["--reference", "ref", *args]) == 0
    assert "| x | 8 | 8 | 5 | 3 | 0 | 0.25 |" in capsys.readouterr().out
    assert main(["--reference", "ref", "--json", *args]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["wins"], row["losses"], row["p_value"]) == (3, 0, 0.25)
    with pytest.raises(SystemExit):
        main(["--reference", "nobody", *args])


def _hits_file(folder, checkpoint: str, town: str, right: list[bool]) -> None:
    folder.mkdir(exist_ok=True)
    hits = [[town, "q_sun", f"{k:06d}", hit] for k, hit in enumerate(right)]
    payload = {"checkpoint": f"ckpts/{checkpoint}.pt", "dataset": town, "hits": hits}
    (folder / f"{checkpoint}-{town}.json").write_text(json.dumps(payload))


def test_hits_dirs_of_two_seeds_pool_as_further_queries(tmp_path, capsys, caplog):
    """Each --hits-dir is one training seed: the same queries count once per folder, so wins and losses
    add up over seeds; a model missing from a folder is left out, not compared on fewer queries."""
    seed0, seed1 = tmp_path / "s0", tmp_path / "s1"
    _hits_file(seed0, "ref", "a", [True, True, True, False])
    _hits_file(seed0, "x", "a", [False, True, True, True])  # 1 win, 1 loss
    _hits_file(seed1, "ref", "a", [True, True, True, True])
    _hits_file(seed1, "x", "a", [False, False, True, True])  # 2 wins
    _hits_file(seed1, "only-seed1", "a", [True, True, True, True])
    assert main(["--reference", "ref", "--json", "--hits-dir", str(seed0)]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["queries"], row["wins"], row["losses"]) == (4, 1, 1)
    assert main(["--reference", "ref", "--json", "--hits-dir", str(seed0), "--hits-dir", str(seed1)]) == 0
    out = capsys.readouterr()
    (row,) = json.loads(out.out)
    assert (row["other"], row["queries"], row["reference_right"], row["wins"], row["losses"]) == (
        "x",
        8,
        7,
        3,
        1,
    )
    assert "only-seed1" in caplog.text  # warned through the prfusion.evaluation logger
    plot = tmp_path / "misses.png"
    args = ["--reference", "ref", "--hits-dir", str(seed0), "--hits-dir", str(seed1), "--plot", str(plot)]
    assert main(args) == 0 and plot.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit):  # one folder has no seeds to plot
        main(["--reference", "ref", "--hits-dir", str(seed0), "--plot", str(plot)])
    with pytest.raises(SystemExit):  # an empty folder is an error a person can act on
        main(["--reference", "ref", "--hits-dir", str(tmp_path / "empty")])


def test_a_model_scored_on_fewer_queries_is_a_usage_error_not_a_traceback(tmp_path):
    _hits_file(tmp_path / "h", "ref", "a", [True, True])
    _hits_file(tmp_path / "h", "short", "a", [True])
    with pytest.raises(SystemExit):
        main(["--reference", "ref", "--hits-dir", str(tmp_path / "h")])


def _matrix(folder, cells: dict[str, dict[str, list[int | None]]]) -> None:
    """A matrix folder: cells[model][column] is that cell's top-1 answers (as `_report`)."""
    for model, columns in cells.items():
        for column, top1 in columns.items():
            target = folder / "cells" / model / column
            target.mkdir(parents=True)
            (target / "report.json").write_text(json.dumps(_report("town", top1)))


def test_matrix_cells_pool_per_model_and_seeds_pool_as_further_queries(tmp_path, capsys):
    """Each cell is further queries; a cell one model lacks (refused) is left out for all; a cell of a
    sensor a model does not read is its clean cell; --cells narrows; a second --matrix (another training
    seed) adds its queries."""
    seed0, seed1 = tmp_path / "s0", tmp_path / "s1"
    _matrix(
        seed0,
        {
            "ref": {"clean": [0, 1, 2, 3], "lidar-beams=8": [0, 1, 2, 0], "no-lidar": [0, 0, 0, 0]},
            "other": {"clean": [0, 1, 2, 3], "lidar-beams=8": [0, 0, 0, 3]},
        },
    )
    _matrix(
        seed1,
        {
            "ref": {"clean": [0, 1, 2, 3], "lidar-beams=8": [0, 1, 2, 3]},
            "other": {"clean": [0, 1, 2, 0], "lidar-beams=8": [0, 0, 2, 3]},
        },
    )
    assert main(["--reference", "ref", "--json", "--matrix", str(seed0)]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["queries"], row["wins"], row["losses"]) == (8, 2, 1)  # no-lidar: "other" has no such cell
    assert main(["--reference", "ref", "--json", "--matrix", str(seed0), "--cells", "lidar-beams=8"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["queries"], row["wins"], row["losses"]) == (4, 2, 1)
    assert main(["--reference", "ref", "--json", "--matrix", str(seed0), "--matrix", str(seed1)]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert (row["queries"], row["wins"], row["losses"]) == (16, 4, 1)
    _matrix(
        tmp_path / "m",
        {
            "points": {"clean": [0, 1, 2, 3], "lidar-beams=8": [0, 1, 0, 0]},
            "image-gem": {"clean": [0, 1, 2, 0]},
        },
    )
    assert main(["--reference", "points", "--json", "--matrix", str(tmp_path / "m")]) == 0
    (row,) = json.loads(capsys.readouterr().out)  # image-gem's lidar-beams=8 is its clean cell
    assert (row["queries"], row["wins"], row["losses"]) == (8, 1, 1)
    with pytest.raises(SystemExit):
        main(["--reference", "ref", "--matrix", str(seed0), "--cells", "cam-blur=9"])
    with pytest.raises(SystemExit):
        main(["--reference", "ref", "--cells", "clean"])
