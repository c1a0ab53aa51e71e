"""MilvusPlaceStore: the places in a Milvus server or cluster, shared by stateless API replicas.

Layout. One collection per descriptor space, ``{prefix}places_{checkpoint[:16]}_{dim}``: two checkpoints
never share one, and the collection's description records the full checkpoint sha256 and dimension, so a
replica whose model differs refuses it (DescriptorMismatchError, the service stays not-ready and says
why). Fields: ``place_id`` (primary key), ``seq``, ``section``, ``x y z yaw``, ``rig_id``, ``timestamp``,
``tags`` (JSON text), ``frame_sha256`` (idempotency), ``created_at`` and the ``descriptor`` vector.
Rigs live in ``{prefix}rigs`` (Milvus needs a vector field in every collection: a constant 2-d one).

Consistency. The default, ``CommitWait``, keeps "a place acknowledged by one replica is found by the next
query on any replica" without making reads wait for Milvus's time ticks. Every read and search runs at
Milvus's ``Bounded`` level: the query node answers once it has applied every write older than the request's
own timestamp minus ``common.gracefulTime`` (one clock: Milvus's timestamp oracle), which it normally already
has, so reads do not wait. Every write (enrol, delete, rig) is acknowledged only ``commit_wait_ms`` after
Milvus took it; with ``commit_wait_ms >= common.gracefulTime`` any read that starts after the
acknowledgement, on any replica, through any Milvus proxy or in-memory replica, waits for that write if its
query node has not applied it yet. The cost moves from every read to every write: ``commit_wait_ms`` (100 ms
with the local server's and the compose file's gracefulTime of 100 ms) per acknowledged write request.
The one condition is the deployment's: ``PRFUSION_MILVUS_COMMIT_WAIT_MS`` must not be below Milvus's
``common.gracefulTime`` (stock Milvus: 5000 ms; docs/DEPLOY.md). ``Strong`` (every read waits until the
query node passes the request's timestamp: one to two ``proxy.timeTickInterval`` per read, no write wait)
gives the same promise without that condition; ``Bounded``/``Session``/``Eventually`` without the write
wait do not give it.

Batch enrolment. The checks (ids, frames, conflicts) run first and refuse the whole request; then the new
and replaced places of the request go to Milvus in one ``upsert`` call, acknowledged only after Milvus
has written it to its log (the WAL of the message stream), which is what survives a Milvus kill -9.
Milvus has no multi-row transactions, so this is what is and is not guaranteed:

* every place of an acknowledged request is stored (and found by Strong reads);
* a request refused by a check writes nothing;
* a replica killed before it sent the upsert writes nothing; killed after, Milvus completes the upsert
  (all of it, since it arrived as one message) but the client saw no answer and must retry: the retry is
  idempotent (``unchanged``) because the frame digest is stored with the place;
* a Milvus server dying while it handles the upsert may keep a part of the batch (a request larger than
  one insert message, 256 MB here, is split); the client got an error and retries;
* two replicas enrolling the same place id with different frames at the same moment are not serialised:
  both pass the conflict check and the later upsert wins (the embedded store would answer one of them 409).

``seq`` is the enrolment time in microseconds, strictly increasing within a replica; equal distances are
ordered by it, as the embedded store orders them by its commit sequence.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

from index.base import MAX_PAGE, check_checkpoint, validate_queries, validate_records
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
T = TypeVar("T")

SCHEMA_VERSION = 1
MAX_ID = 256  # place ids, sections, rig ids (the API allows 128)
MAX_TEXT = 65_535  # tags and calibration JSON
QUERY_WINDOW = 16_384  # Milvus's largest query limit (offset + limit)
MAX_TOPK = 16_384
INDEX_TYPES = ("FLAT", "IVF_FLAT", "HNSW")
CONSISTENCY_LEVELS = ("CommitWait", "Strong", "Bounded", "Session", "Eventually")
DEFAULT_COMMIT_WAIT_MS = 100  # = common.gracefulTime of index/milvus_local.py and deploy/docker-compose.yml
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_FIELDS = [
    "place_id",
    "seq",
    "section",
    "x",
    "y",
    "z",
    "yaw",
    "rig_id",
    "timestamp",
    "tags",
    "frame_sha256",
    "created_at",
    "descriptor",
]


def quoted(text: str) -> str:
    """A string literal for a Milvus boolean expression."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


