"""The console's controller panel and experiment launcher in headless Chromium (issue 7)."""

from __future__ import annotations

import re
import shutil
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
import yaml

from tests.conftest import ROOT, SIM, Served
from tests.e2e.test_console import POLL_MS

pytestmark = pytest.mark.e2e

WAIT_MS = 15_000  # the VM is loaded: generous, the checks still wait on what the page shows
RUN_WAIT_MS = 40_000  # a 4 s experiment, its report, and the page polling for it


def _controller(api: httpx.Client) -> dict[str, Any]:
    r = api.get("/api/controller")
    assert r.status_code == 200, r.text
    return r.json()


def _until(get: Callable[[], dict[str, Any]], done: Callable[[dict[str, Any]], bool]) -> None:
    deadline = time.monotonic() + WAIT_MS / 1000
    while not done(value := get()):
        assert time.monotonic() < deadline, f"never got there: {value}"
        time.sleep(0.05)


def _idle(api: httpx.Client) -> None:
    """The state read back is the latest telemetry snapshot, a period behind a command at
    worst: a refused step (409) only means look again."""
    steps = {"running": "stop", "paused": "stop", "armed": "disarm"}
    deadline = time.monotonic() + WAIT_MS / 1000
    while (state := _controller(api)["state"]) != "idle":
        assert time.monotonic() < deadline, state
        api.post(f"/api/controller/{steps.get(state, 'reset')}")
        time.sleep(0.05)


def _remove_report(run_id: str) -> None:
    """The served bench writes its reports under the repository (sim.yaml's data_dir, relative
    to the server's working directory, the repository root): leave none behind."""
    assert re.fullmatch(r"track-[\w-]+", run_id), run_id
    data_dir = yaml.safe_load(SIM.read_text())["server"]["data_dir"]
    shutil.rmtree(ROOT / data_dir / "experiments" / run_id, ignore_errors=True)


@pytest.fixture
def api(served_bench: Served) -> Iterator[httpx.Client]:
    with served_bench.client() as client:
        _idle(client)
        yield client
        _idle(client)


def _page(browser: Any, served: Served, errors: list[str]) -> Any:
    """The console, with the embedded 3D view replaced by a blank page: software WebGL on this
    VM takes a core, and these tests are about the controller panel and the launcher."""
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.route(
        f"{served.viser_url}/**",
        lambda route: route.fulfill(status=200, content_type="text/html", body="<html></html>"),
    )
    page.on(
        "console",
        lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None,
    )
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.goto(served.url + "/")
    return page


def _wait_text(page: Any, selector: str, fragment: str, timeout: int = WAIT_MS) -> None:
    page.wait_for_function(
        "([sel, text]) => (document.querySelector(sel).textContent || '').includes(text)",
        arg=[selector, fragment],
        timeout=timeout,
        polling=POLL_MS,
    )


def _unexpected(errors: list[str]) -> list[str]:
    """Chromium logs every 4xx a page receives: the refusals this test provokes are expected."""
    expected = "Failed to load resource: the server responded with a status of 422"
    return [e for e in errors if expected not in e]


