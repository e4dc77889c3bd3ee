"""The run engine over REST on the served simulated bench (issue 9): the real HTTP stack, the
core in its own process, the wall clock."""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import websockets.sync.client as ws_client

from tests.conftest import ROOT, Served


def short_plan(hold_s: float = 0.6, name: str = "api hold") -> dict[str, Any]:
    return {
        "name": name,
        "steps": [
            {"step": "set_reference", "reference": {"waveform": "constant", "offset_deg": 6.0}},
            {"step": "wait_angle", "tolerance_deg": 1.5, "timeout_s": 10.0},
            {"step": "hold", "duration_s": hold_s},
            {"step": "ramp", "to_deg": 0.0, "duration_s": 0.3},
        ],
    }


@pytest.fixture
def api(served_bench: Served) -> Iterator[httpx.Client]:
    """A client on an idle engine with an empty queue, left so afterwards."""

    def settle(client: httpx.Client) -> None:
        engine = client.get("/api/runs").json()["engine"]
        if engine["state"] not in ("idle", "halted"):
            client.post("/api/runs/abort")
        wait_for(client, lambda e: e["state"] in ("idle", "halted"))
        if client.get("/api/runs").json()["engine"]["state"] == "halted":
            client.post("/api/runs/reset")
        for item in client.get("/api/queue").json()["items"]:
            client.delete(f"/api/queue/{item['id']}")
        client.post("/api/controller/reset")

    with served_bench.client() as client:
        settle(client)
        yield client
        settle(client)


def wait_for(api: httpx.Client, cond: Any, timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        engine = api.get("/api/runs").json()["engine"]
        if cond(engine):
            return dict(engine)
        assert time.monotonic() < deadline, f"engine still {engine}"
        time.sleep(0.05)


def controller_becomes(api: httpx.Client, state: str, timeout_s: float = 1.0) -> bool:
    """The controller's state shows ``state`` within ``timeout_s`` (telemetry at 30 Hz)."""
    deadline = time.monotonic() + timeout_s
    while api.get("/api/controller").json()["state"] != state:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def run_detail(api: httpx.Client, run_id: str) -> dict[str, Any]:
    r = api.get(f"/api/runs/{run_id}")
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_a_queued_plan_runs_and_serves_its_results(api: httpx.Client) -> None:
    item = api.post("/api/queue", json={"plan": short_plan()})
    assert item.status_code == 201, item.text
    queue = api.get("/api/queue").json()
    assert [i["id"] for i in queue["items"]] == [item.json()["id"]]
    started = api.post("/api/runs/start")
    assert started.status_code == 200, started.text
    run_id = started.json()["run_id"]
    assert started.json()["state"] == "running"
    wait_for(api, lambda e: e["state"] == "idle")
    detail = run_detail(api, run_id)
    assert detail["outcome"] == "completed", detail["error"]
    assert detail["progress"] == {"step_index": 4, "step_count": 4, "fraction": 1.0}
    hold = detail["results"][2]
    assert hold["kind"] == "hold"
    assert abs(hold["measured_mean_deg"] - 6.0) < 1.5
    assert detail["events"][0]["kind"] == "started"
    assert detail["events"][-1]["kind"] == "completed"
    listed = api.get("/api/runs").json()["runs"]
    assert listed[-1]["id"] == run_id
    # the files, once the core has written them
    deadline = time.monotonic() + 10
    while run_detail(api, run_id)["files"]["results"] is None or (
        api.get(f"/api/runs/{run_id}/results.csv").status_code != 200
    ):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    table = api.get(f"/api/runs/{run_id}/results.csv")
    assert table.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(table.text)))
    assert [r["kind"] for r in rows] == ["set_reference", "wait_angle", "hold", "ramp"]
    saved = api.get(f"/api/runs/{run_id}/run.json").json()
    assert saved["plan"]["name"] == "api hold"


