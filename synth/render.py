"""Ray-cast camera and LiDAR rendering of a SynthTown drive with `open3d.t.geometry.RaycastingScene`.

The camera casts one primary ray per pixel through the rig's calibrated pinhole (so projecting a scan
with calib.json lands on the surfaces the camera saw), shades albedo × Lambert sun with shadow rays,
sky ambient, cloud shadows, fog, procedural façade windows, and at night headlights, street-light
pools and lit windows. The LiDAR casts 32 beams × ``azimuth_steps`` over 360° from the same pose and
reports points in its own frame with intensity = material reflectivity × incidence cosine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from sensordata.geometry import Calibration
from synth.conditions import Condition, degrade_image, degrade_scan
from synth.mesh import Material, Mesh
from synth.rig import SYNTHTOWN_CALIBRATION
from synth.town import STYLES

SHADOW_EPS_M = 0.03
MAX_LAMPS = 6  # street lights shaded per frame (the nearest ones)
LAMP_REACH_M = 35.0  # farther street lights add too little to shade
HEADLIGHT_COLOUR = np.array([1.0, 0.97, 0.9], np.float32)
STREET_LIGHT_COLOUR = np.array([1.0, 0.8, 0.5], np.float32)

_STYLE_TABLE = np.array(
    [
        [
            s.floor_height,
            s.window_spacing,
            s.window_width,
            s.window_height,
            float(s.shop_front),
            *s.window_colour,
        ]
        for s in STYLES
    ],
    dtype=np.float32,
)


@dataclass(frozen=True)
class LidarSpec:
    """A spinning multi-beam LiDAR (defaults: 32 beams, −25°…+15°, 1024 steps, 100 m)."""

    beams: int = 32
    elevation_min_deg: float = -25.0
    elevation_max_deg: float = 15.0
    azimuth_steps: int = 1024
    max_range_m: float = 100.0

    def directions(self) -> np.ndarray:
        """Unit beam directions in the LiDAR frame, (beams·steps)×3, beam-major."""
        el = np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.beams))
        az = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        el, az = np.meshgrid(el, az, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def pose_rotation(yaw: float) -> np.ndarray:
    """World ← vehicle rotation for a planar pose."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_rays_lidar_frame(calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre (3,) and per-pixel unit ray directions (H·W×3) in the LiDAR frame."""
    k = calib.intrinsics
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    d_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1).reshape(-1, 3)
    R, t = calib.T_cam_lidar[:3, :3], calib.T_cam_lidar[:3, 3]
    d_lidar = d_cam @ R  # = (Rᵀ d)ᵀ
    d_lidar /= np.linalg.norm(d_lidar, axis=1, keepdims=True)
    return -R.T @ t, d_lidar


@dataclass
class Hits:
    """First hits of a bundle of world-frame rays (``t`` = inf where nothing was hit)."""

    origin: np.ndarray  # 3
    dirs: np.ndarray  # N×3 unit, world frame
    t: np.ndarray  # N
    prim: np.ndarray  # N int64 (-1 = miss)
    normal: np.ndarray  # N×3, facing the ray

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)

    @property
    def points(self) -> np.ndarray:
        return self.origin + self.dirs * np.where(self.hit, self.t, 0.0)[:, None]


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for N×3 ``v`` without BLAS (OpenBLAS is much slower on tall-skinny products)."""
    return v[:, :1] * R[:, 0] + v[:, 1:2] * R[:, 1] + v[:, 2:3] * R[:, 2]


def dot(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise dot of N×3 ``v`` with one 3-vector ``w``."""
    return v[:, 0] * w[0] + v[:, 1] * w[1] + v[:, 2] * w[2]


def linear(display_rgb) -> np.ndarray:
    """Display (sRGB-like, gamma 2.2) colour → linear light, so palettes can be written as seen."""
    return np.asarray(display_rgb, dtype=np.float32) ** np.float32(2.2)


