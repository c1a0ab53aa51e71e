"""The hard SynthTown tier (`prfusion synth --hard`, issue 19): a town where neither sensor alone can tell
places apart, while the two together still can.

- Geometry repeats: a regular grid of identical square blocks (straight roads, four-way junctions), and
  every street face the route drives is built from one of ``GEOMETRY_TEMPLATES`` lot plans (footprints,
  setbacks, heights, street lights at the same offsets); one plan leaves a side open (a long open
  stretch). Façade reflectivity is the same for every style, so the LiDAR's intensity cannot read the
  façade either. No trees, poles, signs or fences: they would make places unique to the LiDAR.
- Appearance repeats: every face wears one of ``APPEARANCE_TEMPLATES`` façade sequences (style, wall
  colour per lot).
- The k-th face along the route gets geometry k mod G and appearance (k div G) mod A, so on the route
  every geometry and every appearance comes back, but a (geometry, appearance) pair does not until
  G·A faces have passed: the combination names the place.

Faces the route does not drive stay open (grass), so what is seen down a side street is the same at
every junction. Parked cars still change from drive to drive, as in the normal tier.
"""

from __future__ import annotations

import numpy as np

from synth.mesh import MeshBuilder
from synth.town import (
    BUILDING_SETBACK,
    FURNITURE_OFFSET,
    STYLES,
    RoadClearance,
    RoadNetwork,
    Town,
    _plan_parking,
    add_box_building,
    add_lamp,
    left_normal,
    plan_route,
    rng_for,
    start_town,
)

BLOCK_M = 90.0  # road spacing of the regular grid
GEOMETRY_TEMPLATES = 2
APPEARANCE_TEMPLATES = 3
LOT_START_M, LOT_END_M = 16.0, BLOCK_M - 16.0  # lots keep clear of the junctions
HARD_REFLECTIVITY = 0.5  # one value for every façade style: the LiDAR cannot see the style
LAMP_SPACING_M = 30.0


def regular_network(grid: int) -> RoadNetwork:
    """``grid``×``grid`` nodes ``BLOCK_M`` apart, every neighbour connected by a straight road."""
    nodes = np.array([[i * BLOCK_M, j * BLOCK_M] for j in range(grid) for i in range(grid)], dtype=np.float64)
    edges = [(j * grid + i, j * grid + i + 1) for j in range(grid) for i in range(grid - 1)]
    edges += [(j * grid + i, (j + 1) * grid + i) for j in range(grid - 1) for i in range(grid)]
    t = np.linspace(0.0, 1.0, int(BLOCK_M / 4.0) + 1)[:, None]
    polylines = [(1 - t) * nodes[a] + t * nodes[b] for a, b in edges]
    return RoadNetwork(nodes=nodes, edges=edges, polylines=polylines)


def route_faces(roads: RoadNetwork, route: np.ndarray) -> list[tuple[int, bool]]:
    """The edges the route drives, in driving order, each with whether it is driven from node b to a."""
    seg_dir = np.gradient(route, axis=0)
    faces: list[tuple[float, int, bool]] = []
    for e, (a, b) in enumerate(roads.edges):
        mid = (roads.nodes[a] + roads.nodes[b]) / 2
        d = np.linalg.norm(route - mid, axis=1)
        near = np.flatnonzero(d < 2.0)
        if len(near) == 0:
            continue
        k = int(near[0])  # first pass only: a face driven twice keeps its first template
        along = roads.nodes[b] - roads.nodes[a]
        faces.append((k, e, bool(seg_dir[k] @ along < 0)))
    return [(e, reverse) for _, e, reverse in sorted(faces)]


def geometry_template(seed: int, g: int) -> dict[float, list[dict]]:
    """Lots of one face plan, per side (+1 left, -1 right of the driving direction): offset along the face,
    frontage, depth, setback, height; plus street-light offsets. Plan 1 leaves the right side open."""
    rng = rng_for(seed, "hard-geometry", g)
    sides: dict[float, list[dict]] = {}
    for side in (1.0, -1.0):
        lots: list[dict] = []
        if not (g % 2 == 1 and side < 0):
            s = LOT_START_M
            while True:
                frontage = float(rng.uniform(8.0, 20.0))
                if s + frontage > LOT_END_M:
                    break
                if rng.random() < 0.2:  # a gap between buildings
                    s += float(rng.uniform(4.0, 10.0))
                    continue
                lots.append(
                    {
                        "s": s + frontage / 2,
                        "frontage": frontage,
                        "depth": float(rng.uniform(8.0, 13.0)),
                        "setback": BUILDING_SETBACK + float(rng.uniform(0.0, 2.5)),
                        "height": float(rng.integers(2, 7) * 3.0 + rng.uniform(0.2, 1.2)),
                    }
                )
                s += frontage + float(rng.choice([0.0, 0.0, rng.uniform(1.0, 4.0)]))
        sides[side] = lots
    sides[0.0] = [{"s": float(s)} for s in np.arange(rng.uniform(8.0, 20.0), BLOCK_M - 6.0, LAMP_SPACING_M)]
    return sides


