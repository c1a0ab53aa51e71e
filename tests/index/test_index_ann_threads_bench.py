"""PlaceIndex details (tombstones, filtered fallback), thread settings, and the bench's JSON lines."""

from __future__ import annotations

import argparse
import json

import faiss
import numpy as np
import pytest

from index import bench
from index.ann import AnnConfig, PlaceIndex, l2_from_squared
from index.threads import configure_threads

DIM = 16


def unit(seed: int, n: int) -> np.ndarray:
    vectors = np.random.default_rng(seed).standard_normal((n, DIM)).astype(np.float32)
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def test_l2_from_squared_clamps_rounding_noise():
    np.testing.assert_allclose(l2_from_squared(np.array([25.0, -1e-7, 0.0])), [5.0, 0.0, 0.0])


def test_hnsw_tombstones_filtered_and_k_still_returned():
    index = PlaceIndex(DIM, AnnConfig(flat_max=0), index_type="hnsw")
    vectors = unit(0, 50)
    index.add(list(range(1, 51)), vectors, [f"p{i}" for i in range(50)], ["a"] * 25 + ["b"] * 25)
    removed = index.remove(range(1, 41))  # 80 % tombstones: the graph alone returns few live entries
    assert removed == 40 and index.live_count == 10 and index.tombstone_count == 40
    assert index.faiss_index.ntotal == 50  # HNSW cannot remove; the seqs are only excluded
    hits = index.search(vectors[:3], k=10)
    for row in hits:
        assert sorted(h.seq for h in row) == list(range(41, 51))
    assert index.remove([1, 999]) == 0  # already gone / unknown


IVF_SMALL = AnnConfig(flat_max=0, ivf_min_places=16)


def test_ivf_tombstones_filtered_and_k_still_returned():
    vectors = unit(4, 60)
    seqs = np.arange(1, 61)
    index = PlaceIndex.build(DIM, IVF_SMALL, seqs, vectors, [f"p{i}" for i in seqs], ["a"] * 60)
    assert index.index_type == "ivf"
    assert index.remove(range(1, 49)) == 48 and index.tombstone_count == 48
    assert index.faiss_index.ntotal == 60  # the IVF keeps them; searches drop them
    live = vectors[48:]  # seqs 49..60
    for query, row in zip(vectors[:3], index.search(vectors[:3], k=10), strict=True):
        nearest = np.argsort(((live - query) ** 2).sum(axis=1))[:10] + 49
        assert [h.seq for h in row] == nearest.tolist()


def test_large_ivf_section_is_filtered_and_exact():
    # every cell probed: what is checked here is the filtering, not the cells' recall
    config = AnnConfig(flat_max=0, ivf_min_places=16, exact_section_max=0, ivf_nprobe=64)
    vectors = unit(5, 80)
    sections = ["big"] * 60 + ["x"] * 20
    index = PlaceIndex.build(DIM, config, np.arange(80), vectors, [f"p{i}" for i in range(80)], sections)
    query = vectors[70:71]  # a place of section x: its own cell is full of places outside "big"
    hits = index.search(query, k=20, section="big")[0]
    squared = ((vectors[:60] - query) ** 2).sum(axis=1)
    assert [h.seq for h in hits] == np.argsort(squared)[:20].tolist()


def test_ivf_needs_enough_vectors_to_train():
    with pytest.raises(ValueError, match="trained on at least 16"):
        PlaceIndex(DIM, IVF_SMALL, index_type="ivf")
    assert AnnConfig(ivf_min_places=1000).index_type_for(999) == "flat"
    assert AnnConfig(flat_max=10, ivf_min_places=1000).index_type_for(1000) == "ivf"


def test_flat_removal_is_real():
    index = PlaceIndex(DIM, AnnConfig(), index_type="flat")
    index.add([5, 6, 7], unit(1, 3), ["a", "b", "c"], ["s", "s", "t"])
    index.remove([6])
    assert index.faiss_index.ntotal == 2 and index.tombstone_count == 0
    assert sorted(index.stored_ids().tolist()) == [5, 7]
    assert [h.place_id for h in index.search(unit(1, 3)[1:2], k=5, section="s")[0]] == ["a"]


def test_large_hnsw_section_falls_back_to_exact_when_graph_is_short():
    config = AnnConfig(flat_max=0, exact_section_max=0, ef_search=4)
    index = PlaceIndex(DIM, config, index_type="hnsw")
    vectors = unit(2, 40)
    sections = ["big"] * 36 + ["x"] * 4
    index.add(list(range(40)), vectors, [f"p{i}" for i in range(40)], sections)
    query = vectors[36:37]  # sits in section x; its graph neighbourhood is mostly not in "big"
    hits = index.search(query, k=30, section="big")[0]
    squared = ((vectors[:36] - query) ** 2).sum(axis=1)
    assert [h.seq for h in hits] == np.argsort(squared)[:30].tolist()


