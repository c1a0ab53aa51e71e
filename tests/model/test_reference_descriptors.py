"""Every shipped checkpoint gives bit-identical descriptors on fixed frames: the evidence that a change
which should not touch behaviour (a refactor, a moved module) did not.

The frames are the example query (examples/), with and without its rig, and two SynthTown frames
rendered on the fly; their input bytes are pinned by sha256, so a changed renderer fails as "input
changed", not as a model change. Descriptors are computed on one thread: float sums split over
threads round differently (last-bit differences between 1 and 2 threads). Regenerate the references
(only when a change of the model's output is intended) with:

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


def test_reference_inputs_unchanged(frames):
    stored = json.loads((REFERENCE_DIR / "frames.json").read_text())
    assert [f[0] for f in frames] == [entry["name"] for entry in stored]
    for (name, image, points, _), entry in zip(frames, stored, strict=True):
        assert input_digest(image, points) == entry["sha256"], f"input frame {name} changed (not the model)"


@pytest.mark.parametrize("checkpoint", CHECKPOINTS)
def test_shipped_checkpoint_descriptors_bit_identical(checkpoint, frames):
    expected = np.load(REFERENCE_DIR / f"{checkpoint}.npy")
    got = descriptors(checkpoint, frames)
    assert got.dtype == expected.dtype and got.shape == expected.shape
    assert np.array_equal(got, expected), f"{checkpoint}: max |diff| {np.abs(got - expected).max()}"


def write_references() -> None:
    frames = reference_frames()
    REFERENCE_DIR.mkdir(exist_ok=True)
    entries = [{"name": f[0], "sha256": input_digest(f[1], f[2]), "rig": f[3] is not None} for f in frames]
    (REFERENCE_DIR / "frames.json").write_text(json.dumps(entries, indent=2) + "\n")
    for checkpoint in CHECKPOINTS:
        np.save(REFERENCE_DIR / f"{checkpoint}.npy", descriptors(checkpoint, frames))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="rewrite the stored reference descriptors")
    if parser.parse_args().write:
        write_references()
