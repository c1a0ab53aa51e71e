"""`prfusion fuzz --inputs N`: generated inputs over every route and upload format against a live server.

Each input is drawn by a structure-aware generator (seeded, so a run can be repeated): valid frames
and their mutations for every upload format (PNG, JPEG baseline and progressive/multi-scan, ``.bin``,
``.npy``, ``.pcd``, ``.ply``) and for ``meta`` JSON, JSON bodies (descriptor queries, rigs), ids and
query parameters, wrong tokens and roles, wrong methods, media types and multipart structures. While
the inputs run, the server's RSS (with its worker processes) is sampled every 0.5 s and ``/healthz``
is timed every 0.25 s on a connection of its own. Promises checked: no 5xx, RSS growth and the
slowest ``/healthz`` within bounds, the server ready at the end. ``tests/reliability`` runs a short
version; docs/RELIABILITY.md has the figures of a long one.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import pickle
import random
import struct
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from urllib.parse import quote

import cv2
import httpx
import numpy as np
from tqdm import tqdm

from tools.server import ADMIN_TOKEN as SOAK_TOKEN
from tools.server import ServerProcess

READER_TOKEN = "fuzz-reader-token-0123456789"
OPERATOR_TOKEN = "fuzz-operator-token-0123456789"
KEYS = f"admin:{SOAK_TOKEN},operator:{OPERATOR_TOKEN},reader:{READER_TOKEN}"
HOSTILE_TEXT = [
    "../../etc/passwd",
    "a\x00b",
    "\u202eevil",
    "a\u200bb",
    "\ufeffbom",
    "line\u2028sep",
    "c1\x85ctl",
    "\uff41dmin",
    "\u0430dmin",
    "x" * 5000,
    "%2e%2e%2f",
    "",
    " ",
    "default",
    "ok-name_1.2",
]


# --------------------------------------------------------------------------- corpora


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("could not PNG-encode a fuzz image")
    return data.tobytes()


def _jpeg(image: np.ndarray, progressive: bool) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] + ([cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if progressive else [])
    ok, data = cv2.imencode(".jpg", image, params)
    if not ok:
        raise RuntimeError("could not JPEG-encode a fuzz image")
    return data.tobytes()


def _cloud(rng: np.random.Generator, n: int, cols: int = 4) -> np.ndarray:
    xyz = rng.normal(size=(n, 3)) * np.array([15.0, 15.0, 2.0])
    xyz[:, 0] = np.abs(xyz[:, 0]) + 2.0
    if cols == 3:
        return xyz.astype(np.float32)
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], axis=1).astype(np.float32)


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _pcd(cloud: np.ndarray, binary: bool, declared: int | None = None) -> bytes:
    n = len(cloud) if declared is None else declared
    fields = "x y z intensity" if cloud.shape[1] == 4 else "x y z"
    cols = cloud.shape[1]
    head = (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * cols)}\n"
        f"TYPE {' '.join(['F'] * cols)}\nCOUNT {' '.join(['1'] * cols)}\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    ).encode()
    if binary:
        return head + cloud.astype("<f4").tobytes()
    return head + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in cloud).encode() + b"\n"


def _ply(cloud: np.ndarray, binary: bool, declared: int | None = None) -> bytes:
    n = len(cloud) if declared is None else declared
    names = ["x", "y", "z", "intensity"][: cloud.shape[1]]
    head = f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex {n}\n"
    head += "".join(f"property float {name}\n" for name in names) + "end_header\n"
    if binary:
        return head.encode() + cloud.astype("<f4").tobytes()
    return (head + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in cloud) + "\n").encode()


@dataclass
class Corpus:
    """Valid files to start from (each is a frame the server accepts) and a few fixed bombs."""

    images: list[tuple[str, bytes]]  # (kind, bytes)
    points: list[tuple[str, str, bytes]]  # (kind, filename, bytes)
    bomb_png: bytes

    @classmethod
    def build(cls, seed: int) -> Corpus:
        rng = np.random.default_rng(seed)
        images: list[tuple[str, bytes]] = []
        for width, height in ((64, 48), (160, 120), (320, 240), (33, 17), (640, 480)):
            base = rng.integers(0, 255, size=(max(2, height // 8), max(2, width // 8), 3), dtype=np.uint8)
            image = cv2.resize(base, (width, height), interpolation=cv2.INTER_NEAREST)
            images += [
                ("png", _png(image)),
                ("jpeg", _jpeg(image, False)),
                ("jpeg-progressive", _jpeg(image, True)),
            ]
        points: list[tuple[str, str, bytes]] = []
        for n in (64, 300, 2000):
            cloud = _cloud(rng, n)
            points += [
                ("bin", "scan.bin", cloud.tobytes()),
                ("npy", "scan.npy", _npy(cloud)),
                ("npy-3", "scan.npy", _npy(cloud[:, :3].astype(np.float64))),
                ("pcd-ascii", "scan.pcd", _pcd(cloud, False)),
                ("pcd-binary", "scan.pcd", _pcd(cloud, True)),
                ("ply-ascii", "scan.ply", _ply(cloud[:, :3], False)),
                ("ply-binary", "scan.ply", _ply(cloud, True)),
            ]
        return cls(images, points, _png(np.zeros((4096, 4096, 3), np.uint8)))


# --------------------------------------------------------------------------- mutations


def _flip(rng: random.Random, data: bytes, count: int) -> bytes:
    if not data:
        return data
    buffer = bytearray(data)
    for _ in range(count):
        buffer[rng.randrange(len(buffer))] = rng.randrange(256)
    return bytes(buffer)


def _mutate_image(rng: random.Random, kind: str, data: bytes, corpus: Corpus) -> tuple[str, bytes]:
    choice = rng.randrange(14)
    if choice == 0:
        return "image:flip", _flip(rng, data, rng.randint(1, 24))
    if choice == 1:
        return "image:truncated", data[: rng.randrange(max(1, len(data)))]
    if choice == 2 and kind == "png":
        width, height = rng.choice([(0, 10), (10**5, 10**5), (2**31 - 1, 1), (4097, 16), (15, 15), (1, 1)])
        return "png:header-size", data[:16] + struct.pack(">II", width, height) + data[24:]
    if choice == 3 and kind.startswith("jpeg"):
        at = data.find(b"\xff\xc0") if kind == "jpeg" else data.find(b"\xff\xc2")
        if at > 0:  # fill bytes before the SOF, sometimes with a second SOF
            extra = b""
            if rng.random() < 0.5:
                extra = (
                    b"\xff\xc0\x00\x11\x08"
                    + struct.pack(">HH", 20000, 20000)
                    + b"\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"
                )
            return "jpeg:fill-and-sof", data[:at] + b"\xff" * rng.randint(1, 5) + extra + data[at:]
    if choice == 4 and kind.startswith("jpeg"):
        at = data.find(b"\xff\xc0") if kind == "jpeg" else data.find(b"\xff\xc2")
        if at > 0:
            size = struct.pack(">HH", rng.choice([0, 20000, 65535, 8]), rng.choice([0, 20000, 65535, 8]))
            return "jpeg:sof-size", data[: at + 5] + size + data[at + 9 :]
    if choice == 5:
        return "image:random", rng.randbytes(rng.randint(0, 4096))
    if choice == 6:
        return "image:empty", b""
    if choice == 7:
        return "image:other-format", rng.choice(
            [b"GIF89a" + rng.randbytes(64), b"%PDF-1.4\n", b"BM" + bytes(60)]
        )
    if choice == 8 and rng.random() < 0.1:
        return "png:4096-black", corpus.bomb_png
    if choice == 9:
        return "image:points-as-image", rng.choice(corpus.points)[2]
    if choice == 10 and kind.startswith("jpeg"):
        at = data.find(b"\xff\xda")
        if at > 0:  # segment walk broken by garbage before the scan
            return "jpeg:garbage-before-sos", data[:at] + rng.randbytes(rng.randint(1, 8)) + data[at:]
    return "image:flip-header", _flip(rng, data[:64], rng.randint(1, 6)) + data[64:]


def _mutate_points(rng: random.Random, kind: str, name: str, data: bytes) -> tuple[str, str, bytes]:
    np_rng = np.random.default_rng(rng.randrange(2**32))
    choice = rng.randrange(16)
    if choice == 0:
        return "points:flip", name, _flip(rng, data, rng.randint(1, 32))
    if choice == 1:
        return "points:truncated", name, data[: rng.randrange(max(1, len(data)))]
    if choice == 2:
        cloud = _cloud(np_rng, rng.randint(64, 500))
        cloud[np_rng.random(len(cloud)) < rng.random()] = rng.choice([np.nan, np.inf, -np.inf])
        return "bin:non-finite", "scan.bin", cloud.tobytes()
    if choice == 3:
        cloud = np.full((rng.randint(64, 500), 4), rng.choice([1e30, -1e30, 3e38, 0.0, 1e4]), np.float32)
        return "bin:out-of-range", "scan.bin", cloud.tobytes()
    if choice == 4:
        return (
            "bin:not-16",
            "scan.bin",
            data[: len(data) - rng.randint(1, 15)] if len(data) > 16 else b"\0" * 7,
        )
    if choice == 5:
        header = repr(
            {
                "descr": rng.choice(["<f4", ">f8", "<i4", "|O", "<c8"]),
                "fortran_order": rng.random() < 0.3,
                "shape": rng.choice([(10**7, 4), (100, 5), (400,), (100, 4), (0, 3), (-1, 4)]),
            }
        ).encode()
        header += b" " * ((64 - (10 + len(header) + 1) % 64) % 64) + b"\n"
        blob = (
            b"\x93NUMPY\x01\x00"
            + struct.pack("<H", len(header))
            + header
            + rng.randbytes(rng.randint(0, 2048))
        )
        return "npy:lying-header", "scan.npy", blob
    if choice == 6:
        return "npy:pickle", "scan.npy", pickle.dumps(np.ones((100, 4)))
    if choice == 7:
        cloud = _cloud(np_rng, rng.randint(64, 300))
        return (
            "pcd:lying-count",
            "scan.pcd",
            _pcd(cloud, rng.random() < 0.5, declared=rng.choice([10**9, len(cloud) * 3, 0, -5])),
        )
    if choice == 8:
        cloud = _cloud(np_rng, rng.randint(64, 300))
        return (
            "ply:lying-count",
            "scan.ply",
            _ply(cloud, rng.random() < 0.5, declared=rng.choice([10**9, len(cloud) * 3, 0])),
        )
    if choice == 9:
        head = b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
        head += b"property list uchar int x\nend_header\n"
        return "ply:list-property", "scan.ply", head + rng.randbytes(800)
    if choice == 10:
        head = b"# .PCD v0.7\nFIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100\nHEIGHT 1\n"
        head += b"POINTS 100\nDATA binary_compressed\n"
        return "pcd:no-xyz-compressed", "scan.pcd", head + rng.randbytes(1200)
    if choice == 11:
        return (
            "points:random",
            rng.choice(["scan.bin", "scan.npy", "scan.pcd", "scan.ply", "scan.txt", ""]),
            rng.randbytes(rng.randint(0, 4096)),
        )
    if choice == 12:
        return (
            "points:wrong-suffix",
            rng.choice(["scan.npy", "scan.pcd", "scan.ply"]),
            _cloud(np_rng, 100).tobytes(),
        )
    if choice == 13:
        return "points:empty", name, b""
    if choice == 14:
        return "bin:few", "scan.bin", _cloud(np_rng, rng.randint(0, 63)).tobytes()
    return "points:flip-header", name, _flip(rng, data[:96], rng.randint(1, 8)) + data[96:]


def _meta_value(rng: random.Random, enroll: bool) -> object:
    """A meta object: mostly valid, often with one wrong field."""
    meta: dict[str, object] = {}
    if enroll:
        meta = {
            "section": rng.choice(["fuzz", "fuzz-b", "town7"]),
            "x": rng.uniform(-500, 500),
            "y": rng.uniform(-500, 500),
        }
        if rng.random() < 0.5:
            meta["place_id"] = f"fz-{rng.randrange(2000)}"
    else:
        meta = {"k": rng.randint(1, 100)}
        if rng.random() < 0.3:
            meta["section"] = rng.choice(["fuzz", "town7", "nope"])
    if rng.random() < 0.4:
        key = rng.choice(
            ["k", "section", "x", "y", "z", "yaw", "place_id", "rig_id", "timestamp", "tags", "extra"]
        )
        meta[key] = rng.choice(
            [
                None,
                True,
                "5",
                0,
                -1,
                101,
                10**30,
                1e308,
                float("inf"),
                [],
                {},
                [1, 2],
                rng.choice(HOSTILE_TEXT),
                "2026-12-14T08:30:00Z",
                "yesterday",
                {"a" * 65: "b"},
                {str(i): "v" for i in range(40)},
                "default",
                "no-such-rig",
            ]
        )
    return meta


def _meta_text(rng: random.Random, enroll: bool) -> bytes | None:
    choice = rng.randrange(12)
    if choice == 0:
        return None
    if choice == 1:
        return rng.choice([b"null", b"[]", b"5", b'"text"', b"{", b"", b"   "])
    if choice == 2:
        return b"[" * rng.choice([100, 5000, 100_000])
    if choice == 3:
        return b'{"k": ' + b"9" * rng.choice([400, 5000]) + b"}"
    if choice == 4:
        return b'{"section": "' + b"x" * rng.choice([200, 20_000]) + b'", "x": 0, "y": 0}'
    if choice == 5:
        return rng.randbytes(rng.randint(1, 200))
    text = json.dumps(_meta_value(rng, enroll), allow_nan=True)
    return text.encode()


# --------------------------------------------------------------------------- requests


@dataclass
class FuzzRequest:
    kind: str
    method: str
    path: str
    headers: dict[str, str] = field(default_factory=dict)
    content: bytes | None = None
    files: list[tuple[str, tuple]] | None = None
    params: dict[str, str] | None = None


class Generator:
    """Draws :class:`FuzzRequest` s; ``dim`` is the server's descriptor length."""

    def __init__(self, seed: int, dim: int) -> None:
        self.rng = random.Random(seed)
        self.corpus = Corpus.build(seed)
        self.dim = dim
        self.kinds: list[tuple[float, Callable[[], FuzzRequest]]] = [
            (0.45, self.frame_upload),
            (0.15, self.json_body),
            (0.25, self.read_or_delete),
            (0.10, self.wrong_request),
            (0.05, self.valid_frame),
        ]

    def token(self, minimum: str = "reader") -> dict[str, str]:
        roll = self.rng.random()
        if roll < 0.85:
            token = {"reader": READER_TOKEN, "operator": OPERATOR_TOKEN}.get(minimum, SOAK_TOKEN)
            return {"Authorization": f"Bearer {self.rng.choice([token, SOAK_TOKEN])}"}
        return self.rng.choice(
            [
                {},
                {"Authorization": "Bearer wrong-token"},
                {"Authorization": "Basic YWRtaW46YWRtaW4="},
                {"Authorization": "Bearer"},
                {"Authorization": f"Bearer {READER_TOKEN}"},
            ]
        )

    def draw(self) -> FuzzRequest:
        roll, total = self.rng.random(), 0.0
        for weight, make in self.kinds:
            total += weight
            if roll < total:
                return make()
        return self.kinds[-1][1]()

    def _frame_parts(self, enroll: bool, valid: bool = False) -> tuple[str, list[tuple[str, tuple]]]:
        image_kind, image = self.rng.choice(self.corpus.images)
        points_kind, points_name, points = self.rng.choice(self.corpus.points)
        labels = [image_kind, points_kind]
        if not valid:
            roll = self.rng.random()
            if roll < 0.4:
                label, image = _mutate_image(self.rng, image_kind, image, self.corpus)
                labels[0] = label
            elif roll < 0.8:
                label, points_name, points = _mutate_points(self.rng, points_kind, points_name, points)
                labels[1] = label
        meta = json.dumps(_meta_value(self.rng, enroll)).encode() if valid else _meta_text(self.rng, enroll)
        parts = [
            (
                "image",
                (
                    "frame.img",
                    image,
                    self.rng.choice(["image/png", "image/jpeg", "application/octet-stream"]),
                ),
            ),
            ("points", (points_name, points, "application/octet-stream")),
        ]
        if meta is not None:
            parts.append(("meta", (None, meta, "application/json")))
        elif enroll:
            labels.append("no-meta")
        return "+".join(labels), parts

    def frame_upload(self) -> FuzzRequest:
        path = self.rng.choice(
            ["/v1/query", "/v1/query/batch", "/v1/descriptors", "/v1/places", "/v1/places/batch"]
        )
        enroll = path.startswith("/v1/places")
        if path.endswith("/batch"):
            frames = self.rng.choice([1, 2, 3, 5, 16, 65])
            parts: list[tuple[str, tuple]] = []
            labels = []
            for _ in range(min(frames, 8)):
                label, frame = self._frame_parts(enroll, valid=self.rng.random() < 0.5)
                parts += frame
                labels.append(label)
            if frames > 8:  # many frames: the same small one (or a pixel bomb) repeated
                image = self.corpus.bomb_png if self.rng.random() < 0.3 else self.corpus.images[0][1]
                for _ in range(frames - 8):
                    parts += [
                        ("image", ("f.png", image, "image/png")),
                        ("points", ("p.bin", self.corpus.points[0][2], "application/octet-stream")),
                    ]
                labels.append(f"{frames}-frames")
            if self.rng.random() < 0.2:  # structure: drop or duplicate a part
                index = self.rng.randrange(len(parts))
                parts = (
                    parts[:index] + parts[index + 1 :] if self.rng.random() < 0.5 else [*parts, parts[index]]
                )
                labels.append("parts-mismatch")
            kind = "batch:" + labels[0]
        else:
            kind, parts = self._frame_parts(enroll)
            if self.rng.random() < 0.05:
                parts = [p for p in parts if p[0] != self.rng.choice(["image", "points"])]
                kind += "+missing-part"
        params = (
            {"replace": self.rng.choice(["true", "false", "maybe"])}
            if enroll and self.rng.random() < 0.2
            else None
        )
        return FuzzRequest(
            f"{path} {kind}",
            "POST",
            path,
            self.token("operator" if enroll else "reader"),
            files=parts,
            params=params,
        )

    def valid_frame(self) -> FuzzRequest:
        path = self.rng.choice(["/v1/query", "/v1/places", "/v1/descriptors"])
        kind, parts = self._frame_parts(path == "/v1/places", valid=True)
        return FuzzRequest(
            f"{path} valid:{kind}", "POST", path, {"Authorization": f"Bearer {SOAK_TOKEN}"}, files=parts
        )

    def json_body(self) -> FuzzRequest:
        rng = self.rng
        if rng.random() < 0.6:
            length = rng.choice([self.dim, self.dim, self.dim - 1, self.dim + 1, 0, 1, 70_000])
            values: list[object] = [rng.uniform(-1, 1) for _ in range(max(0, length))]
            if values and rng.random() < 0.3:
                values[rng.randrange(len(values))] = rng.choice([1e39, -1e39, "0.5", True, None, [], 1e308])
            body: object = {"descriptor": values, "k": rng.choice([5, 1, 100, 0, 101, "5", 2.5])}
            if rng.random() < 0.3:
                body["section"] = rng.choice(HOSTILE_TEXT)  # type: ignore[index]
            if rng.random() < 0.1:
                body["extra"] = 1  # type: ignore[index]
            path, method, role = "/v1/query/descriptor", "POST", "reader"
        else:
            k = {"fx": 159.5, "fy": 159.5, "cx": 159.5, "cy": 119.5, "width": 320, "height": 240}
            if rng.random() < 0.5:
                k[rng.choice(list(k))] = rng.choice([False, "1", -1, 0, 1e309, None, 70_000, 2.5])
            matrix = [[0, -1, 0, 0], [0, 0, -1, -0.2], [1, 0, 0, -0.3], [0, 0, 0, 1]]
            if rng.random() < 0.4:
                matrix = rng.choice(
                    [[[1, 2, 3]], [[0] * 4] * 4, [[1e308] * 4] * 4, [[1, 0, 0, 0]] * 4, "eye"]
                )
            body = {"intrinsics": k, "T_cam_lidar": matrix}
            path = "/v1/rigs/" + quote(rng.choice(["fuzz-rig", "default", *HOSTILE_TEXT[:6]]), safe="")
            method, role = "PUT", "operator"
        roll = rng.random()
        if roll < 0.1:
            content = b"[" * rng.choice([1000, 100_000])
        elif roll < 0.15:
            content = b'{"descriptor": [1], "k": ' + b"1" * 5000 + b"}"
        elif roll < 0.2:
            content = rng.randbytes(rng.randint(0, 512))
        else:
            content = json.dumps(body, allow_nan=True).encode()
        content_type = rng.choice(
            ["application/json"] * 8 + ["text/plain", "application/x-www-form-urlencoded", ""]
        )
        headers = self.token(role)
        if content_type:
            headers["Content-Type"] = content_type
        return FuzzRequest(f"{method} {path.split('/')[2]} json", method, path, headers, content=content)

    def read_or_delete(self) -> FuzzRequest:
        rng = self.rng
        text = quote(rng.choice([*HOSTILE_TEXT, f"fz-{rng.randrange(2000)}"]), safe=rng.choice(["", "/"]))
        choice = rng.randrange(12)
        if choice == 0:
            return FuzzRequest("GET place", "GET", f"/v1/places/{text}", self.token())
        if choice == 1:
            params = {
                "limit": rng.choice(["1", "100", "1000", "0", "1001", "-1", "x"]),
                "after": rng.choice(HOSTILE_TEXT),
                "section": rng.choice(["fuzz", *HOSTILE_TEXT]),
            }
            params = {k: v for k, v in params.items() if rng.random() < 0.6}
            return FuzzRequest("GET places", "GET", "/v1/places", self.token(), params=params)
        if choice == 2:
            return FuzzRequest("DELETE place", "DELETE", f"/v1/places/{text}", self.token("operator"))
        if choice == 3:
            section = text if rng.random() < 0.9 else "fuzz-b"
            return FuzzRequest("DELETE section", "DELETE", f"/v1/sections/{section}", self.token("operator"))
        if choice == 4:
            return FuzzRequest("GET rig", "GET", f"/v1/rigs/{text}", self.token())
        if choice == 5:
            path = rng.choice(
                ["/v1/info", "/v1/sections", "/readyz", "/healthz", "/metrics", "/openapi.json"]
            )
            return FuzzRequest(f"GET {path}", "GET", path, self.token())
        if choice == 6:
            path = rng.choice(
                ["/v1/places/", f"/v1/places/{text}/", "/v1/query/", f"/v1/{text}", f"/{text}/x/"]
            )
            return FuzzRequest("GET unrouted", "GET", path, self.token())
        if choice == 7 and rng.random() < 0.05:
            path = rng.choice(["/v1/admin/snapshot", "/v1/admin/rebuild"])
            return FuzzRequest(f"POST {path}", "POST", path, self.token("admin"))
        if choice == 8:
            path = rng.choice(["/v1/admin/snapshot", "/v1/admin/rebuild"])
            return FuzzRequest(
                "POST admin as reader", "POST", path, {"Authorization": f"Bearer {READER_TOKEN}"}
            )
        return FuzzRequest("GET sections", "GET", "/v1/sections", self.token())

    def wrong_request(self) -> FuzzRequest:
        rng = self.rng
        path = rng.choice(
            ["/v1/places", "/v1/query", "/v1/query/descriptor", "/v1/rigs/x", "/v1/info", "/healthz"]
        )
        choice = rng.randrange(4)
        if choice == 0:
            method = rng.choice(["OPTIONS", "PATCH", "PUT", "DELETE", "HEAD", "POST", "GET"])
            return FuzzRequest(f"{method} wrong-method", method, path, self.token())
        if choice == 1:  # multipart route, other media types
            content_type = rng.choice(
                [
                    "application/json",
                    "text/plain",
                    "multipart/form-data",
                    "multipart/form-data; boundary=",
                    "image/png",
                ]
            )
            return FuzzRequest(
                "POST wrong-type",
                "POST",
                "/v1/query",
                {**self.token(), "Content-Type": content_type},
                content=rng.randbytes(rng.randint(0, 3000)),
            )
        if choice == 2:  # a multipart body cut or garbled
            boundary = "fz" + str(rng.randrange(10**6))
            body = f"--{boundary}\r\n".encode()
            body += b'Content-Disposition: form-data; name="image"; filename="a.png"\r\n\r\n'
            body += self.corpus.images[0][1][: rng.randint(0, 400)]
            if rng.random() < 0.5:
                body += f"\r\n--{boundary}--\r\n".encode()
            headers = {**self.token(), "Content-Type": f"multipart/form-data; boundary={boundary}"}
            return FuzzRequest(
                "POST garbled-multipart",
                "POST",
                rng.choice(["/v1/query", "/v1/places/batch"]),
                headers,
                content=body,
            )
        return FuzzRequest(
            "POST no-body",
            "POST",
            rng.choice(["/v1/query", "/v1/places", "/v1/query/descriptor"]),
            self.token(),
        )