def appearance_template(seed: int, a: int) -> dict[float, list[tuple[float, int, np.ndarray]]]:
    """Façade look by position along a face, per side: (start offset, style id, wall colour) segments.

    By position, not by lot: two faces with the same look show the same colours at the same offsets
    whatever buildings stand there, so the camera sees a repeated façade wherever the look repeats.
    """
    rng = rng_for(seed, "hard-appearance", a)
    sides: dict[float, list[tuple[float, int, np.ndarray]]] = {}
    for side in (1.0, -1.0):
        segments, s = [], 0.0
        while s < BLOCK_M:
            style_id = int(rng.integers(len(STYLES)))
            style = STYLES[style_id]
            wall = np.asarray(style.wall_colours[int(rng.integers(len(style.wall_colours)))])
            segments.append((s, style_id, np.clip(wall * rng.uniform(0.93, 1.07), 0, 1)))
            s += float(rng.uniform(12.0, 25.0))
        sides[side] = segments
    return sides


def look_at(segments: list[tuple[float, int, np.ndarray]], s: float) -> tuple[int, np.ndarray]:
    """The (style id, wall colour) of the segment that holds offset ``s``."""
    current = segments[0]
    for segment in segments:
        if segment[0] <= s:
            current = segment
    return current[1], current[2]


def _add_hard_building(builder: MeshBuilder, centre, size, yaw, height, style_id, wall, object_id) -> None:
    add_box_building(builder, centre, size, yaw, height, style_id, wall, object_id, HARD_REFLECTIVITY)


def _add_lamp(builder: MeshBuilder, base: np.ndarray, nrm: np.ndarray, object_id: int) -> list[float]:
    h = 7.0
    head = add_lamp(builder, base, nrm, h, object_id)
    return [float(head[0]), float(head[1]), h - 0.4]


def hard_town(seed: int, grid: int, route_length_m: float) -> Town:
    """The hard-tier town for ``seed`` whose route (``plan_route`` with the seed's route generator, as
    `SynthTown.plan` draws it) is ``route_length_m`` long."""
    roads = regular_network(grid)
    route = plan_route(roads, route_length_m, rng_for(seed, "route"))
    lo, hi, occupancy, builder = start_town(roads)
    geometries = [geometry_template(seed, g) for g in range(GEOMETRY_TEMPLATES)]
    looks = [appearance_template(seed, a) for a in range(APPEARANCE_TEMPLATES)]
    n_buildings, lamps = 0, []
    for k, (e, reverse) in enumerate(route_faces(roads, route)):
        plan = geometries[k % GEOMETRY_TEMPLATES]
        look = looks[(k // GEOMETRY_TEMPLATES) % APPEARANCE_TEMPLATES]
        a, b = roads.edges[e]
        start, end = (roads.nodes[b], roads.nodes[a]) if reverse else (roads.nodes[a], roads.nodes[b])
        t = (end - start) / np.linalg.norm(end - start)
        yaw = float(np.arctan2(t[1], t[0]))
        for side in (1.0, -1.0):
            nrm = left_normal(t) * side
            for spec in plan[side]:
                size = (spec["frontage"], spec["depth"])
                centre = start + t * spec["s"] + nrm * (spec["setback"] + spec["depth"] / 2)
                style_id, wall = look_at(look[side], spec["s"])
                if not occupancy.rect_free(centre, size, yaw):  # the inside corner of a turn
                    continue
                _add_hard_building(builder, centre, size, yaw, spec["height"], style_id, wall, n_buildings)
                occupancy.mark_rect(centre, size, yaw)
                n_buildings += 1
        nrm = left_normal(t)  # street lights on the left, where the right-hand lane does not pass under
        for spec in plan[0.0]:
            lamps.append(_add_lamp(builder, start + t * spec["s"] + nrm * FURNITURE_OFFSET, nrm, e))
    clearance = RoadClearance(roads)
    return Town(
        seed=seed,
        roads=roads,
        static=builder.build(),
        trees=[],
        parking=_plan_parking(roads, clearance),
        lamps=np.asarray(lamps, dtype=np.float64).reshape(-1, 3),
        bounds=(lo, hi),
        n_buildings=n_buildings,
    )
