"""Fixtures: a real uvicorn server on a free loopback port, with the real Embedder (tiny untrained
checkpoint) and the real PlaceStore in a temporary data directory."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from client import PRFusionClient
from service.app import create_app
from tests.helpers.service import TOKENS, LiveServer, make_settings


@pytest.fixture(scope="module")
def live(tmp_path_factory, tiny_checkpoint) -> Iterator[LiveServer]:
    data_dir = tmp_path_factory.mktemp("var")
    server = LiveServer(create_app(make_settings(data_dir, tiny_checkpoint, max_body_bytes=4 * 1024 * 1024)))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def operator(live) -> Iterator[PRFusionClient]:
    with PRFusionClient(live.url, TOKENS["operator"]) as client:
        yield client


@pytest.fixture(scope="module")
def reader(live) -> Iterator[PRFusionClient]:
    with PRFusionClient(live.url, TOKENS["reader"]) as client:
        yield client


@pytest.fixture
def http(live) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=live.url, timeout=30) as client:
        yield client
