"""The console's plans and runs panel (issue 9) in headless Chromium: a plan file loaded and
validated (the editor's text sent as it is, as YAML: PyYAML reads it on the server), a broken
plan's problems with their paths and lines, the queue (add, remove), a run started, paused,
resumed and finished, a wait_operator prompt confirmed, the run's events; the control lock taken
(its heartbeat keeps it through the run, others get 423) and released; and, on a server that
wants tokens, the login."""

from __future__ import annotations

import os
import secrets
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml

from tests.conftest import ROOT, SIM, Served, serve
from tests.e2e.test_console import POLL_MS
from tests.e2e.test_controller_console import WAIT_MS, _page, _wait_text

pytestmark = pytest.mark.e2e

PREFIX = f"e2etest-{os.getpid()}"
HOLD = ROOT / "examples" / "plans" / "hold.yaml"
ACTIVE = {"running", "pausing", "paused", "resuming", "stopping", "aborting"}
HOLD_S = 3.0  # the hold plan's hold, shortened: a pause asked during it takes effect at its end
PLAN_TYPE = "application/yaml"  # how the console sends the editor's text
FILES_WAIT_S = 10.0  # a finished run's run.json and results.csv, written by a thread


def _data_dir() -> Path:
    """sim.yaml's data_dir, relative to the server's working directory (the repository)."""
    return ROOT / yaml.safe_load(SIM.read_text())["server"]["data_dir"]


def _until(check: Any, what: str, timeout_s: float = WAIT_MS / 1000) -> Any:
    deadline = time.monotonic() + timeout_s
    while not (value := check()):
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.05)
    return value


def _settle(client: httpx.Client) -> None:
    """No run active, nothing queued, nobody holding the control lock: what a test starts
    from, and leaves (an open loopback server makes everyone admin: the lock is forced)."""
    if client.get("/api/control/lock").json()["held"]:
        client.delete("/api/control/lock", params={"force": "true"})
    if client.get("/api/queue").json()["engine"]["state"] in ACTIVE:
        client.post("/api/runs/abort", json={"reason": "test cleanup"})
    _until(
        lambda: client.get("/api/queue").json()["engine"]["state"] in ("idle", "halted"),
        "the engine at rest",
    )
    if client.get("/api/queue").json()["engine"]["state"] == "halted":
        client.post("/api/runs/reset")
    for item in client.get("/api/queue").json()["items"]:
        client.delete(f"/api/queue/{item['id']}")


def _remove_runs(client: httpx.Client) -> None:
    """The runs of this test's plans leave no files behind: their run.json and results.csv
    (once the writer thread has written them) and the sessions they recorded."""
    for run in client.get("/api/runs").json()["runs"]:
        if not run["plan_name"].startswith(PREFIX):
            continue
        if run["session"]:
            client.delete(f"/api/recordings/{run['session']}")
        out = _data_dir() / "runs" / run["id"]
        deadline = time.monotonic() + FILES_WAIT_S
        while not (out / "results.csv").is_file() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.1)  # the CSV's rows, written after it is created
        shutil.rmtree(out, ignore_errors=True)


@pytest.fixture
def api(served_bench: Served) -> Iterator[httpx.Client]:
    with served_bench.client() as client:
        _settle(client)
        yield client
        _settle(client)
        _remove_runs(client)


def _wait(page: Any, script: str, arg: Any = None, timeout: int = WAIT_MS) -> None:
    page.wait_for_function(script, arg=arg, timeout=timeout, polling=POLL_MS)


def _posted(path: str) -> Any:
    """A predicate for page.expect_request: a POST to this API path."""
    return lambda request: request.method == "POST" and request.url.endswith(path)


def _run_state(page: Any, *states: str) -> None:
    _wait(page, "(s) => s.includes(document.getElementById('run-state').textContent)", list(states))


def _unexpected(errors: list[str]) -> list[str]:
    """Chromium logs every 4xx a page receives, and a WebSocket refused for want of a token:
    the refusals these tests provoke are expected."""
    expected = (
        "status of 401",
        "status of 422",
        "status of 423",
        "/ws/telemetry' failed: HTTP Authentication failed",
    )
    return [e for e in errors if not any(x in e for x in expected)]


