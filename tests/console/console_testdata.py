"""Constants and helpers of the console's browser tests (imported by conftest and the tests)."""

from __future__ import annotations

from pathlib import Path

from tests.helpers.service import TOKENS

CHROMIUM = Path("/usr/bin/chromium")
SCREENSHOTS = Path(__file__).resolve().parents[2] / "var" / "test-screenshots"  # kept after the run
TIMEOUT_MS = 60_000  # generous: the reference box is a loaded 2-core machine
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
SEED_SECTION = "seed"
SEED_FRAMES = 4
RUN_NAME = "town-db"
RUN_FRAMES = 8


def sign_in(page, role: str | None, key: str | None = None) -> None:
    page.goto("/")
    page.fill("#api-key", key if key is not None else TOKENS[role])
    page.click("#signin-form button[type=submit]")
