"""A live service for the harness tests: real uvicorn on a loopback port, the real Embedder with a tiny
untrained checkpoint, the real store in a temporary data directory (datasets: tests.helpers.datasets)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from model.checkpoint import init_checkpoint
from service.app import create_app
from service.settings import Settings
from tests.helpers.datasets import OPERATOR_TOKEN, READER_TOKEN
from tests.helpers.service import TINY_MODEL, LiveServer


@pytest.fixture(scope="session")
def live_server(tmp_path_factory) -> Iterator[LiveServer]:
    checkpoint = tmp_path_factory.mktemp("ckpt") / "tiny-prfusion++.pt"
    init_checkpoint(checkpoint, "prfusion++", overrides=TINY_MODEL, seed=0)
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("var"),
        checkpoint=checkpoint,
        api_keys=f"reader:{READER_TOKEN},operator:{OPERATOR_TOKEN}",
        micro_batch_wait_ms=2.0,
    )
    server = LiveServer(create_app(settings)).start()
    yield server
    server.stop()
