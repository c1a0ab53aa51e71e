"""Disk full and read-only data directory, with real mounts (root only; skipped with the reason otherwise).

Disk full: the data directory lives on a small tmpfs that a filler file then fills up, so SQLite's
commit really gets ENOSPC. Read-only: a read-only bind mount of a populated data directory.
"""

from __future__ import annotations

import errno
import os
import subprocess
from pathlib import Path

import httpx
import pytest

from tools.server import ServerProcess
from tools.soak import multipart, soak_frame, stored_place_ids


def _mount(*args: str) -> None:
    result = subprocess.run(["mount", *args], capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount here (needs root and CAP_SYS_ADMIN): {result.stderr.strip()}")


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


@pytest.fixture
def tiny_tmpfs(tmp_path) -> Path:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount_point = tmp_path / "tmpfs"
    mount_point.mkdir()
    _mount("-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount_point))
    yield mount_point
    _umount(mount_point)


def _fill(directory: Path) -> Path:
    """Write a filler file until the filesystem refuses more (ENOSPC)."""
    filler = directory / "filler"
    chunk = b"\0" * 65536
    with open(filler, "wb", buffering=0) as handle:
        try:
            while True:
                handle.write(chunk)
        except OSError as err:
            assert err.errno == errno.ENOSPC
    return filler


def _enroll(client: httpx.Client, ids: list[str], seed: int) -> httpx.Response:
    frames = [soak_frame(seed + i) for i in range(len(ids))]
    metas = [
        {"place_id": pid, "section": "disk", "x": 0.0, "y": 0.0, "tags": {"pad": "x" * 200}} for pid in ids
    ]
    return client.post("/v1/places/batch", files=multipart(frames, metas))


def _top1(client: httpx.Client, seed: int) -> dict:
    response = client.post("/v1/query", files=multipart([soak_frame(seed)], [{"k": 1}]))
    assert response.status_code == 200, response.text
    return response.json()["results"][0]


def test_disk_full_enrollment_is_503_problem_nothing_half_written(tiny_tmpfs, tiny_checkpoint, tmp_path):
    server = ServerProcess(tiny_tmpfs / "var", tiny_checkpoint, tmp_path / "serve.log").start()
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.url, headers=server.headers, timeout=60) as client:
            assert _enroll(client, ["before-0", "before-1"], 100).status_code == 201
            filler = _fill(tiny_tmpfs)
            full_ids = [f"full-{i}" for i in range(8)]
            refused = _enroll(client, full_ids, 200)
            assert refused.status_code in (503, 507), refused.text
            assert refused.headers["content-type"] == "application/problem+json"
            problem = refused.json()
            assert problem["status"] == refused.status_code and "disk" in problem["detail"].lower()
            # nothing half-written, queries and reads still served
            assert stored_place_ids(client) == {"before-0", "before-1"}
            assert client.get("/readyz").json()["places"] == 2
            assert _top1(client, 101)["place_id"] == "before-1"
            # space back: the same batch now commits
            filler.unlink()
            assert _enroll(client, full_ids, 200).status_code == 201
    finally:
        server.kill()
    server.start()  # and after a kill -9 the store opens with all 10 places
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.url, headers=server.headers, timeout=60) as client:
            assert len(stored_place_ids(client)) == 10
            assert _top1(client, 203)["place_id"] == "full-3"
    finally:
        server.stop()


def test_read_only_data_dir_serves_queries_and_refuses_writes(tmp_path, tiny_checkpoint):
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root (root ignores chmod)")
    data_dir, read_only = tmp_path / "var", tmp_path / "ro"
    server = ServerProcess(data_dir, tiny_checkpoint, tmp_path / "serve.log").start()
    try:
        server.wait_ready()
        with httpx.Client(base_url=server.url, headers=server.headers, timeout=60) as client:
            assert _enroll(client, ["kept-0", "kept-1"], 300).status_code == 201
    finally:
        server.kill()  # kill -9: the WAL is left behind, so the read-only open must read it
    before = {p.name: p.read_bytes() for p in data_dir.iterdir()}
    read_only.mkdir()
    _mount("--bind", str(data_dir), str(read_only))
    try:
        _mount("-o", "remount,bind,ro", str(read_only))
        ro_server = ServerProcess(read_only, tiny_checkpoint, tmp_path / "ro.log").start()
        try:
            ro_server.wait_ready()
            with httpx.Client(base_url=ro_server.url, headers=ro_server.headers, timeout=60) as client:
                assert stored_place_ids(client) == {"kept-0", "kept-1"}
                assert _top1(client, 301)["place_id"] == "kept-1"
                refused = _enroll(client, ["new"], 400)
                assert refused.status_code == 503
                assert refused.headers["content-type"] == "application/problem+json"
                assert "read-only" in refused.json()["detail"]
                assert client.delete("/v1/places/kept-0").status_code == 503
                assert stored_place_ids(client) == {"kept-0", "kept-1"}
        finally:
            ro_server.kill()
    finally:
        _umount(read_only)
    assert {p.name: p.read_bytes() for p in data_dir.iterdir()} == before


def test_read_only_store_after_a_clean_close_reads_and_refuses_writes(tmp_path):
    """No WAL left (clean close): opened immutable; searches work, writes are refused."""
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root (root ignores chmod)")
    import numpy as np

    from index.store import PlaceStore
    from index.types import PlaceRecord, StorageUnavailableError

    vectors = np.random.default_rng(0).standard_normal((5, 8)).astype(np.float32)
    records = [PlaceRecord(f"p{i}", "s", 0.0, 0.0, vectors[i], f"sha{i}") for i in range(5)]
    data_dir, read_only = tmp_path / "var", tmp_path / "ro"
    with PlaceStore(data_dir, 8, "c" * 64) as store:
        store.add(records)
    assert not (data_dir / "places.sqlite3-wal").exists()
    read_only.mkdir()
    _mount("--bind", str(data_dir), str(read_only))
    try:
        _mount("-o", "remount,bind,ro", str(read_only))
        with PlaceStore(read_only, 8, "c" * 64) as store:
            assert store.read_only and store.count() == 5
            assert store.search(vectors[3:4], 1)[0][0].place_id == "p3"
            assert store.get("p2").frame_sha256 == "sha2"
            with pytest.raises(StorageUnavailableError, match="read-only"):
                store.add([PlaceRecord("new", "s", 0.0, 0.0, vectors[0], "new")])
            with pytest.raises(StorageUnavailableError, match="read-only"):
                store.delete("p1")
    finally:
        _umount(read_only)
