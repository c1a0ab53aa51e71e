"""Search through the store: exact answers, L2 (not squared), sections, deletions, flat, HNSW and IVF.

Tiny stores make the ANN indexes exact (HNSW explores all of a small graph; IVF re-ranks every vector),
so every kind must give brute force's answers here; approximate recall is the bench's job."""

from __future__ import annotations

import numpy as np
import pytest

from index.store import PlaceStore
from index.types import DescriptorMismatchError

DIM = 16
SHA = "a" * 64
# flat_max=10_000 keeps the store flat; flat_max=8 forces the ANN after the first few adds.
INDEX_KINDS = {
    "flat": {"flat_max": 10_000},
    "hnsw": {"flat_max": 8, "ann": "hnsw"},
    "ivf": {"flat_max": 8, "ann": "ivf", "ivf_min_places": 16},
}


def open_store(path, kind: str, **kwargs) -> PlaceStore:
    return PlaceStore(path, DIM, SHA, **INDEX_KINDS[kind], **kwargs)


def as_pairs(hits):
    return [(h.place_id, round(h.distance, 4)) for h in hits]


def reference(database, query, k, brute):
    return [(pid, round(d, 4)) for pid, d in brute(database, query, k)]


def test_distance_is_l2_not_squared(tmp_path, records):
    (record,) = records(1)
    record.descriptor = np.zeros(DIM, np.float32)
    with PlaceStore(tmp_path, DIM, SHA) as store:
        store.add([record])
        query = np.zeros((1, DIM), np.float32)
        query[0, :2] = [3.0, 4.0]
        (hit,) = store.search(query, k=1)[0]
    assert hit.distance == pytest.approx(5.0)


@pytest.mark.parametrize("kind", sorted(INDEX_KINDS))
def test_search_matches_brute_force(tmp_path, records, vectors, brute, kind):
    batch = records(60, sections=3)
    database = {r.place_id: r.descriptor for r in batch}
    with open_store(tmp_path, kind) as store:
        for start in range(0, 60, 20):
            store.add(batch[start : start + 20])
        assert store.info()["index_type"] == kind
        queries = vectors(7, 5)
        results = store.search(queries, k=5)
    assert len(results) == 5
    for query, hits in zip(queries, results, strict=True):
        assert as_pairs(hits) == reference(database, query, 5, brute)


@pytest.mark.parametrize("kind", sorted(INDEX_KINDS))
def test_section_filter_is_exact_and_only_that_section(tmp_path, records, vectors, brute, kind):
    batch = records(60, sections=3)
    in_s1 = {r.place_id: r.descriptor for r in batch if r.section == "s1"}
    with open_store(tmp_path, kind) as store:
        store.add(batch)
        queries = vectors(8, 4)
        results = store.search(queries, k=4, section="s1")
        assert store.search(queries, k=4, section="nope") == [[], [], [], []]
    for query, hits in zip(queries, results, strict=True):
        assert as_pairs(hits) == reference(in_s1, query, 4, brute)


@pytest.mark.parametrize("kind", sorted(INDEX_KINDS))
def test_deleted_places_never_come_back(tmp_path, records, brute, kind):
    batch = records(40, sections=2)
    with open_store(tmp_path, kind) as store:
        store.add(batch)
        store.delete("p0004")
        store.delete_section("s1")  # every odd id
        live = {r.place_id: r.descriptor for r in batch if r.section == "s0" and r.place_id != "p0004"}
        if kind != "flat":
            assert store.info()["params"]["tombstones"] == 21
        # Query exactly at deleted places: the nearest live ones must come back instead, k of them.
        queries = np.stack([batch[4].descriptor, batch[7].descriptor, batch[0].descriptor])
        results = store.search(queries, k=10)
        filtered = store.search(queries, k=10, section="s0")
        assert store.count() == len(live) == 19
    for query, hits, sec_hits in zip(queries, results, filtered, strict=True):
        assert as_pairs(hits) == reference(live, query, 10, brute)
        assert as_pairs(sec_hits) == as_pairs(hits)
    assert results[2][0].place_id == "p0000"


