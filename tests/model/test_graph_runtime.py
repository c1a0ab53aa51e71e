"""``Embedder.use_graph``: two-sensor queries on an onnxruntime export, every other frame in torch, one
answer in the caller's order either way."""

from __future__ import annotations

import numpy as np
import pytest

from model.checkpoint import init_checkpoint
from model.embedder import Embedder
from model.graph import ExportedGraph
from tests.helpers.frames import synthetic_frame
from tests.helpers.service import TINY_ROBUST

# The session fixture exports a graph: tens of seconds of tracing.
pytestmark = pytest.mark.slow


@pytest.fixture
def embedders(tiny_robust_export):
    """(torch only, graph-backed) embedders of one checkpoint, and how many frames the graph ran."""
    checkpoint, export = tiny_robust_export
    plain = Embedder.load(checkpoint)
    backed = Embedder.load(checkpoint)
    backed.use_graph(export, threads=1)
    ran: list[int] = []
    run = backed.graph.run

    def counting(frames):
        ran.append(len(frames))
        return run(frames)

    backed.graph.run = counting
    return plain, backed, ran


def _frames(n: int = 4):
    return [synthetic_frame(seed, n_points=1500 + 500 * seed) for seed in range(n)]


def test_two_sensor_queries_run_on_the_graph(embedders, calib):
    plain, backed, ran = embedders
    frames = _frames()
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    calibs = [calib, None, calib, calib]  # a frame without a rig: no local fusion, in the graph as well
    want = plain.embed(images, points, calibs)
    got = backed.embed(images, points, calibs)
    assert ran == [4]
    assert backed.runtime == "onnxruntime" and plain.runtime == "torch"
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert not np.array_equal(got[0], got[2])


def test_one_sensor_queries_and_map_frames_stay_in_torch(embedders, calib):
    """The graph was traced on two-sensor queries: the missing-sensor path and a map frame's fixed
    block weights are other branches, so those frames are answered by torch, exactly as without it."""
    plain, backed, ran = embedders
    (image, points), (image2, points2) = _frames(2)
    images, scans = [image, None, image2, image], [points, points2, None, points]
    maps = [False, False, False, True]
    want = plain.embed(images, scans, [calib] * 4, is_map=maps)
    got = backed.embed(images, scans, [calib] * 4, is_map=maps)
    assert ran == [1]  # the first frame only
    np.testing.assert_array_equal(got[1:], want[1:])
    np.testing.assert_allclose(got[0], want[0], atol=1e-5)


def test_batches_larger_than_max_batch_keep_their_order(embedders, calib):
    plain, backed, ran = embedders
    frames = _frames(3) * 4  # 12 frames, the graph runs them 8 + 4
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    scans = [None if i % 5 == 4 else p for i, p in enumerate(points)]
    want = plain.embed(images, scans, [calib] * len(frames))
    got = backed.embed(images, scans, [calib] * len(frames))
    assert sum(ran) == sum(s is not None for s in scans) and max(ran) <= backed.max_batch
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_an_export_of_another_checkpoint_is_refused(tiny_robust_export, tmp_path):
    _, export = tiny_robust_export
    other = tmp_path / "other.pt"
    init_checkpoint(other, "prfusion++", overrides=TINY_ROBUST, seed=1)
    with pytest.raises(ValueError, match=r"holds an export of checkpoint .* export it again"):
        Embedder.load(other).use_graph(export)


def test_bf16_and_a_missing_export_are_refused(tiny_robust_export, tmp_path):
    checkpoint, export = tiny_robust_export
    with pytest.raises(ValueError, match="computes in fp32, not in bf16"):
        Embedder.load(checkpoint, precision="bf16").use_graph(export)
    with pytest.raises(ValueError, match="is not a `prfusion export onnx` directory"):
        Embedder.load(checkpoint).use_graph(tmp_path)


def test_accepts_only_two_sensor_queries(tiny_robust_export, calib):
    checkpoint, _ = tiny_robust_export
    embedder = Embedder.load(checkpoint)
    image, points = synthetic_frame(0)
    assert ExportedGraph.accepts(embedder.prepare(image, points, calib))
    assert ExportedGraph.accepts(embedder.prepare(image, points, None))
    assert not ExportedGraph.accepts(embedder.prepare(image, None, calib))
    assert not ExportedGraph.accepts(embedder.prepare(None, points, calib))
    assert not ExportedGraph.accepts(embedder.prepare(image, points, calib, is_map=True))
