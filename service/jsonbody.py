"""JSON request bodies parsed on a worker thread, by pydantic's parser (bounded nesting and numbers).

FastAPI parses a JSON body with ``json.loads`` on the event loop: a 2 MB body stalls every other
request (``/healthz`` included) while it parses, ``[`` × 100000 raises RecursionError and a
5000-digit integer ValueError. Routes of a router built with :class:`OffLoopJSONRoute` get the body
parsed in a thread first; FastAPI then finds it parsed (Starlette's ``Request.json`` cache), and any
parse error is a 422 ``json_invalid`` like FastAPI's own.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable

import anyio.to_thread
import pydantic_core
from fastapi import Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute


def _is_json(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


class OffLoopJSONRoute(APIRoute):
    def get_route_handler(self) -> Callable[[Request], Awaitable[Response]]:
        handler = super().get_route_handler()
        if self.body_field is None:
            return handler

        async def parse_then_handle(request: Request) -> Response:
            if _is_json(request.headers.get("content-type", "")):
                body = await request.body()
                if body:
                    try:
                        parsed = await anyio.to_thread.run_sync(pydantic_core.from_json, body)
                    except ValueError as err:
                        raise RequestValidationError(
                            [
                                {
                                    "type": "json_invalid",
                                    "loc": ("body",),
                                    "msg": f"JSON decode error: {err}",
                                    "input": {},
                                }
                            ]
                        ) from err
                    request._json = parsed  # Starlette's cache, read by FastAPI's request.json()
            return await handler(request)

        return parse_then_handle
