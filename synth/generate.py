"""Render SynthTown datasets — to disk in the SynthTown layout, or lazily in memory for training.

Every random choice is seeded from (town seed, run name, frame index), so a frame's bytes do not
depend on thread scheduling or on which other runs are rendered: the same seed gives identical files.
"""

from __future__ import annotations

import multiprocessing
import shutil
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sensordata.frame import CONDITIONS, Dataset, Run
from sensordata.synthtown_layout import (
    GENERATOR_VERSION,
    IMAGES_DIR,
    POINTS_DIR,
    write_calib,
    write_frame,
    write_manifest,
    write_poses,
)
from synth.rig import SYNTHTOWN_CALIBRATION
from synth.runs import FRAME_SPACING_M, Route, RunPlan, plan_runs
from synth.town import Town, plan_route, rng_for

__all__ = [
    "SynthTown",
    "generate",
    "render_dataset",
    "synthtown_dataset",
    "write_dataset",
    "write_frame",
    "write_run",
]

DEFAULT_FRAMES = 120


def grid_for(route_length_m: float) -> int:
    """Road-grid size so the route rarely has to drive a road twice (5×5 ≈ 3.4 km of road)."""
    return max(5, int(np.ceil(5 * np.sqrt(route_length_m / 1500.0))))


@dataclass
class SynthTown:
    """A planned benchmark: the town, the route and the drives; renders frames on demand."""

    seed: int
    town: Town
    route: Route
    runs: list[RunPlan]

    @classmethod
    def plan(
        cls,
        seed: int,
        frames: int = DEFAULT_FRAMES,
        conditions: tuple[str, ...] = CONDITIONS,
        hard: bool = False,
    ) -> SynthTown:
        """Plan the town, route and drives of ``seed``; ``hard`` plans the hard tier (synth/hard.py)."""
        if frames < 1:
            raise ValueError(f"--frames must be at least 1, got {frames}")
        unknown = [c for c in conditions if c not in CONDITIONS]
        if unknown:
            raise ValueError(f"unknown condition(s) {unknown}; choose from {', '.join(CONDITIONS)}")
        if len(set(conditions)) != len(conditions):
            raise ValueError(f"conditions repeat ({', '.join(conditions)}); each names one query run")
        length = frames * FRAME_SPACING_M + 10.0
        if hard:
            from synth.hard import hard_town

            town = hard_town(seed, grid_for(length), length)
        else:
            town = Town.from_seed(seed, grid=grid_for(length))
        route = Route(plan_route(town.roads, length, rng_for(seed, "route")))
        return cls(seed, town, route, plan_runs(seed, route, frames, tuple(conditions)))

    def renderer(self, run: RunPlan, nthreads: int = 0):
        """The ray-casting scene of one drive (its season's foliage, its parked cars)."""
        from synth.render import Renderer  # open3d is imported only when rendering

        mesh = self.town.scene_mesh(run.condition.season, drive_seed=run.name)
        return Renderer(mesh, self.town.lamps, SYNTHTOWN_CALIBRATION, nthreads=nthreads)

    def render_frame(self, renderer, run: RunPlan, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Image (H×W×3 uint8 RGB) and scan (N×4 float32) of frame ``i`` of ``run``."""
        pose = run.poses[i]
        image = renderer.camera_image(pose, run.condition, rng_for(self.seed, run.name, i, "camera"))
        points = renderer.lidar_scan(pose, run.condition, rng_for(self.seed, run.name, i, "lidar"))
        return image, points

    def manifest_runs(self) -> list[dict]:
        return [
            {
                "name": r.name,
                "condition": r.condition.name,
                "role": r.role,
                "season": r.condition.season,
                "frames": len(r.poses),
            }
            for r in self.runs
        ]


class _LazyRunLoader:
    """Renders frames of one run on first use; the scene is built once per run."""

    def __init__(self, synth: SynthTown, run: RunPlan):
        self.synth, self.run, self._renderer = synth, run, None

    def __call__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if self._renderer is None:
            self._renderer = self.synth.renderer(self.run)
        return self.synth.render_frame(self._renderer, self.run, i)


def synthtown_dataset(
    seed: int, frames: int = DEFAULT_FRAMES, conditions: tuple[str, ...] = CONDITIONS, hard: bool = False
) -> Dataset:
    """A SynthTown benchmark as an in-memory `Dataset` whose frames are rendered when indexed
    (what `read_synthtown` would return for the same seed, without touching the disk)."""
    synth = SynthTown.plan(seed, frames, conditions, hard)
    runs = [
        Run(
            name=r.name,
            condition=r.condition.name,
            role=r.role,
            poses=r.poses,
            timestamps=r.timestamps,
            loader=_LazyRunLoader(synth, r),
            calib=SYNTHTOWN_CALIBRATION,
        )
        for r in synth.runs
    ]
    meta = {"town_seed": seed, "generator": GENERATOR_VERSION, **({"tier": "hard"} if hard else {})}
    return Dataset(
        name=f"synthtown-{'hard-' if hard else ''}{seed}", runs=runs, calib=SYNTHTOWN_CALIBRATION, meta=meta
    )


def render_dataset(
    seed: int, frames: int = DEFAULT_FRAMES, conditions: tuple[str, ...] = CONDITIONS
) -> Iterator[tuple[RunPlan, int, np.ndarray, np.ndarray]]:
    """Yield ``(run, frame index, image, points)`` for every frame, run by run."""
    synth = SynthTown.plan(seed, frames, conditions)
    for run in synth.runs:
        renderer = synth.renderer(run)
        for i in range(len(run.poses)):
            yield (run, i, *synth.render_frame(renderer, run, i))


CHUNK_FRAMES = 10  # frames per task handed to a render process

# Per-process state of the render workers (each plans the same SynthTown from the seed).
_worker: dict = {}


def _init_worker(seed: int, frames: int, conditions: tuple[str, ...], out: str, hard: bool = False) -> None:
    _worker.clear()
    synth = SynthTown.plan(seed, frames, conditions, hard)
    _worker.update(synth=synth, out=Path(out), run=None, renderer=None)


def _render_chunk(run_index: int, frame_indices: list[int], nthreads: int = 1) -> int:
    """Render and write some frames of one run (in a worker process, or inline)."""
    synth: SynthTown = _worker["synth"]
    run = synth.runs[run_index]
    if _worker["run"] != run_index:  # one scene at a time: tasks arrive run by run
        _worker.update(run=run_index, renderer=synth.renderer(run, nthreads=nthreads))
    for i in frame_indices:
        image, points = synth.render_frame(_worker["renderer"], run, i)
        write_frame(_worker["out"] / run.name, i, image, points)
    return len(frame_indices)


def generate(
    seed: int,
    out: str | Path,
    frames: int = DEFAULT_FRAMES,
    conditions: tuple[str, ...] = CONDITIONS,
    workers: int = 1,
    progress: bool = True,
    hard: bool = False,
) -> dict:
    """Render the benchmark for ``seed`` into ``out``; returns a summary (frames, seconds, frames/s).

    ``workers`` > 1 renders in that many spawned processes (so a calling script needs the usual
    ``if __name__ == "__main__":`` guard) (open3d holds the GIL while it casts rays, so
    threads would not overlap); each plans the same town from the seed, so the bytes do not depend
    on ``workers``.
    """
    start = time.perf_counter()
    out = Path(out)
    synth = SynthTown.plan(seed, frames, conditions, hard)
    conditions = tuple(conditions)
    for run in synth.runs:
        run_dir = out / run.name
        for sub in (IMAGES_DIR, POINTS_DIR):  # stale frames of an earlier, longer render
            shutil.rmtree(run_dir / sub, ignore_errors=True)
        write_poses(run_dir, run.poses, run.timestamps)
    tasks = [
        (r, list(range(k, min(k + CHUNK_FRAMES, len(run.poses)))))
        for r, run in enumerate(synth.runs)
        for k in range(0, len(run.poses), CHUNK_FRAMES)
    ]
    total = sum(len(r.poses) for r in synth.runs)
    bar = tqdm(total=total, desc=f"synthtown seed {seed}", unit="frame", disable=not progress)
    if workers <= 1:
        _worker.clear()
        _worker.update(synth=synth, out=out, run=None, renderer=None)
        for r, chunk in tasks:
            bar.update(_render_chunk(r, chunk, nthreads=0))
        _worker.clear()
    else:
        context = multiprocessing.get_context("spawn")  # fresh interpreters: no forked TBB/embree state
        initargs = (seed, frames, conditions, str(out), hard)
        with ProcessPoolExecutor(
            workers, mp_context=context, initializer=_init_worker, initargs=initargs
        ) as pool:
            for done in as_completed([pool.submit(_render_chunk, r, chunk) for r, chunk in tasks]):
                bar.update(done.result())
    bar.close()
    write_calib(out, SYNTHTOWN_CALIBRATION)
    extra = {
        "generator": GENERATOR_VERSION,
        "frames": frames,
        "frame_spacing_m": FRAME_SPACING_M,
        "route_length_m": round(synth.route.length, 1),
    }
    if hard:
        extra["tier"] = "hard"  # synth/hard.py: repeated geometry and repeated façades
    write_manifest(out, seed, synth.manifest_runs(), 25, extra)
    seconds = time.perf_counter() - start
    return {"frames": total, "runs": len(synth.runs), "seconds": seconds, "frames_per_s": total / seconds}


# --- writing any dataset in the SynthTown layout --------------------------------------------------


def write_run(directory: str | Path, run: Run, progress: bool = False) -> None:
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
    extra = {k: v for k, v in dataset.meta.items() if k not in ("town_seed", "runs", "positive_threshold_m")}
    runs = [
        {"name": r.name, "condition": r.condition, "role": r.role, "frames": len(r)} for r in dataset.runs
    ]
    write_manifest(directory, seed, runs, dataset.positive_threshold_m, extra)
    return directory
