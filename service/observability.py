"""Structured JSON logs with a request id, and the ASGI middleware that measures every request.

The request id comes from a well-formed incoming ``X-Request-ID`` or is made here; it is returned
in the response header, put in every log line of the request and in problem bodies. Headers are
never logged (they carry bearer tokens).
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import sys
import time
import uuid
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.metrics import ServiceMetrics
from service.problems import problem_response

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{8,128}$")
access_log = logging.getLogger("prfusion.access")
log = logging.getLogger("prfusion.service")


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, request_id and any ``extra=`` fields."""

    _skip = set(logging.makeLogRecord({}).__dict__) | {"message", "asctime", "color_message"}

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "ts": round(record.created, 3),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        request_id = request_id_var.get()
        if request_id:
            entry["request_id"] = request_id
        for key, value in record.__dict__.items():
            if key not in self._skip and not key.startswith("_"):
                entry[key] = value
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def configure_logging(level: str = "info") -> None:
    """Route the service's and uvicorn's loggers to one JSON stream on stderr (entry points only)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True
    logging.getLogger("uvicorn.access").disabled = True


def route_template(scope: Scope, own_pages: frozenset[str] = frozenset()) -> str:
    """The matched route's path template (``/v1/places/{place_id}``), so metrics do not explode by id.

    FastAPI's own pages (/openapi.json, /docs) carry no route object and keep their fixed path;
    everything else without a route (404s, 405s, trailing-slash redirects) is pooled as
    ``unmatched``: a label value is never taken from the raw path."""
    route = scope.get("route")
    path = getattr(route, "path", None)
    if isinstance(path, str):
        return path
    raw = scope.get("path")
    return raw if raw in own_pages else "unmatched"


class RequestContextMiddleware:
    """Assigns the request id, times the request, records metrics and writes the access log line.

    An exception no handler turned into an answer is logged here, while the request id is still
    set, and answered with a 500 problem that carries the id (header and body)."""

    def __init__(
        self, app: ASGIApp, metrics: ServiceMetrics, own_pages: frozenset[str] = frozenset()
    ) -> None:
        self.app = app
        self.metrics = metrics
        self.own_pages = own_pages

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = _header(scope, b"x-request-id")
        request_id = incoming if incoming and _REQUEST_ID.match(incoming) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = request_id
        token = request_id_var.set(request_id)
        started = time.perf_counter()
        status = 500
        response_started = False

        async def send_with_id(message: Message) -> None:
            nonlocal status, response_started
            if message["type"] == "http.response.start":
                status = message["status"]
                response_started = True
                headers = list(message.get("headers", []))
                headers.append((b"x-request-id", request_id.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            log.exception("unhandled error", extra={"event": "unhandled_error", "request_id": request_id})
            status = 500
            if not response_started:
                await problem_response(
                    500,
                    "internal-error",
                    "the server failed on this request; report the request_id to the operator",
                    request_id=request_id,
                )(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - started
            route = route_template(scope, self.own_pages)
            self.metrics.observe_request(scope["method"], route, status, elapsed)
            client = scope.get("client")
            access_log.info(
                "request",
                extra={
                    "event": "request",
                    "method": scope["method"],
                    "route": route,
                    "path": scope.get("path"),
                    "status": status,
                    "duration_ms": round(elapsed * 1000.0, 2),
                    "client": client[0] if client else None,
                },
            )
            request_id_var.reset(token)


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return value.decode("latin-1")
    return None
