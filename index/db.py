"""SQLite side of the place store: schema, connections, and record <-> row conversion.

SQLite is the source of truth. Settings, and why:

* ``journal_mode=WAL``: readers never block the writer or each other, and a commit is one append to
  the WAL, so a kill -9 at any moment leaves either the whole transaction or none of it.
* ``synchronous=FULL``: the WAL is fsynced at every commit, so an acknowledged place also survives
  power loss, not only a process crash (NORMAL would be crash-safe but may lose the last commits on
  power loss). The cost is one fsync per commit, amortised by batch enrollment.
* ``busy_timeout``: a second writer (another process) waits instead of failing at once.
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np

from index.types import PlaceRecord, StorageUnavailableError

SCHEMA_VERSION = 1
DB_FILENAME = "places.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS places (
    seq               INTEGER PRIMARY KEY,      -- the FAISS id, new on every create or replace
    place_id          TEXT NOT NULL UNIQUE,
    section           TEXT NOT NULL,
    x                 REAL NOT NULL,
    y                 REAL NOT NULL,
    z                 REAL NOT NULL,
    yaw               REAL NOT NULL,
    rig_id            TEXT,
    timestamp         TEXT,
    tags              TEXT NOT NULL,            -- JSON object of str -> str
    frame_sha256      TEXT NOT NULL,
    descriptor        BLOB NOT NULL,            -- float32 little-endian, dim values
    checkpoint_sha256 TEXT NOT NULL,
    created_at        REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS places_by_section ON places (section, place_id);
CREATE TABLE IF NOT EXISTS rigs (
    rig_id     TEXT PRIMARY KEY,
    calib      TEXT NOT NULL,                   -- JSON, calib.json form
    updated_at REAL NOT NULL
);
"""

PLACE_COLUMNS = (
    "seq, place_id, section, x, y, z, yaw, rig_id, timestamp, tags, frame_sha256, descriptor, created_at"
)


def connect(path: Path, *, read_only: bool = False, read_only_fs: bool = False) -> sqlite3.Connection:
    """A connection with the store's pragmas. ``check_same_thread=False``: the store guards use itself.

    ``read_only_fs``: the file system is read-only, so SQLite may not create ``-wal``/``-shm`` files:
    ``mode=ro`` reads a WAL left by a crash (SQLite >= 3.22), ``immutable=1`` a cleanly closed database.
    """
    target: str | Path = path
    if read_only_fs:
        wal_left = Path(f"{path}-wal").exists() and Path(f"{path}-shm").exists()
        target = Path(path).resolve().as_uri() + ("?mode=ro" if wal_left else "?immutable=1")
    try:
        conn = sqlite3.connect(
            target, timeout=10.0, isolation_level=None, check_same_thread=False, uri=read_only_fs
        )
        conn.execute("PRAGMA busy_timeout = 10000")
        if read_only:
            conn.execute("PRAGMA query_only = 1")
        else:
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StorageUnavailableError(f"{path}: SQLite refused WAL mode (got {mode!r})")
            conn.execute("PRAGMA synchronous = FULL")
    except sqlite3.Error as exc:
        raise storage_error(exc, f"cannot open the place database {path}") from exc
    return conn


def storage_error(exc: sqlite3.Error, action: str) -> StorageUnavailableError:
    """Wrap an SQLite failure (disk full, read-only, I/O error, locked) in an actionable store error."""
    text = str(exc)
    hint = ""
    lowered = text.lower()
    if "full" in lowered:
        hint = " (free disk space in the data directory, then retry)"
    elif "readonly" in lowered or "read-only" in lowered:
        hint = " (the data directory or database file is read-only; fix its permissions)"
    elif "locked" in lowered or "busy" in lowered:
        hint = " (another process holds the database; is a second server using the same data dir?)"
    return StorageUnavailableError(f"{action}: {text}{hint}")


SCHEMA_STATEMENTS = tuple(part.strip() for part in _SCHEMA.split(";") if part.strip())


def read_meta(conn: sqlite3.Connection) -> dict[str, str]:
    return dict(conn.execute("SELECT key, value FROM meta").fetchall())


def write_meta(conn: sqlite3.Connection, values: dict[str, str | int]) -> None:
    conn.executemany(
        "INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        [(key, str(value)) for key, value in values.items()],
    )


def descriptor_to_blob(descriptor: np.ndarray) -> bytes:
    return np.ascontiguousarray(descriptor, dtype="<f4").tobytes()


def blob_to_descriptor(blob: bytes, dim: int) -> np.ndarray:
    vector = np.frombuffer(blob, dtype="<f4")
    if vector.shape != (dim,):
        raise StorageUnavailableError(
            f"a stored descriptor has {vector.size} values, the store's dim is {dim}"
        )
    return vector.astype(np.float32)  # copy: frombuffer views are read-only


def record_to_row(
    record: PlaceRecord, seq: int, checkpoint_sha256: str, created_at: float | None = None
) -> tuple:
    """Column values in :data:`PLACE_COLUMNS` order plus the checkpoint sha at the end."""
    return (
        seq,
        record.place_id,
        record.section,
        float(record.x),
        float(record.y),
        float(record.z),
        float(record.yaw),
        record.rig_id,
        record.timestamp,
        json.dumps(record.tags, sort_keys=True),
        record.frame_sha256,
        descriptor_to_blob(record.descriptor),
        time.time() if created_at is None else created_at,
        checkpoint_sha256,
    )


def row_to_record(row: tuple, dim: int) -> PlaceRecord:
    """A :class:`PlaceRecord` from a row selected with :data:`PLACE_COLUMNS`."""
    seq, place_id, section, x, y, z, yaw, rig_id, timestamp, tags, frame_sha, blob, created_at = row
    return PlaceRecord(
        place_id=place_id,
        section=section,
        x=x,
        y=y,
        z=z,
        yaw=yaw,
        descriptor=blob_to_descriptor(blob, dim),
        frame_sha256=frame_sha,
        rig_id=rig_id,
        timestamp=timestamp,
        tags=json.loads(tags),
        seq=seq,
        created_at=created_at,
    )
