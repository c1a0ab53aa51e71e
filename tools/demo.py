"""`prfusion serve --demo` (what `make serve` runs): dev keys, a demo map section, a ready curl line.

On first start the keys are generated into ``<data_dir>/keys`` (mode 0600) and a small SynthTown
database run is enrolled as section ``demo``; later starts reuse both.
"""

from __future__ import annotations

import logging
import os
import secrets
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from index.types import PlaceRecord
from service.decode import frame_sha256
from service.settings import ROLES, parse_keys
from service.state import ServiceState
from service.thumbnails import save_thumbnails

log = logging.getLogger("prfusion.tools")
DEMO_SECTION = "demo"
DEMO_SEED = 7
DEMO_FRAMES = 32
EXAMPLES_DIR = Path(__file__).resolve().parent.parent / "examples"


def ensure_dev_keys(path: Path) -> tuple[dict[str, str], bool]:
    """role -> token from ``path``, creating it (0600, one ``role:token`` per line) if missing."""
    if path.exists():
        table = parse_keys(path.read_text(), str(path))
        return {role: token for token, role in table.items()}, False
    path.parent.mkdir(parents=True, exist_ok=True)
    tokens = {role: f"{role[:3]}_{secrets.token_urlsafe(24)}" for role in ROLES}
    text = "# dev keys made by `prfusion serve --demo`; do not use in production\n"
    text += "".join(f"{role}:{token}\n" for role, token in tokens.items())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    return tokens, True


def enroll_demo_section(state: ServiceState, seed: int = DEMO_SEED, frames: int = DEMO_FRAMES) -> int:
    """Render a small SynthTown database run and enroll it as section ``demo`` (skipped if present)."""
    store, embedder = state.store, state.embedder
    existing = dict(state.store_pool.submit(store.sections).result())
    if existing.get(DEMO_SECTION):
        return 0
    from sensordata.synthtown_layout import encode_png
    from synth.generate import synthtown_dataset

    started = time.perf_counter()
    dataset = synthtown_dataset(seed, frames=frames, conditions=("sun",))
    run = next(r for r in dataset.runs if r.role == "database")
    records: list[PlaceRecord] = []
    previews: list[tuple[str, str, str, np.ndarray]] = []  # for the console's thumbnails
    batch: list = []
    for i in tqdm(range(len(run)), desc="demo map", unit="frame", file=sys.stderr):
        frame = run[i]
        points = np.ascontiguousarray(frame.points, dtype="<f4")
        sha = frame_sha256(encode_png(frame.image), points.tobytes())
        batch.append((frame, points, sha))
        if len(batch) == 8 or i == len(run) - 1:
            calib = dataset.calib if embedder.uses_calibration else None
            descriptors = embedder.embed(
                [f.image for f, _, _ in batch], [p for _, p, _ in batch], [calib] * len(batch), is_map=True
            )
            for (f, _, sha_i), descriptor in zip(batch, descriptors, strict=True):
                records.append(
                    PlaceRecord(
                        place_id=f"demo-{f.index:06d}",
                        section=DEMO_SECTION,
                        x=f.x,
                        y=f.y,
                        z=f.z,
                        yaw=f.yaw,
                        descriptor=descriptor,
                        frame_sha256=sha_i,
                        tags={"run": run.name, "town_seed": str(seed)},
                    )
                )
                previews.append((records[-1].place_id, DEMO_SECTION, sha_i, f.image))
            batch = []
    state.store_pool.submit(store.add, records).result()
    save_thumbnails(state.thumbnails, previews)
    log.info(
        "demo section enrolled",
        extra={
            "event": "demo_enrolled",
            "places": len(records),
            "seconds": round(time.perf_counter() - started, 1),
        },
    )
    return len(records)


def curl_query(host: str, port: int, token_var: str = "READER_TOKEN") -> str:
    image = EXAMPLES_DIR / "query.png"
    points = EXAMPLES_DIR / "query.bin"
    return (
        f'curl -s -H "Authorization: Bearer ${token_var}" '
        f"-F image=@{_relative(image)} -F points=@{_relative(points)} "
        f'-F \'meta={{"k": 3, "section": "{DEMO_SECTION}"}}\' http://{host}:{port}/v1/query'
    )


def _relative(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def banner(tokens: dict[str, str], keys_path: Path, created: bool, host: str, port: int) -> str:
    lines = [
        "",
        f"PRFusion demo service on http://{host}:{port}  (API docs: http://{host}:{port}/docs)",
        f"operator console: http://{host}:{port}/  (sign in with a key below)",
        f"dev keys {'generated into' if created else 'read from'} {keys_path} (mode 0600):",
        *(f"  {role:<8} {tokens.get(role, '(none)')}" for role in ROLES),
        "",
        "query the demo map once /readyz says ready:",
        f"  export READER_TOKEN={tokens.get('reader', '')}",
        f"  {curl_query(host, port)}",
        "",
    ]
    return "\n".join(lines)
