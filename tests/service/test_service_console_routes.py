"""The console's server side: /, offline /docs and /redoc, whoami, stats and thumbnails."""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from service.app import create_app
from service.thumbnails import MAX_THUMB_BYTES, THUMB_HEIGHT, THUMB_WIDTH, encode_thumbnail
from tests.helpers.frames import encoded_frame
from tests.helpers.service import LiveServer, auth, make_settings


def _enroll(http, place_id: str, seed: int, section: str = "console") -> None:
    png, scan = encoded_frame(seed)
    meta = {"place_id": place_id, "section": section, "x": float(seed), "y": 0.0}
    response = http.post(
        "/v1/places",
        files={"image": ("f.png", png, "image/png"), "points": ("f.bin", scan, "application/octet-stream")},
        data={"meta": json.dumps(meta)},
        headers=auth("operator"),
    )
    assert response.status_code in (200, 201), response.text


def test_console_page_is_served_with_a_same_origin_policy(http):
    page = http.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    for asset in re.findall(r'(?:src|href)="(/console/[^"]+)"', page.text):
        assert http.get(asset).status_code == 200, asset
    assert "//" not in "".join(re.findall(r'(?:src|href)="([^"]+)"', page.text))  # no other host


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_api_docs_reference_only_this_server(http, path):
    page = http.get(path)
    assert page.status_code == 200
    urls = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert urls and all(u.startswith("/") and not u.startswith("//") for u in urls), urls
    for url in urls:
        assert http.get(url).status_code == 200, url


def test_whoami_tells_each_role(http):
    for role in ("reader", "operator", "admin"):
        assert http.get("/v1/whoami", headers=auth(role)).json() == {"role": role, "auth": True}
    assert http.get("/v1/whoami").status_code == 401


def test_stats_count_queries_and_their_latency(http):
    _enroll(http, "stats-1", 11)
    before = http.get("/v1/stats", headers=auth("reader")).json()
    png, scan = encoded_frame(11)
    files = {"image": ("q.png", png, "image/png"), "points": ("q.bin", scan, "application/octet-stream")}
    for _ in range(3):
        assert http.post("/v1/query", files=files, headers=auth("reader")).status_code == 200
    after = http.get("/v1/stats", headers=auth("reader")).json()
    assert after["queries"]["count"] == before["queries"]["count"] + 3
    assert after["queries"]["p50_ms"] > 0 and after["queries"]["p95_ms"] >= after["queries"]["p50_ms"]
    assert after["places"] >= 1 and after["enrolments"]["count"] >= 1


def test_thumbnail_is_a_small_jpeg_gone_with_its_place_and_counted(http):
    _enroll(http, "thumb-1", 21, section="thumbs")
    _enroll(http, "thumb-2", 22, section="thumbs")
    jpeg = http.get("/v1/places/thumb-1/thumbnail", headers=auth("reader"))
    assert jpeg.status_code == 200 and jpeg.headers["content-type"] == "image/jpeg"
    assert len(jpeg.content) <= MAX_THUMB_BYTES
    image = cv2.imdecode(np.frombuffer(jpeg.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[1] <= THUMB_WIDTH and image.shape[0] <= THUMB_HEIGHT
    info = http.get("/v1/info", headers=auth("reader")).json()
    assert info["thumbnails"]["enabled"] and info["thumbnails"]["count"] >= 2
    assert info["storage_bytes"]["thumbnails"] > 0
    assert info["storage_bytes"]["total"] == sum(v for k, v in info["storage_bytes"].items() if k != "total")

    assert http.delete("/v1/places/thumb-1", headers=auth("operator")).status_code == 204
    assert http.get("/v1/places/thumb-1/thumbnail", headers=auth("reader")).status_code == 404
    assert http.delete("/v1/sections/thumbs", headers=auth("operator")).status_code == 204
    assert http.get("/v1/places/thumb-2/thumbnail", headers=auth("reader")).status_code == 404
    after = http.get("/v1/info", headers=auth("reader")).json()["thumbnails"]["count"]
    assert after == info["thumbnails"]["count"] - 2


def test_encode_thumbnail_keeps_the_aspect_and_the_byte_budget():
    noise = np.random.default_rng(0).integers(0, 256, size=(480, 1280, 3), dtype=np.uint8)  # worst case
    jpeg = encode_thumbnail(noise)
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape[:2] == (60, 160)
    assert len(jpeg) <= MAX_THUMB_BYTES


def test_thumbnails_can_be_turned_off(tmp_path, tiny_checkpoint):
    settings = make_settings(
        tmp_path, tiny_checkpoint, thumbnails=False, workers=1, inference_processes=False
    )
    server = LiveServer(create_app(settings)).start()
    try:
        import httpx

        with httpx.Client(base_url=server.url, timeout=30) as http:
            _enroll(http, "off-1", 31)
            answer = http.get("/v1/places/off-1/thumbnail", headers=auth("reader"))
            assert answer.status_code == 404 and "PRFUSION_THUMBNAILS" in answer.json()["detail"]
            assert http.get("/v1/info", headers=auth("reader")).json()["thumbnails"] == {"enabled": False}
        assert not (tmp_path / "thumbnails.sqlite3").exists()
    finally:
        server.stop()
