"""The replay timeline and the A/B overlay in headless Chromium (issue 8, deliverable 7).

A served replay (``needlebench replay FILE --paused``) of the EM session of
``tests.replay_sessions`` (events "puncture" at 2.2 s and "target reached" at 3.7 s), with a
software-in-the-loop re-run of it at a higher kp written beside it: the Replay panel seeks by
event, scrubber and typed time, plays, changes rate and loop, and plots the session with a
zoom that fetches the samples at full rate; the Recording panel overlays the re-run on its
original. On a live bench the Replay panel stays hidden, without asking the server.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from backend.replay.rerun import rerun
from tests.conftest import Served, chromium_path, serving
from tests.e2e.test_console import POLL_MS
from tests.e2e.test_controller_console import WAIT_MS, _wait_text
from tests.replay_sessions import GAINS_2, em_bench, record_em_session

pytestmark = pytest.mark.e2e

PUNCTURE_S = 2.2  # tests.replay_sessions: the events' times from the session's start
TARGET_S = 3.7
SESSION_S = 5.0
AT_S = 0.01  # a seek lands on the tick at or after the time asked: 500 Hz ticks
RERUN_KP = 0.8
# colours of the plotted lines (console.js): measured in the timeline, A and B in the overlay
MEASURED_RGB = (0x1F, 0x77, 0xB4)
A_RGB, B_RGB = (0x1F, 0x77, 0xB4), (0xD6, 0x27, 0x28)


@dataclass
class ReplayServed:
    served: Served
    session: Path
    rerun: Path


@pytest.fixture(scope="module")
def replay_served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ReplayServed]:
    """The session, its re-run with kp 0.8 in the same sessions directory, and the session
    served paused (the replay bench's data_dir is absolute: the list shows both)."""
    if chromium_path() is None:
        pytest.fail("Chromium is not installed: `make test` installs Debian's chromium with apt")
    tmp = tmp_path_factory.mktemp("replay-console")
    session = record_em_session(tmp)
    out = tmp / "data" / "sessions" / "trial-rerun.mcap"
    rerun(session, out, em_bench(tmp, "kp.yaml", gains={**GAINS_2, "kp": RERUN_KP}))
    with serving(tmp, "replay", str(session), "--no-viz", "--paused") as served:
        yield ReplayServed(served, session, out)


def _page(browser: Any, url: str, errors: list[str], blank: str | None = None) -> Any:
    """The console; every console error (with the URL it names) and page error is kept."""
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    if blank is not None:  # the embedded 3D view: software WebGL takes a core here
        page.route(
            f"{blank}/**",
            lambda route: route.fulfill(status=200, content_type="text/html", body="<html></html>"),
        )

    def on_console(m: Any) -> None:
        if m.type == "error":
            errors.append(f"console error: {m.text} @ {m.location.get('url', '')}")

    page.on("console", on_console)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.goto(url + "/")
    return page


def _wait(page: Any, script: str, arg: Any = None) -> None:
    page.wait_for_function(script, arg=arg, timeout=WAIT_MS, polling=POLL_MS)


def _until(api: httpx.Client, done: Callable[[dict[str, Any]], bool], what: str) -> dict[str, Any]:
    """The replay's status once ``done`` says so (the seek lands a few ticks later)."""
    deadline = time.monotonic() + WAIT_MS / 1000
    while True:
        r = api.get("/api/replay")
        assert r.status_code == 200, r.text
        status: dict[str, Any] = r.json()
        if done(status):
            return status
        assert time.monotonic() < deadline, f"{what}: never got there: {status}"
        time.sleep(0.05)


def _near(t_s: float) -> Callable[[dict[str, Any]], bool]:
    return lambda s: abs(float(s["position_s"]) - t_s) < AT_S


def _coloured_pixels(page: Any, canvas: str, rgb: tuple[int, int, int]) -> int:
    """Opaque pixels of ``canvas`` within 40 of ``rgb`` per channel: a drawn line of that colour."""
    return int(
        page.evaluate(
            """([sel, rgb]) => {
              const c = document.querySelector(sel);
              const px = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
              let n = 0;
              for (let i = 0; i < px.length; i += 4) {
                if (px[i + 3] > 200 && Math.abs(px[i] - rgb[0]) < 40
                    && Math.abs(px[i + 1] - rgb[1]) < 40 && Math.abs(px[i + 2] - rgb[2]) < 40) n++;
              }
              return n;
            }""",
            [canvas, list(rgb)],
        )
    )


def _drag(page: Any, canvas: str, from_frac: float, to_frac: float) -> None:
    """Drag across the plot area of ``canvas`` (console.js PLOT_PAD: 52 px left, 10 right)."""
    page.locator(canvas).scroll_into_view_if_needed()
    box = page.locator(canvas).bounding_box()
    left, right = box["x"] + 52, box["x"] + box["width"] - 10
    y = box["y"] + box["height"] / 2
    page.mouse.move(left + from_frac * (right - left), y)
    page.mouse.down()
    page.mouse.move(left + to_frac * (right - left), y, steps=6)
    page.mouse.up()


def _dataset(page: Any, selector: str) -> dict[str, str]:
    return dict(page.evaluate("(sel) => ({...document.querySelector(sel).dataset})", selector))


def _window(data: dict[str, str]) -> tuple[float, float]:
    t0, t1 = data["window"].split(",")
    return float(t0), float(t1)


def _expected(errors: list[str]) -> list[str]:
    """The errors left once the 4xx answers Chromium logs and these tests ask for are taken out
    (a seek past the end, a field that does not exist)."""
    expected = {
        ("422", "/api/replay/seek"),
        ("422", "/api/replay/series"),
    }

    def is_expected(e: str) -> bool:
        text, _, url = e.rpartition(" @ ")
        status = re.search(r"status of (\d{3})", text)
        return (
            text.startswith("console error: Failed to load resource")
            and status is not None
            and (status.group(1), urlsplit(url).path) in expected
        )

    return [e for e in errors if not is_expected(e)]


def test_replay_panel_seeks_by_event_scrubber_and_time_plays_and_sets_rate_and_loop(
    replay_served: ReplayServed, browser: Any
) -> None:
    served = replay_served.served
    errors: list[str] = []
    with served.client() as api:
        page = _page(browser, served.url, errors)
        try:
            # the panel, the file, the two event marks on the scrubber and in the list
            page.wait_for_selector("#replay-panel", state="visible", timeout=WAIT_MS)
            assert page.locator("#replay-file").inner_text() == replay_served.session.name
            page.wait_for_selector("#replay-events li >> nth=1", timeout=WAIT_MS)
            marks = page.locator("#replay-marks .mark")
            titles = marks.evaluate_all("ms => ms.map(m => m.title)")
            assert len(titles) == 2, titles
            assert titles[0].startswith(f"puncture at {PUNCTURE_S:.3f} s"), titles
            assert titles[1].startswith(f"target reached at {TARGET_S:.3f} s"), titles
            lefts = marks.evaluate_all("ms => ms.map(m => parseFloat(m.style.left))")
            assert lefts == pytest.approx([44.0, 74.0], abs=0.1)  # 2.2 s and 3.7 s of 5 s

            # seek by clicking the event: the status and the play head say 2.2 s
            page.click('#replay-events button[data-label="puncture"]')
            _until(api, _near(PUNCTURE_S), "seek to the puncture")
            _wait(
                page,
                """(t) => Math.abs(Number(document.querySelector('#replay-scrub').value) - t) < 0.01
                  && Math.abs(Number(document.querySelector('#tl-plot').dataset.playhead) - t)
                     < 0.01""",
                PUNCTURE_S,
            )
            _wait_text(page, "#replay-message", "at “puncture”")

            # rate, then play advances the position, pause holds it
            page.select_option("#replay-rate", "0.5")
            _until(api, lambda s: s["rate"] == 0.5, "rate 0.5")
            page.click("#replay-play")
            _until(
                api,
                lambda s: s["playing"] and float(s["position_s"]) > PUNCTURE_S + 0.05,
                "play",
            )
            _wait_text(page, "#replay-play", "Pause")
            page.click("#replay-play")
            held = _until(api, lambda s: not s["playing"], "pause")
            assert PUNCTURE_S < float(held["position_s"]) < SESSION_S, held
            _wait_text(page, "#replay-play", "Play")
            page.select_option("#replay-rate", "max")
            _until(api, lambda s: s["rate"] == "max", "rate max")
            page.select_option("#replay-rate", "2")
            _until(api, lambda s: s["rate"] == 2.0, "rate 2")
            page.check("#replay-loop")
            _until(api, lambda s: s["loop"] is True, "loop on")

            # seek by the scrubber (its change event) and by a typed time
            page.locator("#replay-scrub").fill("3")
            _until(api, _near(3.0), "scrubber to 3 s")
            page.fill("#replay-time", "1.5")
            page.press("#replay-time", "Enter")
            _until(api, _near(1.5), "typed 1.5 s")
            _wait(
                page,
                "() => Math.abs(Number(document.querySelector('#replay-scrub').value) - 1.5) < 0.01",
            )
            # an error from the API is shown in the panel, as the API words it
            page.fill("#replay-time", "99")
            page.press("#replay-time", "Enter")
            _wait_text(page, "#replay-message", "the session lasts 5.000 s")
            assert "error" in (page.locator("#replay-message").get_attribute("class") or "")
        finally:
            page.close()
    assert _expected(errors) == [], errors


def test_timeline_draws_the_session_binned_and_a_zoom_window_at_full_rate(
    replay_served: ReplayServed, browser: Any
) -> None:
    errors: list[str] = []
    page = _page(browser, replay_served.served.url, errors)
    try:
        # the whole session: reference, measured and command, binned, drawn
        _wait(page, "() => Number(document.querySelector('#tl-plot').dataset.points) > 0")
        whole = _dataset(page, "#tl-plot")
        assert whole["fullRate"] == "false", whole
        assert whole["series"] == "3", whole
        assert _window(whole) == pytest.approx((0.0, SESSION_S), abs=1e-3)
        assert _coloured_pixels(page, "#tl-plot", MEASURED_RGB) > 200
        assert "min/max per" in page.locator("#tl-info").inner_text()
        assert page.locator("#tl-legend").inner_text().split("\n") == [
            "reference (deg)",
            "measured (deg)",
            "command (deg)",
        ]

        # zoom: a drag across 2.0-2.75 s fetches that window, at full rate
        _drag(page, "#tl-plot", 0.40, 0.55)
        _wait(
            page,
            """(n) => { const d = document.querySelector('#tl-plot').dataset;
              return Number(d.fetches) > n && d.fullRate === 'true'; }""",
            int(whole["fetches"]),
        )
        zoomed = _dataset(page, "#tl-plot")
        assert _window(zoomed) == pytest.approx((2.0, 2.75), abs=0.05), zoomed
        assert int(zoomed["points"]) > 0
        assert page.locator("#tl-info").inner_text().startswith("full rate")
        # another field keeps the window; "whole session" brings the binned session back
        page.select_option("#tl-series", "controller|error_deg")
        _wait(
            page,
            """() => { const d = document.querySelector('#tl-plot').dataset;
              return d.series === '1' && d.fullRate === 'true'; }""",
        )
        page.click("#tl-whole")
        _wait(page, "() => document.querySelector('#tl-plot').dataset.fullRate === 'false'")
        assert _window(_dataset(page, "#tl-plot")) == pytest.approx((0.0, SESSION_S), abs=1e-3)
        # a field the topic does not have: the API's words in the panel
        page.select_option("#tl-series", "custom")
        page.fill("#tl-topic", "controller")
        page.fill("#tl-field", "no_such_field")
        page.click("#tl-plot-custom")
        _wait_text(page, "#tl-message", "topic 'controller' has no field 'no_such_field'")
    finally:
        page.close()
    assert _expected(errors) == [], errors


def test_ab_overlays_the_rerun_on_its_original_and_zooms(
    replay_served: ReplayServed, browser: Any
) -> None:
    errors: list[str] = []
    page = _page(browser, replay_served.served.url, errors)
    try:
        # the re-run and its original chosen by default, both drawn, aligned on their start
        _wait(page, "() => document.querySelector('#ab-plot').dataset.series === '2'")
        assert page.locator("#ab-a").input_value() == "trial"
        assert page.locator("#ab-b").input_value() == "trial-rerun"
        assert page.locator("#ab-series").input_value() == "controller|command_deg"
        ab = _dataset(page, "#ab-plot")
        assert ab["sessions"] == "trial,trial-rerun", ab
        assert ab["fullRate"] == "false", ab
        assert _window(ab) == pytest.approx((0.0, SESSION_S), abs=1e-3)
        legend = page.locator("#ab-legend").inner_text().split("\n")
        assert legend == ["A: trial", "B: trial-rerun (re-run of trial)"], legend
        page.locator("#ab-plot").scroll_into_view_if_needed()
        assert _coloured_pixels(page, "#ab-plot", A_RGB) > 200
        assert _coloured_pixels(page, "#ab-plot", B_RGB) > 200
        # the same zoom by drag: both sessions at full rate over the window
        _drag(page, "#ab-plot", 0.20, 0.30)
        _wait(
            page,
            """() => { const d = document.querySelector('#ab-plot').dataset;
              return d.fullRate === 'true' && d.series === '2'; }""",
        )
        assert _window(_dataset(page, "#ab-plot")) == pytest.approx((1.0, 1.5), abs=0.05)
        assert page.locator("#ab-message").inner_text() == ""
    finally:
        page.close()
    assert _expected(errors) == [], errors


def test_live_bench_hides_the_replay_panel(served_bench: Served, browser: Any) -> None:
    errors: list[str] = []
    page = _page(browser, served_bench.url, errors, blank=served_bench.viser_url)
    try:
        # the first telemetry decides: no `replay` in it, no panel and no request for one
        page.wait_for_selector("#replay-panel[data-mode='live']", state="attached", timeout=WAIT_MS)
        assert page.locator("#replay-panel").is_hidden()
    finally:
        page.close()
    assert errors == [], errors
