"""evaluation/report.py and evaluation/plots.py on hand-made answers (no server)."""

from __future__ import annotations

import json

import pytest

from evaluation.plots import recall_ylim, write_plots
from evaluation.report import (
    compare_main,
    recompute_ar1,
    render_comparison,
    render_markdown,
    summarize,
    write_report,
)

DATABASE = [
    {"place_id": f"db{i}", "run": "db", "frame": f"{i:06d}", "x": 30.0 * i, "y": 0.0} for i in range(4)
]


def _result(i: int, distance: float) -> dict:
    return {"place_id": f"db{i}", "distance": distance, "x": 30.0 * i, "y": 0.0}


QUERIES = [
    # sun run: q0 hits at rank 1, q1 at rank 2, q2 has no positive (skipped)
    {
        "run": "q_sun",
        "frame": "0",
        "condition": "sun",
        "x": 1.0,
        "y": 0.0,
        "results": [_result(0, 0.1), _result(1, 0.2)],
    },
    {
        "run": "q_sun",
        "frame": "1",
        "condition": "sun",
        "x": 61.0,
        "y": 0.0,
        "results": [_result(0, 0.1), _result(2, 0.3)],
    },
    {"run": "q_sun", "frame": "2", "condition": "sun", "x": 900.0, "y": 0.0, "results": [_result(3, 0.1)]},
    # night run: a tie at equal distance, the negative returned first → miss at rank 1
    {
        "run": "q_night",
        "frame": "0",
        "condition": "night",
        "x": 90.0,
        "y": 0.0,
        "results": [_result(0, 0.5), _result(3, 0.5)],
    },
    {
        "run": "q_night",
        "frame": "1",
        "condition": "night",
        "x": 29.0,
        "y": 3.0,
        "results": [_result(3, 0.4), _result(2, 0.6)],
    },
]


def test_summary_figures_by_hand():
    s = summarize(DATABASE, QUERIES, curve_n=3, thresholds_m=[10.0, 25.0])
    assert s["per_run"]["q_sun"]["R@1"] == pytest.approx(50.0)  # 1 of 2 evaluated
    assert s["per_run"]["q_sun"]["skipped"] == 1
    assert s["per_run"]["q_night"]["R@1"] == pytest.approx(0.0)
    assert s["per_run"]["q_night"]["R@N"] == {"1": 0.0, "2": 50.0, "3": 50.0}
    assert s["AR@N"] == {"1": 25.0, "2": 75.0, "3": 75.0}
    assert s["AR@1"] == pytest.approx(25.0)
    assert s["AR@1%"] == pytest.approx(25.0)  # |db| = 4 → N = 1
    assert s["R@1_by_condition"] == {"sun": 50.0, "night": 0.0}  # a 0 stays 0, not missing
    # every evaluated query is within 3.2 m of a database frame, so 10 m changes no skip and no hit
    assert s["AR@1_vs_threshold"] == {"10": 25.0, "25": 25.0}
    assert (s["evaluated_queries"], s["skipped_queries"], s["unknown_place_ids"]) == (4, 1, 0)


def test_recompute_from_raw_answers_matches():
    s = summarize(DATABASE, QUERIES)
    report = {**s, "database": DATABASE, "queries": QUERIES}
    assert recompute_ar1(report) == pytest.approx(s["AR@1"])


def test_unknown_place_ids_count_as_misses():
    queries = [
        {
            "run": "q",
            "frame": "0",
            "condition": "",
            "x": 0.0,
            "y": 0.0,
            "results": [{"place_id": "elsewhere", "distance": 0.0, "x": 0.0, "y": 0.0}, _result(0, 0.1)],
        }
    ]
    s = summarize(DATABASE, queries, curve_n=2)
    assert s["unknown_place_ids"] == 1
    assert s["AR@N"] == {"1": 0.0, "2": 100.0}


def test_recall_axes_start_near_the_lowest_value_so_close_models_can_be_told_apart():
    assert recall_ylim([98.9, 99.7, float("nan")]) == (95.0, 100.5)
    assert recall_ylim([33.8, 99.0]) == (30.0, 100.5)
    assert recall_ylim([0.5, 10.0]) == recall_ylim([]) == (0.0, 100.5)


def test_condition_plot_stays_readable_with_many_models(tmp_path):
    """Eight models (the ablation table) once made a 40-inch-wide bar chart."""
    from matplotlib.image import imread

    report = {**summarize(DATABASE, QUERIES), "database": DATABASE, "queries": QUERIES}
    names = write_plots(tmp_path, {f"model-{i}": report for i in range(8)})
    height, width = imread(tmp_path / "r1_by_condition.png").shape[:2]
    assert "r1_by_condition.png" in names and width <= 10 * 110 and height < width


def test_report_files_markdown_and_plots(tmp_path):
    report = {
        **summarize(DATABASE, QUERIES),
        "database": DATABASE,
        "queries": QUERIES,
        "dataset": {"name": "tiny"},
        "command": "prfusion eval --server X",
        "machine": "2-core CPU",
    }
    report["robustness"] = {
        "image_noise": [{"alpha": 0.0, "AR@1": 25.0}, {"alpha": 0.2, "AR@1": None}],
        "extrinsic": [{"t_e": 0.1, "r_e_deg": 1.0, "AR@1": 20.0}],
    }
    report["plots"] = write_plots(tmp_path, {"prfusion++": report})
    assert set(report["plots"]) == {
        "ar_at_n.png",
        "ar1_vs_threshold.png",
        "r1_by_condition.png",
        "ar1_vs_image_noise.png",
        "ar1_vs_extrinsic_error.png",
    }
    for name in report["plots"]:
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    json_path, md_path = write_report(tmp_path, report)
    loaded = json.loads(json_path.read_text())
    assert loaded["AR@1"] == 25.0 and len(loaded["queries"]) == 5
    md = md_path.read_text()
    assert "| sun | night | AR@1% | AR@1 |" in md
    assert "| 50.0 | 0.0 | 25.0 | 25.0 |" in md
    assert "| 0.2 | – |" in md  # a missing figure is shown as a dash, not NaN
    assert "prfusion eval --server X" in md and "![ar_at_n](ar_at_n.png)" in md
    assert render_markdown(loaded) == md


def test_comparison_table_and_command(tmp_path):
    base = summarize(DATABASE, QUERIES)
    better = {**base, "AR@1": 50.0, "R@1_by_condition": {"sun": 100.0, "snow": 10.0}}
    (tmp_path / "a.json").write_text(json.dumps(base))
    (tmp_path / "b.json").write_text(json.dumps(better))
    assert (
        compare_main(
            [
                f"points={tmp_path / 'a.json'}",
                f"prfusion++={tmp_path / 'b.json'}",
                "--out",
                str(tmp_path / "cmp"),
            ]
        )
        == 0
    )
    md = (tmp_path / "cmp" / "comparison.md").read_text()
    assert "| model | sun | night | snow | AR@1% | AR@1 |" in md
    assert "| points | 50.0 | 0.0 | – | 25.0 | 25.0 |" in md
    assert "| prfusion++ | 100.0 | – | 10.0 | 25.0 | 50.0 |" in md
    assert (tmp_path / "cmp" / "ar_at_n.png").is_file()
    assert render_comparison({"x": base}, "T").startswith("## T")
