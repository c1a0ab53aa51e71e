"""Fixtures of the console's browser tests: a live server (tiny untrained checkpoint, real store),
Debian's chromium driven by playwright (no browser download), a SynthTown-layout run on disk, and a
screenshot of the page when a test fails."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
from playwright.sync_api import expect

from model.checkpoint import init_checkpoint
from service.app import create_app
from tests.console.console_testdata import (
    CHROMIUM,
    CHROMIUM_ARGS,
    RUN_FRAMES,
    RUN_NAME,
    SCREENSHOTS,
    SEED_FRAMES,
    SEED_SECTION,
    TIMEOUT_MS,
)
from tests.helpers.frames import encoded_frame
from tests.helpers.service import TINY_MODEL, LiveServer, auth, make_settings


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    """Keep each phase's report on the item, so the page fixture knows whether the test failed."""
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "tiny-prfusion++.pt"
    init_checkpoint(path, "prfusion++", overrides=TINY_MODEL, seed=0)
    return path


@pytest.fixture(scope="module")
def live(tmp_path_factory, tiny_checkpoint) -> Iterator[LiveServer]:
    """One server per module, with a small section ``seed`` enrolled through the API."""
    data_dir = tmp_path_factory.mktemp("console-var")
    settings = make_settings(data_dir, tiny_checkpoint, workers=1, inference_processes=False)
    server = LiveServer(create_app(settings))
    server.start()
    files, metas = [], []
    for i in range(SEED_FRAMES):
        png, scan = encoded_frame(1000 + i)
        files += [
            ("image", (f"s{i}.png", png, "image/png")),
            ("points", (f"s{i}.bin", scan, "application/octet-stream")),
        ]
        metas.append(
            f'{{"place_id": "seed-{i}", "section": "{SEED_SECTION}", "x": {i * 12.0}, "y": {i * -4.0}}}'
        )
    answer = httpx.post(
        f"{server.url}/v1/places/batch",
        files=files,
        data={"meta": metas},
        headers=auth("operator"),
        timeout=60,
    )
    assert answer.status_code == 201, answer.text
    yield server
    server.stop()


@pytest.fixture(scope="session")
def synthtown_run(tmp_path_factory) -> Path:
    """A run folder in the SynthTown layout: images/NNNNNN.png, points/NNNNNN.bin, poses.csv."""
    run = tmp_path_factory.mktemp("dataset") / RUN_NAME
    (run / "images").mkdir(parents=True)
    (run / "points").mkdir()
    rows = ["frame,x,y,z,yaw,timestamp"]
    for i in range(RUN_FRAMES):
        png, scan = encoded_frame(i)
        (run / "images" / f"{i:06d}.png").write_bytes(png)
        (run / "points" / f"{i:06d}.bin").write_bytes(scan)
        rows.append(f"{i},{i * 15.0:.1f},{30.0 * np.sin(i / 2.0):.2f},0.0,{i * 0.1:.1f},{i * 0.5:.1f}")
    (run / "poses.csv").write_text("\n".join(rows) + "\n")
    return run


@pytest.fixture(scope="module")
def browser() -> Iterator:
    """Module scope, not session: while playwright's sync API is started, its event loop counts as
    running in this thread, and asyncio.run() in any later test would fail."""
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: run `bash scripts/system-deps.sh` (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield browser
        browser.close()


class PageWatch:
    """What a page did that the tests assert on: requests to another host and console errors."""

    def __init__(self, origin: str) -> None:
        self.origin = origin
        self.foreign: list[str] = []
        self.errors: list[str] = []

    def on_request(self, route) -> None:
        url = route.request.url
        parts = urlsplit(url)
        if (
            parts.scheme in ("http", "https", "ws", "wss")
            and f"{parts.scheme}://{parts.netloc}" != self.origin
        ):
            self.foreign.append(url)
            route.abort()
        else:
            route.continue_()


@pytest.fixture
def page(browser, live, request) -> Iterator:
    """A fresh browser context on the live server; other hosts are blocked and recorded."""
    context = browser.new_context(base_url=live.url, viewport={"width": 1400, "height": 900})
    context.set_default_timeout(TIMEOUT_MS)
    expect.set_options(timeout=TIMEOUT_MS)
    watch = PageWatch(live.url)
    context.route("**/*", watch.on_request)
    page = context.new_page()
    page.on("console", lambda msg: msg.type == "error" and watch.errors.append(msg.text))
    page.on("pageerror", lambda exc: watch.errors.append(f"uncaught: {exc}"))
    page.watch = watch
    yield page
    report = getattr(request.node, "rep_call", None)
    if report is not None and report.failed:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        path = SCREENSHOTS / f"{re.sub(r'[^A-Za-z0-9._-]', '_', request.node.name)}.png"
        page.screenshot(path=str(path), full_page=True)
        print(f"screenshot of the failed page: {path}")
    context.close()
