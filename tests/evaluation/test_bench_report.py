"""`prfusion bench report` and `--record`: BENCHMARKS.md blocks are rebuilt from the recorded JSON."""

from __future__ import annotations

import argparse
import json

import pytest

from evaluation import bench, bench_report
from service.settings import Settings


def write_jsonl(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def model_record(prfusion_pp_b16: float) -> dict:
    def row(variant, dim, b16):
        return {
            "variant": variant,
            "descriptor_dim": dim,
            "parameters": 1_000_000,
            "fps_b1": 50.0,
            "fps_b16": b16,
            "network_fps_b16": 60.0,
            "preprocess_ms_per_frame": 6.4,
            "peak_rss_mib": 700.0,
        }

    return {
        "bench": "model",
        "date": "2026-12-14T12:00:00+00:00",
        "machine": "x86_64, 2 CPU cores",
        "torch_threads": 2,
        "load_average_1m_before": 0.1,
        "load_average_1m_after": 0.9,
        "frames": "/tmp/t7",
        "results": [row("late-fusion", 256, 60.0), row("prfusion++", 384, prfusion_pp_b16)],
    }


def http_record(ratio: float, p50: float) -> dict:
    queries = [
        {
            "clients": c,
            "p50_ms": p50 * c,
            "p99_ms": 2 * p50 * c,
            "throughput_qps": q,
            "frames_per_forward": 1.0,
        }
        for c, q in ((1, 20.0), (16, 20.0 * ratio))
    ]
    return {
        "machine": "x86_64, 2 CPU cores",
        "model": "prfusion++",
        "runs": [
            {
                # the service's default setting (service/settings.py), which the verdict line is about
                "micro_batch": Settings.model_fields["micro_batch_size"].default,
                "torch_threads": Settings.model_fields["torch_threads"].default,
                "workers": Settings.model_fields["workers"].default,
                "worker_processes": Settings.model_fields["inference_processes"].default,
                "batch_enroll": {"frames_per_s": 25.0},
                "queries": queries,
                "throughput_ratio_16_vs_1": ratio,
            }
        ],
    }


def index_rows(p50_default: float, recall_default: float) -> list[dict]:
    common = {"places": 1_000_000, "dim": 384, "add_per_s": 9000, "memory_mb": 1600.0, "build_s": 110.0}
    ivf = {
        "index": "ivf",
        **common,
        "ivf": "IVF4096,PQ48x4fs,RFlat",
        "ivf_nlist": 4096,
        "default_nprobe": 512,
    }
    return [
        {"index": "memory-bandwidth", "places": 0, "copy_gb_per_s_1thread": 27.8, "machine": "2-core CPU"},
        {"index": "flat", **common, "search_ms_p50": 80.0, "search_ms_p99": 90.0, "scan_gb_per_s": 19.0},
        {
            **ivf,
            "queries": "revisit",
            "ivf_nprobe": 256,
            "search_ms_p50": 0.5,
            "search_ms_p99": 0.7,
            "recall_at_1": 0.97,
        },
        {
            **ivf,
            "queries": "random",
            "ivf_nprobe": 512,
            "search_ms_p50": 0.8,
            "search_ms_p99": 1.0,
            "recall_at_1": 0.2,
        },
        {
            **ivf,
            "queries": "revisit",
            "ivf_nprobe": 512,
            "search_ms_p50": p50_default,
            "search_ms_p99": 1.1,
            "recall_at_1": recall_default,
        },
    ]


DOC = """# Benchmarks
Hand-written prose stays.
<!-- bench:model -->
stale
<!-- /bench -->
<!-- bench:http run=0 -->
<!-- /bench -->
<!-- bench:index -->
<!-- /bench -->
<!-- bench:index-ivf -->
<!-- /bench -->
<!-- bench:runtime -->
<!-- /bench -->
More prose.
"""


@pytest.fixture
def bench_dir(tmp_path):
    write_jsonl(tmp_path / "model.jsonl", [model_record(27.9), model_record(31.5)])
    write_jsonl(tmp_path / "http.jsonl", [http_record(2.1, 50.0), http_record(1.3, 70.0)])
    write_jsonl(tmp_path / "index.jsonl", index_rows(3.0, 1.0) + index_rows(0.76, 1.0))
    return tmp_path


def test_blocks_are_rendered_from_the_chosen_runs_and_prose_is_kept(bench_dir):
    text = bench_report.regenerate(DOC, bench_dir)
    assert "Hand-written prose stays." in text and "More prose." in text and "stale" not in text
    assert "Target ≥ 30 frames/s for prfusion++ at batch 16: **met** (31.5)." in text  # latest model run
    assert "prfusion++ 0.53 (paper, A100: 0.42)" in text  # 31.5 / 60
    # http run=0 is the first record: p50 50 ms, ratio 2.1
    assert (
        "single-client p50 50.0 ms (aim ≤ 60: **met**)" in text
        and "throughput 2.10 (aim ≥ 2: **met**)" in text
    )
    # index: the latest run's default nprobe row decides the 1M target; the fastest ≥ 0.98 row is listed
    assert "**met** by the store default (nprobe 512 of 4096 cells): 0.760 ms, recall@1 1.0" in text
    assert "| 1,000,000 | IVF-PQ fast-scan + re-rank | nprobe 512/4096 |" in text
    assert "| 1,000,000 | IVF4096,PQ48x4fs,RFlat (110.0) | 1,600.0 | 256 | – | – | – | 0.970 |" in text
    assert "| prfusion++ | 50.0 | 31.5 | 700 | 40 | 2.3 |" in text  # runtime table beside the paper's
    assert bench_report.regenerate(text, bench_dir) == text  # idempotent


def test_missed_targets_are_reported_as_missed(tmp_path):
    write_jsonl(tmp_path / "model.jsonl", [model_record(27.9)])
    write_jsonl(tmp_path / "http.jsonl", [http_record(1.3, 70.0)])
    write_jsonl(tmp_path / "index.jsonl", index_rows(3.0, 1.0))
    text = bench_report.regenerate(DOC.replace(" run=0", ""), tmp_path)
    assert "**missed** (27.9)" in text
    assert "(aim ≤ 60: **missed**)" in text and "(aim ≥ 2: **missed**)" in text
    assert "**missed** by the store default (nprobe 512 of 4096 cells): 3.000 ms" in text


def test_check_mode_and_unknown_blocks(bench_dir, tmp_path):
    document = tmp_path / "BENCH.md"
    document.write_text(DOC)
    args = argparse.Namespace(document=[document], bench_dir=bench_dir, check=True)
    assert bench_report.main(args) == 1  # stale
    assert bench_report.main(argparse.Namespace(document=[document], bench_dir=bench_dir, check=False)) == 0
    assert bench_report.main(args) == 0
    with pytest.raises(ValueError, match="unknown bench block 'nope'"):
        bench_report.regenerate("<!-- bench:nope -->\n<!-- /bench -->", bench_dir)
    with pytest.raises(ValueError, match="run 5 requested, 2 recorded"):
        bench_report.regenerate("<!-- bench:model run=5 -->\n<!-- /bench -->", bench_dir)


@pytest.mark.parametrize("document", bench_report.DOCUMENTS, ids=lambda p: p.name)
def test_committed_documents_match_their_records(document):
    text = document.read_text()
    assert "<!-- bench:" in text
    assert bench_report.regenerate(text, bench_report.BENCH_DIR) == text, "run `prfusion bench report`"


def test_json_values_reads_pretty_and_line_json():
    assert bench.json_values('{"a": 1}\n{"b": {"c": 2}}\n') == [{"a": 1}, {"b": {"c": 2}}]
    assert bench.json_values('{\n  "a": [1, 2]\n}\n') == [{"a": [1, 2]}]


def test_record_appends_stamped_rows(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "RECORD_DIR", tmp_path)
    args = argparse.Namespace(
        target="index",
        rest=[
            "--places",
            "200",
            "--dim",
            "16",
            "--queries",
            "10",
            "--ef-search",
            "8",
            "--store-max",
            "0",
            "--record",
        ],
    )
    assert bench.main(args) == 0
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    rows = [json.loads(line) for line in (tmp_path / "index.jsonl").read_text().splitlines()]
    assert [r["index"] for r in rows] == [r["index"] for r in printed]
    assert {r["index"] for r in rows} == {"memory-bandwidth", "flat", "ivf", "hnsw"}
    assert len({r["run"] for r in rows}) == 1
    assert rows[0]["command"].startswith("prfusion bench index --places 200") and rows[0]["command"].endswith(
        "--record"
    )


def test_records_from_before_worker_processes_read_as_threads(tmp_path):
    """An old record has no ``worker_processes``: it measured threads, so it is not the default setting."""
    record = http_record(2.1, 50.0)
    del record["runs"][0]["worker_processes"]
    write_jsonl(tmp_path / "http.jsonl", [record])
    text = bench_report.render_http(tmp_path, -1)
    assert "| 2 threads | 1 |" in text and "Default server" not in text


def store_row(kind: str, p50: float, recall: float, consistency: str | None, index_type: str) -> dict:
    return {
        "index": f"store-{kind}",
        "places": 100_000,
        "add_per_s": 1000,
        "search_ms_p50": p50,
        "search_ms_p99": 2 * p50,
        "section_search_ms_p50": p50,
        "recall_at_1": recall,
        "store_index_type": index_type,
        "consistency": consistency,
        "time_tick_ms": 20 if consistency else None,
        "machine": "2-core CPU, no GPU",
    }


def test_store_blocks_say_whether_milvus_met_the_targets(tmp_path):
    write_jsonl(
        tmp_path / "index-stores.jsonl",
        [
            store_row("embedded", 1.0, 0.985, None, "ivf"),
            store_row("milvus", 40.0, 0.99, "Strong", "HNSW"),
            store_row("milvus", 2.5, 0.99, "Bounded", "HNSW"),
            {
                **store_row("milvus", 2.9, 0.99, "CommitWait", "HNSW"),
                "graceful_ms": 100,
                "rpc_floor_ms_p50": 0.6,
            },
        ],
    )
    text = bench_report.render_index_stores(tmp_path, -1)
    assert "| milvus | HNSW | Strong, tick 20 ms | 100,000 |" in text
    assert "| milvus | HNSW | CommitWait (writes +100 ms), tick 20 ms | 100,000 |" in text
    assert "| 2.9× | 0.60 |" in text
    assert "HNSW at CommitWait: p50 2.9× the embedded store's (target 3×: met)" in text
    assert "HNSW at Bounded" not in text  # Bounded alone does not keep the promise
    assert (
        "HNSW at Strong: p50 40.0× the embedded store's (target 3×: missed), "
        "recall@1 0.990 (target 0.98: met)" in text
    )
    write_jsonl(
        tmp_path / "http-replicas.jsonl",
        [
            {
                "model": "prfusion++",
                "checkpoint": "shipped default",
                "milvus_time_tick_ms": 20,
                "machine": "x86_64, 2 CPU cores",
                "load_average_1m": 9.0,
                "setups": [
                    {
                        "store": store,
                        "replicas": replicas,
                        "index": index,
                        "places": 100_016,
                        "batch_enroll": {"frames_per_s": 3.5},
                        "queries": [
                            {
                                "clients": 4,
                                "p50_ms": p50,
                                "p99_ms": 300.0,
                                "throughput_qps": 9.5,
                                "server_ms": {"search": 30.0},
                                "errors": 0,
                            }
                        ],
                    }
                    for store, replicas, index, p50 in (
                        ("embedded", 1, "faiss/ivf", 80.0),
                        ("milvus", 2, "milvus/HNSW", 100.0),
                    )
                ],
            }
        ],
    )
    text = bench_report.render_http_replicas(tmp_path, -1)
    assert (
        "| embedded | 1 | faiss/ivf | 100,016 | 3.50 | 4 | 80.0 | 300.0 | 9.50 | 1.00× | 30.0 | 0 |" in text
    )
    assert "| milvus | 2 | milvus/HNSW | 100,016 | 3.50 | 4 | 100.0 | 300.0 | 9.50 | 1.25× | 30.0 | 0 |" in (
        text
    )
    assert "End to end at 100,016 places" in text
    assert "2 replicas, 4 clients: p50 1.25× (target 3×: met)" in text