def _hash01(*ints: np.ndarray) -> np.ndarray:
    """A cheap deterministic integer hash → [0, 1), for procedural textures."""
    h = np.zeros(np.broadcast(*ints).shape, dtype=np.uint64)
    for k, v in enumerate(ints):
        h ^= (np.asarray(v).astype(np.int64).astype(np.uint64) + np.uint64(0x9E3779B9 + k)) * np.uint64(
            0x85EBCA77C2B2AE63
        )
        h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(32)
    return (h & np.uint64(0xFFFFFF)).astype(np.float32) / float(1 << 24)


class Renderer:
    """Renders camera images and LiDAR sweeps of one drive's mesh from vehicle poses (x, y, z, yaw)."""

    def __init__(
        self,
        mesh: Mesh,
        lamps: np.ndarray | None = None,
        calib: Calibration = SYNTHTOWN_CALIBRATION,
        lidar: LidarSpec | None = None,
        nthreads: int = 0,
    ):
        self.mesh = mesh
        self.lamps = np.zeros((0, 3)) if lamps is None else np.asarray(lamps, dtype=np.float64)
        self.calib = calib
        self.lidar = lidar or LidarSpec()
        self.nthreads = nthreads
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, np.uint32)),
        )
        self._cam_origin, cam_dirs = camera_rays_lidar_frame(calib)
        self._cam_dirs = cam_dirs.astype(np.float32)  # float32: cheaper shading
        self._lidar_dirs = self.lidar.directions().astype(np.float32)
        self.cast(np.zeros(3), self._lidar_dirs[:1])  # builds the BVH now, not racily in worker threads

    # --- ray casting ---------------------------------------------------------------------------

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> Hits:
        """First hits of rays from one world ``origin`` along unit world ``dirs``."""
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        out = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        normal = out["primitive_normals"].numpy()
        flip = np.einsum("ij,ij->i", normal, dirs) > 0
        normal[flip] *= -1
        return Hits(origin=np.asarray(origin, np.float64), dirs=dirs, t=t, prim=prim, normal=normal)

    def occluded(
        self, points: np.ndarray, normals: np.ndarray, direction: np.ndarray, far: float
    ) -> np.ndarray:
        rays = np.empty((len(points), 6), np.float32)
        rays[:, :3] = points + normals * SHADOW_EPS_M
        rays[:, 3:] = direction
        return self.scene.test_occlusions(o3d.core.Tensor(rays), tfar=far, nthreads=self.nthreads).numpy()

    def camera_hits(self, pose: np.ndarray) -> Hits:
        R, t = pose_rotation(pose[3]), np.asarray(pose[:3], np.float64)
        return self.cast(R @ self._cam_origin + t, rotate(self._cam_dirs, R.astype(np.float32)))

    def lidar_hits(self, pose: np.ndarray) -> Hits:
        R, t = pose_rotation(pose[3]), np.asarray(pose[:3], np.float64)
        return self.cast(t, rotate(self._lidar_dirs, R.astype(np.float32)))

    # --- sensors ------------------------------------------------------------------------------

    def lidar_scan(self, pose: np.ndarray, cond: Condition, rng: np.random.Generator) -> np.ndarray:
        """One 360° sweep: float32 N×4 (x, y, z, intensity) in the LiDAR frame, misses dropped."""
        hits = self.lidar_hits(pose)
        hit = hits.hit & (hits.t <= self.lidar.max_range_m)
        prim = np.where(hit, hits.prim, 0)
        cos = np.abs(np.einsum("ij,ij->i", hits.normal, hits.dirs))
        intensity = self.mesh.reflectivity[prim] * cos
        ranges, intensity, keep = degrade_scan(hits.t, intensity, hit, cond, rng)
        xyz = self._lidar_dirs[keep] * ranges[keep, None]  # beams are unit vectors from the LiDAR origin
        return np.concatenate([xyz, intensity[keep, None]], axis=1).astype(np.float32)

    def camera_image(self, pose: np.ndarray, cond: Condition, rng: np.random.Generator) -> np.ndarray:
        """One RGB uint8 image (H×W×3) of the scene from ``pose`` under ``cond``."""
        k = self.calib.intrinsics
        linear = self.shade(self.camera_hits(pose), pose, cond)
        return degrade_image(linear.reshape(k.height, k.width, 3), cond, rng)

    # --- shading ------------------------------------------------------------------------------

    def shade(self, hits: Hits, pose: np.ndarray, cond: Condition) -> np.ndarray:
        """Linear RGB per ray (N×3)."""
        colour = np.empty((len(hits.t), 3), np.float32)
        hit = hits.hit
        colour[~hit] = self.sky(hits.dirs[~hit], hits.origin, cond)
        if not hit.any():
            return colour
        idx = np.flatnonzero(hit)
        p = hits.origin.astype(np.float32) + hits.dirs[idx] * hits.t[idx, None]
        n, prim = hits.normal[idx], hits.prim[idx]
        material = self.mesh.material[prim]
        albedo, emissive = self.surface(p, n, prim, material, cond)
        up = n[:, 2]
        light = cond.ambient * (0.75 + 0.25 * up)[:, None] * np.asarray(cond.ambient_colour)
        if cond.sun_intensity > 0:
            lambert = np.clip(dot(n, cond.sun_dir), 0.0, None)
            vis = np.ones(len(idx))
            lit = np.flatnonzero(lambert > 0)
            if cond.shadows and len(lit):
                vis[lit] = ~self.occluded(p[lit], n[lit], cond.sun_dir, far=400.0)
            if cond.clouds is not None:
                to_deck = (600.0 - p[:, 2]) / cond.sun_dir[2]
                vis *= 1.0 - 0.85 * cond.clouds.density(p[:, :2] + cond.sun_dir[:2] * to_deck[:, None])
            light = light + (cond.sun_intensity * lambert * vis)[:, None] * np.asarray(cond.sun_colour)
        if cond.night:
            light = light + self.night_lights(p, n, pose)
        surf = albedo * light + emissive
        if cond.wet:  # wet asphalt mirrors the sky a little
            road = material == Material.ROAD
            surf[road] += 0.10 * cond.wet * linear(cond.sky_horizon)
        if cond.fog_m > 0:
            keep = np.exp(-hits.t[idx] / cond.fog_m)[:, None]
            surf = surf * keep + linear(cond.fog_colour) * (1 - keep)
        colour[idx] = surf * cond.exposure
        return colour

    def sky(self, dirs: np.ndarray, origin: np.ndarray, cond: Condition) -> np.ndarray:
        elev = np.clip(dirs[:, 2], 0.0, 1.0) ** 0.6
        sky = linear(cond.sky_horizon) * (1 - elev[:, None]) + linear(cond.sky_zenith) * elev[:, None]
        if cond.clouds is not None:
            dz = np.maximum(dirs[:, 2], 0.03)
            deck = origin[:2] + dirs[:, :2] * ((600.0 - origin[2]) / dz)[:, None]
            d = cond.clouds.density(deck)[:, None]
            sky = sky * (1 - d) + linear(cond.cloud_colour) * (0.75 + 0.25 * elev[:, None]) * d
        if cond.sun_intensity > 0 and cond.clouds is None:
            glow = np.clip(dot(dirs, cond.sun_dir), 0, 1) ** 64
            sky = sky + glow[:, None] * 0.6
        if cond.fog_m > 0:
            sky = sky * 0.3 + linear(cond.fog_colour) * 0.7
        return sky * cond.exposure

    def surface(self, p, n, prim, material, cond: Condition) -> tuple[np.ndarray, np.ndarray]:
        """Per-hit albedo with procedural texture, and emitted light (lit windows, lamps)."""
        albedo = self.mesh.albedo[prim]  # display colours (float32); linearised at the end
        emissive = np.zeros_like(albedo)
        cell = np.floor(p * 2.0)
        grain = _hash01(cell[:, 0], cell[:, 1], cell[:, 2])
        rough = np.isin(material, (Material.ROAD, Material.GRASS, Material.SIDEWALK, Material.ROOF))
        albedo[rough] *= (0.85 + 0.3 * grain[rough])[:, None]
        side = np.flatnonzero(material == Material.SIDEWALK)
        if len(side):  # paving slabs
            slab = (np.abs((p[side, 0] / 1.5) % 1 - 0.5) > 0.46) | (
                np.abs((p[side, 1] / 1.5) % 1 - 0.5) > 0.46
            )
            albedo[side[slab]] *= 0.7
        fac = np.flatnonzero(material == Material.FACADE)
        if len(fac):
            style = self.mesh.style[prim[fac]]
            params = _STYLE_TABLE[style]
            floor_h, spacing, win_w, win_h, shop = (params[:, i] for i in range(5))
            tangent = self.mesh.tangent[prim[fac]]
            u = p[fac, 0] * tangent[:, 0] + p[fac, 1] * tangent[:, 1]
            z = p[fac, 2]
            floor = np.floor(z / floor_h)
            column = np.floor(u / spacing)
            fu, fz = u / spacing - column, z / floor_h - floor
            window = (np.abs(fu - 0.5) < win_w / 2) & (np.abs(fz - 0.55) < win_h / 2)
            shopfront = (shop > 0) & (floor == 0) & (fz > 0.1) & (fz < 0.8) & (np.abs(fu - 0.5) < 0.45)
            window = np.where(floor == 0, shopfront | (window & (shop == 0)), window)
            ledge = (fz < 0.06) & (floor > 0)
            albedo[fac[ledge]] *= 0.75
            win_idx = fac[window]
            albedo[win_idx] = params[window, 5:8]
            if cond.night and len(win_idx):
                owner = self.mesh.object_id[prim[win_idx]]
                lit = _hash01(owner, floor[window], column[window], np.full(len(win_idx), cond.seed % 100003))
                on = lit < cond.lit_window_share
                emissive[win_idx[on]] = np.array([1.0, 0.78, 0.45]) * (0.35 + 0.4 * lit[on, None])
        if cond.snow_cover > 0:
            snowy = np.isin(
                material,
                (
                    Material.GRASS,
                    Material.SIDEWALK,
                    Material.ROOF,
                    Material.FOLIAGE,
                    Material.CAR_BODY,
                    Material.ROAD,
                    Material.FENCE,
                ),
            )
            amount = cond.snow_cover * np.clip((n[:, 2] - 0.35) / 0.5, 0, 1) * snowy
            amount = np.where(material == Material.ROAD, amount * 0.45 * (0.6 + 0.8 * grain), amount)
            albedo = albedo * (1 - amount[:, None]) + 0.92 * amount[:, None]
        if cond.night:
            lamp = material == Material.LAMP
            emissive[lamp] = (2.0, 1.8, 1.3)
        return linear(albedo), emissive

    def night_lights(self, p: np.ndarray, n: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Headlight cones from the vehicle and warm pools under the nearest street lights."""
        R, t = pose_rotation(pose[3]), np.asarray(pose[:3], np.float64)
        beam_axis = (R[:, 0] + np.array([0.0, 0.0, -0.08])).astype(np.float32)
        light = np.zeros_like(p)
        sources = [(R @ np.array([2.0, side, -1.1]) + t, "headlight") for side in (-0.7, 0.7)]
        if len(self.lamps):
            dist = np.linalg.norm(self.lamps[:, :2] - t[:2], axis=1)
            nearest = np.argsort(dist)[:MAX_LAMPS]
            sources += [(lamp, "street") for lamp in self.lamps[nearest[dist[nearest] < LAMP_REACH_M]]]
        for src, kind in sources:
            to = src.astype(np.float32) - p
            d = np.sqrt(np.einsum("ij,ij->i", to, to))
            lvec = to / d[:, None]
            facing = np.clip(np.einsum("ij,ij->i", n, lvec), 0, None)
            if kind == "headlight":
                cone = np.clip((-dot(lvec, beam_axis) - 0.82) / 0.12, 0, 1)
                light += (1.6 * cone * facing / (1 + (d / 9.0) ** 2))[:, None] * HEADLIGHT_COLOUR
            else:
                down = np.clip((lvec[:, 2] - 0.25) / 0.5, 0, 1)  # light falls below the head
                light += (2.5 * down * facing / (1 + (d / 4.5) ** 2))[:, None] * STREET_LIGHT_COLOUR
        return light
