"""Small per-place preview images (JPEG bytes), in their own SQLite file beside the place store.

Kept apart from ``places.sqlite3`` so the place store's schema and any other backend of it stay as
they are: the service writes a thumbnail after a place is enrolled and deletes it with the place or
its section. The bytes are opaque here (nothing in index/ knows about images); the service makes
them. A thumbnail whose place is gone (a crash between the two deletes) is never served, because the
route looks the place up first, and ``prune`` drops such leftovers at start.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

THUMBNAILS_FILENAME = "thumbnails.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS thumbnails (
    place_id     TEXT PRIMARY KEY,
    section      TEXT NOT NULL,
    frame_sha256 TEXT NOT NULL,
    jpeg         BLOB NOT NULL,
    created_at   REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS thumbnails_by_section ON thumbnails (section);
"""


class ThumbnailStore:
    """place_id -> JPEG bytes. One connection guarded by a lock: callers come from a small thread pool."""

    def __init__(self, data_dir: str | Path) -> None:
        self.path = Path(data_dir) / THUMBNAILS_FILENAME
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=NORMAL")  # a lost thumbnail is only a missing preview
        self._conn.executescript(_SCHEMA)

    def put_many(self, items: Iterable[tuple[str, str, str, bytes]]) -> int:
        """Insert or replace (place_id, section, frame_sha256, jpeg) rows in one transaction."""
        rows = [(pid, section, sha, sqlite3.Binary(jpeg), time.time()) for pid, section, sha, jpeg in items]
        if not rows:
            return 0
        with self._lock:
            self._conn.execute("BEGIN")
            try:
                self._conn.executemany(
                    "INSERT OR REPLACE INTO thumbnails (place_id, section, frame_sha256, jpeg, created_at) "
                    "VALUES (?, ?, ?, ?, ?)",
                    rows,
                )
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")
        return len(rows)

    def get(self, place_id: str) -> bytes | None:
        with self._lock:
            row = self._conn.execute("SELECT jpeg FROM thumbnails WHERE place_id = ?", (place_id,)).fetchone()
        return None if row is None else bytes(row[0])

    def delete(self, place_id: str) -> int:
        with self._lock:
            return self._conn.execute("DELETE FROM thumbnails WHERE place_id = ?", (place_id,)).rowcount

    def delete_section(self, section: str) -> int:
        with self._lock:
            return self._conn.execute("DELETE FROM thumbnails WHERE section = ?", (section,)).rowcount

    def prune(self, enrolled: Callable[[list[str]], Iterable[str]], chunk: int = 500) -> int:
        """Drop thumbnails of places no longer enrolled (``enrolled(ids)`` says which still are)."""
        with self._lock:
            held = [row[0] for row in self._conn.execute("SELECT place_id FROM thumbnails ORDER BY place_id")]
        gone: list[str] = []
        for start in range(0, len(held), chunk):
            ids = held[start : start + chunk]
            alive = set(enrolled(ids))
            gone.extend(pid for pid in ids if pid not in alive)
        with self._lock:
            self._conn.executemany("DELETE FROM thumbnails WHERE place_id = ?", [(pid,) for pid in gone])
        return len(gone)

    def stats(self) -> dict:
        """Count, JPEG bytes and the file's bytes on disk (database + WAL), for /v1/info."""
        with self._lock:
            count, jpeg_bytes = self._conn.execute(
                "SELECT COUNT(*), COALESCE(SUM(LENGTH(jpeg)), 0) FROM thumbnails"
            ).fetchone()
        files = [self.path, self.path.with_name(self.path.name + "-wal")]
        disk = sum(f.stat().st_size for f in files if f.exists())
        return {"count": int(count), "jpeg_bytes": int(jpeg_bytes), "file_bytes": int(disk)}

    def close(self) -> None:
        with self._lock:
            self._conn.close()
