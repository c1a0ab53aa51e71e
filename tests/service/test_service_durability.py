"""A place acknowledged with 2xx survives kill -9 of `prfusion serve` (docs/ARCHITECTURE.md § Contracts)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
from service_testdata import synthetic_frame

from service.client import PRFusionClient

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _serve(data_dir: Path, checkpoint: Path, port: int) -> subprocess.Popen:
    env = {
        **os.environ,
        "PRFUSION_API_KEYS": "admin:durable-admin-token",
        "PRFUSION_LOG_LEVEL": "warning",
        "PRFUSION_TORCH_THREADS": "1",
        "PYTHONPATH": str(REPO),
    }
    command = [sys.executable, str(REPO / "prfusion_cli.py"), "serve", "--port", str(port)]
    command += ["--data-dir", str(data_dir), "--checkpoint", str(checkpoint)]
    return subprocess.Popen(command, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_acknowledged_places_survive_kill_9(tmp_path, tiny_checkpoint):
    port = _free_port()
    server = _serve(tmp_path, tiny_checkpoint, port)
    url = f"http://127.0.0.1:{port}"
    try:
        with PRFusionClient(url, "durable-admin-token") as client:
            client.wait_ready(timeout=90)
            frames = [synthetic_frame(700 + i) for i in range(3)]
            metas = [
                {"place_id": f"keep-{i}", "section": "durable", "x": float(i), "y": 1.0} for i in range(3)
            ]
            assert client.enroll_batch(frames, metas)["places"][2]["status"] == "created"
            single = client.enroll(
                *synthetic_frame(710), {"place_id": "keep-single", "section": "durable", "x": 9.0, "y": 9.0}
            )
            assert single["status"] == "created"
            expected = client.query(*frames[1], k=1)["results"][0]
            workers = psutil.Process(server.pid).children(recursive=True)
            assert len(workers) >= 2  # two model workers (and multiprocessing's resource tracker)
    finally:
        server.send_signal(signal.SIGKILL)
        server.wait(timeout=30)
        server.stderr.close()
    # The killed server's model workers do not outlive it (they would hold memory and the CPU).
    deadline = time.monotonic() + 30
    while any(w.is_running() and w.status() != psutil.STATUS_ZOMBIE for w in workers):
        assert time.monotonic() < deadline, f"orphaned workers: {[w.pid for w in workers if w.is_running()]}"
        time.sleep(0.1)

    port = _free_port()
    restarted = _serve(tmp_path, tiny_checkpoint, port)
    try:
        with PRFusionClient(f"http://127.0.0.1:{port}", "durable-admin-token") as client:
            assert client.wait_ready(timeout=90)["places"] == 4
            assert client.place("keep-single")["x"] == 9.0
            assert {s["section"]: s["places"] for s in client.sections()} == {"durable": 4}
            again = client.query(*frames[1], k=1)["results"][0]
            assert again["place_id"] == expected["place_id"] == "keep-1"
            assert abs(again["distance"] - expected["distance"]) < 1e-5
    finally:
        restarted.terminate()
        restarted.wait(timeout=30)
        restarted.stderr.close()
