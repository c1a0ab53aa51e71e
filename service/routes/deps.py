"""Dependencies shared by the routes: the service state, gated on readiness, and role checks."""

from __future__ import annotations

from fastapi import Depends, Request

from service.auth import require_role
from service.problems import Problem
from service.state import ServiceState

require_reader = require_role("reader")
require_operator = require_role("operator")
require_admin = require_role("admin")


async def service_state(request: Request) -> ServiceState:  # async deps run on the loop, not a thread
    return request.app.state.service


async def ready_service(state: ServiceState = Depends(service_state)) -> ServiceState:
    state.require_ready()
    return state


def not_found(what: str) -> Problem:
    return Problem(404, "not-found", what)
