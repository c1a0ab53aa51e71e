"""The place store: SQLite (WAL) is the source of truth, FAISS a derived, snapshotted search cache.

Entry point: :class:`index.store.PlaceStore`. Modules, one job each:

* ``store``    - the PlaceStore API: durable writes, locking, open/replay/rebuild, snapshots.
* ``db``       - SQLite schema, pragmas and record <-> row conversion.
* ``ann``      - the in-memory FAISS index (flat or HNSW) keyed by seq, tombstones, section filter.
* ``snapshot`` - the checked on-disk snapshot format (header + checksum) and atomic writes.
* ``rwlock``   - the reader/writer lock that makes index mutations atomic for searches.
* ``threads``  - torch / FAISS thread settings for entry points.
* ``bench``    - ``prfusion bench index``.

Nothing here knows about images or HTTP.
"""
