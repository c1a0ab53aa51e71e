import json

import numpy as np
import pytest
import torch

from model.checkpoint import file_sha256, init_checkpoint, read_checkpoint
from model.config import VARIANTS, load_config
from model.embedder import Embedder
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY


@pytest.fixture(scope="module")
def tiny_pp(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "pp.pt"
    init_checkpoint(path, "prfusion++", TINY, seed=0)
    return Embedder.load(path)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_builds_and_embeds(variant, tmp_path, calib):
    path = tmp_path / f"{variant}.pt"
    sha = init_checkpoint(path, variant, TINY, seed=1)
    emb = Embedder.load(path)
    assert emb.variant == variant and emb.checkpoint_sha256 == sha == file_sha256(path)
    image, pts = synthetic_frame(0)
    out = emb.embed([image, image], [pts, pts], [calib, None])
    assert out.shape == (2, emb.descriptor_dim) and out.dtype == np.float32
    assert np.all(np.isfinite(out))
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    lfm_variants = {v for v in VARIANTS if v.startswith("prfusion++")} - {"prfusion++-no-lfm"}
    assert emb.uses_calibration == (variant in lfm_variants)


def test_descriptor_dims_follow_the_paper_layout():
    from model.network import descriptor_dim

    assert descriptor_dim(load_config("prfusion++")) == 384
    assert descriptor_dim(load_config("late-fusion")) == 256
    assert descriptor_dim(load_config("image-gem")) == 128


def test_repeated_calls_are_bit_identical(tiny_pp, calib, frames):
    images, points = zip(*frames, strict=True)
    a = tiny_pp.embed(images, points, [calib] * 3)
    b = tiny_pp.embed(images, points, [calib] * 3)
    assert np.array_equal(a, b)


def test_batch_equals_one_at_a_time(tiny_pp, calib, frames):
    images, points = zip(*frames, strict=True)
    batch = tiny_pp.embed(images, points, [calib, None, calib])
    single = np.concatenate(
        [tiny_pp.embed([i], [p], [c]) for i, p, c in zip(images, points, [calib, None, calib], strict=True)]
    )
    assert np.allclose(batch, single, atol=1e-5)


def test_point_order_permutation_leaves_descriptor_unchanged(tiny_pp, calib):
    image, pts = synthetic_frame(5)
    perm = np.random.default_rng(0).permutation(len(pts))
    a = tiny_pp.embed([image], [pts], [calib])
    b = tiny_pp.embed([image], [pts[perm]], [calib])
    assert np.array_equal(a, b)


def test_calibration_matters_only_for_lfm_variants(tiny_pp, calib, tmp_path):
    image, pts = synthetic_frame(3)
    with_rig = tiny_pp.embed([image], [pts], [calib])
    without = tiny_pp.embed([image], [pts], [None])
    assert not np.allclose(with_rig, without, atol=1e-6)
    assert tiny_pp.lfm_applied(calib) and not tiny_pp.lfm_applied(None)
    init_checkpoint(tmp_path / "p.pt", "prfusion", TINY)
    plain = Embedder.load(tmp_path / "p.pt")
    assert np.array_equal(plain.embed([image], [pts], [calib]), plain.embed([image], [pts], [None]))


def test_embedding_reacts_to_the_content(tiny_pp, calib):
    (i0, p0), (i1, p1) = synthetic_frame(0), synthetic_frame(1)
    a = tiny_pp.embed([i0, i1], [p0, p1], [calib, calib])
    assert not np.allclose(a[0], a[1], atol=1e-4)


def test_checkpoint_round_trip_gives_same_descriptors(tmp_path, calib):
    from model.checkpoint import save_checkpoint

    init_checkpoint(tmp_path / "a.pt", "prfusion++", TINY, seed=3)
    first = Embedder.load(tmp_path / "a.pt")
    sha = save_checkpoint(tmp_path / "b.pt", first.model, first.config, {"note": "copy"})
    second = Embedder.load(tmp_path / "b.pt")
    assert second.checkpoint_sha256 == sha == file_sha256(tmp_path / "b.pt")
    image, pts = synthetic_frame(4)
    assert np.array_equal(first.embed([image], [pts], [calib]), second.embed([image], [pts], [calib]))
    payload = torch.load(tmp_path / "b.pt", weights_only=True)
    assert payload["meta"] == {"note": "copy"} and payload["variant"] == "prfusion++"


def test_load_errors_are_actionable(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Embedder.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable"):
        read_checkpoint(tmp_path / "junk.pt")


def test_embed_rejects_mismatched_lengths(tiny_pp, calib):
    image, pts = synthetic_frame(0)
    with pytest.raises(ValueError, match="as many"):
        tiny_pp.embed([image], [pts, pts], [calib])


def test_unknown_variant_is_named():
    with pytest.raises(FileNotFoundError, match="known"):
        load_config("prfusion+++")


@pytest.mark.parametrize(
    ("variant", "blocks"),
    [("prfusion++", ["f_gfm", "2d", "3d"]), ("late-fusion", ["2d", "3d"]), ("points", ["3d"])],
)
def test_descriptor_blocks_tile_the_descriptor(variant, blocks, tmp_path):
    from model.network import block_columns

    path = tmp_path / f"{variant}.pt"
    init_checkpoint(path, variant, TINY, seed=1)
    emb = Embedder.load(path)
    found = block_columns(emb.config)
    assert list(found) == blocks
    covered = np.concatenate([np.arange(emb.descriptor_dim)[s] for s in found.values()])
    assert covered.tolist() == list(range(emb.descriptor_dim))


def test_offline_evaluation_reports_each_block(tmp_path):
    """`python -m model.evaluate --blocks`: AR@1 and the share of the unit descriptor of every block."""
    from model.evaluate import evaluate
    from sensordata.readers.synthtown import read_synthtown
    from tests.helpers.datasets import write_tiny_dataset

    init_checkpoint(tmp_path / "lf.pt", "late-fusion", TINY, seed=1)
    dataset = read_synthtown(write_tiny_dataset(tmp_path / "town"))
    row = evaluate(Embedder.load(tmp_path / "lf.pt"), dataset, blocks=True)
    assert set(row["block_ar1"]) == set(row["block_norm"]) == {"2d", "3d"}
    assert all(0.0 <= v <= 100.0 for v in row["block_ar1"].values())
    norms = np.array(list(row["block_norm"].values()))
    assert (
        np.all((norms > 0) & (norms <= 1.0)) and np.sum(norms**2) <= 1.0 + 5e-3
    )  # norms rounded to 3 places


def test_offline_evaluation_over_several_towns_reports_each_and_the_mean(tmp_path, capsys):
    """`python -m model.evaluate --dataset A B`: a table per town and AR@1 per town with the mean."""
    from model.evaluate import main
    from tests.helpers.datasets import write_tiny_dataset

    init_checkpoint(tmp_path / "pts.pt", "points", TINY, seed=1)
    towns = [write_tiny_dataset(tmp_path / name) for name in ("town-a", "town-b")]
    out = tmp_path / "rows.json"
    args = ["--dataset", *map(str, towns), "--checkpoints", str(tmp_path / "pts.pt"), "--threads", "1"]
    assert main([*args, "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows_by_town"]
    assert list(rows) == ["town-a", "town-b"]
    ar1 = [rows[t][0]["ar1_exact"] for t in rows]
    summary = capsys.readouterr().out.split("AR@1 per town:")[1]
    assert f"| points | {ar1[0]:.1f} | {ar1[1]:.1f} | {np.mean(ar1):.2f} |" in summary


def test_offline_evaluation_scores_block_reweighings_from_the_same_embeddings(tmp_path, capsys):
    """`--block-weights W1 W2`: one more row per weighing that names only the checkpoint's blocks."""
    from model.evaluate import main
    from tests.helpers.datasets import write_tiny_dataset

    init_checkpoint(tmp_path / "lf.pt", "late-fusion", TINY, seed=1)
    town = write_tiny_dataset(tmp_path / "town")
    out = tmp_path / "rows.json"
    weights = ["2d=0.5,3d=1", "3d=1", "f_gfm=1,3d=1"]  # late fusion has no f_GFM block: skipped
    args = ["--dataset", str(town), "--checkpoints", str(tmp_path / "lf.pt"), "--threads", "1"]
    assert main([*args, "--block-weights", *weights, "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r.get("block_weights") for r in rows] == [None, {"2d": 0.5, "3d": 1.0}, {"3d": 1.0}]
    assert "| late-fusion [2d=0.5,3d=1] |" in capsys.readouterr().out


def test_offline_evaluation_writes_per_query_hits_for_the_paired_test(tmp_path, capsys):
    """`--hits DIR`: every scored query's top-1 hit per checkpoint and town, keyed as the HTTP reports are;
    the hits of a run average to the row's R@1, and `evaluation.paired` reads the files."""
    from evaluation.paired import main as paired_main
    from model.evaluate import main
    from tests.helpers.datasets import write_tiny_dataset

    for name, seed in (("a", 1), ("b", 2)):
        init_checkpoint(tmp_path / f"{name}.pt", "points", TINY, seed=seed)
    town = write_tiny_dataset(tmp_path / "town")
    ckpts = [str(tmp_path / "a.pt"), str(tmp_path / "b.pt")]
    args = ["--dataset", str(town), "--checkpoints", *ckpts, "--threads", "1"]
    assert main([*args, "--hits", str(tmp_path / "hits"), "--out", str(tmp_path / "rows.json")]) == 0
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    files = {p.stem: json.loads(p.read_text()) for p in (tmp_path / "hits").glob("*.json")}
    assert set(files) == {"a-town", "b-town"}
    for row, name in zip(rows, ("a", "b"), strict=True):
        hits = files[f"{name}-town"]["hits"]
        assert {d for d, *_ in hits} == {"town"} and len({(r, f) for _, r, f, _ in hits}) == len(hits)
        by_run: dict[str, list[bool]] = {}
        for _, run, _, hit in hits:
            by_run.setdefault(run, []).append(hit)
        r1 = sorted(round(100.0 * float(np.mean(h)), 1) for h in by_run.values())
        assert r1 == sorted(row["r1"].values())
    capsys.readouterr()
    assert paired_main(["--reference", "a", *(f"{n}={tmp_path / 'hits' / n}-town.json" for n in "ab")]) == 0
    n = len(files["a-town"]["hits"])
    table = capsys.readouterr().out
    assert f"| b | {n} |" in table
    assert paired_main(["--reference", "a", "--hits-dir", str(tmp_path / "hits")]) == 0
    assert capsys.readouterr().out == table  # labelled by checkpoint stem
    with pytest.raises(SystemExit):  # two checkpoints of one stem would write one file
        main([*args[:3], ckpts[0], ckpts[0], "--hits", str(tmp_path / "hits2")])


def test_weigh_blocks_unit_normalises_and_scales_each_block():
    from model.evaluate import weigh_blocks

    desc = np.random.default_rng(0).normal(size=(5, 6))
    cols = {"2d": slice(0, 3), "3d": slice(3, 6)}
    out = weigh_blocks(desc, cols, {"2d": 0.5, "3d": 1.0})
    assert np.allclose(np.linalg.norm(out, axis=1), 1.0)
    assert np.allclose(np.linalg.norm(out[:, :3], axis=1) / np.linalg.norm(out[:, 3:], axis=1), 0.5)
    unit_3d = desc[:, 3:] / np.linalg.norm(desc[:, 3:], axis=1, keepdims=True)
    only_3d = weigh_blocks(desc, cols, {"3d": 1.0})
    assert np.allclose(only_3d[:, :3], 0.0) and np.allclose(only_3d[:, 3:], unit_3d)
