"""`python -m evaluation.paired`: is one model's top-1 really better than another's on the same queries?

When both are right on almost every query, two models differ by a handful, and a difference on one town
can be the luck of a few frames. Each `report.json` keeps every query's answers, so two models evaluated
on the same towns can be compared query by query: how many queries only the reference gets right
(wins), how many only the other model gets right (losses), and the exact two-sided McNemar (sign) test
of wins against losses; queries both get right or both miss say nothing about which is better.

A query's top-1 is right when its first result lies within the report's positive threshold of the
query (`evaluation.report.top1_hits`, what `recompute_ar1` counts); queries with no database frame that
close are left out, as the protocol skips them. Reports of several towns pool: queries are matched by
(dataset, run, frame). The same test runs on towns scored in-process: `python -m model.evaluate --hits DIR`
writes one file of hits per checkpoint and town, and those files stand in for reports here.

    R=var/results/report
    python -m evaluation.paired --reference prfusion++ \\
        prfusion++=$R-prfusion++-3001/report.json,$R-prfusion++-3002/report.json \\
        late-fusion=$R-late-fusion-3001/report.json,$R-late-fusion-3002/report.json
    python -m model.evaluate --dataset TOWN... --checkpoints model/checkpoints/*.pt --hits var/hits
    python -m evaluation.paired --reference prfusion++ --hits-dir var/hits

`--hits-dir` repeats: each folder holds the same models trained with another seed, and every (folder,
query) pair counts once, so the test pools the seeds (`hits_folder`). Per-seed tables say whether one
seed carries the pooled result.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evaluation import matrix
from evaluation.plots import plot_misses
from evaluation.report import QueryKey, top1_hits

log = logging.getLogger("prfusion.evaluation")


def report_hits(report: Mapping[str, Any]) -> dict[QueryKey, bool]:
    """The top-1 hits of an HTTP `report.json`, or of a `python -m model.evaluate --hits` file (which
    lists them as [dataset, run, frame, hit])."""
    if "hits" in report:
        return {(str(d), str(run), str(frame)): bool(hit) for d, run, frame, hit in report["hits"]}
    return top1_hits(report)


def pooled_hits(reports: Iterable[Mapping[str, Any]]) -> dict[QueryKey, bool]:
    """The hits of several reports (one per town); a query met twice is a mistake, not a vote."""
    pooled: dict[QueryKey, bool] = {}
    for report in reports:
        hits = report_hits(report)
        if overlap := pooled.keys() & hits.keys():
            raise ValueError(
                f"{len(overlap)} queries appear in two reports of one model, e.g. {min(overlap)}"
            )
        pooled.update(hits)
    return pooled


def hits_folder(folder: Path, tag: str | None = None) -> dict[str, dict[QueryKey, bool]]:
    """Every `python -m model.evaluate --hits` file in ``folder``, pooled per checkpoint stem. With a
    ``tag`` each query's dataset reads ``tag/dataset``, so folders of other training seeds pool with it
    as further queries instead of colliding with it."""
    by_checkpoint: dict[str, list[dict[str, Any]]] = {}
    for path in sorted(folder.glob("*.json")):
        payload = json.loads(path.read_text())
        by_checkpoint.setdefault(Path(payload["checkpoint"]).stem, []).append(payload)
    if not by_checkpoint:
        raise ValueError(f"{folder} holds no hits files (write them with python -m model.evaluate --hits)")
    pooled = {label: pooled_hits(files) for label, files in by_checkpoint.items()}
    if tag is None:
        return pooled
    return {
        label: {(f"{tag}/{d}", run, frame): hit for (d, run, frame), hit in hits.items()}
        for label, hits in pooled.items()
    }


def matrix_hits(
    folder: Path, cells: Sequence[str] | None = None, tag: str | None = None
) -> dict[str, dict[QueryKey, bool]]:
    """The hits of a robustness matrix folder (`python -m evaluation.matrix run` or `offline`), pooled per
    model over its cells: each query's dataset reads ``[tag/]cell/dataset``, so a degraded pass of a town
    is further queries, not a duplicate of the clean one. A cell of a sensor the model does not read is
    its clean cell, as in the matrix table; only the cells every model has (none is n/a or refused) pool,
    so the models are compared on the same queries. ``cells`` (labels or folder names) narrows them."""
    root = folder / "cells"
    models = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if not models:
        raise ValueError(f"{folder} holds no matrix cells (write them with python -m evaluation.matrix)")
    wanted = matrix.columns()
    if cells is not None:
        known = {name for c in wanted for name in (c.label, c.slug)}
        if unknown := set(cells) - known:
            raise ValueError(
                f"no matrix column {', '.join(sorted(unknown))}; known: {', '.join(sorted(known))}"
            )
        wanted = [c for c in wanted if c.label in cells or c.slug in cells]
    reports: dict[str, dict[str, Path]] = {}
    for model in models:
        clean = matrix.cell_dir(folder, model, matrix.Column("clean")) / "report.json"
        for column in wanted:
            path = matrix.cell_dir(folder, model, column) / "report.json"
            if not path.is_file() and matrix.cell_status(model, column) == "same as clean":
                path = clean
            if path.is_file():
                reports.setdefault(column.label, {})[model] = path
    shared = [label for label, by_model in reports.items() if len(by_model) == len(models)]
    if not shared:
        raise ValueError(f"{folder}: no cell that every model ({', '.join(models)}) has a report for")
    if left := [c.label for c in wanted if c.label not in shared]:
        log.info("%s: pooled %d cells, left out %s", folder, len(shared), ", ".join(left))
    read: dict[Path, dict[QueryKey, bool]] = {}  # a clean report stands in for many cells: read it once

    def hits_of(path: Path) -> dict[QueryKey, bool]:
        if path not in read:
            read[path] = report_hits(json.loads(path.read_text()))
        return read[path]

    prefix = f"{tag}/" if tag else ""
    return {
        model: {
            (f"{prefix}{label}/{d}", run, frame): hit
            for label in shared
            for (d, run, frame), hit in hits_of(reports[label][model]).items()
        }
        for model in models
    }


def mcnemar_exact_p(wins: int, losses: int) -> float:
    """Two-sided exact McNemar p-value: the chance of a split at least this uneven if both models were
    equally likely to be the one right on a query where they disagree."""
    n = wins + losses
    if n == 0:
        return 1.0
    # integer numerator and denominator: 2.0**n overflows a float past n = 1023
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1)) / (1 << n)
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class PairedResult:
    """The reference against one other model on the queries both were asked."""

    other: str
    queries: int
    reference_right: int
    other_right: int
    wins: int  # reference right, other wrong
    losses: int  # other right, reference wrong

    @property
    def p_value(self) -> float:
        return mcnemar_exact_p(self.wins, self.losses)


def compare(
    reference: Mapping[QueryKey, bool], other: Mapping[QueryKey, bool], other_name: str
) -> PairedResult:
    common = reference.keys() & other.keys()
    if not common:
        raise ValueError(f"{other_name} was asked none of the reference's queries (different towns?)")
    if missing := len(reference.keys() ^ other.keys()):
        raise ValueError(
            f"{other_name} and the reference were asked different queries ({missing} not shared)"
        )
    keys = sorted(common)
    ref = np.array([reference[k] for k in keys])
    oth = np.array([other[k] for k in keys])
    return PairedResult(
        other=other_name,
        queries=len(keys),
        reference_right=int(ref.sum()),
        other_right=int(oth.sum()),
        wins=int((ref & ~oth).sum()),
        losses=int((~ref & oth).sum()),
    )


def render_paired(reference: str, results: Sequence[PairedResult]) -> str:
    lines = [
        f"| {reference} against | queries | {reference} right | other right | wins | losses "
        "| p (exact McNemar) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r.other} | {r.queries} | {r.reference_right} | {r.other_right} | {r.wins} | {r.losses} "
            f"| {r.p_value:.3g} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m evaluation.paired",
        description="Query-by-query comparison of models evaluated on the same towns (exact McNemar test).",
    )
    parser.add_argument(
        "models",
        nargs="*",
        help="LABEL=REPORT.json[,REPORT.json...] (one report or model.evaluate --hits file per town, "
        "same towns for all)",
    )
    parser.add_argument(
        "--hits-dir",
        type=Path,
        action="append",
        default=[],
        help="also every `python -m model.evaluate --hits` file in this folder, labelled by checkpoint stem; "
        "repeat it for folders of other training seeds of the same models, which pool as further queries",
    )
    parser.add_argument(
        "--matrix",
        type=Path,
        action="append",
        default=[],
        help="a robustness matrix folder (python -m evaluation.matrix run/offline): its models over the "
        "cells every model has; repeat it for other training seeds of the same models (further queries)",
    )
    parser.add_argument(
        "--cells",
        help="with --matrix: only these cells (comma-separated column labels, e.g. clean,lidar-beams=8)",
    )
    parser.add_argument("--reference", required=True, help="the LABEL every other model is compared with")
    parser.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    parser.add_argument(
        "--plot",
        type=Path,
        metavar="PNG",
        help="with several --hits-dir: draw each model's misses in each folder (training seed) here",
    )
    args = parser.parse_args(argv)
    hits: dict[str, dict[QueryKey, bool]] = {}
    for item in args.models:
        label, sep, paths = item.partition("=")
        if not sep or not paths:
            parser.error(f"expected LABEL=REPORT.json[,REPORT.json...], got {item!r}")
        hits[label] = pooled_hits(json.loads(Path(p).read_text()) for p in paths.split(","))
    try:
        folders = [hits_folder(f, tag=str(f) if len(args.hits_dir) > 1 else None) for f in args.hits_dir]
    except ValueError as error:
        parser.error(str(error))
    if args.matrix:
        if folders or hits:
            parser.error("--matrix pools matrix cells: give no --hits-dir or LABEL=REPORT.json beside it")
        cells = args.cells.split(",") if args.cells else None
        try:
            folders = [
                matrix_hits(f, cells, tag=str(f) if len(args.matrix) > 1 else None) for f in args.matrix
            ]
        except ValueError as error:
            parser.error(str(error))
    elif args.cells:
        parser.error("--cells selects matrix cells: give --matrix")
    if args.plot and (len(folders) < 2 or args.matrix):
        parser.error("--plot draws misses per training seed: give several --hits-dir")
    if len(folders) == 1:
        hits.update(folders[0])
    elif folders:
        if hits:
            parser.error("several --hits-dir pool seeds: give no LABEL=REPORT.json beside them")
        labels = set.intersection(*(set(f) for f in folders))
        if dropped := set.union(*(set(f) for f in folders)) - labels:
            log.warning("left out (not in every --hits-dir): %s", ", ".join(sorted(dropped)))
        hits = {label: {k: v for f in folders for k, v in f[label].items()} for label in sorted(labels)}
        if args.plot:
            misses = {
                label: {
                    str(d): sum(not hit for hit in f[label].values())
                    for d, f in zip(args.hits_dir, folders, strict=True)
                }
                for label in sorted(labels)
            }
            queries = len(next(iter(folders[0].values())))
            plot_misses(misses, queries, args.plot)
            log.info("wrote %s", args.plot)
    if not hits:
        parser.error("nothing to compare: give LABEL=REPORT.json... or --hits-dir")
    if args.reference not in hits:
        parser.error(f"--reference {args.reference!r} is none of the labels {', '.join(hits)}")
    try:
        results = [
            compare(hits[args.reference], h, label) for label, h in hits.items() if label != args.reference
        ]
    except ValueError as error:  # e.g. a model scored on fewer towns than the reference
        parser.error(str(error))
    if args.json:
        print(json.dumps([{**r.__dict__, "p_value": r.p_value} for r in results], indent=2))
    else:
        print(render_paired(args.reference, results), end="")
    return 0


if __name__ == "__main__":
    logging.basicConfig(format="%(message)s")  # as `prfusion` configures it: our loggers at INFO
    logging.getLogger("prfusion").setLevel(logging.INFO)
    raise SystemExit(main())
