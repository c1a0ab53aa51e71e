"""`prfusion bench index`: add/search throughput and latency of the index layer, flat vs IVF vs HNSW.

The FAISS part is benched directly (no SQLite inserts of a million rows): random unit descriptors are
added to ``IndexFlatL2``, the store's IVF (``index/ann.py``: IVF-PQ fast-scan + exact re-rank, built by
the same code the store uses) and, up to ``--hnsw-max`` places, ``IndexHNSWFlat``; single queries are
timed one at a time (p50, p99) and batched (queries/s). Recall@1 of the ANN indexes is measured against
exact flat search on two query sets:

* ``random``: fresh random unit vectors. In 384 dimensions every database vector is at almost the same
  distance from such a query (nearest ~1.22, typical ~1.41), so this is the worst case for any ANN
  method; it is what the issue asks for.
* ``revisit``: a stored descriptor plus Gaussian noise (``--revisit-noise``, cosine ~0.8 to the stored
  one), i.e. a vehicle coming back to an enrolled place: the realistic case for place recognition.

The PlaceStore (SQLite + FAISS, batches of 64 as the HTTP batch limit) is benched separately up to
``--store-max`` places. Flat single-query time is also reported as bytes scanned per second against a
measured single-thread memory copy bandwidth.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import json
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator

import numpy as np
import psutil
from tqdm import tqdm

from index.milvus_local import DEFAULT_GRACEFUL_MS, DEFAULT_TIME_TICK_MS
from index.threads import available_cores, configure_threads

DEFAULT_PLACES = (10_000, 100_000, 1_000_000)
_CHUNK = 50_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--places", type=int, action="append", help="database size (repeatable)")
    parser.add_argument("--dim", type=int, default=384, help="descriptor dimension")
    parser.add_argument("--queries", type=int, default=200, help="queries per query set")
    parser.add_argument("--k", type=int, default=10, help="neighbours per search (latency)")
    parser.add_argument("--hnsw-m", type=int, default=32)
    parser.add_argument("--ef-construction", type=int, default=200)
    parser.add_argument("--ef-search", default="16,32,64,128,256,512,1024,2048", help="comma list to sweep")
    parser.add_argument(
        "--nprobe", default="auto", help="IVF nprobe values to sweep, comma list; auto = nlist/32,/16,/8,/4"
    )
    parser.add_argument(
        "--hnsw-max",
        type=int,
        default=1_000_000,
        help="bench HNSW only up to N places (1M builds ~50 min here)",
    )
    parser.add_argument("--revisit-noise", type=float, default=0.75, help="noise norm of revisit queries")
    parser.add_argument("--store-max", type=int, default=100_000, help="bench PlaceStore up to N places")
    parser.add_argument("--threads", type=int, default=0, help="FAISS threads for builds (0 = all cores)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="one JSON object per line on stdout")
    parser.add_argument("--out", help="also append the JSON lines to this file")
    parser.add_argument(
        "--store",
        help="bench whole place stores side by side instead of bare FAISS: comma list of "
        "embedded,milvus (index/base.py STORES); rows 'store-<kind>'",
    )
    parser.add_argument(
        "--add-batch",
        type=int,
        default=64,
        help="--store: places per add call (64 = the HTTP batch limit; larger to bulk-load a 1M map)",
    )
    parser.add_argument(
        "--milvus-uri", help="Milvus to bench against (default: start a local one, index/milvus_local.py)"
    )
    parser.add_argument(
        "--milvus-index", default="HNSW,IVF_FLAT,FLAT", help="Milvus index types to bench, comma list"
    )
    parser.add_argument(
        "--milvus-consistency",
        default="CommitWait,Strong",
        help="Milvus consistency levels to time searches at (index/milvus.py; the first one enrols)",
    )
    parser.add_argument(
        "--milvus-time-tick-ms",
        type=int,
        default=DEFAULT_TIME_TICK_MS,
        help="proxy.timeTickInterval of the local Milvus",
    )
    parser.add_argument(
        "--milvus-config",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the local Milvus (repeatable), e.g. dataCoord.segment.sealProportion=0.9",
    )
    parser.add_argument(
        "--milvus-graceful-ms",
        type=int,
        default=DEFAULT_GRACEFUL_MS,
        help="common.gracefulTime of the local Milvus (--milvus-uri: the server's), CommitWait's write wait",
    )


def random_unit(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """n random unit vectors (uniform on the sphere), float32, made in chunks to bound temporaries."""
    out = np.empty((n, dim), dtype=np.float32)
    for start in range(0, n, _CHUNK):
        block = rng.standard_normal((min(_CHUNK, n - start), dim), dtype=np.float32)
        block /= np.linalg.norm(block, axis=1, keepdims=True)
        out[start : start + len(block)] = block
    return out


def revisit_queries(rng: np.random.Generator, database: np.ndarray, n: int, noise: float) -> np.ndarray:
    """Stored vectors plus isotropic noise of norm ~``noise``, renormalised."""
    picks = rng.choice(len(database), size=n, replace=False)
    noisy = database[picks] + noise * random_unit(rng, n, database.shape[1])
    return (noisy / np.linalg.norm(noisy, axis=1, keepdims=True)).astype(np.float32)


def rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def milvus_config(items: list[str]) -> dict[str, str]:
    """``KEY=VALUE`` flags as the local server's extra settings."""
    pairs = [item.partition("=") for item in items]
    bad = [item for item, (_, sep, value) in zip(items, pairs, strict=True) if not sep or not value]
    if bad:
        raise SystemExit(f"--milvus-config wants KEY=VALUE, got {bad[0]!r}")
    return {key.strip(): value.strip() for key, _, value in pairs}


