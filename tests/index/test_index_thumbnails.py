"""index/thumbnails.py: the per-place JPEG side store (bytes are opaque here)."""

from __future__ import annotations

from index.thumbnails import THUMBNAILS_FILENAME, ThumbnailStore


def test_put_get_replace_and_delete(tmp_path):
    store = ThumbnailStore(tmp_path)
    assert store.put_many([("a", "s1", "sha-a", b"jpeg-a"), ("b", "s1", "sha-b", b"jpeg-b")]) == 2
    store.put_many([("c", "s2", "sha-c", b"jpeg-c")])
    assert store.get("a") == b"jpeg-a" and store.get("missing") is None
    store.put_many([("a", "s1", "sha-a2", b"jpeg-a-new")])  # a replaced place gets its new preview
    assert store.get("a") == b"jpeg-a-new"
    assert store.delete("a") == 1 and store.get("a") is None
    assert store.delete_section("s1") == 1 and store.get("b") is None
    assert store.get("c") == b"jpeg-c"
    store.close()


def test_stats_count_bytes_and_survive_reopen(tmp_path):
    store = ThumbnailStore(tmp_path)
    store.put_many([("a", "s", "x", b"\xff" * 1000), ("b", "s", "y", b"\xff" * 500)])
    stats = store.stats()
    assert stats["count"] == 2 and stats["jpeg_bytes"] == 1500 and stats["file_bytes"] >= 1500
    store.close()
    reopened = ThumbnailStore(tmp_path)
    assert reopened.get("b") == b"\xff" * 500
    assert (tmp_path / THUMBNAILS_FILENAME).is_file()
    reopened.close()


def test_prune_drops_thumbnails_of_places_that_are_gone(tmp_path):
    store = ThumbnailStore(tmp_path)
    store.put_many([(f"p{i}", "s", "sha", b"j") for i in range(7)])
    enrolled = {"p1", "p4"}
    asked: list[list[str]] = []

    def still_enrolled(ids: list[str]) -> list[str]:
        asked.append(ids)
        return [i for i in ids if i in enrolled]

    assert store.prune(still_enrolled, chunk=3) == 5
    assert [len(ids) for ids in asked] == [3, 3, 1]
    assert store.stats()["count"] == 2 and store.get("p4") == b"j"
    store.close()
