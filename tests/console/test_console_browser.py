"""The operator console in a real browser (Debian chromium + playwright) against a live server."""

from __future__ import annotations

import re
import time

import httpx
import pytest
from playwright.sync_api import expect

from tests.console.console_testdata import RUN_FRAMES, RUN_NAME, SEED_FRAMES, SEED_SECTION, sign_in
from tests.helpers.service import auth

PAGES = [
    ("/", "#signin-form"),
    ("/docs", ".swagger-ui .info .title"),
    ("/redoc", "img[alt='redocly logo']"),  # the footer image ReDoc would take from its CDN
]


@pytest.mark.parametrize(("path", "ready"), PAGES)
def test_page_renders_offline_without_console_errors(page, path, ready):
    page.goto(path)
    expect(page.locator(ready).first).to_be_visible()
    page.wait_for_load_state("networkidle")
    assert page.watch.foreign == [], f"{path} asked another host: {page.watch.foreign}"
    assert page.watch.errors == [], f"{path} logged console errors: {page.watch.errors}"


def test_wrong_key_gets_a_clear_message_and_nothing_else(page):
    sign_in(page, None, key="not-a-key-of-this-service")
    message = page.locator("#signin-error")
    expect(message).to_be_visible()
    expect(message).to_contain_text("refused")
    expect(message).to_contain_text("401")
    expect(page.locator("#app")).to_be_hidden()
    expect(page.locator("#role-badge")).to_be_hidden()
    assert page.evaluate("sessionStorage.length") == 0


def test_reader_sees_sections_and_map_but_no_write_controls(page):
    sign_in(page, "reader")
    expect(page.locator("#role-badge")).to_have_text("role: reader")
    section = page.locator(f"#sections-list li[data-section='{SEED_SECTION}']")
    expect(section).to_contain_text(str(SEED_FRAMES))
    expect(page.locator("#map")).to_have_attribute("data-places", str(SEED_FRAMES))
    for control in ("#enrol-panel", "#delete-section", "#enrol-folder", "#enrol-files"):
        expect(page.locator(control)).to_be_hidden()
    assert page.evaluate("sessionStorage.getItem('prfusion.apiKey')") is not None

    # Clicking a place on the canvas shows its record and its thumbnail, still without a delete button.
    spot = page.evaluate("prfusionConsole.map.cssPositionOf('seed-2')")
    page.locator("#map").click(position=spot)
    expect(page.locator("#place-record dd[data-key='place_id']")).to_have_text("seed-2")
    thumb = page.locator("#place-thumb")
    expect(thumb).to_be_visible()
    _wait_until(page, "document.getElementById('place-thumb').naturalWidth > 0")
    expect(page.locator("#delete-place")).to_be_hidden()
    expect(page.locator("#health dd[data-key='places']")).to_have_text(re.compile(r"\d+"))


def test_map_zooms_at_the_cursor_pans_by_drag_and_fits_again(page):
    sign_in(page, "reader")
    expect(page.locator("#map")).to_have_attribute("data-places", str(SEED_FRAMES))
    page.click("#map-fit")  # the canvas has its size now: a known view to start from
    position = "prfusionConsole.map.cssPositionOf('seed-3')"
    fitted = page.evaluate(position)
    box = page.locator("#map").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    centre = (cx - box["x"], cy - box["y"])

    def from_centre(p: dict) -> float:
        return ((p["x"] - centre[0]) ** 2 + (p["y"] - centre[1]) ** 2) ** 0.5

    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -300)  # zoom in around the cursor: places move away from it
    _wait_until(page, f"Math.abs({position}.x - {fitted['x']}) > 1")
    zoomed = page.evaluate(position)
    assert from_centre(zoomed) > 1.3 * from_centre(fitted)

    page.mouse.down()
    page.mouse.move(cx + 60, cy + 40, steps=5)
    page.mouse.up()
    dragged = page.evaluate(position)
    assert abs(dragged["x"] - zoomed["x"] - 60) < 2 and abs(dragged["y"] - zoomed["y"] - 40) < 2

    page.click("#map-fit")
    refitted = page.evaluate(position)
    assert abs(refitted["x"] - fitted["x"]) < 1 and abs(refitted["y"] - fitted["y"]) < 1
    assert page.watch.errors == []


