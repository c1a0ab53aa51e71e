"""PlaceStore CRUD: statuses, conflicts, validation before writing, pagination, rigs, refusals."""

from __future__ import annotations

import dataclasses
import sqlite3

import numpy as np
import pytest

from index.store import PlaceStore
from index.types import ConflictError, DescriptorMismatchError, StorageUnavailableError

DIM = 16
SHA = "a" * 64


@pytest.fixture
def store(tmp_path):
    with PlaceStore(tmp_path / "data", DIM, SHA) as opened:
        yield opened


def test_add_get_roundtrip_assigns_increasing_seqs(store, records):
    batch = records(3)
    outcomes = store.add(batch)
    assert [o.status for o in outcomes] == ["created"] * 3
    assert [o.place.seq for o in outcomes] == [1, 2, 3]
    got = store.get("p0001")
    assert got is not None
    assert got.section == "s1" and got.x == 1.0 and got.y == 2.0 and got.tags == {"run": "db"}
    assert got.seq == 2 and got.created_at > 0
    np.testing.assert_array_equal(got.descriptor, batch[1].descriptor)
    assert got.descriptor.dtype == np.float32
    assert store.get("missing") is None
    assert store.count() == 3


def test_same_frame_is_idempotent_and_keeps_seq(store, records):
    store.add(records(2))
    again = store.add(records(2))
    assert [o.status for o in again] == ["unchanged", "unchanged"]
    assert [o.place.seq for o in again] == [1, 2]
    assert store.count() == 2
    assert store.info()["last_seq"] == 2


def test_different_frame_conflicts_and_writes_nothing_of_the_batch(store, records):
    store.add(records(1))
    changed = dataclasses.replace(records(1)[0], frame_sha256="other-frame")
    newcomer = records(1, prefix="q")[0]
    with pytest.raises(ConflictError, match="p0000"):
        store.add([newcomer, changed])
    assert store.get("q0000") is None
    assert store.count() == 1
    assert store.get("p0000").frame_sha256 == "frame-p0"


def test_replace_gives_new_seq_and_new_descriptor(store, records, vectors):
    store.add(records(2))
    new_vector = vectors(99, 1)[0]
    changed = dataclasses.replace(records(1)[0], frame_sha256="other", descriptor=new_vector, section="s9")
    (outcome,) = store.add([changed], replace=True)
    assert outcome.status == "replaced"
    assert outcome.place.seq == 3
    stored = store.get("p0000")
    assert stored.seq == 3 and stored.section == "s9"
    np.testing.assert_array_equal(stored.descriptor, new_vector)
    assert store.count() == 2
    (hit,) = store.search(new_vector[None], k=1)[0]
    assert hit.place_id == "p0000" and hit.seq == 3 and hit.distance == pytest.approx(0.0, abs=1e-5)
    old_hits = store.search(records(1)[0].descriptor[None], k=2)[0]
    assert [h.seq for h in old_hits] == [2, 3]  # the replaced vector (seq 1) is gone from the index


def test_duplicate_ids_in_batch_refused(store, records):
    batch = records(2)
    batch[1] = dataclasses.replace(batch[1], place_id="p0000")
    with pytest.raises(ValueError, match="more than once"):
        store.add(batch)
    assert store.count() == 0


@pytest.mark.parametrize(
    ("descriptor", "error"),
    [
        (np.zeros(DIM + 1, dtype=np.float32), DescriptorMismatchError),
        (np.zeros((1, DIM), dtype=np.float32), DescriptorMismatchError),
        (np.full(DIM, np.nan, dtype=np.float32), ValueError),
        (np.full(DIM, np.inf, dtype=np.float32), ValueError),
    ],
)
def test_bad_descriptor_refused_before_writing(store, records, descriptor, error):
    batch = records(3)
    batch[2] = dataclasses.replace(batch[2], descriptor=descriptor)
    with pytest.raises(error):
        store.add(batch)
    assert store.count() == 0
    assert store.get("p0000") is None


def test_bad_metadata_refused(store, records):
    (record,) = records(1)
    for bad in (
        {"x": float("nan")},
        {"y": "1"},
        {"z": True},
        {"section": ""},
        {"place_id": ""},
        {"tags": {"a": 1}},
    ):
        with pytest.raises(ValueError):
            store.add([dataclasses.replace(record, **bad)])
    assert store.count() == 0
    (outcome,) = store.add(
        [dataclasses.replace(record, x=np.float32(1.5), y=np.int64(2))]
    )  # numpy scalars ok
    assert outcome.status == "created" and store.get(record.place_id).x == 1.5