# --------------------------------------------------------------------------- run


@dataclass
class FuzzReport:
    inputs: int = 0
    seconds: float = 0.0
    by_status: dict[str, int] = field(default_factory=dict)
    by_kind_status: dict[str, int] = field(default_factory=dict)
    server_errors: int = 0
    server_error_samples: list[str] = field(default_factory=list)
    transport_errors: int = 0
    transport_error_samples: list[str] = field(default_factory=list)
    rss_start_mb: float = 0.0
    rss_baseline_mb: float = 0.0  # after the warm-up inputs
    rss_peak_mb: float = 0.0
    rss_end_mb: float = 0.0
    healthz_probes: int = 0
    healthz_max_ms: float = 0.0
    healthz_p99_ms: float = 0.0
    healthz_over_200ms: int = 0
    ready_at_end: bool = False
    alive_at_end: bool = False

    @property
    def rss_growth_mb(self) -> float:
        return round(self.rss_peak_mb - self.rss_baseline_mb, 1)


class Probes:
    """RSS samples and /healthz timings in two threads while the inputs run."""

    def __init__(self, url: str, rss: Callable[[], int]) -> None:
        self.url, self.rss = url, rss
        self.stop = threading.Event()
        self.rss_mb: list[float] = []
        self.healthz_ms: list[float] = []
        self.threads = [
            threading.Thread(target=self._sample, daemon=True),
            threading.Thread(target=self._healthz, daemon=True),
        ]

    def __enter__(self) -> Probes:
        for thread in self.threads:
            thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for thread in self.threads:
            thread.join(timeout=10)

    def _sample(self) -> None:
        while not self.stop.is_set():
            self.rss_mb.append(self.rss() / 2**20)
            self.stop.wait(0.5)

    def _healthz(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30) as client:
            while not self.stop.is_set():
                started = time.perf_counter()
                with contextlib.suppress(httpx.TransportError):
                    client.get("/healthz")
                self.healthz_ms.append((time.perf_counter() - started) * 1000)
                self.stop.wait(0.25)


