"""The store seam: everything the service does with places, whatever holds them.

Two implementations: :class:`index.store.PlaceStore` (embedded: SQLite + FAISS in the API process, the
default) and :class:`index.milvus.MilvusPlaceStore` (a Milvus server or cluster shared by any number of
stateless API replicas). Both answer the API the same way: the contract tests in
``tests/index/test_store_contract.py`` run against each.

Adding a store: implement :class:`PlaceStoreBackend` in a module of ``index/`` and add one entry to
:data:`STORES` (the settings' ``store`` value names it); ``service/state.py`` opens whatever it names.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from index.types import AddOutcome, DescriptorMismatchError, Hit, PlaceRecord

MAX_PAGE = 1000


@runtime_checkable
class PlaceStoreBackend(Protocol):
    """What a place store guarantees (see each implementation for how).

    * ``add`` checks every record first and refuses the whole request on the first problem
      (``ValueError``, ``ConflictError``, ``DescriptorMismatchError``); statuses are ``created``,
      ``unchanged`` (same place id, same frame) and ``replaced`` (``replace=True``, another frame).
      An acknowledged add is durable and found by the next search of any process using the store.
    * ``search`` returns, per query row, up to ``k`` hits by ascending L2 distance (not squared),
      equal distances in ascending ``seq`` (enrolment order).
    * ``list`` pages by ascending place id; ``after`` is the last id of the previous page.
    * errors are :class:`index.types.StoreError` subclasses; ``StorageUnavailableError`` means "retry
      later" (the service answers 503).
    """

    dim: int
    checkpoint_sha256: str
    shared: bool  # True when other processes write the same places (caches must not outlive a request)

    def count(self) -> int: ...

    def add(
        self, records: list[PlaceRecord], replace: bool = False, *, checkpoint_sha256: str | None = None
    ) -> list[AddOutcome]: ...

    def get(self, place_id: str) -> PlaceRecord | None: ...

    def get_many(self, place_ids: Sequence[str]) -> dict[str, PlaceRecord]: ...

    def list(
        self, section: str | None = None, limit: int = 100, after: str | None = None
    ) -> list[PlaceRecord]: ...

    def delete(self, place_id: str) -> bool: ...

    def delete_section(self, section: str) -> int: ...

    def sections(self) -> list[tuple[str, int]]: ...

    def search(
        self, queries: np.ndarray, k: int, section: str | None = None, *, checkpoint_sha256: str | None = None
    ) -> list[list[Hit]]: ...

    def put_rig(self, rig_id: str, calib: dict) -> bool: ...

    def get_rig(self, rig_id: str) -> dict | None: ...

    def snapshot(self) -> dict: ...

    def rebuild(self) -> dict: ...

    def info(self) -> dict: ...

    def ping(self) -> None:
        """Raise ``StorageUnavailableError`` when the store cannot serve now (what /readyz reports)."""
        ...

    def close(self) -> None: ...


StoreOpener = Callable[..., PlaceStoreBackend]


def _open_embedded(*, dim: int, checkpoint_sha256: str, **options: Any) -> PlaceStoreBackend:
    from index.store import PlaceStore

    return PlaceStore(options.pop("data_dir"), dim=dim, checkpoint_sha256=checkpoint_sha256, **options)


def _open_milvus(*, dim: int, checkpoint_sha256: str, **options: Any) -> PlaceStoreBackend:
    from index.milvus import MilvusPlaceStore  # pymilvus is imported only when Milvus is used

    return MilvusPlaceStore(dim=dim, checkpoint_sha256=checkpoint_sha256, **options)


# name (the ``PRFUSION_STORE`` setting) -> opener(dim=, checkpoint_sha256=, **that store's options)
STORES: dict[str, StoreOpener] = {"embedded": _open_embedded, "milvus": _open_milvus}


def open_store(kind: str, *, dim: int, checkpoint_sha256: str, **options: Any) -> PlaceStoreBackend:
    """Open the store named ``kind`` with its own options (``data_dir=`` for embedded, ``uri=`` ...)."""
    try:
        opener = STORES[kind]
    except KeyError:
        raise ValueError(f"unknown place store {kind!r}; one of {', '.join(sorted(STORES))}") from None
    return opener(dim=dim, checkpoint_sha256=checkpoint_sha256, **options)


# ---- checks every store makes before it writes or searches, so both refuse the same requests -------------
def validate_records(records: Sequence[PlaceRecord], dim: int) -> np.ndarray:
    """Check every record before anything is written; returns the (n, dim) float32 descriptors."""
    seen: set[str] = set()
    vectors = np.zeros((len(records), dim), dtype=np.float32)
    for row, record in enumerate(records):
        pid = record.place_id
        if not isinstance(pid, str) or not pid:
            raise ValueError(f"record {row}: place_id must be a non-empty string, got {pid!r}")
        if pid in seen:
            raise ValueError(f"place_id {pid!r} appears more than once in this batch")
        seen.add(pid)
        if not isinstance(record.section, str) or not record.section:
            raise ValueError(f"place {pid!r}: section must be a non-empty string")
        if not isinstance(record.frame_sha256, str) or not record.frame_sha256:
            raise ValueError(f"place {pid!r}: frame_sha256 must be a non-empty string")
        for name in ("x", "y", "z", "yaw"):
            value = getattr(record, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"place {pid!r}: {name} must be a finite number, got {value!r}")
        if not isinstance(record.tags, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in record.tags.items()
        ):
            raise ValueError(f"place {pid!r}: tags must map strings to strings")
        vectors[row] = checked_vector(np.asarray(record.descriptor), dim, f"place {pid!r}")
    return vectors


def checked_vector(descriptor: np.ndarray, dim: int, what: str) -> np.ndarray:
    if descriptor.shape != (dim,):
        raise DescriptorMismatchError(
            f"{what}: descriptor has shape {descriptor.shape}, this store holds ({dim},) descriptors"
        )
    if not np.issubdtype(descriptor.dtype, np.number) or not np.all(np.isfinite(descriptor)):
        raise ValueError(f"{what}: descriptor has non-finite values")
    return descriptor.astype(np.float32)


def check_checkpoint(store_checkpoint: str, given: str | None) -> None:
    if given is not None and given != store_checkpoint:
        raise DescriptorMismatchError(
            f"descriptors come from checkpoint {given[:12]}…, the store holds checkpoint "
            f"{store_checkpoint[:12]}…; re-embed instead of mixing checkpoints"
        )


def validate_queries(queries: np.ndarray, k: int, dim: int) -> np.ndarray:
    """The (batch, dim) float32 C-contiguous query matrix, or the error a bad request deserves."""
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    matrix = np.asarray(queries)
    if matrix.ndim != 2 or matrix.shape[1] != dim:
        raise DescriptorMismatchError(f"queries have shape {matrix.shape}, expected (batch, {dim})")
    if not np.issubdtype(matrix.dtype, np.number) or not np.all(np.isfinite(matrix)):
        raise ValueError("queries have non-finite values")
    return np.ascontiguousarray(matrix, dtype=np.float32)