def test_other_checkpoint_descriptors_refused(store, records):
    with pytest.raises(DescriptorMismatchError, match="re-embed"):
        store.add(records(1), checkpoint_sha256="b" * 64)
    with pytest.raises(DescriptorMismatchError):
        store.search(np.zeros((1, DIM), np.float32), k=1, checkpoint_sha256="b" * 64)
    assert store.count() == 0


def test_reopen_with_other_dim_or_checkpoint_refused(tmp_path, records):
    with PlaceStore(tmp_path, DIM, SHA) as store:
        store.add(records(2))
    with pytest.raises(DescriptorMismatchError, match="16-d"):
        PlaceStore(tmp_path, DIM * 2, SHA)
    with pytest.raises(DescriptorMismatchError, match="checkpoint"):
        PlaceStore(tmp_path, DIM, "b" * 64)
    with PlaceStore(tmp_path, DIM, SHA) as store:  # the refusals did not damage anything
        assert store.count() == 2


def test_second_open_of_same_dir_refused(tmp_path):
    with PlaceStore(tmp_path, DIM, SHA), pytest.raises(StorageUnavailableError, match="already open"):
        PlaceStore(tmp_path, DIM, SHA)
    PlaceStore(tmp_path, DIM, SHA).close()  # released on close


def test_pagination_visits_every_place_once_in_order(store, records):
    store.add(records(25, sections=3))
    pages, after = [], None
    while page := store.list(limit=10, after=after):
        pages.append([r.place_id for r in page])
        after = page[-1].place_id
    assert [len(p) for p in pages] == [10, 10, 5]
    flat = [pid for page in pages for pid in page]
    assert flat == [f"p{i:04d}" for i in range(25)]
    section_ids = [r.place_id for r in store.list(section="s1", limit=100)]
    assert section_ids == [f"p{i:04d}" for i in range(1, 25, 3)]
    second_page = store.list(section="s1", limit=3, after=section_ids[2])
    assert [r.place_id for r in second_page] == section_ids[3:6]
    with pytest.raises(ValueError):
        store.list(limit=0)


def test_delete_and_delete_section(store, records):
    store.add(records(10, sections=2))
    assert store.delete("p0003") is True
    assert store.delete("p0003") is False
    assert store.get("p0003") is None
    assert store.sections() == [("s0", 5), ("s1", 4)]
    assert store.delete_section("s0") == 5
    assert store.delete_section("s0") == 0
    assert store.sections() == [("s1", 4)]
    assert store.count() == 4


def test_rigs_create_update_and_survive_reopen(tmp_path):
    calib = {
        "intrinsics": {"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 40.0, "width": 100, "height": 80},
        "T_cam_lidar": np.eye(4).tolist(),
    }
    with PlaceStore(tmp_path, DIM, SHA) as store:
        assert store.put_rig("rig-1", calib) is True
        calib["intrinsics"]["fx"] = 120.0
        assert store.put_rig("rig-1", calib) is False
        assert store.get_rig("nope") is None
        with pytest.raises(ValueError):
            store.put_rig("rig-2", {"bad": float("nan")})
    with PlaceStore(tmp_path, DIM, SHA) as store:
        assert store.get_rig("rig-1")["intrinsics"]["fx"] == 120.0
        assert store.get_rig("rig-2") is None


def test_disk_full_is_storage_unavailable_and_writes_nothing(store, records):
    store.add(records(2))
    conn = store._writer  # simulate a full disk: SQLite returns SQLITE_FULL past max_page_count
    pages = conn.execute("PRAGMA page_count").fetchone()[0]
    conn.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(StorageUnavailableError, match="full"):
        store.add(records(200, prefix="big"))
    assert store.count() == 2
    assert store.get("big0000") is None
    assert store.search(records(1, prefix="big")[0].descriptor[None], k=5)[0][0].place_id.startswith("p")
    conn.execute("PRAGMA max_page_count = 1073741823")
    assert store.add(records(1, prefix="big"))[0].status == "created"


def test_wal_mode_and_full_sync(store):
    conn = sqlite3.connect(store.data_dir / "places.sqlite3")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()
    assert store._writer.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_closed_store_refuses_work(tmp_path, records):
    store = PlaceStore(tmp_path, DIM, SHA)
    store.close()
    store.close()  # idempotent
    with pytest.raises(Exception, match="closed"):
        store.add(records(1))
    with pytest.raises(Exception, match="closed"):
        store.get("p0000")
