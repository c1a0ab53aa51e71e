"""``create_app(settings)``: the FastAPI application of API v1 (docs/ARCHITECTURE.md).

The lifespan starts loading the model and the store in the background (``/readyz`` is 503 until
both are loaded) and closes them at shutdown. Middleware, outermost first: request id + metrics +
access log (and the 500 answer of an unexpected error), then the request guard (auth, media type,
body size and deadline, before the body is read: service/limits.py), so even a 401 or 413 is logged
and counted. The OpenAPI document is completed by service/contract.py.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.contract import install_contract
from service.limits import RequestGuardMiddleware
from service.memory import TrimAfterLargeRequests
from service.observability import RequestContextMiddleware
from service.problems import install_problem_handlers
from service.routes import health, info, places, query, rigs
from service.routes.console import install_console
from service.settings import Settings
from service.state import (
    EmbedderFactory,
    ServiceState,
    StartupHook,
    StoreFactory,
    default_embedder,
    default_store,
)

DESCRIPTION = """Camera + LiDAR place recognition (PRFusion / PRFusion++).

Send `Authorization: Bearer <token>`; roles are reader < operator < admin. Every error is
`application/problem+json` with `type`, `title`, `status` and `detail`.

`GET /v1/whoami` tells the role of a key; the operator console at `/` uses it to offer only what the
role may do (the routes still enforce it). `GET /v1/stats` summarises the service's own metrics for
readers (`/metrics` answers loopback clients only)."""


def create_app(
    settings: Settings | None = None,
    *,
    embedder_factory: EmbedderFactory = default_embedder,
    store_factory: StoreFactory = default_store,
    on_ready: StartupHook | None = None,
) -> FastAPI:
    settings = settings or Settings()
    state = ServiceState(settings, embedder_factory, store_factory, on_ready)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        state.start_loading()
        try:
            yield
        finally:
            state.close()

    app = FastAPI(
        title="PRFusion place recognition",
        version="1.0.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served offline by install_console, with vendored assets
        redoc_url=None,
        openapi_tags=[{"name": n} for n in ("query", "places", "rigs", "info", "health")],
    )
    app.state.service = state
    app.state.keyring = state.keyring
    install_problem_handlers(app)
    for module in (health, info, rigs, places, query):
        app.include_router(module.router)
    install_console(app)
    app.add_middleware(TrimAfterLargeRequests)
    app.add_middleware(
        RequestGuardMiddleware,
        keyring=state.keyring,
        routes=app.router.routes,
        max_body_bytes=settings.max_body_bytes,
        max_json_bytes=settings.max_json_bytes,
        body_timeout_s=settings.body_timeout_s,
    )
    pages = (app.openapi_url, app.docs_url, app.redoc_url, app.swagger_ui_oauth2_redirect_url)
    own_pages = frozenset(p for p in pages if p)
    app.add_middleware(RequestContextMiddleware, metrics=state.metrics, own_pages=own_pages)
    install_contract(app, state)
    return app
