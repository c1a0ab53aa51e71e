"""Request and response models of API v1 (docs/ARCHITECTURE.md), with the examples shown in /docs."""

from __future__ import annotations

import math
import re
import unicodedata
from datetime import datetime
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

ID_PATTERN = r"^[A-Za-z0-9._-]{1,128}$"
REFUSED_CATEGORIES = ("Cc", "Cf", "Zl", "Zp")  # controls, format (bidi overrides, zero-width), separators


def _refused_ranges() -> str:
    """A regex character class body of every code point in REFUSED_CATEGORIES, as literal characters
    (no ``\\u``/``\\p`` escapes: Python's re, pydantic's Rust regex and OpenAPI clients read them alike)."""
    ranges: list[tuple[int, int]] = []
    # Planes 0, 1 and 14 hold every such code point (2-13 are CJK or unassigned, 15-16 private use).
    for code in (*range(0x20000), *range(0xE0000, 0xF0000)):
        if 0xD800 <= code <= 0xDFFF or unicodedata.category(chr(code)) not in REFUSED_CATEGORIES:
            continue
        if ranges and ranges[-1][1] == code - 1:
            ranges[-1] = (ranges[-1][0], code)
        else:
            ranges.append((code, code))
    return "".join(chr(a) if a == b else f"{chr(a)}-{chr(b)}" for a, b in ranges)


# Any name that can sit in a URL path segment and shows as what it is: no '/', no control, format
# (U+202E, U+200B, ...) or line/paragraph separator characters.
SECTION_PATTERN = f"^[^/{_refused_ranges()}]{{1,128}}$"
MAX_TAGS = 32
TagKey = Annotated[str, Field(min_length=1, max_length=64)]
TagValue = Annotated[str, Field(max_length=256)]
# RFC 3339 date-time (what OpenAPI's format "date-time" means); datetime.fromisoformat takes the rest.
RFC3339 = re.compile(r"^\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}:\d{2}(\.\d+)?([Zz]|[+-]\d{2}:\d{2})$")
FLOAT32_MAX = float(np.finfo(np.float32).max)
DescriptorValue = Annotated[float, Field(ge=-FLOAT32_MAX, le=FLOAT32_MAX)]


def _json_integer(value: object) -> object:
    """JSON Schema's integer: 5 and 5.0, not true, "5" or 5.5 (strict mode alone refuses 5.0)."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


JsonInt = Annotated[int, BeforeValidator(_json_integer)]


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number")
    return value


class EnrollMeta(BaseModel):
    """``meta`` of an enrollment: where the frame was taken and which map section it belongs to.

    Unknown keys are ignored (clients may send extra bookkeeping), the listed ones are validated."""

    model_config = ConfigDict(extra="ignore")

    place_id: str | None = Field(None, pattern=ID_PATTERN, examples=["db-000042"])
    section: str = Field(pattern=SECTION_PATTERN, examples=["town7-database"])
    x: float = Field(examples=[12.5])
    y: float = Field(examples=[-40.25])
    z: float = 0.0
    yaw: float = 0.0
    rig_id: str | None = Field(None, pattern=ID_PATTERN, examples=["synthtown"])
    timestamp: str | None = Field(
        None, max_length=64, json_schema_extra={"format": "date-time"}, examples=["2026-12-14T08:30:00Z"]
    )
    tags: dict[TagKey, TagValue] = Field(
        default_factory=dict, max_length=MAX_TAGS, examples=[{"run": "database"}]
    )

    _finite_numbers = field_validator("x", "y", "z", "yaw")(_finite)

    @field_validator("timestamp")
    @classmethod
    def _iso8601(cls, value: str | None) -> str | None:
        if value is not None and not RFC3339.match(value):
            try:
                datetime.fromisoformat(value)
            except ValueError as err:
                raise ValueError("must be an ISO 8601 date-time, e.g. 2026-12-14T08:30:00Z") from err
        return value


class QueryMeta(BaseModel):
    """``meta`` of a query: how many places to return, an optional section filter and rig."""

    model_config = ConfigDict(extra="ignore")

    k: JsonInt = Field(5, ge=1, le=100)
    section: str | None = Field(None, pattern=SECTION_PATTERN)
    rig_id: str | None = Field(None, pattern=ID_PATTERN)


class EnrolledPlace(BaseModel):
    place_id: str = Field(examples=["db-000042"])
    section: str = Field(examples=["town7-database"])
    seq: int = Field(examples=[42])
    status: str = Field(examples=["created"], description="created, unchanged or replaced")
    lfm: bool = Field(examples=[True], description="whether the rig's calibration was used (PRFusion++)")


class EnrollBatchResponse(BaseModel):
    places: list[EnrolledPlace]


class PlaceMetadata(BaseModel):
    place_id: str = Field(examples=["db-000042"])
    section: str = Field(examples=["town7-database"])
    x: float
    y: float
    z: float
    yaw: float
    rig_id: str | None
    timestamp: str | None
    tags: dict[str, str]
    seq: int
    created_at: float
    frame_sha256: str


class PlacePage(BaseModel):
    places: list[PlaceMetadata]
    next: str | None = Field(None, description="pass as ?after= for the next page; null on the last page")


class SectionCount(BaseModel):
    section: str
    places: int


class SectionList(BaseModel):
    sections: list[SectionCount]


class QueryHit(BaseModel):
    rank: int = Field(examples=[1])
    place_id: str = Field(examples=["db-000042"])
    section: str = Field(examples=["town7-database"])
    x: float
    y: float
    z: float
    distance: float = Field(examples=[0.41], description="L2 distance between descriptors, ascending")


class QueryResponse(BaseModel):
    results: list[QueryHit]
    lfm: bool = Field(description="True when the rig calibration fed the model's local fusion (PRFusion++)")
    rig_id: str | None = Field(None, description="the rig whose calibration was used")
    sensors: list[str] | None = Field(
        None,
        examples=[["camera", "lidar"]],
        description="the sensors the descriptor was computed from (camera, lidar); null: a descriptor query",
    )
    timing_ms: dict[str, float] = Field(
        examples=[{"decode": 3.1, "descriptor": 38.0, "search": 0.4, "total": 42.0}]
    )


class BatchQueryItem(BaseModel):
    results: list[QueryHit]
    lfm: bool
    rig_id: str | None = None


class BatchQueryResponse(BaseModel):
    queries: list[BatchQueryItem]
    sensors: list[str] = Field(examples=[["camera", "lidar"]], description="the sensors of every frame")
    timing_ms: dict[str, float]


class DescriptorQuery(BaseModel):
    """``descriptor`` has exactly the model's ``descriptor_dim`` values (the OpenAPI document of a
    loaded server says how many)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    descriptor: list[DescriptorValue] = Field(min_length=1, max_length=65536, examples=[[0.01, -0.2, 0.05]])
    k: JsonInt = Field(5, ge=1, le=100)
    section: str | None = Field(None, pattern=SECTION_PATTERN)

    @field_validator("descriptor")
    @classmethod
    def _all_finite(cls, value: list[float]) -> list[float]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError("descriptor values must be finite")
        return value


