"""The console's recording panel in headless Chromium (issue 8): start with the operator's
metadata, the live counters, event marks, stop, the session in the list, its download, and a
delete that asks first."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
from mcap.reader import make_reader

from tests.conftest import ROOT, SIM, Served
from tests.e2e.test_console import POLL_MS
from tests.e2e.test_controller_console import WAIT_MS, _page, _wait_text

pytestmark = pytest.mark.e2e

PREFIX = f"e2etest-{os.getpid()}"
RECORD_S = 1.5


def _sessions_dir() -> Path:
    """sim.yaml's data_dir, relative to the server's working directory (the repository)."""
    return ROOT / yaml.safe_load(SIM.read_text())["server"]["data_dir"] / "sessions"


@pytest.fixture
def api(served_bench: Served) -> Iterator[httpx.Client]:
    """A client; afterwards no recording of ours runs and no file of ours is left."""
    with served_bench.client() as client:
        running = client.get("/api/recordings").json()["running"]
        if running is not None:
            client.post(f"/api/recordings/{running}/stop", timeout=30.0)
        yield client
        running = client.get("/api/recordings").json()["running"]
        if running is not None and running.startswith(PREFIX):
            client.post(f"/api/recordings/{running}/stop", timeout=30.0)
    for path in _sessions_dir().glob(f"{PREFIX}*"):
        path.unlink()


def _wait(page: Any, script: str, arg: Any = None) -> None:
    page.wait_for_function(script, arg=arg, timeout=WAIT_MS, polling=POLL_MS)


def test_recording_panel_starts_marks_stops_lists_and_deletes(
    served_bench: Served, api: httpx.Client, browser: Any
) -> None:
    sid = f"{PREFIX}-console"
    row = f'#rec-list tr[data-recording="{sid}"]'
    errors: list[str] = []
    page = _page(browser, served_bench, errors)
    try:
        page.wait_for_selector("#rec-live", state="hidden", timeout=WAIT_MS)
        page.fill("#rec-operator", "cy")
        page.fill("#rec-notes", "console test")
        page.fill("#rec-name", sid)
        page.click("#rec-start")
        _wait_text(page, "#rec-message", f"recording {sid}")
        started = time.monotonic()

        # while it runs: the live per-topic counters from telemetry, the session in the list
        page.wait_for_selector("#rec-live", state="visible", timeout=WAIT_MS)
        _wait_text(page, "#rec-status", f"recording {sid}")
        assert page.locator("#rec-start").is_disabled()
        _wait(
            page,
            """() => {
              const c = document.querySelector('#rec-topics tr[data-topic="controller"] .written');
              return c !== null && parseInt(c.textContent, 10) > 0;
            }""",
        )
        cells = page.locator('#rec-topics tr[data-topic="controller"] td').all_inner_texts()
        assert cells[2:] == ["0", "0", "0"], cells  # no gaps, no back-pressure, no errors
        page.wait_for_selector(f'{row}[data-running="true"]', timeout=WAIT_MS)
        assert page.locator(f"{row} button.delete").count() == 0  # not while recording
        assert page.locator(f"{row} a.download").count() == 0

        # event marks: a preset button and free text (Enter)
        page.click('#rec-live .rec-event[data-label="puncture"]')
        _wait_text(page, "#rec-message", "marked “puncture”")
        page.fill("#rec-event-label", "air bubble")
        page.press("#rec-event-label", "Enter")
        _wait_text(page, "#rec-message", "marked “air bubble”")
        time.sleep(max(0.0, RECORD_S - (time.monotonic() - started)))

        page.fill("#rec-stop-notes", "stopped from the console")
        page.click("#rec-stop")
        _wait_text(page, "#rec-message", f"stopped {sid}")
        stopped = page.locator("#rec-message").inner_text()
        page.wait_for_selector("#rec-live", state="hidden", timeout=WAIT_MS)
        page.wait_for_selector(f'{row}[data-running="false"]', timeout=WAIT_MS)
        assert not page.locator("#rec-start").is_disabled()

        # the list shows what the API says; the download link gives the MCAP file
        listed = {r["id"]: r for r in api.get("/api/recordings").json()["recordings"]}[sid]
        assert listed["operator"] == "cy"
        drops = listed["drops"]
        assert drops["backpressure"] == drops["errors"] == 0
        # sequence gaps are what the bus lost before the recorder (or a derived topic that
        # skips samples): shown as they are, in the list and in the stop message
        total = drops["sequence_gaps"]
        assert page.locator(f"{row} td.drops").inner_text() == str(total)
        assert f", {total} dropped" in stopped, stopped
        topics = page.locator(f"{row} td.topics").inner_text()
        assert topics == f"{len(listed['topics'])} ({listed['messages']} msgs)"
        assert page.locator(f"{row} td.duration").inner_text().endswith(" s")
        with page.expect_download(timeout=WAIT_MS) as got:
            page.click(f"{row} a.download")
        with open(got.value.path(), "rb") as f:
            reader = make_reader(f)
            labels = [json.loads(m.data)["label"] for _s, _c, m in reader.iter_messages(["events"])]
            end = {m.name: m.metadata for m in reader.iter_metadata()}["session_end"]
        assert labels == ["puncture", "air bubble"]
        assert end["notes"] == "stopped from the console"

        # delete asks first: cancel keeps the session, confirm removes it
        page.click(f"{row} button.delete")
        page.wait_for_selector("#rec-confirm[open]", timeout=WAIT_MS)
        assert sid in page.locator("#rec-confirm-text").inner_text()
        page.click("#rec-confirm-cancel")
        page.wait_for_selector("#rec-confirm", state="hidden", timeout=WAIT_MS)
        time.sleep(0.3)  # a delete would have been sent by now
        assert api.get(f"/api/recordings/{sid}").status_code == 200
        page.click(f"{row} button.delete")
        page.wait_for_selector("#rec-confirm[open]", timeout=WAIT_MS)
        page.click("#rec-confirm-delete")
        _wait_text(page, "#rec-message", f"deleted {sid}")
        page.wait_for_selector(row, state="detached", timeout=WAIT_MS)
        assert api.get(f"/api/recordings/{sid}").status_code == 404
    finally:
        page.close()
    assert errors == [], errors
