"""kill -9 of a writing process loses no acknowledged place and leaves no partial batch."""

from __future__ import annotations

import collections
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from index.store import PlaceStore
from tests.index import crash_writer

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent

KILLS = 25
TIME_BUDGET_S = 40.0
MIN_KILLS = 8


def run_and_kill(data_dir: Path, first_batch: int, rng: random.Random) -> list[int]:
    """Start a writer, SIGKILL it at a random moment after it opened the store; return acked batches."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    child = subprocess.Popen(
        [sys.executable, str(HERE / "crash_writer.py"), str(data_dir), str(first_batch)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        ready = child.stdout.readline()
        assert ready.strip() == "READY", f"writer did not start: {ready!r} {child.stderr.read()}"
        time.sleep(rng.uniform(0.0, 0.25))
        child.send_signal(signal.SIGKILL)
        rest, _ = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    return [int(line.split()[1]) for line in rest.splitlines() if line.startswith("ACK ")]


def check_store(data_dir: Path, acked: set[int]) -> int:
    """Every acked batch complete, no batch partial, index agrees with SQLite; returns places."""
    with PlaceStore(
        data_dir,
        crash_writer.DIM,
        crash_writer.SHA,
        flat_max=crash_writer.FLAT_MAX,
        snapshot_every=crash_writer.SNAPSHOT_EVERY,
        ivf_min_places=crash_writer.FLAT_MAX,
    ) as store:
        per_batch: collections.Counter[int] = collections.Counter()
        after = None
        while page := store.list(limit=1000, after=after):
            per_batch.update(int(r.place_id[1:8]) for r in page)
            after = page[-1].place_id
        partial = {b: n for b, n in per_batch.items() if n != crash_writer.BATCH}
        assert not partial, f"partial batches after kill -9: {partial}"
        lost = acked - per_batch.keys()
        assert not lost, f"acknowledged batches lost: {sorted(lost)}"
        total = sum(per_batch.values())
        assert store.count() == total  # the index (snapshot + replay or rebuild) agrees with SQLite
        for batch in sorted(acked)[-2:]:  # latest acked batches are searchable, exactly
            hits = store.search(crash_writer.batch_vectors(batch)[:1], k=1)[0]
            assert hits[0].place_id == f"b{batch:07d}-0"
            assert np.isclose(hits[0].distance, 0.0, atol=1e-4)
        return total


def test_kill_9_during_writes_loses_nothing_acknowledged(tmp_path):
    rng = random.Random(1234)
    acked: set[int] = set()
    kills, acked_in_flight_runs = 0, 0
    deadline = time.monotonic() + TIME_BUDGET_S
    for run in range(KILLS):
        if time.monotonic() > deadline and kills >= MIN_KILLS:
            break
        got = run_and_kill(tmp_path, first_batch=run * 100_000, rng=rng)
        kills += 1
        acked_in_flight_runs += bool(got)
        acked.update(got)
        check_store(tmp_path, acked)
    assert kills >= MIN_KILLS
    assert acked_in_flight_runs >= kills // 3, "too few runs acknowledged anything: kills came too early"
    assert len(acked) > 0
