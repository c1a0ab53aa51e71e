"""Triangle soup with per-triangle surface attributes, and the few solids SynthTown is built from.

The renderer looks up everything it needs (material, albedo, LiDAR reflectivity, façade style, wall
direction) by the primitive id the ray caster returns, so every triangle carries its own attributes
instead of the mesh carrying textures.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Material(IntEnum):
    """Surface kinds; the renderer shades and textures each kind differently."""

    GRASS = 0
    SIDEWALK = 1
    ROAD = 2
    MARKING = 3
    FACADE = 4
    ROOF = 5
    TRUNK = 6
    FOLIAGE = 7
    POLE = 8
    LAMP = 9
    SIGN = 10
    FENCE = 11
    CAR_BODY = 12
    CAR_GLASS = 13


# LiDAR reflectivity per material (the intensity is this times the incidence cosine).
REFLECTIVITY = {
    Material.GRASS: 0.30,
    Material.SIDEWALK: 0.38,
    Material.ROAD: 0.12,
    Material.MARKING: 0.85,
    Material.FACADE: 0.45,
    Material.ROOF: 0.30,
    Material.TRUNK: 0.25,
    Material.FOLIAGE: 0.35,
    Material.POLE: 0.55,
    Material.LAMP: 0.60,
    Material.SIGN: 0.98,
    Material.FENCE: 0.40,
    Material.CAR_BODY: 0.55,
    Material.CAR_GLASS: 0.08,
}


@dataclass
class Mesh:
    """Vertices V×3 float32, triangles T×3 int32, and one row of attributes per triangle."""

    vertices: np.ndarray
    triangles: np.ndarray
    material: np.ndarray  # T int8 (Material)
    albedo: np.ndarray  # T×3 float32 in [0, 1]
    reflectivity: np.ndarray  # T float32
    style: np.ndarray  # T int16 façade style (-1 elsewhere)
    object_id: np.ndarray  # T int32 (building / tree / car number; -1 for ground)
    tangent: np.ndarray  # T×2 float32 horizontal wall direction (façades), else 0

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @staticmethod
    def concatenate(meshes: list[Mesh]) -> Mesh:
        meshes = [m for m in meshes if m.n_triangles]
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(
            vertices=np.concatenate([m.vertices for m in meshes]).astype(np.float32),
            triangles=np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]).astype(
                np.int32
            ),
            material=np.concatenate([m.material for m in meshes]),
            albedo=np.concatenate([m.albedo for m in meshes]),
            reflectivity=np.concatenate([m.reflectivity for m in meshes]),
            style=np.concatenate([m.style for m in meshes]),
            object_id=np.concatenate([m.object_id for m in meshes]),
            tangent=np.concatenate([m.tangent for m in meshes]),
        )


@dataclass
class MeshBuilder:
    """Accumulates solids; ``build()`` returns one `Mesh`."""

    _verts: list[np.ndarray] = field(default_factory=list)
    _tris: list[np.ndarray] = field(default_factory=list)
    _attrs: list[tuple] = field(default_factory=list)
    _n_verts: int = 0

    def add(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        material: Material,
        albedo,
        *,
        style: int = -1,
        object_id: int = -1,
        tangent: np.ndarray | None = None,
        reflectivity: float | None = None,
    ) -> None:
        """Add a solid; ``albedo`` is one RGB or one per triangle, ``tangent`` T×2 per triangle."""
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        n = len(triangles)
        albedo = np.broadcast_to(np.asarray(albedo, dtype=np.float32), (n, 3))
        refl = REFLECTIVITY[material] if reflectivity is None else reflectivity
        tang = np.zeros((n, 2), np.float32) if tangent is None else np.asarray(tangent, np.float32)
        self._verts.append(vertices)
        self._tris.append(triangles + self._n_verts)
        self._attrs.append((material, albedo, refl, style, object_id, tang))
        self._n_verts += len(vertices)

    def build(self) -> Mesh:
        if not self._tris:
            return empty_mesh()
        counts = [len(t) for t in self._tris]
        return Mesh(
            vertices=np.concatenate(self._verts).astype(np.float32),
            triangles=np.concatenate(self._tris).astype(np.int32),
            material=np.repeat([a[0] for a in self._attrs], counts).astype(np.int8),
            albedo=np.concatenate([a[1] for a in self._attrs]).astype(np.float32),
            reflectivity=np.repeat([a[2] for a in self._attrs], counts).astype(np.float32),
            style=np.repeat([a[3] for a in self._attrs], counts).astype(np.int16),
            object_id=np.repeat([a[4] for a in self._attrs], counts).astype(np.int32),
            tangent=np.concatenate([a[5] for a in self._attrs]).astype(np.float32),
        )


def empty_mesh() -> Mesh:
    return Mesh(
        vertices=np.zeros((0, 3), np.float32),
        triangles=np.zeros((0, 3), np.int32),
        material=np.zeros(0, np.int8),
        albedo=np.zeros((0, 3), np.float32),
        reflectivity=np.zeros(0, np.float32),
        style=np.zeros(0, np.int16),
        object_id=np.zeros(0, np.int32),
        tangent=np.zeros((0, 2), np.float32),
    )


# --- solids (outward-facing triangles; the renderer flips normals towards the ray anyway) ---------

_BOX_FACES = np.array(
    [
        [0, 1, 2],
        [0, 2, 3],  # bottom (z0)
        [4, 6, 5],
        [4, 7, 6],  # top (z1)
        [0, 4, 5],
        [0, 5, 1],  # side 0-1
        [1, 5, 6],
        [1, 6, 2],  # side 1-2
        [2, 6, 7],
        [2, 7, 3],  # side 2-3
        [3, 7, 4],
        [3, 4, 0],  # side 3-0
    ]
)


def box(
    center_xy, size_xy, z0: float, z1: float, yaw: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A yaw-rotated box. Returns (vertices 8×3, triangles 12×3, per-triangle wall tangent 12×2)."""
    cx, cy = center_xy
    hx, hy = size_xy[0] / 2.0, size_xy[1] / 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    xy = local @ np.array([[c, s], [-s, c]]) + (cx, cy)
    verts = np.concatenate([np.c_[xy, np.full(4, z0)], np.c_[xy, np.full(4, z1)]])
    along = np.array([c, s])
    across = np.array([-s, c])
    tangent = np.array([[0, 0]] * 4 + [along] * 2 + [across] * 2 + [-along] * 2 + [-across] * 2, float)
    return verts, _BOX_FACES, tangent


