"""Figures for docs/SYNTHTOWN.md: the same place in every condition (camera + LiDAR bird's-eye view)
and a top-down town map with the route.

    python -m synth.figures --seed 7 --out docs/img/synthtown [--frames 120] [--places 40,95]
    python -m synth.figures --hard --seed 3001 --out docs/img/synthtown --places 18 --twins 18,90,54,100
    python -m synth.figures --seed 3001 --places 40 --degradations "lidar-beams=8;cam-jpeg=5"  # only that

Renders in memory (nothing else is written) and saves small PNGs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from sensordata.frame import CONDITIONS, Dataset
from sensordata.geometry import pose_distance
from synth.generate import SynthTown, synthtown_dataset

BEV_RANGE_M = 40.0


def bev_image(points: np.ndarray, width: int = 320, height: int = 240, half_range_m: float = BEV_RANGE_M):
    """LiDAR bird's-eye view (x forward = up, ±``half_range_m`` vertically), coloured by height (red =
    ground, blue = high), brightness by intensity."""
    img = np.full((height, width, 3), 12, np.uint8)
    xyz = points[:, :3]
    scale = height / (2 * half_range_m)
    col = (width / 2 - xyz[:, 1] * scale).astype(int)
    row = (height / 2 - xyz[:, 0] * scale).astype(int)
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    z = np.clip((xyz[inside, 2] + 1.8) / 12.0, 0, 1)
    hue = (z * 120).astype(np.uint8)  # OpenCV hue 0..180: red (ground) → blue (high)
    val = (110 + 145 * np.clip(points[inside, 3] * 2.0, 0, 1)).astype(np.uint8)
    hsv = np.stack([hue, np.full_like(hue, 230), val], 1)[None]
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]
    order = np.argsort(xyz[inside, 2])  # higher points drawn last
    img[row[inside][order], col[inside][order]] = rgb[order]
    cv2.circle(img, (width // 2, height // 2), 3, (255, 255, 255), -1)
    return img


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def condition_grid(dataset: Dataset, db_index: int, scale: float = 0.625) -> np.ndarray:
    """Columns = the database frame then the nearest frame of each query run; rows = camera, LiDAR BEV."""
    db = dataset.database_runs[0]
    columns = []
    for run in [db, *dataset.query_runs]:
        i = db_index if run is db else int(np.argmin(pose_distance(run.poses, db.poses[db_index])))
        frame = run[i]
        d = float(pose_distance(run.poses[i], db.poses[db_index]))
        h, w = frame.image.shape[:2]
        size = (round(w * scale), round(h * scale))
        cam = cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA)
        bev = cv2.resize(bev_image(frame.points, w, h), size, interpolation=cv2.INTER_AREA)
        columns.append(
            np.concatenate(
                [
                    label(cam, run.condition if run is not db else "database (sun)"),
                    label(bev, f"{len(frame.points)} pts {d:.1f} m"),
                ]
            )
        )
    return np.concatenate(columns, axis=1)


def place_strip(dataset: Dataset, db_indices: list[int], scale: float = 0.625) -> np.ndarray:
    """Columns = database frames ``db_indices`` (e.g. the same offset on faces that share a lot plan or a
    façade look); rows = camera, LiDAR BEV. Shows what each sensor alone can and cannot tell apart."""
    db = dataset.database_runs[0]
    columns = []
    for i in db_indices:
        frame = db[i]
        h, w = frame.image.shape[:2]
        size = (round(w * scale), round(h * scale))
        cam = cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA)
        bev = cv2.resize(bev_image(frame.points, w, h), size, interpolation=cv2.INTER_AREA)
        columns.append(np.concatenate([label(cam, f"place {i}"), label(bev, f"{len(frame.points)} pts")]))
    return np.concatenate(columns, axis=1)


def degradation_strip(frame, specs: list[str], seed: int = 0, scale: float = 0.5) -> np.ndarray:
    """Columns = one query frame clean, then under each degradation spec (sensordata/degrade.py)."""
    from sensordata.degrade import parse_spec

    columns = []
    for text in ["", *specs]:
        spec = parse_spec(text)
        image = spec.image(frame.image, seed, frame.run, frame.index)
        points = spec.points(frame.points, seed, frame.run, frame.index)
        h, w = image.shape[:2]
        size = (round(w * scale), round(h * scale))
        cam = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        bev = cv2.resize(bev_image(points, w, h), size, interpolation=cv2.INTER_AREA)
        columns.append(np.concatenate([label(cam, spec.text or "clean"), label(bev, f"{len(points)} pts")]))
    return np.concatenate(columns, axis=1)


def town_map(synth: SynthTown, size: int = 560) -> np.ndarray:
    """Top view: roads grey, buildings by façade style colour, trees green, route magenta."""
    lo, hi = synth.town.bounds
    scale = size / float(np.max(hi - lo))
    img = np.full((size, size, 3), (70, 92, 46), np.uint8)
    mesh = synth.town.scene_mesh("summer", "map")
    tri = mesh.vertices[mesh.triangles]
    order = np.argsort(tri[:, :, 2].max(1))
    for t in order:
        if tri[t, :, 2].max() - tri[t, :, 2].min() > 0.5:  # walls: seen edge-on from above
            continue
        pts = ((tri[t, :, :2] - lo) * scale).astype(np.int32)
        pts[:, 1] = size - 1 - pts[:, 1]
        colour = tuple(int(c * 255) for c in mesh.albedo[t])
        cv2.fillConvexPoly(img, pts, colour)
    route = ((synth.route.points - lo) * scale).astype(np.int32)
    route[:, 1] = size - 1 - route[:, 1]
    cv2.polylines(img, [route], False, (230, 40, 200), 2, cv2.LINE_AA)
    return img


def save_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", default="docs/img/synthtown")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--places", default="30,95", help="database frame indices to show")
    parser.add_argument("--hard", action="store_true", help="the hard tier (file names get a hard_ prefix)")
    parser.add_argument("--twins", help="database frame indices shown side by side (hard_places.png)")
    parser.add_argument(
        "--degradations",
        help="';'-separated degrade specs shown on q_sun frame --places[0] (degradations.png)",
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    prefix = "hard_" if args.hard else ""
    places = [int(p) for p in args.places.split(",")]
    if args.degradations:
        frame = synthtown_dataset(args.seed, args.frames, ("sun",), hard=args.hard).run("q_sun")[places[0]]
        strip = degradation_strip(frame, [t for t in args.degradations.split(";") if t.strip()])
        save_png(out / f"{prefix}degradations.png", strip)
        print(f"figure written to {out / f'{prefix}degradations.png'}")
        return 0
    dataset = synthtown_dataset(args.seed, args.frames, CONDITIONS, hard=args.hard)
    for k in places:
        grid = condition_grid(dataset, k)
        half = cv2.resize(
            grid, (grid.shape[1] * 3 // 4, grid.shape[0] * 3 // 4), interpolation=cv2.INTER_AREA
        )
        save_png(out / f"{prefix}place_{k:03d}_conditions.png", half)
    if args.twins:
        save_png(out / f"{prefix}places.png", place_strip(dataset, [int(p) for p in args.twins.split(",")]))
    save_png(out / f"{prefix}town_map.png", town_map(SynthTown.plan(args.seed, args.frames, hard=args.hard)))
    print(f"figures written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
