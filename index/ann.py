"""The in-memory search structure: a FAISS index keyed by seq plus the labels of the live places.

It is a cache of SQLite, rebuilt or replayed at start, and it is *not* thread-safe on its own: the
store guards it with a reader/writer lock (many searches at once, mutations exclusive).

* ``flat``: ``IndexIDMap2(IndexFlatL2)``, exact; deletions are real (``remove_ids``).
* ``ivf`` (the default ANN): ``IndexIDMap2(IndexRefineFlat(IndexIVFPQFastScan))``: k-means cells
  (nlist ~ 4 sqrt(N)), 4-bit PQ codes scanned with SIMD look-up tables in ``nprobe`` = nlist / 8 cells,
  and the best ``k_factor`` x k candidates re-ranked by exact L2 on the stored vectors. It is trained on
  the vectors it is built from (a sample), so it is only ever made by :meth:`PlaceIndex.build`; the store
  re-trains it when the store has grown enough that the cells are too coarse. Fast-scan ignores FAISS ID
  selectors, so tombstones and section filters are applied to an over-fetched candidate list instead.
* ``hnsw``: ``IndexIDMap2(IndexHNSWFlat)``. At a million vectors it needs a far larger ``ef`` and
  search time for the recall ``ivf`` reaches, and far longer to build (docs/BENCHMARKS.md § Index).

HNSW and IVF cannot remove, so deleted seqs become tombstones that every search excludes (HNSW with an
``IDSelector``; the graph still routes through them), and the store compacts the index when tombstones
pile up.

Section filtering: a flat index scans with an ``IDSelectorBatch`` of the section's seqs (exact); the ANN
indexes answer sections up to ``exact_section_max`` places by exact search over their vectors (small
map sections are the common case and ANN recall collapses under very selective filters) and larger
ones through the ANN (HNSW with the selector, IVF over-fetching and filtering), falling back to exact
search when the ANN returns too few.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import faiss
import numpy as np
from tqdm import tqdm

from index.types import Hit

INDEX_TYPES = ("flat", "hnsw", "ivf")
_BUILD_CHUNK = 20_000
_IVF_TRAIN_PER_CELL = 50  # k-means sample: 50 vectors per cell (FAISS warns below 39)
_IVF_MAX_FETCH = 1_024  # over-fetch cap for post-filtered IVF searches; beyond it, exact search
_IVF_MIN_FETCH = 16  # x k_factor PQ candidates re-ranked at least (cheap, and saves tiny-k recall)


@dataclass(frozen=True)
class AnnConfig:
    """How the store chooses and tunes its FAISS index; recorded in ``info()["params"]``."""

    flat_max: int = 50_000  # exact flat search up to this many places, then ``ann``
    ann: str = "ivf"  # "ivf", "hnsw", or "flat" to stay exact at any size
    hnsw_m: int = 32
    ef_construction: int = 200
    ef_search: int = 128
    ivf_nlist: int = 0  # 0: the power of two nearest 4 sqrt(places) at build time
    ivf_nprobe: int = 0  # 0: nlist / 8 (its recall: docs/BENCHMARKS.md § Index)
    ivf_k_factor: int = 4  # PQ candidates re-ranked exactly per requested neighbour
    ivf_min_places: int = 1_000  # too few vectors to train cells below this: such a store stays flat
    exact_section_max: int = 20_000

    def __post_init__(self) -> None:
        if self.ann not in INDEX_TYPES:
            raise ValueError(f"unknown ann type {self.ann!r}; choose one of {', '.join(INDEX_TYPES)}")
        if self.flat_max < 0 or self.hnsw_m < 2 or self.ef_construction < 1 or self.ef_search < 1:
            raise ValueError(f"invalid index parameters: {self}")
        if self.ivf_nlist < 0 or self.ivf_nprobe < 0 or self.ivf_k_factor < 1 or self.ivf_min_places < 16:
            raise ValueError(f"invalid IVF parameters: {self}")

    def index_type_for(self, places: int) -> str:
        """The index type a store of ``places`` places should use."""
        if self.ann == "flat" or places <= self.flat_max:
            return "flat"
        if self.ann == "ivf" and places < self.ivf_min_places:
            return "flat"
        return self.ann

    def nlist_for(self, places: int) -> int:
        """IVF cells for a build over ``places`` vectors (at least 39 training vectors per cell)."""
        if self.ivf_nlist:
            return max(1, min(self.ivf_nlist, places // 39))
        target = 4.0 * math.sqrt(max(places, 1))
        return max(1, min(2 ** round(math.log2(target)), places // 39))

    def nprobe_for(self, nlist: int) -> int:
        return min(nlist, self.ivf_nprobe or max(1, nlist // 8))


def ivf_factory_string(dim: int, nlist: int) -> str:
    """4-bit fast-scan PQ, 8 dimensions per sub-quantizer (2 for small dims, at least 16 sub-quantizers)
    where the dimension allows, else 8-bit scalar codes; exact re-ranking on top."""
    if dim % 16:
        return f"IVF{nlist},SQ8,RFlat"
    return f"IVF{nlist},PQ{max(dim // 8, min(dim // 2, 16))}x4fs,RFlat"


def new_faiss_index(
    dim: int, index_type: str, config: AnnConfig, train: np.ndarray | None = None
) -> faiss.IndexIDMap2:
    """An empty FAISS index of the given type, with stable int64 ids (the store's seq).

    ``ivf`` is trained here on ``train`` (a deterministic sample of it): the vectors it will hold."""
    if index_type == "flat":
        inner = faiss.IndexFlatL2(dim)
    elif index_type == "hnsw":
        inner = faiss.IndexHNSWFlat(dim, config.hnsw_m)
        inner.hnsw.efConstruction = config.ef_construction
        inner.hnsw.efSearch = config.ef_search
    elif index_type == "ivf":
        if train is None or len(train) < config.ivf_min_places:
            raise ValueError(
                f"an IVF index is trained on at least {config.ivf_min_places} of the vectors it holds"
            )
        nlist = config.nlist_for(len(train))
        inner = faiss.index_factory(dim, ivf_factory_string(dim, nlist))
        sample_size = min(len(train), nlist * _IVF_TRAIN_PER_CELL)
        picks = np.sort(np.random.default_rng(0).choice(len(train), size=sample_size, replace=False))
        inner.train(np.ascontiguousarray(train[picks], dtype=np.float32))
    else:
        raise ValueError(f"unknown index type {index_type!r}")
    return faiss.IndexIDMap2(inner)


def index_type_of(index: faiss.Index) -> str:
    """``flat`` or ``hnsw`` for an index made by :func:`new_faiss_index` (e.g. one read from disk)."""
    if not isinstance(index, faiss.IndexIDMap2):
        raise ValueError(f"expected an IndexIDMap2, got {type(index).__name__}")
    inner = faiss.downcast_index(index.index)
    if isinstance(inner, faiss.IndexHNSWFlat):
        return "hnsw"
    if isinstance(inner, faiss.IndexRefineFlat):
        return "ivf"
    if isinstance(inner, faiss.IndexFlatL2):
        return "flat"
    raise ValueError(f"unsupported inner index {type(inner).__name__}")


def l2_from_squared(squared: np.ndarray) -> np.ndarray:
    """FAISS returns squared L2; the API promises plain L2 (rounding can make tiny values negative)."""
    return np.sqrt(np.maximum(squared, 0.0))


class PlaceIndex:
    """FAISS index + (place_id, section) of every live seq + tombstones; see the module docstring."""

    def __init__(
        self,
        dim: int,
        config: AnnConfig,
        faiss_index: faiss.IndexIDMap2 | None = None,
        index_type: str = "flat",
        train: np.ndarray | None = None,
    ) -> None:
        self.dim = dim
        self.config = config
        self.faiss_index = (
            faiss_index if faiss_index is not None else new_faiss_index(dim, index_type, config, train)
        )
        self.index_type = index_type_of(self.faiss_index)
        if self.faiss_index.d != dim:
            raise ValueError(f"index has dim {self.faiss_index.d}, store has dim {dim}")
        self._labels: dict[int, tuple[str, str]] = {}
        self._sections: dict[str, set[int]] = {}
        self._tombstones: set[int] = set()
        self._exclude: tuple[faiss.IDSelector, ...] | None = None  # keeps selector + inner alive
        self._section_id_cache: dict[str, np.ndarray] = {}
        self._section_selector_cache: dict[str, tuple[np.ndarray, faiss.IDSelector]] = {}

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def live_count(self) -> int:
        return len(self._labels)

    @property
    def tombstone_count(self) -> int:
        return len(self._tombstones)

    def stored_ids(self) -> np.ndarray:
        """Every seq held by the FAISS index, live or tombstoned."""
        return faiss.vector_to_array(self.faiss_index.id_map).astype(np.int64, copy=False)

    def params(self) -> dict:
        """Index parameters for ``info()``: what was chosen and how it is tuned."""
        out = {**asdict(self.config), "tombstones": self.tombstone_count, "faiss_version": faiss.__version__}
        if self.index_type == "hnsw":  # what the graph was built with (a snapshot may predate the config)
            hnsw = faiss.downcast_index(self.faiss_index.index).hnsw
            out["hnsw_m"] = int(hnsw.nb_neighbors(1))
            out["ef_construction"] = int(hnsw.efConstruction)
        if self.index_type == "ivf":
            ivf = faiss.extract_index_ivf(self.faiss_index.index)
            out["ivf_nlist"] = int(ivf.nlist)
            out["ivf_nprobe"] = self.config.nprobe_for(int(ivf.nlist))
            out["ivf_codes"] = ivf_factory_string(self.dim, int(ivf.nlist))
        return out

    @property
    def ivf_nlist(self) -> int:
        """Cells of an IVF index (0 for other types): the store re-trains when they grow too coarse."""
        if self.index_type != "ivf":
            return 0
        return int(faiss.extract_index_ivf(self.faiss_index.index).nlist)

    # ---- mutation (caller holds the exclusive lock) -----------------------------------------
    def add(
        self, seqs: Sequence[int], vectors: np.ndarray, place_ids: Sequence[str], sections: Sequence[str]
    ) -> None:
        """Add live entries. ``vectors`` is (n, dim) float32; seqs must be new to this index."""
        if len(seqs) == 0:
            return
        ids = np.asarray(seqs, dtype=np.int64)
        vectors = np.ascontiguousarray(vectors, dtype=np.float32)
        if vectors.shape != (len(ids), self.dim):
            raise ValueError(f"vectors have shape {vectors.shape}, expected ({len(ids)}, {self.dim})")
        self._add_chunked(ids, vectors)
        for seq, place_id, section in zip(ids.tolist(), place_ids, sections, strict=True):
            self._labels[seq] = (place_id, section)
            self._sections.setdefault(section, set()).add(seq)
            self._invalidate_section(section)

    def remove(self, seqs: Iterable[int]) -> int:
        """Remove entries: really for flat, as tombstones for HNSW and IVF. Unknown seqs are ignored."""
        gone = [seq for seq in seqs if seq in self._labels]
        for seq in gone:
            _, section = self._labels.pop(seq)
            members = self._sections[section]
            members.discard(seq)
            if not members:
                del self._sections[section]
            self._invalidate_section(section)
        self.forget(gone)
        return len(gone)

    def forget(self, seqs: Sequence[int]) -> None:
        """Drop seqs from the FAISS index that carry no label (e.g. stale entries of a snapshot)."""
        if not seqs:
            return
        ids = np.asarray(seqs, dtype=np.int64)
        if self.index_type == "flat":
            self.faiss_index.remove_ids(faiss.IDSelectorBatch(ids))
            return
        self._tombstones.update(ids.tolist())
        if self.index_type == "hnsw":  # IVF filters hits by label instead (fast-scan ignores selectors)
            inner = faiss.IDSelectorBatch(np.fromiter(self._tombstones, dtype=np.int64))
            self._exclude = (faiss.IDSelectorNot(inner), inner)

    def _add_chunked(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        progress = len(ids) > 5 * _BUILD_CHUNK
        starts = range(0, len(ids), _BUILD_CHUNK)
        for start in tqdm(starts, desc=f"index {self.index_type}", unit="chunk", disable=not progress):
            stop = start + _BUILD_CHUNK
            self.faiss_index.add_with_ids(vectors[start:stop], ids[start:stop])

    # ---- reads (caller holds at least the shared lock) ---------------------------------------
    def labels(self, seq: int) -> tuple[str, str] | None:
        return self._labels.get(seq)

    def vectors_of(self, seqs: np.ndarray) -> np.ndarray:
        """The stored vectors of the given seqs, (n, dim) float32."""
        if len(seqs) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        return self.faiss_index.reconstruct_batch(np.asarray(seqs, dtype=np.int64))

    def live_entries(self) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
        """(seqs, vectors, place_ids, sections) of every live entry, for rebuilding another index."""
        seqs = np.fromiter(sorted(self._labels), dtype=np.int64, count=len(self._labels))
        vectors = np.zeros((len(seqs), self.dim), dtype=np.float32)
        for start in range(0, len(seqs), _BUILD_CHUNK):
            chunk = seqs[start : start + _BUILD_CHUNK]
            vectors[start : start + len(chunk)] = self.vectors_of(chunk)
        place_ids = [self._labels[s][0] for s in seqs.tolist()]
        sections = [self._labels[s][1] for s in seqs.tolist()]
        return seqs, vectors, place_ids, sections

    def search(self, queries: np.ndarray, k: int, section: str | None = None) -> list[list[Hit]]:
        """k nearest live places per query (L2 ascending), optionally only those of ``section``."""
        n_queries = len(queries)
        if section is None:
            candidates = self.live_count
            if candidates == 0:
                return [[] for _ in range(n_queries)]
        else:
            members = self._sections.get(section)
            if not members:
                return [[] for _ in range(n_queries)]
            candidates = len(members)
            small = candidates <= self.config.exact_section_max or candidates * 10 < self.faiss_index.ntotal
            if self.index_type != "flat" and small:
                return self._exact(queries, k, self._section_ids(section))
        k_eff = min(k, candidates)
        if self.index_type == "ivf":
            results = self._ivf_candidates(queries, k_eff, candidates, section)
        else:
            if section is None:
                selector = self._exclude[0] if self._exclude else None
            else:
                selector = self._section_selector(section)
            params = self._search_params(selector, k_eff)
            squared, ids = self.faiss_index.search(queries, k_eff, params=params)
            results = [self._hits(squared[row], ids[row]) for row in range(n_queries)]
        short = [row for row, hits in enumerate(results) if len(hits) < k_eff]
        if short:  # the ANN could not reach k live entries: answer those queries exactly
            pool = self._section_ids(section) if section is not None else np.fromiter(self._labels, np.int64)
            exact = self._exact(queries[short], k_eff, pool)
            for row, hits in zip(short, exact, strict=True):
                results[row] = hits
        return results

    def _ivf_candidates(
        self, queries: np.ndarray, k: int, candidates: int, section: str | None
    ) -> list[list[Hit]]:
        """IVF search over-fetching in proportion to what the filter (tombstones, section) drops."""
        total = self.faiss_index.ntotal
        fetch = min(total, _IVF_MAX_FETCH, math.ceil((k + 4) * total / candidates))
        ivf = faiss.extract_index_ivf(self.faiss_index.index)
        base = faiss.SearchParametersIVF()
        base.nprobe = self.config.nprobe_for(int(ivf.nlist))
        params = faiss.IndexRefineSearchParameters()
        params.k_factor = float(self.config.ivf_k_factor)
        params.base_index_params = base
        squared, ids = self.faiss_index.search(
            queries, max(fetch, k, min(total, _IVF_MIN_FETCH)), params=params
        )
        results = []
        for row in range(len(queries)):
            hits = self._hits(squared[row], ids[row])
            if section is not None:
                hits = [hit for hit in hits if self._labels[hit.seq][1] == section]
            results.append(hits[:k])
        return results

    def _search_params(self, selector: faiss.IDSelector | None, k: int) -> faiss.SearchParameters | None:
        if self.index_type == "hnsw":
            params = faiss.SearchParametersHNSW()
            params.efSearch = max(self.config.ef_search, k)
        elif selector is None:
            return None
        else:
            params = faiss.SearchParameters()
        if selector is not None:
            params.sel = selector
        return params

    def _section_ids(self, section: str) -> np.ndarray:
        ids = self._section_id_cache.get(section)
        if ids is None:
            # Benign race between readers: both compute the same value; mutations hold the write lock.
            ids = np.fromiter(self._sections[section], dtype=np.int64)
            self._section_id_cache[section] = ids
        return ids

    def _section_selector(self, section: str) -> faiss.IDSelector:
        entry = self._section_selector_cache.get(section)
        if entry is None:
            ids = self._section_ids(section)
            entry = (ids, faiss.IDSelectorBatch(ids))
            self._section_selector_cache[section] = entry
        return entry[1]

    def _invalidate_section(self, section: str) -> None:
        self._section_id_cache.pop(section, None)
        self._section_selector_cache.pop(section, None)

    def _exact(self, queries: np.ndarray, k: int, pool: np.ndarray) -> list[list[Hit]]:
        vectors = self.vectors_of(pool)
        squared, local = faiss.knn(
            np.ascontiguousarray(queries, dtype=np.float32), vectors, min(k, len(pool))
        )
        ids = np.where(local >= 0, pool[np.maximum(local, 0)], -1)
        return [self._hits(squared[row], ids[row]) for row in range(len(queries))]

    def _hits(self, squared: np.ndarray, ids: np.ndarray) -> list[Hit]:
        hits = []
        for distance, seq in zip(l2_from_squared(squared).tolist(), ids.tolist(), strict=True):
            label = self._labels.get(seq) if seq >= 0 else None
            if label is not None:
                hits.append(Hit(place_id=label[0], distance=float(distance), seq=int(seq)))
        return hits

    # ---- persistence ----------------------------------------------------------------------------
    def serialize(self) -> np.ndarray:
        """The FAISS index as a uint8 array (written to the snapshot from this buffer, uncopied)."""
        return faiss.serialize_index(self.faiss_index)

    @classmethod
    def from_bytes(cls, payload: bytes | memoryview, dim: int, config: AnnConfig) -> PlaceIndex:
        """An index read from snapshot bytes, without labels: the store attaches them from SQLite."""
        # No downcast_index here: the deserialised proxy owns the C++ object, and dropping it for a
        # downcast proxy would free the index under our feet. FAISS already returns IndexIDMap2.
        faiss_index = faiss.deserialize_index(np.frombuffer(payload, dtype=np.uint8))
        if not isinstance(faiss_index, faiss.IndexIDMap2):
            raise ValueError(f"snapshot holds a {type(faiss_index).__name__}, expected IndexIDMap2")
        return cls(dim, config, faiss_index=faiss_index)

    def attach_labels(self, labels: dict[int, tuple[str, str]]) -> None:
        """Label the entries of a freshly loaded index (seq -> (place_id, section)) from SQLite."""
        for seq, (place_id, section) in labels.items():
            self._labels[seq] = (place_id, section)
            self._sections.setdefault(section, set()).add(seq)
        self._section_id_cache.clear()
        self._section_selector_cache.clear()

    @classmethod
    def build(
        cls,
        dim: int,
        config: AnnConfig,
        seqs: np.ndarray,
        vectors: np.ndarray,
        place_ids: Sequence[str],
        sections: Sequence[str],
        index_type: str | None = None,
    ) -> PlaceIndex:
        """A fresh index of the type ``config`` picks for this many places (or ``index_type``),
        trained on ``vectors`` where the type needs training."""
        chosen = index_type or config.index_type_for(len(seqs))
        index = cls(dim, config, index_type=chosen, train=vectors if chosen == "ivf" else None)
        index.add(seqs, vectors, place_ids, sections)
        return index
