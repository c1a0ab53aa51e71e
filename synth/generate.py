"""Writing datasets in the SynthTown layout, and (below) rendering SynthTown runs into it."""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from synth.frame import Dataset, Run
from synth.layout import write_calib, write_frame, write_manifest, write_poses

__all__ = ["write_dataset", "write_frame", "write_run"]


def write_run(directory: Path, run: Run, progress: bool = False) -> None:
    """Write every frame of ``run`` plus its poses.csv under ``directory/run.name``."""
    run_dir = Path(directory) / run.name
    write_poses(run_dir, run.poses, run.timestamps)
    for i in tqdm(range(len(run)), desc=run.name, disable=not progress, leave=False):
        frame = run[i]
        write_frame(run_dir, i, frame.image, frame.points)


def write_dataset(directory: str | Path, dataset: Dataset, town_seed: int | None = None) -> Path:
    """Write ``dataset`` (any reader's) in the SynthTown layout; returns the directory.

    ``town_seed`` defaults to ``dataset.meta["town_seed"]`` (or -1 for data that has no town seed).
    """
    directory = Path(directory)
    if dataset.calib is None:
        raise ValueError(f"dataset {dataset.name} has no calibration; calib.json needs one")
    seed = town_seed if town_seed is not None else int(dataset.meta.get("town_seed", -1))
    write_calib(directory, dataset.calib)
    for run in dataset.runs:
        write_run(directory, run)
    extra = {k: v for k, v in dataset.meta.items() if k != "town_seed"}
    runs = [
        {"name": r.name, "condition": r.condition, "role": r.role, "frames": len(r)} for r in dataset.runs
    ]
    write_manifest(directory, seed, runs, dataset.positive_threshold_m, extra)
    return directory
