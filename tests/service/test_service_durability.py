"""A place acknowledged with 2xx survives kill -9 of `prfusion serve` (docs/ARCHITECTURE.md § Contracts)."""

from __future__ import annotations

import time

import psutil

from client import PRFusionClient
from tests.helpers.frames import encoded_frame
from tools.server import ServerProcess

TOKEN = "durable-admin-token"


def test_acknowledged_places_survive_kill_9(tmp_path, tiny_checkpoint):
    server = ServerProcess(tmp_path, tiny_checkpoint, tmp_path / "serve.log", token=TOKEN).start()
    try:
        with PRFusionClient(server.url, TOKEN) as client:
            client.wait_ready(timeout=90)
            frames = [encoded_frame(700 + i) for i in range(3)]
            metas = [
                {"place_id": f"keep-{i}", "section": "durable", "x": float(i), "y": 1.0} for i in range(3)
            ]
            assert client.enroll_batch(frames, metas)["places"][2]["status"] == "created"
            single = client.enroll(
                *encoded_frame(710), {"place_id": "keep-single", "section": "durable", "x": 9.0, "y": 9.0}
            )
            assert single["status"] == "created"
            expected = client.query(*frames[1], k=1)["results"][0]
            workers = psutil.Process(server.proc.pid).children(recursive=True)
            assert len(workers) >= 2  # two model workers (and multiprocessing's resource tracker)
    finally:
        server.kill()
    # The killed server's model workers do not outlive it (they would hold memory and the CPU).
    deadline = time.monotonic() + 30
    while any(w.is_running() and w.status() != psutil.STATUS_ZOMBIE for w in workers):
        assert time.monotonic() < deadline, f"orphaned workers: {[w.pid for w in workers if w.is_running()]}"
        time.sleep(0.1)

    restarted = ServerProcess(tmp_path, tiny_checkpoint, tmp_path / "restart.log", token=TOKEN).start()
    try:
        with PRFusionClient(restarted.url, TOKEN) as client:
            assert client.wait_ready(timeout=90)["places"] == 4
            assert client.place("keep-single")["x"] == 9.0
            assert {s["section"]: s["places"] for s in client.sections()} == {"durable": 4}
            again = client.query(*frames[1], k=1)["results"][0]
            assert again["place_id"] == expected["place_id"] == "keep-1"
            assert abs(again["distance"] - expected["distance"]) < 1e-5
    finally:
        restarted.stop()