async def _send(client: httpx.AsyncClient, request: FuzzRequest, report: FuzzReport) -> None:
    try:
        response = await client.request(
            request.method,
            request.path,
            headers=request.headers,
            content=request.content,
            files=request.files,
            params=request.params,
        )
    except httpx.TransportError as err:
        report.transport_errors += 1
        if len(report.transport_error_samples) < 20:
            report.transport_error_samples.append(f"{request.kind}: {type(err).__name__}: {err}"[:300])
        return
    status = response.status_code
    report.by_status[str(status)] = report.by_status.get(str(status), 0) + 1
    key = f"{request.kind.split(' ', 1)[0]} {status}"
    report.by_kind_status[key] = report.by_kind_status.get(key, 0) + 1
    if status >= 500:
        report.server_errors += 1
        if len(report.server_error_samples) < 20:
            report.server_error_samples.append(f"{request.kind}: {status} {response.text[:300]}")


async def _run(
    url: str,
    generator: Generator,
    inputs: int,
    concurrency: int,
    report: FuzzReport,
    progress: bool,
    deadline: float = float("inf"),
) -> None:
    queue: asyncio.Queue[FuzzRequest | None] = asyncio.Queue(maxsize=concurrency * 2)
    bar = tqdm(total=inputs, desc="fuzz inputs", disable=not progress, mininterval=5)

    async def worker() -> None:
        async with httpx.AsyncClient(base_url=url, timeout=120) as client:
            while (request := await queue.get()) is not None:
                await _send(client, request, report)
                report.inputs += 1
                bar.update(1)

    workers = [asyncio.create_task(worker()) for _ in range(concurrency)]
    for _ in range(inputs):
        if time.monotonic() > deadline:  # the time budget is spent: finish what is in flight
            break
        await queue.put(generator.draw())
    for _ in workers:
        await queue.put(None)
    await asyncio.gather(*workers)
    bar.close()