def test_query_with_the_image_alone_shows_the_servers_answer(page, live, synthtown_run):
    """One-sensor queries are the model's business: the page sends what it has and shows the answer."""
    image = synthtown_run / "images" / "000002.png"
    direct = httpx.post(
        f"{live.url}/v1/query",
        files={"image": (image.name, image.read_bytes(), "image/png")},
        headers=auth("reader"),
        timeout=60,
    )
    sign_in(page, "reader")
    page.set_input_files("#query-image", str(image))
    page.click("#query-submit")
    if direct.status_code == 200:
        expect(page.locator("#query-results figure.match")).to_have_count(len(direct.json()["results"]))
    else:
        error = page.locator("#query-error")
        expect(error).to_contain_text(str(direct.status_code))
        expect(error).to_contain_text(direct.json()["detail"][:60])


def test_operator_enrols_a_folder_queries_and_deletes(page, live, synthtown_run):
    sign_in(page, "operator")
    expect(page.locator("#role-badge")).to_have_text("role: operator")
    expect(page.locator("#enrol-panel")).to_be_visible()

    page.set_input_files("#enrol-folder", str(synthtown_run))
    expect(page.locator("#enrol-summary")).to_contain_text(f"{RUN_FRAMES} frames")
    expect(page.locator("#enrol-section")).to_have_value(RUN_NAME)
    page.click("#enrol-submit")
    expect(page.locator("#enrol-status")).to_contain_text(f"Enrolled {RUN_FRAMES} of {RUN_FRAMES} frames")
    expect(page.locator("#enrol-errors li")).to_have_count(0)
    expect(page.locator(f"#sections-list li[data-section='{RUN_NAME}'] .count")).to_have_text(str(RUN_FRAMES))
    expect(page.locator("#map")).to_have_attribute("data-places", str(RUN_FRAMES))

    # Query with frame 3 of the run: it comes first at distance ~0, with its thumbnail beside the query's.
    page.set_input_files("#query-image", str(synthtown_run / "images" / "000003.png"))
    page.set_input_files("#query-points", str(synthtown_run / "points" / "000003.bin"))
    page.click("#query-submit")
    first = page.locator("#query-results figure.match").first
    expect(first).to_have_attribute("data-rank", "1")
    target = f"{RUN_NAME}-000003"
    expect(first).to_have_attribute("data-place-id", target)
    distance = float(re.search(r"d=([0-9.eE+-]+)", first.inner_text()).group(1))
    assert distance < 1e-3
    expect(page.locator("#query-timing")).to_contain_text("server time")
    # Polled from Python: wait_for_function's polling compiles its predicate with eval, which the
    # page's CSP (script-src 'self') refuses whenever the first check is not already true.
    _wait_until(page, "[...document.querySelectorAll('#query-results img')].every(i => i.naturalWidth > 0)")
    expect(page.locator("#map")).not_to_have_attribute("data-hits", "0")

    # Delete it: the confirmation names it; afterwards it is gone from the map and from the API.
    first.click()
    expect(page.locator("#place-record dd[data-key='place_id']")).to_have_text(target)
    page.click("#delete-place")
    expect(page.locator("#confirm-text")).to_contain_text(target)
    page.click("#confirm-ok")
    expect(page.locator("#map")).to_have_attribute("data-places", str(RUN_FRAMES - 1))
    listed = httpx.get(
        f"{live.url}/v1/places", params={"section": RUN_NAME}, headers=auth("reader"), timeout=10
    ).json()["places"]
    assert len(listed) == RUN_FRAMES - 1 and target not in {p["place_id"] for p in listed}
    gone = httpx.get(f"{live.url}/v1/places/{target}/thumbnail", headers=auth("reader"), timeout=10)
    assert gone.status_code == 404