# -- the panel on the served bench ------------------------------------------------------------
def test_runs_panel_validates_queues_runs_pauses_and_confirms(
    served_bench: Served, api: httpx.Client, browser: Any
) -> None:
    errors: list[str] = []
    page = _page(browser, served_bench, errors)
    try:
        _run_state(page, "idle")
        page.wait_for_selector("#lock[data-lock='free']", timeout=WAIT_MS)

        # a plan file through the file input, validated against the bench
        page.set_input_files("#plan-file", str(HOLD))
        _wait_text(page, "#plan-message", "loaded hold.yaml")
        assert page.input_value("#plan-text") == HOLD.read_text()
        with page.expect_request(_posted("/api/plans/validate")) as sent:
            page.click("#plan-validate")
        # the editor's text as it is: the server reads the YAML
        assert sent.value.headers["content-type"] == PLAN_TYPE
        assert sent.value.post_data == HOLD.read_text()
        page.wait_for_selector("#plan-verdict[data-ok='true']", timeout=WAIT_MS)
        assert page.inner_text("#plan-verdict").startswith("valid for sim.yaml: 7 steps, at most")

        # a broken plan: every problem with its path and its line in the text
        text = HOLD.read_text()
        broken = text.replace("duration_s: 5.0", "duration_s: -5.0").replace(
            "offset_deg: 10.0", "offset_deg: 40.0"
        )
        rows = broken.splitlines()
        hold_line = 1 + rows.index("    duration_s: -5.0")
        ref_line = 1 + next(i for i, r in enumerate(rows) if "offset_deg: 40.0" in r)
        page.fill("#plan-text", broken)
        page.wait_for_selector("#plan-report.stale", timeout=WAIT_MS)  # edited since
        with page.expect_request(_posted("/api/queue")) as sent:
            page.click("#plan-queue")  # refused: 422, and the report says why
        assert sent.value.headers["content-type"] == PLAN_TYPE
        assert sent.value.post_data == broken
        _wait_text(page, "#plan-message", "not queued: the plan has 2 problem(s)")
        assert page.locator("#plan-verdict").get_attribute("data-ok") == "false"
        problems = {
            li.get_attribute("data-path"): li.get_attribute("data-line")
            for li in page.locator("#plan-problems li").all()
        }
        assert problems == {
            "steps[4].duration_s": str(hold_line),
            "steps[1].reference.offset_deg": str(ref_line),
        }
        assert "beyond this bench's bend limit" in page.inner_text("#plan-problems")
        page.click(f"#plan-problems button[data-line='{hold_line}']")  # selects that line
        selected = page.evaluate(
            "() => { const a = document.getElementById('plan-text');"
            " return a.value.slice(a.selectionStart, a.selectionEnd); }"
        )
        assert selected == "    duration_s: -5.0"
        # text that is not YAML: PyYAML's complaint, at its line
        page.fill("#plan-text", "name: x\nsteps:\n  - step: hold\n   duration_s: 1\n")
        page.click("#plan-validate")
        _wait_text(page, "#plan-verdict", "does not parse: 1 problem")
        assert page.locator("#plan-problems li").get_attribute("data-line") == "4"
        assert "not valid YAML" in page.inner_text("#plan-problems")
        assert not page.locator("#plan-report").evaluate("r => r.classList.contains('stale')")
        # an empty editor sends nothing
        page.fill("#plan-text", " \n")
        page.click("#plan-validate")
        _wait_text(page, "#plan-message", "the editor is empty")

        # queue: the hold plan (renamed, shorter), a prompt (a folded block scalar: any YAML
        # PyYAML reads), and one written as JSON to remove again
        hold = text.replace("name: hold 10 deg", f"name: {PREFIX} hold").replace(
            "duration_s: 5.0", f"duration_s: {HOLD_S}"
        )
        plans = [
            hold,
            f"name: {PREFIX} confirm\nsteps:\n  - step: wait_operator\n"
            "    prompt: >-\n      check the\n      phantom\n",
            f'{{"name": "{PREFIX} removed", "steps": [{{"step": "hold", "duration_s": 1}}]}}',
        ]
        for n, plan in enumerate(plans, 1):
            page.fill("#plan-text", plan)
            page.click("#plan-queue")
            _wait_text(page, "#plan-message", f"{PREFIX} ")
            _wait(page, "(n) => document.querySelectorAll('#queue-list tbody tr').length === n", n)
        items = api.get("/api/queue").json()["items"]
        assert [i["name"] for i in items] == [
            f"{PREFIX} hold",
            f"{PREFIX} confirm",
            f"{PREFIX} removed",
        ]
        page.click(f"#queue-list tr[data-queue='{items[2]['id']}'] button.remove")
        _wait_text(page, "#queue-message", f"removed {items[2]['id']}")
        _wait(page, "() => document.querySelectorAll('#queue-list tbody tr').length === 2")
        assert [i["id"] for i in api.get("/api/queue").json()["items"]] == [
            items[0]["id"],
            items[1]["id"],
        ]

        # the control lock: this console holds it, the test's client only watches
        page.click("#lock-take")
        page.wait_for_selector("#lock[data-lock='mine']", timeout=WAIT_MS)
        lock = api.get("/api/control/lock").json()
        assert lock["held"]
        assert not lock["you_hold"]
        assert lock["holder"]["client"] in page.inner_text("#lock-status")
        lapses = lock["lapses"]
        assert api.post("/api/runs/start").status_code == 423

        # start; pause (at the step's end); resume; the run goes on to its end
        assert page.locator("#run-resume").is_disabled()
        page.click("#run-start")
        _run_state(page, "running")
        _wait_text(page, "#run-plan", f"{PREFIX} hold")
        # asked during the hold, the pause waits for the hold's end (the ramp and the
        # record_stop are still to come, so it must come)
        _wait_text(page, "#run-step", "step 5 of 7: hold")
        page.click("#run-pause")
        _run_state(page, "pausing", "paused")
        _run_state(page, "paused")
        assert not page.locator("#run-resume").is_disabled()
        assert page.locator("#run-pause").is_disabled()
        assert api.get("/api/runs").json()["runs"][-1]["progress"]["step_index"] == 5
        _wait_text(page, "#run-step", "5 of 7 steps done")
        fraction = float(page.eval_on_selector("#run-progress", "p => p.value"))
        assert fraction == pytest.approx(5 / 7, abs=1e-3)
        time.sleep(0.5)  # paused: it stays there
        assert page.inner_text("#run-state") == "paused"
        page.click("#run-resume")
        _run_state(page, "resuming", "running")

        # the second plan's prompt; confirmed from the console
        page.wait_for_selector("#run-prompt-box:not([hidden])", timeout=WAIT_MS * 2)
        assert page.inner_text("#run-prompt") == "check the phantom"
        _wait_text(page, "#run-plan", f"{PREFIX} confirm")
        page.click("#run-confirm")
        _run_state(page, "idle")
        page.wait_for_selector("#run-prompt-box", state="hidden", timeout=WAIT_MS)

        # both runs completed, as the list shows; their events were shown as they came
        runs = [r for r in api.get("/api/runs").json()["runs"] if r["plan_name"].startswith(PREFIX)]
        assert [(r["plan_name"], r["outcome"]) for r in runs] == [
            (f"{PREFIX} hold", "completed"),
            (f"{PREFIX} confirm", "completed"),
        ]
        for r in runs:
            page.wait_for_selector(
                f"#runs-list tr[data-run='{r['id']}'][data-outcome='completed']", timeout=WAIT_MS
            )
        hold_run = runs[0]
        assert (
            page.inner_text(f"#runs-list tr[data-run='{hold_run['id']}'] td.session")
            == (hold_run["session"])
        )
        kinds = page.eval_on_selector_all("#run-events li", "ls => ls.map(l => l.dataset.kind)")
        for kind in ("started", "pausing", "paused", "resuming", "confirmed", "completed"):
            assert kind in kinds, kinds
        assert page.locator("#queue-list tbody tr").count() == 0

        # the heartbeat kept the lock through the run (longer than its timeout); release it
        assert runs[0]["finished_at_epoch_s"] - runs[0]["started_at_epoch_s"] > lock["timeout_s"]
        lock = api.get("/api/control/lock").json()
        assert lock["held"]
        assert lock["lapses"] == lapses
        page.click("#lock-release")
        page.wait_for_selector("#lock[data-lock='free']", timeout=WAIT_MS)
        assert not api.get("/api/control/lock").json()["held"]
    finally:
        page.close()
    assert _unexpected(errors) == [], errors


