"""Hostile uploads at the decoder level (hypothesis): every input is a valid frame or a 422 Problem.

The service tests cover one example of each bad input over HTTP; here each decoder gets many
generated variants (mutated PNG/JPEG, lying PCD/PLY/.npy headers, arbitrary .bin lengths, non-finite
values), and hostile ids are thrown at the request schemas.
"""

from __future__ import annotations

import io
import struct

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service.decode import Limits, decode_image, decode_points
from service.problems import Problem
from service.routes.schemas import EnrollMeta, QueryMeta

LIMITS = Limits()
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PNG = cv2.imencode(".png", np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8))[
    1
].tobytes()
JPEG = cv2.imencode(".jpg", np.random.default_rng(1).integers(0, 255, (40, 50, 3), dtype=np.uint8))[
    1
].tobytes()


def _expect_frame_or_422(decode, *args):
    """Run a decoder: a failure must be a 422 Problem, never another exception."""
    try:
        result = decode(*args)
    except Problem as problem:
        assert problem.status == 422 and problem.detail
        return None
    return result


def _png_claiming(width: int, height: int, tail: bytes) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + b"\0\0\0\0" + tail


@FUZZ
@given(
    base=st.sampled_from([PNG, JPEG]),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=8),
    cut=st.integers(0, 10_000),
)
def test_mutated_png_jpeg_decodes_within_limits_or_is_422(base, flips, cut):
    data = bytearray(base[: max(cut, 1)] if cut < len(base) else base)
    for pos, value in flips:
        data[pos % len(data)] = value
    image = _expect_frame_or_422(decode_image, bytes(data), LIMITS)
    if image is not None:
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
        assert max(image.shape[:2]) <= LIMITS.max_image_side


@FUZZ
@given(side=st.integers(LIMITS.max_image_side + 1, 2**31 - 1), other=st.integers(1, 2**31 - 1))
def test_huge_declared_image_is_refused_from_its_header(side, other):
    with pytest.raises(Problem) as caught:
        decode_image(_png_claiming(side, other, b"\0" * 64), LIMITS)
    assert caught.value.slug == "image-too-large"


@FUZZ
@given(
    data=st.binary(min_size=1, max_size=4096),
    name=st.sampled_from(["p.bin", "p.npy", "p.pcd", "p.ply", None]),
)
def test_arbitrary_bytes_as_points_are_a_valid_cloud_or_422(data, name):
    result = _expect_frame_or_422(decode_points, data, name, LIMITS)
    if result is not None:
        points, _dropped = result
        assert np.isfinite(points).all() and LIMITS.min_points <= len(points) <= LIMITS.max_points


@FUZZ
@given(rows=st.integers(0, 300), extra=st.integers(1, 15))
def test_bin_of_a_length_not_multiple_of_16_is_refused(rows, extra):
    data = np.ones((rows, 4), np.float32).tobytes() + b"\0" * extra
    with pytest.raises(Problem, match="multiple of 16"):
        decode_points(data, "p.bin", LIMITS)


