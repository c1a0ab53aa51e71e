"""`python -m onboard DIR --image frame.png --points scan.bin`: one frame's descriptor as JSON.

``--points``: raw little-endian float32 N×4 (x, y, z, intensity; what the API takes) or a .npy array.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from onboard.extractor import Extractor


def read_image(path: Path) -> np.ndarray:
    """H×W×3 uint8 RGB, decoded as the service decodes uploads (OpenCV, BGR -> RGB)."""
    decoded = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    if decoded is None:
        raise SystemExit(f"{path}: not a decodable image")
    return np.ascontiguousarray(cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB))


def read_points(path: Path) -> np.ndarray:
    if path.suffix == ".npy":
        return np.load(path)
    raw = np.frombuffer(path.read_bytes(), dtype="<f4")
    if raw.size % 4:
        raise SystemExit(f"{path}: {raw.size} float32 values are not N×4")
    return raw.reshape(-1, 4)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m onboard", description=__doc__)
    parser.add_argument("model_dir", type=Path, help="a `prfusion export onnx --out` directory")
    parser.add_argument("--image", type=Path, required=True)
    parser.add_argument("--points", type=Path, required=True)
    parser.add_argument("--threads", type=int, help="onnxruntime threads (default: one per core)")
    args = parser.parse_args(argv)
    extractor = Extractor(args.model_dir, threads=args.threads)
    image, points = read_image(args.image), read_points(args.points)
    start = time.perf_counter()
    descriptor = extractor.descriptor(image, points)
    elapsed_ms = (time.perf_counter() - start) * 1000
    json.dump(
        {
            "descriptor": [float(v) for v in descriptor],
            "dim": int(descriptor.shape[0]),
            "lfm": extractor.rig_for(image, points) is not None,
            "variant": extractor.variant,
            "checkpoint_sha256": extractor.checkpoint_sha256,
            "elapsed_ms": round(elapsed_ms, 2),
        },
        sys.stdout,
    )
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
