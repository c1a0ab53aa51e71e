"""On-board extractor against the server, per checkpoint: the issue-23 acceptance as one command.

    python -m evaluation.onboard_check --onnx-root var/onnx [--checkpoints a.pt,b.pt] [--town 3003]
        [--frames 25] [--out report.json]

For every checkpoint (default: every shipped one) it exports ``--onnx-root/<stem>`` if missing,
renders ``--frames`` database and as many query frames of a held-out SynthTown town, asks the
server's ``POST /v1/descriptors`` for every frame (the real app, in-process over ASGI, default rig),
and runs ``onboard.Extractor`` on the same frames at 1 and 2 onnxruntime threads, twice each. It
reports the max abs difference to the server, whether repeats are identical, and whether every
query's top-1 database frame (exact L2 over the server's database descriptors) is the same with the
extractor's query descriptors as with the server's.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from client import _files, frame_payload
from model.checkpoint import CHECKPOINT_DIR

READER_TOKEN = "onboard-check-reader"


def town_frames(seed: int, frames: int) -> tuple[list, list]:
    """(database, query) lists of (image, points): the first database run and the first query run of
    another condition, ``frames`` each."""
    from synth.generate import synthtown_dataset

    dataset = synthtown_dataset(seed, frames=frames, conditions=("sun", "night"))
    database = next(r for r in dataset.runs if r.role == "database")
    query = next(r for r in dataset.runs if r.role == "query" and r.condition != database.condition)
    as_pairs = [(f.image, f.points) for f in (database[i] for i in range(frames))]
    return as_pairs, [(f.image, f.points) for f in (query[i] for i in range(frames))]


def server_descriptors(checkpoint: Path, frames: list) -> np.ndarray:
    """Each frame's descriptor from the service's /v1/descriptors (default rig)."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as data_dir:
        settings = Settings(data_dir=Path(data_dir), checkpoint=checkpoint, api_keys=f"reader:{READER_TOKEN}")
        with TestClient(create_app(settings)) as http:
            headers = {"Authorization": f"Bearer {READER_TOKEN}"}
            for _ in range(600):  # the workers load the model in the background
                if http.get("/readyz").status_code == 200:
                    break
                time.sleep(0.5)
            out = []
            for image, points in frames:
                files = _files([frame_payload(image, points)], [{}])
                answer = http.post("/v1/descriptors", files=files, headers=headers)
                answer.raise_for_status()
                out.append(np.asarray(answer.json()["descriptor"], np.float32))
    return np.stack(out)


def top1(database: np.ndarray, queries: np.ndarray) -> np.ndarray:
    d2 = ((queries[:, None, :].astype(np.float64) - database[None, :, :]) ** 2).sum(-1)
    return d2.argmin(axis=1)


def check(checkpoint: Path, onnx_dir: Path, database: list, queries: list) -> dict:
    from onboard import Extractor

    frames = database + queries
    server = server_descriptors(checkpoint, frames)
    server_top1 = top1(server[: len(database)], server[len(database) :])
    result: dict = {"checkpoint": checkpoint.name, "frames": len(frames), "queries": len(queries)}
    for threads in (1, 2):
        extractor = Extractor(onnx_dir, threads=threads)
        runs = [np.stack([extractor.descriptor(i, p) for i, p in frames]) for _ in range(2)]
        mine = runs[0]
        result[f"threads_{threads}"] = {
            "max_abs_diff": float(np.abs(mine - server).max()),
            "repeat_identical": bool(np.array_equal(runs[0], runs[1])),
            "top1_identical": int(
                (top1(server[: len(database)], mine[len(database) :]) == server_top1).sum()
            ),
        }
    return result


def request_bytes(onnx_dir: Path, image_path: Path, points_path: Path) -> dict:
    """Request body sizes of one query both ways, as the client builds them (multipart frame upload
    with its meta; descriptor JSON from the extractor)."""
    import cv2
    import httpx

    from client import _query_meta, descriptor_request
    from onboard import Extractor

    image_bytes, points_bytes = image_path.read_bytes(), points_path.read_bytes()
    files = _files([frame_payload(image_bytes, points_bytes)], [_query_meta(5, "demo", None)])
    by_frame = httpx.Request("POST", "http://server/v1/query", files=files)
    image = cv2.cvtColor(cv2.imread(str(image_path)), cv2.COLOR_BGR2RGB)
    points = np.frombuffer(points_bytes, "<f4").reshape(-1, 4)
    descriptor = Extractor(onnx_dir, threads=1).descriptor(image, points)
    by_descriptor = httpx.Request(
        "POST", "http://server/v1/query/descriptor", **descriptor_request(descriptor, 5, "demo")
    )
    return {
        "image_bytes": len(image_bytes),
        "points_bytes": len(points_bytes),
        "query_by_frame_body_bytes": len(by_frame.read()),
        "query_by_descriptor_body_bytes": len(by_descriptor.read()),
        "descriptor_float32_bytes": int(descriptor.nbytes),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.onboard_check", description=__doc__)
    parser.add_argument("--onnx-root", type=Path, default=Path("var/onnx"))
    parser.add_argument("--checkpoints", help="comma-separated .pt paths (default: every shipped one)")
    parser.add_argument("--town", type=int, default=3003, help="held-out SynthTown seed")
    parser.add_argument("--frames", type=int, default=25, help="database frames (and as many queries)")
    parser.add_argument("--out", type=Path, help="also write the report here as JSON")
    parser.add_argument(
        "--bytes-only",
        action="store_true",
        help="only the request sizes of examples/query.* both ways (with --onnx-root/prfusion++)",
    )
    args = parser.parse_args(argv)
    if args.bytes_only:
        examples = Path(__file__).resolve().parent.parent / "examples"
        sizes = request_bytes(args.onnx_root / "prfusion++", examples / "query.png", examples / "query.bin")
        print(json.dumps(sizes))
        return 0
    checkpoints = (
        [Path(p) for p in args.checkpoints.split(",")]
        if args.checkpoints
        else sorted(CHECKPOINT_DIR.glob("*.pt"))
    )
    database, queries = town_frames(args.town, args.frames)
    report = {"town": args.town, "results": []}
    for checkpoint in checkpoints:
        onnx_dir = args.onnx_root / checkpoint.stem
        if not (onnx_dir / "preprocess.json").is_file():
            from model.export import export_onnx
            from service.frames import rig_calibration

            export_onnx(checkpoint, onnx_dir, rig_calibration(None, None), verify=False)
        result = check(checkpoint, onnx_dir, database, queries)
        report["results"].append(result)
        print(json.dumps(result), flush=True)
    ok = all(
        r[f"threads_{t}"]["max_abs_diff"] <= 1e-4
        and r[f"threads_{t}"]["repeat_identical"]
        and r[f"threads_{t}"]["top1_identical"] == r["queries"]
        for r in report["results"]
        for t in (1, 2)
    )
    report["acceptance_holds"] = ok
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"acceptance {'holds' if ok else 'FAILS'}: {len(report['results'])} checkpoints, town {args.town}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