def test_controller_panel_gains_observer_plots_and_csv(
    served_bench: Served, api: httpx.Client, browser: Any
) -> None:
    original = _controller(api)["gains"]
    errors: list[str] = []
    page = _page(browser, served_bench, errors)
    try:
        # the form shows the gains in use, the mode line the actuation structure
        page.wait_for_function(
            "(kp) => parseFloat(document.getElementById('gain-kp').value) === kp",
            arg=original["kp"],
            timeout=WAIT_MS,
            polling=POLL_MS,
        )
        assert float(page.locator("#gain-limit").input_value()) == original["output_limit_deg"]
        _wait_text(page, "#mode", "position cascade")
        legends = page.locator("#plot-legend .entry, #plot-actuation-legend .entry")
        assert legends.all_inner_texts() == [
            "reference",
            "measured",
            "true (twin)",
            "error",
            "u_c (deg)",
            "u_d (deg)",
            "tendon + (mm)",
            "tendon − (mm)",
        ]

        # seed 000's bench tuning, filled in from the preset and applied: the API reports it
        page.select_option("#gains-preset", "bench")
        assert page.locator("#gain-kp").input_value() == "0.45"
        assert "edited" in (page.locator("#gains-form").get_attribute("class") or "")
        page.fill("#gain-filter", "12.5")
        page.click("#gains-apply")
        _wait_text(page, "#gains-message", "in use: kp 0.45, ki 0.0075, kd 0.5")
        wanted = {
            **original,
            "kp": 0.45,
            "ki": 0.0075,
            "kd": 0.5,
            "derivative_filter_hz": 12.5,
        }
        _until(lambda: _controller(api), lambda c: c["gains"] == wanted)
        assert "edited" not in (page.locator("#gains-form").get_attribute("class") or "")

        # a refused gain says why, and nothing changes
        page.fill("#gain-limit", "0")
        page.click("#gains-apply")
        _wait_text(page, "#gains-message", "output_limit_deg: Input should be greater than 0")
        assert "error" in (page.locator("#gains-message").get_attribute("class") or "")
        assert _controller(api)["gains"] == wanted

        # the observer without a nominal plant: the core's reason is shown, the box unticks
        observer = _controller(api)["observer"]
        if observer["plant"] is None:
            _wait_text(page, "#observer-status", "no nominal plant")
            page.check("#observer-enabled")
            page.click("#observer-apply")
            _wait_text(page, "#observer-message", "the observer needs a nominal plant")
            assert not page.locator("#observer-enabled").is_checked()
            assert _controller(api)["observer"]["enabled"] is False

        # a table reference from a CSV file: followed, with u_c and tendon commands live
        page.select_option("#waveform", "csv")
        assert page.locator("#csv-file").is_visible()
        assert not page.locator("#amplitude").is_visible()
        page.set_input_files(
            "#csv-file",
            files=[
                {
                    "name": "ramp.csv",
                    "mimeType": "text/csv",
                    "buffer": b"time_s,angle_deg\n0,0\n1,6\n30,6\n",
                }
            ],
        )
        page.click("#apply")
        _wait_text(page, "#form-message", "following the table ramp.csv")
        page.wait_for_function(
            "parseFloat(document.getElementById('reference').textContent) > 5.9"
            " && parseFloat(document.getElementById('u-c').textContent) > 0"
            " && /^-?\\d+\\.\\d{3} \\/ -?\\d+\\.\\d{3} mm$/"
            ".test(document.getElementById('tendons').textContent)",
            timeout=WAIT_MS,
            polling=POLL_MS,
        )
        assert _controller(api)["reference"]["waveform"] == "csv"
        # the live plots draw something (a canvas with no strokes is all transparent)
        drawn = page.evaluate(
            "['plot', 'plot-actuation'].map((id) => { const c = document.getElementById(id);"
            " return c.getContext('2d').getImageData(0, 0, c.width, c.height).data"
            ".some((v, i) => i % 4 === 3 && v > 0); })"
        )
        assert drawn == [True, True]
        _idle(api)

        # a table with a bad line is refused, naming the file and the line
        page.set_input_files(
            "#csv-file",
            files=[{"name": "bad.csv", "mimeType": "text/csv", "buffer": b"0,0\n1,x\n"}],
        )
        page.click("#apply")
        _wait_text(page, "#form-message", "bad.csv, line 2")

        # a chirp, from its own fields
        page.select_option("#waveform", "chirp")
        assert page.locator("#chirp-start").is_visible()
        assert not page.locator("#csv-file").is_visible()
        page.fill("#amplitude", "2")
        page.fill("#offset", "5")
        page.fill("#period", "10")
        page.fill("#chirp-start", "0.2")
        page.fill("#chirp-end", "3")
        page.select_option("#chirp-method", "linear")
        page.click("#apply")
        _wait_text(page, "#form-message", "following chirp")
        _until(lambda: _controller(api), lambda c: c["reference"] is not None)
        ref = _controller(api)["reference"]
        assert (ref["waveform"], ref["chirp_start_hz"], ref["chirp_end_hz"]) == ("chirp", 0.2, 3)
        assert ref["chirp_method"] == "linear"
    finally:
        page.close()
        _idle(api)
        api.put("/api/controller/gains", json=original)
    _until(lambda: _controller(api), lambda c: c["gains"] == original)
    assert _unexpected(errors) == []


