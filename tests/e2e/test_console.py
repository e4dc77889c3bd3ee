"""The operator console in headless Chromium (Debian's, driven by Playwright's Python API)."""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest

from tests.conftest import Served, chromium_path

pytestmark = pytest.mark.e2e

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
    "--disable-quic",
]

# page.wait_for_function polls on animation frames by default, which a page busy drawing the
# embedded 3D view (software WebGL here) delays for seconds: poll on a timer instead
POLL_MS = 100


def _blank_3d_view(page: Any, served: Served) -> None:
    """The embedded 3D view as a blank page: software WebGL on this VM takes a core, and these
    tests are about the panels (the first test loads the real view)."""
    page.route(
        f"{served.viser_url}/**",
        lambda route: route.fulfill(status=200, content_type="text/html", body="<html></html>"),
    )


def put_reference(
    api: httpx.Client, body: dict[str, object], timeout_s: float = 10.0
) -> httpx.Response:
    """Set a reference; on a loaded machine the feedback may be a moment stale after the test
    before (the core refuses to close the loop then: 409 'no fresh feedback'), so ask again."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = api.put("/api/controller/reference", json=body)
        if r.status_code != 409 or "no fresh feedback" not in r.text or time.monotonic() > deadline:
            return r
        time.sleep(0.1)


def test_console_sets_a_reference_sees_the_angle_and_estops(served_bench: Served) -> None:
    path = chromium_path()
    if path is None:
        pytest.fail("Chromium is not installed: `make test` installs Debian's chromium with apt")
    from playwright.sync_api import sync_playwright

    with httpx.Client(base_url=served_bench.url) as api:
        if api.get("/api/controller").json()["state"] in ("faulted", "estopped"):
            api.post("/api/controller/reset")

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            page.on(
                "console",
                lambda m: (
                    errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None
                ),
            )
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.goto(served_bench.url + "/")
            # every device of the simulated bench is listed as connected with a live rate
            page.wait_for_function(
                "document.querySelectorAll('#devices tbody tr').length === 6", timeout=15_000
            )
            links = page.locator("#devices tbody td.up").all_inner_texts()
            assert links == ["connected"] * 6
            assert page.locator("#viser").get_attribute("src", timeout=15_000)
            # the live FBG shape: solved and skipped counts are shown and move
            page.wait_for_selector(
                "#shapes-panel:not([hidden]) tr[data-shape='fbg_shape']", timeout=20_000
            )
            solved = int(page.locator("tr[data-shape='fbg_shape'] td.solved").inner_text())
            cell = "tr[data-shape='fbg_shape'] td.solved"
            page.wait_for_function(
                "([sel, n]) => parseInt(document.querySelector(sel).textContent) > n",
                arg=[cell, solved],
                timeout=20_000,
                polling=POLL_MS,
            )
            assert page.locator("tr[data-shape='fbg_shape'] td.skipped").inner_text().isdigit()

            page.select_option("#waveform", "sine")
            page.fill("#amplitude", "10")
            page.fill("#period", "4")
            page.click("#apply")
            page.wait_for_function(
                "document.getElementById('state').textContent === 'running'", timeout=20_000
            )
            first = page.locator("#measured").inner_text()
            page.wait_for_function(
                "(v) => document.getElementById('measured').textContent !== v",
                arg=first,
                timeout=20_000,
                polling=POLL_MS,
            )
            # the measured angle actually moves away from zero with the sine
            page.wait_for_function(
                "Math.abs(parseFloat(document.getElementById('measured').textContent)) > 4",
                timeout=20_000,
                polling=POLL_MS,
            )

            page.click("#estop")
            page.wait_for_function(
                "document.getElementById('state').textContent === 'estopped'", timeout=15_000
            )
            assert re.search("E-STOP", page.locator("#banner").inner_text())
            assert page.locator("#banner").is_visible()
            page.click("#reset")
            page.wait_for_function(
                "document.getElementById('state').textContent === 'idle'", timeout=15_000
            )
        finally:
            browser.close()
    assert errors == []


def _idle(api: httpx.Client) -> None:
    """Bring the controller to idle through the REST API (each reply carries the new state)."""
    state = api.get("/api/controller").json()["state"]
    if state in ("running", "paused"):
        state = api.post("/api/controller/stop").json()["state"]
    if state == "armed":
        state = api.post("/api/controller/disarm").json()["state"]
    if state in ("faulted", "estopped"):
        state = api.post("/api/controller/reset").json()["state"]
    assert state == "idle", state


def _axis(api: httpx.Client, name: str = "motor_neg") -> dict[str, Any]:
    r = api.get(f"/api/axes/{name}")
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def _wait_axis(
    api: httpx.Client, done: Callable[[dict[str, Any]], bool], name: str = "motor_neg"
) -> None:
    """Clean-up only (the browser checks wait on the page): poll the REST state of an axis."""
    deadline = time.monotonic() + 5.0
    while not done(a := _axis(api, name)):
        assert time.monotonic() < deadline, f"{name} never got there: {a}"
        time.sleep(0.05)


def test_console_drives_panel_enables_jogs_and_shows_refusals(served_bench: Served) -> None:
    path = chromium_path()
    if path is None:
        pytest.fail("Chromium is not installed: `make test` installs Debian's chromium with apt")
    from playwright.sync_api import sync_playwright

    row = "tr[data-axis='motor_neg']"
    cell = f"{row} td.{{}}"
    button = f"{row} button[data-action='{{}}']"
    position_js = f'parseFloat(document.querySelector("{row} td.position .value").textContent)'
    errors: list[str] = []
    start: float | None = None
    with httpx.Client(base_url=served_bench.url, timeout=10.0) as api, sync_playwright() as pw:
        _idle(api)
        browser = pw.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            _blank_3d_view(page, served_bench)
            page.on(
                "console",
                lambda m: (
                    errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None
                ),
            )
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.goto(served_bench.url + "/")

            # both tendon axes are listed, live from telemetry, with their role, unit and limits
            page.wait_for_function(
                "document.querySelector(\"tr[data-axis='motor_pos'] td.state\") !== null"
                f' && document.querySelector("{row} td.state") !== null',
                timeout=15_000,
                polling=POLL_MS,
            )
            assert page.locator("#axes tbody tr[data-axis]").count() == 2
            assert "tendon negative" in page.locator(cell.format("name")).inner_text()
            assert (
                "tendon positive" in page.locator("tr[data-axis='motor_pos'] td.name").inner_text()
            )
            assert "[-5, 8]" in page.locator(cell.format("position")).inner_text()
            assert page.locator(cell.format("homing")).inner_text() in ("not_homed", "homed")

            # while the bend controller runs it owns the tendons: their controls are disabled
            # and say why; idle again, they come back
            r = put_reference(api, {"waveform": "constant", "offset_deg": 0})
            assert r.status_code == 200, r.text
            assert r.json()["state"] == "running", r.text
            try:
                page.wait_for_function(
                    "(sel) => document.querySelector(sel).disabled",
                    arg=button.format("enable"),
                    timeout=15_000,
                    polling=POLL_MS,
                )
                assert "bend controller" in (
                    page.locator(button.format("enable")).get_attribute("title") or ""
                )
                assert page.locator(button.format("quick-stop")).is_disabled()
                assert page.locator(f"{row} .badge").is_visible()
            finally:
                _idle(api)
            page.wait_for_function(
                "(sel) => !document.querySelector(sel).disabled",
                arg=button.format("enable"),
                timeout=15_000,
                polling=POLL_MS,
            )
            assert not page.locator(f"{row} .badge").is_visible()

            # powered off in idle: jog and move wait for Enable
            page.wait_for_function(
                "(sel) => document.querySelector(sel).textContent === 'switch_on_disabled'",
                arg=cell.format("state"),
                timeout=15_000,
                polling=POLL_MS,
            )
            assert page.locator(button.format("jog-minus")).is_disabled()
            assert "enable the axis first" in (
                page.locator(button.format("move")).get_attribute("title") or ""
            )

            page.click(button.format("enable"))
            page.wait_for_function(
                "(sel) => document.querySelector(sel).textContent === 'operation_enabled'",
                arg=cell.format("state"),
                timeout=15_000,
                polling=POLL_MS,
            )
            page.wait_for_function(
                "(sel) => !document.querySelector(sel).disabled",
                arg=button.format("jog-minus"),
                timeout=15_000,
                polling=POLL_MS,
            )
            start = float(page.evaluate(position_js))

            # jog by -0.2 mm: the position cell follows
            page.fill(f"{row} input.jog-step", "0.2")
            page.click(button.format("jog-minus"))
            page.wait_for_function(
                f"(target) => Math.abs({position_js} - target) < 0.01",
                arg=start - 0.2,
                timeout=15_000,
                polling=POLL_MS,
            )
            assert page.locator("#axes-message").inner_text() == ""

            # a move beyond the 8 mm limit is refused; the server's reason is shown in the panel
            page.fill(f"{row} input.move-target", "9")
            page.click(button.format("move"))
            page.wait_for_function(
                "document.getElementById('axes-message').textContent"
                ".includes('outside the software limits')",
                timeout=15_000,
                polling=POLL_MS,
            )
            message = page.locator("#axes-message")
            assert message.is_visible()
            assert "[-5.0, 8.0] mm" in message.inner_text()
            assert "motor_neg" in message.inner_text()
            assert "error" in (message.get_attribute("class") or "")

            # back where it was: a successful command clears the message
            page.fill(f"{row} input.move-target", f"{start:.4f}")
            page.click(button.format("move"))
            page.wait_for_function(
                f"(target) => Math.abs({position_js} - target) < 0.01"
                " && document.getElementById('axes-message').textContent === ''",
                arg=start,
                timeout=15_000,
                polling=POLL_MS,
            )

            page.click(button.format("disable"))
            page.wait_for_function(
                "(sel) => document.querySelector(sel).textContent === 'switch_on_disabled'",
                arg=cell.format("state"),
                timeout=15_000,
                polling=POLL_MS,
            )
            page.wait_for_function(
                "(sel) => document.querySelector(sel).disabled",
                arg=button.format("jog-plus"),
                timeout=15_000,
                polling=POLL_MS,
            )
        finally:
            browser.close()
            # whatever happened above, leave motor_neg powered off where it started
            _idle(api)
            if start is not None and abs(_axis(api)["position"] - start) > 0.01:
                api.post("/api/axes/motor_neg/enable")
                _wait_axis(api, lambda a: a["enabled"])
                api.post("/api/axes/motor_neg/move", json={"position": start})
                _wait_axis(api, lambda a: abs(a["position"] - start) < 0.01)
            api.post("/api/axes/motor_neg/disable")
    # the refused move is the one expected network error (Chromium logs every 4xx)
    expected = "Failed to load resource: the server responded with a status of 422"
    assert [e for e in errors if expected not in e] == []


def test_console_switches_the_feedback_while_idle_only(served_bench: Served) -> None:
    path = chromium_path()
    if path is None:
        pytest.fail("Chromium is not installed: `make test` installs Debian's chromium with apt")
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with httpx.Client(base_url=served_bench.url, timeout=10.0) as api, sync_playwright() as pw:
        _idle(api)
        browser = pw.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            _blank_3d_view(page, served_bench)
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.goto(served_bench.url + "/")
            # every bend estimator is listed with its live estimate; the feedback one is marked
            page.wait_for_function(
                "document.querySelectorAll('#angles tbody tr').length >= 2"
                " && document.querySelector('#feedback').options.length >= 2",
                timeout=15_000,
                polling=POLL_MS,
            )
            assert page.locator("#feedback").input_value() == "em_fused"
            assert page.locator("#angles tr.feedback-row").get_attribute("data-estimator") == (
                "em_fused"
            )
            page.wait_for_function(
                "document.querySelector(\"#angles tr[data-estimator='em_angle'] td.num\")"
                ".textContent.endsWith('°')",
                timeout=15_000,
                polling=POLL_MS,
            )

            page.select_option("#feedback", "em_angle")
            page.click("#feedback-apply")
            page.wait_for_function(
                "document.getElementById('feedback-message').textContent"
                ".includes('now closes on em_angle')",
                timeout=15_000,
                polling=POLL_MS,
            )
            assert api.get("/api/controller").json()["feedback"] == "em_angle"
            page.wait_for_function(
                "document.querySelector('#angles tr.feedback-row').dataset.estimator"
                " === 'em_angle'",
                timeout=15_000,
                polling=POLL_MS,
            )

            # running: the switch is disabled and says why
            r = put_reference(api, {"waveform": "constant", "offset_deg": 0})
            assert r.status_code == 200, r.text
            assert r.json()["state"] == "running", r.text
            try:
                page.wait_for_function(
                    "document.getElementById('feedback-apply').disabled", timeout=15_000
                )
                assert "only while idle" in (
                    page.locator("#feedback-apply").get_attribute("title") or ""
                )
                refused = api.put("/api/controller/feedback", json={"estimator": "em_fused"})
                assert refused.status_code == 409
                assert "only while idle" in refused.json()["detail"]
            finally:
                _idle(api)
        finally:
            browser.close()
            _idle(api)
            api.put("/api/controller/feedback", json={"estimator": "em_fused"})
    assert api is not None
    assert errors == []
