"""A JSON summary of the service's own Prometheus metrics, for the console's health panel.

``/metrics`` answers loopback clients only, so a browser on an operator's laptop cannot read it; this
summary (``GET /v1/stats``, reader role) gives it what it shows: counts, mean and percentile latency
of queries and enrolments since start. Rates are for the client to take from two readings.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict

from service.metrics import ServiceMetrics

QUERY_ROUTES = ("/v1/query", "/v1/query/batch", "/v1/query/descriptor")
ENROL_ROUTES = ("/v1/places", "/v1/places/batch")
LATENCY_FAMILY = "prfusion_http_request_duration_seconds"


def _quantile(q: float, buckets: list[tuple[float, float]]) -> float | None:
    """Prometheus' histogram_quantile: linear inside the bucket that holds rank q*count."""
    if not buckets or buckets[-1][1] <= 0:
        return None
    total = buckets[-1][1]
    rank = q * total
    lower_bound, lower_count = 0.0, 0.0
    for bound, count in buckets:
        if count >= rank:
            if math.isinf(bound):
                return lower_bound  # beyond the last finite bucket: its bound is all we know
            width = count - lower_count
            fraction = 0.0 if width <= 0 else (rank - lower_count) / width
            return lower_bound + (bound - lower_bound) * fraction
        lower_bound, lower_count = bound, count
    return lower_bound


def route_latency(metrics: ServiceMetrics, method: str, routes: tuple[str, ...]) -> dict:
    """Answered requests of ``routes`` (all statuses), errors (>= 400), and latency of the successes."""
    counts = {"ok": 0.0, "errors": 0.0, "seconds_sum": 0.0}
    buckets: dict[float, float] = defaultdict(float)
    for family in metrics.registry.collect():
        if family.name != LATENCY_FAMILY:
            continue
        for sample in family.samples:
            labels = sample.labels
            if labels.get("method") != method or labels.get("route") not in routes:
                continue
            ok = int(labels.get("status", "0")) < 400
            if sample.name.endswith("_count"):
                counts["ok" if ok else "errors"] += sample.value
            elif sample.name.endswith("_sum") and ok:
                counts["seconds_sum"] += sample.value
            elif sample.name.endswith("_bucket") and ok:
                buckets[float(labels["le"])] += sample.value
    ordered = sorted(buckets.items())
    ok_count = counts["ok"]

    def ms(seconds: float | None) -> float | None:
        return None if seconds is None else round(seconds * 1000.0, 2)

    return {
        "count": int(ok_count + counts["errors"]),
        "errors": int(counts["errors"]),
        "mean_ms": ms(counts["seconds_sum"] / ok_count) if ok_count else None,
        "p50_ms": ms(_quantile(0.5, ordered)),
        "p95_ms": ms(_quantile(0.95, ordered)),
    }


def stats(metrics: ServiceMetrics, started_at: float, places: int) -> dict:
    uptime = max(time.time() - started_at, 1e-9)
    queries = route_latency(metrics, "POST", QUERY_ROUTES)
    return {
        "uptime_s": round(uptime, 1),
        "places": places,
        "queries": {**queries, "per_second_since_start": round(queries["count"] / uptime, 4)},
        "enrolments": route_latency(metrics, "POST", ENROL_ROUTES),
    }
