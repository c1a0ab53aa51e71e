"""The request guard (ASGI): everything that can be refused before a byte of the body is read.

For a request that matches a route, in this order and from the headers alone: the bearer token and
its role (401/403, the role read from the route's ``require_role`` dependency), the media type the
route reads (415), the declared ``Content-Length`` against the route's cap (413: ``max_json_bytes``
for JSON bodies, ``max_body_bytes`` for uploads). Then, while the body streams in, the bytes are
counted (413 once over the cap, for chunked uploads or a client that lies) and the whole body must
arrive within ``body_timeout_s`` (408: a slow client cannot hold a connection and its buffers).
Every refusal is problem+json with ``Connection: close``; a refused body of at most 64 KiB is
discarded unread (unparsed) first, so the client gets the answer rather than a reset connection.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

from fastapi import params
from fastapi.routing import APIRoute
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import ROLE_RANK, KeyRing, authorize
from service.problems import Problem, api_routes, problem_response

FORM_TYPES = ("multipart/form-data",)
DRAIN_BYTES = 64 * 1024  # a refused body up to this size is read and discarded before the answer


class BodyTooLarge(Exception):
    """Raised into the app's body reader to stop it once the limit is passed."""


class BodyTimeout(Exception):
    """Raised into the app's body reader when the body did not arrive in time."""


@dataclass(frozen=True)
class RouteRule:
    """What the guard checks for one route: the least role, and the kind of body it reads."""

    route: APIRoute
    role: str | None
    body: str | None  # "form", "json" or None (no body read)


def route_rules(routes: list[Any]) -> list[RouteRule]:
    """One rule per API route, from its dependencies (``minimum_role``) and its body parameters."""
    rules = []
    for route in api_routes(routes):
        if not isinstance(route, APIRoute):
            continue
        roles: list[str] = []
        pending = list(route.dependant.dependencies)
        while pending:
            dependant = pending.pop()
            role = getattr(dependant.call, "minimum_role", None)
            if role is not None:
                roles.append(role)
            pending.extend(dependant.dependencies)
        body_params = route.dependant.body_params
        body = None
        if body_params:
            body = "form" if any(isinstance(p.field_info, params.Form) for p in body_params) else "json"
        role = max(roles, key=ROLE_RANK.__getitem__) if roles else None
        rules.append(RouteRule(route, role, body))
    return rules


class RequestGuardMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        *,
        keyring: KeyRing,
        routes: list[Any],
        max_body_bytes: int,
        max_json_bytes: int,
        body_timeout_s: float,
    ) -> None:
        self.app = app
        self.keyring = keyring
        self.routes = routes  # the app's route list; read on the first request, when all are added
        self.max_body_bytes = max_body_bytes
        self.max_json_bytes = max_json_bytes
        self.body_timeout_s = body_timeout_s
        self._rules: list[RouteRule] | None = None

    def _rule(self, scope: Scope) -> RouteRule | None:
        if self._rules is None:
            self._rules = route_rules(self.routes)
        for rule in self._rules:
            match, _ = rule.route.matches(scope)
            if match == Match.FULL:
                return rule
        return None

    def _check_headers(self, scope: Scope, rule: RouteRule | None) -> int:
        """Raise the Problem a request earns from its headers alone; return its body cap."""
        if rule is None:
            return self.max_body_bytes
        if rule.role is not None:
            authorize(self.keyring, _header(scope, b"authorization"), rule.role)
        if rule.body is None:
            return self.max_body_bytes
        declared_type = (_header(scope, b"content-type") or "").split(";", 1)[0].strip().lower()
        if rule.body == "form":
            cap = self.max_body_bytes
            if declared_type not in FORM_TYPES:
                raise Problem(
                    415,
                    "unsupported-media-type",
                    f"{scope['method']} {scope['path']} reads multipart/form-data, "
                    f"not {declared_type or 'a body without Content-Type'}",
                )
        else:
            cap = self.max_json_bytes
            if declared_type and declared_type != "application/json" and not declared_type.endswith("+json"):
                raise Problem(
                    415,
                    "unsupported-media-type",
                    f"{scope['method']} {scope['path']} reads application/json, not {declared_type}",
                )
        declared = _content_length(scope)
        if declared is not None and declared > cap:
            raise _too_large(cap)
        return cap

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        try:
            cap = self._check_headers(scope, self._rule(scope))
        except Problem as problem:
            if (_content_length(scope) or 0) <= DRAIN_BYTES:
                await self._drain(receive)
            await _answer(scope, receive, send, problem)
            return

        received = 0
        refusal: Problem | None = None
        response_started = False
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.body_timeout_s
        body_done = False

        async def guarded_receive() -> Message:
            nonlocal received, refusal, body_done
            if body_done:  # after the body: only the disconnect, which may come much later
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - loop.time()))
            except TimeoutError:
                refusal = Problem(
                    408,
                    "request-timeout",
                    f"the request body did not arrive within {self.body_timeout_s:g} s",
                )
                raise BodyTimeout() from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > cap:
                    refusal = _too_large(cap)
                    raise BodyTooLarge()
                body_done = not message.get("more_body", False)
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal response_started
            if refusal is not None and not response_started:
                return  # the app's answer to a cut-off body is replaced by the refusal below
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        except Exception:
            if refusal is None or response_started:
                raise
        if refusal is not None and not response_started:
            await _answer(scope, receive, send, refusal)

    async def _drain(self, receive: Receive) -> None:
        """Discard a small refused body, so the client reads the answer instead of a reset connection
        (closing a socket with unread bytes sends RST). Larger bodies are not read at all."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + min(self.body_timeout_s, 5.0)
        drained = 0
        while drained <= DRAIN_BYTES:
            try:
                message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - loop.time()))
            except TimeoutError:
                return
            if message["type"] != "http.request":
                return
            drained += len(message.get("body", b""))
            if not message.get("more_body", False):
                return


def _too_large(cap: int) -> Problem:
    return Problem(
        413,
        "payload-too-large",
        f"the request body exceeds the limit of {cap} bytes; send fewer frames per batch or smaller files",
    )


async def _answer(scope: Scope, receive: Receive, send: Send, problem: Problem) -> None:
    response = problem_response(
        problem.status,
        problem.slug,
        problem.detail,
        request_id=scope.get("state", {}).get("request_id"),
        headers={**problem.headers, "Connection": "close"},
    )
    await response(scope, receive, send)


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return value.decode("latin-1")
    return None


def _content_length(scope: Scope) -> int | None:
    value = _header(scope, b"content-length")
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        return None
