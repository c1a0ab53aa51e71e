"""What one running service holds: model, inference queue, place store and its thread, rig cache.

The model and the store are loaded once, in a background thread started by the app's lifespan, so
``/readyz`` can answer 503 while they load. Every store call runs on one dedicated thread: SQLite
connections stay on the thread that opened them and writes are serialised without extra locking.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any, Protocol, TypeVar

import numpy as np

from index.base import PlaceStoreBackend, open_store
from index.types import StoreError
from sensordata.rigs import read_calibration
from service.auth import KeyRing
from service.decode import Limits
from service.inference import InferenceQueue
from service.memory import freeze_heap
from service.metrics import ServiceMetrics
from service.problems import Problem
from service.settings import Settings

log = logging.getLogger("prfusion.service")
T = TypeVar("T")


class EmbedderLike(Protocol):
    variant: str
    descriptor_dim: int
    checkpoint_sha256: str
    uses_calibration: bool
    max_batch: int

    def embed(self, images, points, calibs) -> np.ndarray: ...


EmbedderFactory = Callable[[Settings], EmbedderLike]
StoreFactory = Callable[[Settings, EmbedderLike], "PlaceStoreBackend"]
StartupHook = Callable[["ServiceState"], None]


def default_embedder(settings: Settings) -> EmbedderLike:
    from model.embedder import Embedder

    embedder = Embedder.load(settings.checkpoint, device=settings.device, precision=settings.precision)
    if settings.onnx_dir is not None:  # checked here, before any worker starts, as well as used in-process
        embedder.use_graph(settings.onnx_dir, threads=settings.torch_threads or None)
    return embedder


def store_options(settings: Settings) -> dict[str, Any]:
    """The options of the store ``settings.store`` names, from the settings (one entry per store)."""
    if settings.store == "milvus":
        return {
            "uri": settings.milvus_uri,
            "token": settings.milvus_token,
            "db_name": settings.milvus_db,
            "collection_prefix": settings.milvus_collection_prefix,
            "consistency": settings.milvus_consistency,
            "commit_wait_ms": settings.milvus_commit_wait_ms,
            "index_type": settings.milvus_index,
            "timeout_s": settings.milvus_timeout_s,
        }
    return {"data_dir": settings.data_dir, "ann": settings.index_ann, "flat_max": settings.index_flat_max}


def default_store(settings: Settings, embedder: EmbedderLike) -> PlaceStoreBackend:
    return open_store(
        settings.store,
        dim=embedder.descriptor_dim,
        checkpoint_sha256=embedder.checkpoint_sha256,
        **store_options(settings),
    )


class ServiceState:
    """Loaded lazily by :meth:`start_loading`; routes reach it through ``request.app.state.service``."""

    def __init__(
        self,
        settings: Settings,
        embedder_factory: EmbedderFactory = default_embedder,
        store_factory: StoreFactory = default_store,
        on_ready: StartupHook | None = None,
    ) -> None:
        self.settings = settings
        self.metrics = ServiceMetrics()
        self.keyring = KeyRing(settings.key_table())
        self.limits = Limits(
            max_image_side=settings.max_image_side,
            min_image_side=settings.min_image_side,
            max_points=settings.max_points,
            min_points=settings.min_points,
            max_request_pixels=settings.max_request_pixels,
        )
        self._embedder_factory = embedder_factory
        self._store_factory = store_factory
        self._on_ready = on_ready
        self.embedder: EmbedderLike | None = None
        self.store: PlaceStoreBackend | None = None
        self.thumbnails: Any = None  # index.thumbnails.ThumbnailStore, or None when off
        self.started_at = time.time()
        self.inference: InferenceQueue | None = None
        self.model_processes: list[Any] = []  # service.workers.ModelProcess when inference_processes
        self.store_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="prfusion-store")
        # Decoding and preprocessing: bounded so concurrent uploads cannot starve the model's threads.
        self.cpu_pool = ThreadPoolExecutor(
            max_workers=settings.preprocess_workers, thread_name_prefix="prfusion-preprocess"
        )
        self.ready = threading.Event()
        self.load_error: str | None = None  # for the log and admins (/v1/info): may name paths
        # Called with a one-line reason when loading failed and settings.exit_on_load_failure is set:
        # the CLI prints it and stops uvicorn (exit 3). None (tests, embedding): keep answering 503.
        self.on_fatal: Callable[[str], None] | None = None
        self.rigs: dict[str, dict] = {}
        self.default_rig: dict = read_calibration(settings.rig).to_dict()  # a bad file stops the start
        self._loader: threading.Thread | None = None

    # -- life cycle -------------------------------------------------------------------------------

    def start_loading(self) -> None:
        self._loader = threading.Thread(target=self._load, name="prfusion-loader", daemon=True)
        self._loader.start()

    def _load(self) -> None:
        started = time.perf_counter()
        stage = f"cannot load the checkpoint {self._checkpoint_name()}"
        try:
            embedder = self._embedder_factory(self.settings)
            stage = f"cannot open the place store in {self.settings.data_dir}"
            loading_store = self.store_pool.submit(self._store_factory, self.settings, embedder)
            stage = "cannot start the inference workers"
            self.model_processes = self._start_model_processes(embedder)
            stage = f"cannot open the place store in {self.settings.data_dir}"
            store = loading_store.result()
            stage = "cannot start serving"
            self.embedder, self.store = embedder, store
            self.thumbnails = self.store_pool.submit(self._open_thumbnails, store).result()
            self.limits = self._model_limits(embedder)
            batch = max(1, min(self.settings.micro_batch_size, int(getattr(embedder, "max_batch", 64) or 64)))
            staged = hasattr(embedder, "prepare") and hasattr(embedder, "embed_prepared")
            in_processes = bool(self.model_processes)
            self.inference = InferenceQueue(
                embedder.embed,
                max_batch=batch,
                max_wait_ms=self.settings.micro_batch_wait_ms,
                workers=self.settings.workers,
                on_batch=self.metrics.observe_batch,
                prepare=embedder.prepare if staged and not in_processes else None,
                embed_prepared=embedder.embed_prepared if staged and not in_processes else None,
                prepare_executor=self.cpu_pool,
                runners=[p.embed for p in self.model_processes] if in_processes else None,
                map_frames_differ=bool(getattr(embedder, "map_frames_differ", False)),
            )
            self.inference.start()
            if self._on_ready is not None:
                try:
                    self._on_ready(self)
                except Exception:  # e.g. the demo map failed to render: serve anyway, say why
                    log.exception("startup hook failed; serving without it", extra={"event": "hook_failed"})
            places = self.store_pool.submit(store.count).result()
            self.metrics.places.set(places)
            frozen = freeze_heap()
            log.debug("froze %d long-lived objects out of the collector's full passes", frozen)
        except Exception as err:  # stays not-ready (503); admins see why in /v1/info, or the process ends
            reason = " ".join(f"{type(err).__name__}: {err}".split())  # one line
            self.load_error = f"{stage}: {reason}"
            if self.on_fatal is not None and self.settings.exit_on_load_failure:
                log.debug("loading failed", exc_info=True)
                self.on_fatal(self.load_error)
            else:
                log.exception("loading model or index failed", extra={"event": "load_failed"})
            return
        self.ready.set()
        self.metrics.ready.set(1)
        log.info(
            "ready",
            extra={
                "event": "ready",
                "variant": embedder.variant,
                "descriptor_dim": embedder.descriptor_dim,
                "runtime": getattr(embedder, "runtime", "torch"),
                "places": places,
                "load_s": round(time.perf_counter() - started, 2),
            },
        )

    def _open_thumbnails(self, store: Any) -> Any:
        """Open the thumbnail store and drop leftovers of places deleted without their thumbnail."""
        from service.thumbnails import open_thumbnails

        thumbnails = open_thumbnails(self.settings)
        if thumbnails is not None and hasattr(store, "get_many"):
            pruned = thumbnails.prune(lambda ids: store.get_many(ids).keys())
            if pruned:
                log.info(
                    "pruned thumbnails of deleted places", extra={"event": "thumbnails_pruned", "n": pruned}
                )
        return thumbnails

    def _checkpoint_name(self) -> str:
        if self.settings.checkpoint is not None:
            return str(self.settings.checkpoint)
        from model.checkpoint import DEFAULT_CHECKPOINT

        return str(DEFAULT_CHECKPOINT)

    def _model_limits(self, embedder: EmbedderLike) -> Limits:
        """The limits with the model's input size and point range: images are resized to it right after
        decoding, and points beyond the range do not count as usable."""
        config = getattr(embedder, "preprocess_config", None)
        if config is None:  # a test double
            return self.limits
        return replace(
            self.limits,
            resize_to=(int(config.image_width), int(config.image_height)),
            max_range_m=float(config.max_range_m),
        )

    def _start_model_processes(self, embedder: EmbedderLike) -> list[Any]:
        """The inference worker processes, when configured and the model came from a checkpoint file
        (an injected test double stays in-process)."""
        path = getattr(embedder, "checkpoint_path", None)
        if not self.settings.inference_processes or path is None:
            return []
        from index.threads import available_cores
        from service.workers import start_model_processes

        workers = self.settings.workers
        threads = self.settings.torch_threads or max(1, available_cores() // workers)
        return start_model_processes(
            workers,
            path,
            embedder.checkpoint_sha256,
            self.settings.device,
            threads,
            precision=self.settings.precision,
            onnx_dir=self.settings.onnx_dir,
            on_restart=self.metrics.worker_restarts.inc,
        )

    def wait_until_loaded(self, timeout: float | None = None) -> bool:
        if self._loader is not None:
            self._loader.join(timeout)
        return self.ready.is_set()

    def close(self) -> None:
        if self._loader is not None:
            self._loader.join(timeout=120)
        if self.inference is not None:
            self.inference.stop()
        for process in self.model_processes:
            process.close()
        if self.store is not None:
            self.store_pool.submit(self.store.close).result()
        if self.thumbnails is not None:
            self.store_pool.submit(self.thumbnails.close).result()
        self.store_pool.shutdown(wait=True)
        self.cpu_pool.shutdown(wait=True)

    # -- access for routes ------------------------------------------------------------------------

    def require_ready(self) -> None:
        if self.ready.is_set():
            return
        if self.load_error:  # permanent: waiting will not help, so say so and do not invite retries
            raise Problem(
                503,
                "load-failed",
                "the model or the place store could not be loaded; the reason is in the server log "
                "(and in /v1/info for an admin); fix it and restart",
            )
        raise Problem(
            503,
            "not-ready",
            "the model and index are still loading; retry shortly",
            headers={"Retry-After": "2"},
        )

    async def in_store(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run ``fn`` on the store thread without blocking the event loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.store_pool, lambda: fn(*args, **kwargs))

    async def rig(self, rig_id: str | None) -> dict | None:
        """The stored rig; for "default" with none stored the rig file of the settings; None for any
        other rig that is not stored. Cached when this process is the store's only writer; read every
        time from a shared store, which another replica may update."""
        rig_id = rig_id or "default"
        if rig_id not in self.rigs or getattr(self.store, "shared", False):
            stored = await self.in_store(self.store.get_rig, rig_id)
            if stored is None:
                return self.default_rig if rig_id == "default" else None
            self.rigs[rig_id] = stored
        return self.rigs[rig_id]

    async def require_store(self) -> None:
        """503 while the store cannot serve (a shared store's server is down); what /readyz checks."""
        ping = getattr(self.store, "ping", None)  # a test double may not have one
        if ping is None:
            return
        try:
            await self.in_store(ping)
        except StoreError as err:
            detail = f"the place store does not answer: {err}"
            raise Problem(503, "store-unavailable", detail, headers={"Retry-After": "2"}) from err

    async def refresh_places(self) -> int:
        count = await self.in_store(self.store.count)
        self.metrics.places.set(count)
        return count
