"""Each bad input of issue 5 item 6 is a 4xx problem+json with an actionable detail, and stores nothing."""

from __future__ import annotations

import io
import json
import socket
import struct
import time

import cv2
import numpy as np
import pytest

from tests.helpers.frames import encoded_frame
from tests.helpers.service import auth, place_count

GOOD_IMAGE, GOOD_POINTS = encoded_frame(900)
GOOD_META = {"place_id": "bad-1", "section": "bad", "x": 0.0, "y": 0.0}


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=True)
    return buffer.getvalue()


def _npy_header(shape: tuple[int, ...]) -> bytes:
    """Only the header of a float32 .npy of ``shape``: the count must be refused before any data."""
    buffer = io.BytesIO()
    header = {"descr": "<f4", "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(buffer, header)
    return buffer.getvalue() + b"\x00" * 64


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose IHDR claims a size: the server must refuse it before decoding."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + b"\x00\x00\x00\x00" + b"\x00" * 64


def _points(n: int, cols: int = 4, dtype=np.float32) -> np.ndarray:
    return np.random.default_rng(n).normal(size=(n, cols)).astype(dtype) * 10


NAN_CLOUD = _points(3000)
NAN_CLOUD[60:] = np.nan  # 60 finite rows left: below the 64 minimum
OBJECT_ARRAY = np.empty((70, 4), dtype=object)
OBJECT_ARRAY[:] = 1.0
JPEG = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()

# name -> (image bytes, (points filename, points bytes), meta text, expected status, words in detail)
CASES = {
    "malformed image": (b"\x89PNG\r\n\x1a\n garbage", ("p.bin", GOOD_POINTS), None, 422, "image"),
    "not an image": (b"hello world", ("p.bin", GOOD_POINTS), None, 422, "PNG or JPEG"),
    "truncated png": (GOOD_IMAGE[: len(GOOD_IMAGE) // 3], ("p.bin", GOOD_POINTS), None, 422, "image"),
    "image too large": (_png_header(5000, 300), ("p.bin", GOOD_POINTS), None, 422, "4096"),
    "image too small": (JPEG, ("p.bin", GOOD_POINTS), None, 422, "minimum"),
    "bin not multiple of 16": (GOOD_IMAGE, ("p.bin", GOOD_POINTS[:-4]), None, 422, "multiple of 16"),
    "empty cloud": (GOOD_IMAGE, ("p.bin", b""), None, 422, "empty"),
    "nan cloud": (GOOD_IMAGE, ("p.bin", NAN_CLOUD.tobytes()), None, 422, "64"),
    "inf cloud": (
        GOOD_IMAGE,
        ("p.bin", np.full((100, 4), np.inf, np.float32).tobytes()),
        None,
        422,
        "non-finite",
    ),
    "too many points": (GOOD_IMAGE, ("p.npy", _npy_header((600_000, 4))), None, 422, "500000"),
    "npy wrong shape": (GOOD_IMAGE, ("p.npy", _npy(_points(100, 5))), None, 422, "N×3 or N×4"),
    "npy 1-d": (GOOD_IMAGE, ("p.npy", _npy(np.zeros(400, np.float32))), None, 422, "N×3 or N×4"),
    "npy wrong dtype": (
        GOOD_IMAGE,
        ("p.npy", _npy(_points(100).astype(np.int32))),
        None,
        422,
        "float32 or float64",
    ),
    "npy pickled objects": (GOOD_IMAGE, ("p.npy", _npy(OBJECT_ARRAY)), None, 422, "float32 or float64"),
    "npy truncated": (GOOD_IMAGE, ("p.npy", _npy(_points(1000))[:500]), None, 422, "truncated"),
    "pcd without xyz": (
        GOOD_IMAGE,
        ("p.pcd", b"# .PCD v0.7\nFIELDS a b\nPOINTS 100\nDATA ascii\n"),
        None,
        422,
        "x, y, z",
    ),
    "pcd truncated": (
        GOOD_IMAGE,
        (
            "p.pcd",
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100\nHEIGHT 1\n"
            b"POINTS 100\nDATA binary\n" + b"\x00" * 40,
        ),
        None,
        422,
        "points",
    ),
    "ply truncated": (
        GOOD_IMAGE,
        (
            "p.ply",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n" + b"\x00" * 100,
        ),
        None,
        422,
        "1000 vertices",
    ),
    "named npy without header": (GOOD_IMAGE, ("p.npy", GOOD_POINTS), None, 422, ".npy"),
    "bad json meta": (GOOD_IMAGE, ("p.bin", GOOD_POINTS), "{not json", 422, "JSON"),
    "meta not an object": (GOOD_IMAGE, ("p.bin", GOOD_POINTS), "[1, 2]", 422, "object"),
    "meta missing section": (
        GOOD_IMAGE,
        ("p.bin", GOOD_POINTS),
        json.dumps({"x": 0, "y": 0}),
        422,
        "section",
    ),
    "bad place_id": (
        GOOD_IMAGE,
        ("p.bin", GOOD_POINTS),
        json.dumps({**GOOD_META, "place_id": "a/b c"}),
        422,
        "place_id",
    ),
    "bad section": (
        GOOD_IMAGE,
        ("p.bin", GOOD_POINTS),
        json.dumps({**GOOD_META, "section": "a/b"}),
        422,
        "section",
    ),
    "nan pose": (GOOD_IMAGE, ("p.bin", GOOD_POINTS), '{"section": "bad", "x": NaN, "y": 0}', 422, "finite"),
    "non-numeric pose": (
        GOOD_IMAGE,
        ("p.bin", GOOD_POINTS),
        json.dumps({**GOOD_META, "x": "east"}),
        422,
        "x",
    ),
    "bad timestamp": (
        GOOD_IMAGE,
        ("p.bin", GOOD_POINTS),
        json.dumps({**GOOD_META, "timestamp": "yesterday"}),
        422,
        "ISO 8601",
    ),
    "unknown rig": (
        GOOD_IMAGE,
        ("p.bin", GOOD_POINTS),
        json.dumps({**GOOD_META, "rig_id": "nope"}),
        422,
        "PUT /v1/rigs",
    ),
}


def _files(image: bytes, points: tuple[str, bytes], meta: str | None, default_meta: dict | None):
    files = {"image": ("i.png", image), "points": points}
    text = meta if meta is not None else (json.dumps(default_meta) if default_meta is not None else None)
    if text is not None:
        files["meta"] = (None, text)
    return files


def _assert_problem(response, status: int, words: str) -> None:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == status and body["type"].startswith("urn:prfusion:problem:")
    assert words in body["detail"], body["detail"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_enrollment_is_4xx_and_stores_nothing(http, live, name):
    image, points, meta, status, words = CASES[name]
    before = place_count(live)
    response = http.post("/v1/places", headers=auth("operator"), files=_files(image, points, meta, GOOD_META))
    _assert_problem(response, status, words)
    assert place_count(live) == before
    assert http.get("/v1/places/bad-1", headers=auth("reader")).status_code == 404


@pytest.mark.parametrize(
    "name", ["malformed image", "nan cloud", "npy wrong dtype", "bad json meta", "unknown rig"]
)
def test_bad_query_is_4xx(http, name):
    image, points, meta, status, words = CASES[name]
    query_meta = meta if name != "unknown rig" else json.dumps({"k": 3, "rig_id": "nope"})
    if name == "bad json meta":
        query_meta = "{not json"
    response = http.post("/v1/query", headers=auth("reader"), files=_files(image, points, query_meta, None))
    _assert_problem(response, status, words)


@pytest.mark.parametrize("k", [0, 101, -1, "five"])
def test_k_out_of_range(http, k):
    response = http.post(
        "/v1/query",
        headers=auth("reader"),
        files=_files(GOOD_IMAGE, ("p.bin", GOOD_POINTS), json.dumps({"k": k}), None),
    )
    _assert_problem(response, 422, "k")
    response = http.post(
        "/v1/query/descriptor", headers=auth("reader"), json={"descriptor": [0.0] * 96, "k": k}
    )
    _assert_problem(response, 422, "k")


def test_descriptor_of_wrong_dimension(http):
    response = http.post("/v1/query/descriptor", headers=auth("reader"), json={"descriptor": [0.1] * 95})
    _assert_problem(response, 422, "96")
    response = http.post("/v1/query/descriptor", headers=auth("reader"), content=b'{"descriptor": [NaN]}')
    assert response.status_code == 422
    response = http.post("/v1/query/descriptor", headers=auth("reader"), json={"descriptor": [1e300] * 96})
    _assert_problem(response, 422, "float32")


def test_bad_frame_in_a_batch_stores_nothing(http, live):
    frames = [encoded_frame(910 + i) for i in range(3)]
    files = []
    for i, (image, points) in enumerate(frames):
        files.append(("image", ("i.png", image)))
        files.append(("points", ("p.bin", points if i != 2 else points[:-3])))
        files.append(
            ("meta", (None, json.dumps({"place_id": f"batchbad-{i}", "section": "bb", "x": 0, "y": 0})))
        )
    before = place_count(live)
    response = http.post("/v1/places/batch", headers=auth("operator"), files=files)
    _assert_problem(response, 422, "frame 2")
    assert place_count(live) == before


def test_batch_part_counts_and_size(http, live):
    image, points = encoded_frame(920)
    files = [("image", ("i.png", image)), ("points", ("p.bin", points))]
    before = place_count(live)
    response = http.post(
        "/v1/places/batch", headers=auth("operator"), files=[*files, ("image", ("j.png", image))]
    )
    _assert_problem(response, 422, "meta")
    response = http.post(
        "/v1/places/batch",
        headers=auth("operator"),
        files=[*files, ("meta", (None, "{}")), ("meta", (None, "{}"))],
    )
    _assert_problem(response, 422, "one image, points and meta part per frame")
    assert place_count(live) == before


def test_duplicate_place_ids_in_a_batch(http, live):
    files = []
    for i in range(2):
        image, points = encoded_frame(930 + i)
        files += [("image", ("i.png", image)), ("points", ("p.bin", points))]
        files.append(("meta", (None, json.dumps({"place_id": "dup", "section": "d", "x": 0, "y": 0}))))
    before = place_count(live)
    _assert_problem(http.post("/v1/places/batch", headers=auth("operator"), files=files), 422, "dup")
    assert place_count(live) == before


def test_bad_rig_is_refused(http):
    bad = {
        "intrinsics": {"fx": 100, "fy": 100, "cx": 50, "cy": 50, "width": 100, "height": 100},
        "T_cam_lidar": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    }
    _assert_problem(http.put("/v1/rigs/badrig", headers=auth("operator"), json=bad), 422, "orthonormal")
    bad["T_cam_lidar"] = [[1, 0, 0], [0, 1, 0]]
    assert http.put("/v1/rigs/badrig", headers=auth("operator"), json=bad).status_code == 422
    assert http.get("/v1/rigs/badrig", headers=auth("reader")).status_code == 404


def test_wrong_content_type_is_4xx(http):
    response = http.post(
        "/v1/places", headers={**auth("operator"), "Content-Type": "application/json"}, content=b"{}"
    )
    assert 400 <= response.status_code < 500
    assert response.headers["content-type"] == "application/problem+json"


def _raw_request(port: int, head: bytes, body_chunks, read_timeout: float = 10.0) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=read_timeout) as sock:
        sock.sendall(head)
        for chunk in body_chunks:
            try:
                sock.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
        data = b""
        try:
            while True:  # the server closes the connection after a 413
                part = sock.recv(65536)
                if not part:
                    break
                data += part
        except (TimeoutError, ConnectionResetError):
            pass
        return data


def _enroll_head(length_header: bytes) -> bytes:
    """Raw request head of an operator's multipart POST /v1/places with the given body-length header."""
    token = auth("operator")["Authorization"].split()[1].encode()
    return (
        b"POST /v1/places HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer " + token + b"\r\n"
        b"Content-Type: multipart/form-data; boundary=xyz\r\n" + length_header + b"\r\n\r\n"
    )


def test_declared_oversized_body_is_refused_before_it_is_sent(live):
    head = _enroll_head(b"Content-Length: 1000000000")
    started = time.monotonic()
    answer = _raw_request(live.port, head, [b"--xyz\r\n"])  # 1 GB announced, 7 bytes sent
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b"application/problem+json" in answer
    assert time.monotonic() - started < 10


def test_chunked_body_over_the_limit_is_cut_off(live):
    head = _enroll_head(b"Transfer-Encoding: chunked")
    piece = b"x" * (256 * 1024)
    chunk = f"{len(piece):x}\r\n".encode() + piece + b"\r\n"
    # 4.25 MiB sent against the 4 MiB limit, and the body never ends: the 413 cannot come from a full
    # read. Sending little past the limit keeps unread bytes (a TCP reset on close) out of the way.
    preamble = b'--xyz\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n\r\n'
    first = f"{len(preamble):x}\r\n".encode() + preamble + b"\r\n"
    answer = _raw_request(live.port, head, [first] + [chunk] * 17)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b"payload-too-large" in answer


def test_form_parts_of_the_wrong_kind_get_a_curl_hint(http):
    files = {
        "image": ("a.png", GOOD_IMAGE),
        "points": ("a.bin", GOOD_POINTS),
        "meta": ("m.json", b'{"k": 2}'),
    }
    _assert_problem(http.post("/v1/query", headers=auth("reader"), files=files), 422, "meta=<meta.json")
    files = {"image": (None, b"abc"), "points": ("a.bin", GOOD_POINTS)}
    _assert_problem(http.post("/v1/query", headers=auth("reader"), files=files), 422, "image=@frame.png")