# -- the login ----------------------------------------------------------------------------
@pytest.fixture
def token_bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Served, str]]:
    """A simulated bench served with an operator token (from the environment, as a deployment
    gives it) and no anonymous access."""
    token = secrets.token_urlsafe(16)
    monkeypatch.setenv("NEEDLEBENCH_OPERATOR_TOKEN", token)
    with serve(tmp_path) as served:
        yield served, token


def test_login_box_takes_a_token_for_requests_and_telemetry(
    token_bench: tuple[Served, str], browser: Any
) -> None:
    served, token = token_bench
    errors: list[str] = []
    page = _page(browser, served, errors)
    try:
        # no token: the server says it wants one; the console asks
        page.wait_for_selector("#login:not([hidden])", timeout=WAIT_MS)
        _wait_text(page, "#login-message", "asks for a token")
        assert page.inner_text("#run-state") == "—"  # no telemetry without a token
        page.fill("#login-token", "not-the-token")
        page.click("#login-submit")
        _wait_text(page, "#login-message", "not accepted")

        page.fill("#login-token", token)
        with page.expect_navigation(timeout=WAIT_MS):  # the page loads again, with the token
            page.click("#login-submit")
        _run_state(page, "idle")  # the WebSocket, with ?token=
        _wait_text(page, "#whoami", "operator")
        assert page.locator("#login").is_hidden()
        # a mutating request, with the bearer header: validated and queued
        page.fill(
            "#plan-text", f"name: {PREFIX} login\nsteps:\n  - step: hold\n    duration_s: 1\n"
        )
        page.click("#plan-queue")
        _wait_text(page, "#plan-message", "queued ")
        page.wait_for_selector("#queue-list tbody tr", timeout=WAIT_MS)
        with httpx.Client(base_url=served.url, timeout=10.0) as client:
            assert client.get("/api/queue").status_code == 401
            auth = {"Authorization": f"Bearer {token}"}
            items = client.get("/api/queue", headers=auth).json()["items"]
            assert [i["name"] for i in items] == [f"{PREFIX} login"]

        # log out: the token is forgotten and the login box is back
        with page.expect_navigation(timeout=WAIT_MS):
            page.click("#logout")
        page.wait_for_selector("#login:not([hidden])", timeout=WAIT_MS)
        assert page.evaluate("() => sessionStorage.getItem('needlebench.token')") is None
    finally:
        page.close()
    assert _unexpected(errors) == [], errors
