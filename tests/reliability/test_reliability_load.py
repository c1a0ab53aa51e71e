"""Load: 16 asyncio clients mixing queries and batch enrollments against a real `prfusion serve`."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from tools.server import ServerProcess
from tools.soak import run_load

SECONDS = 20


@pytest.fixture
def server(tmp_path, tiny_checkpoint):
    process = ServerProcess(tmp_path / "var", tiny_checkpoint, tmp_path / "serve.log").start()
    process.wait_ready()
    yield process
    process.stop()


def test_16_clients_no_5xx_no_lost_write_bounded_rss(server):
    report = run_load(server, SECONDS, clients=16, enroll_share=0.25)
    summary = {k: v for k, v in asdict(report).items() if k != "rss_mb"} | {"rss_growth": report.rss_growth}
    print("\nLOAD", json.dumps(summary))  # the figures of docs/RELIABILITY.md (pytest -s)
    assert report.server_errors == 0, report.by_status
    assert report.transport_errors == 0
    assert set(report.by_status) <= {"200", "201"}, report.by_status
    assert {"query", "enroll"} <= set(report.latency_ms)
    assert report.places_acked > 0 and report.places_lost == 0
    assert len(report.rss_mb) >= 20 and server.alive()  # ~2 samples a second
    # generous: a leak of a frame per request (~0.3 MB) over this run would pass 1.5x
    assert report.rss_growth < 1.5, report.rss_mb
