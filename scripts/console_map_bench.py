"""Time the console map's redraw for 1,000 / 10,000 / 50,000 synthetic places in headless chromium.

Against a running service (`make serve`): `python scripts/console_map_bench.py --url URL --key KEY`.
Each figure is the mean of 20 pan/zoom steps of `window.prfusionConsole.map.draw()`; the README's
figures came from this on the loaded 2-core reference box.
"""

from __future__ import annotations

import argparse

from playwright.sync_api import sync_playwright

STEP = """(n) => {
  const m = prfusionConsole.map;
  const places = Array.from({length: n}, (_, i) =>
    ({place_id: 'p' + i, section: 'x', x: Math.cos(i) * i * 0.01, y: Math.sin(i) * i * 0.01}));
  m.setPlaces(places);
  const t0 = performance.now();
  for (let r = 0; r < 20; r++) { m.scale *= 1.01; m.draw(); }
  return (performance.now() - t0) / 20;
}"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--key", required=True, help="any key of the service (reader is enough)")
    args = parser.parse_args()
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path="/usr/bin/chromium", args=["--headless", "--no-sandbox", "--disable-gpu"]
        )
        page = browser.new_page(base_url=args.url, viewport={"width": 1400, "height": 900})
        page.goto("/")
        page.fill("#api-key", args.key)
        page.click("#signin-form button[type=submit]")
        page.wait_for_selector("#app:not([hidden])")
        for n in (1_000, 10_000, 50_000):
            print(f"{n} places: {page.evaluate(STEP, n):.2f} ms per redraw (mean of 20 pan/zoom steps)")
        browser.close()


if __name__ == "__main__":
    main()
