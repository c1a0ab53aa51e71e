"""Thread settings for torch and FAISS so the two OpenMP pools do not oversubscribe a small machine.

Both torch and the faiss-cpu wheel ship their own OpenMP runtime. Left at their defaults each starts
one busy-waiting worker per core, so a model forward pass and a FAISS search running at the same time
on a 2-core box fight over the cores and both get slower. Entry points (the service, the benches) call
:func:`configure_threads` once at start; library modules never touch thread settings at import.

Recommended settings on the 2-core reference machine (see docs/BENCHMARKS.md, section Index):

* service: one torch thread in each of its two inference worker processes (service/workers.py) and
  ``faiss_threads=1``. Two single-threaded forward passes side by side use both cores under load
  while a lone query keeps the one-thread latency; one FAISS query (``nq = 1``) is single-threaded
  inside FAISS anyway, and parallel HTTP requests already give search parallelism across request
  threads, so FAISS OpenMP workers would only spin against torch.
* index bench / bulk rebuild: ``configure_threads(torch_threads=1, faiss_threads=2)``: HNSW
  construction and batched flat search parallelise over vectors and want every core.
"""

from __future__ import annotations

import contextlib
import logging
import os

logger = logging.getLogger("prfusion.index")


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, not the host's total)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def configure_threads(torch_threads: int | None = None, faiss_threads: int | None = None) -> dict[str, int]:
    """Set torch's intra-op threads and FAISS's OpenMP threads; ``None`` leaves that library alone.

    Returns the settings in effect afterwards (what was asked, clamped to >= 1), for logging. torch is
    imported only when a torch setting is asked for, so an index-only process does not pay for it.
    """
    applied: dict[str, int] = {"cores": available_cores()}
    if torch_threads is not None:
        import torch

        torch_threads = max(1, int(torch_threads))
        torch.set_num_threads(torch_threads)
        # Inter-op threads can be set only before the first parallel op; later calls raise.
        with contextlib.suppress(RuntimeError):
            torch.set_num_interop_threads(1)
        applied["torch_threads"] = torch.get_num_threads()
    if faiss_threads is not None:
        import faiss

        faiss_threads = max(1, int(faiss_threads))
        faiss.omp_set_num_threads(faiss_threads)
        applied["faiss_threads"] = faiss.omp_get_max_threads()
    logger.info("thread settings: %s", applied)
    return applied
