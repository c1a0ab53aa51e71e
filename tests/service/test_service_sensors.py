"""Queries with one sensor missing (DESIGN.md § 5): camera-only and LiDAR-only frames on /v1/query,
/v1/query/batch and /v1/descriptors, answered by the same checkpoint where its model can, 422 where not;
enrollment keeps requiring both."""

from __future__ import annotations

import httpx
import pytest

from client import APIError, PRFusionClient
from model.checkpoint import init_checkpoint
from service.app import create_app
from tests.helpers.frames import encoded_frame
from tests.helpers.service import TINY_MODEL, TOKENS, LiveServer, auth, make_settings


@pytest.fixture(scope="module")
def robust_server(tmp_path_factory):
    """A tiny fused model with the learned missing-sensor path (``missing_sensor_path``)."""
    root = tmp_path_factory.mktemp("robust")
    checkpoint = root / "tiny-robust.pt"
    init_checkpoint(checkpoint, "prfusion++", overrides={**TINY_MODEL, "missing_sensor_path": True}, seed=2)
    server = LiveServer(create_app(make_settings(root / "var", checkpoint))).start()
    yield server
    server.stop()


def _parts(frames, send_image: bool = True, send_points: bool = True) -> list[tuple]:
    files = []
    for image, points in frames:
        if send_image:
            files.append(("image", ("image.png", image, "image/png")))
        if send_points:
            files.append(("points", ("points.bin", points, "application/octet-stream")))
    return files


def test_one_sensor_queries_are_answered_and_say_which_sensor(robust_server):
    frames = [encoded_frame(s) for s in (2000, 2001)]
    with PRFusionClient(robust_server.url, TOKENS["operator"]) as client:
        assert client.info()["sensor_sets"] == [["camera", "lidar"], ["camera"], ["lidar"]]
        for i, frame in enumerate(frames):
            client.enroll(*frame, {"place_id": f"s-{i}", "section": "s", "x": 100.0 * i, "y": 0.0})
        full = client.query(*frames[0], k=2)
        camera = client.query(frames[0][0], None, k=2)
        lidar = client.query(None, frames[0][1], k=2)
        assert full["sensors"] == ["camera", "lidar"] and full["lfm"] is True
        assert camera["sensors"] == ["camera"] and camera["lfm"] is False
        assert lidar["sensors"] == ["lidar"] and lidar["lfm"] is False
        assert all(len(answer["results"]) == 2 for answer in (full, camera, lidar))
        only_image = client.descriptor(frames[0][0], None)
        assert only_image.shape == client.descriptor(*frames[0]).shape
        assert not (only_image == client.descriptor(*frames[0])).all()
        batch = client.query_batch([(None, points) for _, points in frames], k=1)
        assert len(batch) == 2


def test_batch_sensors_and_mixed_batches(robust_server):
    frames = [encoded_frame(s) for s in (2010, 2011, 2012)]
    with httpx.Client(base_url=robust_server.url, headers=auth("reader"), timeout=60) as http:
        answer = http.post("/v1/query/batch", files=_parts(frames, send_points=False))
        assert answer.status_code == 200, answer.text
        assert answer.json()["sensors"] == ["camera"] and len(answer.json()["queries"]) == 3
        mixed = _parts(frames, send_points=False) + _parts(frames[:2], send_image=False)
        refused = http.post("/v1/query/batch", files=mixed)
        assert refused.status_code == 422 and "batch-mismatch" in refused.json()["type"]
        # multipart with the meta part alone (a urlencoded form is refused earlier, 415, by the guard)
        nothing = http.post("/v1/query", files=[("meta", (None, b"{}", "application/json"))])
        assert nothing.status_code == 422 and "missing-sensor" in nothing.json()["type"]
        described = http.post("/v1/descriptors", files=_parts(frames[:1], send_image=False))
        assert described.status_code == 200 and described.json()["sensors"] == ["lidar"]


def test_enrollment_still_requires_both_sensors(robust_server):
    image, _ = encoded_frame(2020)
    with httpx.Client(base_url=robust_server.url, headers=auth("operator"), timeout=60) as http:
        files = [("image", ("image.png", image, "image/png"))]
        answer = http.post("/v1/places", files=files, data={"meta": '{"place_id": "x", "section": "s"}'})
        assert answer.status_code == 422


def test_a_model_that_needs_both_sensors_refuses_one_with_a_reason(live):
    image, points = encoded_frame(2030)
    with PRFusionClient(live.url, TOKENS["reader"]) as client:
        for args in ((image, None), (None, points)):
            with pytest.raises(APIError) as refused:
                client.query(*args, k=1)
            assert refused.value.status == 422
            assert "cannot answer without the" in refused.value.detail
            assert "prfusion++" in refused.value.detail
        with pytest.raises(APIError) as batch:
            client.query_batch([(image, None)], k=1)
        assert batch.value.status == 422 and "camera + lidar" in batch.value.detail
        assert client.query(image, points, k=1)["sensors"] == ["camera", "lidar"]
        assert client.info()["sensor_sets"] == [["camera", "lidar"]]
