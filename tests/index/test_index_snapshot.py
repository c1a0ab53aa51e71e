"""Snapshots: format checks, replay after restart, and bad snapshots detected and rebuilt."""

from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path

import pytest

from index.ann import AnnConfig, PlaceIndex
from index.snapshot import SnapshotError, SnapshotHeader, read_snapshot, write_snapshot
from index.store import SNAPSHOT_FILENAME, PlaceStore

DIM = 16
SHA = "a" * 64


def header(**changes) -> SnapshotHeader:
    base = SnapshotHeader(
        dim=DIM,
        checkpoint_sha256=SHA,
        store_id="s1",
        last_seq=7,
        index_type="flat",
        params={"m": 1},
        created_at=1.0,
    )
    return dataclasses.replace(base, **changes)


def test_snapshot_file_roundtrip(tmp_path):
    path = tmp_path / "snap"
    write_snapshot(path, header(), b"payload bytes")
    got, payload = read_snapshot(path)
    assert got == header()
    assert payload == b"payload bytes"
    assert list(tmp_path.iterdir()) == [path]  # no temp file left behind


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda blob: blob[: len(blob) // 2], "truncated"),
        (lambda blob: blob[:10], "truncated"),
        (lambda blob: blob + b"x", "truncated or padded"),
        (lambda blob: b"NOTASNAP" + blob[8:], "bad magic"),
        (lambda blob: blob[:-3] + bytes([blob[-3] ^ 0x01]) + blob[-2:], "checksum"),
    ],
)
def test_damaged_snapshot_files_are_refused(tmp_path, damage, message):
    path = tmp_path / "snap"
    write_snapshot(path, header(), b"x" * 100)
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(SnapshotError, match=message):
        read_snapshot(path)


def test_flipped_digit_in_header_is_caught(tmp_path):
    path = tmp_path / "snap"
    write_snapshot(path, header(last_seq=1000), b"x" * 100)
    blob = path.read_bytes()
    assert blob.count(b'"last_seq": 1000') == 1
    path.write_bytes(blob.replace(b'"last_seq": 1000', b'"last_seq": 1001'))
    with pytest.raises(SnapshotError, match="checksum"):
        read_snapshot(path)


def search_all(store: PlaceStore, queries, **kwargs):
    return [
        [(h.place_id, h.seq, round(h.distance, 5)) for h in hits] for hits in store.search(queries, **kwargs)
    ]


# Store options per index kind: tiny stores switch to the ANN after 8 places.
KINDS = {
    "flat": {"flat_max": 10_000},
    "hnsw": {"flat_max": 8, "ann": "hnsw"},
    "ivf": {"flat_max": 8, "ann": "ivf", "ivf_min_places": 16},
}


def populate(path: Path, records, **kind) -> PlaceStore:
    """A store with a snapshot, then more adds, a replace and deletes on both sides of the snapshot."""
    store = PlaceStore(path, DIM, SHA, snapshot_every=0, **kind)
    store.add(records(30, sections=3))
    snap = store.snapshot()
    assert snap["seq"] == 30
    store.add(records(10, start=30, sections=3))
    store.delete("p0002")  # covered by the snapshot
    store.delete("p0033")  # added after it
    replaced = dataclasses.replace(records(1, start=4, seed=5)[0], frame_sha256="new")
    store.add([replaced], replace=True)
    return store


@pytest.mark.parametrize("kind", KINDS)
def test_replay_after_restart_gives_the_same_results(tmp_path, records, vectors, caplog, kind):
    store = populate(tmp_path, records, **KINDS[kind])
    queries = vectors(11, 6)
    before = (search_all(store, queries, k=8), search_all(store, queries, k=4, section="s1"))
    info_before = store.info()
    store.close()
    with caplog.at_level(logging.INFO, logger="prfusion.index"):
        reopened = PlaceStore(tmp_path, DIM, SHA, snapshot_every=0, **KINDS[kind])
    assert "loaded index snapshot at seq 30" in caplog.text
    assert "replayed 10 newer places, dropped 2 deleted" in caplog.text
    with reopened:
        after = (search_all(reopened, queries, k=8), search_all(reopened, queries, k=4, section="s1"))
        assert after == before
        assert reopened.count() == 38
        assert reopened.info()["index_type"] == info_before["index_type"] == kind
        assert reopened.info()["snapshot_seq"] == 30


def damage_truncate(path: Path, other: Path) -> None:
    path.write_bytes(path.read_bytes()[:-100])


def damage_flip(path: Path, other: Path) -> None:
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    path.write_bytes(bytes(blob))


def damage_delete(path: Path, other: Path) -> None:
    path.unlink()


def damage_foreign_same_checkpoint(path: Path, other: Path) -> None:
    shutil.copy(other / SNAPSHOT_FILENAME, path)  # another store's index: same dim and sha


def damage_garbage(path: Path, other: Path) -> None:
    path.write_bytes(b"\x00" * 4096)