def fuzz(
    server: ServerProcess,
    inputs: int,
    *,
    seed: int = 0,
    concurrency: int = 8,
    warmup: int = 200,
    progress: bool = False,
    max_seconds: float = float("inf"),
) -> FuzzReport:
    """``inputs`` generated requests (after ``warmup`` valid ones, which set the RSS baseline)."""
    report = FuzzReport(rss_start_mb=round(server.rss_bytes() / 2**20, 1))
    with httpx.Client(base_url=server.url, headers=server.headers, timeout=60) as client:
        dim = int(client.get("/v1/info").json()["descriptor_dim"])
    generator = Generator(seed, dim)
    warm = FuzzReport()
    warm_generator = Generator(seed + 1, dim)
    warm_generator.kinds = [(1.0, warm_generator.valid_frame)]
    asyncio.run(_run(server.url, warm_generator, warmup, concurrency, warm, False))
    report.rss_baseline_mb = round(server.rss_bytes() / 2**20, 1)
    started = time.monotonic()
    with Probes(server.url, server.rss_bytes) as probes:
        deadline = time.monotonic() + max_seconds
        asyncio.run(_run(server.url, generator, inputs, concurrency, report, progress, deadline))
    report.seconds = round(time.monotonic() - started, 1)
    report.rss_peak_mb = round(max(probes.rss_mb, default=0.0), 1)
    report.rss_end_mb = round(server.rss_bytes() / 2**20, 1)
    latencies = np.asarray(probes.healthz_ms or [0.0])
    report.healthz_probes = len(probes.healthz_ms)
    report.healthz_max_ms = round(float(latencies.max()), 1)
    report.healthz_p99_ms = round(float(np.percentile(latencies, 99)), 1)
    report.healthz_over_200ms = int((latencies > 200).sum())
    report.alive_at_end = server.alive()
    try:
        report.ready_at_end = httpx.get(f"{server.url}/readyz", timeout=30).status_code == 200
    except httpx.TransportError:
        report.ready_at_end = False
    report.by_kind_status = dict(Counter(report.by_kind_status).most_common())
    return report


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--inputs", type=int, default=100_000, help="generated inputs (default 100000)")
    parser.add_argument("--concurrency", type=int, default=8, help="requests in flight (default 8)")
    parser.add_argument("--checkpoint", type=Path, help="model checkpoint (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--max-minutes", type=float, help="stop drawing inputs after this long (the report says how many ran)"
    )
    parser.add_argument("--max-rss-growth-mb", type=float, default=300.0)
    parser.add_argument("--max-healthz-ms", type=float, default=200.0)
    parser.add_argument("--out", type=Path, default=Path("fuzz.json"), help="JSON report (default fuzz.json)")


