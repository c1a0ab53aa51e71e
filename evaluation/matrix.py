"""The robustness matrix (issue 19) through the HTTP API: rows are served models, columns the clean
held-out town, each sensor degradation at two strengths, each sensor missing and the hard SynthTown tier.

    python -m evaluation.matrix run --server MODEL=URL ... --token T --dataset TOWN --hard-dataset HARD \\
        --out DIR
    python -m evaluation.matrix offline --model MODEL=CKPT ... --dataset TOWN --hard-dataset HARD --out DIR
    python -m evaluation.matrix table --out DIR        # matrix.json, matrix.md, matrix.png from DIR/cells
    python -m evaluation.matrix compare --before OLD --after NEW   # before -> after, issue 20's checks

``run`` calls the same harness as `prfusion eval --degrade SPEC` once per cell, in one process, against
servers that stay up: each model's database is enrolled once per town and every degraded query pass is
answered against it. Cells run column by column (every model, then the next column), most informative
columns first, and a cell whose report exists is skipped, so an interrupted run resumes and a run cut
short leaves whole columns. Cells a model cannot use are not queried: a degradation of a sensor the
model does not read equals its clean score by construction (and one such cell per single-sensor model
is measured as a check). A missing sensor is a one-sensor query (issue 20): "n/a" for a single-sensor
model that has no input left, measured for a fused model, and "n/a (refused)" when the server answers 422
sensor-required (a checkpoint without a missing-sensor path).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from client import APIError
from evaluation.harness import EvalOptions, run_evaluation
from sensordata.degrade import KEYS, parse_spec

# Which sensors each shipped checkpoint's descriptor reads (model/checkpoints/*.json "head").
SENSORS = {
    "image-gem": {"camera"},
    "points": {"lidar"},
    "late-fusion": {"camera", "lidar"},
    "prfusion": {"camera", "lidar"},
    "prfusion++": {"camera", "lidar"},
}
MILD = {
    "lidar-beams": "16",
    "lidar-range": "40",
    "lidar-sector": "90",
    "lidar-drop": "0.5",
    "lidar-noise": "0.1",
    "cam-exposure": "0.4",
    "cam-blur": "5",
    "cam-occlude": "0.15",
    "cam-jpeg": "20",
}
SEVERE = {
    "lidar-beams": "8",
    "lidar-range": "20",
    "lidar-sector": "180",
    "lidar-drop": "0.9",
    "lidar-noise": "0.5",
    "cam-exposure": "0.12",
    "cam-blur": "15",
    "cam-occlude": "0.4",
    "cam-jpeg": "5",
}
HARD = "hard tier"


@dataclass(frozen=True)
class Column:
    """One matrix column: a label, the degrade spec ("" = clean) and whether it queries the hard town."""

    label: str
    spec: str = ""
    hard: bool = False

    @property
    def slug(self) -> str:
        return "hard" if self.hard else (self.spec.replace(",", "+") or "clean")

    @property
    def sensor(self) -> str | None:
        parsed = parse_spec(self.spec)
        return None if not parsed else KEYS[parsed.steps[0][0]].sensor


def columns() -> list[Column]:
    """The columns in table order: clean, hard tier, each degradation mild then severe, sensors missing."""
    out = [Column("clean"), Column(HARD, hard=True)]
    for key in MILD:
        out += [
            Column(f"{key}={MILD[key]}", f"{key}={MILD[key]}"),
            Column(f"{key}={SEVERE[key]}", f"{key}={SEVERE[key]}"),
        ]
    return [*out, Column("no-lidar", "no-lidar"), Column("no-camera", "no-camera")]


def run_order() -> list[Column]:
    """Most informative first: clean, hard tier, the severe degradations, then the mild ones."""
    cols = {c.label: c for c in columns()}
    severe = [cols[f"{k}={v}"] for k, v in SEVERE.items()]
    mild = [cols[f"{k}={v}"] for k, v in MILD.items()]
    missing = [cols["no-lidar"], cols["no-camera"]]
    return [cols["clean"], cols[HARD], *severe, *missing, *mild]


CHECKS = {"image-gem": "lidar-drop=0.9", "points": "cam-exposure=0.12"}  # measured "= clean" cells


def cell_status(model: str, column: Column) -> str:
    """What a cell is: "measure", "same as clean" (a degraded sensor the model does not read) or "n/a"
    (a sensor it needs is missing)."""
    sensors = SENSORS.get(model, {"camera", "lidar"})
    if column.spec in ("no-lidar", "no-camera"):
        missing = "lidar" if column.spec == "no-lidar" else "camera"
        if missing not in sensors:
            return "same as clean"
        return "n/a" if sensors == {missing} else "measure"
    if column.sensor is not None and column.sensor not in sensors:
        return "measure" if CHECKS.get(model) == column.spec else "same as clean"
    return "measure"


def cell_dir(out: Path, model: str, column: Column) -> Path:
    return out / "cells" / model / column.slug


REFUSED = "refused.json"  # in a cell's folder: the server refused the cell's queries (422 sensor-required)


def run_cells(
    servers: dict[str, str],
    token: str,
    dataset: Path,
    hard_dataset: Path | None,
    out: Path,
    seed: int,
    k: int,
) -> int:
    """Query every cell that needs measuring and has no report yet; returns how many were run."""
    done = 0
    plan = [c for c in run_order() if not c.hard or hard_dataset is not None]
    for column in plan:
        for model, url in servers.items():
            target = cell_dir(out, model, column)
            measured = (target / "report.json").is_file() or (target / REFUSED).is_file()
            if cell_status(model, column) != "measure" or measured:
                continue
            started = time.perf_counter()
            cell_dataset = hard_dataset if column.hard else dataset
            try:
                report = run_evaluation(
                    EvalOptions(
                        server=url,
                        dataset=cell_dataset,
                        token=token,
                        out=target,
                        k=k,
                        seed=seed,
                        degrade=column.spec,
                        progress=False,
                        command=_command(url, cell_dataset, target, column.spec, seed, k),
                    )
                )
            except APIError as err:
                if err.status != 422 or not str(err.problem.get("type", "")).endswith("sensor-required"):
                    print(f"matrix {model} | {column.label}: FAILED {err}", flush=True)
                    continue
                record_refused(target, model, column, err.status, err.detail)
                continue
            except Exception as err:  # one failed cell (a timeout, a dead server) must not end the matrix
                print(f"matrix {model} | {column.label}: FAILED {type(err).__name__}: {err}", flush=True)
                continue
            done += 1
            print_cell(model, column, report, started)
    return done


def record_refused(target: Path, model: str, column: Column, status: int, detail: str) -> None:
    """A one-sensor cell the model refused (422 sensor-required): n/a in the table, not queried again."""
    target.mkdir(parents=True, exist_ok=True)
    (target / REFUSED).write_text(json.dumps({"status": status, "detail": detail}) + "\n")
    print(f"matrix {model} | {column.label}: refused ({detail})", flush=True)


def print_cell(model: str, column: Column, report: dict[str, Any], started: float) -> None:
    """One progress line per measured cell."""
    print(
        f"matrix {model} | {column.label}: AR@1 {report['AR@1']:.1f} over {report['query_count']} "
        f"queries in {time.perf_counter() - started:.0f} s ({time.strftime('%H:%M:%S')})",
        flush=True,
    )


def _command(url: str, dataset: Path, out: Path, spec: str, seed: int, k: int) -> str:
    words = f"prfusion eval --server {url} --dataset {dataset} --token $TOKEN --out {out} --k {k}"
    return words + (f" --degrade {spec} --seed {seed}" if spec else "")


def build_matrix(out: Path, models: Sequence[str]) -> dict[str, Any]:
    """matrix.json's content from the cell reports under ``out``: AR@1 or why a cell has none."""
    cols = columns()
    rows: dict[str, dict[str, Any]] = {}
    meta: dict[str, Any] = {}
    for model in models:
        row: dict[str, Any] = {}
        clean_file = cell_dir(out, model, cols[0]) / "report.json"
        clean = json.loads(clean_file.read_text())["AR@1"] if clean_file.is_file() else None
        for column in cols:
            status = cell_status(model, column)
            report_file = cell_dir(out, model, column) / "report.json"
            if status == "n/a":
                row[column.label] = {
                    "AR@1": None,
                    "note": "n/a (needs both sensors)"
                    if len(SENSORS.get(model, "ab")) > 1
                    else "n/a (no input left)",
                }
            elif status == "same as clean" and not report_file.is_file():
                row[column.label] = {
                    "AR@1": clean,
                    "note": "= clean (the model reads no "
                    + ("LiDAR" if column.sensor == "lidar" or column.spec == "no-lidar" else "camera")
                    + ")",
                }
            elif (cell_dir(out, model, column) / REFUSED).is_file():
                row[column.label] = {"AR@1": None, "note": "n/a (refused: needs both sensors)"}
            elif report_file.is_file():
                report = json.loads(report_file.read_text())
                row[column.label] = {
                    "AR@1": report["AR@1"],
                    "queries": report["query_count"],
                    "by_condition": report.get("R@1_by_condition", {}),
                }
                meta.setdefault("database_size", {})[column.slug] = report["database_size"]
                meta.setdefault("datasets", {})[column.slug] = report["dataset"]["path"]
                if report.get("in_process"):  # evaluation/matrix_offline.py, not through HTTP
                    meta["in_process"] = True
            else:
                row[column.label] = {"AR@1": None, "note": "not measured (the run stopped before this cell)"}
        rows[model] = row
    return {
        "columns": [{"label": c.label, "spec": c.spec, "hard": c.hard} for c in cols],
        "mild": MILD,
        "severe": SEVERE,
        "rows": rows,
        **meta,
    }