@pytest.mark.parametrize(
    ("damage", "reason"),
    [
        (damage_truncate, "truncated"),
        (damage_flip, "checksum"),
        (damage_delete, "no snapshot"),
        (damage_foreign_same_checkpoint, "belongs to another store"),
        (damage_garbage, "bad magic"),
    ],
)
@pytest.mark.parametrize("kind", KINDS)
def test_bad_snapshot_is_discarded_and_rebuilt(
    tmp_path, records, vectors, brute, caplog, damage, reason, kind
):
    store = populate(tmp_path / "main", records, **KINDS[kind])
    queries = vectors(12, 5)
    before = search_all(store, queries, k=6)
    store.close()
    with PlaceStore(tmp_path / "other", DIM, SHA, **KINDS[kind]) as other:
        other.add(records(35, seed=99, prefix="o"))
        other.snapshot()
    damage(tmp_path / "main" / SNAPSHOT_FILENAME, tmp_path / "other")
    with caplog.at_level(logging.INFO, logger="prfusion.index"):
        reopened = PlaceStore(tmp_path / "main", DIM, SHA, **KINDS[kind])
    assert "discarding the index snapshot" in caplog.text
    assert reason in caplog.text
    assert "rebuilding from SQLite (38 places)" in caplog.text
    with reopened:
        assert reopened.info()["snapshot_seq"] == 0
        assert reopened.info()["index_type"] == kind
        assert search_all(reopened, queries, k=6) == before
        assert all(pid.startswith("p") for hits in before for pid, _, _ in hits)


def test_snapshot_of_other_checkpoint_is_foreign(tmp_path, records, caplog):
    with PlaceStore(tmp_path / "a", DIM, SHA) as store:
        store.add(records(5))
        store.snapshot()
    with PlaceStore(tmp_path / "b", DIM, "b" * 64) as other:
        other.add(records(5))
        other.snapshot()
    shutil.copy(tmp_path / "b" / SNAPSHOT_FILENAME, tmp_path / "a" / SNAPSHOT_FILENAME)
    with caplog.at_level(logging.WARNING, logger="prfusion.index"):
        PlaceStore(tmp_path / "a", DIM, SHA).close()
    assert "written for dim 16 / checkpoint bbbbbbbbbbbb" in caplog.text


def test_periodic_snapshots_and_stale_temp_cleanup(tmp_path, records):
    with PlaceStore(tmp_path, DIM, SHA, snapshot_every=10) as store:
        for start in range(0, 25, 5):
            store.add(records(5, start=start))
        assert store.info()["snapshot_seq"] == 20
    stale = tmp_path / f"{SNAPSHOT_FILENAME}.tmp-12345"
    stale.write_bytes(b"half a snapshot")
    with PlaceStore(tmp_path, DIM, SHA) as store:
        assert store.count() == 25
        assert store.info()["snapshot_seq"] == 20
    assert not stale.exists()


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_older_snapshot_of_same_store_still_replays_correctly(tmp_path, records, vectors, kind):
    store = populate(tmp_path, records, **KINDS[kind])  # snapshot at seq 30, then 11 more changes
    saved = (tmp_path / SNAPSHOT_FILENAME).read_bytes()
    store.add(records(5, start=50))
    store.snapshot()
    store.delete("p0051")
    queries = vectors(13, 4)
    before = search_all(store, queries, k=5)
    store.close()
    (tmp_path / SNAPSHOT_FILENAME).write_bytes(saved)
    with PlaceStore(tmp_path, DIM, SHA, **KINDS[kind]) as reopened:
        assert reopened.info()["snapshot_seq"] == 30
        assert search_all(reopened, queries, k=5) == before


def test_snapshot_whose_vectors_disagree_with_sqlite_is_rebuilt(tmp_path, records, vectors, caplog):
    with PlaceStore(tmp_path, DIM, SHA) as store:
        store.add(records(20))
        store.snapshot()
        header, _ = read_snapshot(tmp_path / SNAPSHOT_FILENAME)
        queries = vectors(14, 3)
        before = search_all(store, queries, k=3)
    impostor = PlaceIndex(DIM, AnnConfig(), index_type="flat")  # same ids, other vectors
    impostor.add(list(range(1, 21)), vectors(15, 20), [f"x{i}" for i in range(20)], ["s"] * 20)
    write_snapshot(tmp_path / SNAPSHOT_FILENAME, header, impostor.serialize())
    with caplog.at_level(logging.WARNING, logger="prfusion.index"):
        reopened = PlaceStore(tmp_path, DIM, SHA)
    assert "differs from SQLite" in caplog.text
    with reopened:
        assert search_all(reopened, queries, k=3) == before


def test_a_failed_periodic_snapshot_leaves_no_temp_file_and_backs_off(tmp_path, records, monkeypatch):
    """Issue 18: a failed write used to leave its temp file and be retried on every enrollment."""
    store = PlaceStore(tmp_path, DIM, SHA, snapshot_every=2)
    attempts = []

    def failing_write(self, payload_bytes):
        attempts.append(1)
        self.write(b"partial")
        raise OSError(28, "No space left on device")

    real_open = open

    class FailingFile:
        def __init__(self, handle):
            self.handle = handle

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.handle.close()

        def write(self, data):
            return failing_write(self.handle, data)

        def __getattr__(self, name):
            return getattr(self.handle, name)

    def fake_open(path, mode="r", *args, **kwargs):
        handle = real_open(path, mode, *args, **kwargs)
        return FailingFile(handle) if ".tmp-" in str(path) and "w" in mode else handle

    monkeypatch.setattr("builtins.open", fake_open)
    for start in range(0, 12, 2):
        store.add(records(2, start=start))  # each add passes snapshot_every
    monkeypatch.undo()
    assert list(tmp_path.glob(f"{SNAPSHOT_FILENAME}.tmp-*")) == []
    assert len(attempts) == 1  # retried after a backoff, not on each of the next 5 enrollments
    assert store.count() == 12
    store.close()
