"""Weather and time of day: the lighting each condition renders with, and its sensor degradations.

``condition_for(name, rng)`` draws one drive's parameters (sun position, cloud field, …); the renderer
uses the lighting fields, and ``degrade_image`` / ``degrade_scan`` add what the weather does to the
sensors afterwards: rain streaks and snow specks, low contrast, night sensor noise; LiDAR dropout,
range noise and snowflake returns. Night leaves the LiDAR as in daylight.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from sensordata.frame import CONDITIONS


@dataclass(frozen=True)
class CloudField:
    """Smooth 2-D value noise over the cloud deck (metres), thresholded by ``cover`` ∈ [0, 1]."""

    values: np.ndarray  # G×G lattice in [0, 1]
    cell_m: float
    cover: float

    @staticmethod
    def random(rng: np.random.Generator, cover: float, cell_m: float = 90.0, size: int = 48) -> CloudField:
        coarse = rng.random((size // 4 + 2, size // 4 + 2))
        fine = rng.random((size + 1, size + 1))
        up = cv2.resize(coarse, (size + 1, size + 1), interpolation=cv2.INTER_CUBIC)
        return CloudField(np.clip(0.7 * up + 0.3 * fine, 0, 1), cell_m, cover)

    def density(self, xy: np.ndarray) -> np.ndarray:
        """Cloud density 0..1 at cloud-deck positions ``xy`` (…×2), bilinear and wrapping."""
        g = self.values.shape[0] - 1
        q = xy / self.cell_m
        i0 = np.floor(q).astype(np.int64)
        f = q - i0
        i0 %= g
        i1 = (i0 + 1) % g
        v = self.values
        a = v[i0[..., 0], i0[..., 1]] * (1 - f[..., 0]) + v[i1[..., 0], i0[..., 1]] * f[..., 0]
        b = v[i0[..., 0], i1[..., 1]] * (1 - f[..., 0]) + v[i1[..., 0], i1[..., 1]] * f[..., 0]
        n = a * (1 - f[..., 1]) + b * f[..., 1]
        lo = 1.0 - self.cover
        return np.clip((n - lo) / 0.18 + 0.5, 0.0, 1.0) if self.cover > 0 else np.zeros_like(n)


@dataclass(frozen=True)
class Condition:
    """Everything one drive's weather and time of day changes."""

    name: str
    season: str  # summer | spring | autumn | winter (tree foliage)
    # lighting
    sun_dir: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.3, 0.8]))
    sun_intensity: float = 1.0
    sun_colour: tuple[float, float, float] = (1.0, 0.96, 0.88)
    shadows: bool = True
    ambient: float = 0.35
    ambient_colour: tuple[float, float, float] = (0.80, 0.88, 1.0)
    sky_horizon: tuple[float, float, float] = (0.78, 0.85, 0.95)
    sky_zenith: tuple[float, float, float] = (0.32, 0.52, 0.85)
    clouds: CloudField | None = None
    cloud_colour: tuple[float, float, float] = (0.95, 0.95, 0.97)
    fog_m: float = 0.0  # 0 = clear air; else visibility scale (metres)
    fog_colour: tuple[float, float, float] = (0.75, 0.78, 0.82)
    snow_cover: float = 0.0  # 0..1, whitening of up-facing surfaces
    wet: float = 0.0  # 0..1, darker, glossier road
    exposure: float = 1.0
    night: bool = False  # headlights, street lights, lit windows instead of the sun
    lit_window_share: float = 0.3
    # image degradations
    contrast: float = 1.0  # < 1 flattens towards the mean
    noise_sigma: float = 0.006  # read noise, fraction of full scale after the tone curve
    shot_noise: float = 0.0
    rain_streaks: int = 0
    snow_specks: int = 0
    # LiDAR degradations
    dropout: float = 0.003  # base probability a return is lost
    dropout_per_100m: float = 0.0  # extra loss probability at 100 m range
    range_sigma_m: float = 0.01
    intensity_scale: float = 1.0
    spurious_share: float = 0.0  # share of all beams returning from a snowflake near the sensor
    seed: int = 0


