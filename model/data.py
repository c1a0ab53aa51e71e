"""Training data: SynthTown towns rendered once into var/cache, held in memory, sampled as pairs.

A batch is ``pairs`` anchors spread over the town (mutually > negative_m apart where possible),
each with one positive from a *different* run (another condition) within positive_m, so every
anchor has a positive and many negatives for batch-hard mining.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from sensordata.frame import Dataset
from sensordata.geometry import Calibration
from sensordata.synthtown_layout import GENERATOR_VERSION

log = logging.getLogger("prfusion.model")

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CACHE = REPO_ROOT / "var" / "cache" / "synthtown"


def ensure_town(seed: int, frames: int, cache_dir: Path = DEFAULT_CACHE) -> Path:
    """Path of the SynthTown render of ``seed`` with ``frames`` database frames, rendering it with
    `prfusion synth` the first time. The generator version is part of the key, so a render made by an
    older generator is never silently reused."""
    out = Path(cache_dir) / f"town-{seed}-f{frames}-{GENERATOR_VERSION}"
    if (out / "manifest.json").is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    cmd = [
        sys.executable,
        str(REPO_ROOT / "prfusion_cli.py"),
        "synth",
        "--seed",
        str(seed),
        "--out",
        str(tmp),
    ]
    cmd += ["--frames", str(frames)]
    log.info("rendering SynthTown seed %d (%d frames per run) into %s", seed, frames, out)
    subprocess.run(cmd, check=True, cwd=REPO_ROOT)
    tmp.rename(out)
    return out


@dataclass
class TownFrames:
    """Every frame of a town's runs, decoded into memory."""

    name: str
    images: list[np.ndarray]
    points: list[np.ndarray]
    xy: np.ndarray  # F×2
    run_id: np.ndarray  # F
    run_names: list[str]
    run_roles: list[str]
    run_conditions: list[str]
    calib: Calibration | None

    @classmethod
    def load(cls, dataset: Dataset, max_frames_per_run: int | None = None, progress: bool = True):
        images, points, xy, run_id = [], [], [], []
        total = sum(min(len(r), max_frames_per_run or len(r)) for r in dataset.runs)
        bar = tqdm(total=total, desc=f"loading {dataset.name}", disable=not progress, leave=False)
        for r_index, run in enumerate(dataset.runs):
            for i in range(min(len(run), max_frames_per_run or len(run))):
                frame = run[i]
                images.append(frame.image)
                points.append(np.asarray(frame.points, dtype=np.float32))
                xy.append((frame.x, frame.y))
                run_id.append(r_index)
                bar.update()
        bar.close()
        return cls(
            name=dataset.name,
            images=images,
            points=points,
            xy=np.asarray(xy, dtype=np.float64).reshape(-1, 2),
            run_id=np.asarray(run_id, dtype=np.int64),
            run_names=[r.name for r in dataset.runs],
            run_roles=[r.role for r in dataset.runs],
            run_conditions=[r.condition for r in dataset.runs],
            calib=dataset.calib,
        )

    def __len__(self) -> int:
        return len(self.images)

    def frames_of_run(self, r_index: int) -> np.ndarray:
        return np.flatnonzero(self.run_id == r_index)


class PairSampler:
    """Draws anchor/positive index pairs for one town (see module docstring)."""

    def __init__(
        self,
        town: TownFrames,
        positive_m: float = 10.0,
        negative_m: float = 50.0,
        conditions: tuple[str, ...] | None = None,
    ):
        """``conditions``: draw anchors and positives only from runs of these conditions (a curriculum)."""
        self.town = town
        self.negative_m = negative_m
        allowed = np.ones(len(town.run_id), dtype=bool)
        if conditions is not None:
            allowed = np.array([town.run_conditions[r] in conditions for r in town.run_id], dtype=bool)
        tree = cKDTree(town.xy)
        neighbours = tree.query_ball_point(town.xy, r=positive_m)
        self.positives = [
            np.array([j for j in near if town.run_id[j] != town.run_id[i] and allowed[j]], dtype=np.int64)
            if allowed[i]
            else np.zeros(0, dtype=np.int64)
            for i, near in enumerate(neighbours)
        ]
        self.anchors = np.array([i for i, p in enumerate(self.positives) if len(p)], dtype=np.int64)
        if len(self.anchors) == 0:
            raise ValueError(f"town {town.name}: no frame has a positive in another run; cannot train on it")

    def sample(self, pairs: int, rng: np.random.Generator) -> np.ndarray:
        chosen: list[int] = []
        for i in rng.permutation(self.anchors):
            if all(np.linalg.norm(self.town.xy[i] - self.town.xy[j]) > self.negative_m for j in chosen):
                chosen.append(int(i))
            if len(chosen) == pairs:
                break
        while len(chosen) < pairs:  # small towns: allow anchors closer than negative_m
            chosen.append(int(rng.choice(self.anchors)))
        batch = []
        for a in chosen:
            batch += [a, int(rng.choice(self.positives[a]))]
        return np.asarray(batch, dtype=np.int64)
