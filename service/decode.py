"""Upload decoding: images (PNG/JPEG) and point clouds (.bin, .npy, .pcd, .ply) into model inputs.

Every check that can run on a header runs before the full decode, so a 100k x 100k PNG or a
"500 million point" header is refused without allocating for it. OpenCV's own pixel limit is set
to the service's (``OPENCV_IO_MAX_IMAGE_PIXELS``, read once when cv2 is first imported) in case a
header ever tells this parser something else than it tells the decoder. A decoded image is resized
to the model's input at once, so only small frames travel on to the inference workers. Every
failure is a :class:`~service.problems.Problem` (422) whose detail says what to change.
"""

from __future__ import annotations

import hashlib
import io
import os
import struct
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

DEFAULT_MAX_IMAGE_SIDE = 4096


def set_opencv_pixel_limit(max_image_side: int) -> bool:
    """Make OpenCV refuse images over ``max_image_side²`` pixels; False when cv2 was imported already
    (the limit is read at import: the CLI calls this before importing the app)."""
    os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(max_image_side * max_image_side)
    return "cv2" not in sys.modules


os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(DEFAULT_MAX_IMAGE_SIDE * DEFAULT_MAX_IMAGE_SIDE))

import cv2  # noqa: E402  (after the pixel limit is in the environment)
import numpy as np  # noqa: E402

from service.problems import Problem  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NPY_MAGIC = b"\x93NUMPY"
POINT_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")


@dataclass(frozen=True)
class Limits:
    max_image_side: int = DEFAULT_MAX_IMAGE_SIDE
    min_image_side: int = 16
    max_points: int = 500_000
    min_points: int = 64
    max_request_pixels: int = 2**27  # decoded pixels of all images of one request (from headers)
    resize_to: tuple[int, int] | None = None  # (width, height) of the model input, once it is loaded
    max_range_m: float | None = None  # the model's point range: points beyond it are not usable


@dataclass
class DecodedFrame:
    """A validated frame: ``image`` H×W×3 uint8 RGB, ``points`` N×3 or N×4 float32 (all finite); a query
    frame may lack one of them (None: that sensor was not sent).

    ``source_size`` is the (width, height) of the image as uploaded when ``image`` was resized."""

    image: np.ndarray | None
    points: np.ndarray | None
    frame_sha256: str
    dropped_points: int = 0
    source_size: tuple[int, int] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the image as recorded: what a rig's intrinsics describe."""
        return self.source_size or (int(self.image.shape[1]), int(self.image.shape[0]))


def frame_sha256(image_bytes: bytes, points_bytes: bytes) -> str:
    """The idempotency key of an upload: sha256 over the raw image bytes then the raw points bytes."""
    digest = hashlib.sha256()
    digest.update(image_bytes)
    digest.update(points_bytes)
    return digest.hexdigest()


def _bad(slug: str, detail: str) -> Problem:
    return Problem(422, slug, detail)


# --------------------------------------------------------------------------- images


_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0-7: no length field
_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # DHT, JPG and DAC share the range


class _Malformed(Exception):
    """The header cannot be trusted; the message says why."""


def _jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) of the JPEG's one frame header, walking the segments as libjpeg does: fill
    bytes (0xFF runs) before a marker are skipped; the walk ends at the first scan (SOS), where a
    progressive or multi-scan file has announced its only frame. No frame header, two of them, or
    bytes that are not a marker where one must be, and the file is refused."""
    sizes: list[tuple[int, int]] = []
    pos = 2
    while True:
        if pos >= len(data) or data[pos] != 0xFF:
            raise _Malformed("bytes where a JPEG marker must be")
        while pos < len(data) and data[pos] == 0xFF:  # fill bytes, then the marker code
            pos += 1
        if pos >= len(data):
            raise _Malformed("the JPEG ends inside a marker")
        marker = data[pos]
        pos += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0x00, 0xD8, 0xD9):
            raise _Malformed(f"unexpected JPEG marker 0x{marker:02X} before the first scan")
        if pos + 2 > len(data):
            raise _Malformed("the JPEG ends inside a segment length")
        (length,) = struct.unpack(">H", data[pos : pos + 2])
        if length < 2 or pos + length > len(data):
            raise _Malformed("a JPEG segment length runs past the file")
        if marker in _JPEG_SOF:
            if length < 8:
                raise _Malformed("a JPEG frame header is too short")
            height, width = struct.unpack(">HH", data[pos + 3 : pos + 7])
            sizes.append((int(width), int(height)))
        elif marker == 0xDA:  # start of scan: entropy-coded data follows
            if len(sizes) != 1:
                raise _Malformed(f"{len(sizes)} JPEG frame headers before the first scan; one is allowed")
            return sizes[0]
        pos += length


def image_size_from_header(data: bytes) -> tuple[int, int] | None:
    """(width, height) read from a PNG IHDR or a JPEG frame header; None when the header is malformed."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        width, height = struct.unpack(">II", data[16:24])
        return int(width), int(height)
    if data[:2] == b"\xff\xd8":
        try:
            return _jpeg_size(data)
        except _Malformed:
            return None
    return None


