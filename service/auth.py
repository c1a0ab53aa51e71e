"""Bearer-token auth with three ordered roles: reader < operator < admin.

Tokens are compared with :func:`hmac.compare_digest` against every configured key (no early exit
on a match, so timing says nothing about which key is close) and are never logged. With no keys
configured the service runs open, which the CLI only allows on a loopback address.
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable

from fastapi import Request

from service.problems import Problem
from service.settings import ROLES

ROLE_RANK = {role: rank for rank, role in enumerate(ROLES)}


class KeyRing:
    """The configured tokens; ``role_of`` answers the role of a presented token or None."""

    def __init__(self, table: dict[str, str]) -> None:
        self._keys = [(token.encode(), role) for token, role in table.items()]

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def role_of(self, token: str) -> str | None:
        presented = token.encode()
        found: str | None = None
        for key, role in self._keys:
            if hmac.compare_digest(presented, key):
                found = role
        return found


def bearer_token(request: Request) -> str | None:
    return token_from_header(request.headers.get("authorization"))


def token_from_header(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


CHALLENGE = {"WWW-Authenticate": 'Bearer realm="prfusion"'}


def authorize(keyring: KeyRing, authorization: str | None, minimum: str) -> str:
    """The role of the presented token; raises the 401/403 :class:`Problem` when it does not reach
    ``minimum``. Used by the ASGI guard (before the body is read) and by the route dependency."""
    if not keyring.enabled:
        return "admin"
    token = token_from_header(authorization)
    if token is None:
        raise Problem(
            401,
            "unauthorized",
            "send 'Authorization: Bearer <token>' with a reader, operator or admin key",
            headers=CHALLENGE,
        )
    role = keyring.role_of(token)
    if role is None:
        raise Problem(401, "unauthorized", "the bearer token is not a configured key", headers=CHALLENGE)
    if ROLE_RANK[role] < ROLE_RANK[minimum]:
        raise Problem(403, "forbidden", f"this needs the {minimum} role; the token has {role}")
    return role


def require_role(minimum: str) -> Callable[[Request], Awaitable[str]]:
    """A FastAPI dependency: 401 without a known token, 403 when its role ranks below ``minimum``.

    ``minimum_role`` on the dependency lets the ASGI guard find each route's role and refuse before
    the body is read; the dependency checks again (the guard is one middleware a refactor could drop)."""
    if minimum not in ROLE_RANK:
        raise ValueError(f"unknown role {minimum!r}")

    async def dependency(request: Request) -> str:  # async: no thread-pool hop for a dict lookup
        role = authorize(request.app.state.keyring, request.headers.get("authorization"), minimum)
        request.state.role = role
        return role

    dependency.__name__ = f"require_{minimum}"
    dependency.minimum_role = minimum  # type: ignore[attr-defined]
    return dependency
