"""Crash safety end to end: `prfusion serve` killed with SIGKILL while clients enroll batches."""

from __future__ import annotations

import json
from dataclasses import asdict

from tools.soak import crash_cycles

KILLS = 20


def test_acknowledged_batches_survive_20_kill_9(tmp_path, tiny_checkpoint):
    report = crash_cycles(tmp_path / "var", tiny_checkpoint, KILLS, clients=3, batch=4, run_s=(0.3, 1.2))
    summary = {k: v for k, v in asdict(report).items() if k != "ready_s"}
    print("\nCRASH", json.dumps(summary))  # the figures of docs/RELIABILITY.md (pytest -s)
    assert report.problems == []
    assert report.kills == KILLS
    # the run must have exercised what it guards: acknowledged writes, refused batches, kills mid-request
    assert report.places_acked >= 40
    assert report.places_found == report.places_acked
    assert report.places_refused > 0 and report.refused_found == 0
    assert report.in_flight_batches > 0 and report.in_flight_partial == 0
    assert report.self_queries > 0 and report.self_query_misses == 0
    assert report.ready_s_max < 60
