"""`prfusion bench http` end to end on a tiny model: every level answered, no errors, shapes right."""

from __future__ import annotations

import argparse

import pytest

from tools import http_bench as bench


def test_bench_runs_every_level_without_errors(tiny_checkpoint):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    flags = ["--checkpoint", str(tiny_checkpoint), "--frames", "4", "--queries", "4", "--clients", "1,2"]
    args = parser.parse_args([*flags, "--micro-batch", "4", "--batch", "2"])
    report = bench.run(args)
    assert report["model"] == "prfusion++"
    assert [r["micro_batch"] for r in report["runs"]] == [4]
    for result in report["runs"]:
        assert result["batch_enroll"]["frames"] == 4 and result["batch_enroll"]["batch"] == 2
        assert [q["clients"] for q in result["queries"]] == [1, 2]
        # at least bench._PER_CLIENT queries a client, for a steady state
        assert [(q["errors"], q["queries"]) for q in result["queries"]] == [(0, 8), (0, 16)]
        assert all(q["p99_ms"] >= q["p50_ms"] > 0 for q in result["queries"])
        assert all(1.0 <= q["frames_per_forward"] <= 4 for q in result["queries"])
        assert all(q["server_ms"]["total"] >= q["server_ms"]["descriptor"] > 0 for q in result["queries"])
        assert all(q["server_cpu_ms_per_query"] > 0 for q in result["queries"])
        assert result["throughput_ratio_2_vs_1"] is not None


@pytest.mark.parametrize("kind", ["embedded", "milvus"])
def test_filler_is_in_the_store_the_servers_open(kind, tiny_checkpoint, tmp_path, request):
    """--filler-places writes where `prfusion serve` with the same settings reads: same store, same
    descriptor space (the checkpoint's dim and sha), the queries' section."""
    from index.base import open_store
    from model.checkpoint import file_sha256
    from service.settings import Settings
    from service.state import store_options

    env = {"PRFUSION_STORE": kind}
    if kind == "milvus":
        server = request.getfixturevalue("milvus_server")
        env |= {
            "PRFUSION_MILVUS_URI": server.uri,
            "PRFUSION_MILVUS_COLLECTION_PREFIX": request.getfixturevalue("milvus_prefix"),
        }
    filled = bench.fill_store(kind, env, tmp_path, tiny_checkpoint, 1200)
    settings = Settings(**{k.lower().removeprefix("prfusion_"): v for k, v in env.items()}, data_dir=tmp_path)
    dim = filled["dim"]
    with open_store(
        kind, dim=dim, checkpoint_sha256=file_sha256(tiny_checkpoint), **store_options(settings)
    ) as store:
        assert store.count() == 1200
        assert store.sections() == [("bench", 1200)]
        probe = store.get("filler-00000007")
        assert probe is not None and probe.descriptor.shape == (dim,)
        assert store.search(probe.descriptor[None], 1)[0][0].place_id == "filler-00000007"
