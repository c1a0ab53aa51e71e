"""`prfusion serve --demo`: the demo map section is enrolled once, and the banner's curl line works."""

from __future__ import annotations

import shlex

from service.app import create_app
from tests.helpers.service import LiveServer, make_settings
from tools.demo import DEMO_SECTION, curl_query, enroll_demo_section


def test_demo_section_is_enrolled_once_and_the_example_query_finds_it(tmp_path, tiny_checkpoint):
    calls = []

    def on_ready(state):
        calls.append(enroll_demo_section(state, frames=4))
        calls.append(enroll_demo_section(state, frames=4))  # second start: nothing to do

    server = LiveServer(create_app(make_settings(tmp_path, tiny_checkpoint), on_ready=on_ready)).start()
    try:
        from client import PRFusionClient
        from tests.helpers.service import TOKENS

        with PRFusionClient(server.url, TOKENS["reader"]) as client:
            assert calls == [4, 0]
            assert client.sections() == [{"section": DEMO_SECTION, "places": 4}]
            line = curl_query("127.0.0.1", server.port)
            parts = shlex.split(line)
            image = next(p.split("@", 1)[1] for p in parts if p.startswith("image=@"))
            points = next(p.split("@", 1)[1] for p in parts if p.startswith("points=@"))
            answer = client.query(image, points, k=3, section=DEMO_SECTION)
            assert [r["rank"] for r in answer["results"]] == [1, 2, 3]
            assert all(r["place_id"].startswith("demo-") for r in answer["results"])
            assert parts[-1] == f"http://127.0.0.1:{server.port}/v1/query"
    finally:
        server.stop()
