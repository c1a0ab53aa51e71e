"""Concurrent searches and writes from threads: no exception, no half batch seen, consistent counts."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from index.rwlock import ReadWriteLock
from index.store import PlaceStore
from index.types import PlaceRecord

DIM = 16
SHA = "a" * 64
BATCH = 8
BATCHES = 40


def batch_centre(batch: int) -> np.ndarray:
    vector = np.random.default_rng(batch).standard_normal(DIM).astype(np.float32)
    return vector / np.linalg.norm(vector)


def batch_records(batch: int) -> list[PlaceRecord]:
    """BATCH places packed tightly around one centre, far (~1.4) from every other batch."""
    centre = batch_centre(batch)
    records = []
    for i in range(BATCH):
        vector = centre.copy()
        vector[i] += 1e-3
        records.append(PlaceRecord(f"b{batch:03d}-{i}", f"batch{batch}", 0.0, 0.0, vector, f"f{batch}-{i}"))
    return records


# flat_max=100 makes the flat -> ANN switch (and, for IVF, re-training as the store grows) happen while
# searches are running.
KINDS = {"hnsw": {"ann": "hnsw"}, "ivf": {"ann": "ivf", "ivf_min_places": 100}}


@pytest.mark.parametrize("kind", KINDS)
def test_parallel_search_and_writes(tmp_path, kind):
    store = PlaceStore(tmp_path, DIM, SHA, flat_max=100, snapshot_every=50, **KINDS[kind])
    current = [0]
    errors: list[BaseException] = []
    seen_sizes: list[int] = []
    stop = threading.Event()
    created, deleted = [0], [0]

    def writer() -> None:
        try:
            for batch in range(BATCHES):
                current[0] = batch
                created[0] += sum(o.status == "created" for o in store.add(batch_records(batch)))
                if batch % 4 == 3:
                    deleted[0] += store.delete_section(f"batch{batch - 2}")
        except BaseException as exc:
            errors.append(exc)
        finally:
            stop.set()

    def searcher(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            while not stop.is_set():
                batch = max(0, current[0] - int(rng.integers(0, 3)))
                hits = store.search(batch_centre(batch)[None], k=BATCH)[0]
                members = sum(h.place_id.startswith(f"b{batch:03d}-") for h in hits)
                seen_sizes.append(members)
                assert members in (0, BATCH), f"search saw {members} of {BATCH} places of batch {batch}"
                distances = [h.distance for h in hits]
                assert distances == sorted(distances)
                store.info()
                store.get(f"b{batch:03d}-0")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=writer)] + [
        threading.Thread(target=searcher, args=(s,)) for s in range(3)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    try:
        assert not errors, errors
        assert created[0] == BATCHES * BATCH
        assert deleted[0] == (BATCHES // 4) * BATCH
        expected = created[0] - deleted[0]
        assert store.count() == expected
        assert sum(n for _, n in store.sections()) == expected
        assert store.info()["index_type"] == kind
        assert BATCH in seen_sizes  # searchers did overlap with the writes
    finally:
        store.close()
    with PlaceStore(tmp_path, DIM, SHA, flat_max=100, **KINDS[kind]) as reopened:
        assert reopened.count() == expected


def test_rwlock_excludes_writer_from_readers():
    lock = ReadWriteLock()
    inside = {"readers": 0, "writers": 0}
    violations: list[str] = []
    guard = threading.Lock()

    def reader() -> None:
        for _ in range(300):
            with lock.read():
                with guard:
                    inside["readers"] += 1
                    if inside["writers"]:
                        violations.append("reader with writer")
                with guard:
                    inside["readers"] -= 1

    def writer() -> None:
        for _ in range(300):
            with lock.write():
                with guard:
                    inside["writers"] += 1
                    if inside["readers"] or inside["writers"] > 1:
                        violations.append("writer not alone")
                with guard:
                    inside["writers"] -= 1

    threads = [threading.Thread(target=reader) for _ in range(3)] + [
        threading.Thread(target=writer) for _ in range(2)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not violations
    assert inside == {"readers": 0, "writers": 0}