def process_rss_mb(pid: int | None) -> float | None:
    """Resident memory of another process (the local Milvus: what a map of this size costs it)."""
    if pid is None:
        return None
    try:
        return round(psutil.Process(pid).memory_info().rss / 2**20, 1)
    except psutil.Error:
        return None


def percentile_ms(samples: list[float], q: float) -> float:
    return round(float(np.percentile(samples, q)) * 1000, 4)


def time_single_queries(search: Callable[[np.ndarray], object], queries: np.ndarray) -> list[float]:
    """Seconds per query, one query per call (what a vehicle's request costs)."""
    search(queries[:1])  # warm caches and lazy init
    samples = []
    for row in range(len(queries)):
        started = time.perf_counter()
        search(queries[row : row + 1])
        samples.append(time.perf_counter() - started)
    return samples


def copy_bandwidth_gbs(megabytes: int = 512) -> float:
    """Single-thread memory bandwidth: bytes read + written per second by a large array copy."""
    src = np.ones(megabytes * 2**20 // 4, dtype=np.float32)
    dst = np.empty_like(src)
    best = float("inf")
    for _ in range(3):
        started = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - started)
    return round(2 * src.nbytes / best / 1e9, 2)


def _ann_rows(
    query_sets: dict[str, np.ndarray],
    truth: dict[str, np.ndarray],
    build_threads: int,
    top1: Callable[[np.ndarray], np.ndarray],
    search_k: Callable[[np.ndarray], object],
    head: dict,
    memory: dict,
    settings: dict,
) -> Iterator[dict]:
    """One result row per query set of an ANN index: ``head``, the measurements, ``memory``, the query set
    and the index ``settings``."""
    for name, queries in query_sets.items():
        measured = measure_ann(top1, search_k, queries, truth[name], build_threads)
        yield {**head, **measured, **memory, "queries": name, **settings, "threads_single_query": 1}


def measure_ann(
    top1: Callable[[np.ndarray], np.ndarray],
    search_k: Callable[[np.ndarray], object],
    queries: np.ndarray,
    truth: np.ndarray,
    build_threads: int,
) -> dict:
    """Recall@1 and batched queries/s (all threads), then single-query latency (one FAISS thread)."""
    import faiss

    faiss.omp_set_num_threads(build_threads)
    started = time.perf_counter()
    found = top1(queries)
    batch_s = time.perf_counter() - started
    faiss.omp_set_num_threads(1)
    samples = time_single_queries(search_k, queries)
    return {
        "search_ms_p50": percentile_ms(samples, 50),
        "search_ms_p99": percentile_ms(samples, 99),
        "search_qps_batched": round(len(queries) / batch_s, 1),
        "recall_at_1": round(float(np.mean(found == truth)), 4),
    }