class MilvusPlaceStore:
    """The place store on Milvus; see the module docstring for layout, consistency and batch semantics."""

    shared = True  # other replicas write the same collection: caches of reads go stale

    def __init__(
        self,
        *,
        uri: str,
        dim: int,
        checkpoint_sha256: str,
        token: str = "",
        db_name: str = "",
        collection_prefix: str = "prfusion_",
        consistency: str = "CommitWait",
        commit_wait_ms: int = DEFAULT_COMMIT_WAIT_MS,
        index_type: str = "HNSW",
        hnsw_m: int = 16,
        ef_construction: int = 200,
        ef_search: int = 128,
        ivf_nlist: int = 1024,
        ivf_nprobe: int = 32,
        timeout_s: float = 5.0,
        connect_timeout_s: float = 120.0,
    ) -> None:
        if int(dim) <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        if not isinstance(checkpoint_sha256, str) or len(checkpoint_sha256) < 16:
            raise ValueError("checkpoint_sha256 must be the sha256 of the model checkpoint")
        if collection_prefix and not _NAME.match(collection_prefix):
            raise ValueError(f"collection prefix {collection_prefix!r}: letters, digits and _ only")
        if consistency not in CONSISTENCY_LEVELS:
            raise ValueError(f"consistency must be one of {', '.join(CONSISTENCY_LEVELS)}")
        if index_type not in INDEX_TYPES:
            raise ValueError(f"index_type must be one of {', '.join(INDEX_TYPES)}")
        self.uri = uri
        self.dim = int(dim)
        self.checkpoint_sha256 = checkpoint_sha256
        if int(commit_wait_ms) < 0:
            raise ValueError(f"commit_wait_ms must be >= 0, got {commit_wait_ms}")
        self.consistency = consistency
        self.commit_wait_s = int(commit_wait_ms) / 1000.0
        self.timeout_s = float(timeout_s)
        self.collection = f"{collection_prefix}places_{checkpoint_sha256[:16]}_{self.dim}"
        self.rigs_collection = f"{collection_prefix}rigs"
        self._token, self._db_name = token, db_name
        self._index_type = index_type
        self._index_build = {
            "FLAT": {},
            "IVF_FLAT": {"nlist": int(ivf_nlist)},
            "HNSW": {"M": int(hnsw_m), "efConstruction": int(ef_construction)},
        }[index_type]
        self._search_params = {"FLAT": {}, "IVF_FLAT": {"nprobe": int(ivf_nprobe)}, "HNSW": {"ef": 0}}[
            index_type
        ]
        self._ef_search = int(ef_search)
        self._hnsw = (int(hnsw_m), int(ef_construction))
        self._ivf = (int(ivf_nlist), int(ivf_nprobe))
        self._seq_lock = threading.Lock()
        self._last_seq = 0
        self._closed = False
        self._client: Any = None
        self._open(connect_timeout_s)

    # ---- open ------------------------------------------------------------------------------------
    def _open(self, connect_timeout_s: float) -> None:
        """Connect and create or check the collections; waits for a Milvus that is still starting."""
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                self._client = self._connect()
                self._ensure_places()
                self._ensure_rigs()
                return
            except (StoreError, ValueError):
                self.close()
                raise
            except Exception as exc:
                if time.monotonic() >= deadline:
                    self.close()
                    raise StorageUnavailableError(
                        f"cannot open the place collection on Milvus at {self.uri}: {exc}"
                    ) from exc
                logger.warning("Milvus at %s not reachable yet (%s); retrying", self.uri, exc)
                time.sleep(1.0)

    def _connect(self) -> Any:
        from pymilvus import MilvusClient

        options: dict[str, Any] = {"uri": self.uri, "timeout": self.timeout_s}
        if self._token:
            options["token"] = self._token
        if self._db_name:
            options["db_name"] = self._db_name
        return MilvusClient(**options)

    def _description(self) -> str:
        return json.dumps(
            {
                "kind": "prfusion-places",
                "schema_version": SCHEMA_VERSION,
                "dim": self.dim,
                "checkpoint_sha256": self.checkpoint_sha256,
            },
            sort_keys=True,
        )

    def _ensure_places(self) -> None:
        from pymilvus import DataType, MilvusClient

        client = self._client
        if client.has_collection(self.collection, timeout=self.timeout_s):
            self._check_collection(client.describe_collection(self.collection, timeout=self.timeout_s))
        else:
            schema = MilvusClient.create_schema(
                auto_id=False, enable_dynamic_field=False, description=self._description()
            )
            schema.add_field("place_id", DataType.VARCHAR, is_primary=True, max_length=MAX_ID)
            schema.add_field("seq", DataType.INT64)
            schema.add_field("section", DataType.VARCHAR, max_length=MAX_ID)
            for name in ("x", "y", "z", "yaw"):
                schema.add_field(name, DataType.DOUBLE)
            schema.add_field("rig_id", DataType.VARCHAR, max_length=MAX_ID)
            schema.add_field("timestamp", DataType.VARCHAR, max_length=MAX_ID)
            schema.add_field("tags", DataType.VARCHAR, max_length=MAX_TEXT)
            schema.add_field("frame_sha256", DataType.VARCHAR, max_length=MAX_ID)
            schema.add_field("created_at", DataType.DOUBLE)
            schema.add_field("descriptor", DataType.FLOAT_VECTOR, dim=self.dim)
            index = client.prepare_index_params()
            index.add_index(
                field_name="descriptor",
                index_type=self._index_type,
                metric_type="L2",
                params=self._index_build,
            )
            self._create_collection(self.collection, schema, index)
            logger.info("created Milvus collection %s (%s index)", self.collection, self._index_type)
        client.load_collection(self.collection, timeout=self.timeout_s * 12)
        self._read_index_type()

    def _create_collection(self, name: str, schema: Any, index: Any) -> None:
        """Create collection ``name`` with this store's consistency level."""
        self._client.create_collection(
            name,
            schema=schema,
            index_params=index,
            consistency_level=self._read_level,
            timeout=self.timeout_s * 6,
        )

    def _check_collection(self, described: dict) -> None:
        try:
            meta = json.loads(described.get("description") or "")
        except ValueError:
            meta = {}
        if meta.get("kind") != "prfusion-places":
            raise StoreError(
                f"the Milvus collection {self.collection} exists but was not made by this service; "
                "use another PRFUSION_MILVUS_COLLECTION_PREFIX"
            )
        if int(meta.get("schema_version", -1)) != SCHEMA_VERSION:
            raise StoreError(
                f"the Milvus collection {self.collection} has schema version {meta.get('schema_version')}, "
                f"this code needs {SCHEMA_VERSION}"
            )
        vector_dims = [f["params"].get("dim") for f in described["fields"] if f["name"] == "descriptor"]
        dim = int(meta.get("dim", -1))
        if dim != self.dim or [int(d) for d in vector_dims] != [self.dim]:
            raise DescriptorMismatchError(
                f"the Milvus collection {self.collection} holds {dim}-d descriptors but the model makes "
                f"{self.dim}-d ones; re-embed the places into a new collection instead of mixing them"
            )
        if meta.get("checkpoint_sha256") != self.checkpoint_sha256:
            built = str(meta.get("checkpoint_sha256"))[:12]
            raise DescriptorMismatchError(
                f"the Milvus collection {self.collection} was built with checkpoint {built}… but this "
                f"replica runs checkpoint {self.checkpoint_sha256[:12]}…; descriptors of different "
                "checkpoints are not comparable: re-embed the places, or run this replica with the "
                "collection's checkpoint"
            )

    def _read_index_type(self) -> None:
        """The index the collection really has (it may predate a change of PRFUSION_MILVUS_INDEX)."""
        names = self._client.list_indexes(self.collection, timeout=self.timeout_s)
        if not names:
            return
        described = self._client.describe_index(self.collection, names[0], timeout=self.timeout_s)
        actual = described.get("index_type", self._index_type)
        if actual != self._index_type:
            logger.warning(
                "Milvus collection %s has a %s index, not the configured %s; using it",
                self.collection,
                actual,
                self._index_type,
            )
            self._index_type = actual
            self._search_params = {"IVF_FLAT": {"nprobe": 32}, "HNSW": {"ef": 0}}.get(actual, {})

    def _ensure_rigs(self) -> None:
        from pymilvus import DataType, MilvusClient

        client = self._client
        if not client.has_collection(self.rigs_collection, timeout=self.timeout_s):
            schema = MilvusClient.create_schema(auto_id=False, enable_dynamic_field=False)
            schema.add_field("rig_id", DataType.VARCHAR, is_primary=True, max_length=MAX_ID)
            schema.add_field("calib", DataType.VARCHAR, max_length=MAX_TEXT)
            schema.add_field("updated_at", DataType.DOUBLE)
            schema.add_field("unused", DataType.FLOAT_VECTOR, dim=2)
            index = client.prepare_index_params()
            index.add_index(field_name="unused", index_type="FLAT", metric_type="L2")
            self._create_collection(self.rigs_collection, schema, index)
        client.load_collection(self.rigs_collection, timeout=self.timeout_s * 12)

    # ---- calls -----------------------------------------------------------------------------------
    def _call(self, what: str, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """One Milvus call with the store's timeout; any failure of the server is a 503 to the client."""
        if self._closed or self._client is None:
            raise StoreError("the place store is closed")
        try:
            return fn(*args, timeout=self.timeout_s, **kwargs)
        except Exception as exc:
            raise StorageUnavailableError(f"Milvus at {self.uri}: cannot {what}: {exc}") from exc

    def _query(self, collection: str, expr: str, fields: list[str], limit: int | None = None) -> list[dict]:
        options: dict[str, Any] = {"filter": expr, "output_fields": fields}
        if limit is not None:
            options["limit"] = int(limit)
        options["consistency_level"] = self._read_level
        return list(self._call("read places", self._client.query, collection, **options))

    def _scan(self, expr: str, fields: list[str]) -> list[dict]:
        """Every row matching ``expr``, paged by primary key (Milvus caps one query at 16384 rows)."""
        rows: list[dict] = []
        after: str | None = None
        while True:
            clause = f"place_id > {quoted(after)}" if after is not None else ""
            where = " and ".join(f"({c})" for c in (expr, clause) if c)
            page = self._query(self.collection, where, ["place_id", *fields], limit=QUERY_WINDOW)
            rows.extend(page)
            if len(page) < QUERY_WINDOW:
                return rows
            after = max(row["place_id"] for row in page)

    @property
    def _read_level(self) -> str:
        """The Milvus consistency level of reads: CommitWait reads at Bounded (its writes wait instead)."""
        return "Bounded" if self.consistency == "CommitWait" else self.consistency

    def _write(self, what: str, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """One write; under CommitWait it returns ``commit_wait_s`` after Milvus acknowledged it, so a
        Bounded read started after our acknowledgement (any replica) waits for it if it must."""
        result = self._call(what, fn, *args, **kwargs)
        self._commit_wait()
        return result

    def _commit_wait(self) -> None:
        if self.consistency == "CommitWait" and self.commit_wait_s > 0:
            time.sleep(self.commit_wait_s)

    def _next_seq(self) -> int:
        with self._seq_lock:
            self._last_seq = max(self._last_seq + 1, time.time_ns() // 1000)
            return self._last_seq

    # ---- places ----------------------------------------------------------------------------------
    def count(self) -> int:
        rows = self._query(self.collection, "", ["count(*)"])
        return int(rows[0]["count(*)"]) if rows else 0

    def add(
        self, records: list[PlaceRecord], replace: bool = False, *, checkpoint_sha256: str | None = None
    ) -> list[AddOutcome]:
        """Enroll a batch in one upsert; the module docstring says what a crash mid-batch leaves."""
        check_checkpoint(self.checkpoint_sha256, checkpoint_sha256)
        if not records:
            return []
        vectors = validate_records(records, self.dim)
        for record in records:
            self._check_lengths(record)
        existing = self.get_many([r.place_id for r in records])
        outcomes: list[AddOutcome] = []
        rows: list[dict] = []
        now = time.time()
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
            stored = PlaceRecord(
                place_id=record.place_id,
                section=record.section,
                x=float(record.x),
                y=float(record.y),
                z=float(record.z),
                yaw=float(record.yaw),
                descriptor=vector,
                frame_sha256=record.frame_sha256,
                rig_id=record.rig_id,
                timestamp=record.timestamp,
                tags=dict(record.tags),
                seq=self._next_seq(),
                created_at=now,
            )
            rows.append(self._row(stored))
            outcomes.append(AddOutcome(place=stored, status="replaced" if old is not None else "created"))
        if rows:
            self._write("store the places", self._client.upsert, self.collection, rows)
        return outcomes

    @staticmethod
    def _check_lengths(record: PlaceRecord) -> None:
        for name in ("place_id", "section", "rig_id", "timestamp", "frame_sha256"):
            value = getattr(record, name)
            if value is not None and len(str(value).encode()) > MAX_ID:
                raise ValueError(f"place {record.place_id[:40]!r}: {name} is longer than {MAX_ID} bytes")
        if len(json.dumps(record.tags).encode()) > MAX_TEXT:
            raise ValueError(f"place {record.place_id!r}: tags take more than {MAX_TEXT} bytes as JSON")

    @staticmethod
    def _row(record: PlaceRecord) -> dict:
        return {
            "place_id": record.place_id,
            "seq": int(record.seq),
            "section": record.section,
            "x": record.x,
            "y": record.y,
            "z": record.z,
            "yaw": record.yaw,
            "rig_id": record.rig_id or "",
            "timestamp": record.timestamp or "",
            "tags": json.dumps(record.tags, sort_keys=True),
            "frame_sha256": record.frame_sha256,
            "created_at": record.created_at,
            "descriptor": np.asarray(record.descriptor, dtype=np.float32).tolist(),
        }

    def _record(self, row: dict) -> PlaceRecord:
        return PlaceRecord(
            place_id=row["place_id"],
            section=row["section"],
            x=float(row["x"]),
            y=float(row["y"]),
            z=float(row["z"]),
            yaw=float(row["yaw"]),
            descriptor=np.asarray(row["descriptor"], dtype=np.float32),
            frame_sha256=row["frame_sha256"],
            rig_id=row["rig_id"] or None,
            timestamp=row["timestamp"] or None,
            tags=json.loads(row["tags"]),
            seq=int(row["seq"]),
            created_at=float(row["created_at"]),
        )

    def get(self, place_id: str) -> PlaceRecord | None:
        return self.get_many([place_id]).get(place_id)

    def get_many(self, place_ids: Sequence[str]) -> dict[str, PlaceRecord]:
        found: dict[str, PlaceRecord] = {}
        ids = list(dict.fromkeys(place_ids))
        for start in range(0, len(ids), 500):
            chunk = ids[start : start + 500]
            expr = f"place_id in [{', '.join(quoted(i) for i in chunk)}]"
            for row in self._query(self.collection, expr, _FIELDS, limit=len(chunk)):
                record = self._record(row)
                found[record.place_id] = record
        return found

    def list(
        self, section: str | None = None, limit: int = 100, after: str | None = None
    ) -> list[PlaceRecord]:
        """One page ordered by place_id (Milvus answers a limited query with the smallest keys)."""
        if not 1 <= int(limit) <= MAX_PAGE:
            raise ValueError(f"limit must be between 1 and {MAX_PAGE}, got {limit}")
        clauses = []
        if section is not None:
            clauses.append(f"section == {quoted(section)}")
        if after is not None:
            clauses.append(f"place_id > {quoted(after)}")
        rows = self._query(self.collection, " and ".join(clauses), _FIELDS, limit=int(limit))
        return sorted((self._record(row) for row in rows), key=lambda r: r.place_id)

    def delete(self, place_id: str) -> bool:
        """Remove a place; False if it did not exist."""
        if not self._query(self.collection, f"place_id == {quoted(place_id)}", ["place_id"], limit=1):
            return False
        self._write("delete the place", self._client.delete, self.collection, ids=[place_id])
        return True

    def delete_section(self, section: str) -> int:
        """Remove every place of a section (the ones there when the call started); returns how many."""
        ids = [row["place_id"] for row in self._scan(f"section == {quoted(section)}", [])]
        for start in range(0, len(ids), 1000):
            chunk = ids[start : start + 1000]
            self._call("delete the section", self._client.delete, self.collection, ids=chunk)
        if ids:
            self._commit_wait()  # once for the request: every chunk was taken before this wait starts
        return len(ids)

    def sections(self) -> list[tuple[str, int]]:
        """(section, places) by name; reads every place's section (Milvus has no GROUP BY)."""
        counts = Counter(row["section"] for row in self._scan("", ["section"]))
        return sorted(counts.items())

    def search(
        self, queries: np.ndarray, k: int, section: str | None = None, *, checkpoint_sha256: str | None = None
    ) -> list[list[Hit]]:
        check_checkpoint(self.checkpoint_sha256, checkpoint_sha256)
        matrix = validate_queries(queries, k, self.dim)
        k = min(int(k), MAX_TOPK)
        params = dict(self._search_params)
        if "ef" in params:
            params["ef"] = max(self._ef_search, k)
        found = self._call(
            "search",
            self._client.search,
            self.collection,
            data=matrix.tolist(),
            limit=k,
            filter=f"section == {quoted(section)}" if section is not None else "",
            output_fields=[],  # ids and distances only: a field makes Milvus fetch it for every hit
            search_params={"metric_type": "L2", "params": params},
            anns_field="descriptor",
            consistency_level=self._read_level,
        )
        rows = [[(str(hit["id"]), float(hit["distance"])) for hit in row] for row in found]
        seqs = self._tie_seqs(rows)
        results = []
        for row in rows:
            hits = [
                Hit(place_id=pid, distance=math.sqrt(max(dist, 0.0)), seq=seqs.get(pid, 0))
                for pid, dist in row
            ]
            hits.sort(key=lambda h: (h.distance, h.seq))
            results.append(hits)
        return results

    def _tie_seqs(self, rows: list[list[tuple[str, float]]]) -> dict[str, int]:
        """``seq`` of the hits whose distance equals another hit's (equal distances are ordered by
        enrolment, as the embedded store orders them); one more read, only when a result has a tie."""
        tied: set[str] = set()
        for row in rows:
            counts = Counter(dist for _, dist in row)
            tied.update(pid for pid, dist in row if counts[dist] > 1)
        if not tied:
            return {}
        ids = sorted(tied)
        expr = f"place_id in [{', '.join(quoted(i) for i in ids)}]"
        return {
            r["place_id"]: int(r["seq"]) for r in self._query(self.collection, expr, ["seq"], limit=len(ids))
        }

    # ---- rigs --------------------------------------------------------------------------------------
    def put_rig(self, rig_id: str, calib: dict) -> bool:
        """Store a rig's calibration; True if created, False if it replaced one."""
        if not isinstance(rig_id, str) or not rig_id:
            raise ValueError("rig_id must be a non-empty string")
        if not isinstance(calib, dict):
            raise ValueError("calib must be a JSON object")
        try:
            text = json.dumps(calib, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"calib is not JSON-serialisable: {exc}") from exc
        existed = bool(self._query(self.rigs_collection, f"rig_id == {quoted(rig_id)}", ["rig_id"], limit=1))
        row = {"rig_id": rig_id, "calib": text, "updated_at": time.time(), "unused": [0.0, 0.0]}
        self._write("store the rig", self._client.upsert, self.rigs_collection, [row])
        return not existed

    def get_rig(self, rig_id: str) -> dict | None:
        rows = self._query(self.rigs_collection, f"rig_id == {quoted(rig_id)}", ["calib"], limit=1)
        return json.loads(rows[0]["calib"]) if rows else None

    # ---- maintenance -------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Flush: seal the growing segments into object storage (Milvus's own durable form)."""
        started = time.perf_counter()
        self._call("flush", self._client.flush, self.collection)
        return {"flushed": self.collection, "seconds": round(time.perf_counter() - started, 3)}

    def rebuild(self) -> dict:
        """Compact the collection (drops deleted rows, merges small segments) and wait for it."""
        started = time.perf_counter()
        job = self._call("compact", self._client.compact, self.collection)
        state = "Executing"
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            state = str(self._call("poll the compaction", self._client.get_compaction_state, job))
            if "Completed" in state:
                break
            time.sleep(0.5)
        return {
            "places": self.count(),
            "index_type": self._index_type,
            "compaction": state,
            "seconds": round(time.perf_counter() - started, 3),
        }

    def change_index(self, index_type: str, wait_s: float = 1800.0) -> dict:
        """Replace the collection's vector index (release, drop, create, wait until built, load): how a
        deployment moves to another PRFUSION_MILVUS_INDEX, which otherwise applies to new collections only.
        Searches answer 503 meanwhile."""
        if index_type not in INDEX_TYPES:
            raise ValueError(f"index_type must be one of {', '.join(INDEX_TYPES)}")
        started = time.perf_counter()
        client = self._client
        self._call("release the collection", client.release_collection, self.collection)
        for name in self._call("list the indexes", client.list_indexes, self.collection):
            self._call("drop the index", client.drop_index, self.collection, name)
        self._index_type = index_type
        self._index_build = {
            "FLAT": {},
            "IVF_FLAT": {"nlist": self._ivf[0]},
            "HNSW": {"M": self._hnsw[0], "efConstruction": self._hnsw[1]},
        }[index_type]
        self._search_params = {"FLAT": {}, "IVF_FLAT": {"nprobe": self._ivf[1]}, "HNSW": {"ef": 0}}[
            index_type
        ]
        params = client.prepare_index_params()
        params.add_index(
            field_name="descriptor", index_type=index_type, metric_type="L2", params=self._index_build
        )
        self._call("create the index", client.create_index, self.collection, params)
        deadline = time.monotonic() + wait_s
        total = self.count_rows_unloaded()
        while time.monotonic() < deadline:
            names = self._call("list the indexes", client.list_indexes, self.collection)
            described = self._call("describe the index", client.describe_index, self.collection, names[0])
            if int(described.get("indexed_rows", 0)) >= total and described.get("state") == "Finished":
                break
            time.sleep(1.0)
        client.load_collection(self.collection, timeout=wait_s)
        return {"index_type": index_type, "seconds": round(time.perf_counter() - started, 2)}

    def count_rows_unloaded(self) -> int:
        """Rows as the collection's statistics count them (flushed segments; works while released)."""
        stats = self._call("read the statistics", self._client.get_collection_stats, self.collection)
        return int(stats.get("row_count", 0))

    def info(self) -> dict:
        return {
            "backend": "milvus",
            "index_type": self._index_type,
            "places": self.count(),
            "dim": self.dim,
            "checkpoint_sha256": self.checkpoint_sha256,
            "collection": self.collection,
            "uri": self.uri.split("@")[-1],
            "consistency": self.consistency,
            **(
                {"commit_wait_ms": round(self.commit_wait_s * 1000)}
                if self.consistency == "CommitWait"
                else {}
            ),
            "params": {
                **self._index_build,
                **{k: v for k, v in self._search_params.items() if k != "ef"},
                **({"ef_search": self._ef_search} if self._index_type == "HNSW" else {}),
            },
        }

    def ping(self) -> None:
        """Whether the store serves reads now (two cheap round trips); StorageUnavailableError when not."""
        loaded = self._call("reach the server", self._client.get_load_state, self.collection)
        state = str(loaded.get("state", ""))
        if "NotLoad" in state:  # e.g. released by an operator: load it again rather than stay unready
            self._call("load the collection", self._client.load_collection, self.collection)
        elif "Loaded" not in state:
            raise StorageUnavailableError(f"Milvus collection {self.collection} is not loaded yet ({state})")
        # "Loaded" comes from the coordinator; after a restart the query node can still be recovering and
        # time reads out for a while, so readiness is a real (one-row) read, not the load state alone
        self._query(self.collection, "", ["place_id"], limit=1)

    def close(self) -> None:
        self._closed = True
        if self._client is not None:
            try:
                self._client.close()
            except Exception:  # closing a channel to a dead server
                logger.debug("closing the Milvus client failed", exc_info=True)
            self._client = None

    def __enter__(self) -> MilvusPlaceStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
