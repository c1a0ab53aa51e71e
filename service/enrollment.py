"""Enrolling decoded frames: ids, rigs, idempotency, one batched forward pass, one atomic add.

Used by POST /v1/places, POST /v1/places/batch and the demo map. Every check that can refuse the
request (bad rig, duplicate id, conflicting frame) runs before the model and before any write, so a
refused request changes nothing.
"""

from __future__ import annotations

import asyncio
import hashlib
from dataclasses import dataclass

import numpy as np

from index.types import ConflictError, PlaceRecord
from service.decode import DecodedFrame
from service.frames import RigChoice, choose_rig
from service.problems import Problem
from service.routes.schemas import EnrollMeta
from service.state import ServiceState
from service.thumbnails import save_thumbnails


@dataclass
class EnrollInput:
    frame: DecodedFrame
    meta: EnrollMeta


@dataclass
class EnrollResult:
    record: PlaceRecord
    status: str  # created | unchanged | replaced
    lfm: bool


def derived_place_id(frame_sha256: str, section: str) -> str:
    """A deterministic id for an id-less enrollment, so a retried upload stays idempotent."""
    return "p-" + hashlib.sha256(f"{section}\0{frame_sha256}".encode()).hexdigest()[:24]


async def enroll(state: ServiceState, inputs: list[EnrollInput], replace: bool = False) -> list[EnrollResult]:
    place_ids = [
        item.meta.place_id or derived_place_id(item.frame.frame_sha256, item.meta.section) for item in inputs
    ]
    seen: dict[str, int] = {}
    for i, place_id in enumerate(place_ids):
        if place_id in seen:
            raise Problem(
                422, "duplicate-place-id", f"frames {seen[place_id]} and {i} both enroll place {place_id}"
            )
        seen[place_id] = i

    choices: list[RigChoice] = []
    for i, item in enumerate(inputs):
        try:
            stored = await state.rig(item.meta.rig_id)
            choices.append(choose_rig(item.meta.rig_id, stored, item.frame, state.embedder.uses_calibration))
        except Problem as problem:
            if len(inputs) > 1:
                problem.detail = f"frame {i}: {problem.detail}"
            raise

    found = await state.in_store(state.store.get_many, place_ids)
    existing = [found.get(pid) for pid in place_ids]
    results: list[EnrollResult | None] = [None] * len(inputs)
    for i, (place_id, item, old) in enumerate(zip(place_ids, inputs, existing, strict=True)):
        if old is None:
            continue
        if old.frame_sha256 == item.frame.frame_sha256 and not replace:
            results[i] = EnrollResult(old, "unchanged", choices[i].lfm)
        elif old.frame_sha256 != item.frame.frame_sha256 and not replace:
            raise ConflictError(
                f"place {place_id} is already enrolled with a different frame; "
                "re-send with ?replace=true to replace it, or use another place_id"
            )

    pending = [i for i, result in enumerate(results) if result is None]
    if pending:
        descriptors = await state.inference.embed_many(
            [(inputs[i].frame.image, inputs[i].frame.points, choices[i].calib) for i in pending],
            is_map=True,
        )
        for i, descriptor in zip(pending, descriptors, strict=True):
            if not np.all(np.isfinite(descriptor)):
                raise Problem(
                    422, "model-output", f"frame {i}: the model gave a non-finite descriptor for it"
                )
        records = [
            _record(place_ids[i], inputs[i], choices[i], descriptor)
            for i, descriptor in zip(pending, descriptors, strict=True)
        ]
        try:
            outcomes = await state.in_store(
                state.store.add, records, replace, checkpoint_sha256=state.embedder.checkpoint_sha256
            )
        except ValueError as err:  # a record the store refuses is a request problem, never a 5xx
            raise Problem(422, "invalid-place", str(err)) from err
        for i, outcome in zip(pending, outcomes, strict=True):
            results[i] = EnrollResult(outcome.place, outcome.status, choices[i].lfm)
        await state.refresh_places()
    done = [result for result in results if result is not None]
    await store_thumbnails(state, [(r.record, item.frame) for r, item in zip(done, inputs, strict=True)])
    return done


async def store_thumbnails(state: ServiceState, enrolled: list[tuple[PlaceRecord, DecodedFrame]]) -> None:
    """Keep a preview of each enrolled place (also of an unchanged one, in case it was enrolled while
    thumbnails were off); encoded on the CPU pool, written on the store thread."""
    if state.thumbnails is None or not enrolled:
        return
    loop = asyncio.get_running_loop()
    rows = [(rec.place_id, rec.section, rec.frame_sha256, frame.image) for rec, frame in enrolled]
    await loop.run_in_executor(state.cpu_pool, save_thumbnails, state.thumbnails, rows)


def _record(place_id: str, item: EnrollInput, choice: RigChoice, descriptor) -> PlaceRecord:
    meta = item.meta
    return PlaceRecord(
        place_id=place_id,
        section=meta.section,
        x=meta.x,
        y=meta.y,
        z=meta.z,
        yaw=meta.yaw,
        descriptor=descriptor,
        frame_sha256=item.frame.frame_sha256,
        rig_id=meta.rig_id,
        timestamp=meta.timestamp,
        tags=dict(meta.tags),
    )
