"""Place recognition: query by frame, by a batch of frames, by descriptor; and descriptors alone."""

from __future__ import annotations

import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, File, Form, UploadFile

from index.types import Hit
from service.decode import DecodedFrame
from service.frames import RigChoice, choose_rig, meta_parts, parse_meta, read_frame, read_frames
from service.jsonbody import OffLoopJSONRoute
from service.problems import Problem, problem_responses
from service.routes.deps import ready_service, require_reader
from service.routes.places import check_batch_counts
from service.routes.schemas import (
    BatchQueryItem,
    BatchQueryResponse,
    DescriptorQuery,
    DescriptorResponse,
    QueryHit,
    QueryMeta,
    QueryResponse,
)
from service.state import ServiceState

router = APIRouter(tags=["query"], route_class=OffLoopJSONRoute)  # JSON bodies parsed off the loop
ImageFile = File(description="PNG or JPEG camera image (leave it out for a LiDAR-only query)")
PointsFile = File(
    description="LiDAR scan: .bin float32 N×4, .npy N×3/N×4, .pcd or .ply (left out: a camera-only query)"
)
QUERY_META_EXAMPLE = '{"k": 5, "section": "town7-database", "rig_id": "default"}'
READ_ERRORS = problem_responses(401, 403, 413, 422, 503)


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)


async def _rig(state: ServiceState, meta: QueryMeta, frame: DecodedFrame) -> RigChoice:
    stored = await state.rig(meta.rig_id)
    return choose_rig(meta.rig_id, stored, frame, state.embedder.uses_calibration)


def _sensors(state: ServiceState, has_image: bool, has_points: bool) -> list[str]:
    """The sensors the model reads from what was sent; 422 when it cannot answer without the missing one."""
    if not (has_image or has_points):
        raise Problem(422, "missing-sensor", "send an image part, a points part or both")
    try:
        return list(state.embedder.sensors_used(has_image, has_points))
    except ValueError as err:
        raise Problem(422, "sensor-required", str(err)) from err


def _finite(descriptor: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(descriptor)):
        raise Problem(422, "model-output", "the model gave a non-finite descriptor for this frame")
    return descriptor


def _check_dim(state: ServiceState, descriptors: np.ndarray) -> None:
    dim = state.embedder.descriptor_dim
    if descriptors.shape[1] != dim:
        raise Problem(
            422,
            "descriptor-dimension",
            f"descriptor has {descriptors.shape[1]} values; this model uses {dim}",
        )


async def search(
    state: ServiceState, descriptors: np.ndarray, ks: list[int], sections: list[str | None]
) -> list[list[QueryHit]]:
    """Search the index (grouped by section filter, one store call) and join the hits' metadata."""

    def run() -> list[list[QueryHit]]:
        started = time.perf_counter()
        hits: list[list[Hit]] = [[] for _ in ks]
        for section in dict.fromkeys(sections):
            rows = [i for i, s in enumerate(sections) if s == section]
            found = state.store.search(descriptors[rows], max(ks[i] for i in rows), section=section)
            for i, row_hits in zip(rows, found, strict=True):
                hits[i] = list(row_hits)[: ks[i]]
        records = state.store.get_many([h.place_id for row in hits for h in row])
        state.metrics.search_seconds.observe(time.perf_counter() - started)
        out = []
        for row in hits:
            ranked = []
            for hit in row:
                record = records.get(hit.place_id)
                if record is None:  # deleted between search and lookup
                    continue
                ranked.append(
                    QueryHit(
                        rank=len(ranked) + 1,
                        place_id=hit.place_id,
                        section=record.section,
                        x=record.x,
                        y=record.y,
                        z=record.z,
                        distance=float(hit.distance),
                    )
                )
            out.append(ranked)
        return out

    return await state.in_store(run)


def _timings(started: float, decoded: float, embedded: float, done: float) -> dict[str, float]:
    """Per-stage server time of a query (ms), as returned in ``timing_ms``."""
    return {
        "decode": _ms(decoded - started),
        "descriptor": _ms(embedded - decoded),
        "search": _ms(done - embedded),
        "total": _ms(done - started),
    }


@router.post(
    "/v1/query",
    response_model=QueryResponse,
    summary="the top-k enrolled places nearest to a query frame",
    dependencies=[Depends(require_reader)],
    responses=READ_ERRORS,
)
async def query(
    image: Annotated[UploadFile | None, ImageFile] = None,
    points: Annotated[UploadFile | None, PointsFile] = None,
    meta: Annotated[
        str | None, Form(description="QueryMeta as JSON text", examples=[QUERY_META_EXAMPLE])
    ] = None,
    state: ServiceState = Depends(ready_service),
) -> QueryResponse:
    started = time.perf_counter()
    parsed = parse_meta(meta, QueryMeta)
    sensors = _sensors(state, image is not None, points is not None)
    frame = await read_frame(image, points, state.limits, state.cpu_pool)
    rig = await _rig(state, parsed, frame)
    decoded = time.perf_counter()
    descriptor = _finite(await state.inference.embed(frame.image, frame.points, rig.calib))
    embedded = time.perf_counter()
    [results] = await search(state, descriptor[None, :], [parsed.k], [parsed.section])
    done = time.perf_counter()
    return QueryResponse(
        results=results,
        lfm=rig.lfm,
        rig_id=rig.rig_id,
        sensors=sensors,
        timing_ms=_timings(started, decoded, embedded, done),
    )


