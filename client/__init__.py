"""A small httpx client of API v1, used by the evaluation harness, the benchmark and the tests.

Frames can be given as encoded bytes (PNG/JPEG image, points file bytes), as file paths, or as
arrays (H×W×3 uint8 RGB image, N×4 or N×3 float points), which are encoded here. Every non-2xx
answer raises :class:`APIError` carrying the problem+json fields.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ImageInput = bytes | str | Path | np.ndarray
PointsInput = bytes | str | Path | np.ndarray


class APIError(Exception):
    """A non-2xx answer; ``status``, ``title``, ``detail``, ``problem`` (the whole problem body)."""

    def __init__(self, status: int, title: str, detail: str, problem: dict[str, Any] | None = None) -> None:
        super().__init__(f"HTTP {status} {title}: {detail}")
        self.status = status
        self.title = title
        self.detail = detail
        self.problem = problem or {}


@dataclass(frozen=True)
class FramePayload:
    """One frame ready to upload: file name + bytes of the image and the points (a query may leave one
    out: None, a camera-only or LiDAR-only query where the model answers one)."""

    image_name: str | None
    image: bytes | None
    points_name: str | None
    points: bytes | None


def encode_image(image: ImageInput) -> tuple[str, bytes]:
    if isinstance(image, (str, Path)):
        path = Path(image)
        return path.name, path.read_bytes()
    if isinstance(image, np.ndarray):
        import cv2

        array = np.ascontiguousarray(image[..., ::-1]) if image.ndim == 3 else image  # RGB -> BGR
        ok, buffer = cv2.imencode(".png", array)
        if not ok:
            raise ValueError("could not PNG-encode the image array")
        return "image.png", buffer.tobytes()
    return "image.png" if bytes(image[:4]) == b"\x89PNG" else "image.jpg", bytes(image)


def encode_points(points: PointsInput) -> tuple[str, bytes]:
    if isinstance(points, (str, Path)):
        path = Path(points)
        return path.name, path.read_bytes()
    if isinstance(points, np.ndarray):
        array = np.asarray(points, dtype=np.float32)
        if array.ndim != 2 or array.shape[1] not in (3, 4):
            raise ValueError(f"points must be N×3 or N×4, got shape {array.shape}")
        if array.shape[1] == 3:
            array = np.concatenate([array, np.zeros((len(array), 1), np.float32)], axis=1)
        return "points.bin", np.ascontiguousarray(array).tobytes()
    return "points.bin", bytes(points)


def frame_payload(image: ImageInput | None, points: PointsInput | None) -> FramePayload:
    if image is None and points is None:
        raise ValueError("a frame needs an image, points or both")
    image_name, image_bytes = encode_image(image) if image is not None else (None, None)
    points_name, points_bytes = encode_points(points) if points is not None else (None, None)
    return FramePayload(image_name, image_bytes, points_name, points_bytes)


def _as_payload(frame: FramePayload | tuple[ImageInput | None, PointsInput | None]) -> FramePayload:
    return frame if isinstance(frame, FramePayload) else frame_payload(*frame)


def _image_content_type(name: str) -> str:
    return "image/png" if name.lower().endswith(".png") else "image/jpeg"


def _files(frames: Sequence[FramePayload], metas: Sequence[dict | None]) -> list[tuple[str, tuple]]:
    parts: list[tuple[str, tuple]] = []
    for frame, meta in zip(frames, metas, strict=True):
        if frame.image is not None and frame.image_name is not None:
            parts.append(("image", (frame.image_name, frame.image, _image_content_type(frame.image_name))))
        if frame.points is not None:
            parts.append(("points", (frame.points_name, frame.points, "application/octet-stream")))
        if meta is not None:
            parts.append(("meta", (None, json.dumps(meta).encode(), "application/json")))
    return parts


class _ClientBase:
    """What the sync and the async client share: the httpx client of ``base_url`` with the token."""

    _http_class: type = httpx.Client

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        timeout: float = 60.0,
        transport: httpx.BaseTransport | httpx.AsyncBaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = self._http_class(
            base_url=base_url.rstrip("/"), headers=headers, timeout=timeout, transport=transport
        )


class PRFusionClient(_ClientBase):
    """Synchronous client; reuse one instance (it keeps a connection pool). Close it or use ``with``."""

    http: httpx.Client

    def __enter__(self) -> PRFusionClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    # -- plumbing ---------------------------------------------------------------------------------

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self.http.request(method, path, **kwargs)
        if response.status_code >= 400:
            raise _error(response)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> dict[str, Any]:
        return self._request(method, path, **kwargs).json()

    # -- health -----------------------------------------------------------------------------------

    def healthz(self) -> dict[str, Any]:
        return self._json("GET", "/healthz")

    def readyz(self) -> dict[str, Any]:
        return self._json("GET", "/readyz")

    def wait_ready(self, timeout: float = 120.0, interval: float = 0.2) -> dict[str, Any]:
        """Poll /readyz until 200; raises TimeoutError with the last problem detail otherwise, and
        RuntimeError at once if the server says its model or index failed to load."""
        deadline = time.monotonic() + timeout
        last = "no answer"
        while time.monotonic() < deadline:
            try:
                return self.readyz()
            except APIError as err:
                if str(err.problem.get("type", "")).endswith("load-failed"):
                    raise RuntimeError(f"service at {self.http.base_url} cannot start: {err.detail}") from err
                last = err.detail
            except httpx.TransportError as err:
                last = f"{type(err).__name__}: {err}"
            time.sleep(interval)
        raise TimeoutError(f"service at {self.http.base_url} not ready after {timeout:.0f} s: {last}")

    def info(self) -> dict[str, Any]:
        return self._json("GET", "/v1/info")

    # -- enrollment -------------------------------------------------------------------------------

    def enroll(
        self, image: ImageInput, points: PointsInput, meta: dict[str, Any], replace: bool = False
    ) -> dict[str, Any]:
        """Enroll one frame; the answer carries ``place_id``, ``section``, ``seq`` and ``status``."""
        frame = frame_payload(image, points)
        return self._json("POST", "/v1/places", params=_replace(replace), files=_files([frame], [meta]))

    def enroll_batch(
        self,
        frames: Sequence[FramePayload | tuple[ImageInput, PointsInput]],
        metas: Sequence[dict[str, Any]],
        replace: bool = False,
    ) -> dict[str, Any]:
        return self._json("POST", "/v1/places/batch", **_enroll_batch_request(frames, metas, replace))

    def place(self, place_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/places/{place_id}")

    def places(
        self, section: str | None = None, limit: int = 100, after: str | None = None
    ) -> dict[str, Any]:
        params = {
            k: v for k, v in {"section": section, "limit": limit, "after": after}.items() if v is not None
        }
        return self._json("GET", "/v1/places", params=params)

    def iter_places(self, section: str | None = None, page_size: int = 500) -> Iterator[dict[str, Any]]:
        after = None
        while True:
            page = self.places(section=section, limit=page_size, after=after)
            yield from page["places"]
            after = page.get("next")
            if not after:
                return

    def delete_place(self, place_id: str) -> None:
        self._request("DELETE", f"/v1/places/{place_id}")

    def sections(self) -> list[dict[str, Any]]:
        return self._json("GET", "/v1/sections")["sections"]

    def delete_section(self, section: str) -> None:
        self._request("DELETE", f"/v1/sections/{section}")

    # -- rigs -------------------------------------------------------------------------------------

    def put_rig(self, rig_id: str, calib: dict[str, Any]) -> dict[str, Any]:
        """Register or update a rig (``Calibration.to_dict()`` form)."""
        return self._json("PUT", f"/v1/rigs/{rig_id}", json=calib)

    def rig(self, rig_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/rigs/{rig_id}")

    # -- queries ----------------------------------------------------------------------------------

    def query(
        self,
        image: ImageInput | None,
        points: PointsInput | None,
        k: int = 5,
        section: str | None = None,
        rig_id: str | None = None,
    ) -> dict[str, Any]:
        return self._json("POST", "/v1/query", files=_query_files([(image, points)], k, section, rig_id))

    def query_batch(
        self,
        frames: Sequence[FramePayload | tuple[ImageInput | None, PointsInput | None]],
        k: int = 5,
        section: str | None = None,
        rig_id: str | None = None,
    ) -> list[dict[str, Any]]:
        answer = self._json("POST", "/v1/query/batch", files=_query_files(frames, k, section, rig_id))
        return answer["queries"]

    def query_descriptor(
        self, descriptor: Sequence[float] | np.ndarray, k: int = 5, section: str | None = None
    ) -> dict[str, Any]:
        return self._json("POST", "/v1/query/descriptor", **descriptor_request(descriptor, k, section))

    def query_on_board(
        self,
        extractor: Any,
        image: np.ndarray,
        points: np.ndarray,
        k: int = 5,
        section: str | None = None,
    ) -> dict[str, Any]:
        """Query by a descriptor computed here with ``extractor`` (an ``onboard.Extractor``): the request
        carries the descriptor (~4 kB of JSON for 384 floats) instead of the frame (~630 kB)."""
        return self.query_descriptor(extractor.descriptor(image, points), k, section)

    def descriptor(
        self, image: ImageInput | None, points: PointsInput | None, rig_id: str | None = None
    ) -> np.ndarray:
        """The descriptor of a frame; ``image`` or ``points`` None for a one-sensor frame."""
        meta = {"rig_id": rig_id} if rig_id else {}
        answer = self._json("POST", "/v1/descriptors", files=_files([frame_payload(image, points)], [meta]))
        return np.asarray(answer["descriptor"], dtype=np.float32)

    descriptors = descriptor  # the route's name


def descriptor_request(
    descriptor: Sequence[float] | np.ndarray, k: int, section: str | None
) -> dict[str, Any]:
    """The /v1/query/descriptor request (httpx keyword arguments). Each float32 is written as its
    shortest decimal that reads back as the same float32 (numpy's repr), not as a 17-digit double:
    about half the bytes, the same values on the server."""
    values = np.asarray(descriptor, dtype=np.float32).ravel()
    text = ", ".join(str(v) for v in values)
    body = f'{{"descriptor": [{text}], "k": {int(k)}'
    if section is not None:
        body += f', "section": {json.dumps(section)}'
    return {"content": (body + "}").encode(), "headers": {"Content-Type": "application/json"}}


def _replace(replace: bool) -> dict[str, str]:
    return {"replace": "true"} if replace else {}


# Request builders shared by the sync and the async client, so the two cannot drift apart.
def _enroll_batch_request(
    frames: Sequence[FramePayload | tuple[ImageInput, PointsInput]],
    metas: Sequence[dict[str, Any]],
    replace: bool,
) -> dict[str, Any]:
    return {"params": _replace(replace), "files": _files([_as_payload(f) for f in frames], metas)}


def _query_files(
    frames: Sequence[FramePayload | tuple[ImageInput, PointsInput]],
    k: int,
    section: str | None,
    rig_id: str | None,
) -> list[tuple[str, tuple]]:
    payloads = [_as_payload(f) for f in frames]
    return _files(payloads, [_query_meta(k, section, rig_id)] * len(payloads))


def _query_meta(k: int, section: str | None, rig_id: str | None) -> dict[str, Any]:
    meta: dict[str, Any] = {"k": k}
    if section is not None:
        meta["section"] = section
    if rig_id is not None:
        meta["rig_id"] = rig_id
    return meta


def _error(response: httpx.Response) -> APIError:
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        return APIError(
            response.status_code,
            str(body.get("title", response.reason_phrase)),
            str(body.get("detail", "")),
            body,
        )
    return APIError(response.status_code, response.reason_phrase, response.text[:500])


class AsyncPRFusionClient(_ClientBase):
    """The query-side subset of :class:`PRFusionClient` for asyncio callers (many queries in flight)."""

    _http_class = httpx.AsyncClient
    http: httpx.AsyncClient

    async def __aenter__(self) -> AsyncPRFusionClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self.http.aclose()

    async def _json(self, method: str, path: str, **kwargs: Any) -> dict[str, Any]:
        response = await self.http.request(method, path, **kwargs)
        if response.status_code >= 400:
            raise _error(response)
        return response.json()

    async def info(self) -> dict[str, Any]:
        return await self._json("GET", "/v1/info")

    async def enroll_batch(
        self,
        frames: Sequence[FramePayload | tuple[ImageInput, PointsInput]],
        metas: Sequence[dict[str, Any]],
        replace: bool = False,
    ) -> dict[str, Any]:
        return await self._json("POST", "/v1/places/batch", **_enroll_batch_request(frames, metas, replace))

    async def query(
        self,
        image: ImageInput | None,
        points: PointsInput | None,
        k: int = 5,
        section: str | None = None,
        rig_id: str | None = None,
    ) -> dict[str, Any]:
        return await self._json(
            "POST", "/v1/query", files=_query_files([(image, points)], k, section, rig_id)
        )

    async def query_batch(
        self,
        frames: Sequence[FramePayload | tuple[ImageInput | None, PointsInput | None]],
        k: int = 5,
        section: str | None = None,
        rig_id: str | None = None,
    ) -> list[dict[str, Any]]:
        answer = await self._json("POST", "/v1/query/batch", files=_query_files(frames, k, section, rig_id))
        return answer["queries"]

    async def query_descriptor(
        self, descriptor: Sequence[float] | np.ndarray, k: int = 5, section: str | None = None
    ) -> dict[str, Any]:
        return await self._json("POST", "/v1/query/descriptor", **descriptor_request(descriptor, k, section))
