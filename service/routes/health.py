"""Liveness, readiness and Prometheus metrics (no auth; /metrics answers loopback clients only)."""

from __future__ import annotations

import ipaddress

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST
from pydantic import BaseModel, Field

from service.problems import Problem, problem_responses
from service.routes.deps import service_state
from service.state import ServiceState

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str = Field(examples=["ok"])


class Ready(BaseModel):
    status: str = Field(examples=["ready"])
    places: int = Field(examples=[240])


@router.get("/healthz", response_model=Health, summary="the process is up")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Ready,
    summary="model and index are loaded",
    responses=problem_responses(503),
)
async def readyz(state: ServiceState = Depends(service_state)) -> Ready:
    state.require_ready()
    await state.require_store()
    return Ready(status="ready", places=await state.refresh_places())


def _is_loopback(host: str | None) -> bool:
    if host is None:
        return False
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "testclient"


@router.get(
    "/metrics",
    summary="Prometheus metrics (loopback clients only)",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}, **problem_responses(403)},
)
async def metrics(request: Request, state: ServiceState = Depends(service_state)) -> Response:
    host = request.client.host if request.client else None
    if not _is_loopback(host):
        raise Problem(
            403, "forbidden", "/metrics is served to loopback clients only; scrape it from the host"
        )
    if state.ready.is_set():
        await state.refresh_places()
    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)