def test_k_larger_than_store_returns_all(tmp_path, records):
    with PlaceStore(tmp_path, DIM, SHA) as store:
        assert store.search(np.zeros((2, DIM), np.float32), k=3) == [[], []]
        store.add(records(4))
        hits = store.search(records(1)[0].descriptor[None], k=100)[0]
    assert len(hits) == 4
    assert [h.distance for h in hits] == sorted(h.distance for h in hits)


def test_query_validation(tmp_path):
    with PlaceStore(tmp_path, DIM, SHA) as store:
        with pytest.raises(DescriptorMismatchError):
            store.search(np.zeros((1, DIM + 1), np.float32), k=1)
        with pytest.raises(DescriptorMismatchError):
            store.search(np.zeros(DIM, np.float32), k=1)
        with pytest.raises(ValueError):
            store.search(np.full((1, DIM), np.nan, np.float32), k=1)
        for bad_k in (0, -1, 2.5, True):
            with pytest.raises(ValueError):
                store.search(np.zeros((1, DIM), np.float32), k=bad_k)


def test_switches_to_hnsw_past_flat_max_and_records_params(tmp_path, records):
    with PlaceStore(tmp_path, DIM, SHA, flat_max=10, ann="hnsw", hnsw_m=12, ef_search=40) as store:
        store.add(records(10))
        assert store.info()["index_type"] == "flat"
        store.add(records(1, start=10))
        info = store.info()
    assert info["index_type"] == "hnsw"
    assert info["backend"] == "faiss" and info["places"] == 11 and info["dim"] == DIM
    assert info["checkpoint_sha256"] == SHA
    assert info["params"]["hnsw_m"] == 12 and info["params"]["ef_search"] == 40
    assert info["params"]["flat_max"] == 10


def test_switches_to_ivf_past_flat_max_and_retrains_as_it_grows(tmp_path, records, vectors):
    with PlaceStore(tmp_path, DIM, SHA, flat_max=10, ivf_min_places=16) as store:
        store.add(records(12))
        assert store.info()["index_type"] == "flat"  # past flat_max but too few to train cells
        store.add(records(8, start=12))
        info = store.info()
        assert info["index_type"] == "ivf" and info["params"]["ann"] == "ivf"
        assert info["params"]["ivf_nlist"] == 1 and info["params"]["ivf_nprobe"] == 1
        assert info["params"]["ivf_codes"] == "IVF1,PQ8x4fs,RFlat"
        batch = records(200, start=20, seed=3)
        store.add(batch)  # 220 places: cells sized for 20 are too coarse -> re-trained
        assert store.info()["params"]["ivf_nlist"] == 220 // 39
        revisit = batch[57].descriptor + 0.01 * vectors(9, 1)[0]
        assert store.search(revisit[None], k=3)[0][0].place_id == batch[57].place_id


def test_ann_flat_stays_exact_at_any_size(tmp_path, records):
    with PlaceStore(tmp_path, DIM, SHA, flat_max=5, ann="flat") as store:
        store.add(records(20))
        assert store.info()["index_type"] == "flat"
    with pytest.raises(ValueError, match="ann"):
        PlaceStore(tmp_path / "x", DIM, SHA, ann="ivf-magic")


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_rebuild_drops_tombstones_and_keeps_answers(tmp_path, records, vectors, kind):
    with open_store(tmp_path, kind) as store:
        store.add(records(30))
        store.delete_section("s0")
        before = [as_pairs(h) for h in store.search(vectors(3, 4), k=3)]
        assert store.info()["params"]["tombstones"] == 15
        report = store.rebuild()
        assert report["places"] == 15
        assert store.info()["params"]["tombstones"] == 0
        assert [as_pairs(h) for h in store.search(vectors(3, 4), k=3)] == before
