"""Inference off the event loop: dedicated worker threads in front of one model, with micro-batching.

Requests put (image, points, calibration) items on a queue and await a future. A worker takes the
first item, then keeps collecting until it holds ``max_batch`` items or ``max_wait_ms`` has passed,
and runs a single ``embed`` call for all of them, so concurrent clients share forward passes and
throughput grows with concurrency while a lone client waits at most ``max_wait_ms`` extra.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from model.geometry import Calibration

log = logging.getLogger("prfusion.service")


@dataclass
class EmbedItem:
    image: np.ndarray
    points: np.ndarray
    calib: Calibration | None
    future: Future = field(default_factory=Future)


class InferenceQueue:
    """Micro-batching executor for ``embedder.embed``; start() once, stop() at shutdown."""

    def __init__(
        self,
        embed: Callable[
            [Sequence[np.ndarray], Sequence[np.ndarray], Sequence[Calibration | None]], np.ndarray
        ],
        max_batch: int = 16,
        max_wait_ms: float = 4.0,
        workers: int = 1,
        on_batch: Callable[[int, float], None] | None = None,
    ) -> None:
        if max_batch < 1 or workers < 1:
            raise ValueError("max_batch and workers must be at least 1")
        self._embed = embed
        self.max_batch = max_batch
        self.max_wait_s = max_wait_ms / 1000.0
        self._queue: queue.Queue[EmbedItem | None] = queue.Queue()
        self._threads = [
            threading.Thread(target=self._run, name=f"prfusion-inference-{i}", daemon=True)
            for i in range(workers)
        ]
        self._on_batch = on_batch
        self._started = False

    def start(self) -> None:
        if not self._started:
            self._started = True
            for thread in self._threads:
                thread.start()

    def stop(self) -> None:
        """Finish queued work, then end the workers."""
        if not self._started:
            return
        for _ in self._threads:
            self._queue.put(None)
        for thread in self._threads:
            thread.join(timeout=30)
        self._started = False

    def submit(self, image: np.ndarray, points: np.ndarray, calib: Calibration | None) -> Future:
        if not self._started:
            raise RuntimeError("the inference queue is not running")
        item = EmbedItem(image, points, calib)
        self._queue.put(item)
        return item.future

    async def embed(self, image: np.ndarray, points: np.ndarray, calib: Calibration | None) -> np.ndarray:
        return await asyncio.wrap_future(self.submit(image, points, calib))

    async def embed_many(
        self, frames: Sequence[tuple[np.ndarray, np.ndarray, Calibration | None]]
    ) -> list[np.ndarray]:
        futures = [asyncio.wrap_future(self.submit(*frame)) for frame in frames]
        return list(await asyncio.gather(*futures))

    # -- worker side ------------------------------------------------------------------------------

    def _collect(self, first: EmbedItem) -> tuple[list[EmbedItem], bool]:
        """The first item plus whatever arrives within the wait; True when a stop sentinel was seen."""
        batch = [first]
        deadline = time.monotonic() + self.max_wait_s
        while len(batch) < self.max_batch:
            remaining = deadline - time.monotonic()
            try:
                item = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if item is None:
                return batch, True
            batch.append(item)
        return batch, False

    def _run(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            batch, stopping = self._collect(first)
            self._process([item for item in batch if item.future.set_running_or_notify_cancel()])
            if stopping:
                return

    def _process(self, batch: list[EmbedItem]) -> None:
        if not batch:
            return
        started = time.perf_counter()
        try:
            out = self._embed([i.image for i in batch], [i.points for i in batch], [i.calib for i in batch])
            descriptors = np.asarray(out, dtype=np.float32)
            if descriptors.shape[0] != len(batch):
                raise RuntimeError(
                    f"embed returned {descriptors.shape[0]} descriptors for {len(batch)} frames"
                )
        except Exception as err:  # one bad frame must not fail its batch-mates: retry them one by one
            if len(batch) == 1:
                batch[0].future.set_exception(err)
                return
            log.warning("batched embed failed (%s); retrying %d frames singly", err, len(batch))
            for item in batch:
                self._process_single(item)
            return
        elapsed = time.perf_counter() - started
        if self._on_batch is not None:
            self._on_batch(len(batch), elapsed)
        for item, descriptor in zip(batch, descriptors, strict=True):
            item.future.set_result(descriptor)

    def _process_single(self, item: EmbedItem) -> None:
        started = time.perf_counter()
        try:
            descriptor = np.asarray(self._embed([item.image], [item.points], [item.calib]), dtype=np.float32)[
                0
            ]
        except Exception as err:
            item.future.set_exception(err)
            return
        if self._on_batch is not None:
            self._on_batch(1, time.perf_counter() - started)
        item.future.set_result(descriptor)
