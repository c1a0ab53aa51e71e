"""The default rig is a setting (PRFUSION_RIG / --rig: a calib.json file), shipped as the SynthTown rig."""

from __future__ import annotations

import argparse
import json

import numpy as np

from client import PRFusionClient
from sensordata.rigs import SYNTHTOWN_CALIBRATION, SYNTHTOWN_RIG_FILE
from service.app import create_app
from service.cli import main as serve_main
from service.settings import Settings
from tests.helpers.frames import encoded_frame
from tests.helpers.service import TOKENS, LiveServer, make_settings


def test_the_shipped_default_is_the_synthtown_rig_file():
    assert Settings().rig == SYNTHTOWN_RIG_FILE
    assert json.loads(SYNTHTOWN_RIG_FILE.read_text()) == SYNTHTOWN_CALIBRATION.to_dict()


def test_a_rig_file_setting_is_what_default_means(tmp_path, tiny_checkpoint):
    shifted = SYNTHTOWN_CALIBRATION.to_dict()
    shifted["T_cam_lidar"][0][3] += 3.0
    rig_file = tmp_path / "shifted.json"
    rig_file.write_text(json.dumps(shifted))
    server = LiveServer(create_app(make_settings(tmp_path / "var", tiny_checkpoint, rig=rig_file))).start()
    try:
        with PRFusionClient(server.url, TOKENS["operator"]) as client:
            assert client.rig("default")["T_cam_lidar"] == shifted["T_cam_lidar"]
            frame = encoded_frame(1200)
            without_rig = client.descriptor(*frame)
            client.put_rig("synthtown", SYNTHTOWN_CALIBRATION.to_dict())
            client.put_rig("shifted", shifted)
            np.testing.assert_allclose(without_rig, client.descriptor(*frame, rig_id="shifted"), atol=1e-6)
            assert not np.allclose(without_rig, client.descriptor(*frame, rig_id="synthtown"), atol=1e-6)
    finally:
        server.stop()


def test_serve_refuses_a_bad_rig_file(tmp_path, capsys):
    bad = tmp_path / "rig.json"
    bad.write_text('{"intrinsics": {}}')
    args = argparse.Namespace(
        host="127.0.0.1", port=0, data_dir=tmp_path, checkpoint=None, keys_file=None, log_level=None, rig=bad
    )
    assert serve_main(args) == 2
    assert f"rig file {bad} is not a valid calibration" in capsys.readouterr().err
