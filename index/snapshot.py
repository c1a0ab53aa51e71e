"""The on-disk snapshot of the FAISS index: a checked header plus the serialised index bytes.

The snapshot is only a cache of what SQLite holds, so the reader's job is to *refuse* anything it
cannot trust (missing, truncated, bit-flipped, written for another store) and let the store rebuild.

Layout (little-endian)::

    MAGIC (8 bytes) | format version u32 | header length u32 | payload length u64
    | sha256(header_json || payload) (32 bytes) | header_json (UTF-8) | payload

``header_json`` holds dim, checkpoint sha256, the store's id, last seq, index type and parameters.
The checksum covers the header as well as the payload, so a flipped digit in ``last_seq`` is caught
as surely as a damaged index.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = b"PRFIDX\x00\x01"
FORMAT_VERSION = 1
_PREFIX = struct.Struct("<8sIIQ32s")


class SnapshotError(Exception):
    """The snapshot cannot be used; the message says why (logged before the store rebuilds)."""


@dataclass(frozen=True)
class SnapshotHeader:
    """What a snapshot claims about itself; checked against the store before its index is used."""

    dim: int
    checkpoint_sha256: str
    store_id: str  # random id of the SQLite database the snapshot was made from
    last_seq: int
    index_type: str
    params: dict[str, Any]
    created_at: float


def write_snapshot(path: Path, header: SnapshotHeader, payload: bytes | memoryview | np.ndarray) -> None:
    """Write atomically: temp file in the same directory, fsync, rename over ``path``, fsync the dir.

    A crash at any point leaves either the old snapshot or the new one at ``path``, never a mix; a
    failed write removes its temp file, a crash may leave one, removed by :func:`remove_stale_temps`.
    ``payload`` is written from its buffer (no copy: a large index is gigabytes).
    """
    body = memoryview(payload).cast("B")
    header_json = json.dumps(header.__dict__, sort_keys=True).encode()
    hasher = hashlib.sha256(header_json)
    hasher.update(body)
    prefix = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(header_json), body.nbytes, hasher.digest())
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            handle.write(prefix)
            handle.write(header_json)
            handle.write(body)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:  # disk full, I/O error: do not leave a partial temp file taking the space
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def read_snapshot(path: Path) -> tuple[SnapshotHeader, memoryview]:
    """Read and verify a snapshot; raises :class:`SnapshotError` naming the first problem found.

    The payload comes back as a view into the file's bytes (no second copy of a large index).
    """
    try:
        blob = path.read_bytes()
    except FileNotFoundError as exc:
        raise SnapshotError(f"no snapshot at {path}") from exc
    except OSError as exc:
        raise SnapshotError(f"cannot read snapshot {path}: {exc}") from exc
    if len(blob) < _PREFIX.size:
        raise SnapshotError(f"snapshot {path} is truncated ({len(blob)} bytes, header needs {_PREFIX.size})")
    magic, version, header_len, payload_len, checksum = _PREFIX.unpack_from(blob)
    if magic != MAGIC:
        raise SnapshotError(f"snapshot {path} is not a PRFusion index snapshot (bad magic {magic!r})")
    if version != FORMAT_VERSION:
        raise SnapshotError(f"snapshot {path} has format version {version}, this code reads {FORMAT_VERSION}")
    expected = _PREFIX.size + header_len + payload_len
    if len(blob) != expected:
        raise SnapshotError(
            f"snapshot {path} is truncated or padded ({len(blob)} bytes, expected {expected})"
        )
    body = memoryview(blob)[_PREFIX.size :]
    if hashlib.sha256(body).digest() != checksum:
        raise SnapshotError(f"snapshot {path} fails its checksum (corrupted)")
    try:
        fields = json.loads(bytes(body[:header_len]).decode())
        header = SnapshotHeader(**fields)
    except (ValueError, TypeError) as exc:  # checksum passed, so this is a writer bug, not damage
        raise SnapshotError(f"snapshot {path} has an unreadable header: {exc}") from exc
    return header, body[header_len:]


def remove_stale_temps(path: Path) -> int:
    """Delete temp files left by a writer that died mid-snapshot; returns how many were removed."""
    removed = 0
    for tmp in path.parent.glob(f"{path.name}.tmp-*"):
        try:
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def fsync_dir(directory: Path) -> None:
    """fsync a directory so a rename inside it survives power loss (no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