def bench_faiss(args: argparse.Namespace, places: int, build_threads: int) -> Iterator[dict]:
    """Flat and HNSW at one size; yields the JSON rows."""
    import faiss

    rng = np.random.default_rng(args.seed + places)
    database = random_unit(rng, places, args.dim)
    query_sets = {
        "random": random_unit(rng, args.queries, args.dim),
        "revisit": revisit_queries(rng, database, args.queries, args.revisit_noise),
    }
    common = {"places": places, "dim": args.dim, "k": args.k, "machine": machine()}

    faiss.omp_set_num_threads(build_threads)
    before = rss_mb()
    started = time.perf_counter()
    flat = faiss.IndexFlatL2(args.dim)
    flat.add(database)
    flat_add_s = time.perf_counter() - started
    flat_mb = rss_mb() - before
    flat_index_mb = flat.ntotal * args.dim * 4 / 2**20
    truth = {name: flat.search(q, 1)[1][:, 0] for name, q in query_sets.items()}
    started = time.perf_counter()
    flat.search(query_sets["random"], args.k)
    flat_batch_s = time.perf_counter() - started
    faiss.omp_set_num_threads(1)
    flat_queries = query_sets["random"][: min(args.queries, 100 if places >= 500_000 else args.queries)]
    samples = time_single_queries(functools.partial(flat.search, k=args.k), flat_queries)
    scanned = places * args.dim * 4
    yield {
        "index": "flat",
        **common,
        "add_per_s": round(places / flat_add_s),
        "search_ms_p50": percentile_ms(samples, 50),
        "search_ms_p99": percentile_ms(samples, 99),
        "search_qps_batched": round(args.queries / flat_batch_s, 1),
        "recall_at_1": 1.0,
        "memory_mb": round(flat_mb, 1),
        "index_mb": round(flat_index_mb, 1),
        "bytes_scanned_per_query": scanned,
        "scan_gb_per_s": round(scanned / float(np.median(samples)) / 1e9, 2),
        "threads_single_query": 1,
    }
    del flat
    gc.collect()

    yield from bench_ivf(args, database, query_sets, truth, common, build_threads)
    if places > args.hnsw_max:
        return

    faiss.omp_set_num_threads(build_threads)
    before = rss_mb()
    hnsw = faiss.IndexHNSWFlat(args.dim, args.hnsw_m)
    hnsw.hnsw.efConstruction = args.ef_construction
    started = time.perf_counter()
    for start in tqdm(range(0, places, _CHUNK), desc=f"hnsw build {places}", unit="chunk", file=sys.stderr):
        hnsw.add(database[start : start + _CHUNK])
    hnsw_add_s = time.perf_counter() - started
    hnsw_mb = rss_mb() - before
    graph = hnsw.hnsw
    hnsw_index_mb = (places * args.dim * 4 + graph.neighbors.size() * 4 + graph.offsets.size() * 8) / 2**20
    for ef in [int(v) for v in args.ef_search.split(",")]:
        hnsw.hnsw.efSearch = max(ef, args.k)
        yield from _ann_rows(
            query_sets,
            truth,
            build_threads,
            lambda q, h=hnsw: h.search(q, 1)[1][:, 0],
            functools.partial(hnsw.search, k=args.k),
            {"index": "hnsw", **common, "add_per_s": round(places / hnsw_add_s)},
            {"memory_mb": round(hnsw_mb, 1), "index_mb": round(hnsw_index_mb, 1)},
            {
                "hnsw_m": args.hnsw_m,
                "ef_construction": args.ef_construction,
                "ef_search": hnsw.hnsw.efSearch,
                "build_s": round(hnsw_add_s, 1),
            },
        )
    del hnsw, database
    gc.collect()


