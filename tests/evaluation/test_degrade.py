"""Sensor degradations (sensordata/degrade.py) on a real SynthTown frame, the spec parser, and
`prfusion degrade`: each test checks what its degradation did (beams, range, sector, exposure, …)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prfusion_cli import main as prfusion
from sensordata import degrade as dg
from sensordata.readers.synthtown import read_synthtown
from synth.generate import generate

SEED = 0


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    out = tmp_path_factory.mktemp("degrade") / "town31"
    generate(31, out, frames=3, conditions=("sun",), workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def frame(town):
    return read_synthtown(town).run("q_sun")[1]


def _ranges(points):
    return np.linalg.norm(points[:, :3].astype(np.float64), axis=1)


def _rows(points):
    return {tuple(row) for row in np.asarray(points, np.float32).tolist()}


def test_the_clean_scan_has_32_rings(frame):
    assert len(np.unique(dg.ring_ids(frame.points))) == 32


@pytest.mark.parametrize("beams", [16, 8])
def test_lidar_beams_keeps_whole_rings(frame, beams):
    rings = dg.ring_ids(frame.points)
    out = dg.parse_spec(f"lidar-beams={beams}").points(frame.points, SEED, "q_sun", 1)
    kept_rings = np.unique(dg.ring_ids(out))
    assert len(kept_rings) == beams
    step = 32 // beams
    expected = frame.points[rings % step == 0]  # every step-th ring, each ring kept whole
    assert len(out) == len(expected) and _rows(out) == _rows(expected)
    spread = np.ptp(dg.elevation_deg(out))
    assert spread == pytest.approx(np.ptp(dg.elevation_deg(expected)))


def test_lidar_range_drops_far_returns_only(frame):
    out = dg.parse_spec("lidar-range=30").points(frame.points, SEED, "q_sun", 1)
    assert _ranges(frame.points).max() > 30 and _ranges(out).max() <= 30
    assert len(out) == int((_ranges(frame.points) <= 30).sum()) > 0


def test_lidar_sector_empties_a_sector_of_that_width(frame):
    out = dg.occlude_sector(frame.points, 90.0, centre_deg=90.0)  # the left side
    az = dg.azimuth_deg(out)
    assert not ((az > 45.0) & (az < 135.0)).any()
    before = dg.azimuth_deg(frame.points)
    clearly_outside = int(((before < 44.9) | (before > 135.1)).sum())  # beams exactly on the edge may go
    assert clearly_outside <= len(out) <= int(((before <= 45.0) | (before >= 135.0)).sum())
    via_spec = dg.parse_spec("lidar-sector=90").points(frame.points, SEED, "q_sun", 1)
    gaps = np.diff(np.sort(np.r_[dg.azimuth_deg(via_spec), dg.azimuth_deg(via_spec).min() + 360.0]))
    assert gaps.max() >= 90.0 and len(via_spec) < 0.85 * len(frame.points)


def test_lidar_drop_drops_that_fraction_of_points(frame):
    out = dg.parse_spec("lidar-drop=0.75").points(frame.points, SEED, "q_sun", 1)
    assert len(out) == len(frame.points) - round(0.75 * len(frame.points))
    assert _rows(out) <= _rows(frame.points)


def test_lidar_noise_moves_points_along_their_beams(frame):
    out = dg.parse_spec("lidar-noise=0.2").points(frame.points, SEED, "q_sun", 1)
    assert len(out) == len(frame.points)
    error = _ranges(out) - _ranges(frame.points)
    assert np.std(error) == pytest.approx(0.2, rel=0.1) and abs(np.mean(error)) < 0.02
    np.testing.assert_allclose(dg.elevation_deg(out), dg.elevation_deg(frame.points), atol=1e-3)
    np.testing.assert_array_equal(out[:, 3], frame.points[:, 3])


@pytest.mark.parametrize("factor", [0.4, 2.5])
def test_cam_exposure_scales_brightness(frame, factor):
    out = dg.parse_spec(f"cam-exposure={factor}").image(frame.image, SEED, "q_sun", 1)
    expected = np.clip(frame.image.astype(np.float64) * factor, 0, 255)
    assert np.abs(out.astype(np.float64) - expected).max() <= 0.5 + 1e-9
    if factor < 1:
        assert out.mean() == pytest.approx(frame.image.mean() * factor, rel=0.01)
    else:
        assert (out == 255).mean() > (frame.image == 255).mean() + 0.2  # over-exposed: burnt out


def test_cam_blur_smears_horizontally(frame):
    out = dg.parse_spec("cam-blur=9").image(frame.image, SEED, "q_sun", 1)

    def horizontal(img):
        return np.abs(np.diff(img.astype(np.float64), axis=1)).mean()

    assert out.shape == frame.image.shape and horizontal(out) < 0.5 * horizontal(frame.image)
    assert out.mean() == pytest.approx(frame.image.mean(), rel=0.02)  # blur moves light, adds none


def test_cam_occlude_covers_that_fraction(frame):
    out = dg.parse_spec("cam-occlude=0.3").image(frame.image, SEED, "q_sun", 1)
    h, w = frame.image.shape[:2]
    changed = (out != frame.image).any(axis=2)
    mask = dg.occlusion_mask((h, w), 0.3, dg.frame_rng(SEED, "q_sun", 1, "cam-occlude"))
    assert mask.sum() == round(0.3 * h * w)
    assert (out[mask] == dg.DIRT_COLOUR).all() and not changed[~mask].any()


def test_cam_jpeg_lower_quality_loses_more(frame):
    def error(quality):
        out = dg.parse_spec(f"cam-jpeg={quality}").image(frame.image, SEED, "q_sun", 1)
        assert out.shape == frame.image.shape and out.dtype == np.uint8
        return np.abs(out.astype(np.float64) - frame.image).mean()

    assert 0 < error(90) < error(10)


def test_missing_sensors(frame):
    assert dg.parse_spec("no-lidar").points(frame.points, SEED, "q", 0).shape == (0, 4)
    black = dg.parse_spec("no-camera").image(frame.image, SEED, "q", 0)
    assert black.shape == frame.image.shape and not black.any()


def test_same_seed_same_frame_other_seed_other_frame(frame):
    spec = dg.parse_spec("lidar-drop=0.5,lidar-sector=60,cam-occlude=0.2")
    a = spec.points(frame.points, 1, "q_sun", 1), spec.image(frame.image, 1, "q_sun", 1)
    b = spec.points(frame.points, 1, "q_sun", 1), spec.image(frame.image, 1, "q_sun", 1)
    c = spec.points(frame.points, 2, "q_sun", 1), spec.image(frame.image, 2, "q_sun", 1)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    assert a[0].tobytes() != c[0].tobytes() and a[1].tobytes() != c[1].tobytes()


def test_spec_parser():
    spec = dg.parse_spec(" cam-jpeg=20 , lidar-beams=16,no-camera")
    assert spec.text == "lidar-beams=16,cam-jpeg=20,no-camera"  # canonical: the order of KEYS
    assert spec.touches_lidar and spec.touches_camera and not dg.parse_spec("") and not dg.parse_spec("clean")
    with pytest.raises(dg.DegradeSpecError, match=r"'lidar-bems'.*valid keys: lidar-beams=…"):
        dg.parse_spec("lidar-bems=16")
    for bad, message in [
        ("lidar-beams=16,lidar-beams=8", "given twice"),
        ("lidar-range", "needs a value"),
        ("no-lidar=1", "takes no value"),
        ("lidar-drop=1.5", "out of range"),
        ("cam-jpeg=high", "not a number"),
    ]:
        with pytest.raises(dg.DegradeSpecError, match=message):
            dg.parse_spec(bad)


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_prfusion_degrade_writes_a_byte_identical_degraded_copy(town, tmp_path, capsys):
    spec = "lidar-beams=8,lidar-drop=0.3,cam-occlude=0.2,cam-jpeg=30"
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        argv = [
            "degrade",
            "--dataset",
            str(town),
            "--out",
            str(tmp_path / name),
            "--spec",
            spec,
            "--seed",
            seed,
        ]
        assert prfusion(argv) == 0
    assert "3 query frames" in capsys.readouterr().out
    a, b, c = (_files(tmp_path / n) for n in "abc")
    assert a == b and a != c
    manifest = json.loads(a["manifest.json"])
    assert manifest["degrade"] == {"spec": spec, "seed": 7, "roles": ["query"]}
    clean, degraded = read_synthtown(town), read_synthtown(tmp_path / "a")
    np.testing.assert_array_equal(degraded.run("db_sun")[2].points, clean.run("db_sun")[2].points)
    np.testing.assert_array_equal(degraded.run("db_sun")[2].image, clean.run("db_sun")[2].image)
    query = degraded.run("q_sun")[2]
    assert len(np.unique(dg.ring_ids(query.points))) == 8
    dirt = (np.abs(query.image.astype(int) - dg.DIRT_COLOUR) <= 12).all(axis=2)  # through JPEG at 30
    assert 0.15 < dirt.mean() < 0.3


def test_prfusion_degrade_rejects_an_unknown_key(town, tmp_path, capsys):
    argv = ["degrade", "--dataset", str(town), "--out", str(tmp_path / "x"), "--spec", "lidar-fog=1"]
    assert prfusion(argv) == 2
    assert "unknown degradation key 'lidar-fog'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(("spec", "sent"), [("no-lidar", (True, False)), ("no-camera", (False, True))])
def test_eval_sends_a_missing_sensor_as_a_one_sensor_query(town, spec, sent):
    """`prfusion eval --degrade no-lidar` queries with the image part alone (and no-camera with the
    points alone), which the API answers as a one-sensor query, instead of an empty scan it refuses."""
    from evaluation.harness import _payload

    missing = dg.parse_spec(spec).missing_sensors
    assert missing == {spec.removeprefix("no-")}
    payload = _payload(read_synthtown(town).run("q_sun"), 1, None, missing)
    assert (payload.image is not None, payload.points is not None) == sent
    assert dg.parse_spec("lidar-beams=8").missing_sensors == frozenset()
