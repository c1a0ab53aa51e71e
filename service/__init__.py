"""The HTTP service of API v1 (docs/ARCHITECTURE.md), the runtime only: FastAPI app, routes, auth,
decoding, inference workers, metrics.

Entry points: ``service.app.create_app(settings)`` and ``service.cli.serve(settings)`` (behind
``prfusion serve``). The client is the top-level package ``client``; the benchmark, soak and demo
are in ``tools``.
"""
