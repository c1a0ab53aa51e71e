"""Sensor degradations (issue 19): what a cheaper LiDAR, a dirty cover, a truck beside the car or a bad
camera does to one frame, as pure functions on numpy arrays, plus the spec string that names them.

Points are N×4 float32 (x, y, z, intensity) in the LiDAR frame; images H×W×3 uint8 RGB. Every random
choice is drawn from ``frame_rng(seed, run, index, key)``, so a degraded frame depends only on the seed,
the frame and the degradation, never on which other frames or degradations were applied. The benchmark
applies them to query runs only (the database is a map made with the full rig); training can reuse the
same functions as augmentation. Nothing here imports a web framework, a model or a dataset reader.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

# --- LiDAR --------------------------------------------------------------------------------------------


def elevation_deg(points: np.ndarray) -> np.ndarray:
    """Elevation of each point above the LiDAR's horizontal plane, degrees."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


def azimuth_deg(points: np.ndarray) -> np.ndarray:
    """Azimuth of each point in [0, 360), counter-clockwise from the LiDAR's x axis (forward)."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) % 360.0


def ring_ids(points: np.ndarray, gap_deg: float = 0.15) -> np.ndarray:
    """The beam ("ring") of each point, 0 = lowest, found from the scan alone.

    A spinning LiDAR's beams sit at fixed elevations, so sorted elevations form tight clusters separated
    by gaps; clusters are numbered on the grid of the median spacing between neighbouring clusters, so a
    ring that returned nothing (sky) leaves its number unused instead of renumbering the rings above it.
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    el = elevation_deg(points)
    order = np.argsort(el, kind="stable")
    sorted_el = el[order]
    starts = np.concatenate([[True], np.diff(sorted_el) > gap_deg])
    cluster = np.cumsum(starts) - 1
    centres = np.array([sorted_el[cluster == c].mean() for c in range(cluster[-1] + 1)])
    spacing = float(np.median(np.diff(centres))) if len(centres) > 1 else 1.0
    numbers = np.rint((centres - centres[0]) / max(spacing, 1e-6)).astype(np.int64)
    rings = np.empty(n, dtype=np.int64)
    rings[order] = numbers[cluster]
    return rings


