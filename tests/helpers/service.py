"""Helpers of the suites that need a real service: tokens, a tiny model config, a live uvicorn server."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import httpx
import uvicorn

from client import PRFusionClient
from service.settings import Settings

TOKENS = {
    "reader": "reader-token-0123456789",
    "operator": "operator-token-0123456789",
    "admin": "admin-token-0123",
}
TINY_MODEL = {
    "channels": 32,
    "preprocess": {"image_width": 64, "image_height": 48, "max_points": 2048, "max_tokens_3d": 64},
    "image_backbone": {"widths": [8, 16, 32]},
    "point_backbone": {"point_width": 16, "voxel_width": 32, "knn": 4, "message_layers": 1},
    "attention": {"heads": 2, "steps": 1},
    "gfm_tokens_2d": 8,
    "gfm_tokens_3d": 8,
    "diffusion": {"k": 8, "steps": 1, "key_dim": 16},
    # Untrained stand-in whose fusion modules act from the start (zero-initialised they are the identity).
    "fusion_zero_init": False,
}

# An untrained model with every branch a query can take: the missing-sensor path, single-sensor blocks and a
# gate that weighs queries only (a map frame takes the fixed block weights), as the served default has.
TINY_ROBUST = {
    **TINY_MODEL,
    "missing_sensor_path": True,
    "camera_block": True,
    "lidar_block": True,
    "block_gate": True,
    "gate_queries_only": True,
    "block_weights": {"f_gfm": 0.5, "2d": 1.0, "3d": 1.0, "cam": 0.7, "lidar": 0.9},
}


class LiveServer:
    """uvicorn serving ``app`` on a socket bound here (port chosen by the OS), in a thread."""

    def __init__(self, app) -> None:
        self.app = app
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def start(self, wait_ready: bool = True) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        if wait_ready:
            PRFusionClient(self.url).wait_ready(timeout=60)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


def make_settings(data_dir: Path, checkpoint: Path, **overrides) -> Settings:
    keys = ",".join(f"{role}:{token}" for role, token in TOKENS.items())
    values = {
        "data_dir": data_dir,
        "checkpoint": checkpoint,
        "api_keys": keys,
        "micro_batch_wait_ms": 2.0,
        **overrides,
    }
    return Settings(**values)


def auth(role: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKENS[role]}"}


def place_count(live: LiveServer) -> int:
    return httpx.get(f"{live.url}/readyz").json()["places"]