def main(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="prfusion-fuzz-") as scratch:
        env = {"PRFUSION_API_KEYS": KEYS, "PRFUSION_LOG_LEVEL": "warning"}
        log_path = Path(scratch) / "serve.log"
        server = ServerProcess(Path(scratch) / "var", args.checkpoint, log_path, env).start()
        try:
            server.wait_ready(timeout=600)  # a loaded machine can take minutes to import and load
            budget = args.max_minutes * 60 if args.max_minutes else float("inf")
            report = fuzz(
                server,
                args.inputs,
                seed=args.seed,
                concurrency=args.concurrency,
                progress=True,
                max_seconds=budget,
            )
        finally:
            server.stop()
            tail = log_path.read_text(errors="replace").splitlines()[-5:] if log_path.exists() else []
    result = asdict(report) | {"rss_growth_mb": report.rss_growth_mb, "machine": f"{os.cpu_count()}-core CPU"}
    result["server_log_tail"] = tail
    args.out.write_text(json.dumps(result, indent=2))
    ok = (
        report.inputs >= args.inputs
        and report.server_errors == 0
        and report.ready_at_end
        and report.rss_growth_mb <= args.max_rss_growth_mb
        and report.healthz_max_ms <= args.max_healthz_ms
    )
    print(
        f"fuzz: {report.inputs} inputs in {report.seconds:.0f} s, {report.server_errors} 5xx, "
        f"{report.transport_errors} transport errors; RSS {report.rss_baseline_mb:.0f} -> peak "
        f"{report.rss_peak_mb:.0f} MiB (+{report.rss_growth_mb:.0f}); "
        f"/healthz max {report.healthz_max_ms:.0f} ms (p99 {report.healthz_p99_ms:.0f}, "
        f"{report.healthz_over_200ms} of {report.healthz_probes} over 200 ms); "
        f"ready at end: {report.ready_at_end} -> {'OK' if ok else 'FAILED'}; wrote {args.out}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="prfusion fuzz", description=__doc__)
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
