"""SynthTown: a procedural town from a seed — roads, buildings, trees, poles, lights, fences, signs, cars.

The town is split into a static part (everything that stays put between drives) and a per-drive
part: deciduous foliage follows the season and parked cars move. ``Town.scene_mesh(season, drive_seed)``
gives the triangle mesh of one drive, ready for `open3d.t.geometry.RaycastingScene`.

Places are made to look alike to a camera (a handful of repeated façade styles and tree types) while
differing in geometry (footprints, heights, gaps, pole positions), so LiDAR and fusion can win.
"""

from __future__ import annotations

import itertools
import zlib
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from synth.mesh import Material, Mesh, MeshBuilder, blob, box, ground_disc, ground_quad, prism

# Cross-section of a street, metres from the road centre line.
ROAD_HALF_WIDTH = 7.5  # asphalt: two lanes + parking lanes
LANE_OFFSET = 1.5  # the right-hand driving lane the database drive follows
PARKING_OFFSET = 6.6  # centre of a parked car
SIDEWALK_HALF_WIDTH = 10.0
FURNITURE_OFFSET = 8.6  # poles, lights, signs, street trees
BUILDING_SETBACK = 11.0  # nearest façade to the road centre line
INTERSECTION_CLEARANCE = 12.0  # no parked cars / buildings' frontage this close to a node
OCCUPANCY_RES = 1.0  # metres per cell of the collision grid


@dataclass(frozen=True)
class FacadeStyle:
    """A repeated building look: colours and a window grid (the renderer draws the windows)."""

    name: str
    wall_colours: tuple[tuple[float, float, float], ...]
    window_colour: tuple[float, float, float]
    roof_colour: tuple[float, float, float]
    floor_height: float
    window_spacing: float
    window_width: float  # fraction of the spacing
    window_height: float  # fraction of the floor height
    shop_front: bool  # ground floor is one wide dark glazing band
    floors: tuple[int, int]  # min, max
    reflectivity: float


STYLES: tuple[FacadeStyle, ...] = (
    FacadeStyle(
        "brick",
        ((0.55, 0.27, 0.20), (0.60, 0.32, 0.24)),
        (0.10, 0.13, 0.18),
        (0.25, 0.22, 0.22),
        3.1,
        2.6,
        0.45,
        0.50,
        False,
        (2, 5),
        0.40,
    ),
    FacadeStyle(
        "render",
        ((0.80, 0.76, 0.66), (0.85, 0.80, 0.70)),
        (0.15, 0.18, 0.22),
        (0.45, 0.30, 0.25),
        3.0,
        3.2,
        0.40,
        0.45,
        True,
        (2, 4),
        0.55,
    ),
    FacadeStyle(
        "office",
        ((0.55, 0.60, 0.65), (0.60, 0.63, 0.66)),
        (0.18, 0.25, 0.32),
        (0.35, 0.35, 0.38),
        3.6,
        1.8,
        0.75,
        0.70,
        True,
        (4, 10),
        0.50,
    ),
    FacadeStyle(
        "concrete",
        ((0.62, 0.62, 0.60), (0.68, 0.67, 0.64)),
        (0.12, 0.12, 0.14),
        (0.40, 0.40, 0.40),
        2.9,
        2.4,
        0.35,
        0.40,
        False,
        (3, 8),
        0.45,
    ),
    FacadeStyle(
        "pastel",
        ((0.75, 0.82, 0.70), (0.82, 0.72, 0.70)),
        (0.15, 0.15, 0.20),
        (0.50, 0.28, 0.22),
        2.8,
        2.2,
        0.40,
        0.50,
        False,
        (1, 3),
        0.50,
    ),
)

CAR_COLOURS = np.array(
    [
        [0.8, 0.8, 0.82],
        [0.1, 0.1, 0.12],
        [0.55, 0.05, 0.05],
        [0.1, 0.2, 0.45],
        [0.45, 0.45, 0.47],
        [0.85, 0.85, 0.8],
        [0.2, 0.35, 0.25],
        [0.7, 0.55, 0.1],
    ]
)
SIGN_COLOURS = np.array([[0.85, 0.1, 0.1], [0.1, 0.3, 0.75], [0.95, 0.95, 0.95], [0.95, 0.75, 0.1]])


@dataclass(frozen=True)
class Season:
    """How deciduous trees look on a drive."""

    name: str
    foliage_colours: tuple[tuple[float, float, float], ...]
    crown_scale: float
    keep_fraction: float  # share of foliage triangles present (density)


