"""PlaceStore: SQLite (WAL) is the truth for places and rigs; FAISS is a derived, snapshotted cache.

Durability: ``add`` / ``delete`` commit one SQLite transaction (synchronous=FULL) before they return,
and only then update the in-memory index, so an acknowledged write survives kill -9 and a batch is all
or nothing. At open the latest snapshot is loaded and rows with a higher seq are replayed; a snapshot
that is missing, truncated, corrupted or written for another store is discarded and the index rebuilt.

Concurrency (one process per data directory, enforced with a lock file):

* writes (add, delete, put_rig, snapshot, rebuild) are serialised by one writer mutex and use one
  SQLite connection;
* reads (get, list, sections, get_rig) take a connection from a small pool (each used by one thread at
  a time; ``check_same_thread=False`` because threads change), so they run in parallel with the writer
  thanks to WAL;
* searches share the FAISS index under a reader/writer lock; an index mutation takes it exclusively,
  so a search sees a batch entirely or not at all. Rebuilds, the flat -> ANN switch and IVF re-training
  build the new index while searches continue on the old one, then swap it in under the exclusive lock.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import logging
import os
import queue
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index import db
from index.ann import AnnConfig, PlaceIndex
from index.base import check_checkpoint, validate_queries, validate_records
from index.rwlock import ReadWriteLock
from index.snapshot import SnapshotError, SnapshotHeader, read_snapshot, remove_stale_temps, write_snapshot
from index.types import (
    AddOutcome,
    ConflictError,
    DescriptorMismatchError,
    Hit,
    PlaceRecord,
    StorageUnavailableError,
    StoreError,
)

logger = logging.getLogger("prfusion.index")

SNAPSHOT_FILENAME = "index.snapshot"
SNAPSHOT_BACKOFF_S = 30.0  # first wait after a failed periodic snapshot, doubled up to the max
SNAPSHOT_BACKOFF_MAX_S = 900.0
LOCK_FILENAME = "store.lock"
MAX_PAGE = 1000
_SQL_CHUNK = 500  # host parameters per IN (...) query
_REPLAY_CHUNK = 20_000
COMPACT_MIN_TOMBSTONES = 1_000
COMPACT_RATIO = 0.3


class _ReaderPool:
    """Read-only connections handed to one thread at a time; grows to the peak number of readers."""

    def __init__(self, path: Path, read_only_fs: bool = False) -> None:
        self._path = path
        self._read_only_fs = read_only_fs
        self._idle: queue.SimpleQueue[sqlite3.Connection] = queue.SimpleQueue()
        self._all: list[sqlite3.Connection] = []
        self._lock = threading.Lock()

    @contextmanager
    def connection(self) -> Iterator[sqlite3.Connection]:
        try:
            conn = self._idle.get_nowait()
        except queue.Empty:
            conn = db.connect(self._path, read_only=True, read_only_fs=self._read_only_fs)
            with self._lock:
                self._all.append(conn)
        try:
            yield conn
        finally:
            self._idle.put(conn)

    def close(self) -> None:
        with self._lock:
            for conn in self._all:
                conn.close()
            self._all.clear()


def _lock_shared_read_only(data_dir: Path) -> int:
    """A shared lock on a read-only data directory: no writer can hold it, readers may share it."""
    path = data_dir / LOCK_FILENAME
    fd = os.open(path if path.exists() else data_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        raise StorageUnavailableError(f"the place store in {data_dir} is locked by a writer") from exc
    return fd


def _lock_data_dir(data_dir: Path) -> int:
    """Hold an exclusive lock on the data directory: two processes would keep diverging indexes."""
    try:
        fd = os.open(data_dir / LOCK_FILENAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise StorageUnavailableError(f"cannot open the lock file in {data_dir}: {exc}") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        raise StorageUnavailableError(
            f"the place store in {data_dir} is already open in another process (or another PlaceStore "
            "in this one); stop it or use a different data directory"
        ) from exc
    return fd


class PlaceStore:
    """Durable place database with L2 descriptor search; see the module docstring for the guarantees."""

    shared = False  # one process per data directory (the lock file): caches of its reads stay valid

    def __init__(
        self,
        data_dir: str | Path,
        dim: int,
        checkpoint_sha256: str,
        *,
        flat_max: int = 50_000,
        snapshot_every: int = 5_000,
        ann: str = "ivf",
        hnsw_m: int = 32,
        ef_construction: int = 200,
        ef_search: int = 128,
        ivf_nlist: int = 0,
        ivf_nprobe: int = 0,
        ivf_min_places: int = 1_000,
        exact_section_max: int = 20_000,
    ) -> None:
        if int(dim) <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        if not isinstance(checkpoint_sha256, str) or not checkpoint_sha256:
            raise ValueError("checkpoint_sha256 must be the non-empty sha256 of the model checkpoint")
        self.data_dir = Path(data_dir)
        self.dim = int(dim)
        self.checkpoint_sha256 = checkpoint_sha256
        self.snapshot_every = int(snapshot_every)
        self._snapshot_retry_at = 0.0  # monotonic time before which no periodic snapshot is tried
        self._snapshot_backoff_s = 0.0
        self._config = AnnConfig(
            flat_max=flat_max,
            ann=ann,
            hnsw_m=hnsw_m,
            ef_construction=ef_construction,
            ef_search=ef_search,
            ivf_nlist=ivf_nlist,
            ivf_nprobe=ivf_nprobe,
            ivf_min_places=ivf_min_places,
            exact_section_max=exact_section_max,
        )
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageUnavailableError(f"cannot create the data directory {self.data_dir}: {exc}") from exc
        self._db_path = self.data_dir / db.DB_FILENAME
        self._snapshot_path = self.data_dir / SNAPSHOT_FILENAME
        # A read-only data directory (read-only mount, or permissions) opens the store read-only:
        # searches and reads are served, every write is a StorageUnavailableError (503).
        self.read_only = not os.access(self.data_dir, os.W_OK) and self._db_path.exists()
        self._lock_fd = (
            _lock_shared_read_only(self.data_dir) if self.read_only else _lock_data_dir(self.data_dir)
        )
        self._closed = False
        self._write_lock = threading.Lock()
        self._index_lock = ReadWriteLock()
        self._writer: sqlite3.Connection | None = None
        self._readers: _ReaderPool | None = None
        try:
            self._readers = _ReaderPool(self._db_path, read_only_fs=self.read_only)
            if self.read_only:
                with self._read_conn() as conn:
                    self._last_seq = self._check_meta(db.read_meta(conn))
                logger.warning("%s is read-only: serving reads, refusing writes", self.data_dir)
            else:
                self._writer = db.connect(self._db_path)
                self._last_seq = self._init_meta()
                remove_stale_temps(self._snapshot_path)
            self._snapshot_seq = 0
            self._index = self._load_index()
        except BaseException:
            self._release()
            raise

    # ---- open ------------------------------------------------------------------------------------
    def _init_meta(self) -> int:
        """Create the schema and meta on first open; refuse a store of another dim or checkpoint."""
        conn = self._conn()
        try:
            conn.execute("BEGIN IMMEDIATE")
            for statement in db.SCHEMA_STATEMENTS:
                conn.execute(statement)
            meta = db.read_meta(conn)
            if not meta:
                db.write_meta(
                    conn,
                    {
                        "schema_version": db.SCHEMA_VERSION,
                        "dim": self.dim,
                        "checkpoint_sha256": self.checkpoint_sha256,
                        "last_seq": 0,
                        "store_id": uuid.uuid4().hex,
                        "created_at": time.time(),
                    },
                )
                meta = db.read_meta(conn)
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            self._rollback()
            raise db.storage_error(exc, f"cannot initialise the place database {self._db_path}") from exc
        return self._check_meta(meta)

    def _check_meta(self, meta: dict[str, str]) -> int:
        """The store's last seq; refuses a store of another schema, dim or checkpoint."""
        if not meta:
            raise StorageUnavailableError(f"{self._db_path} holds no place store (empty meta table)")
        if int(meta.get("schema_version", -1)) != db.SCHEMA_VERSION:
            raise StoreError(
                f"{self._db_path} has schema version {meta.get('schema_version')}, this code needs "
                f"{db.SCHEMA_VERSION}; migrate it or use a new data directory"
            )
        if int(meta["dim"]) != self.dim:
            raise DescriptorMismatchError(
                f"the place store in {self.data_dir} holds {meta['dim']}-d descriptors but the model makes "
                f"{self.dim}-d ones; re-embed the places into a new data directory instead of mixing them"
            )
        if meta["checkpoint_sha256"] != self.checkpoint_sha256:
            built, running = meta["checkpoint_sha256"][:12], self.checkpoint_sha256[:12]
            raise DescriptorMismatchError(
                f"the place store in {self.data_dir} was built with checkpoint {built}… but the service "
                f"runs checkpoint {running}…; descriptors of different checkpoints are not comparable: "
                "re-embed the places into a new data directory"
            )
        self.store_id = meta["store_id"]
        return int(meta["last_seq"])

    def _load_index(self) -> PlaceIndex:
        labels = self._read_labels()
        try:
            index = self._index_from_snapshot(labels)
        except SnapshotError as exc:
            if self._snapshot_path.exists() or labels:
                logger.warning(
                    "discarding the index snapshot: %s; rebuilding from SQLite (%d places)", exc, len(labels)
                )
            else:
                logger.info("new place store in %s", self.data_dir)
            index = self._build_from_db(len(labels))
        else:
            if index.index_type == "flat" and self._config.index_type_for(index.live_count) != "flat":
                index = self._rebuilt_from(index)
            elif index.index_type != "flat" and index.index_type != self._config.ann:
                logger.warning(
                    "snapshot index is %s but the store is configured %s; rebuilding",
                    index.index_type,
                    self._config.ann,
                )
                index = self._build_from_db(len(labels))
        return index

    def _read_labels(self) -> dict[int, tuple[str, str]]:
        with self._read_conn() as conn:
            rows = conn.execute("SELECT seq, place_id, section FROM places").fetchall()
        return {seq: (place_id, section) for seq, place_id, section in rows}

    def _index_from_snapshot(self, labels: dict[int, tuple[str, str]]) -> PlaceIndex:
        """The snapshot's index brought up to date with SQLite, or SnapshotError if it cannot be trusted."""
        header, payload = read_snapshot(self._snapshot_path)
        if header.dim != self.dim or header.checkpoint_sha256 != self.checkpoint_sha256:
            raise SnapshotError(
                f"snapshot was written for dim {header.dim} / checkpoint {header.checkpoint_sha256[:12]}…, "
                f"not this store's dim {self.dim} / checkpoint {self.checkpoint_sha256[:12]}…"
            )
        if header.store_id != self.store_id:
            raise SnapshotError(f"snapshot belongs to another store (id {header.store_id[:8]}…)")
        if header.last_seq > self._last_seq:
            raise SnapshotError(f"snapshot seq {header.last_seq} is ahead of the database ({self._last_seq})")
        try:
            index = PlaceIndex.from_bytes(payload, self.dim, self._config)
        except (RuntimeError, ValueError) as exc:
            raise SnapshotError(f"snapshot index cannot be read: {exc}") from exc
        stored = set(index.stored_ids().tolist())
        if stored and max(stored) > header.last_seq:
            raise SnapshotError("snapshot holds ids above its own last seq (foreign or damaged)")
        covered = {seq: label for seq, label in labels.items() if seq <= header.last_seq}
        missing = covered.keys() - stored
        if missing:
            raise SnapshotError(f"snapshot lacks {len(missing)} places that SQLite holds at or below its seq")
        self._spot_check(index, sorted(covered))
        index.attach_labels(covered)
        stale = sorted(stored - covered.keys())
        index.forget(stale)
        replayed = self._replay(index, header.last_seq)
        self._snapshot_seq = header.last_seq
        logger.info(
            "loaded index snapshot at seq %d (%s); replayed %d newer places, dropped %d deleted",
            header.last_seq,
            index.index_type,
            replayed,
            len(stale),
        )
        return index

    def _spot_check(self, index: PlaceIndex, seqs: list[int], samples: int = 64) -> None:
        """Compare a spread of the snapshot's vectors with SQLite: catches a stale or swapped snapshot."""
        if not seqs:
            return
        picks = sorted({seqs[i] for i in np.linspace(0, len(seqs) - 1, min(samples, len(seqs))).astype(int)})
        marks = ", ".join("?" * len(picks))
        with self._read_conn() as conn:
            rows = conn.execute(
                f"SELECT seq, descriptor FROM places WHERE seq IN ({marks})", picks
            ).fetchall()
        expected = {seq: db.blob_to_descriptor(blob, self.dim) for seq, blob in rows}
        got = index.vectors_of(np.asarray(picks, dtype=np.int64))
        for seq, vector in zip(picks, got, strict=True):
            if not np.array_equal(vector, expected[seq]):
                raise SnapshotError(f"snapshot descriptor of seq {seq} differs from SQLite (stale snapshot)")

    def _replay(self, index: PlaceIndex, after_seq: int) -> int:
        """Add every row with seq > after_seq to ``index``; returns how many."""
        replayed = 0
        with self._read_conn() as conn:
            cursor = conn.execute(
                "SELECT seq, place_id, section, descriptor FROM places WHERE seq > ? ORDER BY seq",
                (after_seq,),
            )
            while rows := cursor.fetchmany(_REPLAY_CHUNK):
                vectors = np.stack([db.blob_to_descriptor(row[3], self.dim) for row in rows])
                index.add([r[0] for r in rows], vectors, [r[1] for r in rows], [r[2] for r in rows])
                replayed += len(rows)
        return replayed

    def _build_from_db(self, places: int) -> PlaceIndex:
        """A fresh index of every place in SQLite, of the type the store's size calls for.

        Flat and HNSW are filled chunk by chunk; IVF is trained on the vectors it holds, so those are
        read whole first."""
        started = time.perf_counter()
        index_type = self._config.index_type_for(places)
        index = PlaceIndex(self.dim, self._config, index_type=index_type) if index_type != "ivf" else None
        chunks: list[tuple[list[int], np.ndarray, list[str], list[str]]] = []
        bar = tqdm(total=places, desc="rebuild index", unit="place", disable=places < 100_000)
        with bar, self._read_conn() as conn:
            cursor = conn.execute("SELECT seq, place_id, section, descriptor FROM places ORDER BY seq")
            while rows := cursor.fetchmany(_REPLAY_CHUNK):
                vectors = np.stack([db.blob_to_descriptor(row[3], self.dim) for row in rows])
                chunk = ([r[0] for r in rows], vectors, [r[1] for r in rows], [r[2] for r in rows])
                if index is None:
                    chunks.append(chunk)
                else:
                    index.add(*chunk)
                bar.update(len(rows))
        if index is None:
            index = PlaceIndex.build(
                self.dim,
                self._config,
                np.asarray([seq for c in chunks for seq in c[0]], dtype=np.int64),
                np.concatenate([c[1] for c in chunks]),
                [pid for c in chunks for pid in c[2]],
                [sec for c in chunks for sec in c[3]],
                index_type="ivf",
            )
        self._snapshot_seq = 0
        logger.info(
            "built %s index of %d places from SQLite in %.2f s",
            index.index_type,
            index.live_count,
            time.perf_counter() - started,
        )
        return index

    def _rebuilt_from(self, old: PlaceIndex) -> PlaceIndex:
        """A new index of the type the current size calls for, from ``old``'s live entries (no SQLite)."""
        started = time.perf_counter()
        seqs, vectors, place_ids, sections = old.live_entries()
        new = PlaceIndex.build(self.dim, self._config, seqs, vectors, place_ids, sections)
        logger.info(
            "re-indexed %d places: %s -> %s (%d tombstones dropped) in %.2f s",
            len(seqs),
            old.index_type,
            new.index_type,
            old.tombstone_count,
            time.perf_counter() - started,
        )
        return new

    # ---- connections -----------------------------------------------------------------------------
    def _conn(self) -> sqlite3.Connection:
        if self.read_only and not self._closed:
            raise StorageUnavailableError(
                f"the data directory {self.data_dir} is read-only: queries and reads are served, writes are "
                "refused; make it writable and restart the service"
            )
        if self._closed or self._writer is None:
            raise StoreError("the place store is closed")
        return self._writer

    @contextmanager
    def _read_conn(self) -> Iterator[sqlite3.Connection]:
        if self._closed or self._readers is None:
            raise StoreError("the place store is closed")
        try:
            with self._readers.connection() as conn:
                yield conn
        except sqlite3.Error as exc:
            raise db.storage_error(exc, "cannot read the place database") from exc

    def _rollback(self) -> None:
        if self._writer is not None and self._writer.in_transaction:
            try:
                self._writer.execute("ROLLBACK")
            except sqlite3.Error:
                logger.exception("rollback failed")

    @contextmanager
    def _transaction(self, action: str) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT on the writer connection; rollback on any error. Hold _write_lock."""
        conn = self._conn()
        try:
            conn.execute("BEGIN IMMEDIATE")
            yield conn
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            self._rollback()
            raise db.storage_error(exc, action) from exc
        except BaseException:
            self._rollback()
            raise

    def _release(self) -> None:
        if self._readers is not None:
            self._readers.close()
        if self._writer is not None:
            self._writer.close()
        if self._lock_fd >= 0:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = -1

    def close(self) -> None:
        """Close connections and release the data directory. Waits for a write in progress."""
        with self._write_lock:
            if self._closed:
                return
            self._closed = True
            self._release()

    def ping(self) -> None:
        """The embedded store is up exactly while it is open."""
        if self._closed:
            raise StoreError("the place store is closed")

    def __enter__(self) -> PlaceStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- places ------------------------------------------------------------------------------------
    def count(self) -> int:
        """Places searchable now (equal to SQLite's count once each write returns)."""
        with self._index_lock.read():
            return self._index.live_count

    def add(
        self, records: list[PlaceRecord], replace: bool = False, *, checkpoint_sha256: str | None = None
    ) -> list[AddOutcome]:
        """Enroll a batch, all or nothing, committed before returning; see the class doc for statuses.

        ``checkpoint_sha256``, when given, is the checkpoint that made these descriptors; a different
        one than the store's is refused.
        """
        self._check_checkpoint(checkpoint_sha256)
        if not records:
            return []
        vectors = self._validate_records(records)
        with self._write_lock:
            outcomes, removed_seqs = self._commit_places(records, vectors, replace)
            fresh = [o for o in outcomes if o.status != "unchanged"]
            if fresh or removed_seqs:
                self._apply(
                    removed_seqs,
                    [o.place.seq for o in fresh],
                    np.stack([o.place.descriptor for o in fresh]) if fresh else None,
                    [o.place.place_id for o in fresh],
                    [o.place.section for o in fresh],
                )
            self._maybe_snapshot()
        return outcomes

    def _commit_places(
        self, records: Sequence[PlaceRecord], vectors: np.ndarray, replace: bool
    ) -> tuple[list[AddOutcome], list[int]]:
        now = time.time()
        outcomes: list[AddOutcome] = []
        removed: list[int] = []
        rows: list[tuple] = []
        next_seq = self._last_seq
        with self._transaction("cannot commit the enrollment") as conn:
            existing = self._rows_by_id(conn, [r.place_id for r in records])
            for record, vector in zip(records, vectors, strict=True):
                old = existing.get(record.place_id)
                if old is not None and old.frame_sha256 == record.frame_sha256:
                    outcomes.append(AddOutcome(place=old, status="unchanged"))
                    continue
                if old is not None and not replace:
                    raise ConflictError(
                        f"place {record.place_id!r} is already enrolled with a different frame "
                        f"(seq {old.seq}); re-send with replace=true to overwrite it"
                    )
                next_seq += 1
                stored = dataclasses.replace(
                    record, descriptor=vector, seq=next_seq, created_at=now, tags=dict(record.tags)
                )
                rows.append(db.record_to_row(stored, next_seq, self.checkpoint_sha256, now))
                if old is not None:
                    removed.append(old.seq)
                outcomes.append(AddOutcome(place=stored, status="replaced" if old is not None else "created"))
            if removed:
                conn.executemany("DELETE FROM places WHERE seq = ?", [(seq,) for seq in removed])
            if rows:
                conn.executemany(
                    f"INSERT INTO places ({db.PLACE_COLUMNS}, checkpoint_sha256) "
                    f"VALUES ({', '.join('?' * 14)})",
                    rows,
                )
                db.write_meta(conn, {"last_seq": next_seq})
        self._last_seq = next_seq
        return outcomes, removed

    def _rows_by_id(self, conn: sqlite3.Connection, place_ids: Sequence[str]) -> dict[str, PlaceRecord]:
        found: dict[str, PlaceRecord] = {}
        for start in range(0, len(place_ids), _SQL_CHUNK):
            chunk = place_ids[start : start + _SQL_CHUNK]
            marks = ", ".join("?" * len(chunk))
            query = f"SELECT {db.PLACE_COLUMNS} FROM places WHERE place_id IN ({marks})"
            for row in conn.execute(query, chunk):
                record = db.row_to_record(row, self.dim)
                found[record.place_id] = record
        return found

    def _apply(
        self,
        removed: Sequence[int],
        seqs: Sequence[int],
        vectors: np.ndarray | None,
        place_ids: Sequence[str],
        sections: Sequence[str],
    ) -> None:
        """Bring the index in line with a committed change; hold _write_lock. Atomic for searches."""
        try:
            with self._index_lock.write():
                self._index.remove(removed)
                if vectors is not None:
                    self._index.add(seqs, vectors, place_ids, sections)
            self._maybe_reshape()
        except Exception:
            # SQLite already holds the change; never leave the cache disagreeing with it.
            logger.exception("index update failed after commit; rebuilding the index from SQLite")
            index = self._build_from_db(self._count_rows())
            with self._index_lock.write():
                self._index = index

    def _maybe_reshape(self) -> None:
        """Switch flat -> ANN when the store outgrows ``flat_max``; compact an ANN full of tombstones;
        re-train an IVF whose cells were sized for a store a quarter of today's size or less."""
        index = self._index
        wanted = self._config.index_type_for(index.live_count)
        grow = index.index_type == "flat" and wanted != "flat"
        tombstones = index.tombstone_count
        compact = (
            tombstones >= COMPACT_MIN_TOMBSTONES and tombstones > COMPACT_RATIO * index.faiss_index.ntotal
        )
        coarse = index.index_type == "ivf" and self._config.nlist_for(index.live_count) >= 2 * index.ivf_nlist
        if grow or compact or coarse:
            new = self._rebuilt_from(index)  # searches keep using the old index meanwhile
            with self._index_lock.write():
                self._index = new

    def _count_rows(self) -> int:
        with self._read_conn() as conn:
            return int(conn.execute("SELECT COUNT(*) FROM places").fetchone()[0])

    def _validate_records(self, records: Sequence[PlaceRecord]) -> np.ndarray:
        """Check every record before anything is written; returns the (n, dim) float32 descriptors."""
        return validate_records(records, self.dim)

    def _check_checkpoint(self, checkpoint_sha256: str | None) -> None:
        check_checkpoint(self.checkpoint_sha256, checkpoint_sha256)

    def get(self, place_id: str) -> PlaceRecord | None:
        with self._read_conn() as conn:
            row = conn.execute(
                f"SELECT {db.PLACE_COLUMNS} FROM places WHERE place_id = ?", (place_id,)
            ).fetchone()
        return None if row is None else db.row_to_record(row, self.dim)

    def get_many(self, place_ids: Sequence[str]) -> dict[str, PlaceRecord]:
        """Records of the given ids that exist (e.g. to decorate search hits with positions)."""
        with self._read_conn() as conn:
            return self._rows_by_id(conn, list(place_ids))

    def list(
        self, section: str | None = None, limit: int = 100, after: str | None = None
    ) -> list[PlaceRecord]:
        """One page ordered by place_id; pass the last place_id of a page as ``after`` for the next."""
        if not 1 <= int(limit) <= MAX_PAGE:
            raise ValueError(f"limit must be between 1 and {MAX_PAGE}, got {limit}")
        clauses, params = [], []
        if section is not None:
            clauses.append("section = ?")
            params.append(section)
        if after is not None:
            clauses.append("place_id > ?")
            params.append(after)
        where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
        query = f"SELECT {db.PLACE_COLUMNS} FROM places {where} ORDER BY place_id LIMIT ?"
        with self._read_conn() as conn:
            rows = conn.execute(query, [*params, int(limit)]).fetchall()
        return [db.row_to_record(row, self.dim) for row in rows]

    def delete(self, place_id: str) -> bool:
        """Remove a place; False if it did not exist."""
        return self._delete_where("place_id = ?", (place_id,)) > 0

    def delete_section(self, section: str) -> int:
        """Remove every place of a map section; returns how many were removed."""
        return self._delete_where("section = ?", (section,))

    def _delete_where(self, condition: str, params: tuple) -> int:
        with self._write_lock:
            with self._transaction("cannot commit the deletion") as conn:
                seqs = [row[0] for row in conn.execute(f"SELECT seq FROM places WHERE {condition}", params)]
                if seqs:
                    conn.execute(f"DELETE FROM places WHERE {condition}", params)
            if seqs:
                self._apply(seqs, [], None, [], [])
            return len(seqs)

    def sections(self) -> list[tuple[str, int]]:
        """(section, places) for every section, ordered by name."""
        with self._read_conn() as conn:
            rows = conn.execute("SELECT section, COUNT(*) FROM places GROUP BY section ORDER BY section")
            return [(section, int(n)) for section, n in rows.fetchall()]

    def search(
        self, queries: np.ndarray, k: int, section: str | None = None, *, checkpoint_sha256: str | None = None
    ) -> list[list[Hit]]:
        """k nearest places per query row, L2 distance ascending; ``section`` restricts to one section."""
        self._check_checkpoint(checkpoint_sha256)
        matrix = validate_queries(queries, k, self.dim)
        if self._closed:
            raise StoreError("the place store is closed")
        with self._index_lock.read():
            return self._index.search(matrix, int(k), section)

    # ---- rigs --------------------------------------------------------------------------------------
    def put_rig(self, rig_id: str, calib: dict) -> bool:
        """Store a rig's calibration (calib.json form); True if created, False if it replaced one."""
        if not isinstance(rig_id, str) or not rig_id:
            raise ValueError("rig_id must be a non-empty string")
        if not isinstance(calib, dict):
            raise ValueError("calib must be a JSON object")
        try:
            text = json.dumps(calib, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"calib is not JSON-serialisable: {exc}") from exc
        with self._write_lock, self._transaction("cannot store the rig") as conn:
            existed = conn.execute("SELECT 1 FROM rigs WHERE rig_id = ?", (rig_id,)).fetchone() is not None
            conn.execute(
                "INSERT INTO rigs (rig_id, calib, updated_at) VALUES (?, ?, ?) ON CONFLICT (rig_id) "
                "DO UPDATE SET calib = excluded.calib, updated_at = excluded.updated_at",
                (rig_id, text, time.time()),
            )
        return not existed

    def get_rig(self, rig_id: str) -> dict | None:
        with self._read_conn() as conn:
            row = conn.execute("SELECT calib FROM rigs WHERE rig_id = ?", (rig_id,)).fetchone()
        return None if row is None else json.loads(row[0])

    # ---- maintenance -------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Write the index to disk atomically; returns {"seq", "path", "index_type", "bytes"}."""
        with self._write_lock:
            self._conn()
            return self._snapshot_locked()

    def _snapshot_locked(self) -> dict:
        index = self._index  # no mutation can happen: we hold the writer mutex
        payload = index.serialize()
        header = SnapshotHeader(
            dim=self.dim,
            checkpoint_sha256=self.checkpoint_sha256,
            store_id=self.store_id,
            last_seq=self._last_seq,
            index_type=index.index_type,
            params=index.params(),
            created_at=time.time(),
        )
        try:
            write_snapshot(self._snapshot_path, header, payload)
        except OSError as exc:
            raise StorageUnavailableError(
                f"cannot write the index snapshot {self._snapshot_path}: {exc}"
            ) from exc
        self._snapshot_seq = self._last_seq
        logger.info("index snapshot at seq %d (%d bytes)", self._last_seq, payload.nbytes)
        return {
            "seq": self._last_seq,
            "path": str(self._snapshot_path),
            "index_type": index.index_type,
            "bytes": int(payload.nbytes),
        }

    def _maybe_snapshot(self) -> None:
        if self.snapshot_every <= 0 or self._last_seq - self._snapshot_seq < self.snapshot_every:
            return
        if time.monotonic() < self._snapshot_retry_at:
            return  # the last attempt failed: wait out the backoff instead of retrying on every add
        try:
            self._snapshot_locked()
        except StorageUnavailableError:
            # The places are committed; a missing snapshot only makes the next start slower.
            self._snapshot_backoff_s = min(
                SNAPSHOT_BACKOFF_MAX_S, max(SNAPSHOT_BACKOFF_S, 2 * self._snapshot_backoff_s)
            )
            self._snapshot_retry_at = time.monotonic() + self._snapshot_backoff_s
            logger.warning(
                "periodic snapshot failed; next try in %.0f s, the index will be replayed at next start",
                self._snapshot_backoff_s,
                exc_info=True,
            )
        else:
            self._snapshot_backoff_s = 0.0

    def rebuild(self) -> dict:
        """Rebuild the index from SQLite (drops tombstones, re-picks the type), then snapshot it."""
        started = time.perf_counter()
        with self._write_lock:
            self._conn()  # refuses on a closed or read-only store before the work
            new = self._build_from_db(self._count_rows())
            with self._index_lock.write():
                self._index = new
            snap = self._snapshot_locked()
        return {
            "places": new.live_count,
            "index_type": new.index_type,
            "snapshot_seq": snap["seq"],
            "seconds": round(time.perf_counter() - started, 3),
        }

    def info(self) -> dict:
        """Backend, index type and parameters, sizes; what /v1/info reports."""
        with self._index_lock.read():
            index = self._index
            return {
                "backend": "faiss",
                "index_type": index.index_type,
                "places": index.live_count,
                "dim": self.dim,
                "checkpoint_sha256": self.checkpoint_sha256,
                "snapshot_seq": self._snapshot_seq,
                "last_seq": self._last_seq,
                "params": {**index.params(), "snapshot_every": self.snapshot_every},
            }
