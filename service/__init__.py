"""The HTTP service of API v1 (docs/ARCHITECTURE.md): FastAPI app, routes, auth, decoding, metrics, client.

Entry points: ``service.app.create_app(settings)``, ``prfusion serve`` (``service.cli``), the client
``service.client.PRFusionClient`` and ``prfusion bench http`` (``service.bench``).
"""
