"""Screenshot of the operator console with a section and a query's matches (docs/img/console.png).

Start the demo service first (`make serve`, or `prfusion serve --demo --data-dir DIR --port PORT`),
then: `python scripts/console_screenshot.py --url http://127.0.0.1:8000 --keys var/keys`. It drives
Debian's chromium (installed by scripts/system-deps.sh) through playwright, like tests/console.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from playwright.sync_api import expect, sync_playwright

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]


def operator_key(keys_file: Path) -> str:
    for line in keys_file.read_text().splitlines():
        role, _, token = line.split("#", 1)[0].strip().partition(":")
        if role == "operator" and token:
            return token.strip()
    raise SystemExit(f"{keys_file} has no operator key")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--keys", type=Path, default=REPO / "var" / "keys", help="keys file of --demo")
    parser.add_argument("--section", default="demo")
    parser.add_argument("--image", type=Path, default=REPO / "examples" / "query.png")
    parser.add_argument("--points", type=Path, default=REPO / "examples" / "query.bin")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "console.png")
    args = parser.parse_args()

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page(base_url=args.url, viewport={"width": 1400, "height": 960})
        page.set_default_timeout(120_000)
        page.goto("/")
        page.fill("#api-key", operator_key(args.keys))
        page.click("#signin-form button[type=submit]")
        page.locator(f"#sections-list li[data-section='{args.section}']").click()
        expect(page.locator("#map-title")).to_have_text(f"Map: {args.section}")
        page.set_input_files("#query-image", str(args.image))
        page.set_input_files("#query-points", str(args.points))
        page.fill("#query-k", "5")
        page.click("#query-submit")
        page.locator("#query-results figure.match").first.click()
        images = "[...document.querySelectorAll('#query-results img, #place-thumb')]"
        while not page.evaluate(f"{images}.every(i => i.naturalWidth > 0)"):  # outside the page's CSP
            page.wait_for_timeout(100)
        page.evaluate("window.prfusionConsole.map.fit()")
        page.wait_for_timeout(300)  # one animation frame for the canvas
        args.out.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(args.out), full_page=True)
        browser.close()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
