"""Turn raw query answers into `report.json` / `report.md` (no server needed).

Inputs are plain records, exactly what `report.json` stores, so the figures can always be recomputed
from the file (`recompute_ar1` does that):

- database: ``[{"place_id", "run", "frame", "x", "y"}]`` — what was enrolled;
- queries: ``[{"run", "frame", "condition", "x", "y", "results": [{"place_id", "distance", "x",
  "y"}]}]`` — the server's answers in the order returned (rank 1 first; never re-sorted, so ties in
  distance keep the server's order).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.metrics import (
    NO_RESULT,
    POSITIVE_THRESHOLD_M,
    RunRecall,
    average_recall,
    average_recall_one_percent,
    evaluate_run,
    recall_at_1_by_condition,
    recall_at_1_vs_threshold,
)

CURVE_N = 25
THRESHOLDS_M = tuple(float(t) for t in range(10, 26))
SHOWN_N = ("1", "2", "3", "5", "10", "15", "20", "25")


def _group_by_run(queries: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
    runs: dict[str, list[Mapping[str, Any]]] = {}
    for query in queries:
        runs.setdefault(str(query["run"]), []).append(query)
    return runs


def retrieved_indices(
    queries: Sequence[Mapping[str, Any]], index_of: Mapping[str, int], k: int
) -> tuple[np.ndarray, int]:
    """Q×k database indices of the answers (−1 pads short lists) and how many place ids were unknown."""
    retrieved = np.full((len(queries), k), NO_RESULT, dtype=np.int64)
    unknown = 0
    for q, query in enumerate(queries):
        for r, result in enumerate(query["results"][:k]):
            index = index_of.get(str(result["place_id"]))
            if index is None:
                unknown += 1
            else:
                retrieved[q, r] = index
    return retrieved, unknown


def _finite_or_none(value: float) -> float | None:
    return (
        None if value is None or (isinstance(value, float) and math.isnan(value)) else round(float(value), 4)
    )


def _recall_dict(recall: np.ndarray) -> dict[str, float | None]:
    return {str(n): _finite_or_none(v) for n, v in enumerate(recall, start=1)}


def summarize(
    database: Sequence[Mapping[str, Any]],
    queries: Sequence[Mapping[str, Any]],
    threshold_m: float = POSITIVE_THRESHOLD_M,
    curve_n: int = CURVE_N,
    thresholds_m: Iterable[float] = THRESHOLDS_M,
) -> dict[str, Any]:
    """The recall figures of one evaluation: AR@N (N = 1..curve_n), AR@1%, per-run and per-condition."""
    if not database:
        raise ValueError("cannot evaluate against an empty database")
    database_xy = np.array([[float(d["x"]), float(d["y"])] for d in database])
    index_of = {str(d["place_id"]): i for i, d in enumerate(database)}
    per_run: dict[str, dict[str, Any]] = {}
    recalls: list[RunRecall] = []
    conditions: dict[str, str] = {}
    threshold_curves = []
    thresholds = list(thresholds_m)
    unknown_total = 0
    for run, run_queries in _group_by_run(queries).items():
        query_xy = np.array([[float(q["x"]), float(q["y"])] for q in run_queries])
        retrieved, unknown = retrieved_indices(run_queries, index_of, curve_n)
        unknown_total += unknown
        result = evaluate_run(database_xy, query_xy, retrieved, threshold_m)
        recalls.append(result)
        conditions[run] = str(run_queries[0].get("condition", ""))
        threshold_curves.append(recall_at_1_vs_threshold(database_xy, query_xy, retrieved, thresholds))
        per_run[run] = {
            "condition": conditions[run],
            "queries": len(run_queries),
            "evaluated": result.evaluated,
            "skipped": result.skipped,
            "R@1": _finite_or_none(result.at(1)),
            "R@1%": _finite_or_none(result.recall_one_percent),
            "R@N": _recall_dict(result.recall),
        }
    ar = average_recall(recalls)
    by_condition = recall_at_1_by_condition(
        {r: (float("nan") if v["R@1"] is None else v["R@1"]) for r, v in per_run.items()}, conditions
    )
    curves = np.array(threshold_curves) if threshold_curves else np.zeros((0, len(thresholds)))
    with np.errstate(all="ignore"):
        ar_vs_threshold = [
            float(np.nanmean(col)) if np.isfinite(col).any() else float("nan") for col in curves.T
        ]
    return {
        "AR@1": _finite_or_none(ar[0]) if len(ar) else None,
        "AR@1%": _finite_or_none(average_recall_one_percent(recalls)),
        "AR@N": _recall_dict(ar),
        "R@1_by_condition": {c: _finite_or_none(v) for c, v in by_condition.items()},
        "AR@1_vs_threshold": {
            f"{t:g}": _finite_or_none(v) for t, v in zip(thresholds, ar_vs_threshold, strict=True)
        },
        "one_percent_n": recalls[0].one_percent_n if recalls else None,
        "positive_threshold_m": threshold_m,
        "database_size": len(database),
        "query_count": len(queries),
        "evaluated_queries": int(sum(r.evaluated for r in recalls)),
        "skipped_queries": int(sum(r.skipped for r in recalls)),
        "unknown_place_ids": unknown_total,
        "per_run": per_run,
    }


QueryKey = tuple[str, str, str]  # (dataset name, run, frame)


def top1_hits(report: Mapping[str, Any]) -> dict[QueryKey, bool]:
    """Every evaluated query of a report -> whether its first answer lies within the threshold.

    Positions of the results, not place ids; a query is skipped when no database entry lies that close.
    """
    threshold = float(report["positive_threshold_m"])
    database_xy = np.array([[d["x"], d["y"]] for d in report["database"]], dtype=np.float64)
    dataset = str(report.get("dataset", {}).get("name", ""))
    hits: dict[QueryKey, bool] = {}
    for query in report["queries"]:
        qxy = np.array([query["x"], query["y"]], dtype=np.float64)
        if np.min(np.linalg.norm(database_xy - qxy, axis=1)) > threshold:
            continue
        results = query["results"]
        hit = bool(results) and math.dist((results[0]["x"], results[0]["y"]), qxy) <= threshold
        hits[(dataset, str(query["run"]), str(query["frame"]))] = hit
    return hits


def recompute_ar1(report: Mapping[str, Any]) -> float:
    """AR@1 straight from the raw answers in a report (``top1_hits``), independent of `summarize`'s id
    mapping."""
    per_run: dict[str, list[bool]] = {}
    for (_, run, _), hit in top1_hits(report).items():
        per_run.setdefault(run, []).append(hit)
    return float(np.mean([100.0 * np.mean(hits) for hits in per_run.values()]))


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def render_markdown(report: Mapping[str, Any]) -> str:
    """report.md: the Boreas-style table, AR@N, per-run figures, threshold and robustness tables."""
    conditions = list(report["R@1_by_condition"])
    lines = [f"# Place-recognition report: {report.get('dataset', {}).get('name', 'dataset')}", ""]
    info = report.get("server", {})
    if info:
        lines += [
            f"Model `{info.get('model', '?')}` (descriptor {info.get('descriptor_dim', '?')}-d, checkpoint "
            f"sha256 `{str(info.get('checkpoint_sha256', '?'))[:12]}`), index {info.get('index', '?')}.",
            "",
        ]
    lines += [
        f"Protocol: PointNetVLAD / MinkLoc++, positive within {report['positive_threshold_m']:g} m; "
        f"{report['database_size']} database places, {report['query_count']} queries "
        f"({report['skipped_queries']} without a positive, skipped); "
        f"AR@1% uses N = {report['one_percent_n']}.",
        "",
        "| " + " | ".join([*conditions, "AR@1%", "AR@1"]) + " |",
        "|" + "---|" * (len(conditions) + 2),
        "| "
        + " | ".join([_fmt(report["R@1_by_condition"][c]) for c in conditions])
        + f" | {_fmt(report['AR@1%'])} | {_fmt(report['AR@1'])} |",
        "",
        "## AR@N",
        "",
    ]
    shown = [n for n in report["AR@N"] if n in SHOWN_N]
    lines += [
        "| N | " + " | ".join(shown) + " |",
        "|---|" + "---|" * len(shown),
        "| AR@N | " + " | ".join(_fmt(report["AR@N"][n]) for n in shown) + " |",
        "",
        "## Query runs",
        "",
        "| run | condition | queries | skipped | R@1 | R@1% |",
        "|---|---|---|---|---|---|",
    ]
    for run, figures in report["per_run"].items():
        lines.append(
            f"| {run} | {figures['condition']} | {figures['queries']} | {figures['skipped']} | "
            f"{_fmt(figures['R@1'])} | {_fmt(figures['R@1%'])} |"
        )
    curve = report["AR@1_vs_threshold"]
    lines += [
        "",
        "## AR@1 against the positive threshold",
        "",
        "| threshold (m) | " + " | ".join(curve) + " |",
    ]
    lines += ["|---|" + "---|" * len(curve), "| AR@1 | " + " | ".join(_fmt(v) for v in curve.values()) + " |"]
    robustness = report.get("robustness", {})
    if robustness.get("image_noise"):
        lines += ["", "## AR@1 under image Gaussian noise (Î = I + α·δ, I in [0, 1])", ""]
        lines += ["Noise is added to the query images only; the database is enrolled clean.", ""]
        lines += ["| α | AR@1 |", "|---|---|"]
        lines += [f"| {p['alpha']:g} | {_fmt(p['AR@1'])} |" for p in robustness["image_noise"]]
    if robustness.get("extrinsic"):
        lines += ["", "## AR@1 under extrinsic calibration error", ""]
        lines += [
            "Queries are sent with a rig whose extrinsics carry the error; the database uses the true rig.",
            "",
        ]
        lines += ["| t_e (m) | r_e (°) | AR@1 |", "|---|---|---|"]
        lines += [f"| {p['t_e']:g} | {p['r_e_deg']:g} | {_fmt(p['AR@1'])} |" for p in robustness["extrinsic"]]
    plots = report.get("plots", [])
    if plots:
        lines += ["", "## Plots", ""] + [f"![{Path(p).stem}]({p})" for p in plots]
    command = report.get("command")
    if command:
        lines += ["", f"Produced by `{command}` on {report.get('machine', 'an unrecorded machine')}."]
    return "\n".join(lines) + "\n"


def write_report(out_dir: str | Path, report: Mapping[str, Any]) -> tuple[Path, Path]:
    """Write report.json and report.md under ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "report.json", out_dir / "report.md"
    json_path.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    md_path.write_text(render_markdown(report))
    return json_path, md_path