def keep_beams(points: np.ndarray, beams: int) -> np.ndarray:
    """Keep every k-th ring so about ``beams`` remain (32 → 16 → 8 of the SynthTown rig), lowest kept."""
    if beams < 1:
        raise ValueError(f"beams must be at least 1, got {beams}")
    rings = ring_ids(points)
    if len(rings) == 0:
        return points
    source = int(rings.max()) + 1
    step = max(1, source // beams)
    keep = (rings % step == 0) & (rings // step < beams)
    return points[keep]


def limit_range(points: np.ndarray, max_range_m: float) -> np.ndarray:
    """Drop returns farther than ``max_range_m`` from the sensor (a shorter-range unit)."""
    r = np.linalg.norm(np.asarray(points, dtype=np.float64)[:, :3], axis=1)
    return points[r <= max_range_m]


def occlude_sector(points: np.ndarray, width_deg: float, centre_deg: float) -> np.ndarray:
    """Drop returns inside an azimuth sector ``width_deg`` wide around ``centre_deg`` (a truck beside us)."""
    off = (azimuth_deg(points) - centre_deg + 180.0) % 360.0 - 180.0
    return points[np.abs(off) > width_deg / 2.0]


def drop_points(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Drop exactly round(``fraction``·N) points chosen at random, keeping the rest in scan order."""
    n = len(points)
    kept = n - round(fraction * n)
    index = np.sort(rng.choice(n, size=kept, replace=False)) if kept < n else np.arange(n)
    return points[index]


def range_noise(points: np.ndarray, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """Add N(0, ``sigma_m``) to each return's range, along its beam (direction and intensity unchanged)."""
    out = np.array(points, dtype=np.float32, copy=True)
    xyz = out[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    noisy = np.maximum(r + rng.normal(0.0, sigma_m, len(r)), 0.05)
    scale = np.where(r > 1e-9, noisy / np.maximum(r, 1e-9), 1.0)
    out[:, :3] = (xyz * scale[:, None]).astype(np.float32)
    return out


def no_points(points: np.ndarray) -> np.ndarray:
    """A LiDAR that delivered nothing: an empty 0×4 scan."""
    return np.zeros((0, 4), dtype=np.float32)


# --- camera -------------------------------------------------------------------------------------------


def exposure(image: np.ndarray, factor: float) -> np.ndarray:
    """Scale the image's brightness by ``factor`` (< 1 under-, > 1 over-exposed), clipped to 0..255."""
    return np.clip(np.rint(image.astype(np.float32) * factor), 0, 255).astype(np.uint8)


def motion_blur(image: np.ndarray, length_px: int) -> np.ndarray:
    """A horizontal motion blur ``length_px`` pixels long (a slow shutter while the car turns)."""
    if length_px <= 1:
        return image.copy()
    kernel = np.full((1, int(length_px)), 1.0 / int(length_px), dtype=np.float32)
    blurred = cv2.filter2D(image.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)
    return np.clip(np.rint(blurred), 0, 255).astype(np.uint8)


DIRT_COLOUR = (46, 40, 33)  # dried mud on the lens, RGB


def occlusion_mask(shape: tuple[int, int], fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A blotch of exactly round(``fraction``·H·W) pixels: those nearest a random centre (elliptical,
    image-shaped distance), so any fraction up to 1 fits and the blotch stays one compact piece."""
    h, w = shape
    count = round(fraction * h * w)
    mask = np.zeros(h * w, dtype=bool)
    if count == 0:
        return mask.reshape(h, w)
    cy, cx = rng.uniform(0.15, 0.85) * h, rng.uniform(0.15, 0.85) * w
    yy, xx = np.mgrid[0:h, 0:w]
    distance = (((yy - cy) / h) ** 2 + ((xx - cx) / w) ** 2).ravel()
    mask[np.argsort(distance, kind="stable")[:count]] = True
    return mask.reshape(h, w)


def occlude_region(image: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Cover ``fraction`` of the image with a dirt blotch (lens dirt)."""
    out = image.copy()
    out[occlusion_mask(image.shape[:2], fraction, rng)] = DIRT_COLOUR
    return out


def jpeg_recompress(image: np.ndarray, quality: int) -> np.ndarray:
    """Encode as JPEG at ``quality`` (1–100) and decode again: the artefacts of a cheap video link."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("OpenCV failed to encode a JPEG")
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def no_image(image: np.ndarray) -> np.ndarray:
    """A camera that delivered nothing: a black frame of the same size (the layouts have no empty image)."""
    return np.zeros_like(image)


# --- the spec string ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Key:
    """One spec key: which sensor it touches, how its value is parsed and checked, what it means."""

    sensor: str  # "lidar" or "camera"
    parse: Callable[[str], float | int] | None  # None: a flag without a value
    check: Callable[[Any], bool]
    help: str


def _int(text: str) -> int:
    return int(text)


KEYS: dict[str, Key] = {
    "lidar-beams": Key("lidar", _int, lambda v: v >= 1, "N ≥ 1: rings kept, by elevation (32 → 16 → 8)"),
    "lidar-range": Key("lidar", float, lambda v: v > 0, "METRES > 0: returns beyond are dropped"),
    "lidar-sector": Key(
        "lidar", float, lambda v: 0 <= v <= 360, "DEGREES 0..360: an occluded azimuth sector"
    ),
    "lidar-drop": Key("lidar", float, lambda v: 0 <= v < 1, "FRACTION 0..<1: points dropped at random"),
    "lidar-noise": Key("lidar", float, lambda v: v >= 0, "METRES ≥ 0: σ of range noise along each beam"),
    "cam-exposure": Key(
        "camera", float, lambda v: v >= 0, "FACTOR ≥ 0: brightness scale (<1 dark, >1 bright)"
    ),
    "cam-blur": Key("camera", _int, lambda v: v >= 1, "PIXELS ≥ 1: horizontal motion-blur length"),
    "cam-occlude": Key(
        "camera", float, lambda v: 0 <= v <= 1, "FRACTION 0..1: image area under a dirt blotch"
    ),
    "cam-jpeg": Key("camera", _int, lambda v: 1 <= v <= 100, "QUALITY 1..100: JPEG re-compression"),
    "no-lidar": Key("lidar", None, lambda v: True, "the LiDAR delivers nothing (an empty scan)"),
    "no-camera": Key("camera", None, lambda v: True, "the camera delivers nothing (a black frame)"),
}


class DegradeSpecError(ValueError):
    """A degradation spec string that cannot be parsed; the message names the key and the valid keys."""


@dataclass(frozen=True)
class DegradeSpec:
    """A parsed spec: ordered (key, value) steps. Applied in the order of `KEYS`, whatever the string's order,
    so ``lidar-drop=0.5,lidar-beams=16`` and ``lidar-beams=16,lidar-drop=0.5`` give the same frames."""

    steps: tuple[tuple[str, float | int | None], ...] = ()

    @property
    def text(self) -> str:
        """The canonical spec string (the form reports and cache keys use)."""
        return ",".join(k if v is None else f"{k}={v:g}" for k, v in self.steps)

    @property
    def touches_lidar(self) -> bool:
        return any(KEYS[k].sensor == "lidar" for k, _ in self.steps)

    @property
    def touches_camera(self) -> bool:
        return any(KEYS[k].sensor == "camera" for k, _ in self.steps)

    @property
    def missing_sensors(self) -> frozenset[str]:
        """The sensors the spec removes ("no-lidar", "no-camera"): a query sends them not at all."""
        return frozenset(KEYS[k].sensor for k, _ in self.steps if k in ("no-lidar", "no-camera"))

    def __bool__(self) -> bool:
        return bool(self.steps)

    def points(self, points: np.ndarray, seed: int, run: str, index: int) -> np.ndarray:
        """The degraded scan of frame ``index`` of ``run``."""
        out = self._apply("lidar", np.asarray(points, dtype=np.float32), seed, run, index)
        return np.ascontiguousarray(out, dtype=np.float32)

    def image(self, image: np.ndarray, seed: int, run: str, index: int) -> np.ndarray:
        """The degraded image of frame ``index`` of ``run``."""
        return self._apply("camera", np.asarray(image, dtype=np.uint8), seed, run, index)

    def _apply(self, sensor: str, out: np.ndarray, seed: int, run: str, index: int) -> np.ndarray:
        """The steps for ``sensor`` applied in order to ``out``, each with its own frame generator."""
        for key, value in self.steps:
            if KEYS[key].sensor == sensor:
                out = _STEPS[key](out, value, frame_rng(seed, run, index, key))
        return out


# How each key degrades its sensor's data: (data, value, the step's frame generator) -> data.
_STEPS: dict[str, Callable[[np.ndarray, Any, np.random.Generator], np.ndarray]] = {
    "lidar-beams": lambda out, value, rng: keep_beams(out, int(value)),
    "lidar-range": lambda out, value, rng: limit_range(out, float(value)),
    "lidar-sector": lambda out, value, rng: occlude_sector(out, float(value), float(rng.uniform(0.0, 360.0))),
    "lidar-drop": lambda out, value, rng: drop_points(out, float(value), rng),
    "lidar-noise": lambda out, value, rng: range_noise(out, float(value), rng),
    "no-lidar": lambda out, value, rng: no_points(out),
    "cam-exposure": lambda out, value, rng: exposure(out, float(value)),
    "cam-blur": lambda out, value, rng: motion_blur(out, int(value)),
    "cam-occlude": lambda out, value, rng: occlude_region(out, float(value), rng),
    "cam-jpeg": lambda out, value, rng: jpeg_recompress(out, int(value)),
    "no-camera": lambda out, value, rng: no_image(out),
}


def frame_rng(seed: int, run: str, index: int, key: str) -> np.random.Generator:
    """The generator of one degradation on one frame; stable across processes (crc32, not hash())."""
    return np.random.default_rng(
        [int(seed) & 0xFFFFFFFF, int(index), zlib.crc32(run.encode()), zlib.crc32(key.encode())]
    )


def valid_keys_text() -> str:
    return ", ".join(k if KEYS[k].parse is None else f"{k}=…" for k in KEYS)


def parse_spec(text: str | None) -> DegradeSpec:
    """``"lidar-beams=16,cam-jpeg=20"`` → a `DegradeSpec`; empty or ``"clean"`` → no degradation.

    Unknown keys, missing or malformed values, values out of range and repeated keys are errors that
    name the key (and, for an unknown key, list the valid ones).
    """
    if text is None or text.strip() in ("", "clean", "none"):
        return DegradeSpec()
    found: dict[str, float | int | None] = {}
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        name, has_value, raw = (s.strip() for s in item.partition("="))
        if name not in KEYS:
            raise DegradeSpecError(f"unknown degradation key {name!r}; valid keys: {valid_keys_text()}")
        key = KEYS[name]
        if name in found:
            raise DegradeSpecError(f"degradation key {name!r} is given twice")
        if key.parse is None:
            if has_value:
                raise DegradeSpecError(f"degradation key {name!r} takes no value, got {item!r}")
            found[name] = None
            continue
        if not has_value or not raw:
            raise DegradeSpecError(f"degradation key {name!r} needs a value: {name}={key.help.split(':')[0]}")
        try:
            value = key.parse(raw)
        except ValueError as exc:
            raise DegradeSpecError(f"{name}={raw}: not a number ({key.help})") from exc
        if not key.check(value):
            raise DegradeSpecError(f"{name}={raw} is out of range ({key.help})")
        found[name] = value
    return DegradeSpec(tuple((k, found[k]) for k in KEYS if k in found))


# --- datasets -----------------------------------------------------------------------------------------


def degrade_loader(
    loader: Callable[[int], tuple[np.ndarray, np.ndarray]], spec: DegradeSpec, seed: int, run: str
) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    """A frame loader (index → (image, points)) whose frames come out degraded."""

    def load(index: int) -> tuple[np.ndarray, np.ndarray]:
        image, points = loader(index)
        return spec.image(image, seed, run, index), spec.points(points, seed, run, index)

    return load


def degrade_dataset(dataset: Any, spec: DegradeSpec, seed: int, roles: Sequence[str] = ("query",)) -> Any:
    """A copy of ``dataset`` (any reader's Dataset: runs with ``name``, ``role``, ``loader``) whose runs of
    ``roles`` load degraded frames; the other runs, by default the database, are left as they are.

    Lazy: nothing is loaded until a frame is asked for. The copy's ``meta["degrade"]`` records the spec.
    """
    if not spec:
        return dataset
    runs = [
        dataclasses.replace(run, loader=degrade_loader(run.loader, spec, seed, run.name))
        if run.role in roles
        else run
        for run in dataset.runs
    ]
    meta = dict(dataset.meta)
    meta["degrade"] = {"spec": spec.text, "seed": int(seed), "roles": list(roles)}
    return dataclasses.replace(dataset, runs=runs, meta=meta)