def test_experiment_launcher_runs_and_shows_the_report(
    served_bench: Served, api: httpx.Client, browser: Any, request: pytest.FixtureRequest
) -> None:
    errors: list[str] = []
    page = _page(browser, served_bench, errors)
    try:
        page.wait_for_function(
            "document.getElementById('state').textContent === 'idle'",
            timeout=WAIT_MS,
            polling=POLL_MS,
        )
        page.select_option("#exp-waveform", "sine")
        page.fill("#exp-amplitude", "5")
        page.fill("#exp-period", "2")
        page.fill("#exp-cycles", "2")
        page.select_option("#exp-gains", "auto")
        page.fill("#exp-label", "console test")
        page.click("#exp-start")
        _wait_text(page, "#exp-message", "started track-")
        run_id = re.search(r"started (\S+)", page.locator("#exp-message").inner_text())
        assert run_id is not None
        run = run_id.group(1)
        request.addfinalizer(lambda: _remove_report(run))
        # progress shows while it runs, and Start waits for it
        page.wait_for_function(
            "document.getElementById('exp-progress').value > 0",
            timeout=WAIT_MS,
            polling=POLL_MS,
        )
        assert page.locator("#exp-start").is_disabled()

        # done: the report appears, for this run
        page.wait_for_function(
            "(id) => { const r = document.getElementById('exp-report');"
            " return !r.hidden && r.dataset.id === id; }",
            arg=run,
            timeout=RUN_WAIT_MS,
            polling=POLL_MS,
        )
        summary = api.get(f"/api/experiments/{run}").json()["summary"]
        mean = page.locator("#exp-figures td[data-key='mean_error_deg']").inner_text()
        assert float(mean.rstrip("°")) == pytest.approx(summary["mean_error_deg"], abs=1e-3)
        assert summary["mean_error_deg"] < 1.0
        true_mean = page.locator("#exp-figures td[data-key='true_mean_error_deg']").inner_text()
        assert float(true_mean.rstrip("°")) == pytest.approx(
            summary["true_mean_error_deg"], abs=1e-3
        )
        for key in ("max_error_deg", "min_error_deg", "true_max_error_deg"):
            assert page.locator(f"#exp-figures td[data-key='{key}']").inner_text().endswith("°")
        headers = page.locator("#exp-figures thead th").all_inner_texts()
        assert headers[1] == "feedback (paper's metric)"
        assert "true angle (twin)" in headers
        assert "console test" in page.locator("#exp-title").inner_text()
        assert "em_fused" in page.locator("#exp-meta").inner_text()
        page.wait_for_function(
            "document.getElementById('exp-plot').complete"
            " && document.getElementById('exp-plot').naturalWidth === 1200",
            timeout=WAIT_MS,
            polling=POLL_MS,
        )
        assert "seed 000 Table II" in page.locator("#exp-table-md").text_content()
        assert not page.locator("#exp-start").is_disabled()
        assert page.locator("#exp-abort").is_disabled()
        # the run is listed, done, with its mean error
        row = page.locator(f"#exp-list tr[data-experiment='{run}']")
        assert row.locator("td.state").inner_text() == "done"
        _until(lambda: _controller(api), lambda c: c["state"] == "idle")
    finally:
        page.close()
    assert errors == []
