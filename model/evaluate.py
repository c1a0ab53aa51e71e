"""`python -m model.evaluate`: the offline variant table (per-condition R@1, AR@1, AR@1%).

Embeds a held-out SynthTown town in-process with each checkpoint and scores every query run
against the database run (25 m). It is the model-level counterpart of `prfusion eval`, which
measures the same thing through the HTTP service.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.embedder import Embedder
from model.network import block_columns
from model.preprocess import fit_rig
from model.recall import one_percent_n, recall_at_n, top1_hits
from sensordata.degrade import degrade_dataset, parse_spec
from sensordata.frame import CONDITIONS, Dataset
from sensordata.registry import open_dataset

log = logging.getLogger("prfusion.model")

# What the query frames are given (``--query``): clean, the LiDAR degraded (fixed, seeded per frame; the
# same families as model.augment's training degradations at fixed strengths, so not an unseen tier), or
# one sensor missing. The database is always clean and complete.
QUERY_MODES = ("clean", "lidar-mild", "lidar-severe", "no-lidar", "no-camera")


def query_frame(image: np.ndarray, points: np.ndarray, mode: str, index: int):
    """One query frame as ``mode`` gives it. lidar-mild: a third of the points kept at random.
    lidar-severe: a quarter of the beams (0.5 deg elevation bands, every 4th), 25 m range, the front-left
    90 deg sector occluded."""
    if mode == "no-lidar":
        return image, None
    if mode == "no-camera":
        return None, points
    if mode == "clean":
        return image, points
    pts = np.asarray(points, dtype=np.float32)
    if mode == "lidar-mild":
        return image, pts[np.random.default_rng([7, index]).random(len(pts)) < 1 / 3]
    elevation = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    azimuth = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    in_range = np.linalg.norm(pts[:, :3], axis=1) <= 25.0
    keep = (np.floor(elevation / 0.5).astype(np.int64) % 4 == 0) & in_range
    return image, pts[keep & ~((azimuth >= 0) & (azimuth < 90))]


def embed_run(
    embedder: Embedder, run, use_calib: bool, mode: str = "clean", is_map: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """A run's descriptors (``is_map``: as the map, the database run) and its positions. Each frame gets
    the rig as the service fits it (``fit_rig``: none when no LiDAR point falls in the image)."""
    prepared = []
    for i, frame in enumerate(tqdm(run, desc=f"{embedder.variant} {run.name}", leave=False)):
        image, points = query_frame(frame.image, frame.points, mode, i)
        calib = run.calib if use_calib else None
        if calib is not None and image is not None and points is not None:
            calib = fit_rig(calib, (image.shape[1], image.shape[0]), np.asarray(points))[0]
        prepared.append(embedder.prepare(image, points, calib, is_map))
    return embedder.embed_prepared(prepared), run.poses[:, :2]


def weigh_blocks(desc: np.ndarray, columns: dict[str, slice], weights: dict[str, float]) -> np.ndarray:
    """The descriptors as config ``block_weights`` would make them: each block unit-normalised and scaled
    by its weight (a block not named gets 0), the whole re-normalised."""
    out = np.zeros_like(desc)
    for name, cols in columns.items():
        block = desc[:, cols]
        out[:, cols] = (
            weights.get(name, 0.0) * block / np.maximum(np.linalg.norm(block, axis=1, keepdims=True), 1e-12)
        )
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


@dataclass
class QueryEmbeddings:
    """One query run's descriptors and positions, with the names a paired test matches queries by."""

    run: str
    condition: str
    frame_ids: list[str]
    desc: np.ndarray
    xy: np.ndarray


@dataclass
class TownEmbeddings:
    """One checkpoint's descriptors of a town: its database run and every query run."""

    name: str
    db_desc: np.ndarray
    db_xy: np.ndarray
    queries: list[QueryEmbeddings]
    threshold_m: float


def embed_town(
    embedder: Embedder, dataset: Dataset, use_calib: bool = True, mode: str = "clean"
) -> TownEmbeddings:
    """``mode``: what the query frames are given (``QUERY_MODES``)."""
    db_desc, db_xy = embed_run(embedder, dataset.database_runs[0], use_calib, is_map=True)
    queries = [
        QueryEmbeddings(
            run.name, run.condition, list(run.frame_ids), *embed_run(embedder, run, use_calib, mode)
        )
        for run in dataset.query_runs
    ]
    return TownEmbeddings(dataset.name, db_desc, db_xy, queries, dataset.positive_threshold_m)


def query_hits(town: TownEmbeddings) -> list[list]:
    """[dataset, run, frame, top-1 right] of every scored query: what `evaluation.paired` compares two
    checkpoints by (keys as in the HTTP reports)."""
    rows = []
    for q in town.queries:
        hit, scored = top1_hits(town.db_desc, town.db_xy, q.desc, q.xy, town.threshold_m)
        rows += [
            [town.name, q.run, f, bool(h)] for f, h, s in zip(q.frame_ids, hit, scored, strict=True) if s
        ]
    return rows


