"""The HTTP harness against a live service (tiny untrained PRFusion++), on a tiny SynthTown-layout set."""

from __future__ import annotations

import json

import numpy as np
import pytest

import prfusion_cli
from client import FramePayload
from evaluation.harness import (
    CACHE_NAME,
    EvalOptions,
    gaussian_noise,
    payload_batches,
    run_evaluation,
)
from evaluation.report import recompute_ar1
from sensordata.rigs import SYNTHTOWN_CALIBRATION
from sensordata.synthtown_layout import write_calib, write_manifest, write_poses
from tests.helpers.datasets import OPERATOR_TOKEN, READER_TOKEN, write_tiny_dataset


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("tinytown"))


def prfusion_eval(live_server, dataset_dir, token: str, out, *flags: str) -> int:
    """`prfusion eval` of the tiny dataset against the live server, without progress bars."""
    argv = ["eval", "--server", live_server.url, "--dataset", str(dataset_dir), "--token", token]
    return prfusion_cli.main([*argv, "--out", str(out), *flags, "--no-progress"])


def operator_options(live_server, dataset_dir, out, **overrides) -> EvalOptions:
    """The in-process harness run of the tiny dataset with the operator token (k 5, no progress)."""
    values = {"k": 5, "progress": False, **overrides}
    return EvalOptions(server=live_server.url, dataset=dataset_dir, token=OPERATOR_TOKEN, out=out, **values)


