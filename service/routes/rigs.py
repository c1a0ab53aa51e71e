"""Rig registry: camera intrinsics + LiDAR → camera extrinsics that PRFusion++ queries refer to."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Path, Response

from sensordata.geometry import Calibration
from service.jsonbody import OffLoopJSONRoute
from service.problems import Problem, problem_responses
from service.routes.deps import not_found, ready_service, require_operator, require_reader
from service.routes.schemas import ID_PATTERN, RigIn, RigOut
from service.state import ServiceState

router = APIRouter(tags=["rigs"], route_class=OffLoopJSONRoute)  # JSON bodies parsed off the loop
RigId = Path(pattern=ID_PATTERN, description="rig name; 'default' is the PRFUSION_RIG file unless replaced")


@router.put(
    "/v1/rigs/{rig_id}",
    response_model=RigOut,
    status_code=200,
    summary="register (201) or update (200) a rig",
    dependencies=[Depends(require_operator)],
    responses={201: {"model": RigOut, "description": "Created"}, **problem_responses(401, 403, 422, 503)},
)
async def put_rig(
    body: RigIn, response: Response, rig_id: str = RigId, state: ServiceState = Depends(ready_service)
) -> RigOut:
    try:
        calib = Calibration.from_dict(body.model_dump())
    except (ValueError, KeyError, TypeError) as err:
        raise Problem(422, "invalid-rig", f"rig {rig_id}: {err}") from err
    stored = calib.to_dict()
    created = await state.in_store(state.store.put_rig, rig_id, stored)
    state.rigs[rig_id] = stored
    response.status_code = 201 if created else 200
    return RigOut(rig_id=rig_id, **stored)


@router.get(
    "/v1/rigs/{rig_id}",
    response_model=RigOut,
    summary="a registered rig",
    dependencies=[Depends(require_reader)],
    responses=problem_responses(401, 403, 404, 422, 503),
)
async def get_rig(rig_id: str = RigId, state: ServiceState = Depends(ready_service)) -> RigOut:
    stored = await state.rig(rig_id)
    if stored is None:
        raise not_found(f"rig {rig_id!r} is not registered")
    return RigOut(rig_id=rig_id, **stored)