def _cell_text(cell: dict[str, Any]) -> str:
    if cell["AR@1"] is None:
        return "not run" if cell["note"].startswith("not measured") else cell["note"]
    return f"= {cell['AR@1']:.1f}" if cell.get("note") else f"{cell['AR@1']:.1f}"


def _table_groups(matrix: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The two tables' column labels: clean, hard tier and the LiDAR columns; clean and the camera ones."""
    labels = [c["label"] for c in matrix["columns"]]
    camera = [label for label in labels if label.startswith(("cam-", "no-camera"))]
    return [label for label in labels if label not in camera], ["clean", *camera]


def render_markdown(matrix: dict[str, Any]) -> str:
    """Two tables, rows the models: clean, hard tier and the LiDAR columns; clean and the camera columns.
    "= x": equals the clean score by construction; "not run": the run stopped before that cell."""
    out = []
    for group in _table_groups(matrix):
        out += ["| model | " + " | ".join(group) + " |", "|---|" + "---|" * len(group)]
        for model, row in matrix["rows"].items():
            out.append(f"| {model} | " + " | ".join(_cell_text(row[label]) for label in group) + " |")
        out.append("")
    return "\n".join(out)


def _value(matrix: dict[str, Any], model: str, label: str) -> float | None:
    row = matrix["rows"].get(model)
    return None if row is None or label not in row else row[label]["AR@1"]


def render_comparison(before: dict[str, Any], after: dict[str, Any]) -> str:
    """The two tables of ``render_markdown`` with "before → after" in every cell both matrices have."""

    def text(matrix: dict[str, Any], model: str, label: str) -> str:
        row = matrix["rows"].get(model)
        return "—" if row is None or label not in row else _cell_text(row[label])

    out = []
    for group in _table_groups(after):
        out += ["| model | " + " | ".join(group) + " |", "|---|" + "---|" * len(group)]
        for model in after["rows"]:
            cells = [f"{text(before, model, label)} → {text(after, model, label)}" for label in group]
            out.append(f"| {model} | " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def fusion_checks(matrix: dict[str, Any], fused: str = "prfusion++") -> list[dict[str, Any]]:
    """Issue 20's acceptance, cell by cell, for ``fused`` against the single-sensor models and late fusion
    on the same queries: the bar each cell sets and whether it is met."""
    checks: list[dict[str, Any]] = []

    def add(label: str, bar: str, ok: bool | None, **values: float | None) -> None:
        checks.append({"column": label, "bar": bar, "pass": ok, **values})

    for column in matrix["columns"]:
        label = column["label"]
        got = _value(matrix, fused, label)
        image, points = _value(matrix, "image-gem", label), _value(matrix, "points", label)
        late = _value(matrix, "late-fusion", label)
        if got is None:
            note = matrix["rows"].get(fused, {}).get(label, {}).get("note", "")
            refused = note.startswith("n/a (refused")
            if refused:
                add(label, "refused: a one-sensor query the model cannot answer", False)
            else:
                add(label, "no value for the fused model", None)
            continue
        if label == "no-lidar":
            ok = image is not None and got >= image - 1
            add(label, "≥ image-gem − 1", ok, fused=got, image_gem=image)
        elif label == "no-camera":
            ok = points is not None and got >= points - 1
            add(label, "≥ points − 1", ok, fused=got, points=points)
        elif label == HARD and (image is None or points is None):
            add(label, "no single-sensor value", None, fused=got)
        elif label == HARD:
            best = max(image, points)
            ok = image <= 90 and points <= 90 and got >= best + 3
            add(label, "image-gem, points ≤ 90; ≥ their max + 3", ok, fused=got, best_single=best)
        else:
            singles = [v for v in (image, points) if v is not None]
            best = max(singles) if singles else None
            if best is None:
                add(label, "no single-sensor value", None, fused=got)
            elif best < 97:
                ok = got >= best + 2 and (late is None or got >= late + 2)
                bar = "≥ best single + 2 and ≥ late-fusion + 2"
                add(label, bar, ok, fused=got, best_single=best, late=late)
            else:
                add(label, "≥ best single − 0.5", got >= best - 0.5, fused=got, best_single=best, late=late)
        if label == "clean":
            night = matrix["rows"][fused][label].get("by_condition", {}).get("night")
            add("clean ≥ 99", "≥ 99", got >= 99, fused=got)
            if night is not None:
                add("clean, night ≥ 97", "≥ 97", night >= 97, fused=night)
    return checks


def render_checks(checks: list[dict[str, Any]]) -> str:
    def fmt(value: float | None) -> str:
        return "—" if value is None else f"{value:.1f}"

    lines = ["| column | fused | best single | late fusion | bar | met |", "|---|---:|---:|---:|---|---|"]
    for c in checks:
        single = c.get("best_single", c.get("image_gem", c.get("points")))
        met = {True: "yes", False: "**no**", None: "—"}[c["pass"]]
        row = [c["column"], fmt(c.get("fused")), fmt(single), fmt(c.get("late")), c["bar"], met]
        lines.append("| " + " | ".join(row) + " |")
    passed = sum(1 for c in checks if c["pass"])
    failed = sum(1 for c in checks if c["pass"] is False)
    lines += ["", f"{passed} met, {failed} not met, {len(checks) - passed - failed} without a value."]
    return "\n".join(lines)


def plot_matrix(matrix: dict[str, Any], path: Path) -> Path:
    """A heat map of AR@1 (models × columns), values written in, hatched where there is no value."""
    import numpy as np
    from matplotlib.figure import Figure

    labels = [c["label"] for c in matrix["columns"]]
    models = list(matrix["rows"])
    values = np.array(
        [
            [np.nan if matrix["rows"][m][c]["AR@1"] is None else matrix["rows"][m][c]["AR@1"] for c in labels]
            for m in models
        ]
    )
    fig = Figure(figsize=(1.0 + 0.55 * len(labels), 1.2 + 0.5 * len(models)))
    ax = fig.subplots()
    image = ax.imshow(np.ma.masked_invalid(values), cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    ax.set_facecolor("#dddddd")
    for i in range(len(models)):
        for j in range(len(labels)):
            cell = matrix["rows"][models[i]][labels[j]]
            text = (
                "n/a" if np.isnan(values[i, j]) else f"{values[i, j]:.0f}" + ("=" if cell.get("note") else "")
            )
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(models)), models, fontsize=8)
    how = "in process" if matrix.get("in_process") else "through HTTP"
    ax.set_title(
        f"AR@1 (%) {how}; '=' equals clean by construction, n/a: a needed sensor is missing", fontsize=8
    )
    fig.colorbar(image, ax=ax, fraction=0.02, pad=0.01)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.matrix", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="query every missing cell")
    run.add_argument("--server", action="append", required=True, help="MODEL=URL, once per served model")
    run.add_argument("--token", required=True)
    run.add_argument("--dataset", required=True, type=Path, help="the held-out town")
    run.add_argument("--hard-dataset", type=Path, help="the held-out hard-tier town")
    run.add_argument("--out", required=True, type=Path)
    run.add_argument("--seed", type=int, default=0, help="seed of the degradations")
    run.add_argument("--k", type=int, default=25)
    offline = sub.add_parser(
        "offline", help="the same cells in process, no servers (evaluation/matrix_offline.py)"
    )
    offline.add_argument(
        "--model", action="append", required=True, help="MODEL=CHECKPOINT.pt, once per row (e.g. points=x.pt)"
    )
    offline.add_argument("--dataset", required=True, type=Path, help="the held-out town")
    offline.add_argument("--hard-dataset", type=Path, help="the held-out hard-tier town")
    offline.add_argument("--out", required=True, type=Path)
    offline.add_argument("--seed", type=int, default=0, help="seed of the degradations")
    offline.add_argument("--threads", type=int, default=2, help="torch threads")
    table = sub.add_parser("table", help="matrix.json / matrix.md / matrix.png from the cell reports")
    table.add_argument("--out", required=True, type=Path)
    table.add_argument("--models", default=",".join(SENSORS), help="row order, comma-separated")
    compare = sub.add_parser("compare", help="before -> after tables and issue 20's checks (compare.md)")
    compare.add_argument("--before", required=True, type=Path, help="the earlier run's folder")
    compare.add_argument("--after", required=True, type=Path, help="the later run's folder")
    compare.add_argument("--models", default=",".join(SENSORS), help="row order, comma-separated")
    args = parser.parse_args(argv)
    if args.command == "compare":
        names = [m for m in args.models.split(",") if (args.after / "cells" / m).is_dir()]
        before = build_matrix(args.before, [m for m in names if (args.before / "cells" / m).is_dir()])
        after = build_matrix(args.after, names)
        text = "\n".join([render_comparison(before, after), render_checks(fusion_checks(after)), ""])
        (args.after / "compare.md").write_text(text)
        print(text)
        return 0
    if args.command == "run":
        servers = dict(item.split("=", 1) for item in args.server)
        count = run_cells(servers, args.token, args.dataset, args.hard_dataset, args.out, args.seed, args.k)
        print(f"matrix: {count} cells queried -> {args.out / 'cells'}")
        return 0
    if args.command == "offline":
        from evaluation.matrix_offline import run_offline

        models = {name: Path(path) for name, path in (item.split("=", 1) for item in args.model)}
        count = run_offline(models, args.dataset, args.hard_dataset, args.out, args.seed, args.threads)
        print(f"matrix: {count} cells embedded in process -> {args.out / 'cells'}")
        return 0
    models = [m for m in args.models.split(",") if (args.out / "cells" / m).is_dir()]
    if not models:
        print(f"matrix: no cell reports under {args.out / 'cells'}", file=sys.stderr)
        return 2
    matrix = build_matrix(args.out, models)
    (args.out / "matrix.json").write_text(json.dumps(matrix, indent=1) + "\n")
    (args.out / "matrix.md").write_text(render_markdown(matrix))
    plot_matrix(matrix, args.out / "matrix.png")
    print(f"matrix: {args.out / 'matrix.md'}, matrix.json, matrix.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
