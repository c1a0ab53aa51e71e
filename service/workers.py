"""Inference worker processes: one copy of the model per process, so forward passes run truly in
parallel.

A forward pass of PRFusion++ is ~2 000 small torch ops, and torch holds Python's GIL while it
dispatches each of them; in the server the HTTP side (event loop, upload parsing, decoding, search)
needs the same GIL, so at many clients inference threads serve fewer queries/s than one process per
worker (docs/BENCHMARKS.md, HTTP). Each worker here is a spawned process
with its own interpreter and model; the service's micro-batching threads hand it decoded frames
over a pipe (~1 MB a frame) and get descriptors back. Preprocessing runs in the worker too, next to the model.

A worker that dies (killed, out of memory) is started again and given the batch it held once more;
a batch that kills it twice fails with an error. A worker whose service died finds its pipe closed
and exits, so a killed server leaves no orphan holding memory. (Not PR_SET_PDEATHSIG: Linux sends it
when the creating *thread* ends, and the service starts its workers from a short-lived loader thread.)
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

log = logging.getLogger("prfusion.service")

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
Frame = tuple  # (image, points, calibration or None[, is_map]): service/inference.py


class WorkerError(RuntimeError):
    """The frames could not be embedded by the worker (the message says why)."""


def _keep_freed_memory() -> None:
    """Let glibc reuse freed blocks instead of returning them to the kernel after every op.

    By default a tensor over ~128 kB is its own mmap, unmapped when freed, so each forward pass
    page-faults its activations in afresh, which costs several times what reusing them does. Keeping up
    to 256 MB of freed memory per worker costs little next to the model's own memory and makes a
    batch-1 forward pass cheaper.
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt(_M_MMAP_THRESHOLD, 32 << 20)  # glibc's maximum on 64-bit
            libc.mallopt(_M_TRIM_THRESHOLD, 256 << 20)


def _warm_up(embedder: Any) -> None:
    """One throw-away forward pass before reporting ready: the first pass of a fresh process sets up
    oneDNN kernels and allocator pools and is much slower than the next, which the first client's
    request should not pay for."""
    from sensordata.rigs import SYNTHTOWN_CALIBRATION

    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform(-40, 40, (4096, 3)), rng.uniform(0, 1, (4096, 1))], axis=1)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    embedder.embed([image], [points.astype(np.float32)], [SYNTHTOWN_CALIBRATION])


def _serve(
    conn: Connection,
    checkpoint: str | None,
    device: str,
    torch_threads: int,
    precision: str = "fp32",
    onnx_dir: str | None = None,
) -> None:
    """Worker process main: load the model, then answer ("embed", frames) until the pipe closes."""
    _keep_freed_memory()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the service's to handle, then it stops us
    try:
        from index.threads import configure_threads
        from model.embedder import Embedder
        from service.memory import freeze_heap

        configure_threads(torch_threads=torch_threads)
        embedder = Embedder.load(checkpoint, device=device, precision=precision)
        if onnx_dir is not None:
            embedder.use_graph(onnx_dir, threads=torch_threads)
    except Exception as err:  # reported to the service, which stays not-ready and says why
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    _warm_up(embedder)
    freeze_heap()
    conn.send(("ready", {"checkpoint_sha256": embedder.checkpoint_sha256}))
    while True:
        try:
            op, frames = conn.recv()
        except (EOFError, OSError):  # the service is gone
            return
        if op == "stop":
            return
        try:
            columns = [list(column) for column in zip(*frames, strict=True)]
            is_map = columns[3] if len(columns) == 4 else False  # (image, points, calib[, is_map])
            reply: tuple[str, Any] = ("ok", embedder.embed(*columns[:3], is_map=is_map))
        except Exception as err:
            reply = ("error", f"{type(err).__name__}: {err}")
        try:
            conn.send(reply)
        except OSError:  # the service went while we worked
            return