def prism(center_xy, radius: float, z0: float, z1: float, sides: int = 6, top_radius: float | None = None):
    """A vertical n-gon prism (poles, trunks) or, with ``top_radius=0``, a cone (conifers)."""
    top_radius = radius if top_radius is None else top_radius
    a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.c_[np.cos(a), np.sin(a)]
    bottom = np.c_[ring * radius + center_xy, np.full(sides, z0)]
    top = np.c_[ring * top_radius + center_xy, np.full(sides, z1)]
    verts = np.concatenate([bottom, top])
    tris = []
    for i in range(sides):
        j = (i + 1) % sides
        tris += [[i, j, sides + j], [i, sides + j, sides + i]]
    for i in range(1, sides - 1):  # caps
        tris += [[0, i + 1, i], [sides, sides + i, sides + i + 1]]
    return verts, np.array(tris)


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, p, 0],
            [1, p, 0],
            [-1, -p, 0],
            [1, -p, 0],
            [0, -1, p],
            [0, 1, p],
            [0, -1, -p],
            [0, 1, -p],
            [p, 0, -1],
            [p, 0, 1],
            [-p, 0, -1],
            [-p, 0, 1],
        ],
        float,
    )
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    return v / np.linalg.norm(v, axis=1, keepdims=True), f


def _subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    edges: dict[tuple[int, int], int] = {}
    verts = list(v)

    def mid(a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in edges:
            m = (v[a] + v[b]) / 2
            verts.append(m / np.linalg.norm(m))
            edges[key] = len(verts) - 1
        return edges[key]

    faces = []
    for a, b, c in f:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces)


UNIT_SPHERE = _subdivide(*_icosahedron())  # 42 vertices, 80 triangles


def blob(center, radii, rng: np.random.Generator, roughness: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """A lumpy ellipsoid (tree foliage): unit sphere scaled by ``radii`` with radial jitter."""
    v, f = UNIT_SPHERE
    jitter = 1.0 + roughness * rng.uniform(-1.0, 1.0, size=(len(v), 1))
    return v * jitter * np.asarray(radii) + np.asarray(center), f


def ground_quad(corners_xy: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat quad from 4 corners (counter-clockwise seen from above)."""
    verts = np.c_[np.asarray(corners_xy, float), np.full(4, z)]
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def ground_disc(center_xy, radius: float, z: float, sides: int = 12) -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    rim = np.c_[np.cos(a) * radius + center_xy[0], np.sin(a) * radius + center_xy[1], np.full(sides, z)]
    verts = np.concatenate([[[center_xy[0], center_xy[1], z]], rim])
    tris = [[0, 1 + i, 1 + (i + 1) % sides] for i in range(sides)]
    return verts, np.array(tris)
