"""Place thumbnails: a small JPEG of each enrolled place's camera image, for the console.

Made from the decoded upload at enrolment, kept in :class:`index.thumbnails.ThumbnailStore` (its own
SQLite file in the data directory) and removed with the place or its section. A thumbnail is a
convenience: failing to write one is logged and never fails the enrolment that the store committed.
``PRFUSION_THUMBNAILS=0`` turns them off; ``GET /v1/places/{id}/thumbnail`` then answers 404 saying so.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import cv2
import numpy as np

log = logging.getLogger("prfusion.service")
THUMB_WIDTH, THUMB_HEIGHT = 160, 120
MAX_THUMB_BYTES = 8 * 1024
_QUALITIES = (80, 65, 50, 35, 20)  # first one under MAX_THUMB_BYTES wins


def encode_thumbnail(image_rgb: np.ndarray, width: int = THUMB_WIDTH, height: int = THUMB_HEIGHT) -> bytes:
    """H×W×3 uint8 RGB -> JPEG of at most width×height (aspect kept) and at most MAX_THUMB_BYTES."""
    h, w = image_rgb.shape[:2]
    scale = min(width / w, height / h, 1.0)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    small = cv2.resize(image_rgb, size, interpolation=cv2.INTER_AREA) if scale < 1.0 else image_rgb
    bgr = cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2BGR)
    data = b""
    for quality in _QUALITIES:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("OpenCV failed to encode a JPEG thumbnail")
        data = buf.tobytes()
        if len(data) <= MAX_THUMB_BYTES:
            break
    return data


def save_thumbnails(thumbnails, items: Iterable[tuple[str, str, str, np.ndarray]]) -> int:
    """Encode and store (place_id, section, frame_sha256, image) rows; 0 when off or on failure."""
    if thumbnails is None:
        return 0
    try:
        rows = [(pid, section, sha, encode_thumbnail(image)) for pid, section, sha, image in items]
        return thumbnails.put_many(rows)
    except Exception:  # a preview must never turn a committed enrolment into an error
        log.warning("could not store thumbnails", exc_info=True, extra={"event": "thumbnail_failed"})
        return 0


def open_thumbnails(settings):
    """The thumbnail store of ``settings.data_dir``, or None when turned off or it cannot be opened."""
    if not settings.thumbnails:
        return None
    if settings.store != "embedded":
        # A file in this replica's data directory would not be shared with the other replicas.
        log.info("thumbnails are off: they are kept only beside the embedded store")
        return None
    from index.thumbnails import ThumbnailStore

    try:
        return ThumbnailStore(settings.data_dir)
    except Exception:  # e.g. a read-only data directory: serve without thumbnails, say why
        log.warning("thumbnails are off: cannot open their store", exc_info=True)
        return None
