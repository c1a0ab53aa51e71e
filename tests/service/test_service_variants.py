"""A model without local fusion (PRFusion): queries work, say ``lfm: false``, and rigs are still checked."""

from __future__ import annotations

import pytest

from client import APIError, PRFusionClient
from model.checkpoint import init_checkpoint
from service.app import create_app
from tests.helpers.frames import encoded_frame
from tests.helpers.service import TINY_MODEL, TOKENS, LiveServer, make_settings


@pytest.fixture(scope="module")
def prfusion_server(tmp_path_factory):
    root = tmp_path_factory.mktemp("prfusion")
    checkpoint = root / "tiny-prfusion.pt"
    init_checkpoint(checkpoint, "prfusion", overrides=TINY_MODEL, seed=1)
    server = LiveServer(create_app(make_settings(root / "var", checkpoint))).start()
    yield server
    server.stop()


def test_prfusion_without_calibration(prfusion_server):
    with PRFusionClient(prfusion_server.url, TOKENS["operator"]) as client:
        assert client.info()["uses_calibration"] is False
        frame = encoded_frame(1000)
        enrolled = client.enroll(*frame, {"place_id": "v-1", "section": "v", "x": 0.0, "y": 0.0})
        assert enrolled["lfm"] is False
        answer = client.query(*frame, k=1)
        assert answer["lfm"] is False and answer["results"][0]["place_id"] == "v-1"
        with pytest.raises(APIError) as unknown:
            client.query(*frame, k=1, rig_id="missing")
        assert unknown.value.status == 422
