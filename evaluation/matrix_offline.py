"""The robustness matrix in process, without servers: the same cells as ``python -m evaluation.matrix run``,
written as that run writes them (``cells/<model>/<column>/report.json``), so ``table`` and ``compare`` read
either. The database run is embedded once per model and town, as the map, and every cell's queries are
scored against it (model/evaluate.py: AR@1 is the mean of the query runs' R@1, as the HTTP harness gives it).

For quick comparisons of checkpoints during model work, minutes instead of an HTTP run's hour; the figures
an issue's acceptance asks for come through HTTP (``run``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from evaluation.matrix import REFUSED, cell_dir, cell_status, print_cell, record_refused, run_order
from model.embedder import Embedder
from model.evaluate import QueryEmbeddings, TownEmbeddings, embed_run, query_hits, score
from sensordata.degrade import degrade_dataset, parse_spec
from sensordata.registry import open_dataset

MISSING = ("no-lidar", "no-camera")


def _embed_queries(embedder: Embedder, run, mode: str) -> QueryEmbeddings:
    """One query run as ``mode`` gives it (clean, or a sensor missing), with its rig."""
    desc, xy = embed_run(embedder, run, True, mode)
    return QueryEmbeddings(run.name, run.condition, list(run.frame_ids), desc, xy)


def run_offline(
    models: dict[str, Path],
    dataset: Path,
    hard_dataset: Path | None,
    out: Path,
    seed: int = 0,
    threads: int = 2,
) -> int:
    """Embed and score every cell of every model that needs measuring and has no report; returns how many."""
    torch.set_num_threads(threads)
    towns = {False: open_dataset(dataset)}
    if hard_dataset is not None:
        towns[True] = open_dataset(hard_dataset)
    done = 0
    for model, checkpoint in models.items():
        embedder = Embedder.load(checkpoint)
        databases: dict[bool, tuple[np.ndarray, np.ndarray]] = {}
        for column in run_order():
            if column.hard not in towns or cell_status(model, column) != "measure":
                continue
            target = cell_dir(out, model, column)
            if (target / "report.json").is_file() or (target / REFUSED).is_file():
                continue
            started = time.perf_counter()
            base = towns[column.hard]
            mode, cell_town = "clean", base
            if column.spec in MISSING:
                mode = column.spec
                try:
                    embedder.sensors_used(mode != "no-camera", mode != "no-lidar")
                except ValueError as err:
                    record_refused(target, model, column, 422, str(err))
                    continue
            elif column.spec:
                cell_town = degrade_dataset(base, parse_spec(column.spec), seed)
            if column.hard not in databases:
                databases[column.hard] = embed_run(embedder, base.database_runs[0], True, is_map=True)
            queries = [_embed_queries(embedder, run, mode) for run in cell_town.query_runs]
            db_desc, db_xy = databases[column.hard]
            town = TownEmbeddings(base.name, db_desc, db_xy, queries, base.positive_threshold_m)
            row = score(embedder, town)
            report = {
                "AR@1": round(row["ar1_exact"], 4),
                "R@1_by_condition": row["r1"],
                "database_size": len(db_desc),
                "query_count": sum(len(q.desc) for q in queries),
                "dataset": {"path": str(hard_dataset if column.hard else dataset)},
                "degrade": column.spec,
                "seed": seed,
                "checkpoint": str(checkpoint),
                "checkpoint_sha256": embedder.checkpoint_sha256,
                "in_process": True,
                "hits": query_hits(town),  # what `python -m evaluation.paired --matrix` compares
            }
            target.mkdir(parents=True, exist_ok=True)
            (target / "report.json").write_text(json.dumps(report, indent=1) + "\n")
            done += 1
            print_cell(model, column, report, started)
    return done