class ModelProcess:
    """One worker process and the pipe to it; ``embed`` is called by one thread at a time."""

    def __init__(
        self,
        checkpoint: Path | None,
        checkpoint_sha256: str,
        device: str = "cpu",
        torch_threads: int = 1,
        name: str = "prfusion-model",
        start_timeout_s: float = 300.0,
        on_restart: Callable[[], None] | None = None,
        precision: str = "fp32",
        onnx_dir: Path | None = None,
    ) -> None:
        self.precision = precision
        self.onnx_dir = str(onnx_dir) if onnx_dir is not None else None
        self.checkpoint = str(checkpoint) if checkpoint is not None else None
        self.checkpoint_sha256 = checkpoint_sha256
        self.device = device
        self.torch_threads = torch_threads
        self.name = name
        self.start_timeout_s = start_timeout_s
        self.restarts = 0
        self._on_restart = on_restart
        self._lock = threading.Lock()
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: Connection | None = None

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    def is_alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def start(self) -> None:
        """Spawn the worker and wait until its model is loaded (raises WorkerError if it fails)."""
        context = multiprocessing.get_context("spawn")  # no fork: torch's thread pools do not survive it
        conn, child_conn = context.Pipe()
        process = context.Process(
            target=_serve,
            args=(
                child_conn,
                self.checkpoint,
                self.device,
                self.torch_threads,
                self.precision,
                self.onnx_dir,
            ),
            name=self.name,
            daemon=True,
        )
        process.start()
        child_conn.close()  # only the worker holds its end: its recv ends when we go
        self._process, self._conn = process, conn
        if not conn.poll(self.start_timeout_s):
            self._fail_start(f"did not load the model within {self.start_timeout_s:.0f} s")
        try:
            status, info = conn.recv()
        except EOFError:
            process.join(5)
            self._fail_start(f"exited while loading the model (exit code {process.exitcode})")
        if status != "ready":
            self._fail_start(f"could not load the model: {info}")
        if info["checkpoint_sha256"] != self.checkpoint_sha256:
            self._fail_start(
                f"loaded another checkpoint than the service ({info['checkpoint_sha256'][:12]} vs "
                f"{self.checkpoint_sha256[:12]}): was the file replaced while starting?"
            )

    def _fail_start(self, why: str) -> NoReturn:
        self.close()
        raise WorkerError(f"{self.name} {why}")

    def embed(self, frames: Sequence[Frame]) -> np.ndarray:
        """(len(frames), D) descriptors. A dead worker is restarted first. A worker that dies with the
        frames is restarted and given them once more (a kill or an OOM should not fail a request);
        dying on them twice raises WorkerError."""
        with self._lock:
            for attempt in (1, 2):
                if not self.is_alive():
                    self._restart("it was not running")
                assert self._conn is not None
                try:
                    self._conn.send(("embed", list(frames)))
                    status, value = self._conn.recv()
                    break
                except (EOFError, OSError):
                    code = self._process.exitcode if self._process is not None else None
                    self._discard()
                    if attempt == 2:
                        raise WorkerError(
                            f"{self.name} died twice while embedding {len(frames)} frame(s) (exit code "
                            f"{code}); it is restarted for the next request"
                        ) from None
                    log.warning("%s died (exit code %s); retrying on a fresh one", self.name, code)
        if status != "ok":
            raise WorkerError(value)
        return value

    def _restart(self, why: str) -> None:
        self._discard()
        self.restarts += 1
        if self._on_restart is not None:
            self._on_restart()
        log.warning("restarting %s: %s", self.name, why, extra={"event": "worker_restart"})
        self.start()

    def _discard(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
        if self._process is not None:
            if self._process.is_alive():
                self._process.kill()
            self._process.join(5)
        self._process, self._conn = None, None

    def close(self, timeout_s: float = 10.0) -> None:
        """Ask the worker to exit; kill it if it does not within ``timeout_s``."""
        if self._conn is not None and self._process is not None and self._process.is_alive():
            with contextlib.suppress(OSError, BrokenPipeError):
                self._conn.send(("stop", None))
            self._process.join(timeout_s)
        self._discard()


def start_model_processes(
    count: int,
    checkpoint: Path | None,
    checkpoint_sha256: str,
    device: str,
    torch_threads: int,
    on_restart: Callable[[], None] | None = None,
    precision: str = "fp32",
    onnx_dir: Path | None = None,
) -> list[ModelProcess]:
    """``count`` workers, started side by side (each takes seconds to import torch and load)."""
    workers = [
        ModelProcess(
            checkpoint,
            checkpoint_sha256,
            device,
            torch_threads,
            f"prfusion-model-{i}",
            on_restart=on_restart,
            precision=precision,
            onnx_dir=onnx_dir,
        )
        for i in range(count)
    ]
    with ThreadPoolExecutor(max_workers=count, thread_name_prefix="prfusion-model-start") as pool:
        starts = [pool.submit(worker.start) for worker in workers]
    errors = [start.exception() for start in starts if start.exception() is not None]
    if errors:
        for worker in workers:
            worker.close()
        raise errors[0]
    return workers


def process_tree(pid: int) -> list[Any]:
    """The psutil processes of a server and its inference workers, for whole-service CPU / memory
    figures (a worker's share would be missed by the server's own counters)."""
    import psutil

    server = psutil.Process(pid)
    return [server, *server.children(recursive=True)]
