"""Two stateless `prfusion serve` replicas over one Milvus, and what kill -9 does to them.

Starts a local Milvus (index/milvus_local.py) and two replicas A and B on their own ports, all with
PRFUSION_STORE=milvus and one collection, then:

1. read-your-write across replicas: a place enrolled through A, then at once fetched and queried
   (top 1) through B;
2. kill -9 of replica A during batch enrolments (restarted after each kill): every acknowledged place
   is present, checked through B;
3. kill -9 of Milvus during batch enrolments through B, then a restart on the same data: every
   acknowledged place is present;
4. Milvus down: how fast a query and /readyz answer (503 problem+json), then how long after Milvus is
   back each replica is ready again, by itself.

    PYTHONPATH=$PWD .venv/bin/python scripts/replicas_drill.py --out docs/bench/replicas.jsonl
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

from index.milvus_local import LocalMilvus
from service.settings import Settings
from tools.server import ServerProcess
from tools.soak import Ledger, multipart, place_batch, soak_frame, stored_place_ids

SECTION = "drill"


def enroll_until(server: ServerProcess, ledger: Ledger, name: str, seeds, stop: threading.Event) -> None:
    """Batches of 8 until stopped or the server is gone; the ledger records what was acknowledged."""
    with httpx.Client(base_url=server.url, headers=server.headers, timeout=30) as client:
        for n in itertools.count():
            if stop.is_set():
                return
            ids, frame_seeds, metas = place_batch(name, n, 8, seeds, SECTION)
            with ledger.lock:
                ledger.in_flight.append(ids)
            try:
                response = client.post(
                    "/v1/places/batch", files=multipart([soak_frame(s) for s in frame_seeds], metas)
                )
            except httpx.TransportError:
                if not server.alive():
                    return  # killed mid-request: this batch stays in flight
                time.sleep(0.2)
                continue
            with ledger.lock:
                ledger.in_flight.remove(ids)
                if response.status_code in (200, 201):
                    ledger.acked.update(zip(ids, frame_seeds, strict=True))
                else:
                    ledger.in_flight.append(ids)  # a 503 promises nothing
                    time.sleep(0.2)


def wait_acked(ledger: Ledger, places: int, timeout: float = 300.0) -> None:
    """Until ``places`` are acknowledged: a kill must land among acknowledged batches, not before the first
    (one batch of 8 takes seconds to tens of seconds on the loaded machine)."""
    deadline = time.monotonic() + timeout
    while len(ledger.acked) < places and time.monotonic() < deadline:
        time.sleep(0.1)


def check_ledger(reader: ServerProcess, ledger: Ledger) -> dict:
    with httpx.Client(base_url=reader.url, headers=reader.headers, timeout=60) as client:
        stored = stored_place_ids(client)
    in_flight = [ids for ids in ledger.in_flight]
    return {
        "acked": len(ledger.acked),
        "acked_missing": len(set(ledger.acked) - stored),
        "in_flight_batches": len(in_flight),
        "in_flight_batches_stored_whole": sum(all(i in stored for i in ids) for ids in in_flight),
        "in_flight_batches_partial": sum(0 < sum(i in stored for i in ids) < len(ids) for ids in in_flight),
    }


def wait_status(url: str, status: int, timeout: float) -> float:
    started = time.monotonic()
    while time.monotonic() - started < timeout:
        try:
            if httpx.get(f"{url}/readyz", timeout=5).status_code == status:
                return round(time.monotonic() - started, 2)
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    return float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="append the JSON lines here")
    parser.add_argument("--cycles", type=int, default=2, help="kill cycles of each kind")
    parser.add_argument("--time-tick-ms", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = random.Random(args.seed)
    seeds = itertools.count(10_000)
    rows: list[dict] = []
    run = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())

    def emit(row: dict) -> None:
        row = {
            "drill": row.pop("drill"),
            **row,
            "consistency": Settings.model_fields["milvus_consistency"].default,
            "machine": f"{os.cpu_count()}-core CPU, no GPU, load average {os.getloadavg()[0]:.1f}",
            "run": run,
        }
        print(json.dumps(row), flush=True)
        rows.append(row)
        if args.out:
            with open(args.out, "a") as out:
                out.write(json.dumps(row) + "\n")

    root = Path(tempfile.mkdtemp(prefix="prfusion-drill-"))
    milvus = LocalMilvus(root / "milvus", time_tick_ms=args.time_tick_ms)
    milvus.start()
    env = {
        "PRFUSION_STORE": "milvus",
        "PRFUSION_MILVUS_URI": milvus.uri,
        "PRFUSION_MILVUS_COLLECTION_PREFIX": f"drill{int(time.time())}_",
        "PRFUSION_WORKERS": "1",
        "PRFUSION_MILVUS_TIMEOUT_S": "3",
    }
    a = ServerProcess(root / "a", None, root / "a.log", env).start()
    b = ServerProcess(root / "b", None, root / "b.log", env).start()
    try:
        a.wait_ready(900)
        b.wait_ready(900)
        # 1. enrol through A, read and query through B at once
        misses = 0
        trials = 20
        with (
            httpx.Client(base_url=a.url, headers=a.headers, timeout=60) as ca,
            httpx.Client(base_url=b.url, headers=b.headers, timeout=60) as cb,
        ):
            for i in range(trials):
                frame = soak_frame(next(seeds))
                pid = f"raw-{i}"
                meta = {"place_id": pid, "section": SECTION, "x": 0.0, "y": 0.0}
                ca.post("/v1/places", files=multipart([frame], [meta])).raise_for_status()
                got = cb.get(f"/v1/places/{pid}").status_code
                top = cb.post("/v1/query", files=multipart([frame], [{"k": 1}])).json()["results"][0][
                    "place_id"
                ]
                misses += got != 200 or top != pid
        emit({"drill": "enrol-via-A-read-via-B", "trials": trials, "misses": misses})

        # 2. kill -9 replica A during batch enrolments
        for cycle in range(args.cycles):
            ledger, stop = Ledger(), threading.Event()
            writer = threading.Thread(target=enroll_until, args=(a, ledger, f"a{cycle}", seeds, stop))
            writer.start()
            wait_acked(ledger, 16)
            time.sleep(rng.uniform(0.0, 4.0))  # somewhere inside a later batch
            a.kill()
            writer.join(timeout=60)
            emit({"drill": "kill-9-replica-during-batches", "cycle": cycle, **check_ledger(b, ledger)})
            a.start()
            a.wait_ready(900)

        # 3. kill -9 Milvus during batch enrolments through B, restart it on the same data
        for cycle in range(args.cycles):
            ledger, stop = Ledger(), threading.Event()
            writer = threading.Thread(target=enroll_until, args=(b, ledger, f"m{cycle}", seeds, stop))
            writer.start()
            wait_acked(ledger, 16)
            time.sleep(rng.uniform(0.0, 4.0))
            milvus.kill()
            time.sleep(2.0)
            started = time.monotonic()
            milvus.start()
            milvus_s = round(time.monotonic() - started, 2)
            ready_s = wait_status(b.url, 200, 900)
            stop.set()
            writer.join(timeout=120)
            emit(
                {
                    "drill": "kill-9-milvus-during-batches",
                    "cycle": cycle,
                    "milvus_restart_s": milvus_s,
                    "replica_ready_again_s": ready_s,
                    **check_ledger(b, ledger),
                }
            )

        # 4. Milvus unreachable: quick 503s, /readyz not ready, recovery by itself
        milvus.kill()
        frame = soak_frame(1)
        with httpx.Client(base_url=b.url, headers=b.headers, timeout=60) as cb:
            timings, statuses, types = [], set(), set()
            for _ in range(5):
                started = time.perf_counter()
                response = cb.post("/v1/query", files=multipart([frame], [{"k": 1}]))
                timings.append(time.perf_counter() - started)
                statuses.add(response.status_code)
                types.add(response.headers.get("content-type"))
            started = time.perf_counter()
            ready = httpx.get(f"{b.url}/readyz", timeout=60)
            ready_ms = round((time.perf_counter() - started) * 1000, 1)
        started = time.monotonic()
        milvus.start()
        milvus_s = round(time.monotonic() - started, 2)
        emit(
            {
                "drill": "milvus-unreachable",
                "query_statuses": sorted(statuses),
                "query_content_types": sorted(t for t in types if t),
                "query_ms_max": round(max(timings) * 1000, 1),
                "readyz_status": ready.status_code,
                "readyz_type": ready.json().get("type"),
                "readyz_ms": ready_ms,
                "milvus_restart_s": milvus_s,
                "replica_a_ready_again_s": wait_status(a.url, 200, 900),
                "replica_b_ready_again_s": wait_status(b.url, 200, 900),
            }
        )
    finally:
        a.stop()
        b.stop()
        milvus.stop()
    broken = [r for r in rows if r.get("acked_missing") or r.get("misses")]
    print(
        f"drill done: {len(rows)} rows, {len(broken)} with a broken promise; logs in {root}", file=sys.stderr
    )
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
