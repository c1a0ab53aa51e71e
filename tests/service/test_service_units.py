"""Pieces of the service tested on their own: settings, keys, decoding, the micro-batching queue, CLI."""

from __future__ import annotations

import argparse
import asyncio
import io
import stat
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from service.auth import KeyRing
from service.cli import main as serve_main
from service.decode import Limits, decode_image, decode_points, image_size_from_header
from service.inference import InferenceQueue
from service.problems import Problem
from service.settings import Settings, is_loopback_host, parse_keys
from tools.demo import ensure_dev_keys


def test_parse_keys_and_errors():
    table = parse_keys("reader:r1, operator:o1\n# comment\nadmin:a1  # trailing\nreader:r2")
    assert table == {"r1": "reader", "o1": "operator", "a1": "admin", "r2": "reader"}
    with pytest.raises(ValueError, match="role one of"):
        parse_keys("root:x")
    with pytest.raises(ValueError, match="role:TOKEN"):
        parse_keys("justatoken")


def test_settings_from_env(monkeypatch, tmp_path):
    monkeypatch.setenv("PRFUSION_API_KEYS", "reader:abc")
    monkeypatch.setenv("PRFUSION_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("PRFUSION_MAX_POINTS", "1000")
    settings = Settings()
    assert settings.data_dir == tmp_path and settings.max_points == 1000
    assert settings.key_table() == {"abc": "reader"}
    assert "abc" not in repr(settings)
    keys_file = tmp_path / "keys"
    keys_file.write_text("admin:zzz\n")
    assert Settings(keys_file=keys_file).key_table() == {"abc": "reader", "zzz": "admin"}


def test_an_empty_path_variable_unsets_the_path(monkeypatch):
    """The container image sets PRFUSION_ONNX_DIR; `-e PRFUSION_ONNX_DIR=` turns it off, not into '.'."""
    monkeypatch.setenv("PRFUSION_ONNX_DIR", "")
    monkeypatch.setenv("PRFUSION_CHECKPOINT", " ")
    settings = Settings()
    assert settings.onnx_dir is None and settings.checkpoint is None
    monkeypatch.setenv("PRFUSION_ONNX_DIR", "/app/onnx")
    assert Settings().onnx_dir == Path("/app/onnx")


def test_keyring_roles():
    ring = KeyRing({"t-read": "reader", "t-admin": "admin"})
    assert ring.role_of("t-admin") == "admin" and ring.role_of("t-read") == "reader"
    assert ring.role_of("t-rea") is None and ring.role_of("") is None
    assert not KeyRing({}).enabled


def test_loopback_hosts():
    assert is_loopback_host("127.0.0.1") and is_loopback_host("::1") and is_loopback_host("localhost")
    assert not is_loopback_host("0.0.0.0") and not is_loopback_host("10.0.0.5")


def test_serve_refuses_public_host_without_keys(monkeypatch, capsys, tmp_path):
    monkeypatch.delenv("PRFUSION_API_KEYS", raising=False)
    args = argparse.Namespace(
        host="0.0.0.0", port=0, data_dir=tmp_path, checkpoint=None, keys_file=None, log_level=None, demo=False
    )
    assert serve_main(args) == 2
    assert "refusing to bind 0.0.0.0 without API keys" in capsys.readouterr().err


def test_dev_keys_are_private_and_reused(tmp_path):
    path = tmp_path / "var" / "keys"
    tokens, created = ensure_dev_keys(path)
    assert created and set(tokens) == {"reader", "operator", "admin"}
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    again, created_again = ensure_dev_keys(path)
    assert again == tokens and not created_again
    assert len(set(tokens.values())) == 3


def test_image_header_sizes():
    image = np.zeros((37, 53, 3), np.uint8)
    for ext in (".png", ".jpg"):
        data = cv2.imencode(ext, image)[1].tobytes()
        assert image_size_from_header(data) == (53, 37)
    decoded = decode_image(
        cv2.imencode(".png", np.dstack([np.full((20, 20), v, np.uint8) for v in (1, 2, 3)]))[1].tobytes(),
        Limits(),
    )
    assert decoded[0, 0].tolist() == [3, 2, 1]  # BGR file -> RGB array
    with pytest.raises(Problem, match="exceeds"):
        decode_image(cv2.imencode(".png", image)[1].tobytes(), Limits(max_image_side=40, min_image_side=1))


def _cloud(n: int = 200) -> np.ndarray:
    return np.random.default_rng(1).normal(size=(n, 4)).astype(np.float32)


def test_points_formats_agree(tmp_path):
    import open3d as o3d

    cloud = _cloud()
    limits = Limits()
    from_bin, _ = decode_points(cloud.tobytes(), "a.bin", limits)
    buffer = io.BytesIO()
    np.save(buffer, cloud.astype(np.float64))
    from_npy, _ = decode_points(buffer.getvalue(), "a.npy", limits)
    np.testing.assert_allclose(from_npy, from_bin)
    tensor_cloud = o3d.t.geometry.PointCloud()
    tensor_cloud.point.positions = o3d.core.Tensor(cloud[:, :3])
    tensor_cloud.point.intensity = o3d.core.Tensor(cloud[:, 3:])
    for suffix in (".pcd", ".ply"):
        path = tmp_path / f"c{suffix}"
        o3d.t.io.write_point_cloud(str(path), tensor_cloud)
        decoded, _ = decode_points(path.read_bytes(), None, limits)
        np.testing.assert_allclose(decoded, cloud, atol=1e-6)


def test_non_finite_rows_are_dropped():
    cloud = _cloud(100)
    cloud[[3, 50], 1] = np.nan
    cloud[7, 3] = np.inf
    points, dropped = decode_points(cloud.tobytes(), "a.bin", Limits())
    assert dropped == 3 and len(points) == 97
    np.testing.assert_array_equal(points[3], cloud[4])


def _marker_queue(
    max_batch: int, max_wait_ms: float, sizes: list[int], prepare_s: float = 0.0, workers: int = 1
):
    """An InferenceQueue whose 'descriptor' of a frame is its marker value (points[0, 0])."""

    def prepare(image, points, calib):
        time.sleep(prepare_s)
        return float(points[0, 0])

    def embed_prepared(markers):
        sizes.append(len(markers))
        return np.stack([np.full(4, m, np.float32) for m in markers])

    return InferenceQueue(
        None,
        max_batch=max_batch,
        max_wait_ms=max_wait_ms,
        workers=workers,
        prepare=prepare,
        embed_prepared=embed_prepared,
        prepare_executor=ThreadPoolExecutor(8),
    )


def _frame(marker: float):
    return np.zeros((2, 2, 3), np.uint8), np.full((1, 4), marker, np.float32), None


def test_micro_batching_collects_concurrent_requests():
    sizes: list[int] = []
    queue = _marker_queue(max_batch=8, max_wait_ms=2000, sizes=sizes, prepare_s=0.05)
    queue.start()

    async def run():
        return await asyncio.gather(*(queue.embed(*_frame(float(i))) for i in range(8)))

    try:
        results = asyncio.run(run())
    finally:
        queue.stop()
    assert sizes == [8]  # the worker waited for the frames still being prepared
    assert [r[0] for r in results] == [float(i) for i in range(8)]  # each caller gets its own row


def test_idle_workers_share_a_batch_request():
    """8 frames with 2 idle workers: two forward passes side by side, not one of 8 and an idle core."""
    sizes: list[int] = []
    queue = _marker_queue(max_batch=8, max_wait_ms=2000, sizes=sizes, prepare_s=0.05, workers=2)
    queue.start()
    try:
        results = asyncio.run(queue.embed_many([_frame(float(i)) for i in range(8)]))
    finally:
        queue.stop()
    assert [r[0] for r in results] == [float(i) for i in range(8)]
    assert sum(sizes) == 8 and len(sizes) >= 2, sizes


def test_lone_frame_is_not_held_for_company():
    """With nothing else on its way, a frame goes to the model at once, not after max_wait_ms."""
    sizes: list[int] = []
    queue = _marker_queue(max_batch=8, max_wait_ms=60_000, sizes=sizes)
    queue.start()
    try:
        started = time.monotonic()
        result = asyncio.run(queue.embed(*_frame(3.0)))
        elapsed = time.monotonic() - started
    finally:
        queue.stop()
    assert result[0] == 3.0 and sizes == [1]
    assert elapsed < 30  # held for the wait it would be a full minute


@pytest.mark.parametrize("staged", [False, True])
def test_a_map_frame_reaches_the_model_flagged_when_map_frames_differ(staged):
    """Enrolment passes is_map=True; a model whose map descriptors differ (gate_queries_only) gets the flag
    per frame, both raw (embed) and staged (prepare), in one micro-batch with queries."""
    seen: list[bool] = []

    def embed(images, points, calibs, is_map=None):
        seen.extend(is_map if is_map is not None else [None] * len(points))
        return np.stack([np.full(2, 1.0 if m else 0.0, np.float32) for m in seen[-len(points) :]])

    def prepare(image, points, calib, is_map=None):
        return is_map

    def embed_prepared(flags):
        seen.extend(flags)
        return np.stack([np.full(2, 1.0 if m else 0.0, np.float32) for m in flags])

    staging = {"prepare": prepare, "embed_prepared": embed_prepared} if staged else {}
    queue = InferenceQueue(
        None if staged else embed, max_batch=8, max_wait_ms=200, map_frames_differ=True, **staging
    )
    queue.start()

    async def run():
        return await asyncio.gather(
            queue.embed_many([_frame(1.0), _frame(2.0)], is_map=True), queue.embed(*_frame(3.0))
        )

    try:
        (map_a, map_b), query = asyncio.run(run())
    finally:
        queue.stop()
    assert map_a[0] == map_b[0] == 1.0 and query[0] == 0.0
    assert sorted(seen) == [False, True, True]


def test_the_map_flag_is_dropped_for_a_model_whose_map_frames_do_not_differ():
    def embed(images, points, calibs):  # the signature a plain embedder or a test fake has
        return np.zeros((len(points), 2), np.float32)

    queue = InferenceQueue(embed, max_batch=4, max_wait_ms=10)
    queue.start()
    try:
        out = asyncio.run(queue.embed_many([_frame(1.0)], is_map=True))
    finally:
        queue.stop()
    assert out[0].shape == (2,)


def test_one_bad_frame_does_not_fail_its_batch():
    def embed(images, points, calibs):
        if any(p[0, 0] < 0 for p in points):
            raise ValueError("negative marker")
        return np.stack([np.full(2, float(p[0, 0]), np.float32) for p in points])

    queue = InferenceQueue(embed, max_batch=4, max_wait_ms=100)
    queue.start()

    async def run():
        async def one(value):
            return await queue.embed(np.zeros((2, 2, 3), np.uint8), np.full((1, 4), value, np.float32), None)

        return await asyncio.gather(one(1.0), one(-1.0), one(3.0), return_exceptions=True)

    try:
        good, bad, other = asyncio.run(run())
    finally:
        queue.stop()
    assert good[0] == 1.0 and other[0] == 3.0
    assert isinstance(bad, ValueError)


def test_metrics_refused_to_remote_clients(tmp_path):
    from service.app import create_app

    app = create_app(Settings(data_dir=tmp_path))
    transport = httpx.ASGITransport(app=app, client=("10.1.2.3", 5555))

    async def fetch():
        async with httpx.AsyncClient(transport=transport, base_url="http://service") as client:
            return await client.get("/metrics")

    response = asyncio.run(fetch())
    assert response.status_code == 403
    assert response.headers["content-type"] == "application/problem+json"


def test_not_ready_is_503(tmp_path):
    from service.app import create_app

    app = create_app(Settings(data_dir=tmp_path))  # lifespan not run: nothing loaded

    async def fetch():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://service") as client:
            return await client.get("/readyz"), await client.get("/v1/info")

    ready, info = asyncio.run(fetch())
    assert ready.status_code == 503 and info.status_code == 503
    assert ready.json()["type"].endswith("not-ready")


def test_failed_load_is_a_permanent_503_and_the_client_stops_waiting(tmp_path):
    from client import PRFusionClient
    from service.app import create_app

    def broken_embedder(settings):
        raise ValueError("checkpoint.pt: weights do not match its config")

    app = create_app(Settings(data_dir=tmp_path), embedder_factory=broken_embedder)
    app.state.service.start_loading()
    app.state.service._loader.join(timeout=30)

    async def fetch():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://service") as client:
            return await client.get("/readyz")

    ready = asyncio.run(fetch())
    problem = ready.json()
    assert ready.status_code == 503 and problem["type"].endswith("load-failed")
    assert "Retry-After" not in ready.headers
    assert "weights do not match" not in problem["detail"]  # issue 18: the reason is for the log and admins
    assert "weights do not match" in app.state.service.load_error
    calls = []

    def answer(request):
        calls.append(request.url.path)
        return httpx.Response(503, json=problem, headers={"content-type": "application/problem+json"})

    client = PRFusionClient("http://service", "t", transport=httpx.MockTransport(answer))
    with (
        client,
        pytest.raises(RuntimeError, match="cannot start: the model or the place store could not be loaded"),
    ):
        client.wait_ready(timeout=30)
    assert calls == ["/readyz"]  # gave up at the first answer instead of polling for 30 s


def test_json_log_lines_carry_the_request_id():
    import json
    import logging

    from service.observability import JsonFormatter, request_id_var

    token = request_id_var.set("req-12345678")
    try:
        record = logging.LogRecord("prfusion.access", logging.INFO, __file__, 1, "request", (), None)
        record.status = 201
        line = json.loads(JsonFormatter().format(record))
    finally:
        request_id_var.reset(token)
    assert line["request_id"] == "req-12345678" and line["status"] == 201 and line["level"] == "info"


def test_freeze_heap_takes_what_is_alive_out_of_full_collections():
    """What a loaded process keeps for its life is frozen, so a full collection does not walk it (a
    gen-2 pass over a loaded server's heap held its event loop for 180-360 ms: docs/RELIABILITY.md)."""
    import gc

    from service.memory import freeze_heap

    kept = [{"i": i} for i in range(10_000)]
    try:
        frozen = freeze_heap()
        assert frozen >= len(kept)  # (frozen objects freed since, by other threads, leave the count)
        assert not any(gc.is_tracked(k) and k in gc.get_objects(generation=2) for k in kept[:3])
    finally:
        gc.unfreeze()
