"""RFC 7807 errors: every error the service answers is ``application/problem+json``.

Routes raise :class:`Problem`; the handlers installed by :func:`install_problem_handlers` also turn
FastAPI validation errors, unknown routes (404), wrong methods (405) and store errors into problems,
so a client only ever has to parse one error shape.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match

from index.types import ConflictError, DescriptorMismatchError, StorageUnavailableError, StoreError

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:prfusion:problem:"
log = logging.getLogger("prfusion.service")


class ProblemBody(BaseModel):
    """The documented problem shape (extra members such as ``errors`` may follow)."""

    type: str = Field(examples=["urn:prfusion:problem:invalid-points"])
    title: str = Field(examples=["Unprocessable Content"])
    status: int = Field(examples=[422])
    detail: str = Field(
        examples=["points: 12 valid points after dropping non-finite rows; at least 64 needed"]
    )
    request_id: str | None = None


class Problem(Exception):
    """An error with a status, a machine-readable slug and a detail a person can act on."""

    def __init__(
        self,
        status: int,
        slug: str,
        detail: str,
        *,
        headers: dict[str, str] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.slug = slug
        self.detail = detail
        self.headers = headers or {}
        self.extra = extra or {}


def problem_response(
    status: int,
    slug: str,
    detail: str,
    *,
    request_id: str | None = None,
    headers: dict[str, str] | None = None,
    extra: dict[str, Any] | None = None,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + slug,
        "title": _title(status),
        "status": status,
        "detail": detail,
    }
    if request_id:
        body["request_id"] = request_id
    body.update(extra or {})
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_MEDIA_TYPE)


def _title(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def _request_id(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


_HTTP_SLUGS = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    409: "conflict",
    413: "payload-too-large",
    408: "request-timeout",
    415: "unsupported-media-type",
    503: "unavailable",
}


_FORM_HINTS = {
    ("meta", "string_type"): "send meta as a text field: curl -F 'meta={\"k\": 5}' or -F 'meta=<meta.json', "
    "not -F meta=@meta.json",
    ("image", "file"): "send the image as a file part: curl -F image=@frame.png",
    ("points", "file"): "send the points as a file part: curl -F points=@frame.bin",
}


FLOAT32_MAX = 3.4028234663852886e38  # service/routes/schemas.py bounds descriptor values by it
PATTERN_HINT = (
    "has characters that are not allowed (ids: A-Z, a-z, 0-9, '.', '_', '-'; sections: no '/' and no "
    "control, format or separator characters), or is empty or over 128 characters"
)


def error_message(err: dict[str, Any]) -> str:
    """A validation error's message, with the pattern spelled out in words (the section pattern lists
    invisible characters)."""
    if err.get("type") == "string_pattern_mismatch":
        return PATTERN_HINT
    limit = (err.get("ctx") or {}).get("le", (err.get("ctx") or {}).get("ge"))
    if err.get("type") in ("less_than_equal", "greater_than_equal") and abs(limit or 0) == FLOAT32_MAX:
        return "values must fit in float32 (|v| <= 3.4e38)"
    return str(err.get("msg", "invalid"))


def _describe_validation(errors: list[dict[str, Any]]) -> tuple[str, list[dict[str, Any]]]:
    """A one-line detail plus a JSON-safe list (no echoed input: it may be a file or a secret)."""
    parts: list[str] = []
    cleaned = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body", "query", "path", "header")]
        where = ".".join(loc) or "request"
        msg = error_message(err)
        hint = _FORM_HINTS.get(
            (loc[-1] if loc else "", "file" if "UploadFile" in msg else str(err.get("type")))
        )
        part = f"{where}: {msg}" + (f" ({hint})" if hint else "")
        if loc and loc[-1].isdigit() and parts and parts[-1].endswith(f": {msg}"):
            # the same error on item after item of a list (a 4096-value descriptor): said once
            if not parts[-1].endswith(f"(and more items): {msg}"):
                parts[-1] = parts[-1].replace(f": {msg}", f" (and more items): {msg}")
        else:
            parts.append(part)
        cleaned.append(
            {"loc": [str(p) for p in err.get("loc", ())], "msg": msg, "type": str(err.get("type"))}
        )
    return "; ".join(parts) or "the request is invalid", cleaned


def api_routes(routes: Iterable[BaseRoute]) -> Iterator[BaseRoute]:
    """Every route of an app, with those of included routers (FastAPI keeps them nested)."""
    for route in routes:
        included = getattr(route, "original_router", None)
        if included is not None:
            yield from api_routes(included.routes)
        else:
            yield route


def allowed_methods(request: Request) -> list[str]:
    """Every method served on this path's route template: the template of the first route the path
    matches, as the router picks it (``/v1/places/batch`` is POST only, though ``/v1/places/{place_id}``
    would match it too); Starlette names only the first route's methods."""
    routes = list(api_routes(request.app.router.routes))
    template = next(
        (getattr(r, "path", None) for r in routes if r.matches(request.scope)[0] != Match.NONE), None
    )
    methods: set[str] = set()
    for route in routes:
        if template is not None and getattr(route, "path", None) == template:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


def install_problem_handlers(app: FastAPI) -> None:
    """Route every error through :func:`problem_response`."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(
            exc.status,
            exc.slug,
            exc.detail,
            request_id=_request_id(request),
            headers=exc.headers,
            extra=exc.extra,
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail, errors = _describe_validation(list(exc.errors()))
        return problem_response(
            422, "validation-error", detail, request_id=_request_id(request), extra={"errors": errors}
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        status = exc.status_code
        detail = exc.detail if isinstance(exc.detail, str) else _title(status)
        if status == 404 and detail == "Not Found":
            detail = f"no route {request.url.path}; see /docs for the API"
        headers = dict(exc.headers or {})
        if status == 405:
            allowed = allowed_methods(request)
            headers["Allow"] = ", ".join(allowed)
            if detail == "Method Not Allowed":
                detail = f"{request.method} is not allowed on {request.url.path}; allowed: {headers['Allow']}"
        elif status == 400 and "parsing the body" in detail:
            detail = "the request body could not be parsed; send multipart/form-data or JSON as documented"
        return problem_response(
            status, _HTTP_SLUGS.get(status, "error"), detail, request_id=_request_id(request), headers=headers
        )

    @app.exception_handler(StoreError)
    async def _store(request: Request, exc: StoreError) -> JSONResponse:
        if isinstance(exc, ConflictError):
            status, slug = 409, "conflict"
        elif isinstance(exc, DescriptorMismatchError):
            status, slug = 422, "descriptor-mismatch"
        elif isinstance(exc, StorageUnavailableError):
            status, slug = 503, "storage-unavailable"
        else:  # e.g. the store is closed during shutdown, or its schema is too new
            status, slug = 503, "store-unavailable"
        return problem_response(status, slug, str(exc), request_id=_request_id(request))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", extra={"event": "unhandled_error"})
        return problem_response(
            500,
            "internal-error",
            "the server failed on this request; report the request_id to the operator",
            request_id=_request_id(request),
        )


# OpenAPI ``responses=`` entries shared by the routes.
def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {
        status: {
            "model": ProblemBody,
            "description": _title(status),
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/ProblemBody"}}},
        }
        for status in statuses
    }