def test_refused_frames_are_listed_with_the_server_detail(page, live, tmp_path, synthtown_run):
    """Loose files with typed positions; one scan is too small: the rest is enrolled, it is listed."""
    small = tmp_path / "000001.bin"
    small.write_bytes((synthtown_run / "points" / "000001.bin").read_bytes()[: 16 * 10])  # 10 points
    files = [
        str(synthtown_run / "images" / "000000.png"),
        str(synthtown_run / "points" / "000000.bin"),
        str(synthtown_run / "images" / "000001.png"),
        str(small),
    ]
    sign_in(page, "operator")
    page.set_input_files("#enrol-files", files)
    page.fill("#enrol-section", "typed")
    expect(page.locator("#enrol-positions tbody tr")).to_have_count(2)
    page.click("#enrol-submit")
    expect(page.locator("#enrol-status")).to_contain_text("need a position")
    for row, (x, y) in zip(page.locator("#enrol-positions tbody tr").all(), [(1, 2), (3, 4)], strict=True):
        row.locator("input[name=x]").fill(str(x))
        row.locator("input[name=y]").fill(str(y))
    page.click("#enrol-submit")
    expect(page.locator("#enrol-status")).to_contain_text("Enrolled 1 of 2 frames")
    expect(page.locator("#enrol-status")).to_contain_text("1 frames were refused")
    error = page.locator("#enrol-errors li")
    expect(error).to_have_count(1)
    expect(error).to_contain_text("000001")
    expect(error).to_contain_text("422")
    placed = httpx.get(f"{live.url}/v1/places/typed-000000", headers=auth("reader"), timeout=10).json()
    assert (placed["x"], placed["y"]) == (1.0, 2.0)
    assert (
        httpx.get(f"{live.url}/v1/places/typed-000001", headers=auth("reader"), timeout=10).status_code == 404
    )


def test_a_dataset_folder_offers_its_runs(page, live, tmp_path, synthtown_run):
    """A SynthTown dataset folder (manifest + several runs): the operator picks the run to enrol."""
    dataset = tmp_path / "town-dataset"
    for run, frames in (("db_sun", [0, 1]), ("q_rain", [4, 5, 6])):
        for sub in ("images", "points"):
            (dataset / run / sub).mkdir(parents=True)
        rows = ["frame,x,y,z,yaw,timestamp"]
        for i in frames:
            for sub, ext in (("images", "png"), ("points", "bin")):
                name = f"{i:06d}.{ext}"
                (dataset / run / sub / name).write_bytes((synthtown_run / sub / name).read_bytes())
            rows.append(f"{i},{i * 3.0},{i * -2.0},0,0,{i}")
        (dataset / run / "poses.csv").write_text("\n".join(rows) + "\n")
    (dataset / "manifest.json").write_text('{"runs": []}')
    sign_in(page, "operator")
    page.set_input_files("#enrol-folder", str(dataset))
    expect(page.locator("#enrol-run-label")).to_be_visible()
    expect(page.locator("#enrol-run option")).to_have_count(2)
    expect(page.locator("#enrol-run option").nth(1)).to_have_text(re.compile(r"q_rain: 3 pairs$"))
    page.select_option("#enrol-run", index=1)
    page.fill("#enrol-section", "rain-run")
    expect(page.locator("#enrol-summary")).to_contain_text("3 frames")
    page.click("#enrol-submit")
    expect(page.locator("#enrol-status")).to_contain_text("Enrolled 3 of 3 frames into section rain-run")
    places = httpx.get(
        f"{live.url}/v1/places", params={"section": "rain-run"}, headers=auth("reader"), timeout=10
    ).json()["places"]
    assert sorted((p["place_id"], p["x"], p["y"]) for p in places) == [
        ("rain-run-000004", 12.0, -8.0),
        ("rain-run-000005", 15.0, -10.0),
        ("rain-run-000006", 18.0, -12.0),
    ]


def test_operator_deletes_a_section_after_a_confirmation_naming_it(page, live):
    sign_in(page, "operator")
    page.locator("#sections-list li[data-section='typed']").click()
    expect(page.locator("#map-title")).to_have_text("Map: typed")
    page.click("#delete-section")
    expect(page.locator("#confirm-text")).to_contain_text("typed")
    page.click("#confirm-ok")
    expect(page.locator("#sections-list li[data-section='typed']")).to_have_count(0)
    sections = httpx.get(f"{live.url}/v1/sections", headers=auth("reader"), timeout=10).json()["sections"]
    assert "typed" not in {s["section"] for s in sections}


def _wait_until(page, expression: str, timeout_s: float = 60.0) -> None:
    """Poll a JavaScript expression until it is truthy (page.evaluate runs outside the page's CSP)."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(expression):
        assert time.monotonic() < deadline, f"not true within {timeout_s:.0f} s: {expression}"
        time.sleep(0.1)
