"""Drives over the town: the daylight database traversal and one query traversal per condition.

Queries follow the same route as the database, but with a smoothly wandering lateral lane offset
(±3 m), per-frame heading noise, a different arc-length phase and jittered spacing, so no query frame
sits exactly where a database frame was taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.conditions import Condition, condition_for
from synth.rig import LIDAR_HEIGHT_M
from synth.town import LANE_OFFSET, left_normal, resample_polyline, rng_for

FRAME_SPACING_M = 2.5
SPEED_M_S = 8.0
MAX_LATERAL_OFFSET_M = 3.0
HEADING_NOISE_DEG = 4.0
DATABASE_RUN = "db_sun"


def query_run_name(condition: str) -> str:
    return f"q_{condition}"


@dataclass(frozen=True)
class RunPlan:
    """One drive: its name, role, weather and the poses (x, y, z, yaw) of its frames."""

    name: str
    role: str
    condition: Condition
    poses: np.ndarray  # N×4
    timestamps: np.ndarray  # N
    lateral_offsets: np.ndarray  # N metres left of the database lane (0 for the database)
    heading_noise: np.ndarray  # N radians added to the road direction


class Route:
    """The route centre line with arc-length lookups."""

    def __init__(self, polyline: np.ndarray):
        self.points, self.tangents = resample_polyline(polyline, 0.5)
        self.step = 0.5

    @property
    def length(self) -> float:
        return (len(self.points) - 1) * self.step

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line points and unit tangents at arc lengths ``s`` (linear interpolation)."""
        q = np.clip(np.asarray(s, np.float64) / self.step, 0, len(self.points) - 1)
        i0 = np.minimum(np.floor(q).astype(int), len(self.points) - 2)
        f = (q - i0)[:, None]
        p = self.points[i0] * (1 - f) + self.points[i0 + 1] * f
        t = self.tangents[i0] * (1 - f) + self.tangents[i0 + 1] * f
        return p, t / np.linalg.norm(t, axis=1, keepdims=True)


def poses_along(route: Route, s: np.ndarray, lateral: np.ndarray, heading_noise: np.ndarray) -> np.ndarray:
    """Vehicle poses in the right-hand lane shifted ``lateral`` metres left, heading along the path."""
    centre, tangent = route.at(s)
    pos = centre + left_normal(tangent) * (lateral - LANE_OFFSET)[:, None]
    ahead_c, ahead_t = route.at(s + 1.0)
    ahead_lat = np.interp(s + 1.0, s, lateral) if len(s) > 1 else lateral
    ahead = ahead_c + left_normal(ahead_t) * (ahead_lat - LANE_OFFSET)[:, None]
    d = ahead - pos
    yaw = np.arctan2(d[:, 1], d[:, 0]) + heading_noise
    yaw = np.angle(np.exp(1j * yaw))  # wrap to (−π, π]
    return np.c_[pos, np.full(len(s), LIDAR_HEIGHT_M), yaw]


def plan_database(route: Route, frames: int, condition: Condition) -> RunPlan:
    s = np.arange(frames) * FRAME_SPACING_M
    zeros = np.zeros(frames)
    return RunPlan(
        DATABASE_RUN, "database", condition, poses_along(route, s, zeros, zeros), s / SPEED_M_S, zeros, zeros
    )


def plan_query(
    route: Route, frames: int, condition: Condition, rng: np.random.Generator, name: str
) -> RunPlan:
    """A query drive: new phase and spacing jitter, wandering lateral offset, heading noise."""
    phase = rng.uniform(0.3, FRAME_SPACING_M - 0.3)
    s = phase + np.arange(frames) * FRAME_SPACING_M + rng.uniform(-0.4, 0.4, frames)
    s = np.clip(np.maximum.accumulate(s), 0.0, route.length - 1.5)
    wavelengths = rng.uniform(40.0, 160.0, 2)
    phases = rng.uniform(0, 2 * np.pi, 2)
    bias = rng.uniform(-1.0, 1.0)
    lateral = bias + sum(
        1.6 * np.sin(2 * np.pi * s / w + p) for w, p in zip(wavelengths, phases, strict=True)
    )
    lateral = np.clip(lateral, -MAX_LATERAL_OFFSET_M, MAX_LATERAL_OFFSET_M)
    heading = np.radians(rng.normal(0.0, HEADING_NOISE_DEG, frames))
    return RunPlan(
        name, "query", condition, poses_along(route, s, lateral, heading), s / SPEED_M_S, lateral, heading
    )


def plan_runs(seed: int, route: Route, frames: int, conditions: tuple[str, ...]) -> list[RunPlan]:
    """The database drive (sun, summer) followed by one query drive per condition."""
    plans = [plan_database(route, frames, condition_for("sun", rng_for(seed, DATABASE_RUN), season="summer"))]
    for name in conditions:
        run = query_run_name(name)
        cond = condition_for(name, rng_for(seed, run, "condition"))
        plans.append(plan_query(route, frames, cond, rng_for(seed, run, "trajectory"), run))
    return plans