def declared_pixels(data: bytes) -> int:
    """Pixels an image's header announces (0 when it has none: such a file is refused unread)."""
    size = image_size_from_header(data)
    return 0 if size is None else size[0] * size[1]


def check_pixel_budget(images: list[bytes], limits: Limits) -> None:
    """Refuse a request whose images announce more pixels in all than one request may decode."""
    total = sum(declared_pixels(data) for data in images)
    if total > limits.max_request_pixels:
        raise _bad(
            "too-many-pixels",
            f"the images of this request announce {total} pixels in all; at most {limits.max_request_pixels} "
            "are decoded per request: send fewer or smaller frames per batch",
        )


def decode_image(data: bytes, limits: Limits) -> np.ndarray:
    """PNG/JPEG bytes -> H×W×3 uint8 RGB at its own size, refusing oversized images from their header."""
    if not data:
        raise _bad("invalid-image", "image: the file is empty; send a PNG or JPEG")
    if not (data.startswith(PNG_SIGNATURE) or data[:2] == b"\xff\xd8"):
        raise _bad("invalid-image", "image: not a PNG or JPEG file (unrecognised signature)")
    size = image_size_from_header(data)
    if size is None:
        raise _bad("invalid-image", "image: the PNG/JPEG header is truncated or malformed")
    _check_image_size(*size, limits)
    buffer = np.frombuffer(data, dtype=np.uint8)
    try:
        decoded = cv2.imdecode(buffer, cv2.IMREAD_COLOR)
    except cv2.error:
        decoded = None
    if decoded is None or decoded.ndim != 3 or decoded.shape[2] != 3:
        raise _bad("invalid-image", "image: the file could not be decoded (corrupt or unsupported PNG/JPEG)")
    _check_image_size(decoded.shape[1], decoded.shape[0], limits)
    return np.ascontiguousarray(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB))


def _check_image_size(width: int, height: int, limits: Limits) -> None:
    side = limits.max_image_side
    if width > limits.max_image_side or height > limits.max_image_side:
        raise _bad(
            "image-too-large",
            f"image: {width}x{height} px exceeds the limit of {side}x{side}",
        )
    if width < limits.min_image_side or height < limits.min_image_side:
        raise _bad(
            "image-too-small",
            f"image: {width}x{height} px is below the minimum of {limits.min_image_side} px per side",
        )


# --------------------------------------------------------------------------- points


def sniff_points_format(data: bytes, filename: str | None) -> str:
    """The point format from the file's magic bytes, else its suffix; raw ``.bin`` otherwise."""
    head = data[:64].lstrip()
    if data.startswith(NPY_MAGIC):
        return ".npy"
    if head.startswith(b"ply"):
        return ".ply"
    if head.startswith(b"# .PCD") or head.startswith(b"VERSION") or head.startswith(b"FIELDS"):
        return ".pcd"
    suffix = Path(filename or "").suffix.lower()
    if suffix in (".npy", ".pcd", ".ply"):
        raise _bad("invalid-points", f"points: the file is named {suffix} but has no {suffix} header")
    return ".bin"


def decode_points(data: bytes, filename: str | None, limits: Limits) -> tuple[np.ndarray, int]:
    """Point file bytes -> (N×3|N×4 float32 finite points, number of non-finite rows dropped)."""
    if not data:
        raise _bad("invalid-points", "points: the file is empty")
    fmt = sniff_points_format(data, filename)
    if fmt == ".bin":
        points = _decode_bin(data, limits)
    elif fmt == ".npy":
        points = _decode_npy(data, limits)
    else:
        points = _decode_open3d(data, fmt, limits)
    finite = np.isfinite(points).all(axis=1)
    dropped = int((~finite).sum())
    # compress, not points[finite]: numpy's boolean row indexing of a 2-D array is several times slower
    points = np.ascontiguousarray(points if dropped == 0 else np.compress(finite, points, axis=0), np.float32)
    if len(points) < limits.min_points:
        raise _bad(
            "too-few-points",
            f"points: {len(points)} valid points after dropping {dropped} non-finite rows; "
            f"at least {limits.min_points} are needed",
        )
    if limits.max_range_m is not None:
        # what the model's range crop keeps (model/preprocess.py clean_points): finite, not at the origin
        with np.errstate(over="ignore"):
            distance = np.linalg.norm(points[:, :3].astype(np.float64), axis=1)
        usable = int(((distance <= limits.max_range_m) & (distance > 1e-3)).sum())
        if usable < limits.min_points:
            raise _bad(
                "too-few-points",
                f"points: {usable} of {len(points)} finite points lie within {limits.max_range_m:g} m of the "
                f"sensor (the model's range); at least {limits.min_points} are needed",
            )
    return points, dropped


