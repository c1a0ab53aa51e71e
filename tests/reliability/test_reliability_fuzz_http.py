"""A short `prfusion fuzz` against a real server: generated inputs over every route and upload format."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from tools.fuzz import KEYS, fuzz
from tools.server import ServerProcess

INPUTS = 400  # the long run (docs/RELIABILITY.md) draws 100 000 from the same generator


@pytest.fixture(scope="module")
def server(tmp_path_factory, tiny_checkpoint):
    tmp = tmp_path_factory.mktemp("fuzz")
    process = ServerProcess(tmp / "var", tiny_checkpoint, tmp / "serve.log", {"PRFUSION_API_KEYS": KEYS})
    process.start().wait_ready(timeout=300)
    yield process
    process.stop()


def test_generated_inputs_get_no_5xx_and_leave_the_server_ready(server):
    report = fuzz(server, INPUTS, seed=18, concurrency=4, warmup=20)
    summary = {k: v for k, v in asdict(report).items() if k != "by_kind_status"}
    print("\nFUZZ", json.dumps(summary))  # pytest -s shows the figures
    assert report.inputs == INPUTS
    assert report.server_errors == 0, report.server_error_samples
    assert report.alive_at_end and report.ready_at_end
    # the run reached the decoders and the model, not only the refusals in front of them
    statuses = report.by_status
    assert statuses.get("200", 0) + statuses.get("201", 0) > 0 and statuses.get("422", 0) > 0
