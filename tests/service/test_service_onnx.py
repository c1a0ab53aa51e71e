"""``PRFUSION_ONNX_DIR``: the inference workers answer two-sensor queries on the checkpoint's onnxruntime
export and everything else in torch; an export of another checkpoint stops the service at start."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from client import PRFusionClient
from model.checkpoint import init_checkpoint
from model.embedder import Embedder
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from service.app import create_app
from tests.helpers.frames import encoded_frame, synthetic_frame
from tests.helpers.service import TINY_ROBUST, TOKENS, LiveServer, auth, make_settings

pytestmark = pytest.mark.slow  # the session's export fixture traces a graph


def test_workers_answer_queries_from_the_export(tiny_robust_export, tmp_path):
    checkpoint, export = tiny_robust_export
    settings = make_settings(tmp_path / "var", checkpoint, onnx_dir=export, workers=1)
    server = LiveServer(create_app(settings)).start()
    try:
        with PRFusionClient(server.url, TOKENS["operator"]) as client:
            assert client.info()["runtime"] == "onnxruntime"
            frames = [encoded_frame(seed) for seed in (3000, 3001)]
            for i, frame in enumerate(frames):
                client.enroll(*frame, {"place_id": f"o-{i}", "section": "o", "x": 100.0 * i, "y": 0.0})
            both = client.query(*frames[1], k=2)
            camera = client.query(frames[1][0], None, k=2)
            assert both["sensors"] == ["camera", "lidar"] and camera["sensors"] == ["camera"]
            assert both["results"][0]["place_id"] == "o-1"
            assert len(camera["results"]) == 2
            served = client.descriptor(*frames[1])
    finally:
        server.stop()
    image, points = synthetic_frame(3001)
    torch_only = Embedder.load(checkpoint).embed([image], [points], [SYNTHTOWN_CALIBRATION])[0]
    np.testing.assert_allclose(served, torch_only, atol=1e-5)


def test_an_export_of_another_checkpoint_is_a_load_error(tiny_robust_export, tmp_path):
    _, export = tiny_robust_export
    other = tmp_path / "other.pt"
    init_checkpoint(other, "prfusion++", overrides=TINY_ROBUST, seed=5)
    settings = make_settings(tmp_path / "var", other, onnx_dir=export, exit_on_load_failure=False)
    with TestClient(create_app(settings)) as client:
        client.app.state.service.wait_until_loaded(60)
        answer = client.get("/v1/info", headers=auth("admin"))
    assert answer.status_code == 503
    assert "export it again: prfusion export onnx --checkpoint" in answer.json()["detail"]


def test_torch_is_the_default_runtime(live):
    with PRFusionClient(live.url, TOKENS["reader"]) as client:
        assert client.info()["runtime"] == "torch"
