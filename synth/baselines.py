"""Training-free baselines that show how hard a SynthTown benchmark is for each sensor.

    python -m synth.baselines --dataset DIR

* ``thumbnail``: the image shrunk to 32×24 grey, standardised — what a naive camera descriptor sees;
  repeated façade styles and condition changes confuse it.
* ``thumbnail + scan-context``: both, concatenated with equal weight — the training-free fusion.
* ``scan-context``: a polar height map of the scan (20 rings × 60 sectors, 40 m), made yaw-invariant with
  the FFT magnitude along the sectors — geometry only, so it ignores lighting and weather.

Recall@1 follows the evaluation protocol (25 m positives, queries without a positive skipped). These are
floors for the learned models to beat, not models.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
from tqdm import tqdm

from sensordata.frame import Frame, Run
from sensordata.geometry import pose_distance
from sensordata.readers.synthtown import read_synthtown

RINGS, SECTORS, MAX_RANGE_M = 20, 60, 40.0


def thumbnail_descriptor(frame: Frame) -> np.ndarray:
    grey = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey, (32, 24), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
    small = (small - small.mean()) / (small.std() + 1e-6)
    return small / np.linalg.norm(small)


def scan_context_descriptor(frame: Frame) -> np.ndarray:
    xyz = frame.points[:, :3].astype(np.float64)
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = (r > 2.0) & (r < MAX_RANGE_M)
    ring = np.minimum((r[keep] / MAX_RANGE_M * RINGS).astype(int), RINGS - 1)
    sector = ((np.arctan2(xyz[keep, 1], xyz[keep, 0]) + np.pi) / (2 * np.pi) * SECTORS).astype(int) % SECTORS
    height = np.zeros((RINGS, SECTORS))
    np.maximum.at(height, (ring, sector), np.clip(xyz[keep, 2] + 1.8, 0.0, 30.0))
    spectrum = np.abs(np.fft.rfft(height, axis=1))[:, :12]
    desc = spectrum.ravel()
    return desc / (np.linalg.norm(desc) + 1e-9)


def both_descriptor(frame: Frame) -> np.ndarray:
    """Thumbnail and scan context side by side, equally weighted: whether the two sensors together still
    tell places apart where each alone does not (the hard tier, docs/SYNTHTOWN.md)."""
    return np.concatenate([thumbnail_descriptor(frame), scan_context_descriptor(frame)]) / np.sqrt(2.0)


DESCRIPTORS = {
    "thumbnail": thumbnail_descriptor,
    "scan-context": scan_context_descriptor,
    "thumbnail + scan-context": both_descriptor,
}


def describe(run: Run, fn) -> np.ndarray:
    return np.stack([fn(run[i]) for i in tqdm(range(len(run)), desc=run.name, leave=False)])


def recall_at_1(db_desc, db_poses, q_desc, q_poses, threshold_m: float) -> float:
    """Share of queries (with a true positive in the database) whose nearest descriptor is a positive."""
    d_geo = pose_distance(q_poses[:, None], db_poses[None])
    has_positive = (d_geo <= threshold_m).any(axis=1)
    d_desc = ((q_desc[:, None] - db_desc[None]) ** 2).sum(-1)
    top1 = d_desc.argmin(axis=1)
    hit = d_geo[np.arange(len(q_poses)), top1] <= threshold_m
    return float(hit[has_positive].mean())


def print_run_statistics(ds) -> None:
    """Per run: mean image brightness (0..255) and mean LiDAR returns per scan."""
    seasons = {r["name"]: r.get("season", "?") for r in ds.meta.get("runs", [])}
    print("| run | condition | season | frames | mean image intensity | mean LiDAR returns |")
    print("|---|---|---|---|---|---|")
    for run in ds.runs:
        frames = [run[i] for i in range(len(run))]
        brightness = np.mean([f.image.mean() for f in frames])
        returns = np.mean([len(f.points) for f in frames])
        season = seasons.get(run.name, "?")
        print(f"| {run.name} | {run.condition} | {season} | {len(run)} | {brightness:.1f} | {returns:.0f} |")
    print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", required=True, help="a SynthTown dataset directory")
    args = parser.parse_args(argv)
    ds = read_synthtown(args.dataset)
    print_run_statistics(ds)
    db = ds.database_runs[0]
    rows = {}
    for name, fn in DESCRIPTORS.items():
        db_desc = describe(db, fn)
        rows[name] = {
            q.condition: recall_at_1(db_desc, db.poses, describe(q, fn), q.poses, ds.positive_threshold_m)
            for q in ds.query_runs
        }
    conditions = [q.condition for q in ds.query_runs]
    print("| descriptor | " + " | ".join(conditions) + " | mean |")
    print("|---" * (len(conditions) + 2) + "|")
    for name, rec in rows.items():
        cells = " | ".join(f"{100 * rec[c]:.1f}" for c in conditions)
        print(f"| {name} | {cells} | {100 * np.mean(list(rec.values())):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