def bench_ivf(
    args: argparse.Namespace,
    database: np.ndarray,
    query_sets: dict[str, np.ndarray],
    truth: dict[str, np.ndarray],
    common: dict,
    build_threads: int,
) -> Iterator[dict]:
    """The store's IVF index (trained and searched exactly as PlaceIndex does), over an nprobe sweep."""
    import faiss

    from index.ann import AnnConfig, PlaceIndex, ivf_factory_string

    places = len(database)
    config = AnnConfig(flat_max=0, ivf_min_places=min(1_000, places))
    seqs = np.arange(places, dtype=np.int64)
    labels = [""] * places
    faiss.omp_set_num_threads(build_threads)
    before = rss_mb()
    started = time.perf_counter()
    index = PlaceIndex.build(args.dim, config, seqs, database, labels, labels, index_type="ivf")
    build_s = time.perf_counter() - started
    memory_mb = rss_mb() - before
    nlist = index.ivf_nlist
    if args.nprobe == "auto":
        sweep = sorted({max(1, nlist // d) for d in (32, 16, 8, 4)})
    else:
        sweep = [int(v) for v in args.nprobe.split(",")]
    for nprobe in sweep:
        index.config = dataclasses.replace(config, ivf_nprobe=nprobe)
        yield from _ann_rows(
            query_sets,
            truth,
            build_threads,
            lambda q, i=index: np.asarray([hits[0].seq for hits in i.search(q, 1)]),
            functools.partial(index.search, k=args.k),
            {"index": "ivf", **common, "add_per_s": round(places / build_s)},
            {"memory_mb": round(memory_mb, 1)},
            {
                "ivf": ivf_factory_string(args.dim, nlist),
                "ivf_nlist": nlist,
                "ivf_nprobe": min(nprobe, nlist),
                "ivf_k_factor": config.ivf_k_factor,
                "default_nprobe": config.nprobe_for(nlist),
                "build_s": round(build_s, 1),
            },
        )
    del index
    gc.collect()


def bench_store(args: argparse.Namespace, places: int) -> dict:
    """PlaceStore end to end: SQLite commits (WAL, synchronous=FULL) + FAISS flat, batches of 64."""
    import faiss

    from index.store import PlaceStore
    from index.types import PlaceRecord

    rng = np.random.default_rng(args.seed)
    database = random_unit(rng, places, args.dim)
    queries = revisit_queries(rng, database, args.queries, args.revisit_noise)
    with tempfile.TemporaryDirectory(prefix="prfusion-bench-") as data_dir:
        store = PlaceStore(data_dir, args.dim, "bench", flat_max=places, snapshot_every=0)
        batch = 64
        add_s = _enrol(store, "store", database, PlaceRecord, batch)
        faiss.omp_set_num_threads(1)  # the service setting (index/threads.py)
        samples = time_single_queries(lambda q: store.search(q, args.k), queries)
        section_samples = time_single_queries(lambda q: store.search(q, args.k, section="s0"), queries)
        started = time.perf_counter()
        snap = store.snapshot()
        snapshot_s = time.perf_counter() - started
        store.close()
        started = time.perf_counter()
        PlaceStore(data_dir, args.dim, "bench", flat_max=places, snapshot_every=0).close()
        reopen_s = time.perf_counter() - started
    return {
        "index": "store-flat",
        "places": places,
        "dim": args.dim,
        "k": args.k,
        "add_per_s": round(places / add_s),
        "add_batch": batch,
        "search_ms_p50": percentile_ms(samples, 50),
        "search_ms_p99": percentile_ms(samples, 99),
        "section_search_ms_p50": percentile_ms(section_samples, 50),
        "recall_at_1": 1.0,
        "memory_mb": None,
        "threads_single_query": 1,
        "snapshot_s": round(snapshot_s, 3),
        "snapshot_bytes": snap["bytes"],
        "reopen_from_snapshot_s": round(reopen_s, 3),
        "sqlite": "WAL, synchronous=FULL",
        "machine": machine(),
    }


def _exact_top1(database: np.ndarray, queries: np.ndarray) -> np.ndarray:
    import faiss

    flat = faiss.IndexFlatL2(database.shape[1])
    flat.add(database)
    return flat.search(queries, 1)[1][:, 0]


def bench_place_stores(args: argparse.Namespace, places: int, kinds: list[str]) -> Iterator[dict]:
    """Each store through the same PlaceStoreBackend calls the service makes: add in batches of 64
    (the HTTP batch limit; each add is the idempotency read + the write), single revisit queries
    (p50/p99, k), section-filtered queries, recall@1 against exact search. Milvus: one collection,
    enrolled once and re-indexed per index type (add/s does not depend on it: Milvus indexes sealed
    segments in the background), searched at each consistency level."""
    import faiss

    from index.base import open_store
    from index.types import PlaceRecord

    rng = np.random.default_rng(args.seed)
    database = random_unit(rng, places, args.dim)
    queries = revisit_queries(rng, database, args.queries, args.revisit_noise)
    truth = _exact_top1(database, queries)
    server = None
    try:
        for kind in kinds:
            with tempfile.TemporaryDirectory(prefix="prfusion-bench-") as data_dir:
                options: dict = {"data_dir": data_dir}
                index_types: list[str | None] = [None]
                if kind == "milvus":
                    if args.milvus_uri is None and server is None:
                        from index.milvus_local import LocalMilvus

                        server = LocalMilvus(
                            tempfile.mkdtemp(prefix="prfusion-bench-milvus-"),
                            time_tick_ms=args.milvus_time_tick_ms,
                            graceful_ms=args.milvus_graceful_ms,
                            extra_config=milvus_config(args.milvus_config),
                        )
                        server.start()
                    index_types = args.milvus_index.split(",")
                    options = {
                        "uri": args.milvus_uri or server.uri,
                        "index_type": index_types[0],
                        "collection_prefix": f"bench{int(time.time())}_",
                        "consistency": args.milvus_consistency.split(",")[0],
                        "commit_wait_ms": args.milvus_graceful_ms,
                        "timeout_s": 120.0,  # a loaded machine: 5 s reads timed out during the 100k enrolment
                    }
                store = open_store(kind, dim=args.dim, checkpoint_sha256="bench" * 13, **options)
                try:
                    add_s = _enrol(store, kind, database, PlaceRecord, args.add_batch)
                    faiss.omp_set_num_threads(1)  # the service setting (index/threads.py)
                    for index_type in index_types:
                        rows = _measure_store(args, kind, store, index_type, add_s, queries, truth)
                        for row in rows:
                            if kind == "milvus" and server is not None:
                                row["server_rss_mb"] = process_rss_mb(server.pid)
                                row["milvus_config"] = server.extra_config or None
                            yield row
                finally:
                    store.close()
    finally:
        if server is not None:
            server.stop()
            shutil.rmtree(server.data_dir, ignore_errors=True)  # hundreds of MB per server (etcd, rocksmq)


def _enrol(store, kind: str, database: np.ndarray, record_type, batch: int = 64) -> float:
    places = len(database)
    started = time.perf_counter()
    for start in tqdm(range(0, places, batch), desc=f"{kind} add {places}", unit="batch", file=sys.stderr):
        records = [
            record_type(f"p{i:08d}", f"s{i // 1000}", float(i), 0.0, database[i], f"frame{i}")
            for i in range(start, min(start + batch, places))
        ]
        store.add(records)
    add_s = time.perf_counter() - started
    if kind == "milvus":
        store.snapshot()  # seal the segments so Milvus builds the index (a fleet map is long sealed)
    return add_s


def _measure_store(args, kind, store, index_type, add_s, queries, truth) -> Iterator[dict]:
    places = args.current_places
    started = time.perf_counter()
    if kind == "milvus":
        if store.info()["index_type"] != index_type:
            store.change_index(index_type)
        _wait_milvus_indexed(store, places)
        # reload: the query node then serves the sealed, indexed segment, as it does a long-enrolled map;
        # without it HNSW at 20k measured 11.9 ms p50, with it 5.4 ms (two runs, shared machine, load ~6-8)
        store._client.release_collection(store.collection, timeout=120)
        store._client.load_collection(store.collection, timeout=600)
    ready_s = time.perf_counter() - started
    # sealed segments the query node searches one by one (each with its own index): the search cost
    # grows with their number, which depends on how the map was enrolled
    segments = len(store._client.list_loaded_segments(store.collection)) if kind == "milvus" else None
    levels = args.milvus_consistency.split(",") if kind == "milvus" else [None]
    floor = (
        time_single_queries(lambda q: store._client.get_load_state(store.collection), queries)
        if kind == "milvus"
        else None
    )
    enrolled_at = levels[0]  # the level the store was opened (and enrolled) at
    for level in levels:
        if level is not None:
            store.consistency = level
        found = [store.search(q[None], 1)[0][0].place_id for q in queries]
        recall = float(np.mean([f == f"p{t:08d}" for f, t in zip(found, truth, strict=True)]))
        samples = time_single_queries(lambda q: store.search(q, args.k), queries)
        section_samples = time_single_queries(lambda q: store.search(q, args.k, section="s0"), queries)
        info = store.info()
        yield {
            "index": f"store-{kind}",
            "places": places,
            "dim": args.dim,
            "k": args.k,
            "add_per_s": round(places / add_s),
            "add_batch": args.add_batch,
            "search_ms_p50": percentile_ms(samples, 50),
            "search_ms_p99": percentile_ms(samples, 99),
            "section_search_ms_p50": percentile_ms(section_samples, 50),
            "recall_at_1": round(recall, 4),
            "queries": "revisit",
            "memory_mb": None,
            "store_index_type": info.get("index_type"),
            "store_params": info.get("params"),
            "consistency": level,
            "enrolled_at": enrolled_at,
            "commit_wait_ms": args.milvus_graceful_ms if enrolled_at == "CommitWait" else None,
            "time_tick_ms": args.milvus_time_tick_ms if kind == "milvus" else None,
            "graceful_ms": args.milvus_graceful_ms if kind == "milvus" else None,
            # one small RPC (get_load_state) from the same client: the floor under any Milvus search
            "rpc_floor_ms_p50": percentile_ms(floor, 50) if floor else None,
            "index_ready_s": round(ready_s, 2),
            "segments": segments,
            "machine": machine(),
        }
    if enrolled_at is not None:
        store.consistency = enrolled_at


def _wait_milvus_indexed(store, places: int, timeout: float = 1800.0) -> None:
    client = store._client
    names = client.list_indexes(store.collection)
    deadline = time.monotonic() + timeout
    while names and time.monotonic() < deadline:
        described = client.describe_index(store.collection, names[0])
        if int(described.get("indexed_rows", 0)) >= places and described.get("state") == "Finished":
            return
        time.sleep(1.0)


def machine() -> str:
    return f"{available_cores()}-core CPU, no GPU"


def main(args: argparse.Namespace) -> int:
    build_threads = args.threads or available_cores()
    configure_threads(torch_threads=None, faiss_threads=build_threads)
    sizes = args.places or list(DEFAULT_PLACES)
    out = open(args.out, "a") if args.out else None  # noqa: SIM115 - closed below

    def emit(row: dict) -> None:
        line = json.dumps(row)
        if args.json:
            print(line, flush=True)
        else:
            extra = f" queries={row['queries']}" if "queries" in row else ""
            extra += f" ef={row['ef_search']}" if "ef_search" in row else ""
            extra += f" nprobe={row['ivf_nprobe']}/{row['ivf_nlist']}" if "ivf_nprobe" in row else ""
            print(
                f"{row['index']:>10} N={row['places']:>8}{extra}: add {row['add_per_s']}/s, "
                f"search p50 {row['search_ms_p50']} ms p99 {row['search_ms_p99']} ms, "
                f"recall@1 {row['recall_at_1']}, memory {row['memory_mb']} MB",
                flush=True,
            )
        if out is not None:
            out.write(line + "\n")
            out.flush()

    if args.store:
        try:
            for places in sizes:
                args.current_places = places
                for row in bench_place_stores(args, places, args.store.split(",")):
                    emit(row)
        finally:
            if out is not None:
                out.close()
        return 0
    try:
        emit(
            {
                "index": "memory-bandwidth",
                "places": 0,
                "dim": args.dim,
                "copy_gb_per_s_1thread": copy_bandwidth_gbs(),
                "add_per_s": None,
                "search_ms_p50": None,
                "search_ms_p99": None,
                "recall_at_1": None,
                "memory_mb": None,
                "machine": machine(),
            }
        )
        for places in sizes:
            if places <= args.store_max:
                emit(bench_store(args, places))
                configure_threads(torch_threads=None, faiss_threads=build_threads)
            for row in bench_faiss(args, places, build_threads):
                emit(row)
    finally:
        if out is not None:
            out.close()
    summary = f"bench index: sizes {sizes}, dim {args.dim}, {args.queries} queries per set, {machine()}"
    print(summary, file=sys.stderr)
    return 0