def condition_for(name: str, rng: np.random.Generator, season: str | None = None) -> Condition:
    """Draw one drive's condition. ``season`` overrides the season the condition would pick."""
    if name not in CONDITIONS:
        raise ValueError(f"unknown condition {name!r}; choose from {', '.join(CONDITIONS)}")
    azimuth = rng.uniform(0, 2 * np.pi)
    elevation = np.radians(rng.uniform(28, 60))
    sun = np.array(
        [np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)]
    )
    base = Condition(name=name, season="summer", sun_dir=sun, seed=int(rng.integers(1 << 31)))
    seasons = ("spring", "autumn", "winter")  # queries see other seasons than the summer database
    if name == "sun":
        cond = base
    elif name == "overcast":
        cond = replace(
            base,
            sun_intensity=0.0,
            shadows=False,
            ambient=0.95,
            ambient_colour=(0.92, 0.93, 0.95),
            sky_horizon=(0.78, 0.79, 0.81),
            sky_zenith=(0.64, 0.66, 0.70),
            contrast=0.85,
        )
    elif name == "clouds":
        cond = replace(
            base,
            clouds=CloudField.random(rng, cover=rng.uniform(0.45, 0.65)),
            sun_intensity=0.9,
            ambient=0.42,
            sky_zenith=(0.30, 0.48, 0.80),
        )
    elif name == "rain":
        cond = replace(
            base,
            sun_intensity=0.0,
            shadows=False,
            ambient=0.70,
            ambient_colour=(0.85, 0.88, 0.92),
            sky_horizon=(0.55, 0.57, 0.60),
            sky_zenith=(0.42, 0.44, 0.48),
            fog_m=110.0,
            fog_colour=(0.55, 0.57, 0.60),
            wet=1.0,
            contrast=0.65,
            rain_streaks=int(rng.integers(250, 450)),
            noise_sigma=0.012,
            dropout=0.10,
            dropout_per_100m=0.35,
            range_sigma_m=0.03,
            intensity_scale=0.75,
        )
        seasons = ("spring", "autumn")
    elif name == "snow":
        cond = replace(
            base,
            season="winter",
            sun_intensity=0.0,
            shadows=False,
            ambient=0.95,
            ambient_colour=(0.95, 0.96, 1.0),
            sky_horizon=(0.85, 0.86, 0.88),
            sky_zenith=(0.75, 0.77, 0.80),
            fog_m=80.0,
            fog_colour=(0.86, 0.87, 0.89),
            snow_cover=rng.uniform(0.7, 0.95),
            contrast=0.6,
            snow_specks=int(rng.integers(400, 800)),
            noise_sigma=0.01,
            dropout=0.12,
            dropout_per_100m=0.4,
            range_sigma_m=0.04,
            spurious_share=0.02,
        )
        seasons = ("winter",)
    elif name == "night":
        cond = replace(
            base,
            sun_intensity=0.0,
            shadows=False,
            ambient=0.015,
            ambient_colour=(0.5, 0.6, 1.0),
            sky_horizon=(0.05, 0.05, 0.08),
            sky_zenith=(0.01, 0.01, 0.03),
            night=True,
            lit_window_share=rng.uniform(0.2, 0.4),
            noise_sigma=0.02,
            shot_noise=0.02,
            exposure=1.3,
        )
    else:  # pragma: no cover - CONDITIONS and this chain are kept in step
        raise AssertionError(name)
    drawn = seasons[int(rng.integers(len(seasons)))]
    return replace(cond, season=season or drawn)


# --- sensor degradations --------------------------------------------------------------------------


def degrade_image(linear_rgb: np.ndarray, cond: Condition, rng: np.random.Generator) -> np.ndarray:
    """Contrast loss, rain streaks / snow specks, sensor noise, tone curve → H×W×3 uint8."""
    img = linear_rgb.astype(np.float32)
    if cond.contrast != 1.0:
        mean = img.mean(axis=(0, 1), keepdims=True)
        img = mean + (img - mean) * cond.contrast
    h, w = img.shape[:2]
    if cond.rain_streaks:
        overlay = np.zeros((h, w), np.float32)
        slant = rng.uniform(-0.35, 0.35)
        x0 = rng.uniform(0, w, cond.rain_streaks)
        y0 = rng.uniform(-20, h, cond.rain_streaks)
        length = rng.uniform(8, 26, cond.rain_streaks)
        for x, y, n in zip(x0, y0, length, strict=True):
            p0 = (int(x), int(y))
            p1 = (int(x + slant * n), int(y + n))
            cv2.line(overlay, p0, p1, float(rng.uniform(0.25, 0.6)), 1, cv2.LINE_AA)
        overlay = cv2.GaussianBlur(overlay, (3, 3), 0)
        img = img * (1 - overlay[..., None] * 0.6) + 0.85 * overlay[..., None] * 0.6
        img = cv2.GaussianBlur(img, (3, 3), 0.6)  # water on the lens
    if cond.snow_specks:
        overlay = np.zeros((h, w), np.float32)
        xs, ys = rng.uniform(0, w, cond.snow_specks), rng.uniform(0, h, cond.snow_specks)
        radii = np.minimum(rng.exponential(1.0, cond.snow_specks) + 0.5, 4.0)
        for x, y, r in zip(xs, ys, radii, strict=True):
            cv2.circle(overlay, (int(x), int(y)), round(r), float(rng.uniform(0.5, 1.0)), -1, cv2.LINE_AA)
        overlay = cv2.GaussianBlur(overlay, (3, 3), 0)
        img = img * (1 - overlay[..., None]) + 0.97 * overlay[..., None]
    if cond.shot_noise:
        shot = rng.standard_normal(img.shape, dtype=np.float32) * np.sqrt(np.clip(img, 0, None))
        img = img + shot * np.float32(cond.shot_noise)
    display = np.clip(img, 0.0, 1.0) ** np.float32(1 / 2.2)
    display += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cond.noise_sigma)
    return to_uint8(display)


def tone_map(linear_rgb: np.ndarray) -> np.ndarray:
    """Linear light → display uint8 (gamma 2.2)."""
    return to_uint8(np.clip(linear_rgb, 0.0, 1.0) ** (1 / 2.2))


def to_uint8(display: np.ndarray) -> np.ndarray:
    return (np.clip(display, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def degrade_scan(
    ranges: np.ndarray, intensity: np.ndarray, hit: np.ndarray, cond: Condition, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range noise, dropout and snowflake returns on one sweep (arrays over all beams).

    Returns updated ``(ranges, intensity, keep)``; ``keep`` marks the beams that give a point.
    """
    n = ranges.shape[0]
    r = np.where(hit, ranges, 0.0)
    lost = rng.random(n) < cond.dropout + cond.dropout_per_100m * np.clip(r / 100.0, 0, 1)
    keep = hit & ~lost
    r = r + rng.normal(0.0, cond.range_sigma_m, n)
    inten = intensity * cond.intensity_scale
    if cond.spurious_share:
        flake = rng.random(n) < cond.spurious_share
        flake_r = rng.uniform(1.0, 12.0, n)
        flake &= ~keep | (flake_r < r)  # a flake in front of the surface hides it
        r = np.where(flake, flake_r, r)
        inten = np.where(flake, rng.uniform(0.05, 0.35, n), inten)
        keep = keep | flake
    return r, np.clip(inten, 0.0, 1.0), keep