@router.post(
    "/v1/query/batch",
    response_model=BatchQueryResponse,
    summary="query up to 64 frames at once (one forward pass when they fit a micro-batch)",
    dependencies=[Depends(require_reader)],
    responses=READ_ERRORS,
)
async def query_batch(
    image: Annotated[list[UploadFile] | None, ImageFile] = None,
    points: Annotated[list[UploadFile] | None, PointsFile] = None,
    meta: Annotated[list[str] | None, Form(description="one QueryMeta JSON per frame, in order")] = None,
    state: ServiceState = Depends(ready_service),
) -> BatchQueryResponse:
    """Every frame of a batch is sent the same way: an image and points each, or images only, or points only
    (any other mix has unequal part counts: 422 batch-mismatch)."""
    started = time.perf_counter()
    meta = meta_parts(meta, state.settings.max_batch)  # one part per frame, or one JSON array
    sensors = _sensors(state, image is not None, points is not None)
    n_image, n_points = len(image or []), len(points or [])
    frames_sent = n_image if image is not None else n_points
    check_batch_counts(
        state,
        frames_sent,
        n_points if points is not None else frames_sent,
        None if meta is None else len(meta),
    )
    texts = meta if meta is not None else [None] * frames_sent
    metas = [parse_meta(text, QueryMeta, what=f"frame {i}: meta") for i, text in enumerate(texts)]
    frames = await read_frames(image, points, state.limits, state.cpu_pool)
    rigs = []
    for i, (m, f) in enumerate(zip(metas, frames, strict=True)):
        try:
            rigs.append(await _rig(state, m, f))
        except Problem as problem:
            problem.detail = f"frame {i}: {problem.detail}"
            raise
    decoded = time.perf_counter()
    descriptors = await state.inference.embed_many(
        [(f.image, f.points, r.calib) for f, r in zip(frames, rigs, strict=True)]
    )
    embedded = time.perf_counter()
    results = await search(
        state, np.stack([_finite(d) for d in descriptors]), [m.k for m in metas], [m.section for m in metas]
    )
    done = time.perf_counter()
    return BatchQueryResponse(
        queries=[
            BatchQueryItem(results=r, lfm=rig.lfm, rig_id=rig.rig_id)
            for r, rig in zip(results, rigs, strict=True)
        ],
        sensors=sensors,
        timing_ms=_timings(started, decoded, embedded, done),
    )


@router.post(
    "/v1/query/descriptor",
    response_model=QueryResponse,
    summary="the top-k places nearest to a descriptor computed on board",
    dependencies=[Depends(require_reader)],
    responses=READ_ERRORS,
)
async def query_descriptor(
    body: DescriptorQuery, state: ServiceState = Depends(ready_service)
) -> QueryResponse:
    started = time.perf_counter()
    with np.errstate(over="ignore"):
        descriptor = np.asarray(body.descriptor, dtype=np.float32)[None, :]
    _check_dim(state, descriptor)
    if not np.isfinite(descriptor).all():
        raise Problem(422, "invalid-descriptor", "descriptor values must fit in float32 (|v| < 3.4e38)")
    [results] = await search(state, descriptor, [body.k], [body.section])
    done = time.perf_counter()
    return QueryResponse(
        results=results,
        lfm=False,
        rig_id=None,
        timing_ms={"search": _ms(done - started), "total": _ms(done - started)},
    )


@router.post(
    "/v1/descriptors",
    response_model=DescriptorResponse,
    summary="the descriptor of a frame (nothing is stored)",
    dependencies=[Depends(require_reader)],
    responses=READ_ERRORS,
)
async def descriptors(
    image: Annotated[UploadFile | None, ImageFile] = None,
    points: Annotated[UploadFile | None, PointsFile] = None,
    meta: Annotated[
        str | None, Form(description='optional {"rig_id": ...}', examples=['{"rig_id": "default"}'])
    ] = None,
    state: ServiceState = Depends(ready_service),
) -> DescriptorResponse:
    parsed = parse_meta(meta, QueryMeta)
    sensors = _sensors(state, image is not None, points is not None)
    frame = await read_frame(image, points, state.limits, state.cpu_pool)
    rig = await _rig(state, parsed, frame)
    descriptor = _finite(await state.inference.embed(frame.image, frame.points, rig.calib))
    return DescriptorResponse(
        descriptor=[float(v) for v in descriptor],
        dim=int(descriptor.shape[0]),
        lfm=rig.lfm,
        rig_id=rig.rig_id,
        sensors=sensors,
        checkpoint_sha256=state.embedder.checkpoint_sha256,
    )