def test_configure_threads_sets_faiss_and_torch():
    import torch

    before_torch, before_faiss = torch.get_num_threads(), faiss.omp_get_max_threads()
    try:
        applied = configure_threads(torch_threads=1, faiss_threads=1)
        assert applied["torch_threads"] == 1 and applied["faiss_threads"] == 1
        assert faiss.omp_get_max_threads() == 1
        assert configure_threads(faiss_threads=0)["faiss_threads"] == 1  # clamped, never 0
    finally:
        torch.set_num_threads(before_torch)
        faiss.omp_set_num_threads(before_faiss)


def test_bench_prints_one_json_object_per_line(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out = tmp_path / "index.jsonl"
    args = parser.parse_args(
        [
            "--places",
            "300",
            "--dim",
            "16",
            "--queries",
            "20",
            "--ef-search",
            "8,64",
            "--nprobe",
            "1,64",
            "--store-max",
            "300",
            "--json",
            "--out",
            str(out),
        ]
    )
    assert bench.main(args) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert lines == [json.loads(line) for line in out.read_text().splitlines()]
    kinds = [row["index"] for row in lines]
    assert kinds == ["memory-bandwidth", "store-flat", "flat"] + ["ivf"] * 4 + ["hnsw"] * 4
    for row in lines[1:]:
        assert {
            "index",
            "places",
            "dim",
            "add_per_s",
            "search_ms_p50",
            "search_ms_p99",
            "recall_at_1",
            "memory_mb",
        } <= row.keys()
        assert row["places"] == 300 and row["dim"] == 16
        assert row["search_ms_p50"] <= row["search_ms_p99"]
    hnsw = [row for row in lines if row["index"] == "hnsw"]
    assert {(r["queries"], r["ef_search"]) for r in hnsw} == {
        ("random", 10),
        ("random", 64),
        ("revisit", 10),
        ("revisit", 64),
    }
    assert all(0.0 <= r["recall_at_1"] <= 1.0 for r in hnsw)
    assert max(r["recall_at_1"] for r in hnsw if r["queries"] == "revisit") == 1.0
    assert lines[2]["bytes_scanned_per_query"] == 300 * 16 * 4
    ivf = [row for row in lines if row["index"] == "ivf"]
    assert {(r["queries"], r["ivf_nprobe"]) for r in ivf} == {
        ("random", 1),
        ("random", 7),
        ("revisit", 1),
        ("revisit", 7),
    }  # 300 places -> 7 cells (39 training vectors each); nprobe 64 is clamped to all 7
    assert all(r["ivf"] == "IVF7,PQ8x4fs,RFlat" for r in ivf)
    assert max(r["recall_at_1"] for r in ivf if r["queries"] == "revisit") == 1.0


def test_revisit_queries_are_nearest_to_their_source():
    rng = np.random.default_rng(0)
    database = bench.random_unit(rng, 1000, 64)
    np.testing.assert_allclose(np.linalg.norm(database, axis=1), 1.0, rtol=1e-5)
    queries = bench.revisit_queries(np.random.default_rng(1), database, 20, noise=0.75)
    cosine = queries @ database.T
    assert np.all(cosine.max(axis=1) > 0.7)  # ~0.8 to the stored place, ~0.0 to the rest
    assert np.percentile(np.sort(cosine, axis=1)[:, -2], 90) < 0.5


@pytest.mark.parametrize(
    "bad", [{"ann": "lsh"}, {"hnsw_m": 1}, {"flat_max": -1}, {"ivf_nprobe": -1}, {"ivf_min_places": 2}]
)
def test_ann_config_rejects_bad_parameters(bad):
    with pytest.raises(ValueError):
        AnnConfig(**bad)


def test_bench_milvus_config_flags_become_server_settings():
    assert bench.milvus_config(["dataCoord.segment.maxSize=1024", " a.b = 0.9 "]) == {
        "dataCoord.segment.maxSize": "1024",
        "a.b": "0.9",
    }
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        bench.milvus_config(["dataCoord.segment.maxSize"])


def test_process_rss_of_this_process_and_of_none():
    import os

    assert bench.process_rss_mb(os.getpid()) > 1
    assert bench.process_rss_mb(None) is None
