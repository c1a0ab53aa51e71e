"""Model and index information, and the admin maintenance actions (snapshot, rebuild)."""

from __future__ import annotations

from pathlib import Path, PurePath
from typing import Any

from fastapi import APIRouter, Depends, Request

from index.db import DB_FILENAME
from index.thumbnails import THUMBNAILS_FILENAME
from service.problems import Problem, problem_responses
from service.routes.deps import ready_service, require_admin, require_reader, service_state
from service.routes.schemas import InfoResponse
from service.state import ServiceState

router = APIRouter(tags=["info"])


@router.get(
    "/v1/info",
    response_model=InfoResponse,
    summary="model name, descriptor size, checkpoint hash, index type and size",
    dependencies=[Depends(require_reader)],
    responses=problem_responses(401, 403, 503),
)
async def info(request: Request, state: ServiceState = Depends(service_state)) -> InfoResponse:
    if not state.ready.is_set() and state.load_error and getattr(request.state, "role", None) == "admin":
        raise Problem(503, "load-failed", f"{state.load_error}; fix it and restart")  # admins only
    state.require_ready()
    index_info: dict[str, Any] = await state.in_store(state.store.info)
    thumbnails = None if state.thumbnails is None else await state.in_store(state.thumbnails.stats)
    places = int(index_info.get("places", await state.refresh_places()))
    state.metrics.places.set(places)
    embedder = state.embedder
    limits = state.limits
    settings = state.settings
    return InfoResponse(
        model=embedder.variant,
        descriptor_dim=embedder.descriptor_dim,
        checkpoint_sha256=embedder.checkpoint_sha256,
        uses_calibration=bool(embedder.uses_calibration),
        precision=settings.precision,
        runtime=getattr(embedder, "runtime", "torch"),
        sensor_sets=[list(sensors) for sensors in embedder.sensor_sets],
        index_backend=index_info.get("backend"),
        index_type=index_info.get("index_type"),
        places=places,
        index=_json_safe(index_info, state.settings.data_dir),
        thumbnails={"enabled": thumbnails is not None, **(thumbnails or {})},
        storage_bytes=await state.in_store(storage_bytes, state.settings.data_dir),
        limits={
            "max_body_bytes": settings.max_body_bytes,
            "max_image_side": limits.max_image_side,
            "max_points": limits.max_points,
            "min_points": limits.min_points,
            "max_batch": settings.max_batch,
            "max_k": settings.max_k,
        },
    )


def _admin_store_action(action: str, summary: str):
    """POST /v1/admin/ACTION: run the store's method ACTION (an admin maintenance action) and answer its
    result; the endpoint is named ACTION (its OpenAPI operation id as before)."""

    async def endpoint(state: ServiceState = Depends(ready_service)) -> dict[str, Any]:
        return _json_safe(await state.in_store(getattr(state.store, action)), state.settings.data_dir)

    endpoint.__name__ = endpoint.__qualname__ = action
    return router.post(
        f"/v1/admin/{action}",
        summary=summary,
        dependencies=[Depends(require_admin)],
        responses=problem_responses(401, 403, 503),
    )(endpoint)


snapshot = _admin_store_action("snapshot", "write a FAISS snapshot now")
rebuild = _admin_store_action("rebuild", "rebuild the ANN index from SQLite")


def storage_bytes(data_dir: Path) -> dict[str, int]:
    """Bytes on disk of the data directory's files by part (places database, snapshot, thumbnails)."""
    parts = {"places": 0, "thumbnails": 0, "snapshot": 0, "other": 0}
    try:
        files = [f for f in Path(data_dir).iterdir() if f.is_file()]
    except OSError:
        files = []
    for f in files:
        name = f.name
        part = (
            "thumbnails"
            if name.startswith(THUMBNAILS_FILENAME)
            else "places"
            if name.startswith(DB_FILENAME)
            else "snapshot"
            if "snapshot" in name or name.endswith(".faiss")
            else "other"
        )
        try:
            parts[part] += f.stat().st_size
        except OSError:
            continue
    return {**parts, "total": sum(parts.values())}


def _json_safe(value: Any, data_dir: Path) -> Any:
    """Store info may hold paths or numpy scalars; make it plain JSON. Paths come out relative to the
    data directory (a client has no business knowing where the server keeps its files)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v, data_dir) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v, data_dir) for v in value]
    if isinstance(value, PurePath) or (isinstance(value, str) and value.startswith("/")):
        return _relative(Path(value), data_dir)
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if hasattr(value, "item"):
        return value.item()
    return str(value)


def _relative(path: Path, data_dir: Path) -> str:
    try:
        return str(path.resolve().relative_to(data_dir.resolve()))
    except ValueError:
        return path.name if path.is_absolute() else str(path)