SEASONS = {
    "summer": Season("summer", ((0.18, 0.40, 0.12), (0.22, 0.45, 0.15)), 1.0, 1.0),
    "spring": Season("spring", ((0.40, 0.62, 0.25), (0.50, 0.68, 0.30), (0.85, 0.70, 0.80)), 0.85, 0.85),
    "autumn": Season("autumn", ((0.75, 0.40, 0.10), (0.80, 0.60, 0.15), (0.60, 0.20, 0.08)), 0.95, 0.70),
    "winter": Season("winter", ((0.35, 0.30, 0.25), (0.40, 0.36, 0.30)), 0.80, 0.18),
}
CONIFER_COLOUR = (0.10, 0.25, 0.12)


def stable_seed(*parts: int | str) -> list[int]:
    """An RNG seed from mixed parts, stable across processes (str hashed with crc32, not hash())."""
    return [zlib.crc32(p.encode()) if isinstance(p, str) else int(p) & 0xFFFFFFFF for p in parts]


def rng_for(*parts: int | str) -> np.random.Generator:
    return np.random.default_rng(stable_seed(*parts))


# --- road network ---------------------------------------------------------------------------------


@dataclass
class RoadNetwork:
    """Nodes (K×2) and edges; ``polylines[e]`` runs from ``edges[e][0]`` to ``edges[e][1]``."""

    nodes: np.ndarray
    edges: list[tuple[int, int]]
    polylines: list[np.ndarray]

    def neighbours(self, node: int) -> list[tuple[int, int]]:
        """(edge index, other node) pairs at ``node``."""
        return [(e, b if a == node else a) for e, (a, b) in enumerate(self.edges) if node in (a, b)]

    def edge_path(self, e: int, start: int) -> np.ndarray:
        """Polyline of edge ``e`` oriented to start at node ``start``."""
        return self.polylines[e] if self.edges[e][0] == start else self.polylines[e][::-1]

    @property
    def total_length(self) -> float:
        return float(sum(polyline_length(p) for p in self.polylines))


def polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _connected(n_nodes: int, edges: list[tuple[int, int]]) -> bool:
    adj: dict[int, list[int]] = {i: [] for i in range(n_nodes)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, todo = {0}, deque([0])
    while todo:
        for m in adj[todo.popleft()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(seen) == n_nodes


def make_road_network(rng: np.random.Generator, grid: int) -> RoadNetwork:
    """A jittered grid with varied block sizes, some edges removed, some diagonals, some curves."""
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(55.0, 115.0, grid - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(55.0, 115.0, grid - 1))])
    ij = [(i, j) for j in range(grid) for i in range(grid)]
    nodes = np.array([[xs[i], ys[j]] for i, j in ij]) + rng.uniform(-12.0, 12.0, size=(len(ij), 2))
    index = {p: k for k, p in enumerate(ij)}
    edges = [(index[(i, j)], index[(i + 1, j)]) for j in range(grid) for i in range(grid - 1)]
    edges += [(index[(i, j)], index[(i, j + 1)]) for j in range(grid - 1) for i in range(grid)]

    for removed in [edges[k] for k in rng.permutation(len(edges))[: len(edges) // 6]]:
        trial = [x for x in edges if x != removed]  # remove some roads, keeping the town connected
        degree = np.bincount(np.array(trial).ravel(), minlength=len(nodes))
        if degree[list(removed)].min() >= 2 and _connected(len(nodes), trial):  # and without dead ends
            edges = trial
    blocks = [(i, j) for j in range(grid - 1) for i in range(grid - 1)]
    for k in rng.permutation(len(blocks))[: max(1, len(blocks) // 5)]:  # diagonals across blocks
        i, j = blocks[k]
        a, b = (
            (index[(i, j)], index[(i + 1, j + 1)])
            if rng.random() < 0.5
            else (index[(i + 1, j)], index[(i, j + 1)])
        )
        edges.append((a, b))

    polylines = []
    for a, b in edges:
        p0, p1 = nodes[a], nodes[b]
        length = np.linalg.norm(p1 - p0)
        n_pts = max(2, int(length / 4.0) + 1)
        t = np.linspace(0.0, 1.0, n_pts)[:, None]
        if rng.random() < 0.3:  # curved: quadratic Bézier with a sideways control point
            normal = np.array([-(p1 - p0)[1], (p1 - p0)[0]]) / length
            ctrl = (p0 + p1) / 2 + normal * rng.uniform(0.12, 0.22) * length * rng.choice([-1, 1])
            pts = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * ctrl + t**2 * p1
        else:
            pts = (1 - t) * p0 + t * p1
        polylines.append(pts)
    return RoadNetwork(nodes=nodes, edges=edges, polylines=polylines)


# --- placement helpers ----------------------------------------------------------------------------


class RoadClearance:
    """Distance from points to the centre lines of all roads but one's own, so kerb-side objects of
    one road (poles, trees, parked cars) never end up on another road near a junction."""

    def __init__(self, roads: RoadNetwork):
        self.a = np.concatenate([p[:-1] for p in roads.polylines])
        self.b = np.concatenate([p[1:] for p in roads.polylines])
        self.edge = np.concatenate([np.full(len(p) - 1, e) for e, p in enumerate(roads.polylines)])

    def distance(self, points: np.ndarray, own_edge: int) -> np.ndarray:
        points = np.atleast_2d(points)
        other = self.edge != own_edge
        a, d = self.a[other], self.b[other] - self.a[other]
        t = np.clip(((points[:, None] - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
        return np.linalg.norm(points[:, None] - (a + t[..., None] * d), axis=-1).min(axis=1)

    def clear(self, point: np.ndarray, own_edge: int, margin: float = 0.8) -> bool:
        """True if ``point`` is off every other road's asphalt by at least ``margin``."""
        return bool(self.distance(point, own_edge)[0] > ROAD_HALF_WIDTH + margin)


def resample_polyline(p: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` metres along ``p`` and their unit tangents."""
    seg = np.diff(p, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-9
    p = np.concatenate([p[:1], p[1:][keep]])
    cum = np.concatenate([[0.0], np.cumsum(seg_len[keep])])
    s = np.arange(0.0, cum[-1] + 1e-9, step)
    pts = np.c_[np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])]
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    return pts, tangent


def left_normal(tangent: np.ndarray) -> np.ndarray:
    return np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)


class Occupancy:
    """A boolean ground grid that keeps buildings, trees and poles off roads and off each other."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, res: float = OCCUPANCY_RES):
        self.lo, self.res = lo, res
        shape = np.ceil((hi - lo) / res).astype(int) + 1
        self.grid = np.zeros(shape, dtype=bool)

    def _cells(self, lo: np.ndarray, hi: np.ndarray):
        a = np.clip(np.floor((lo - self.lo) / self.res).astype(int), 0, np.array(self.grid.shape) - 1)
        b = np.clip(np.ceil((hi - self.lo) / self.res).astype(int), 0, np.array(self.grid.shape) - 1)
        gx, gy = np.mgrid[a[0] : b[0] + 1, a[1] : b[1] + 1]
        centres = np.stack([gx, gy], axis=-1) * self.res + self.lo
        return gx, gy, centres

    def mark_corridor(self, p0: np.ndarray, p1: np.ndarray, half_width: float) -> None:
        gx, gy, c = self._cells(np.minimum(p0, p1) - half_width, np.maximum(p0, p1) + half_width)
        d = p1 - p0
        t = np.clip(((c - p0) @ d) / max(d @ d, 1e-12), 0.0, 1.0)
        dist = np.linalg.norm(c - (p0 + t[..., None] * d), axis=-1)
        self.grid[gx[dist < half_width], gy[dist < half_width]] = True

    def _rect_mask(self, centre, size, yaw):
        r = 0.5 * np.hypot(*size)
        gx, gy, c = self._cells(centre - r, centre + r)
        rel = c - centre
        cs, sn = np.cos(yaw), np.sin(yaw)
        u, v = rel[..., 0] * cs + rel[..., 1] * sn, -rel[..., 0] * sn + rel[..., 1] * cs
        inside = (np.abs(u) <= size[0] / 2) & (np.abs(v) <= size[1] / 2)
        return gx[inside], gy[inside]

    def rect_free(self, centre, size, yaw) -> bool:
        gx, gy = self._rect_mask(np.asarray(centre), size, yaw)
        return not self.grid[gx, gy].any()

    def mark_rect(self, centre, size, yaw) -> None:
        gx, gy = self._rect_mask(np.asarray(centre), size, yaw)
        self.grid[gx, gy] = True


# --- the town -------------------------------------------------------------------------------------


@dataclass
class Tree:
    position: np.ndarray  # xy
    trunk_height: float
    crown_radius: float
    conifer: bool
    seed: int


@dataclass
class ParkingSlot:
    position: np.ndarray
    yaw: float


@dataclass
class Town:
    """A procedural town. ``static`` holds everything but seasonal foliage and parked cars."""

    seed: int
    roads: RoadNetwork
    static: Mesh
    trees: list[Tree]
    parking: list[ParkingSlot]
    lamps: np.ndarray  # L×3 street-light head positions (night lighting)
    bounds: tuple[np.ndarray, np.ndarray] = field(repr=False)
    n_buildings: int = 0

    @classmethod
    def from_seed(cls, seed: int, grid: int = 5) -> Town:
        """Build the town for ``seed`` (``grid``×``grid`` road nodes, ~60–115 m blocks)."""
        rng = rng_for(seed, "town")
        roads = make_road_network(rng, grid)
        lo, hi, occupancy, builder = start_town(roads)
        n_buildings = _add_buildings(builder, roads, occupancy, rng)
        clearance = RoadClearance(roads)
        lamps = _add_street_furniture(builder, roads, clearance, rng)
        trees = _plan_trees(roads, occupancy, clearance, rng)
        for k, tree in enumerate(trees):
            v, f = prism(tree.position, 0.18, 0.0, tree.trunk_height + 0.6 * tree.crown_radius, sides=5)
            builder.add(v, f, Material.TRUNK, (0.30, 0.22, 0.15), object_id=k)
            if tree.conifer:
                top = tree.trunk_height + 3.2 * tree.crown_radius
                v, f = prism(
                    tree.position, tree.crown_radius, tree.trunk_height * 0.6, top, 8, top_radius=0.0
                )
                builder.add(v, f, Material.FOLIAGE, CONIFER_COLOUR, object_id=k)
        parking = _plan_parking(roads, clearance)
        return cls(
            seed=seed,
            roads=roads,
            static=builder.build(),
            trees=trees,
            parking=parking,
            lamps=lamps,
            bounds=(lo, hi),
            n_buildings=n_buildings,
        )

    def dynamic_mesh(self, season: str, drive_seed: int | str) -> Mesh:
        """Seasonal deciduous foliage and this drive's parked cars."""
        if season not in SEASONS:
            raise ValueError(f"unknown season {season!r}; choose one of {sorted(SEASONS)}")
        look = SEASONS[season]
        builder = MeshBuilder()
        for k, tree in enumerate(self.trees):
            if tree.conifer:
                continue
            tree_rng = rng_for(self.seed, "tree", tree.seed, season)
            r = tree.crown_radius * look.crown_scale
            centre = (*tree.position, tree.trunk_height + r * 0.8)
            v, f = blob(centre, (r, r, r * 0.85), tree_rng)
            f = f[tree_rng.random(len(f)) < look.keep_fraction]
            colours = np.asarray(look.foliage_colours)[
                tree_rng.integers(0, len(look.foliage_colours), len(f))
            ]
            colours = colours * tree_rng.uniform(0.85, 1.15, size=(len(f), 1))
            builder.add(v, f, Material.FOLIAGE, np.clip(colours, 0, 1), object_id=k)
        car_rng = rng_for(self.seed, "cars", drive_seed)
        occupied = car_rng.random(len(self.parking)) < 0.4
        for k in np.flatnonzero(occupied):
            slot = self.parking[k]
            jitter = car_rng.uniform(-1.0, 1.0)
            pos = slot.position + jitter * np.array([np.cos(slot.yaw), np.sin(slot.yaw)])
            _add_car(builder, pos, slot.yaw, CAR_COLOURS[car_rng.integers(len(CAR_COLOURS))], car_rng, k)
        return builder.build()

    def scene_mesh(self, season: str, drive_seed: int | str) -> Mesh:
        """The whole mesh for one drive: static town + that drive's foliage and cars."""
        return Mesh.concatenate([self.static, self.dynamic_mesh(season, drive_seed)])


def start_town(roads: RoadNetwork) -> tuple[np.ndarray, np.ndarray, Occupancy, MeshBuilder]:
    """The bounds of a town on ``roads`` (60 m beyond its nodes), its occupancy with the roads and
    sidewalks marked, and a mesh builder holding its ground."""
    lo, hi = roads.nodes.min(0) - 60.0, roads.nodes.max(0) + 60.0
    occupancy = Occupancy(lo, hi)
    for poly in roads.polylines:
        for p0, p1 in itertools.pairwise(poly):
            occupancy.mark_corridor(p0, p1, SIDEWALK_HALF_WIDTH + 0.5)
    builder = MeshBuilder()
    _add_ground(builder, roads, lo, hi)
    return lo, hi, occupancy, builder


def _add_ground(builder: MeshBuilder, roads: RoadNetwork, lo: np.ndarray, hi: np.ndarray) -> None:
    big_lo, big_hi = lo - 200.0, hi + 200.0
    corners = [[big_lo[0], big_lo[1]], [big_hi[0], big_lo[1]], [big_hi[0], big_hi[1]], [big_lo[0], big_hi[1]]]
    builder.add(*ground_quad(np.array(corners), -0.05), Material.GRASS, (0.28, 0.36, 0.18))
    for poly in roads.polylines:
        for p0, p1 in itertools.pairwise(poly):
            t = (p1 - p0) / np.linalg.norm(p1 - p0)
            n = left_normal(t)
            a, b = p0 - 0.4 * t, p1 + 0.4 * t
            for half, z, mat, col in (
                (SIDEWALK_HALF_WIDTH, -0.02, Material.SIDEWALK, (0.62, 0.61, 0.58)),
                (ROAD_HALF_WIDTH, 0.0, Material.ROAD, (0.20, 0.20, 0.21)),
            ):
                quad = np.array([a - half * n, b - half * n, b + half * n, a + half * n])
                builder.add(*ground_quad(quad, z), mat, col)
        pts, tan = resample_polyline(poly, 1.0)  # markings: centre dashes and parking-lane lines
        nrm = left_normal(tan)
        s = np.arange(len(pts))
        length = len(pts)
        for off, dashed in ((0.0, True), (PARKING_OFFSET - 1.2, False), (-(PARKING_OFFSET - 1.2), False)):
            for k in range(int(INTERSECTION_CLEARANCE), length - int(INTERSECTION_CLEARANCE) - 3, 3):
                if dashed and (s[k] // 3) % 3:
                    continue
                c0, c1 = pts[k] + off * nrm[k], pts[k + 3] + off * nrm[k + 3]
                w = 0.08 * nrm[k]
                builder.add(
                    *ground_quad(np.array([c0 - w, c1 - w, c1 + w, c0 + w]), 0.01),
                    Material.MARKING,
                    (0.9, 0.9, 0.85),
                )
    for node in roads.nodes:
        builder.add(
            *ground_disc(node, SIDEWALK_HALF_WIDTH * 1.1, -0.02), Material.SIDEWALK, (0.62, 0.61, 0.58)
        )
        builder.add(*ground_disc(node, ROAD_HALF_WIDTH * 1.25, 0.0), Material.ROAD, (0.20, 0.20, 0.21))


def _add_buildings(builder: MeshBuilder, roads: RoadNetwork, occupancy: Occupancy, rng) -> int:
    """Lots along both sides of every road: varied frontage, depth, setback, height, and some gaps."""
    n = 0
    for poly in roads.polylines:
        pts, tan = resample_polyline(poly, 1.0)
        for side in (1.0, -1.0):
            s = INTERSECTION_CLEARANCE * 0.5
            while s < len(pts) - 8:
                frontage = rng.uniform(8.0, 24.0)
                if rng.random() < 0.15:  # a gap: vacant lot, the fence/trees planner uses the space
                    s += rng.uniform(6.0, 18.0)
                    continue
                k = min(int(s + frontage / 2), len(pts) - 1)
                t, nrm = tan[k], left_normal(tan[k]) * side
                depth = rng.uniform(9.0, 22.0)
                setback = BUILDING_SETBACK + rng.exponential(1.5)
                yaw = float(np.arctan2(t[1], t[0]))
                for shrink_f, shrink_d in ((1.0, 1.0), (1.0, 0.6), (0.7, 0.45)):  # smaller lots if crowded
                    size = (frontage * shrink_f, max(depth * shrink_d, 7.0))
                    centre = pts[k] + nrm * (setback + size[1] / 2)
                    if occupancy.rect_free(centre, size, yaw):
                        break
                else:
                    size = None
                if size is not None:
                    frontage, depth = size
                    style_id = int(rng.integers(len(STYLES)))
                    _add_building(builder, centre, size, yaw, style_id, rng, n)
                    occupancy.mark_rect(centre, size, yaw)
                    n += 1
                    if rng.random() < 0.25:  # L-shape: a lower wing behind
                        wing = (frontage * rng.uniform(0.4, 0.7), depth * rng.uniform(0.5, 0.9))
                        wc = (
                            centre
                            + nrm * (depth / 2 + wing[1] / 2)
                            + t * (frontage - wing[0]) / 2 * rng.choice([-1, 1])
                        )
                        if occupancy.rect_free(wc, wing, yaw):
                            _add_building(builder, wc, wing, yaw, style_id, rng, n, max_floors=3)
                            occupancy.mark_rect(wc, wing, yaw)
                            n += 1
                s += frontage + rng.choice([0.0, 0.0, rng.uniform(1.0, 5.0)])
    return n


def _add_building(builder, centre, size, yaw, style_id, rng, object_id, max_floors: int | None = None):
    style = STYLES[style_id]
    lo_f, hi_f = style.floors
    floors = int(rng.integers(lo_f, hi_f + 1))
    if max_floors is not None:
        floors = min(floors, max_floors)
    height = floors * style.floor_height + rng.uniform(0.2, 1.2)
    wall = np.asarray(style.wall_colours[int(rng.integers(len(style.wall_colours)))]) * rng.uniform(
        0.93, 1.07
    )
    add_box_building(
        builder, centre, size, yaw, height, style_id, np.clip(wall, 0, 1), object_id, style.reflectivity
    )


def add_box_building(
    builder: MeshBuilder, centre, size, yaw, height, style_id: int, wall, object_id: int, reflectivity: float
) -> None:
    """A box building: the style's roof on top, facades of colour ``wall`` with ``reflectivity``."""
    v, f, tangent = box(centre, size, 0.0, height, yaw)
    roof, walls = slice(0, 4), slice(4, 12)
    builder.add(v, f[roof], Material.ROOF, STYLES[style_id].roof_colour, style=style_id, object_id=object_id)
    builder.add(
        v,
        f[walls],
        Material.FACADE,
        wall,
        style=style_id,
        object_id=object_id,
        tangent=tangent[walls],
        reflectivity=reflectivity,
    )


def add_lamp(builder: MeshBuilder, base: np.ndarray, nrm: np.ndarray, h: float, object_id: int) -> np.ndarray:
    """A street light of height ``h`` at ``base``, its arm reaching ``nrm`` * -1.6 m; returns the head."""
    builder.add(*prism(base, 0.12, 0.0, h, sides=6), Material.POLE, (0.35, 0.36, 0.38), object_id=object_id)
    head = base - nrm * 1.6
    yaw = float(np.arctan2(nrm[1], nrm[0]))
    v, f, _ = box((base + head) / 2, (1.7, 0.12), h - 0.15, h, yaw)
    builder.add(v, f, Material.POLE, (0.35, 0.36, 0.38), object_id=object_id)
    v, f, _ = box(head, (0.7, 0.35), h - 0.35, h - 0.1, yaw)
    builder.add(v, f, Material.LAMP, (0.85, 0.85, 0.75), object_id=object_id)
    return head


def _add_street_furniture(
    builder: MeshBuilder, roads: RoadNetwork, clearance: RoadClearance, rng
) -> np.ndarray:
    """Street lights, utility poles, signs near intersections, and fences along some frontages."""
    lamps = []
    for e, poly in enumerate(roads.polylines):
        pts, tan = resample_polyline(poly, 1.0)
        light_side = rng.choice([-1.0, 1.0])
        s = rng.uniform(8.0, 20.0)
        while s < len(pts) - 6:
            k = int(s)
            nrm = left_normal(tan[k]) * light_side
            base = pts[k] + nrm * FURNITURE_OFFSET
            h = rng.uniform(6.5, 8.0)
            s += rng.uniform(22.0, 40.0)
            if not clearance.clear(base - nrm * 1.6, e):  # the lamp head overhangs the road
                continue
            head = add_lamp(builder, base, nrm, h, e)
            lamps.append([head[0], head[1], h - 0.4])
        if rng.random() < 0.5:  # utility poles on the other side, irregular
            s = rng.uniform(5.0, 15.0)
            while s < len(pts) - 5:
                k = int(s)
                base = pts[k] - left_normal(tan[k]) * light_side * (FURNITURE_OFFSET + 0.6)
                s += rng.uniform(15.0, 45.0)
                if not clearance.clear(base, e):
                    continue
                builder.add(
                    *prism(base, 0.16, 0.0, rng.uniform(8.0, 10.0), sides=6),
                    Material.POLE,
                    (0.40, 0.32, 0.24),
                    object_id=e,
                )
        for end in (0, -1):  # signs near each end, right-hand side of traffic arriving there
            if rng.random() < 0.6 and len(pts) > 30:
                k = 10 if end == 0 else len(pts) - 11
                nrm = left_normal(tan[k]) * (1.0 if end == 0 else -1.0)
                base = pts[k] - nrm * FURNITURE_OFFSET
                if not clearance.clear(base, e):
                    continue
                builder.add(
                    *prism(base, 0.05, 0.0, 2.6, sides=4), Material.POLE, (0.6, 0.6, 0.62), object_id=e
                )
                yaw = float(np.arctan2(nrm[1], nrm[0]))
                v, f, _ = box(base, (0.75, 0.04), 2.0, 2.75, yaw)
                builder.add(v, f, Material.SIGN, SIGN_COLOURS[rng.integers(len(SIGN_COLOURS))], object_id=e)
        if rng.random() < 0.45:  # a fence along part of one side
            side = rng.choice([-1.0, 1.0])
            a = int(rng.uniform(10, max(11, len(pts) - 30)))
            b = min(len(pts) - 8, a + int(rng.uniform(12, 40)))
            fence_h = rng.uniform(1.0, 1.9)
            colour = (0.45, 0.33, 0.22) if rng.random() < 0.5 else (0.55, 0.57, 0.58)
            for k in range(a, b, 2):
                nrm = left_normal(tan[k]) * side
                c0 = pts[k] + nrm * (SIDEWALK_HALF_WIDTH + 0.3)
                c1 = pts[min(k + 2, len(pts) - 1)] + nrm * (SIDEWALK_HALF_WIDTH + 0.3)
                if not clearance.clear(c0, e, margin=2.0):
                    continue
                seg = c1 - c0
                yaw = float(np.arctan2(seg[1], seg[0]))
                v, f, _ = box((c0 + c1) / 2, (np.linalg.norm(seg) + 0.05, 0.06), 0.0, fence_h, yaw)
                builder.add(v, f, Material.FENCE, colour, object_id=e)
                v, f, _ = box(c0, (0.12, 0.12), 0.0, fence_h + 0.15, yaw)
                builder.add(v, f, Material.FENCE, colour, object_id=e)
    return np.asarray(lamps, dtype=np.float64).reshape(-1, 3)


def _plan_trees(roads: RoadNetwork, occupancy: Occupancy, clearance: RoadClearance, rng) -> list[Tree]:
    """Street trees on some roads' sidewalks and clumps in the empty lots behind them."""
    trees: list[Tree] = []

    def add(pos: np.ndarray, street: bool) -> None:
        conifer = bool(rng.random() < (0.1 if street else 0.35))
        radius = rng.uniform(1.6, 3.0) if street else rng.uniform(2.0, 4.0)
        if street and conifer:
            radius *= 0.6  # a cone's wide base would hang over the parking lane
        trees.append(Tree(pos, rng.uniform(2.0, 3.5), radius, conifer, int(rng.integers(1 << 30))))

    for e, poly in enumerate(roads.polylines):
        pts, tan = resample_polyline(poly, 1.0)
        for side in (-1.0, 1.0):
            if rng.random() < 0.5:
                s = rng.uniform(12.0, 20.0)
                spacing = rng.uniform(8.0, 14.0)
                while s < len(pts) - 12:
                    k = int(s)
                    spot = pts[k] + left_normal(tan[k]) * side * (FURNITURE_OFFSET + 0.4)
                    if clearance.clear(spot, e, margin=2.5):
                        add(spot, street=True)
                    s += spacing * rng.uniform(0.8, 1.2)
            s = 10.0
            while s < len(pts) - 10:  # lots left empty by the building planner get a few trees
                k = int(s)
                spot = pts[k] + left_normal(tan[k]) * side * (BUILDING_SETBACK + rng.uniform(3.0, 12.0))
                if (
                    rng.random() < 0.5
                    and occupancy.rect_free(spot, (4.0, 4.0), 0.0)
                    and clearance.clear(spot, e, 4.0)
                ):
                    add(spot, street=False)
                    occupancy.mark_rect(spot, (4.0, 4.0), 0.0)
                s += rng.uniform(5.0, 9.0)
    return trees


def _plan_parking(roads: RoadNetwork, clearance: RoadClearance) -> list[ParkingSlot]:
    """Kerb-side slots every 6 m, away from junctions and from the lanes of any other road."""
    slots = []
    for e, poly in enumerate(roads.polylines):
        pts, tan = resample_polyline(poly, 1.0)
        for side in (-1.0, 1.0):
            for k in range(int(INTERSECTION_CLEARANCE) + 2, len(pts) - int(INTERSECTION_CLEARANCE) - 2, 6):
                t = tan[k] * side
                pos = pts[k] - left_normal(t) * PARKING_OFFSET
                if clearance.distance(pos, e)[0] > PARKING_OFFSET + 3.0:
                    slots.append(ParkingSlot(pos, float(np.arctan2(t[1], t[0]))))
    return slots


def _add_car(builder: MeshBuilder, pos, yaw, colour, rng, object_id: int) -> None:
    length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
    v, f, _ = box(pos, (length, width), 0.3, rng.uniform(0.95, 1.15), yaw)
    builder.add(v, f, Material.CAR_BODY, colour, object_id=object_id)
    v, f, _ = box(pos, (length * 0.5, width * 0.9), 1.0, rng.uniform(1.4, 1.6), yaw)
    builder.add(v, f, Material.CAR_GLASS, (0.08, 0.1, 0.12), object_id=object_id)
    c, s = np.cos(yaw), np.sin(yaw)
    for dx in (-length * 0.32, length * 0.32):  # wheels: dark blocks, so the scan sees the gap under the car
        for dy in (-width / 2 + 0.15, width / 2 - 0.15):
            wc = pos + np.array([c * dx - s * dy, s * dx + c * dy])
            v, f, _ = box(wc, (0.65, 0.25), 0.0, 0.62, yaw)
            builder.add(v, f, Material.CAR_BODY, (0.05, 0.05, 0.05), object_id=object_id)


# --- the drive route ------------------------------------------------------------------------------


def plan_route(roads: RoadNetwork, length_m: float, rng: np.random.Generator) -> np.ndarray:
    """A drive along the roads of at least ``length_m``: a walk preferring roads not yet driven and
    avoiding U-turns and sharp turns, with corners rounded. Returns the centre-line polyline (1 m steps)."""
    degree = np.array([len(roads.neighbours(i)) for i in range(len(roads.nodes))])
    centre = roads.nodes.mean(0)
    candidates = np.flatnonzero(degree >= 3)
    start = int(candidates[np.argmin(np.linalg.norm(roads.nodes[candidates] - centre, axis=1))])
    driven: dict[int, int] = {}
    node, heading, pieces, total = start, None, [], 0.0
    while total < length_m + 40.0:
        options = []
        for e, other in roads.neighbours(node):
            path = roads.edge_path(e, node)
            d0 = path[1] - path[0]
            d0 = d0 / np.linalg.norm(d0)
            turn = 1.0 if heading is None else float(heading @ d0)  # 1 straight, -1 U-turn
            score = (
                -3.0 * driven.get(e, 0) + 0.6 * turn + rng.uniform(0, 1.0) - (10.0 if turn < -0.3 else 0.0)
            )
            score -= 4.0 if degree[other] == 1 else 0.0  # dead ends force a U-turn
            options.append((score, e, other, path))
        _, e, other, path = max(options, key=lambda o: o[0])
        driven[e] = driven.get(e, 0) + 1
        pieces.append(path if not pieces else path[1:])
        total += polyline_length(path)
        end_dir = path[-1] - path[-2]
        heading, node = end_dir / np.linalg.norm(end_dir), other
    route, _ = resample_polyline(np.concatenate(pieces), 1.0)
    return smooth_polyline(route, window=21)


def smooth_polyline(p: np.ndarray, window: int) -> np.ndarray:
    """Moving-average smoothing that keeps both ends (rounds corners into drivable arcs)."""
    pad = window // 2
    padded = np.concatenate([np.repeat(p[:1], pad, 0), p, np.repeat(p[-1:], pad, 0)])
    kernel = np.ones(window) / window
    return np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=1)