def render_comparison(reports: Mapping[str, Mapping[str, Any]], title: str = "Results") -> str:
    """The paper's Boreas-style table (per-condition R@1, AR@1%, AR@1), one row per model / report."""
    conditions: list[str] = []
    for report in reports.values():
        conditions += [c for c in report["R@1_by_condition"] if c not in conditions]
    lines = [
        f"## {title}",
        "",
        "| model | " + " | ".join([*conditions, "AR@1%", "AR@1"]) + " |",
        "|---|" + "---|" * (len(conditions) + 2),
    ]
    for label, report in reports.items():
        cells = [_fmt(report["R@1_by_condition"].get(c)) for c in conditions]
        lines.append(
            f"| {label} | " + " | ".join([*cells, _fmt(report["AR@1%"]), _fmt(report["AR@1"])]) + " |"
        )
    return "\n".join(lines) + "\n"


def compare_main(argv: Sequence[str] | None = None) -> int:
    """`python -m evaluation.report LABEL=REPORT.json ... --out DIR`: comparison table + combined plots."""
    import argparse

    from evaluation.plots import write_plots

    parser = argparse.ArgumentParser(prog="python -m evaluation.report", description=compare_main.__doc__)
    parser.add_argument("reports", nargs="+", help="LABEL=path/to/report.json (one per model)")
    parser.add_argument("--out", required=True, type=Path, help="folder for comparison.md and the plots")
    parser.add_argument("--title", default="Results")
    args = parser.parse_args(argv)
    reports: dict[str, dict[str, Any]] = {}
    for item in args.reports:
        label, sep, path = item.partition("=")
        if not sep:
            parser.error(f"expected LABEL=path/to/report.json, got {item!r}")
        reports[label] = json.loads(Path(path).read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(args.out, reports)
    text = render_comparison(reports, args.title) + "\n" + "\n".join(f"![{Path(p).stem}]({p})" for p in plots)
    (args.out / "comparison.md").write_text(text + "\n")
    print(f"compared {len(reports)} reports -> {args.out / 'comparison.md'} and {len(plots)} plots")
    return 0


if __name__ == "__main__":
    raise SystemExit(compare_main())