def test_pause_resume_and_abort_over_rest_and_the_telemetry_carries_the_run(
    api: httpx.Client, served_bench: Served
) -> None:
    api.post("/api/queue", json={"plan": short_plan(hold_s=30.0, name="long hold")})
    run_id = api.post("/api/runs/start").json()["run_id"]
    wait_for(api, lambda e: e["state"] == "running")
    deadline = time.monotonic() + 20
    while (run_detail(api, run_id)["current_step"] or {}).get("kind") != "hold":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    paused = api.post("/api/runs/pause", json={"immediate": True})
    assert paused.status_code == 200, paused.text
    assert paused.json()["state"] == "paused"
    assert "resume" in paused.json()["allowed"]
    assert controller_becomes(api, "paused")  # the axes hold
    ws_url = served_bench.url.replace("http", "ws") + "/ws/telemetry"
    with ws_client.connect(ws_url, open_timeout=10) as ws:
        msg = json.loads(ws.recv(timeout=10))
    assert msg["run"]["state"] == "paused"
    assert msg["run"]["plan_name"] == "long hold"
    assert msg["run"]["current_step"]["kind"] == "hold"
    assert any(e["kind"] == "paused" for e in msg["run"]["events"])
    resumed = api.post("/api/runs/resume")
    assert resumed.status_code == 200, resumed.text
    wait_for(api, lambda e: e["state"] == "running")
    aborted = api.post("/api/runs/abort", json={"reason": "test"})
    assert aborted.status_code == 200, aborted.text
    assert aborted.json()["state"] in ("aborting", "halted")
    # safe within the period (tests/unit/test_run_engine.py); the telemetry shows it next
    assert controller_becomes(api, "idle")
    wait_for(api, lambda e: e["state"] == "halted")
    assert run_detail(api, run_id)["outcome"] == "aborted"
    assert api.post("/api/runs/start").status_code == 409  # halted until reset
    assert api.post("/api/runs/reset").json()["state"] == "idle"


def test_refusals_say_why(api: httpx.Client) -> None:
    empty = api.post("/api/runs/start")
    assert empty.status_code == 409
    assert "queue is empty" in empty.json()["detail"]
    assert api.post("/api/runs/resume").status_code == 409
    bad = api.post(
        "/api/queue",
        json={"plan": {"name": "x", "steps": [{"step": "ramp", "to_deg": 80, "duration_s": 1}]}},
    )
    assert bad.status_code == 422
    detail = bad.json()["detail"]
    assert "nothing was queued" in detail["message"]
    assert detail["report"]["problems"][0]["path"].startswith("steps[0]")
    not_a_plan = api.post("/api/queue", json={"plan": {"steps": "no"}})
    assert not_a_plan.status_code == 422
    assert api.delete("/api/queue/q-999").status_code == 404
    assert api.get("/api/runs/run-nope").status_code == 404
    assert api.get("/api/queue").json()["items"] == []


def test_a_plan_is_queued_from_its_yaml_text(api: httpx.Client) -> None:
    text = (ROOT / "examples" / "plans" / "hold.yaml").read_text()
    yaml_type = {"content-type": "application/yaml"}
    bad = api.post("/api/queue", content=text.replace("10.0}", "80.0}").encode(), headers=yaml_type)
    assert bad.status_code == 422
    problem = bad.json()["detail"]["report"]["problems"][0]
    assert problem["path"] == "steps[1].reference.offset_deg"
    assert (
        problem["line"]
        == text.splitlines().index("    reference: {waveform: constant, offset_deg: 10.0}") + 1
    )
    item = api.post("/api/queue", content=text.encode(), headers=yaml_type)
    assert item.status_code == 201, item.text
    assert item.json()["name"] == "hold 10 deg"
    assert item.json()["step_count"] == 7
    assert item.json()["estimated_duration_s"] > 5.0
    assert api.delete(f"/api/queue/{item.json()['id']}").status_code == 200
