"""Fixtures shared by every suite: the tiny untrained checkpoint behind each real service, the SynthTown
rig, and one real Milvus standalone server for the whole test session. Helpers (frames, a live server,
datasets) are the package ``tests.helpers``.

The Milvus server is the PyPI ``milvus`` package's binary, started by
:class:`index.milvus_local.LocalMilvus` on free ports in a temporary directory (``milvus-server`` itself pins
the embedded etcd's ports, so it cannot run beside another one) and stopped at the end; the first test
that asks for it pays its start. Every test using it gets its own collection prefix, so tests never see
each other's places.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from index.milvus_local import LocalMilvus
from model.checkpoint import init_checkpoint
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from tests.helpers.service import TINY_MODEL, TINY_ROBUST

# a short time tick: a Strong read waits one to two ticks (index/milvus.py), 20 ms keeps those tests quick;
# the server's gracefulTime is LocalMilvus's default, which the store's default commit wait covers
TEST_TIME_TICK_MS = 20


@pytest.fixture(scope="session")
def milvus_server(tmp_path_factory) -> Iterator[LocalMilvus]:
    server = LocalMilvus(tmp_path_factory.mktemp("milvus"), time_tick_ms=TEST_TIME_TICK_MS)
    server.start()
    yield server
    server.stop()


@pytest.fixture
def milvus_prefix() -> str:
    """A collection prefix of this test alone."""
    return f"t{uuid.uuid4().hex[:12]}_"


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny-prfusion++.pt"
    init_checkpoint(path, "prfusion++", overrides=TINY_MODEL, seed=0)
    return path


@pytest.fixture(scope="session")
def tiny_robust_export(tmp_path_factory) -> tuple[Path, Path]:
    """(checkpoint, its `prfusion export onnx` directory): tens of seconds of tracing, once a session."""
    from model.export import export_onnx

    root = tmp_path_factory.mktemp("robust-onnx")
    checkpoint = root / "tiny-robust.pt"
    init_checkpoint(checkpoint, "prfusion++", overrides=TINY_ROBUST, seed=0)
    export_onnx(checkpoint, root / "export", SYNTHTOWN_CALIBRATION)
    return checkpoint, root / "export"


@pytest.fixture
def calib():
    return SYNTHTOWN_CALIBRATION
