"""Inference off the event loop: dedicated worker threads in front of one model, with micro-batching.

Requests put (image, points, calibration) items on a queue and await a future. A worker takes the
first item, then keeps collecting until it holds ``max_batch`` items or ``max_wait_ms`` has passed,
and runs a single forward pass for all of them, so concurrent clients share forward passes and
throughput grows with concurrency. It waits only while more frames are on their way (being
prepared for this queue): a lone client's frame goes straight to the model instead of sitting out
``max_wait_ms`` for company that is not coming.

With ``runners`` (one callable per worker thread, e.g. a worker process's ``embed``; see
service/workers.py) each worker thread hands its batches of raw frames to its own runner, which
prepares and embeds them elsewhere. Otherwise, with ``prepare`` + ``embed_prepared`` (the
Embedder has both), per-frame preprocessing (voxelising, projecting, resizing) runs on
``prepare_executor`` (the service's small CPU pool) instead of the model's worker, so it overlaps
with the forward pass of the previous batch rather than queueing behind it, while the pool's size
bounds how many cores preprocessing can take from the model.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sensordata.geometry import Calibration

log = logging.getLogger("prfusion.service")


@dataclass
class EmbedItem:
    frame: Any  # (image, points, calib[, is_map]), or what ``prepare`` made of it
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
        prepare: Callable[[np.ndarray, np.ndarray, Calibration | None], Any] | None = None,
        embed_prepared: Callable[[Sequence[Any]], np.ndarray] | None = None,
        prepare_executor: Executor | None = None,
        runners: Sequence[Callable[[Sequence[Any]], np.ndarray]] | None = None,
        map_frames_differ: bool = False,
    ) -> None:
        """``map_frames_differ``: the model describes a map (enrolment) frame otherwise than a query
        (model.embedder.Embedder.map_frames_differ), so each frame carries its ``is_map`` flag to
        ``embed`` / ``prepare`` (a raw frame as a fourth element); otherwise the flag is dropped here."""
        if max_batch < 1 or workers < 1:
            raise ValueError("max_batch and workers must be at least 1")
        if (prepare is None) != (embed_prepared is None):
            raise ValueError("give both prepare and embed_prepared, or neither")
        if runners is not None and (prepare is not None or not runners):
            raise ValueError("runners take raw frames: give at least one, and no prepare")
        self._prepare = prepare
        self._prepare_executor = prepare_executor
        if runners is None:

            def embed_raw(frames: Sequence[Any]) -> np.ndarray:
                columns = [list(column) for column in zip(*frames, strict=True)]
                if len(columns) == 4:
                    return embed(*columns[:3], is_map=columns[3])
                return embed(*columns)

            runners = [embed_prepared or embed_raw] * workers
        self._runners = list(runners)
        self.max_batch = max_batch
        self.max_wait_s = max_wait_ms / 1000.0
        self._queue: queue.Queue[EmbedItem | None] = queue.Queue()
        self._threads = [
            threading.Thread(target=self._run, args=(run,), name=f"prfusion-inference-{i}", daemon=True)
            for i, run in enumerate(self._runners)
        ]
        self._on_batch = on_batch
        self._map_frames_differ = map_frames_differ
        self._started = False
        self._preparing = 0  # frames admitted by embed/embed_many whose preprocessing has not finished
        self._idle = 0  # workers waiting for a first item
        self._counts_lock = threading.Lock()  # guards both counts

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

    def submit(
        self, image: np.ndarray, points: np.ndarray, calib: Calibration | None, is_map: bool = False
    ) -> Future:
        """Queue one frame (preparing it here, in the caller's thread, when a ``prepare`` is set)."""
        return self._submit_prepared(self._frame(image, points, calib, is_map))

    def _frame(self, image: np.ndarray, points: np.ndarray, calib: Calibration | None, is_map: bool) -> Any:
        """What a worker gets for one frame: the raw tuple, or what ``prepare`` makes of it."""
        role = (is_map,) if self._map_frames_differ else ()
        if self._prepare is None:
            return (image, points, calib, *role)
        return self._prepare(image, points, calib, *role)

    def _submit_prepared(self, frame: Any) -> Future:
        if not self._started:
            raise RuntimeError("the inference queue is not running")
        item = EmbedItem(frame)
        self._queue.put(item)
        return item.future

    def _announce(self, frames: int) -> None:
        """Count frames whose preparation is under way (negative: they were queued or failed)."""
        with self._counts_lock:
            self._preparing += frames

    async def _embed_announced(
        self, image: np.ndarray, points: np.ndarray, calib: Calibration | None, is_map: bool = False
    ):
        """Prepare one announced frame, queue it, then stop counting it as on its way (in that order,
        so a worker never sees neither the frame nor its announcement)."""
        try:
            if self._prepare is None:
                frame: Any = self._frame(image, points, calib, is_map)
            else:
                loop = asyncio.get_running_loop()
                frame = await loop.run_in_executor(
                    self._prepare_executor, self._frame, image, points, calib, is_map
                )
            future = self._submit_prepared(frame)
        finally:
            self._announce(-1)
        return await asyncio.wrap_future(future)

    async def embed(
        self, image: np.ndarray, points: np.ndarray, calib: Calibration | None, is_map: bool = False
    ) -> np.ndarray:
        """One frame's descriptor; ``is_map``: an enrolment frame, not a query."""
        self._announce(1)
        return await self._embed_announced(image, points, calib, is_map)

    async def embed_many(
        self, frames: Sequence[tuple[np.ndarray, np.ndarray, Calibration | None]], is_map: bool = False
    ) -> list[np.ndarray]:
        self._announce(len(frames))
        return list(await asyncio.gather(*(self._embed_announced(*frame, is_map) for frame in frames)))

    # -- worker side ------------------------------------------------------------------------------

    def _share(self) -> int:
        """How many frames this worker takes: up to ``max_batch``, but no more than its share of what
        is queued or announced while other workers wait idle. One forward pass of 8 frames on one
        core is slower than two of 4 on two (a CPU pass costs nearly the same per frame at any batch
        size), so a batch request of 8 frames is split 4 + 4 instead of leaving a worker idle."""
        with self._counts_lock:
            idle = self._idle
        if idle == 0:
            return self.max_batch
        coming = 1 + self._queue.qsize() + self._preparing
        return max(1, min(self.max_batch, -(-coming // (1 + idle))))

    def _collect(self, first: EmbedItem) -> tuple[list[EmbedItem], bool]:
        """The first item plus what is queued or arrives within the wait while frames are still being
        prepared, up to this worker's share; True when a stop sentinel was seen."""
        batch = [first]
        deadline = time.monotonic() + self.max_wait_s
        share = self._share()
        while len(batch) < share:
            remaining = deadline - time.monotonic()
            try:
                if remaining > 0 and self._preparing > 0:
                    item = self._queue.get(timeout=remaining)
                else:
                    item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is None:
                return batch, True
            batch.append(item)
        return batch, False

    def _run(self, run_batch: Callable[[Sequence[Any]], np.ndarray]) -> None:
        while True:
            with self._counts_lock:
                self._idle += 1
            first = self._queue.get()
            with self._counts_lock:
                self._idle -= 1
            if first is None:
                return
            batch, stopping = self._collect(first)
            self._process([item for item in batch if item.future.set_running_or_notify_cancel()], run_batch)
            if stopping:
                return

    def _process(self, batch: list[EmbedItem], run_batch: Callable[[Sequence[Any]], np.ndarray]) -> None:
        if not batch:
            return
        started = time.perf_counter()
        try:
            out = run_batch([item.frame for item in batch])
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
                self._process_single(item, run_batch)
            return
        elapsed = time.perf_counter() - started
        if self._on_batch is not None:
            self._on_batch(len(batch), elapsed)
        for item, descriptor in zip(batch, descriptors, strict=True):
            item.future.set_result(descriptor)

    def _process_single(self, item: EmbedItem, run_batch: Callable[[Sequence[Any]], np.ndarray]) -> None:
        started = time.perf_counter()
        try:
            descriptor = np.asarray(run_batch([item.frame]), dtype=np.float32)[0]
        except Exception as err:
            item.future.set_exception(err)
            return
        if self._on_batch is not None:
            self._on_batch(1, time.perf_counter() - started)
        item.future.set_result(descriptor)