@pytest.fixture(scope="module")
def first_report(live_server, dataset_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    code = prfusion_eval(live_server, dataset_dir, OPERATOR_TOKEN, out, "--k", "5", "--batch-size", "3")
    assert code == 0
    return out, json.loads((out / "report.json").read_text())


def test_report_holds_raw_answers_and_recomputes(first_report):
    out, report = first_report
    assert {"report.json", "report.md", "ar_at_n.png", "r1_by_condition.png"} <= {
        p.name for p in out.iterdir()
    }
    assert report["database_size"] == 6 and report["query_count"] == 8 and report["skipped_queries"] == 1
    assert report["AR@1"] == pytest.approx(recompute_ar1(report), abs=1e-3)
    assert set(report["AR@N"]) == {"1", "2", "3", "4", "5"}
    assert set(report["R@1_by_condition"]) == {"sun", "night"}
    db_ids = {d["place_id"] for d in report["database"]}
    for query in report["queries"]:
        assert {"run", "frame", "x", "y", "results"} <= set(query)
        distances = [r["distance"] for r in query["results"]]
        assert len(distances) == 5 and distances == sorted(distances)
        assert {r["place_id"] for r in query["results"]} <= db_ids
    assert report["enrollment"]["enrolled_now"] == 6
    assert report["rig_id"] and report["server"]["model"]
    assert "$TOKEN" in report["command"] and OPERATOR_TOKEN not in (out / "report.md").read_text()


def test_cached_answers_of_another_checkpoint_or_k_are_never_reused(tmp_path):
    from evaluation.harness import QueryCache

    path = tmp_path / "queries.partial.jsonl"
    key = {"checkpoint_sha256": "a" * 64, "section": "town", "k": 25}
    cache = QueryCache(path, key)
    cache.put_many("clean", [{"run": "q_sun", "frame": "000001", "results": []}])
    assert QueryCache(path, key).get("clean", "q_sun", "000001") == {
        "run": "q_sun",
        "frame": "000001",
        "results": [],
    }
    other_model = QueryCache(path, {**key, "checkpoint_sha256": "b" * 64})
    assert other_model.discarded == 1 and other_model.get("clean", "q_sun", "000001") is None
    assert QueryCache(path, {**key, "checkpoint_sha256": "b" * 64}).discarded == 0  # the file was restarted
    assert QueryCache(path, {**key, "k": 5}).discarded == 0 and QueryCache(path, key).answers == {}
    path.write_text('{"pass": "clean", "run": "q", "frame": "1", "record": {}}\n')  # a file without a key
    assert QueryCache(path, key).discarded == 1  # older files (no key line) are not trusted either


def test_rerun_does_not_re_enroll_and_reuses_cached_answers(first_report, live_server, dataset_dir, tmp_path):
    out, report = first_report
    again = run_evaluation(operator_options(live_server, dataset_dir, out))
    assert again["enrollment"]["enrolled_now"] == 0 and again["enrollment"]["already_held"] == 6
    assert again["query_timing"]["frames_sent"] == 0  # every answer came from queries.partial.jsonl
    assert again["AR@N"] == report["AR@N"]
    fresh = run_evaluation(
        operator_options(live_server, dataset_dir, tmp_path, max_batch_bytes=1)  # a request per frame
    )
    assert fresh["query_timing"]["frames_sent"] == 8
    for one_by_one, batched in zip(fresh["queries"], report["queries"], strict=True):
        assert [r["place_id"] for r in one_by_one["results"]] == [r["place_id"] for r in batched["results"]]
        # the service's descriptors differ in the last float32 digits between batch sizes (noted upstream)
        np.testing.assert_allclose(
            [r["distance"] for r in one_by_one["results"]],
            [r["distance"] for r in batched["results"]],
            rtol=1e-4,
            atol=1e-6,
        )


def test_robustness_sweeps(live_server, dataset_dir, tmp_path):
    report = run_evaluation(
        operator_options(
            live_server,
            dataset_dir,
            tmp_path,
            robustness=True,
            noise_alphas=(0.0, 0.3),
            extrinsic_grid=((0.0, 0.0), (0.5, 5.0)),
            robustness_stride=2,
        )
    )
    robustness = report["robustness"]
    assert [p["alpha"] for p in robustness["image_noise"]] == [0.0, 0.3]
    assert robustness["query_stride"] == 2
    cached = [
        json.loads(line)["pass"].split("|")[0]
        for line in (tmp_path / CACHE_NAME).read_text().splitlines()[1:]  # line 1: the cache key
    ]
    assert cached.count("noise-0.3") == 4  # every 2nd of 2 × 4 query frames
    if report["lfm_used"]:
        assert [(p["t_e"], p["r_e_deg"]) for p in robustness["extrinsic"]] == [(0.0, 0.0), (0.5, 5.0)]
        assert cached.count("extrinsic-0.5-5") == 4
    else:
        assert robustness["extrinsic_skipped"]
    assert "ar1_vs_image_noise.png" in report["plots"]


def test_reader_token_cannot_enroll(live_server, dataset_dir, tmp_path, capsys):
    code = prfusion_eval(live_server, dataset_dir, READER_TOKEN, tmp_path, "--section", "other")
    assert code == 1
    assert "403" in capsys.readouterr().err


def test_k_too_small_for_the_one_percent_rule_fails_before_any_request(tmp_path):
    # poses only (frames are never loaded): 150 database places → N = round(1.5) = 2 > k = 1
    write_calib(tmp_path, SYNTHTOWN_CALIBRATION)
    write_poses(tmp_path / "db", np.zeros((150, 4)), np.arange(150.0))
    write_poses(tmp_path / "q", np.zeros((1, 4)), np.zeros(1))
    write_manifest(
        tmp_path,
        0,
        [
            {"name": "db", "condition": "sun", "role": "database"},
            {"name": "q", "condition": "sun", "role": "query"},
        ],
    )
    options = EvalOptions(server="http://127.0.0.1:9", dataset=tmp_path, token="t", out=tmp_path / "out", k=1)
    with pytest.raises(ValueError, match="needs k ≥ 2"):
        run_evaluation(options)


def test_gaussian_noise_is_repeatable_and_scaled():
    image = np.full((40, 50, 3), 128, np.uint8)
    a = gaussian_noise(0.1, seed=1)(image, "q", 3)
    assert np.array_equal(a, gaussian_noise(0.1, seed=1)(image, "q", 3))
    assert not np.array_equal(a, gaussian_noise(0.1, seed=1)(image, "q", 4))
    std = (a.astype(float) - 128).std()
    assert 0.1 * 255 * 0.9 < std < 0.1 * 255 * 1.1  # α is relative to an image in [0, 1]


def test_payload_batches_respect_count_and_bytes():
    sizes = [10, 10, 3000, 10, 10, 10, 10]
    make = lambda n: FramePayload("i.png", b"x" * n, "p.bin", b"")  # noqa: E731
    groups = [items for items, _ in payload_batches(sizes, make, max_count=3, max_bytes=4000)]
    # 1024 bytes of overhead a frame: 10+10 fit, 3000 would pass 4000, then counts of 3
    assert groups == [[10, 10], [3000], [10, 10], [10, 10]] or groups == [
        [10, 10],
        [3000],
        [10, 10, 10],
        [10],
    ]
    alone = [items for items, _ in payload_batches([5000], make, max_count=3, max_bytes=10)]
    assert alone == [[5000]]


def test_degrade_applies_to_queries_only_and_gets_its_own_cache_key(live_server, dataset_dir, tmp_path):
    report = run_evaluation(
        operator_options(
            live_server,
            dataset_dir,
            tmp_path,
            degrade="cam-exposure=0.5,lidar-noise=0.05",
            seed=3,
            section="degraded",
        )
    )
    assert report["degrade"] == {"spec": "lidar-noise=0.05,cam-exposure=0.5", "seed": 3, "runs": "query"}
    assert report["query_count"] == 8 and report["enrollment"]["enrolled_now"] == 6
    header = json.loads((tmp_path / CACHE_NAME).read_text().splitlines()[0])
    assert header["cache_key"]["degrade"] == {"spec": "lidar-noise=0.05,cam-exposure=0.5", "seed": 3}
    clean = run_evaluation(operator_options(live_server, dataset_dir, tmp_path, section="degraded"))
    assert clean["degrade"] is None and clean["enrollment"]["enrolled_now"] == 0  # the map is shared


def test_eval_rejects_a_bad_degrade_spec_before_any_request(dataset_dir, tmp_path, capsys):
    argv = ["eval", "--server", "http://127.0.0.1:9", "--dataset", str(dataset_dir), "--token", "t"]
    code = prfusion_cli.main([*argv, "--out", str(tmp_path), "--degrade", "cam-fog=2"])
    assert code == 2
    assert "unknown degradation key 'cam-fog'" in capsys.readouterr().err
