"""The frame type every dataset reader produces, and the run / dataset containers around it.

A `Frame` is one synchronised camera image + LiDAR scan with a planar pose. Readers (SynthTown, KITTI,
Oxford/PointNetVLAD, Boreas) map their layouts onto `Dataset` → `Run` → `Frame`; frames are loaded
lazily so a reader over a large sequence costs nothing until a frame is asked for.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from sensordata.geometry import Calibration

CONDITIONS = ("sun", "overcast", "clouds", "rain", "snow", "night")


@dataclass
class Frame:
    """One sensor frame. ``image`` is H×W×3 uint8 RGB; ``points`` N×4 float32 (x, y, z, intensity)
    in the LiDAR frame; the pose is the vehicle's (x, y, z) in metres and yaw in radians."""

    image: np.ndarray
    points: np.ndarray
    x: float
    y: float
    z: float = 0.0
    yaw: float = 0.0
    timestamp: float = 0.0
    run: str = ""
    index: int = 0
    condition: str = ""
    calib: Calibration | None = field(default=None, repr=False)

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


@dataclass
class Run:
    """One traversal: its poses are known up front, its frames are loaded on demand."""

    name: str
    condition: str
    role: str  # "database" or "query"
    poses: np.ndarray  # N×4: x, y, z, yaw
    timestamps: np.ndarray  # N seconds
    loader: Callable[[int], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    calib: Calibration | None = field(default=None, repr=False)
    frame_ids: list[str] | None = None

    def __post_init__(self) -> None:
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4)
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        if len(self.timestamps) != len(self.poses):
            raise ValueError(
                f"run {self.name}: {len(self.poses)} poses but {len(self.timestamps)} timestamps"
            )
        if self.frame_ids is None:
            self.frame_ids = [f"{i:06d}" for i in range(len(self.poses))]

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(f"run {self.name} has {len(self)} frames, asked for {i}")
        image, points = self.loader(i)
        x, y, z, yaw = self.poses[i]
        return Frame(
            image=image,
            points=points,
            x=float(x),
            y=float(y),
            z=float(z),
            yaw=float(yaw),
            timestamp=float(self.timestamps[i]),
            run=self.name,
            index=i,
            condition=self.condition,
            calib=self.calib,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]


@dataclass
class Dataset:
    """A set of runs over the same place, with the evaluation's positive threshold."""

    name: str
    runs: list[Run]
    calib: Calibration | None = None
    positive_threshold_m: float = 25.0
    meta: dict = field(default_factory=dict)

    def run(self, name: str) -> Run:
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(f"dataset {self.name} has no run {name!r}; runs: {[r.name for r in self.runs]}")

    @property
    def database_runs(self) -> list[Run]:
        return [r for r in self.runs if r.role == "database"]

    @property
    def query_runs(self) -> list[Run]:
        return [r for r in self.runs if r.role == "query"]