def _check_count(count: int, limits: Limits) -> None:
    if count > limits.max_points:
        raise _bad("too-many-points", f"points: {count} points exceed the limit of {limits.max_points}")


def _decode_bin(data: bytes, limits: Limits) -> np.ndarray:
    if len(data) % 16 != 0:
        raise _bad(
            "invalid-points",
            f"points: a .bin file must be float32 N×4 (x, y, z, intensity), a multiple of 16 bytes; "
            f"got {len(data)} bytes",
        )
    _check_count(len(data) // 16, limits)
    return np.frombuffer(data, dtype="<f4").reshape(-1, 4)


def _decode_npy(data: bytes, limits: Limits) -> np.ndarray:
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        read_header = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, _fortran, dtype = read_header(stream)  # header only: no data allocated yet
    except Exception as err:  # numpy raises ValueError, SyntaxError, tokenize.TokenError, ... (fuzzed)
        if isinstance(err, MemoryError):
            raise
        raise _bad("invalid-points", f"points: malformed .npy header ({err})") from err
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise _bad("invalid-points", f"points: a .npy array must be N×3 or N×4, got shape {tuple(shape)}")
    if dtype not in (np.dtype("<f4"), np.dtype("<f8"), np.dtype(">f4"), np.dtype(">f8")):
        raise _bad("invalid-points", f"points: a .npy array must be float32 or float64, got {dtype}")
    _check_count(int(shape[0]), limits)
    stream.seek(0)
    try:
        array = np.load(stream, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise _bad("invalid-points", f"points: the .npy data is truncated or malformed ({err})") from err
    return np.asarray(array, dtype=np.float32)


def _header_count(data: bytes, fmt: str) -> int:
    """Point count and xyz presence from a PCD/PLY text header (validated before open3d sees it)."""
    head = data[:8192].decode("latin-1")
    lines = [line.strip() for line in head.splitlines()]
    count: int | None = None
    fields: list[str] = []
    try:
        if fmt == ".pcd":
            width = height = None
            for line in lines:
                key, _, rest = line.partition(" ")
                if key == "FIELDS":
                    fields = rest.split()
                elif key == "POINTS":
                    count = int(rest)
                elif key == "WIDTH":
                    width = int(rest)
                elif key == "HEIGHT":
                    height = int(rest)
                elif key == "DATA":
                    break
            if count is None and width is not None and height is not None:
                count = width * height
        else:
            in_vertex = False
            for line in lines:
                parts = line.split()
                if line == "end_header":
                    break
                if len(parts) == 3 and parts[0] == "element":
                    in_vertex = parts[1] == "vertex"
                    if in_vertex:
                        count = int(parts[2])
                elif in_vertex and len(parts) >= 3 and parts[0] == "property":
                    fields.append(parts[-1])
    except ValueError as err:
        raise _bad("invalid-points", f"points: malformed {fmt} header ({err})") from err
    if count is None or count < 0:
        raise _bad("invalid-points", f"points: the {fmt} header gives no point count")
    if not {"x", "y", "z"} <= set(fields):
        raise _bad("invalid-points", f"points: the {fmt} file has no x, y, z fields (fields: {fields})")
    return count


def _check_pcd_payload(data: bytes, count: int) -> None:
    """Open3D returns uninitialised memory as points for a short PCD, so check the payload is all there."""
    start = data.find(b"\nDATA ")
    if start < 0:
        raise _bad("invalid-points", "points: the .pcd header has no DATA line")
    line_end = data.find(b"\n", start + 1)
    mode = data[start + 6 : line_end if line_end >= 0 else len(data)].strip().decode("latin-1")
    body = b"" if line_end < 0 else data[line_end + 1 :]
    header = data[:start].decode("latin-1").splitlines()
    sizes = counts = None
    for line in header:
        key, _, rest = line.strip().partition(" ")
        if key == "SIZE":
            sizes = rest.split()
        elif key == "COUNT":
            counts = rest.split()
    if mode == "ascii":
        rows = sum(1 for row in body.split(b"\n") if row.strip())
        if rows < count:
            raise _bad(
                "invalid-points", f"points: the .pcd file declares {count} points but holds {rows} rows"
            )
    elif mode == "binary":
        try:
            record = sum(
                int(size) * int(n)
                for size, n in zip(sizes or [], counts or ["1"] * len(sizes or []), strict=True)
            )
        except ValueError as err:
            raise _bad("invalid-points", f"points: malformed .pcd SIZE/COUNT lines ({err})") from err
        if record <= 0 or len(body) < count * record:
            raise _bad(
                "invalid-points",
                f"points: the .pcd file declares {count} points ({count * record} bytes) "
                f"but holds {len(body)}",
            )


_PLY_TYPE_BYTES = {
    **dict.fromkeys(("char", "uchar", "int8", "uint8"), 1),
    **dict.fromkeys(("short", "ushort", "int16", "uint16"), 2),
    **dict.fromkeys(("int", "uint", "int32", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}


def _check_ply_payload(data: bytes, count: int) -> None:
    """Open3D returns zero-filled points for a truncated PLY, so check the vertex payload is all there."""
    end = data.find(b"end_header")
    if end < 0:
        raise _bad("invalid-points", "points: the .ply header has no end_header line")
    header = data[:end].decode("latin-1").splitlines()
    body = data[data.find(b"\n", end) + 1 :]
    elements: list[str] = []
    record = 0
    for line in header:
        parts = line.split()
        if len(parts) == 3 and parts[0] == "element":
            elements.append(parts[1])
        elif elements[-1:] == ["vertex"] and parts[:1] == ["property"]:
            if parts[1] == "list" or parts[1] not in _PLY_TYPE_BYTES:
                raise _bad(
                    "invalid-points", f"points: unsupported .ply vertex property {' '.join(parts[1:])}"
                )
            record += _PLY_TYPE_BYTES[parts[1]]
    if elements[:1] != ["vertex"]:
        return  # other elements come first: leave the payload to open3d
    if any(line.strip().startswith("format ascii") for line in header):
        rows = sum(1 for row in body.split(b"\n") if row.strip())
        if rows < count:
            raise _bad(
                "invalid-points", f"points: the .ply file declares {count} vertices but holds {rows} rows"
            )
    elif len(body) < count * record:
        raise _bad(
            "invalid-points",
            f"points: the .ply file declares {count} vertices ({count * record} bytes) but holds {len(body)}",
        )


def _decode_open3d(data: bytes, fmt: str, limits: Limits) -> np.ndarray:
    count = _header_count(data, fmt)
    _check_count(count, limits)  # before the payload checks: a 10^9-point claim is "too many", not "short"
    if fmt == ".ply":
        _check_ply_payload(data, count)
    else:
        _check_pcd_payload(data, count)
    import open3d as o3d  # heavy: only when a PCD/PLY upload arrives

    with tempfile.NamedTemporaryFile(suffix=fmt) as handle:
        handle.write(data)
        handle.flush()
        try:
            cloud = o3d.t.io.read_point_cloud(handle.name)
        except (RuntimeError, ValueError) as err:
            raise _bad("invalid-points", f"points: could not read the {fmt} file ({err})") from err
    if "positions" not in cloud.point:
        raise _bad("invalid-points", f"points: the {fmt} file holds no readable points")
    xyz = cloud.point.positions.numpy().astype(np.float32).reshape(-1, 3)
    if "intensity" in cloud.point:
        intensity = cloud.point.intensity.numpy().astype(np.float32).reshape(-1, 1)
        if len(intensity) == len(xyz):
            return np.concatenate([xyz, intensity], axis=1)
    return xyz


def fit_to_model_input(image: np.ndarray, limits: Limits) -> tuple[np.ndarray, tuple[int, int] | None]:
    """The image area-resized to the model input (as the model's preprocessing would do), and its
    original (width, height); unchanged, with None, when it is not larger than the input."""
    if limits.resize_to is None:
        return image, None
    width, height = limits.resize_to
    source = (int(image.shape[1]), int(image.shape[0]))
    if source[0] <= width and source[1] <= height:
        return image, None
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA), source


def decode_frame(
    image_bytes: bytes, points_bytes: bytes, points_filename: str | None, limits: Limits
) -> DecodedFrame:
    image, source_size = fit_to_model_input(decode_image(image_bytes, limits), limits)
    points, dropped = decode_points(points_bytes, points_filename, limits)
    return DecodedFrame(image, points, frame_sha256(image_bytes, points_bytes), dropped, source_size)
