"""Fixtures shared by every suite: one real Milvus standalone server for the whole test session.

The server is the PyPI ``milvus`` package's binary, started by :class:`index.milvus_local.LocalMilvus` on
free ports in a temporary directory (``milvus-server`` itself pins the embedded etcd's ports, so it cannot
run beside another one) and stopped at the end. It starts in 10-40 s on a loaded 2-core machine; the first
test that asks for it pays that. Every test using it gets its own collection prefix, so tests never see
each other's places.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

from index.milvus_local import LocalMilvus

# a short time tick: a Strong read waits one to two ticks (index/milvus.py), 20 ms keeps the tests quick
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
