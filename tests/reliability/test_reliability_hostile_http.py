"""Hostile uploads and ids over HTTP to a real `prfusion serve`: all 4xx, the process alive, RSS bounded."""

from __future__ import annotations

import io
import json
import pickle
import struct
import subprocess
import threading
import time
from urllib.parse import quote

import cv2
import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tools.server import ADMIN_TOKEN, ServerProcess
from tools.soak import soak_frame

PNG, GOOD_POINTS = soak_frame(1)
RSS_HEADROOM_MB = 400  # over the RSS after start-up; a decoded 100000² image alone would be 28 GiB


@pytest.fixture(scope="module")
def server(tmp_path_factory, tiny_checkpoint):
    tmp = tmp_path_factory.mktemp("hostile")
    env = {"PRFUSION_LOG_LEVEL": "debug"}  # the most verbose logs, to check no token reaches them
    process = ServerProcess(tmp / "var", tiny_checkpoint, tmp / "serve.log", env).start()
    process.wait_ready(timeout=300)  # start-up takes minutes on a loaded 2-core machine
    process.baseline_mb = process.rss_bytes() / 2**20
    yield process
    process.stop()


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, headers=server.headers, timeout=60) as http:
        yield http


def _png_claiming(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + b"\0\0\0\0" + b"\0" * 256


def _npy_header(rows: int) -> bytes:
    header = repr({"descr": "<f4", "fortran_order": False, "shape": (rows, 4)}).encode()
    header += b" " * ((64 - (10 + len(header) + 1) % 64) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\0" * 1024


def _pickled_npy() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.array([[{"a": 1}] * 4] * 100, dtype=object), allow_pickle=True)
    return buffer.getvalue()


PCD_BILLION = b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000\nHEIGHT 1\n"
PCD_BILLION += b"POINTS 1000000000\nDATA binary\n" + b"\0" * 1200
PCD_SHORT = b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5000\nHEIGHT 1\n"
PCD_SHORT += b"POINTS 5000\nDATA ascii\n" + b"1 2 3\n" * 100
PLY_SHORT = (
    b"ply\nformat binary_little_endian 1.0\nelement vertex 100000\nproperty float x\nproperty float y\n"
)
PLY_SHORT += b"property float z\nend_header\n" + np.ones((100, 3), np.float32).tobytes()

CASES = {
    "png claiming 100000x100000": (_png_claiming(100_000, 100_000), "p.bin", GOOD_POINTS, 422),
    "jpeg garbage": (b"\xff\xd8\xff\xe0" + b"\xff" * 500, "p.bin", GOOD_POINTS, 422),
    "pcd claiming 10^9 points": (PNG, "p.pcd", PCD_BILLION, 422),
    "pcd shorter than its header": (PNG, "p.pcd", PCD_SHORT, 422),
    "ply shorter than its header": (PNG, "p.ply", PLY_SHORT, 422),
    "npy claiming 10 million points": (PNG, "p.npy", _npy_header(10_000_000), 422),
    "npy of pickled objects": (PNG, "p.npy", _pickled_npy(), 422),
    "raw pickle named .npy": (PNG, "p.npy", pickle.dumps(np.ones((100, 4))), 422),
    "zero points": (PNG, "p.bin", b"", 422),
    "all nan": (PNG, "p.bin", np.full((1000, 4), np.nan, np.float32).tobytes(), 422),
    "10 million points .bin (160 MB body)": (
        PNG,
        "p.bin",
        np.zeros((10_000_000, 4), np.float32).tobytes(),
        413,
    ),
}


def _post_frame(client, path, image, name, points, meta):
    files = [("image", ("i.png", image, "image/png")), ("points", (name, points, "application/octet-stream"))]
    files.append(("meta", (None, meta.encode() if isinstance(meta, str) else meta, "application/json")))
    return client.post(path, files=files)


@pytest.mark.parametrize("name", CASES)
def test_hostile_upload_is_4xx_and_stores_nothing(server, client, name):
    image, filename, points, status = CASES[name]
    try:
        response = _post_frame(
            client, "/v1/places", image, filename, points, '{"section": "h", "x": 0, "y": 0}'
        )
    except httpx.WriteError:
        pytest.fail("the server reset the connection instead of answering 413")
    assert response.status_code == status, response.text[:300]
    assert response.headers["content-type"] == "application/problem+json"
    assert client.get("/readyz").json() == {"status": "ready", "places": 0}
    assert server.rss_bytes() / 2**20 < server.baseline_mb + RSS_HEADROOM_MB


HOSTILE_IDS = [
    "../../etc/passwd",
    "a\x00b",
    "\u202eevil",
    "\uff41dmin",
    "\u0430dmin",
    "a\u200bb",
    "x" * 10_000,
]


@pytest.mark.parametrize("place_id", HOSTILE_IDS)
def test_hostile_ids_are_refused_in_meta_and_paths(client, place_id):
    meta = {"place_id": place_id, "section": "h", "x": 0.0, "y": 0.0}
    response = _post_frame(client, "/v1/places", PNG, "p.bin", GOOD_POINTS, json.dumps(meta))
    assert response.status_code == 422 and "place_id" in response.json()["detail"]
    quoted = quote(place_id, safe="")
    for path in (f"/v1/places/{quoted}", f"/v1/rigs/{quoted}"):
        answer = client.get(path)
        assert 400 <= answer.status_code < 500 and answer.status_code != 200
    assert client.get("/readyz").json()["places"] == 0


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    image=st.binary(max_size=2048), points=st.binary(max_size=2048), name=st.sampled_from(["p.bin", "p.pcd"])
)
def test_random_bytes_over_http_are_4xx(server, client, image, points, name):
    response = _post_frame(client, "/v1/query", image, name, points, '{"k": 1}')
    assert 400 <= response.status_code < 500, response.text[:300]
    assert server.alive()


