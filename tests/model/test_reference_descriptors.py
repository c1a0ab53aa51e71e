"""Every shipped checkpoint gives bit-identical descriptors on fixed frames: the evidence that a change
which should not touch behaviour (a refactor, a moved module) did not.

The frames are the example query (examples/), with and without its rig, and two SynthTown frames
rendered on the fly; their input bytes are pinned by sha256, so a changed renderer fails as "input
changed", not as a model change. Descriptors are computed on one thread: float sums split over
threads round differently (last-bit differences between 1 and 2 threads).

Bit-identity holds on the CPU kind the references were written on (``host.json``: torch's CPU
capability, e.g. AVX512). On another kind, oneDNN's kernels and numpy's vectorised maths round
differently: the renderer's frames come out with other bytes (those rows are not compared) and the
descriptors of the fixed example frames differ by ~1e-7 (measured on an AVX2 host: <= 9e-8), so there
they must agree within ``FOREIGN_CPU_ATOL``. Regenerate the references (only when a change of the
model's output is intended) with:

    python tests/model/test_reference_descriptors.py --write
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from model.checkpoint import CHECKPOINT_DIR
from model.embedder import Embedder
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from synth.generate import synthtown_dataset

REPO_ROOT = Path(__file__).resolve().parents[2]
REFERENCE_DIR = Path(__file__).resolve().parent / "reference_descriptors"
CHECKPOINTS = sorted(p.stem for p in CHECKPOINT_DIR.glob("*.pt"))
FOREIGN_CPU_ATOL = 1e-6  # a real change of the model moves descriptors by far more


def cpu_kind() -> str:
    return torch.backends.cpu.get_cpu_capability()


def reference_cpu_kind() -> str | None:
    """The CPU kind the references were written on; None for references older than host.json."""
    path = REFERENCE_DIR / "host.json"
    return json.loads(path.read_text())["cpu_capability"] if path.exists() else None


def same_cpu_kind(rows: list[bool]) -> bool:
    """Whether this CPU is the references' kind; for references without host.json, whether the renderer
    reproduced every pinned frame here (it does not on another kind)."""
    recorded = reference_cpu_kind()
    return recorded == cpu_kind() if recorded is not None else all(rows)


def reference_frames() -> list[tuple[str, np.ndarray, np.ndarray, object]]:
    """(name, image RGB, points N×4, calibration or None) of the fixed frames, in a fixed order."""
    bgr = cv2.imread(str(REPO_ROOT / "examples" / "query.png"), cv2.IMREAD_COLOR)
    example_image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    example_points = np.fromfile(REPO_ROOT / "examples" / "query.bin", dtype="<f4").reshape(-1, 4)
    town = synthtown_dataset(3, frames=8, conditions=("night",))
    database, query = town.run("db_sun")[2], town.run("q_night")[5]
    return [
        ("example", example_image, example_points, SYNTHTOWN_CALIBRATION),
        ("example-no-rig", example_image, example_points, None),
        ("synthtown-3-db_sun-2", database.image, database.points, SYNTHTOWN_CALIBRATION),
        ("synthtown-3-q_night-5", query.image, query.points, SYNTHTOWN_CALIBRATION),
    ]


def input_digest(image: np.ndarray, points: np.ndarray) -> str:
    digest = hashlib.sha256(np.ascontiguousarray(image, dtype=np.uint8).tobytes())
    digest.update(np.ascontiguousarray(points, dtype="<f4").tobytes())
    return digest.hexdigest()


def descriptors(checkpoint: str, frames) -> np.ndarray:
    """The checkpoint's descriptors of ``frames``, on one thread (restored afterwards)."""
    embedder = Embedder.load(CHECKPOINT_DIR / f"{checkpoint}.pt")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return embedder.embed([f[1] for f in frames], [f[2] for f in frames], [f[3] for f in frames])
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def frames():
    return reference_frames()


def pinned_rows(frames) -> list[bool]:
    """Per frame: whether its input bytes are the pinned ones."""
    stored = json.loads((REFERENCE_DIR / "frames.json").read_text())
    assert [f[0] for f in frames] == [entry["name"] for entry in stored]
    return [input_digest(f[1], f[2]) == entry["sha256"] for f, entry in zip(frames, stored, strict=True)]


def test_reference_inputs_unchanged(frames):
    rows = pinned_rows(frames)
    changed = [f[0] for f, same in zip(frames, rows, strict=True) if not same]
    assert not [name for name in changed if name.startswith("example")], "the example files changed"
    if changed and reference_cpu_kind() is not None and not same_cpu_kind(rows):
        pytest.skip(
            f"{', '.join(changed)} render differently on this CPU ({cpu_kind()}) than where the "
            f"references were written ({reference_cpu_kind()}): vectorised maths rounds differently"
        )
    if changed and reference_cpu_kind() is None and not [n for n in changed if not n.startswith("synthtown")]:
        pytest.skip(
            f"{', '.join(changed)} render differently here ({cpu_kind()}); the references' CPU kind is "
            "not recorded (host.json), so this may be another CPU kind rather than a renderer change"
        )
    assert not changed, f"input frames {changed} changed (not the model)"


@pytest.mark.parametrize("checkpoint", CHECKPOINTS)
def test_shipped_checkpoint_descriptors_bit_identical(checkpoint, frames):
    expected = np.load(REFERENCE_DIR / f"{checkpoint}.npy")
    got = descriptors(checkpoint, frames)
    assert got.dtype == expected.dtype and got.shape == expected.shape
    pinned = pinned_rows(frames)
    rows = np.array(pinned)  # a frame the renderer drew differently here is not compared
    got, expected = got[rows], expected[rows]
    diff = float(np.abs(got - expected).max())
    if same_cpu_kind(pinned):
        assert np.array_equal(got, expected), f"{checkpoint}: max |diff| {diff}"
    else:
        assert diff <= FOREIGN_CPU_ATOL, f"{checkpoint}: max |diff| {diff} on another CPU kind ({cpu_kind()})"


def write_references() -> None:
    frames = reference_frames()
    REFERENCE_DIR.mkdir(exist_ok=True)
    entries = [{"name": f[0], "sha256": input_digest(f[1], f[2]), "rig": f[3] is not None} for f in frames]
    (REFERENCE_DIR / "frames.json").write_text(json.dumps(entries, indent=2) + "\n")
    (REFERENCE_DIR / "host.json").write_text(json.dumps({"cpu_capability": cpu_kind()}) + "\n")
    for checkpoint in CHECKPOINTS:
        np.save(REFERENCE_DIR / f"{checkpoint}.npy", descriptors(checkpoint, frames))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the stored reference descriptors")
    if parser.parse_args().write:
        write_references()
