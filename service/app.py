"""``create_app(settings)``: the FastAPI application of API v1 (docs/ARCHITECTURE.md).

The lifespan starts loading the model and the store in the background (``/readyz`` is 503 until
both are loaded) and closes them at shutdown. Middleware, outermost first: request id + metrics +
access log, then the streaming body-size limit, so even a 413 is logged and counted.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.limits import BodySizeLimitMiddleware
from service.observability import RequestContextMiddleware
from service.problems import ProblemBody, install_problem_handlers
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
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(RequestContextMiddleware, metrics=state.metrics)
    _register_problem_schema(app)
    return app


def _register_problem_schema(app: FastAPI) -> None:
    """Make sure ProblemBody is a named component even if no route listed it."""
    original = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = original()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            components.setdefault("ProblemBody", ProblemBody.model_json_schema())
            schema.setdefault("components", {})["securitySchemes"] = {
                "bearer": {"type": "http", "scheme": "bearer"}
            }
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
