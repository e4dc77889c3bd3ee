"""The served simulated bench through its real HTTP and WebSocket stack (two processes)."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import websockets.sync.client as ws_client

from tests.conftest import Served


@pytest.fixture
def api(served_bench: Served) -> Iterator[httpx.Client]:
    with served_bench.client() as client:
        state = client.get("/api/controller").json()["state"]
        if state in ("faulted", "estopped"):
            client.post("/api/controller/reset")
        yield client


def test_health_and_openapi(api: httpx.Client) -> None:
    h = api.get("/api/health").json()
    assert h["status"] == "ok"
    assert h["core_alive"] is True
    assert h["viser_port"]
    spec = api.get("/openapi.json").json()
    for path in (
        "/api/health",
        "/api/devices",
        "/api/controller",
        "/api/controller/reference",
        "/api/estop",
    ):
        assert path in spec["paths"], path
    assert api.get("/docs").status_code == 200


def test_every_device_is_connected_with_its_rate(api: httpx.Client) -> None:
    rows = {d["name"]: d for d in api.get("/api/devices").json()}
    assert set(rows) == {"motor_pos", "motor_neg", "em", "ultrasound", "fbg", "mri"}
    assert all(d["connected"] for d in rows.values())
    # ultrasound: the scanner's 20 Hz B-mode frames, the display's repeats dropped
    expected = {"em": 100, "ultrasound": 20, "fbg": 1000, "mri": 15, "motor_pos": 500}
    for name, rate in expected.items():
        assert rows[name]["rate_hz"] == pytest.approx(rate, rel=0.25), name


def test_sine_reference_is_followed(api: httpx.Client) -> None:
    """Acceptance: a 10 deg / 10 s sine set through the API; over 10 s of GET /api/controller the
    measured angle correlates with the reference above 0.95."""
    r = api.put(
        "/api/controller/reference", json={"waveform": "sine", "amplitude_deg": 10, "period_s": 10}
    )
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "running"
    time.sleep(1.0)
    ref, meas = [], []
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        c = api.get("/api/controller").json()
        if c["reference_deg"] is not None and c["measured_deg"] is not None:
            ref.append(c["reference_deg"])
            meas.append(c["measured_deg"])
        time.sleep(0.05)
    assert len(ref) > 100
    assert np.corrcoef(ref, meas)[0, 1] > 0.95
    timing = api.get("/api/controller").json()["timing"]
    assert timing["nominal_rate_hz"] == 500
    assert timing["rate_hz"] > 250, timing  # alive and near its rate; bench/loop.py measures jitter
    assert api.post("/api/controller/stop").json()["state"] == "armed"


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        (
            {"waveform": "sine", "amplitude_deg": 30, "period_s": 10},
            "beyond this bench's bend limit",
        ),
        ({"waveform": "sine", "amplitude_deg": 5, "period_s": 0}, "greater than 0"),
        ({"waveform": "sine", "amplitude_deg": 5, "period_s": -3}, "greater than 0"),
        (
            {"waveform": "sawtooth", "amplitude_deg": 5},
            "'constant', 'step', 'sine', 'triangle', 'chirp' or 'csv'",
        ),
        ({"waveform": "constant", "offset_deg": -26}, "beyond this bench's bend limit"),
        ({"amplitude_deg": 5}, "Field required"),
    ],
)
def test_bad_references_get_422(api: httpx.Client, body: dict, fragment: str) -> None:  # type: ignore[type-arg]
    before = api.get("/api/controller").json()["state"]
    r = api.put("/api/controller/reference", json=body)
    assert r.status_code == 422
    assert fragment in json.dumps(r.json())
    assert api.get("/api/controller").json()["state"] == before


def test_malformed_json_gets_422(api: httpx.Client) -> None:
    r = api.put(
        "/api/controller/reference",
        content=b"{not json",
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422


def test_estop_then_reset(api: httpx.Client) -> None:
    api.put(
        "/api/controller/reference", json={"waveform": "sine", "amplitude_deg": 5, "period_s": 5}
    )
    r = api.post("/api/estop")
    assert r.status_code == 200
    assert r.json() == {"state": "estopped", "drives_enabled": False}
    time.sleep(0.2)
    axes = api.get("/api/controller").json()
    assert axes["state"] == "estopped"
    assert axes["fault"]["code"] == "estop"
    r = api.put("/api/controller/reference", json={"waveform": "constant", "offset_deg": 3})
    assert r.status_code == 409
    assert "cannot start while estopped" in r.json()["detail"]
    assert api.post("/api/controller/reset").json()["state"] == "idle"
    assert api.post("/api/controller/reset").status_code == 409  # nothing to reset


def test_telemetry_websocket_streams_at_least_20_hz(served_bench: Served) -> None:
    url = served_bench.url.replace("http", "ws") + "/ws/telemetry"
    with ws_client.connect(url, open_timeout=5) as ws:
        t0 = time.monotonic()
        seqs = []
        while time.monotonic() - t0 < 2.0:
            msg = json.loads(ws.recv(timeout=2))
            assert msg["type"] == "telemetry"
            assert {"state", "measured_deg", "reference_deg"} <= set(msg["controller"])
            seqs.append(msg["seq"])
        rate = len(seqs) / (time.monotonic() - t0)
    assert rate >= 20.0
    assert seqs == sorted(seqs)


def test_console_and_viser_are_served(served_bench: Served) -> None:
    page = httpx.get(served_bench.url + "/")
    assert page.status_code == 200
    assert "E-STOP" in page.text
    assert httpx.get(served_bench.url + "/console.js").status_code == 200
    assert httpx.get(served_bench.viser_url + "/").status_code == 200


def arclength_resample(points: np.ndarray, n: int = 100) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(grid, s, points[:, k]) for k in range(3)], axis=1)


def test_live_fbg_shape_through_the_hyperion_driver(api: httpx.Client) -> None:
    """Acceptance (issue 4): the emulator streams at 1 kHz to the real driver, the live shape is
    solved (skipped samples counted and shown) and drawn in viser at >= 30 Hz."""
    rows = {d["name"]: d for d in api.get("/api/devices").json()}
    assert rows["fbg"]["backend"] == "hyperion"
    assert rows["fbg"]["rate_hz"] == pytest.approx(1000, rel=0.1)
    first = api.get("/api/shape").json()
    time.sleep(1.0)
    shape = api.get("/api/shape").json()
    assert shape["solved"] > first["solved"]
    assert shape["received"] - first["received"] == pytest.approx(1000, rel=0.2)
    assert {"skipped", "solve_ms_p50", "kappa_c_per_mm", "tip_mm", "markers_mm"} <= set(shape)
    assert len(shape["markers_mm"]) == 4
    est = arclength_resample(np.asarray(shape["points_mm"]))
    true = arclength_resample(np.asarray(shape["truth_points_mm"]))
    rmse = float(np.sqrt(np.mean(np.sum((est - true) ** 2, axis=1))))
    assert rmse < 0.5, rmse
    viz = api.get("/api/health").json()["viz"]
    assert viz["update_hz"] >= 29.0
    seqs = set()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        seqs.add(api.get("/api/shape").json()["seq"])
        time.sleep(0.01)
    assert len(seqs) >= 30  # a new solved shape at least 30 times a second


def _axis(api: httpx.Client, name: str) -> dict:  # type: ignore[type-arg]
    r = api.get(f"/api/axes/{name}")
    assert r.status_code == 200
    return r.json()  # type: ignore[no-any-return]


def _wait_axis(api: httpx.Client, name: str, done, seconds: float = 3.0) -> dict:  # type: ignore[no-untyped-def,type-arg]
    deadline = time.monotonic() + seconds
    while True:
        a = _axis(api, name)
        if done(a):
            return a
        assert time.monotonic() < deadline, f"{name} never got there: {a}"
        time.sleep(0.05)


def _idle(api: httpx.Client) -> None:
    state = api.get("/api/controller").json()["state"]
    if state in ("running", "paused"):
        state = api.post("/api/controller/stop").json()["state"]
    if state == "armed":
        state = api.post("/api/controller/disarm").json()["state"]
    if state in ("faulted", "estopped"):
        state = api.post("/api/controller/reset").json()["state"]
    assert state == "idle"
    time.sleep(0.1)  # the telemetry the GETs read catches up


def test_axes_are_listed_with_their_drive_state(api: httpx.Client) -> None:
    axes = {a["name"]: a for a in api.get("/api/axes").json()}
    assert set(axes) == {"motor_pos", "motor_neg"}
    a = axes["motor_pos"]
    assert a["role"] == "tendon_positive"
    assert axes["motor_neg"]["role"] == "tendon_negative"
    assert a["backend"] == "epos4"
    assert a["unit"] == "mm"
    assert a["limits"] == [-5.0, 8.0]
    assert a["state"] in ("switch_on_disabled", "operation_enabled")
    assert api.get("/api/axes/nope").status_code == 404


def test_operator_enables_jogs_and_disables_an_axis(api: httpx.Client) -> None:
    _idle(api)
    assert api.post("/api/axes/motor_neg/enable").status_code == 200
    start = _wait_axis(api, "motor_neg", lambda a: a["enabled"])["position"]
    r = api.post("/api/axes/motor_neg/jog", json={"distance": -0.2})
    assert r.status_code == 200
    assert r.json()["action"] == "jog"
    a = _wait_axis(api, "motor_neg", lambda a: abs(a["position"] - (start - 0.2)) < 0.002)
    assert a["mode"] == "profile_position"
    r = api.post("/api/axes/motor_neg/move", json={"position": 8.5})
    assert r.status_code == 422
    assert "outside the software limits [-5.0, 8.0] mm" in r.json()["detail"]
    assert api.post("/api/axes/motor_neg/jog", json={"distance": "far"}).status_code == 422
    api.post("/api/axes/motor_neg/move", json={"position": start})
    _wait_axis(api, "motor_neg", lambda a: abs(a["position"] - start) < 0.002)
    assert api.post("/api/axes/motor_neg/disable").status_code == 200
    _wait_axis(api, "motor_neg", lambda a: a["state"] == "switch_on_disabled")


def test_the_controller_owns_the_tendons_while_armed(api: httpx.Client) -> None:
    _idle(api)
    r = api.put("/api/controller/reference", json={"waveform": "constant", "offset_deg": 0})
    assert r.status_code == 200
    try:
        r = api.post("/api/axes/motor_pos/jog", json={"distance": 0.1})
        assert r.status_code == 409
        assert "controller is running" in r.json()["detail"]
        _wait_axis(api, "motor_pos", lambda a: a["controlled"] is True)
    finally:
        _idle(api)


def test_homing_starts_and_a_quick_stop_ends_it(api: httpx.Client) -> None:
    _idle(api)
    assert api.post("/api/axes/motor_pos/home").status_code == 200
    a = _wait_axis(api, "motor_pos", lambda a: a["mode"] == "homing")
    assert a["homing"] == "homing"
    assert api.post("/api/axes/motor_pos/quick-stop").status_code == 200
    a = _wait_axis(api, "motor_pos", lambda a: a["state"] == "switch_on_disabled")
    assert a["homing"] == "not_homed"
    # back where it was for the other tests: the stored zero is wherever it stands now
    api.post("/api/axes/motor_pos/enable")
    _wait_axis(api, "motor_pos", lambda a: a["enabled"])
    api.post("/api/axes/motor_pos/move", json={"position": 0.0})
    _wait_axis(api, "motor_pos", lambda a: abs(a["position"]) < 0.002, seconds=5)
    api.post("/api/axes/motor_pos/disable")


def test_estimators_are_listed(api: httpx.Client) -> None:
    body = api.get("/api/estimators").json()
    assert body["feedback"] == "em_fused"
    kinds = {e["name"]: e["kind"] for e in body["estimators"]}
    assert kinds == {
        "em_angle": "em_bend_angle",
        "em_fused": "fused_angle",
        "fbg_shape": "fbg_shape",
    }
    fused = next(e for e in body["estimators"] if e["name"] == "em_fused")
    assert fused["age_s"] is not None
    assert fused["age_s"] < 0.1
    assert set(fused["fusion"]) == {"scale", "offset_deg", "used", "rejected", "unmatched"}
    missing = api.get("/api/estimators/em_angle/overlay.jpg")
    assert missing.status_code == 404
    assert "ultrasound estimators: none" in missing.json()["detail"]


@pytest.mark.parametrize(
    ("body", "status", "fragment"),
    [
        ({"estimator": "nope"}, 422, "no bend-angle estimator named 'nope'"),
        ({"estimator": 3}, 422, "estimator"),
        ({}, 422, "estimator"),
    ],
)
def test_bad_feedback_requests_are_refused(
    api: httpx.Client,
    body: dict,  # type: ignore[type-arg]
    status: int,
    fragment: str,
) -> None:
    r = api.put("/api/controller/feedback", json=body)
    assert r.status_code == status, r.text
    assert fragment in r.text
    assert api.get("/api/controller").json()["feedback"] == "em_fused"
