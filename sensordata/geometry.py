"""Sensor geometry shared by SynthTown, the model's preprocessing and the evaluation.

Conventions: the LiDAR frame is x forward, y left, z up; the camera uses OpenCV
axes (x right, y down, z forward) and ``T_cam_lidar`` maps LiDAR coordinates into the camera frame,
so ``p_cam = R @ p_lidar + t`` and ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# LiDAR axes (x fwd, y left, z up) → OpenCV camera axes (x right, y down, z fwd).
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the rendered or recorded image (pixels)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, sx: float, sy: float) -> Intrinsics:
        """Intrinsics after resizing the image by (sx, sy); pixel centres stay consistent."""
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=round(self.width * sx),
            height=round(self.height * sy),
        )


@dataclass(frozen=True)
class Calibration:
    """A camera + LiDAR rig: intrinsics and the LiDAR → camera extrinsic transform."""

    intrinsics: Intrinsics
    T_cam_lidar: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_cam_lidar, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("T_cam_lidar must be a finite 4x4 matrix")
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise ValueError("T_cam_lidar must be a rigid transform with last row [0, 0, 0, 1]")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise ValueError("T_cam_lidar's rotation block must be orthonormal with det +1")
        object.__setattr__(self, "T_cam_lidar", T)

    def to_dict(self) -> dict:
        """The calib.json / rig API representation."""
        k = self.intrinsics
        return {
            "intrinsics": {
                "fx": k.fx,
                "fy": k.fy,
                "cx": k.cx,
                "cy": k.cy,
                "width": k.width,
                "height": k.height,
            },
            "T_cam_lidar": self.T_cam_lidar.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> Calibration:
        k = data["intrinsics"]
        intrinsics = Intrinsics(
            fx=float(k["fx"]),
            fy=float(k["fy"]),
            cx=float(k["cx"]),
            cy=float(k["cy"]),
            width=int(k["width"]),
            height=int(k["height"]),
        )
        return cls(intrinsics=intrinsics, T_cam_lidar=np.asarray(data["T_cam_lidar"], dtype=np.float64))


def transform_points(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to N×3 points."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ T[:3, :3].T + T[:3, 3]


def project_points(xyz_lidar: np.ndarray, calib: Calibration, min_depth: float = 0.1):
    """Project LiDAR-frame points into the image.

    Returns ``(uv, depth, valid)``: ``uv`` N×2 pixel coordinates (u right, v down), ``depth`` the
    camera-frame z, and ``valid`` True where the point is in front of the camera and inside the image.
    """
    p_cam = transform_points(calib.T_cam_lidar, xyz_lidar)
    depth = p_cam[:, 2]
    k = calib.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        safe = np.where(depth > min_depth, depth, np.nan)
        u = k.fx * p_cam[:, 0] / safe + k.cx
        v = k.fy * p_cam[:, 1] / safe + k.cy
    uv = np.stack([u, v], axis=1)
    valid = (depth > min_depth) & (u >= 0) & (u <= k.width - 1) & (v >= 0) & (v <= k.height - 1)
    return uv, depth, valid


def voxel_quantize(xyz: np.ndarray, voxel_size: float):
    """Quantise points to a voxel grid.

    Returns ``(coords, inverse)``: ``coords`` the unique integer voxel coordinates M×3 in
    lexicographic order (so the result does not depend on point order) and ``inverse`` N indices
    mapping each point to its voxel row.
    """
    if voxel_size <= 0:
        raise ValueError("voxel_size must be positive")
    cells = np.floor(np.asarray(xyz, dtype=np.float64) / voxel_size).astype(np.int64)
    coords, inverse = np.unique(cells, axis=0, return_inverse=True)
    return coords, inverse.reshape(-1)


def pose_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Planar (x, y) Euclidean distance between poses; broadcasts over leading axes."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.linalg.norm(a[..., :2] - b[..., :2], axis=-1)


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: the rotation by ``angle`` radians about ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def calibration_error(T_true: np.ndarray, T_measured: np.ndarray) -> tuple[float, float]:
    """The paper's calibration error (t_e metres, r_e radians) between two extrinsics.

    With t̂ = t + t_e and R̂ = R_e R: t_e = ||t̂ − t||, r_e = |arccos((trace(R_e) − 1) / 2)|.
    """
    t_err = np.linalg.norm(T_measured[:3, 3] - T_true[:3, 3])
    R_e = T_measured[:3, :3] @ T_true[:3, :3].T
    cos = np.clip((np.trace(R_e) - 1.0) / 2.0, -1.0, 1.0)
    return float(t_err), float(abs(np.arccos(cos)))


def perturb_extrinsics(T_true: np.ndarray, t_e: float, r_e: float, rng: np.random.Generator) -> np.ndarray:
    """Extrinsics with exactly translation error ``t_e`` (m) and rotation error ``r_e`` (rad).

    The error directions (translation vector and rotation axis) are uniform on the sphere.
    """
    t_dir = rng.normal(size=3)
    t_dir /= np.linalg.norm(t_dir)
    axis = rng.normal(size=3)
    R_e = rotation_about_axis(axis, r_e)
    T = np.array(T_true, dtype=np.float64, copy=True)
    T[:3, :3] = R_e @ T[:3, :3]
    T[:3, 3] = T[:3, 3] + t_e * t_dir
    return T


def perturb_calibration(calib: Calibration, t_e: float, r_e: float, rng: np.random.Generator) -> Calibration:
    """A rig whose extrinsics carry the given calibration error (intrinsics unchanged)."""
    return Calibration(calib.intrinsics, perturb_extrinsics(calib.T_cam_lidar, t_e, r_e, rng))
