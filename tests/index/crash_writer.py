"""Child process of the kill -9 test: enrolls batches forever, printing each acknowledged one.

Usage: python crash_writer.py DATA_DIR FIRST_BATCH. Prints ``READY`` once the store is open, then
``ACK <batch>`` (flushed) after every ``add`` returned; the parent SIGKILLs it at a random moment.
Small ``flat_max`` and ``snapshot_every`` make kills land in flat -> IVF switches, IVF re-training as the
store grows, and snapshot writes too.
"""

from __future__ import annotations

import sys

import numpy as np

from index.store import PlaceStore
from index.types import PlaceRecord

DIM = 16
SHA = "c" * 64
BATCH = 7
FLAT_MAX = 40
SNAPSHOT_EVERY = 30


def batch_vectors(batch: int) -> np.ndarray:
    """Deterministic descriptors of a batch, so the parent can check the index holds them."""
    return np.random.default_rng(batch).standard_normal((BATCH, DIM)).astype(np.float32)


def batch_records(batch: int) -> list[PlaceRecord]:
    vectors = batch_vectors(batch)
    return [
        PlaceRecord(
            place_id=f"b{batch:07d}-{i}",
            section=f"s{batch % 3}",
            x=float(batch),
            y=float(i),
            descriptor=vectors[i],
            frame_sha256=f"{batch}-{i}",
        )
        for i in range(BATCH)
    ]


def main() -> None:
    data_dir, batch = sys.argv[1], int(sys.argv[2])
    store = PlaceStore(
        data_dir, DIM, SHA, flat_max=FLAT_MAX, snapshot_every=SNAPSHOT_EVERY, ivf_min_places=FLAT_MAX
    )
    print("READY", flush=True)
    while True:
        store.add(batch_records(batch))
        print(f"ACK {batch}", flush=True)
        batch += 1


if __name__ == "__main__":
    main()
