"""bf16 autocast behind the ``precision`` setting (issue 23): unit-length descriptors close to fp32, the
same ranking on the served default model, and fp32 left exactly as it was."""

from __future__ import annotations

import numpy as np
import pytest

from model.checkpoint import DEFAULT_CHECKPOINT
from model.embedder import PRECISIONS, Embedder
from tests.helpers.frames import synthetic_frame


def test_unknown_precision_is_refused(tiny_checkpoint):
    with pytest.raises(ValueError, match="precision must be one of fp32, bf16"):
        Embedder.load(tiny_checkpoint, precision="fp16")


@pytest.mark.parametrize("precision", PRECISIONS)
def test_descriptors_are_unit_length_in_every_precision(precision, tiny_checkpoint, calib):
    embedder = Embedder.load(tiny_checkpoint, precision=precision)
    image, points = synthetic_frame(0)
    out = embedder.embed([image, image], [points, points], [calib, None])
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-6)


def test_fp32_is_the_default_and_bf16_stays_close_on_the_shipped_model(calib):
    frames = [synthetic_frame(seed) for seed in range(6)]
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    fp32 = Embedder.load(DEFAULT_CHECKPOINT)
    assert fp32.precision == "fp32"
    bf16 = Embedder.load(DEFAULT_CHECKPOINT, precision="bf16")
    a = fp32.embed(images, points, [calib] * len(frames))
    b = bf16.embed(images, points, [calib] * len(frames))
    assert not np.array_equal(a, b)  # autocast really ran
    assert float(np.abs(a - b).max()) < 2e-2
    assert float((a * b).sum(1).min()) > 0.999  # cosine similarity per frame

    # the same nearest neighbour for every frame among the others
    def nearest(d):
        dist = ((d[:, None] - d[None]) ** 2).sum(-1) + np.eye(len(d)) * 9
        return dist.argmin(1)

    assert np.array_equal(nearest(a), nearest(b))


def test_bf16_runs_every_image_branch_and_the_missing_sensor_path(tmp_path, calib):
    """The issue-20 recipe (EfficientNet-Lite0, missing-sensor path, block weights) under autocast: the NDM's
    scatter once mixed a float32 softmax into a bfloat16 adjacency."""
    from model.checkpoint import init_checkpoint

    path = tmp_path / "robust.pt"
    init_checkpoint(path, "prfusion++-robust", seed=0)
    image, points = synthetic_frame(0)
    embedder = Embedder.load(path, precision="bf16")
    out = embedder.embed([image, image, None], [points, None, points], [calib] * 3)
    assert out.shape[0] == 3 and np.all(np.isfinite(out))


def test_bf16_without_native_support_says_so_at_load(tiny_checkpoint, monkeypatch, caplog):
    """An AVX2-only CPU emulates bfloat16 (~8x slower than fp32, docs/BENCHMARKS.md): the operator is told."""
    from model import embedder as embedder_module

    monkeypatch.setattr(embedder_module, "native_bf16", lambda device: False)
    with caplog.at_level("WARNING", logger="prfusion.model"):
        Embedder.load(tiny_checkpoint, precision="fp32")
    assert not caplog.records
    with caplog.at_level("WARNING", logger="prfusion.model"):
        Embedder.load(tiny_checkpoint, precision="bf16")
    assert any("PRFUSION_PRECISION=fp32" in r.getMessage() for r in caplog.records)
