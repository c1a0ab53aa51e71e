"""Prometheus metrics of one app instance (own registry, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


class ServiceMetrics:
    """Request counts and latencies by route template, model and search latency, places, batch sizes."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        labels = ("method", "route", "status")
        self.requests = Counter(
            "prfusion_http_requests", "HTTP requests answered", labels, registry=self.registry
        )
        self.latency = Histogram(
            "prfusion_http_request_duration_seconds",
            "HTTP request latency (first byte in to last byte out)",
            labels,
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.descriptor_seconds = self._histogram(
            "prfusion_descriptor_seconds", "wall time of one model forward pass (one micro-batch)"
        )
        self.search_seconds = self._histogram("prfusion_search_seconds", "index search time per request")
        self.batch_size = self._histogram(
            "prfusion_inference_batch_size", "frames per model forward pass", BATCH_BUCKETS
        )
        self.places = Gauge("prfusion_places", "places in the index", registry=self.registry)
        self.ready = Gauge("prfusion_ready", "1 once model and index are loaded", registry=self.registry)
        self.worker_restarts = Counter(
            "prfusion_inference_worker_restarts",
            "inference worker processes started again after dying",
            registry=self.registry,
        )

    def _histogram(self, name: str, documentation: str, buckets: tuple = LATENCY_BUCKETS) -> Histogram:
        """An unlabelled histogram in this instance's registry."""
        return Histogram(name, documentation, buckets=buckets, registry=self.registry)

    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        labels = (method, route, str(status))
        self.requests.labels(*labels).inc()
        self.latency.labels(*labels).observe(seconds)

    def observe_batch(self, size: int, seconds: float) -> None:
        self.batch_size.observe(size)
        self.descriptor_seconds.observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
