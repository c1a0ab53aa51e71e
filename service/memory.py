"""Giving memory back after large requests (glibc): few malloc arenas, and ``malloc_trim`` after them.

glibc keeps memory freed by a thread in that thread's arena; with one arena per thread of the
decode pool and a dynamic mmap threshold that rises after each large free, the tens of megabytes a
large upload cost stay resident after its answer. The CLI calls :func:`limit_arenas` at start (and
sets ``MALLOC_ARENA_MAX`` for the worker processes it spawns); :class:`TrimAfterLargeRequests` hands
free heap pages back to the OS after each request with a large body. Elsewhere than glibc both do
nothing.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import gc
import os
import time

from starlette.types import ASGIApp, Receive, Scope, Send

M_ARENA_MAX = -8  # mallopt parameters of glibc's malloc.h
TRIM_AFTER_BYTES = 1024 * 1024  # a request body at least this large is followed by a trim
TRIM_EVERY_S = 0.5  # at most one trim per half second, however many large requests arrive


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None


_LIBC = _libc()


def limit_arenas(arenas: int = 2) -> bool:
    """At most ``arenas`` malloc arenas in this process (and the processes it starts later)."""
    os.environ.setdefault("MALLOC_ARENA_MAX", str(arenas))
    return bool(_LIBC is not None and _LIBC.mallopt(M_ARENA_MAX, arenas))


def trim() -> bool:
    """Return free heap memory to the OS; True when some was returned."""
    return bool(_LIBC is not None and _LIBC.malloc_trim(0))


def freeze_heap() -> int:
    """Collect once, then move every object alive now to the collector's permanent generation.

    Called when a process has loaded what it keeps for its life (torch, the app, the model, the store):
    a full (generation 2) collection otherwise traverses those millions of objects, hundreds of
    milliseconds during which the event loop answers nothing, not even ``/healthz``
    (docs/RELIABILITY.md). Returns the number of objects frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class TrimAfterLargeRequests:
    """After a request whose ``Content-Length`` is at least :data:`TRIM_AFTER_BYTES`, trim (on a thread)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self._last = 0.0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await self.app(scope, receive, send)
        finally:
            if scope["type"] == "http" and _LIBC is not None and _declared_length(scope) >= TRIM_AFTER_BYTES:
                now = time.monotonic()
                if now - self._last >= TRIM_EVERY_S:
                    self._last = now
                    await asyncio.get_running_loop().run_in_executor(None, trim)


def _declared_length(scope: Scope) -> int:
    for key, value in scope.get("headers", []):
        if key == b"content-length":
            try:
                return int(value)
            except ValueError:
                return 0
    return 0