def score(
    embedder: Embedder,
    town: TownEmbeddings,
    use_calib: bool = True,
    blocks: bool = False,
    block_weights: dict[str, float] | None = None,
) -> dict:
    """Per-condition R@1, AR@1, AR@1% of a town's embeddings; see ``evaluate``."""
    columns = block_columns(embedder.config)  # the f_GFM / 2D / 3D GeM blocks

    def weighed(desc: np.ndarray) -> np.ndarray:
        return weigh_blocks(desc, columns, block_weights) if block_weights else desc

    db_desc = weighed(town.db_desc)
    queries = [(q.condition, weighed(q.desc), q.xy) for q in town.queries]
    n1 = one_percent_n(len(db_desc))
    per_condition, r1_pct = {}, []
    for condition, q_desc, q_xy in queries:
        curve, n_valid = recall_at_n(db_desc, town.db_xy, q_desc, q_xy, town.threshold_m, 25)
        if n_valid:
            per_condition[condition] = float(curve[0])
            r1_pct.append(float(curve[n1 - 1]))
    ar1 = float(np.mean(list(per_condition.values())))
    block_ar1, block_norm = {}, {}
    if blocks:
        for name, cols in columns.items():
            # Each block as its own unit descriptor: its raw scale follows the other blocks' norms.
            alone = {name: 1.0}
            db_block = weigh_blocks(db_desc, columns, alone)
            r1 = [
                recall_at_n(db_block, town.db_xy, weigh_blocks(q, columns, alone), xy, town.threshold_m, 1)[
                    0
                ][0]
                for _, q, xy in queries
            ]
            block_ar1[name] = round(float(np.mean(r1)), 1)
            # The block's share of the (unit) descriptor: ~0 means the network switched that block off.
            block_norm[name] = round(float(np.linalg.norm(db_desc[:, cols], axis=1).mean()), 3)
    return {
        **({"block_ar1": block_ar1, "block_norm": block_norm} if blocks else {}),
        **({"block_weights": block_weights} if block_weights else {}),
        "variant": embedder.variant,
        "checkpoint_sha256": embedder.checkpoint_sha256,
        "calibration": use_calib,
        "r1": {condition: round(r1, 1) for condition, r1 in per_condition.items()},
        # from the unrounded recalls, as the HTTP harness reports it
        "ar1": round(ar1, 1),
        "ar1_exact": ar1,  # what a mean over towns is taken of
        "ar1_pct": round(float(np.mean(r1_pct)), 1),
        "trained": bool(embedder.meta.get("trained", False)),
    }


def evaluate(
    embedder: Embedder,
    dataset: Dataset,
    use_calib: bool = True,
    blocks: bool = False,
    block_weights: dict[str, float] | None = None,
) -> dict:
    """Per-condition R@1, AR@1, AR@1%; with ``blocks``, also AR@1 of each descriptor block on its own
    (the same embeddings, columns sliced; a diagnostic of what each block carries). ``block_weights``
    re-weighs the blocks of the embeddings after the fact (``weigh_blocks``)."""
    return score(embedder, embed_town(embedder, dataset, use_calib), use_calib, blocks, block_weights)


def row_name(row: dict) -> str:
    weights = row.get("block_weights")
    suffix = " [" + ",".join(f"{k}={v:g}" for k, v in weights.items()) + "]" if weights else ""
    return row["variant"] + ("" if row["calibration"] else " (no rig)") + suffix


def markdown_table(rows: list[dict]) -> str:
    conditions = [c for c in CONDITIONS if any(c in r["r1"] for r in rows)]
    head = "| variant | " + " | ".join(conditions) + " | AR@1 | AR@1% |"
    lines = [head, "|" + "---|" * (len(conditions) + 3)]
    for r in rows:
        name = row_name(r)
        cells = [f"{r['r1'].get(c, float('nan')):.1f}" for c in conditions]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {r['ar1']:.1f} | {r['ar1_pct']:.1f} |")
    return "\n".join(lines)


def parse_block_weights(text: str) -> dict[str, float]:
    try:
        return {name: float(w) for name, w in (item.split("=") for item in text.split(","))}
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected NAME=WEIGHT,... (e.g. 2d=0.3,3d=1), got {text!r}"
        ) from None


def town_summary(rows_by_town: dict[str, list[dict]]) -> str:
    """One row per checkpoint: AR@1 on every town and their mean (the figure to select on when the
    validation set is several towns)."""
    towns = list(rows_by_town)
    head = "| variant | " + " | ".join(towns) + " | mean AR@1 |"
    lines = [head, "|" + "---|" * (len(towns) + 2)]
    for i, first in enumerate(rows_by_town[towns[0]]):
        ar1 = [rows_by_town[t][i]["ar1_exact"] for t in towns]
        name = row_name(first)
        lines.append(f"| {name} | " + " | ".join(f"{a:.1f}" for a in ar1) + f" | {np.mean(ar1):.2f} |")
    return "\n".join(lines)