class DescriptorResponse(BaseModel):
    descriptor: list[float]
    dim: int
    lfm: bool
    rig_id: str | None = None
    sensors: list[str] = Field(examples=[["camera", "lidar"]], description="the sensors it comes from")
    checkpoint_sha256: str


class IntrinsicsIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    fx: float = Field(gt=0, examples=[159.5])
    fy: float = Field(gt=0, examples=[159.5])
    cx: float = Field(examples=[159.5])
    cy: float = Field(examples=[119.5])
    width: JsonInt = Field(ge=1, le=65536, examples=[320])
    height: JsonInt = Field(ge=1, le=65536, examples=[240])

    _finite_numbers = field_validator("fx", "fy", "cx", "cy")(_finite)


class RigIn(BaseModel):
    """A camera + LiDAR rig: intrinsics and the 4×4 LiDAR → camera transform (row-major)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    intrinsics: IntrinsicsIn
    T_cam_lidar: list[Annotated[list[float], Field(min_length=4, max_length=4)]] = Field(
        min_length=4,
        max_length=4,
        examples=[[[0, -1, 0, 0], [0, 0, -1, -0.2], [1, 0, 0, -0.3], [0, 0, 0, 1]]],
    )

    @field_validator("T_cam_lidar")
    @classmethod
    def _finite_matrix(cls, value: list[list[float]]) -> list[list[float]]:
        if not all(math.isfinite(v) for row in value for v in row):
            raise ValueError("T_cam_lidar values must be finite numbers")
        return value


class RigOut(RigIn):
    rig_id: str


class InfoResponse(BaseModel):
    model: str = Field(examples=["prfusion++"])
    descriptor_dim: int = Field(examples=[384])
    checkpoint_sha256: str
    uses_calibration: bool
    precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="forward-pass arithmetic (PRFUSION_PRECISION); bf16 descriptors differ from fp32 ~1e-3",
    )
    runtime: Literal["torch", "onnxruntime"] = Field(
        "torch",
        description="what computes query descriptors (PRFUSION_ONNX_DIR: onnxruntime for queries with both "
        "sensors, torch for the rest)",
    )
    sensor_sets: list[list[str]] = Field(
        examples=[[["camera", "lidar"], ["camera"], ["lidar"]]],
        description="the sensor sets a query may come from (the others answer 422 sensor-required)",
    )
    index_backend: str | None = Field(examples=["faiss"])
    index_type: str | None = Field(examples=["flat"])
    places: int
    index: dict = Field(description="the store's full info()")
    limits: dict[str, int]
    thumbnails: dict = Field(
        default_factory=dict,
        examples=[{"enabled": True, "count": 240, "jpeg_bytes": 1_310_720, "file_bytes": 1_404_928}],
        description="place thumbnails (GET /v1/places/{id}/thumbnail): on or off, how many, their bytes",
    )
    storage_bytes: dict[str, int] = Field(
        default_factory=dict,
        examples=[{"places": 4_096, "thumbnails": 8_192, "snapshot": 2_048, "other": 0, "total": 14_336}],
        description="bytes on disk in the data directory, by part; thumbnails included",
    )
