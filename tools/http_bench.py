"""`prfusion bench http [--json]`: the service end to end over loopback HTTP, in one run.

Starts one server process per setting compared (micro-batch size, torch threads, workers, worker
processes or threads; fresh data directory, the shipped checkpoint unless --checkpoint), enrolls a
SynthTown database run with batch enrollment, then measures query latency (p50/p99) and throughput at
1, 4 and 16 concurrent clients, interleaving the servers level by level. Payloads are encoded before
timing starts, so the numbers are the server's (decode + model + search + HTTP), not the client's
encoding.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from client import FramePayload, PRFusionClient
from service.settings import Settings
from tools.server import ServerProcess, percentiles

# Each client sends at least this many queries per level, so a level's throughput is measured at a
# steady state rather than dominated by the first burst and the last stragglers (at 2 per client the
# last forward pass often ran on one worker while the other idled).
_PER_CLIENT = 8


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument(
        "--checkpoint", type=Path, help="model checkpoint (default: the served prfusion++-robust-experts)"
    )
    parser.add_argument("--clients", default="1,4,16", help="concurrency levels, comma separated")
    parser.add_argument(
        "--queries",
        type=int,
        default=64,  # long enough at one client that the 16-vs-1 ratio holds between runs
        help=f"queries per client count level (at least {_PER_CLIENT} per client)",
    )
    parser.add_argument("--frames", type=int, default=32, help="database frames to enroll")
    parser.add_argument("--batch", type=int, default=16, help="frames per batch enrollment request")
    parser.add_argument("--seed", type=int, default=11, help="SynthTown seed of the frames")
    parser.add_argument(
        "--micro-batch",
        default="1,8",
        help="server micro-batch sizes to compare, comma separated (1 = no micro-batching), e.g. 1,8",
    )
    defaults = Settings.model_fields  # by default the bench measures the server as `prfusion serve` runs it
    parser.add_argument(
        "--torch-threads",
        default=str(defaults["torch_threads"].default),
        help="server torch thread counts to compare, comma separated, e.g. 1,2",
    )
    parser.add_argument(
        "--workers",
        default=str(defaults["workers"].default),
        help="server inference workers to compare (PRFUSION_WORKERS), comma separated, e.g. 1,2",
    )
    parser.add_argument(
        "--replicas",
        help="instead of the settings comparison: API replicas over one place store, e.g. "
        "'embedded:1,milvus:1,milvus:2' (Milvus: a local server, index/milvus_local.py)",
    )
    parser.add_argument("--out", type=Path, help="with --replicas: append the JSON report to this file")
    parser.add_argument(
        "--filler-places",
        type=int,
        default=0,
        help="with --replicas: first fill each store with this many random unit descriptors in the "
        "queries' section, so queries search a map of that size (e.g. 100000)",
    )
    parser.add_argument(
        "--milvus-time-tick-ms", type=int, default=20, help="proxy.timeTickInterval (--replicas)"
    )
    parser.add_argument(
        "--precision",
        default=defaults["precision"].default,
        help="server forward-pass arithmetic to compare (PRFUSION_PRECISION), e.g. fp32,bf16",
    )
    parser.add_argument(
        "--processes",
        default=str(int(defaults["inference_processes"].default)),
        help="1: workers are processes, 0: threads of the server (PRFUSION_INFERENCE_PROCESSES); e.g. 1,0",
    )


def _synthtown_payloads(seed: int, frames: int) -> tuple[list[FramePayload], list[dict], list[FramePayload]]:
    from sensordata.synthtown_layout import encode_png
    from synth.generate import synthtown_dataset

    dataset = synthtown_dataset(seed, frames=frames, conditions=("sun",))
    database = next(r for r in dataset.runs if r.role == "database")
    queries = next(r for r in dataset.runs if r.role == "query")

    def payload(frame) -> FramePayload:
        points = np.ascontiguousarray(frame.points, dtype="<f4").tobytes()
        return FramePayload("image.png", encode_png(frame.image), "points.bin", points)

    db_frames, metas = [], []
    for i in tqdm(range(len(database)), desc="render database", file=sys.stderr):
        frame = database[i]
        db_frames.append(payload(frame))
        metas.append({"place_id": f"bench-{i:06d}", "section": "bench", "x": frame.x, "y": frame.y})
    count = min(len(queries), 16)
    query_frames = [payload(queries[i]) for i in tqdm(range(count), desc="render queries", file=sys.stderr)]
    return db_frames, metas, query_frames


def bench_server(
    checkpoint: Path | None,
    data_dir: Path,
    micro_batch: int,
    torch_threads: int,
    workers: int = 1,
    processes: bool = True,
    env: dict[str, str] | None = None,
    token: str | None = None,
    precision: str = "fp32",
) -> ServerProcess:
    """`prfusion serve` in a child process with one setting compared, throwaway keys and data (``env``
    adds settings, e.g. the store; replicas over one store share ``token``)."""
    settings = {
        "PRFUSION_MICRO_BATCH_SIZE": str(micro_batch),
        "PRFUSION_TORCH_THREADS": str(torch_threads),
        "PRFUSION_WORKERS": str(workers),
        "PRFUSION_INFERENCE_PROCESSES": "1" if processes else "0",
        "PRFUSION_PRECISION": precision,
        **(env or {}),
    }
    token = token or secrets.token_urlsafe(16)
    return ServerProcess(data_dir, checkpoint, None, settings, token=token).start()


def fill_store(kind: str, env: dict[str, str], data_dir: Path, checkpoint: Path | None, places: int) -> dict:
    """Write ``places`` random unit descriptors (section "bench", the queries' section) into the store
    a setup's servers will open, through the store interface and before they start: enrolling a map of
    100,000 places through HTTP would take hours of forward passes. Milvus: flushed and indexed first,
    as a long-enrolled map is."""
    from index.base import open_store
    from index.bench import _wait_milvus_indexed, random_unit
    from index.types import PlaceRecord
    from model.checkpoint import DEFAULT_CHECKPOINT, file_sha256, read_checkpoint
    from model.network import descriptor_dim
    from service.state import store_options

    path = checkpoint or DEFAULT_CHECKPOINT
    dim = descriptor_dim(read_checkpoint(path)["config"])
    fields = {name.lower().removeprefix("prfusion_"): value for name, value in env.items()}
    settings = Settings(**fields, data_dir=data_dir)
    started = time.perf_counter()
    vectors = random_unit(np.random.default_rng(0), places, dim)
    with open_store(kind, dim=dim, checkpoint_sha256=file_sha256(path), **store_options(settings)) as store:
        for start in tqdm(range(0, places, 1000), desc=f"{kind} filler", unit="batch", file=sys.stderr):
            store.add(
                [
                    PlaceRecord(f"filler-{i:08d}", "bench", float(i), 0.0, vectors[i], f"filler{i}")
                    for i in range(start, min(start + 1000, places))
                ]
            )
        if kind == "milvus":
            store.snapshot()
            _wait_milvus_indexed(store, places)
    return {"places": places, "dim": dim, "seconds": round(time.perf_counter() - started, 1)}


def measure_queries(
    url: str | list[str], token: str, frames: list[FramePayload], clients: int, total: int
) -> dict:
    """``total`` queries spread over ``clients`` threads, each with its own connection; with several
    URLs (replicas) client i talks to replica i mod N, as a round-robin load balancer would."""
    urls = [url] if isinstance(url, str) else list(url)
    per_client = max(2, total // clients)  # run() asks for at least _PER_CLIENT
    latencies: list[float] = []
    server_timings: list[dict[str, float]] = []
    lock = threading.Lock()
    barrier = threading.Barrier(clients + 1)
    errors: list[str] = []

    def worker(index: int) -> None:
        with PRFusionClient(urls[index % len(urls)], token, timeout=300) as client:
            barrier.wait()
            for j in range(per_client):
                frame = frames[(index * per_client + j) % len(frames)]
                started = time.perf_counter()
                try:
                    answer = client.query(frame.image, frame.points, k=5, section="bench")
                except Exception as err:  # recorded, reported, not fatal to the other clients
                    errors.append(str(err))
                    continue
                with lock:
                    latencies.append(time.perf_counter() - started)
                    server_timings.append(answer["timing_ms"])

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    barrier.wait()
    started = time.perf_counter()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - started
    latency_ms = percentiles([seconds * 1000 for seconds in latencies], (50, 99))
    return {
        "clients": clients,
        "queries": len(latencies),
        "errors": len(errors),
        "p50_ms": latency_ms.get("p50", float("nan")),
        "p99_ms": latency_ms.get("p99", float("nan")),
        "throughput_qps": round(len(latencies) / wall, 2),
        # medians of the server's timing_ms: decode (+ rig), descriptor (preprocess + queue + model)
        "server_ms": {
            key: round(float(np.median([t[key] for t in server_timings])), 1)
            for key in ("decode", "descriptor", "search", "total")
            if server_timings
        },
    }


def measure_enroll(client: PRFusionClient, frames: list[FramePayload], metas: list[dict], batch: int) -> dict:
    started = time.perf_counter()
    for start in range(0, len(frames), batch):
        client.enroll_batch(frames[start : start + batch], metas[start : start + batch])
    seconds = time.perf_counter() - started
    return {
        "frames": len(frames),
        "batch": batch,
        "seconds": round(seconds, 2),
        "frames_per_s": round(len(frames) / seconds, 2),
    }


def batch_counters(url: str) -> tuple[float, float]:
    """(frames, forward passes) so far, from the server's /metrics batch-size histogram."""
    import httpx

    values = {"sum": 0.0, "count": 0.0}
    for line in httpx.get(f"{url}/metrics", timeout=30).text.splitlines():
        for key in values:
            if line.startswith(f"prfusion_inference_batch_size_{key} "):
                values[key] = float(line.split()[1])
    return values["sum"], values["count"]


def _ratio(results: list[dict]) -> tuple[str, float | None]:
    by_clients = {r["clients"]: r for r in results}
    top = max(by_clients)
    base = by_clients.get(1, {}).get("throughput_qps")
    return f"throughput_ratio_{top}_vs_1", (
        round(by_clients[top]["throughput_qps"] / base, 2) if base else None
    )


def run(args: argparse.Namespace) -> dict:
    """One server per micro-batch size, all up at once; each level is measured on every server in
    turn, so a change in the machine's load hits the settings being compared alike."""
    levels = [int(c) for c in args.clients.split(",") if c.strip()]
    variants = [
        (int(size), int(threads), int(workers), bool(int(processes)), precision.strip())
        for precision in args.precision.split(",")
        if precision.strip()
        for processes in args.processes.split(",")
        if processes.strip()
        for workers in args.workers.split(",")
        if workers.strip()
        for threads in args.torch_threads.split(",")
        if threads.strip()
        for size in args.micro_batch.split(",")
        if size.strip()
    ]
    db_frames, metas, query_frames = _synthtown_payloads(args.seed, args.frames)
    with tempfile.TemporaryDirectory(prefix="prfusion-bench-") as root:
        servers = [
            bench_server(
                args.checkpoint, Path(root) / f"mb{b}-t{t}-w{w}-p{int(p)}-{f}", b, t, w, p, precision=f
            )
            for b, t, w, p, f in variants
        ]
        try:
            runs = []
            for server in servers:  # all loaded before any is measured: loading takes both cores
                with PRFusionClient(server.url, server.token, timeout=300) as client:
                    client.wait_ready(timeout=300)
            for (size, threads, workers, processes, precision), server in zip(variants, servers, strict=True):
                with PRFusionClient(server.url, server.token, timeout=300) as client:
                    info = client.info()
                    warm = [
                        dict(m, place_id=f"warm-up-{i}", section="warm-up")
                        for i, m in enumerate(metas[: args.batch])
                    ]
                    measure_enroll(client, db_frames[: args.batch], warm, args.batch)
                    enroll = measure_enroll(client, db_frames, metas, args.batch)
                runs.append(
                    {
                        "micro_batch": size,
                        "torch_threads": threads,
                        "workers": workers,
                        "worker_processes": processes,
                        "precision": precision,
                        "batch_enroll": enroll,
                        "queries": [],
                    }
                )
            for clients in tqdm(levels, desc="query levels", file=sys.stderr):
                for result, server in zip(runs, servers, strict=True):
                    total = max(args.queries, _PER_CLIENT * clients)
                    # Unmeasured warm-up at this concurrency: a server idle while the others were measured
                    # has had cold pages reclaimed (this VM's kernel pages idle memory out within seconds).
                    measure_queries(server.url, server.token, query_frames, clients, 2 * clients)
                    frames_before, passes_before = batch_counters(server.url)
                    cpu_before = server.cpu_seconds()
                    level = measure_queries(server.url, server.token, query_frames, clients, total)
                    cpu_used = server.cpu_seconds() - cpu_before
                    frames_after, passes_after = batch_counters(server.url)
                    # CPU time is what a loaded, shared machine cannot distort much: efficiency per query.
                    level["server_cpu_ms_per_query"] = round(cpu_used * 1000 / max(1, level["queries"]), 1)
                    passes = passes_after - passes_before
                    level["frames_per_forward"] = (
                        round((frames_after - frames_before) / passes, 2) if passes else None
                    )
                    result["queries"].append(level)
        finally:
            for server in servers:
                server.stop()
    for result in runs:
        key, value = _ratio(result["queries"])
        result[key] = value
    return {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, no GPU",
        "load_average_1m": round(os.getloadavg()[0], 2),
        "model": info["model"],
        "checkpoint_sha256": info["checkpoint_sha256"][:16],
        "checkpoint": str(args.checkpoint) if args.checkpoint else "shipped default",
        "index": f"{info.get('index_backend')}/{info.get('index_type')}",
        "points_per_frame": int(np.mean([len(f.points) // 16 for f in query_frames])),
        "runs": runs,
    }


def run_replicas(args: argparse.Namespace) -> dict:
    """Each ``store:N`` setup in turn: N servers over one store, enrolment through the first, queries
    spread over all N at each client level. Setups are measured one after the other (each alone on
    the machine), not interleaved: N servers of one setup and N of the next do not fit in memory here."""
    levels = [int(c) for c in args.clients.split(",") if c.strip()]
    setups = [(kind, int(n)) for kind, n in (item.split(":") for item in args.replicas.split(","))]
    db_frames, metas, query_frames = _synthtown_payloads(args.seed, args.frames)
    token = secrets.token_urlsafe(16)
    results = []
    milvus = None
    with tempfile.TemporaryDirectory(prefix="prfusion-bench-") as root:
        try:
            for number, (kind, replicas) in enumerate(setups):
                env: dict[str, str] = {"PRFUSION_STORE": kind}
                if kind == "milvus":
                    if milvus is None:
                        from index.milvus_local import LocalMilvus

                        milvus = LocalMilvus(Path(root) / "milvus", time_tick_ms=args.milvus_time_tick_ms)
                        milvus.start()
                    env |= {
                        "PRFUSION_MILVUS_URI": milvus.uri,
                        "PRFUSION_MILVUS_COLLECTION_PREFIX": f"bench{number}_",
                    }
                data_dir = Path(root) / f"setup{number}"
                filler = None
                if args.filler_places:
                    filler = fill_store(kind, env, data_dir, args.checkpoint, args.filler_places)
                servers = [
                    bench_server(args.checkpoint, data_dir, 8, 1, workers=1, env=env, token=token)
                    for _ in range(replicas)
                ]
                try:
                    for server in servers:
                        with PRFusionClient(server.url, token, timeout=300) as client:
                            client.wait_ready(timeout=600)
                    with PRFusionClient(servers[0].url, token, timeout=300) as client:
                        info = client.info()
                        enroll = measure_enroll(client, db_frames, metas, args.batch)
                    urls = [server.url for server in servers]
                    queries = []
                    for clients in levels:
                        measure_queries(urls, token, query_frames, clients, 2 * clients)  # warm-up
                        total = max(args.queries, _PER_CLIENT * clients)
                        queries.append(measure_queries(urls, token, query_frames, clients, total))
                finally:
                    for server in servers:
                        server.stop()
                results.append(
                    {
                        "store": kind,
                        "replicas": replicas,
                        "index": f"{info.get('index_backend')}/{info.get('index_type')}",
                        "workers_per_replica": 1,
                        "batch_enroll": enroll,
                        "filler": filler,
                        "places": (filler or {}).get("places", 0) + len(db_frames),
                        "queries": queries,
                    }
                )
        finally:
            if milvus is not None:
                milvus.stop()
    return {
        "bench": "http-replicas",
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, no GPU",
        "load_average_1m": round(os.getloadavg()[0], 2),
        "model": info["model"],
        "checkpoint": str(args.checkpoint) if args.checkpoint else "shipped default",
        "milvus_time_tick_ms": args.milvus_time_tick_ms,
        "milvus_consistency": Settings.model_fields["milvus_consistency"].default,
        "milvus_graceful_ms": milvus.graceful_ms if milvus is not None else None,
        "command": "prfusion bench http " + " ".join(sys.argv[3:]),
        "recorded_at": time.strftime("%Y-%m-%d"),
        "setups": results,
    }


def main(args: argparse.Namespace) -> int:
    if args.replicas:
        report = run_replicas(args)
        print(json.dumps(report, indent=None if args.out else 2))
        if args.out:
            with open(args.out, "a") as out:
                out.write(json.dumps(report) + "\n")
        return 0
    report = run(args)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(
        f"model {report['model']} ({report['checkpoint']}), index {report['index']}, {report['machine']}, "
        f"load average {report['load_average_1m']}"
    )
    for result in report["runs"]:
        enroll = result["batch_enroll"]
        print(
            f"micro-batch {result['micro_batch']}, torch threads {result['torch_threads']}, "
            f"workers {result['workers']} ({'processes' if result.get('worker_processes') else 'threads'}), "
            f"{result.get('precision', 'fp32')}: "
            f"batch enroll {enroll['frames']} frames in batches of "
            f"{enroll['batch']}: {enroll['frames_per_s']} frames/s"
        )
        print(
            f"{'clients':>8} {'p50 ms':>9} {'p99 ms':>9} {'queries/s':>10} {'frames/pass':>12} "
            f"{'cpu ms/query':>13} {'errors':>7}"
        )
        for row in result["queries"]:
            print(
                f"{row['clients']:>8} {row['p50_ms']:>9} {row['p99_ms']:>9} "
                f"{row['throughput_qps']:>10} {row['frames_per_forward']!s:>12} "
                f"{row['server_cpu_ms_per_query']:>13} {row['errors']:>7}"
            )
        key = next(k for k in result if k.startswith("throughput_ratio"))
        print(f"throughput ratio ({key.removeprefix('throughput_ratio_')}): {result[key]}")
    return 0