WRONG_TOKEN = "wrong-token-that-must-not-be-logged-42"


def test_tokens_never_reach_the_logs(server, client):
    assert client.get("/v1/info").status_code == 200
    assert (
        httpx.get(f"{server.url}/v1/info", headers={"Authorization": f"Bearer {WRONG_TOKEN}"}).status_code
        == 401
    )
    assert client.get("/v1/places/nope").status_code == 404
    log = server.log_path.read_text()
    assert '"event": "request"' in log  # debug access log lines were written
    assert ADMIN_TOKEN not in log and WRONG_TOKEN not in log


def _black_png(side: int) -> bytes:
    ok, png = cv2.imencode(".png", np.zeros((side, side, 3), np.uint8))
    assert ok
    return png.tobytes()


def test_a_pixel_bomb_batch_costs_little_memory_and_gives_it_back(server, client):
    """Issue 18: 16 black 4096² PNGs (49 kB each) took +2.3 GB and kept 3 GB. Now a batch over the
    per-request pixel budget is refused before decoding, and one within it is decoded frame by frame,
    resized to the model input at once, and its memory returned (malloc_trim)."""
    bomb = _black_png(4096)
    files = []
    for _ in range(16):
        files += [("image", ("i.png", bomb, "image/png")), ("points", ("p.bin", GOOD_POINTS))]
    refused = client.post("/v1/query/batch", files=files)
    assert refused.status_code == 422, refused.text[:300]

    peak = [server.rss_bytes()]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak.append(server.rss_bytes())
            time.sleep(0.05)

    before = server.rss_bytes() / 2**20
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:  # 4 frames, 67 M px: within the budget (timeout: decoding takes minutes on a loaded machine)
        answered = client.post("/v1/query/batch", files=files[:8], timeout=600)
    finally:
        stop.set()
        sampler.join()
    assert answered.status_code == 200, answered.text[:300]
    time.sleep(1.0)
    after = server.rss_bytes() / 2**20
    print(f"\nPIXEL-BOMB rss before {before:.0f} MiB, peak {max(peak) / 2**20:.0f}, after {after:.0f}")
    assert max(peak) / 2**20 - before < 450
    assert after - before < 150


@pytest.mark.parametrize("kind", ["missing", "garbage"])
def test_a_server_with_an_unloadable_checkpoint_exits_with_one_line(tmp_path, kind):
    """Issue 18: such a server used to keep running and answer 503 forever."""
    checkpoint = tmp_path / "model.pt"
    if kind == "garbage":
        checkpoint.write_bytes(b"not a checkpoint" * 100)
    started = time.monotonic()
    process = ServerProcess(tmp_path / "var", checkpoint, tmp_path / "serve.log").start()
    try:
        code = process.proc.wait(timeout=120)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail("the server kept running with an unloadable checkpoint")
    elapsed = time.monotonic() - started
    lines = [line for line in process.log_path.read_text().splitlines() if str(checkpoint) in line]
    print(f"\nFAIL-FAST {kind}: exit {code} after {elapsed:.1f} s: {lines[-1] if lines else None}")
    assert code != 0
    assert len(lines) == 1 and lines[0].startswith("prfusion serve: cannot load")
