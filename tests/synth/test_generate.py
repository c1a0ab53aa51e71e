"""End to end: `prfusion synth` output layout, determinism, and the benchmark's acceptance properties."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prfusion_cli import main as prfusion
from sensordata.frame import CONDITIONS
from sensordata.geometry import pose_distance
from sensordata.readers.synthtown import read_synthtown
from synth.generate import SynthTown, generate, synthtown_dataset
from synth.rig import SYNTHTOWN_CALIBRATION
from synth.runs import MAX_LATERAL_OFFSET_M

FRAMES = 5


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthtown") / "town21"
    generate(21, out, frames=FRAMES, conditions=CONDITIONS, workers=1, progress=False)
    return out


def _all_files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_manifest(dataset_dir):
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    assert manifest["town_seed"] == 21 and manifest["positive_threshold_m"] == 25
    runs = manifest["runs"]
    assert [(r["name"], r["role"], r["condition"]) for r in runs] == [("db_sun", "database", "sun")] + [
        (f"q_{c}", "query", c) for c in CONDITIONS
    ]
    calib = json.loads((dataset_dir / "calib.json").read_text())
    assert calib == json.loads(json.dumps(SYNTHTOWN_CALIBRATION.to_dict()))
    for run in runs:
        run_dir = dataset_dir / run["name"]
        lines = (run_dir / "poses.csv").read_text().splitlines()
        assert lines[0] == "frame,x,y,z,yaw,timestamp" and len(lines) == FRAMES + 1
        assert sorted(p.name for p in (run_dir / "images").iterdir()) == [
            f"{i:06d}.png" for i in range(FRAMES)
        ]
        assert sorted(p.name for p in (run_dir / "points").iterdir()) == [
            f"{i:06d}.bin" for i in range(FRAMES)
        ]
    ds = read_synthtown(dataset_dir)
    frame = ds.run("q_night")[2]
    assert frame.image.shape == (240, 320, 3) and frame.image.dtype == np.uint8
    assert frame.points.dtype == np.float32 and frame.points.shape[1] == 4 and len(frame.points) > 5000
    assert np.isfinite(frame.points).all()
    assert np.linalg.norm(frame.points[:, :3], axis=1).max() <= 100.5  # ~100 m range


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kwargs = dict(frames=2, conditions=("sun", "snow"), progress=False)
    generate(5, tmp_path / "a", workers=2, **kwargs)  # two render processes
    generate(5, tmp_path / "b", workers=1, **kwargs)  # in-process: the worker count must not matter
    generate(6, tmp_path / "c", workers=1, **kwargs)
    a, b, c = (_all_files(tmp_path / x) for x in "abc")
    assert a.keys() == b.keys() and len(a) == 2 + 3 * (1 + 2 * 2)
    for name in a:
        assert a[name] == b[name], f"{name} differs between two renders of seed 5"
    assert a["db_sun/images/000000.png"] != c["db_sun/images/000000.png"]
    assert a["db_sun/points/000001.bin"] != c["db_sun/points/000001.bin"]


def test_rerender_into_the_same_directory_drops_stale_frames(tmp_path):
    generate(5, tmp_path, frames=3, conditions=("sun",), workers=1, progress=False)
    generate(5, tmp_path, frames=2, conditions=("sun",), workers=1, progress=False)
    assert len(list((tmp_path / "q_sun" / "images").iterdir())) == 2


def test_in_memory_dataset_matches_disk(dataset_dir):
    disk = read_synthtown(dataset_dir).run("q_rain")[1]
    memory = synthtown_dataset(21, FRAMES, CONDITIONS).run("q_rain")[1]
    np.testing.assert_array_equal(disk.points, memory.points)
    np.testing.assert_array_equal(disk.image, memory.image)
    assert (disk.x, disk.yaw) == pytest.approx((memory.x, memory.yaw), abs=1e-5)


def test_night_dark_rain_snow_fewer_returns(dataset_dir):
    ds = read_synthtown(dataset_dir)

    def mean_brightness(run):
        return np.mean([f.image.mean() for f in ds.run(run)])

    def mean_returns(run):
        return np.mean([len(f.points) for f in ds.run(run)])

    assert mean_brightness("q_night") < 0.5 * mean_brightness("q_sun")
    assert mean_returns("q_rain") < 0.95 * mean_returns("q_sun")
    assert mean_returns("q_snow") < 0.95 * mean_returns("q_sun")


def test_queries_revisit_database_places_from_other_positions():
    synth = SynthTown.plan(21, frames=60)
    db = synth.runs[0]
    assert db.role == "database" and db.condition.name == "sun" and db.condition.season == "summer"
    spacing = np.linalg.norm(np.diff(db.poses[:, :2], axis=0), axis=1)
    assert 2.0 < spacing.mean() < 3.0
    for q in synth.runs[1:]:
        d = pose_distance(q.poses[:, None], db.poses[None])
        nearest = d.min(axis=1)
        assert nearest.max() < 25.0, q.name
        assert nearest.min() > 0.05  # never exactly on a database position
        assert np.abs(q.lateral_offsets).max() <= MAX_LATERAL_OFFSET_M + 1e-9
        assert np.ptp(q.lateral_offsets) > 1.0  # it really changes lanes
        assert 1.0 < np.degrees(np.std(q.heading_noise)) < 8.0
        assert q.condition.season != "summer"  # season change against the database
    seasons = {q.condition.season for q in synth.runs[1:]}
    assert len(seasons) >= 2


def test_cli_writes_dataset_and_prints_summary(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = prfusion(
        [
            "synth",
            "--seed",
            "3",
            "--out",
            str(out),
            "--frames",
            "2",
            "--conditions",
            "night",
            "--quiet",
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    summary = capsys.readouterr().out
    assert "4 frames" in summary and "frames/s" in summary
    assert [r.name for r in read_synthtown(out).runs] == ["db_sun", "q_night"]


def test_cli_rejects_unknown_condition(tmp_path):
    with pytest.raises(SystemExit):
        prfusion(["synth", "--seed", "3", "--out", str(tmp_path), "--conditions", "fog"])


def test_plan_rejects_bad_requests():
    with pytest.raises(ValueError, match="unknown condition"):
        SynthTown.plan(1, frames=3, conditions=("sun", "hail"))
    with pytest.raises(ValueError, match="repeat"):
        SynthTown.plan(1, frames=3, conditions=("sun", "sun"))
    with pytest.raises(ValueError, match="at least 1"):
        SynthTown.plan(1, frames=0)


def test_shipped_rig_file_is_the_generator_rig():
    """sensordata/rig_files/synthtown.json (the service's default rig) is exactly the rig SynthTown renders
    with: a regenerated file (sensordata.rigs.write_calibration) must be committed with a rig change."""
    from sensordata.rigs import SYNTHTOWN_CALIBRATION as SHIPPED

    assert SHIPPED.intrinsics == SYNTHTOWN_CALIBRATION.intrinsics
    assert np.array_equal(SHIPPED.T_cam_lidar, SYNTHTOWN_CALIBRATION.T_cam_lidar)
