"""The SynthTown reader against files written by the layout writers (and by hand)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sensordata.frame import Dataset, Run
from sensordata.readers.synthtown import SynthTownFormatError, read_synthtown
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from sensordata.synthtown_layout import write_calib, write_frame, write_manifest, write_poses
from synth.generate import write_dataset


def _arrays(i: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(i)
    image = rng.integers(0, 256, size=(24, 32, 3), dtype=np.uint8)
    image[0, 0] = (255, 0, 0)  # pure red top-left pixel: catches an RGB/BGR swap
    points = rng.normal(size=(50 + i, 4)).astype(np.float32)
    return image, points


def _write_tiny(root, n=3):
    write_calib(root, SYNTHTOWN_CALIBRATION)
    for name in ("db_sun", "q_night"):
        run_dir = root / name
        for i in range(n):
            write_frame(run_dir, i, *_arrays(i))
        poses = np.array([[i * 2.5, -i, 0.0, 0.1 * i] for i in range(n)])
        write_poses(run_dir, poses, np.arange(n) * 0.5)
    write_manifest(
        root,
        11,
        [
            {"name": "db_sun", "condition": "sun", "role": "database"},
            {"name": "q_night", "condition": "night", "role": "query"},
        ],
    )


def test_reads_back_exact_arrays_poses_and_roles(tmp_path):
    root = tmp_path / "town11"
    _write_tiny(root)
    ds = read_synthtown(root)
    assert ds.name == "town11"
    assert ds.meta["town_seed"] == 11
    assert ds.positive_threshold_m == 25.0
    assert [r.name for r in ds.database_runs] == ["db_sun"]
    assert [r.condition for r in ds.query_runs] == ["night"]
    run = ds.run("q_night")
    assert len(run) == 3
    frame = run[2]
    image, points = _arrays(2)
    assert frame.image.dtype == np.uint8 and tuple(frame.image[0, 0]) == (255, 0, 0)
    np.testing.assert_array_equal(frame.image, image)
    np.testing.assert_array_equal(frame.points, points)
    assert (frame.x, frame.y, frame.yaw, frame.timestamp) == pytest.approx((5.0, -2.0, 0.2, 1.0))
    assert frame.condition == "night" and frame.run == "q_night" and frame.index == 2
    np.testing.assert_allclose(frame.calib.T_cam_lidar, SYNTHTOWN_CALIBRATION.T_cam_lidar)
    assert frame.calib.intrinsics == SYNTHTOWN_CALIBRATION.intrinsics


def test_loading_is_lazy(tmp_path):
    root = tmp_path / "lazy"
    _write_tiny(root)
    (root / "db_sun" / "points" / "000001.bin").unlink()
    ds = read_synthtown(root)  # opening does not touch frame files
    assert ds.run("db_sun")[0].points.shape[1] == 4
    with pytest.raises(FileNotFoundError, match=r"000001\.bin"):
        ds.run("db_sun")[1]


def test_manifest_is_design_layout(tmp_path):
    root = tmp_path / "d"
    _write_tiny(root)
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["positive_threshold_m"] == 25
    assert manifest["runs"][0] == {"name": "db_sun", "condition": "sun", "role": "database"}
    calib = json.loads((root / "calib.json").read_text())
    assert set(calib["intrinsics"]) == {"fx", "fy", "cx", "cy", "width", "height"}
    assert np.array(calib["T_cam_lidar"]).shape == (4, 4)
    header = (root / "db_sun" / "poses.csv").read_text().splitlines()[0]
    assert header == "frame,x,y,z,yaw,timestamp"


def test_write_dataset_round_trip(tmp_path):
    frames = {i: _arrays(i) for i in range(2)}
    run = Run(
        name="db",
        condition="sun",
        role="database",
        poses=np.array([[1.0, 2.0, 0.0, 0.5], [3.0, 4.0, 0.0, -0.5]]),
        timestamps=np.array([0.0, 1.0]),
        loader=lambda i: frames[i],
        calib=SYNTHTOWN_CALIBRATION,
    )
    ds = Dataset(name="x", runs=[run], calib=SYNTHTOWN_CALIBRATION, meta={"town_seed": 5})
    out = write_dataset(tmp_path / "copy", ds)
    back = read_synthtown(out)
    assert back.meta["town_seed"] == 5
    again = read_synthtown(write_dataset(tmp_path / "copy2", back))  # a read dataset writes back as is
    assert [r.name for r in again.runs] == ["db"] and again.meta["runs"][0]["frames"] == 2
    np.testing.assert_array_equal(back.run("db")[1].points, frames[1][1])
    np.testing.assert_allclose(back.run("db").poses, run.poses)


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(SynthTownFormatError, match=r"manifest\.json is missing"):
        read_synthtown(tmp_path)
    root = tmp_path / "bad"
    _write_tiny(root)
    (root / "q_night" / "poses.csv").write_text("frame,x,y\n0,1,2\n")
    with pytest.raises(SynthTownFormatError, match="header"):
        read_synthtown(root)
    (root / "q_night" / "poses.csv").unlink()
    with pytest.raises(SynthTownFormatError, match=r"poses\.csv"):
        read_synthtown(root)
