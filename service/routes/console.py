"""The operator console at ``/``, the offline API docs, and the small reader routes the console reads.

Everything the pages load is served from ``service/console/`` (the console's own files and, under
``vendor/``, Swagger UI and ReDoc as published on npm, with their licences), so they render on a
network without internet. The console page is sent with a Content-Security-Policy that allows this
origin only, so a stray reference to another host fails loudly in the browser instead of leaking.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI, Response
from fastapi import Path as PathParam
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from service.problems import Problem, problem_responses
from service.routes.deps import not_found, ready_service, require_reader, service_state
from service.routes.schemas import ID_PATTERN
from service.state import ServiceState
from service.stats import stats

CONSOLE_DIR = Path(__file__).resolve().parent.parent / "console"
STATIC_PREFIX = "/console"
VENDOR = f"{STATIC_PREFIX}/vendor"
CONSOLE_CSP = (
    "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)

router = APIRouter()


class WhoAmI(BaseModel):
    role: str = Field(examples=["operator"], description="reader, operator or admin")
    auth: bool = Field(description="False when the service runs without keys (loopback only): all may do all")


class QueryStats(BaseModel):
    count: int = Field(description="query requests answered since start (all statuses)")
    errors: int = Field(description="of which answered with a status >= 400")
    mean_ms: float | None = Field(description="mean latency of the successful ones")
    p50_ms: float | None = Field(description="median, interpolated from the latency histogram")
    p95_ms: float | None
    per_second_since_start: float = 0.0


class RouteStats(BaseModel):
    count: int
    errors: int
    mean_ms: float | None
    p50_ms: float | None
    p95_ms: float | None


class StatsResponse(BaseModel):
    uptime_s: float
    places: int
    queries: QueryStats
    enrolments: RouteStats


@router.get(
    "/v1/whoami",
    response_model=WhoAmI,
    tags=["info"],
    summary="the role of the presented key (what the console offers)",
    responses=problem_responses(401, 403),
)
async def whoami(role: str = Depends(require_reader), state: ServiceState = Depends(service_state)) -> WhoAmI:
    return WhoAmI(role=role, auth=state.keyring.enabled)


@router.get(
    "/v1/stats",
    response_model=StatsResponse,
    tags=["info"],
    summary="queries and enrolments since start, with latency (the /metrics figures as JSON, for readers)",
    dependencies=[Depends(require_reader)],
    responses=problem_responses(401, 403, 503),
)
async def service_stats(state: ServiceState = Depends(ready_service)) -> StatsResponse:
    return StatsResponse(**stats(state.metrics, state.started_at, await state.refresh_places()))


@router.get(
    "/v1/places/{place_id}/thumbnail",
    tags=["places"],
    summary="a small JPEG of the place's camera image (at most 160x120)",
    response_class=Response,
    dependencies=[Depends(require_reader)],
    responses={200: {"content": {"image/jpeg": {}}}, **problem_responses(401, 403, 404, 422, 503)},
)
async def place_thumbnail(
    place_id: str = PathParam(pattern=ID_PATTERN), state: ServiceState = Depends(ready_service)
) -> Response:
    record = await state.in_store(state.store.get, place_id)
    if record is None:
        raise not_found(f"place {place_id!r} is not enrolled")
    if state.thumbnails is None:
        raise Problem(404, "thumbnails-off", "this service keeps no thumbnails (PRFUSION_THUMBNAILS is off)")
    jpeg = await state.in_store(state.thumbnails.get, place_id)
    if jpeg is None:
        raise not_found(f"place {place_id!r} has no thumbnail (enrolled while thumbnails were off)")
    return Response(jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=60"})


@router.get("/", include_in_schema=False)
async def console_page() -> FileResponse:
    return FileResponse(
        CONSOLE_DIR / "index.html",
        media_type="text/html",
        headers={"Content-Security-Policy": CONSOLE_CSP, "Cache-Control": "no-cache"},
    )


def install_console(app: FastAPI) -> None:
    """Mount the console's files and the offline /docs and /redoc (create the app with docs_url=None)."""
    app.include_router(router)
    app.mount(STATIC_PREFIX, StaticFiles(directory=CONSOLE_DIR), name="console")
    openapi_url = app.openapi_url or "/openapi.json"
    title = app.title
    oauth_redirect = "/docs/oauth2-redirect"

    def page(name: str) -> dict[str, str]:
        """What both documentation pages are given: the schema's URL and a title naming the page."""
        return {"openapi_url": openapi_url, "title": f"{title} - {name}"}

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            **page("API docs"),
            swagger_js_url=f"{VENDOR}/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url=f"{VENDOR}/swagger-ui/swagger-ui.css",
            swagger_favicon_url=f"{STATIC_PREFIX}/favicon.svg",
            oauth2_redirect_url=oauth_redirect,
        )

    @app.get(oauth_redirect, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(
            **page("ReDoc"),
            redoc_js_url=f"{VENDOR}/redoc/redoc.standalone.js",
            redoc_favicon_url=f"{STATIC_PREFIX}/favicon.svg",
            with_google_fonts=False,
        )