@FUZZ
@given(
    rows=st.integers(0, 400),
    bad_share=st.floats(0, 1),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_non_finite_rows_are_dropped_and_too_few_refused(rows, bad_share, bad):
    cloud = np.ones((rows, 4), np.float32)
    n_bad = int(rows * bad_share)
    cloud[:n_bad, n_bad % 3] = bad
    result = _expect_frame_or_422(decode_points, cloud.tobytes(), "p.bin", LIMITS)
    if rows - n_bad >= LIMITS.min_points:
        assert result is not None and len(result[0]) == rows - n_bad and result[1] == n_bad
    else:
        assert result is None


def _npy_with_header(descr: str, shape: tuple, payload: bytes) -> bytes:
    header = repr({"descr": descr, "fortran_order": False, "shape": shape}).encode()
    header += b" " * ((64 - (10 + len(header) + 1) % 64) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + payload


@FUZZ
@given(
    descr=st.sampled_from(["|O", "O", "<f4", "<f8", ">f4", "<i4", "|V16", "<c8", "|S4", "<U2"]),
    rows=st.one_of(st.integers(0, 300), st.integers(10**6, 10**15)),
    cols=st.sampled_from([1, 3, 4, 5]),
    payload=st.integers(0, 8000),
)
def test_npy_with_lying_headers_or_objects_is_refused_without_pickle(descr, rows, cols, payload):
    data = _npy_with_header(descr, (rows, cols), b"\x80\x04" * (payload // 2))  # pickle opcodes as data
    result = _expect_frame_or_422(decode_points, data, "p.npy", LIMITS)
    if result is not None:
        assert descr in ("<f4", "<f8", ">f4") and cols in (3, 4) and len(result[0]) <= rows


def _explode():
    raise AssertionError("the decoder unpickled an upload")


class _Boom:
    def __reduce__(self):
        return (_explode, ())  # runs _explode if anyone unpickles it


def test_npy_of_pickled_objects_is_refused_without_unpickling():

    buffer = io.BytesIO()
    np.save(buffer, np.array([[_Boom()] * 3] * 70, dtype=object), allow_pickle=True)
    with pytest.raises(Problem, match="float32 or float64"):
        decode_points(buffer.getvalue(), "p.npy", LIMITS)


def _pcd(declared: int, held: int, data: str) -> bytes:
    header = (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {declared}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {declared}\nDATA {data}\n"
    ).encode()
    rows = np.arange(held * 3, dtype=np.float32).reshape(held, 3) + 1
    if data == "ascii":
        return header + "".join(f"{a} {b} {c}\n" for a, b, c in rows).encode()
    return header + rows.tobytes()


@FUZZ
@given(declared=st.integers(0, 3000), held=st.integers(0, 3000), data=st.sampled_from(["ascii", "binary"]))
def test_pcd_with_a_lying_point_count_never_invents_points(declared, held, data):
    result = _expect_frame_or_422(decode_points, _pcd(declared, held, data), "p.pcd", LIMITS)
    if result is not None:
        points = result[0]
        assert len(points) <= held, f"declared {declared}, held {held}, decoded {len(points)}"
        assert not (points == 0).all(axis=1).any(), "zero-filled rows: the decoder padded a short file"


@FUZZ
@given(declared=st.integers(LIMITS.max_points + 1, 10**12), data=st.sampled_from(["ascii", "binary"]))
def test_pcd_claiming_a_billion_points_is_refused_from_its_header(declared, data):
    with pytest.raises(Problem) as caught:
        decode_points(_pcd(declared, 100, data), "p.pcd", LIMITS)
    assert caught.value.slug == "too-many-points"


def _ply(declared: int, held: int, fmt: str) -> bytes:
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex {declared}\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    ).encode()
    rows = np.arange(held * 3, dtype=np.float32).reshape(held, 3) + 1
    if fmt == "ascii":
        return header + "".join(f"{a} {b} {c}\n" for a, b, c in rows).encode()
    return header + rows.astype("<f4").tobytes()


@FUZZ
@given(
    declared=st.one_of(st.integers(0, 3000), st.integers(10**9, 10**12)),
    held=st.integers(0, 3000),
    fmt=st.sampled_from(["ascii", "binary_little_endian"]),
)
def test_ply_with_a_lying_vertex_count_never_invents_points(declared, held, fmt):
    result = _expect_frame_or_422(decode_points, _ply(declared, held, fmt), "p.ply", LIMITS)
    if result is not None:
        points = result[0]
        assert len(points) <= held and not (points == 0).all(axis=1).any()


HOSTILE_IDS = st.one_of(
    st.sampled_from(["../etc/passwd", "..\\x", "a\x00b", "a/b", "a b", "", "x" * 129, "x" * 10_000]),
    st.sampled_from(["caf\u00e9", "\u202eevil", "a\u200bb", "\uff41dmin", "\u0430dmin", "p\ufe0f", "a\nb"]),
    st.text(min_size=1, max_size=40).filter(lambda s: not s.isascii() or not s.isalnum()),
)


@FUZZ
@given(place_id=HOSTILE_IDS)
def test_hostile_place_and_rig_ids_are_refused(place_id):
    import re

    if re.fullmatch(r"[A-Za-z0-9._-]{1,128}", place_id):
        return  # the text strategy can draw a legal id such as "a.b"
    with pytest.raises(ValidationError):
        EnrollMeta(place_id=place_id, section="s", x=0.0, y=0.0)
    with pytest.raises(ValidationError):
        EnrollMeta(rig_id=place_id, section="s", x=0.0, y=0.0)
    with pytest.raises(ValidationError):
        QueryMeta(rig_id=place_id)


@pytest.mark.parametrize("section", ["a/b", "a\x00b", "a\x1fb", "x" * 10_000, ""])
def test_hostile_sections_are_refused(section):
    with pytest.raises(ValidationError):
        EnrollMeta(section=section, x=0.0, y=0.0)