def write_hits(out: Path, checkpoint: Path, embedder: Embedder, town: TownEmbeddings) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "checkpoint": str(checkpoint),
        "variant": embedder.variant,
        "checkpoint_sha256": embedder.checkpoint_sha256,
        "dataset": town.name,
        "hits": query_hits(town),
    }
    out.write_text(json.dumps(payload) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.evaluate", description=__doc__)
    parser.add_argument(
        "--dataset", type=Path, nargs="+", required=True, help="held-out datasets (any `open_dataset` layout)"
    )
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    parser.add_argument("--no-rig-too", action="store_true", help="also score LFM variants without a rig")
    parser.add_argument("--out", type=Path, help="write the rows as JSON here")
    parser.add_argument(
        "--hits",
        type=Path,
        metavar="DIR",
        help="write every query's top-1 hit to DIR/<checkpoint stem>-<town>.json (calibrated, unweighted "
        "rows), for `python -m evaluation.paired`",
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--query",
        choices=QUERY_MODES,
        default="clean",
        help="what the query frames are given: clean, a degraded LiDAR, or one sensor missing (a checkpoint "
        "that cannot answer so is skipped, with a note)",
    )
    parser.add_argument(
        "--degrade",
        type=parse_spec,
        default=parse_spec(None),
        metavar="SPEC",
        help="degrade the query runs as `prfusion eval --degrade SPEC` does (e.g. lidar-range=20): the "
        "robustness matrix's cells offline, for quick checks during training",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the --degrade draws (the matrix's: 0)")
    parser.add_argument("--blocks", action="store_true", help="also score each descriptor block on its own")
    parser.add_argument(
        "--block-weights",
        type=parse_block_weights,
        nargs="+",
        default=[],
        help="also score these re-weighings of the unit-normalised blocks (each a row, from the same "
        "embeddings), e.g. 2d=0.3,3d=1 f_gfm=0.2,2d=0.3,3d=1; a block not named gets 0",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    started = time.time()
    embedders = [Embedder.load(path) for path in args.checkpoints]
    if args.hits and len({p.stem for p in args.checkpoints}) < len(args.checkpoints):
        parser.error("--hits names files by checkpoint stem: give checkpoints with different file names")
    rows_by_town: dict[str, list[dict]] = {}
    for dataset_dir in args.dataset:
        dataset = degrade_dataset(open_dataset(dataset_dir), args.degrade, args.seed)
        rows = []
        for path, embedder in zip(args.checkpoints, embedders, strict=True):
            has_image, has_points = args.query != "no-camera", args.query != "no-lidar"
            try:
                embedder.sensors_used(has_image, has_points)
            except ValueError as err:
                log.warning("%s: skipped (%s)", path, err)
                continue
            for use_calib in (True, False) if args.no_rig_too and embedder.uses_calibration else (True,):
                town = embed_town(embedder, dataset, use_calib, args.query)
                if args.hits and use_calib:
                    write_hits(args.hits / f"{path.stem}-{dataset.name}.json", path, embedder, town)
                names = set(block_columns(embedder.config))
                weight_sets = [w for w in args.block_weights if set(w) <= names and len(names) > 1]
                for weights in [None, *weight_sets]:
                    rows.append(score(embedder, town, use_calib, args.blocks, weights))
                    log.info("%s", json.dumps(rows[-1]))
        rows_by_town[dataset.name] = rows
        if len(args.dataset) > 1:
            print(f"\n{dataset.name}:")
        print(markdown_table(rows))
        for r in rows:
            if r.get("block_ar1"):
                print(f"{row_name(r)}: AR@1 of each descriptor block alone: {r['block_ar1']}")
                print(
                    f"{row_name(r)}: mean norm of each block in the database descriptors: {r['block_norm']}"
                )
    if len(args.dataset) > 1:
        print("\nAR@1 per town:\n" + town_summary(rows_by_town))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if len(args.dataset) == 1:
            payload = {"dataset": str(args.dataset[0]), "rows": rows_by_town[dataset.name]}
        else:
            payload = {"datasets": [str(d) for d in args.dataset], "rows_by_town": rows_by_town}
        args.out.write_text(json.dumps(payload, indent=2) + "\n")
    n = sum(len(r) for r in rows_by_town.values())
    log.info("evaluated %d rows on %d town(s) in %.0f s", n, len(rows_by_town), time.time() - started)
    return 0


if __name__ == "__main__":
    logging.basicConfig(format="%(message)s")  # as `prfusion` configures it: our loggers at INFO
    logging.getLogger("prfusion").setLevel(logging.INFO)
    raise SystemExit(main())
