"""The hard SynthTown tier (`prfusion synth --hard`): geometry and façades repeat along the route, their
combination does not, and the LiDAR cannot read the façade style from intensity."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prfusion_cli import main as prfusion
from sensordata.readers.synthtown import read_synthtown
from synth.generate import SynthTown
from synth.hard import APPEARANCE_TEMPLATES, BLOCK_M, GEOMETRY_TEMPLATES, HARD_REFLECTIVITY, route_faces
from synth.mesh import Material


@pytest.fixture(scope="module")
def plan():
    return SynthTown.plan(3001, frames=120, conditions=("sun",), hard=True)


def _face_frame(plan, e, reverse):
    a, b = plan.town.roads.edges[e]
    start, end = plan.town.roads.nodes[b if reverse else a], plan.town.roads.nodes[a if reverse else b]
    t = (end - start) / np.linalg.norm(end - start)
    return start, t


def _buildings_on_face(plan, e, reverse):
    """Footprint corners of the façades along one face, in face coordinates (along, left), rounded."""
    mesh = plan.town.static
    start, t = _face_frame(plan, e, reverse)
    left = np.array([-t[1], t[0]])
    facade = mesh.material == Material.FACADE
    corners = mesh.vertices[mesh.triangles[facade]].reshape(-1, 3)
    rel = corners[:, :2] - start
    along, across = rel @ t, rel @ left
    near = (along > 0) & (along < BLOCK_M) & (np.abs(across) < 27)  # this face's lots reach 26.5 m
    return {
        (round(float(u), 1), round(float(v), 1), round(float(z), 1))
        for u, v, z in zip(along[near], across[near], corners[near, 2], strict=True)
    }


def test_regular_blocks_and_no_unique_clutter(plan):
    roads = plan.town.roads
    lengths = {round(float(np.linalg.norm(roads.nodes[a] - roads.nodes[b])), 3) for a, b in roads.edges}
    assert lengths == {BLOCK_M}
    mesh = plan.town.static
    assert plan.town.trees == [] and not (mesh.material == Material.FOLIAGE).any()
    assert np.unique(mesh.reflectivity[mesh.material == Material.FACADE]).tolist() == [
        pytest.approx(HARD_REFLECTIVITY)
    ]


def test_geometry_repeats_appearance_repeats_the_pair_does_not(plan):
    faces = route_faces(plan.town.roads, plan.route.points)
    assert len(faces) >= GEOMETRY_TEMPLATES * 2
    pairs = [
        (k % GEOMETRY_TEMPLATES, (k // GEOMETRY_TEMPLATES) % APPEARANCE_TEMPLATES) for k in range(len(faces))
    ]
    assert len(set(pairs[: GEOMETRY_TEMPLATES * APPEARANCE_TEMPLATES])) == min(
        len(faces), GEOMETRY_TEMPLATES * APPEARANCE_TEMPLATES
    )
    first, twin = _buildings_on_face(plan, *faces[0]), _buildings_on_face(plan, *faces[GEOMETRY_TEMPLATES])
    assert first and first == twin  # the same footprints and heights, metre for metre
    assert first != _buildings_on_face(plan, *faces[1])  # the other lot plan
    mesh = plan.town.static

    def looks(face):
        start, t = _face_frame(plan, *face)
        facade = np.flatnonzero(mesh.material == Material.FACADE)
        centre = mesh.vertices[mesh.triangles[facade]].mean(axis=1)[:, :2] - start
        on = facade[
            ((centre @ t) > 0) & ((centre @ t) < BLOCK_M) & (np.abs(centre @ np.array([-t[1], t[0]])) < 27)
        ]
        return {tuple(np.round(c, 3)) for c in mesh.albedo[on]}

    assert looks(faces[0]) != looks(faces[GEOMETRY_TEMPLATES])  # same geometry, another façade look


def test_cli_writes_a_hard_town(tmp_path, capsys):
    out = tmp_path / "hard"
    argv = ["synth", "--hard", "--seed", "3001", "--out", str(out), "--frames", "2", "--conditions", "sun"]
    assert prfusion([*argv, "--quiet", "--workers", "1"]) == 0
    assert "synthtown hard seed 3001: 4 frames" in capsys.readouterr().out
    assert json.loads((out / "manifest.json").read_text())["tier"] == "hard"
    frame = read_synthtown(out).run("q_sun")[1]
    assert frame.image.shape == (240, 320, 3) and len(frame.points) > 1000
