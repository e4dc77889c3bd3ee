"""The Python client against an in-process fake of the REST contract (httpx.MockTransport):
requests and bodies, typed answers, the error tree, plan inputs, and the run flows (started,
waiting behind another run, aborted, timed out, refused), sync and async alike.

The fake keeps the contract's state (queue, engine, runs) so the flows talk to something that
answers as the bench does; the served bench is exercised in tests/integration/test_client.py.
"""

from __future__ import annotations

import asyncio
import csv
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from backend.plans import Plan
from backend.plans.model import HOLD_EXAMPLE
from needlebench import AsyncBench, Bench
from needlebench.errors import (
    BadResponseError,
    BenchHTTPError,
    BenchUnreachableError,
    ConflictError,
    EngineHaltedError,
    InvalidRequestError,
    NotFoundError,
    PlanInputError,
    PlanRejectedError,
    RunFailedError,
    RunTimeoutError,
    UnauthorizedError,
)
from needlebench.plan_input import line_of, loc_of, plan_body

ROOT = Path(__file__).resolve().parents[2]
URL = "http://bench.test"

Handler = Callable[[httpx.Request], httpx.Response]


def _engine(state: str = "idle", **extra: Any) -> dict[str, Any]:
    return {
        "state": state,
        "run_id": None,
        "queue_length": 0,
        "prompt": None,
        "interlock": None,
        "allowed": ["start"] if state == "idle" else [],
    } | extra


@dataclass
class FakeRun:
    id: str
    queue_id: str
    plan: dict[str, Any]
    steps: int
    end_as: str  # the outcome it reaches after its steps
    index: int = 0
    outcome: str | None = None
    error: str | None = None

    def summary(self, engine_state: str, with_queue_id: bool) -> dict[str, Any]:
        active = self.outcome is None
        out: dict[str, Any] = {
            "id": self.id,
            "plan_name": self.plan["name"],
            "state": engine_state if active else "finished",
            "outcome": self.outcome,
            "started_at_epoch_s": 1000.0 + int(self.id.split("-")[1]),
            "finished_at_epoch_s": None if active else 2000.0,
            "progress": {
                "step_index": self.index,
                "step_count": self.steps,
                "fraction": self.index / self.steps,
            },
            "current_step": None
            if not active
            else {
                "index": self.index,
                "path": f"steps[{self.index}]",
                "kind": "hold",
                "params": {},
            },
            "error": self.error,
            "session": "sweep-1" if self.outcome == "completed" else None,
        }
        if with_queue_id:
            out["queue_id"] = self.queue_id
        return out

    def detail(self, engine_state: str, with_queue_id: bool) -> dict[str, Any]:
        results = [
            {
                "index": i,
                "path": f"steps[{i}]",
                "kind": "hold",
                "params": {"angle": 5.0 * i, "repeat": 0.0},
                "started_s": float(i),
                "ended_s": i + 0.5,
                "active_s": 0.5,
                "outcome": "done",
                "reference_deg": 5.0 * i,
                "measured_mean_deg": 5.0 * i + 0.1,
                "error_rms_deg": 0.2,
                "samples": 250,
            }
            for i in range(self.index)
        ]
        done = self.outcome is not None
        return self.summary(engine_state, with_queue_id) | {
            "plan": self.plan,
            "events": [
                {"t_s": float(i), "kind": "step", "message": "x"} for i in range(self.index)
            ],
            "results": results,
            "files": {
                "run": f"/api/runs/{self.id}/run.json" if done else None,
                "results": f"/api/runs/{self.id}/results.csv" if done else None,
            },
        }


@dataclass
class FakeBench:
    """The REST contract of issue 9, in memory. Each read of the runs (the list, or one) moves
    every active run on by a step; ``busy``: another plan's run of that many steps holds the
    engine when ours is queued."""

    steps: int = 3
    end_as: str = "completed"
    busy: int = 0
    with_queue_id: bool = True
    halted: bool = False
    refuse_start: str | None = None  # a 409 detail for POST /api/runs/start, engine idle
    log: list[tuple[str, str, Any]] = field(default_factory=list)
    headers: list[httpx.Headers] = field(default_factory=list)
    queue: list[dict[str, Any]] = field(default_factory=list)
    runs: list[FakeRun] = field(default_factory=list)
    recording: str | None = None
    _ids: int = 0

    # -- the engine ----------------------------------------------------------------------
    @property
    def active(self) -> FakeRun | None:
        return next((r for r in self.runs if r.outcome is None), None)

    @property
    def state(self) -> str:
        if self.halted:
            return "halted"
        return "running" if self.active is not None else "idle"

    def engine(self) -> dict[str, Any]:
        interlock = {"name": "tendon_force", "reason": "14.2 N > 12 N"} if self.halted else None
        active = self.active
        return _engine(
            self.state,
            run_id=None if active is None else active.id,
            queue_length=len(self.queue),
            interlock=interlock,
        )

    def _begin_next(self) -> None:
        if self.queue and self.active is None and not self.halted:
            item = self.queue.pop(0)
            self._ids += 1
            self.runs.append(
                FakeRun(f"r-{self._ids}", item["id"], item["plan"], self.steps, self.end_as)
            )

    def _advance(self, run: FakeRun) -> None:
        if run.outcome is not None:
            return
        if run.index < run.steps:
            run.index += 1
            return
        run.outcome = run.end_as
        if run.end_as in ("aborted", "failed"):
            run.error = "interlock tendon_force: 14.2 N > 12 N"
            self.halted = True
        else:
            self._begin_next()

    def _add_busy_run(self) -> None:
        self._ids += 1
        other = FakeRun(f"r-{self._ids}", "q-0", {"name": "other"}, self.busy, "completed")
        self.runs.append(other)

    # -- HTTP ----------------------------------------------------------------------------
    def __call__(self, request: httpx.Request) -> httpx.Response:
        body = json.loads(request.content) if request.content else None
        self.log.append((request.method, request.url.path, body))
        self.headers.append(request.headers)
        status, data = self.route(request.method, request.url.path, body, request)
        return httpx.Response(status, json=data)

    def route(self, method: str, path: str, body: Any, request: httpx.Request) -> tuple[int, Any]:
        if self.busy and not self.runs:
            self._add_busy_run()
        if method == "GET" and path.startswith("/api/runs"):
            for r in list(self.runs):
                self._advance(r)
        if (method, path) == ("GET", "/api/runs"):
            return 200, {
                "engine": self.engine(),
                "runs": [r.summary(self.state, self.with_queue_id) for r in self.runs],
            }
        if (method, path) == ("POST", "/api/queue"):
            if body["plan"].get("name") == "too far":
                return 422, {"detail": {"message": "the plan is invalid", "report": REPORT}}
            self._ids += 1
            item = {
                "id": f"q-{self._ids}",
                "name": body["plan"]["name"],
                "plan": body["plan"],
                "added_at_epoch_s": 1000.0,
                "step_count": self.steps,
                "estimated_duration_s": 3.0,
            }
            self.queue.append(item)
            return 201, item
        if (method, path) == ("GET", "/api/queue"):
            return 200, {"items": self.queue, "engine": self.engine()}
        if method == "DELETE" and path.startswith("/api/queue/"):
            item_id = path.rsplit("/", 1)[1]
            for item in self.queue:
                if item["id"] == item_id:
                    self.queue.remove(item)
                    return 200, item
            return 404, {"detail": f"no queue item {item_id!r}"}
        if (method, path) == ("POST", "/api/runs/start"):
            if self.refuse_start:
                return 409, {"detail": self.refuse_start}
            if self.state != "idle":
                return 409, {"detail": f"the engine is {self.state}: start is not allowed"}
            if not self.queue:
                return 409, {"detail": "the queue is empty: add a plan first"}
            self._begin_next()
            return 200, self.engine()
        if method == "GET" and path.startswith("/api/runs/"):
            run = next((r for r in self.runs if r.id == path.rsplit("/", 1)[1]), None)
            if run is None:
                return 404, {"detail": "no run"}
            return 200, run.detail(self.state, self.with_queue_id)
        if method == "POST" and path.startswith("/api/runs/"):
            return 200, self.engine()
        return self.route_bench(method, path, body, request)

    def route_bench(
        self, method: str, path: str, body: Any, request: httpx.Request
    ) -> tuple[int, Any]:
        if (method, path) == ("GET", "/api/controller"):
            return 200, CONTROLLER
        if (method, path) == ("PUT", "/api/controller/reference"):
            if abs(body.get("offset_deg", 0.0)) > 25:
                return 422, {"detail": [{"loc": ["body", "offset_deg"], "msg": "beyond 25 deg"}]}
            return 200, {"state": "running", "drives_enabled": True}
        if (method, path) == ("POST", "/api/recordings"):
            if self.recording is not None:
                return 409, {"detail": f"recording {self.recording!r} runs already"}
            self.recording = body.get("name") or "session-1"
            return 201, _recording(self.recording, running=True)
        if method == "POST" and path.endswith("/events"):
            return 201, {"recording": self.recording, "seq": 1, "t": 4.5, **body, "recorded": True}
        if method == "POST" and path.endswith("/stop") and path.startswith("/api/recordings/"):
            rid, self.recording = self.recording, None
            return 200, _recording(str(rid), running=False)
        if (method, path) == ("GET", "/api/shape"):
            if request.url.params.get("estimator") == "nope":
                return 404, {"detail": "no shape estimator named 'nope'"}
            return 200, SHAPE
        if (method, path) == ("POST", "/api/plans/validate"):
            return 200, REPORT if body.get("name") == "too far" else OK_REPORT
        return 404, {"detail": "Not Found"}


CONTROLLER: dict[str, Any] = {
    "t": 12.5,
    "state": "running",
    "reference_deg": 10.0,
    "measured_deg": 9.8,
    "true_deg": 9.9,
    "error_deg": 0.2,
    "feedback": "em",
    "feedback_age_s": 0.01,
    "drives_enabled": True,
    "fault": None,
    "limits": {"bend_deg": 25.0, "max_command_deg": 40.0, "tendon_force_n": 12.0},
    "timing": {"ignored": "by the client"},
}
SHAPE: dict[str, Any] = {
    "name": "fbg",
    "points_mm": [[0, 0, 0], [0, 1, 50], [0, 4, 100]],
    "tip_mm": [0, 4, 100],
    "tip_bend_deg": 4.6,
    "insertion_depth_mm": 100.0,
    "age_s": 0.02,
    "received": 900,
    "solved": 30,
    "skipped": 870,
}
OK_REPORT: dict[str, Any] = {
    "ok": True,
    "name": "hold 10 deg",
    "bench": "sim.yaml",
    "problems": [],
    "warnings": [],
    "step_count": 2,
    "estimated_duration_s": 7.0,
    "open_ended": [],
    "parameters": {},
    "combination_count": 0,
    "combinations": [],
}
REPORT: dict[str, Any] = OK_REPORT | {
    "ok": False,
    "name": "too far",
    "problems": [
        {
            "path": "steps[0].reference.offset_deg",
            "message": "the reference reaches 30 deg, beyond this bench's bend limit of 25 deg",
            "code": "limit",
            "line": None,
            "count": 1,
        },
        {
            "path": "steps[1].repeat(0).steps[0].duration_s",
            "message": "a finite number > 0, or a $parameter (got -1)",
            "code": "structure",
            "line": None,
            "count": 1,
        },
    ],
}
TOO_FAR_YAML = """\
name: too far
steps:
  - step: set_reference
    reference: {waveform: constant, offset_deg: 30}
  - step: repeat
    times: 2
    steps:
      - step: hold
        duration_s: -1
"""


def _recording(rid: str, running: bool) -> dict[str, Any]:
    return {
        "id": rid,
        "file": f"{rid}.mcap",
        "size_bytes": 10,
        "running": running,
        "start_time_epoch_s": 1000.0,
        "duration_s": 1.5,
        "messages": 1234,
        "notes": "n",
        "download": None if running else f"/api/recordings/{rid}/download",
    }


def _bench(fake: Handler, token: str | None = None) -> Bench:
    return Bench(URL, token=token, poll_s=0.0, transport=httpx.MockTransport(fake))


def _answer(status: int, **kw: Any) -> Handler:
    return lambda _request: httpx.Response(status, **kw)


# -- requests, bodies, typed answers -------------------------------------------------------
def test_token_goes_as_bearer_and_only_when_given() -> None:
    fake = FakeBench()
    with _bench(fake, token="s3cret") as bench:
        bench.status()
    with _bench(fake) as bench:
        bench.status()
    assert fake.headers[0]["authorization"] == "Bearer s3cret"
    assert "authorization" not in fake.headers[1]


def test_status_is_typed_with_units_in_names() -> None:
    with _bench(FakeBench()) as bench:
        s = bench.status()
    assert s.t_s == 12.5
    assert s.measured_deg == 9.8
    assert s.limits.bend_deg == 25.0
    assert s.fault is None


def test_set_reference_sends_only_the_fields_given() -> None:
    fake = FakeBench()
    with _bench(fake) as bench:
        r = bench.set_reference("sine", amplitude_deg=10, period_s=4)
        bench.hold(12.5)
        bench.set_reference("csv", points=[(0.0, 0.0), (5.0, 10.0)], cycles=2)
    assert r.state == "running"
    assert r.drives_enabled is True
    bodies = [b for m, p, b in fake.log if p == "/api/controller/reference"]
    assert bodies == [
        {"waveform": "sine", "amplitude_deg": 10, "period_s": 4},
        {"waveform": "constant", "offset_deg": 12.5},
        {"waveform": "csv", "cycles": 2, "points": [[0.0, 0.0], [5.0, 10.0]]},
    ]


def test_shape_is_typed_and_asks_for_the_estimator() -> None:
    fake = FakeBench()
    with _bench(fake) as bench:
        shape = bench.shape()
        with pytest.raises(NotFoundError, match="no shape estimator named 'nope'"):
            bench.shape("nope")
    assert shape.points_mm[-1] == (0.0, 4.0, 100.0)
    assert shape.tip_bend_deg == 4.6
    assert shape.truth_points_mm is None


def test_record_starts_marks_and_stops() -> None:
    fake = FakeBench()
    with _bench(fake) as bench, bench.record("trial-1", notes="phantom 3") as rec:
        mark = rec.mark("puncture", note="at 42 mm")
    assert rec.id == "trial-1"
    assert mark.label == "puncture"
    assert mark.t_s == 4.5
    assert rec.stopped is not None
    assert rec.stopped.download == "/api/recordings/trial-1/download"
    calls = [(m, p) for m, p, _ in fake.log]
    assert calls == [
        ("POST", "/api/recordings"),
        ("POST", "/api/recordings/trial-1/events"),
        ("POST", "/api/recordings/trial-1/stop"),
    ]
    assert fake.log[0][2] == {"name": "trial-1", "notes": "phantom 3", "operator": ""}


def test_record_stops_on_an_error_and_the_error_goes_on() -> None:
    fake = FakeBench()
    with _bench(fake) as bench:
        with pytest.raises(RuntimeError, match="script bug"), bench.record("trial-2"):
            raise RuntimeError("script bug")
        assert fake.recording is None  # stopped
        assert fake.log[-1][1] == "/api/recordings/trial-2/stop"


def test_record_notes_a_failed_stop_on_the_scripts_error() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/stop"):
            return httpx.Response(504, json={"detail": "still being written after 30 s"})
        return httpx.Response(201, json=_recording("t3", running=True))

    with _bench(handler) as bench, pytest.raises(KeyError) as caught, bench.record("t3"):
        raise KeyError("x")
    assert any("t3 could not be stopped" in n and "504" in n for n in caught.value.__notes__)


# -- errors --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("status", "kind"),
    [
        (401, UnauthorizedError),
        (403, UnauthorizedError),
        (404, NotFoundError),
        (409, ConflictError),
        (500, BenchHTTPError),
        (503, BenchHTTPError),
    ],
)
def test_refusals_carry_status_and_detail(status: int, kind: type[BenchHTTPError]) -> None:
    refusal = _answer(status, json={"detail": "the controller is estopped: reset first"})
    with _bench(refusal) as bench, pytest.raises(kind) as caught:
        bench.stop()
    err = caught.value
    assert err.status_code == status
    assert err.detail == "the controller is estopped: reset first"
    assert str(err) == (
        f"POST /api/controller/stop -> {status}: the controller is estopped: reset first"
    )


def test_a_422_lists_every_location_and_message() -> None:
    with _bench(FakeBench()) as bench, pytest.raises(InvalidRequestError) as caught:
        bench.hold(30)
    assert caught.value.status_code == 422
    assert caught.value.problems == ["body.offset_deg: beyond 25 deg"]
    assert "body.offset_deg: beyond 25 deg" in str(caught.value)


def test_a_rejected_plan_lists_its_problems() -> None:
    plan = {"name": "too far", "steps": [{"step": "hold", "duration_s": 1}]}
    with _bench(FakeBench()) as bench, pytest.raises(PlanRejectedError) as caught:
        bench.queue(plan)
    err = caught.value
    assert err.status_code == 422
    assert isinstance(err, InvalidRequestError)
    assert [p.code for p in err.report.problems] == ["limit", "structure"]
    text = str(err)
    assert "2 problems" in text
    assert "steps[0].reference.offset_deg: the reference reaches 30 deg" in text
    assert "(got -1)" in text


def test_a_rejected_plan_file_names_its_lines(tmp_path: Path) -> None:
    path = tmp_path / "too-far.yaml"
    path.write_text(TOO_FAR_YAML)
    with _bench(FakeBench()) as bench:
        with pytest.raises(PlanRejectedError) as caught:
            bench.queue(path)
        report = bench.validate(str(path))
    assert [p.line for p in caught.value.report.problems] == [4, 9]
    assert f"{path}:4 steps[0].reference.offset_deg" in str(caught.value)
    assert [p.line for p in report.problems] == [4, 9]  # validate fills them in too
    assert report.ok is False


def test_a_non_json_error_body_is_quoted() -> None:
    gateway = _answer(502, text="<html>Bad Gateway</html>")
    with _bench(gateway) as bench, pytest.raises(BenchHTTPError, match=r"502: <html>Bad Gateway"):
        bench.status()


def test_answers_that_break_the_contract_are_named() -> None:
    text = _answer(200, text="not json", headers={"content-type": "text/plain"})
    with _bench(text) as bench, pytest.raises(BadResponseError, match=r"not JSON \(text/plain\)"):
        bench.status()
    partial = _answer(200, json={"state": "idle"})
    with _bench(partial) as bench, pytest.raises(BadResponseError, match=r"t: Field required"):
        bench.status()


def test_no_answer_is_unreachable_with_the_url() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("Connection refused", request=request)

    def slow(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("timed out", request=request)

    with _bench(refuse) as bench, pytest.raises(BenchUnreachableError) as caught:
        bench.estop()
    assert str(caught.value) == (
        f"POST {URL}/api/estop: no answer from the bench (ConnectError: Connection refused)"
    )
    with _bench(slow) as bench, pytest.raises(BenchUnreachableError, match="may still have been"):
        bench.hold(5)


# -- plan inputs ---------------------------------------------------------------------------
def test_plans_as_model_mapping_or_file_give_the_same_body(tmp_path: Path) -> None:
    model = Plan.model_validate(HOLD_EXAMPLE)
    as_json = tmp_path / "hold.json"
    as_json.write_text(json.dumps(HOLD_EXAMPLE))
    as_yaml = tmp_path / "hold.yaml"
    as_yaml.write_text(
        "name: hold 10 deg\nsteps:\n"
        "  - {step: set_reference, reference: {waveform: constant, offset_deg: 10.0}}\n"
        "  - {step: hold, duration_s: 5.0}\n"
    )
    bodies = [plan_body(p).data for p in (model, HOLD_EXAMPLE, as_json, str(as_yaml))]
    assert all(b == HOLD_EXAMPLE for b in bodies), bodies
    assert plan_body(as_yaml).lines[("steps", 1)] == 4


def test_the_shipped_plan_files_read() -> None:
    for path in sorted((ROOT / "examples" / "plans").glob("*.yaml")):
        body = plan_body(path)
        assert Plan.model_validate(body.data).name, path


def test_unreadable_plans_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(PlanInputError, match=r"nope.yaml: no such file"):
        plan_body(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsteps: [\n  - {step: hold\n")
    with pytest.raises(PlanInputError, match=r"bad.yaml:\d+: not valid YAML"):
        plan_body(bad)
    broken = tmp_path / "broken.json"
    broken.write_text('{"name": "x",')
    with pytest.raises(PlanInputError, match=r"broken.json:1: not valid JSON"):
        plan_body(broken)
    with pytest.raises(PlanInputError, match="cannot be sent as JSON"):
        plan_body({"name": "x", "steps": [{"step": "hold", "duration_s": float("nan")}]})
    dated = tmp_path / "dated.yaml"
    dated.write_text("name: x\nmetadata: {day: 2025-01-01}\nsteps: []\n")
    with pytest.raises(PlanInputError, match=r"dated.yaml: the plan cannot be sent as JSON"):
        plan_body(dated)
    with pytest.raises(PlanInputError, match="not int"):
        plan_body(42)  # type: ignore[arg-type]


def test_problem_paths_map_to_the_plan_as_written() -> None:
    path = "steps[1].repeat(0).steps[0].sweep(angle=30).steps[0].reference.offset_deg"
    assert loc_of(path) == ("steps", 1, "steps", 0, "steps", 0, "reference", "offset_deg")
    assert loc_of("") == ()
    assert loc_of("steps[x]") is None
    lines = {("steps",): 2, ("steps", 1): 5, ("steps", 1, "steps"): 7}
    assert line_of("steps[1].steps[3].duration_s", lines) == 7  # the deepest key it has
    assert line_of("name", lines) is None


# -- runs ----------------------------------------------------------------------------------
def test_run_plan_follows_the_run_to_its_result(tmp_path: Path) -> None:
    fake = FakeBench(steps=3)
    seen: list[tuple[str, int]] = []
    with _bench(fake) as bench:
        result = bench.run_plan(
            HOLD_EXAMPLE, progress=lambda s: seen.append((s.state, s.progress.step_index))
        )
    assert result.outcome == "completed"
    assert result.run_id == "r-2"  # r-1 is the queue item's number in the fake's id counter
    assert result.session == "sweep-1"
    assert result.files.results == "/api/runs/r-2/results.csv"
    assert [r.reference_deg for r in result.rows("hold")] == [0.0, 5.0, 10.0]
    assert result.rows("hold")[1].measured_mean_deg == pytest.approx(5.1)
    assert seen == sorted(set(seen), key=seen.index)  # each change once
    assert [i for _, i in seen] == sorted(i for _, i in seen)
    assert seen[-1] == ("finished", 3)
    queued = next(b for m, p, b in fake.log if p == "/api/queue")
    assert queued == {"plan": HOLD_EXAMPLE}

    out = result.write_csv(tmp_path / "holds.csv", kind="hold")
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3
    assert rows[2]["param_angle"] == "10.0"
    assert float(rows[2]["measured_mean_deg"]) == pytest.approx(10.1)
    assert rows[0]["ended_s"] == "0.5"


@pytest.mark.parametrize("with_queue_id", [True, False])
def test_a_plan_queued_behind_a_run_waits_for_its_own(with_queue_id: bool) -> None:
    fake = FakeBench(steps=2, busy=3, with_queue_id=with_queue_id)
    with _bench(fake) as bench:
        result = bench.run_plan(HOLD_EXAMPLE)
    assert result.plan_name == "hold 10 deg"
    assert result.run_id != "r-1"  # r-1 was the other plan's run
    assert result.outcome == "completed"
    assert ("POST", "/api/runs/start") in [(m, p) for m, p, _ in fake.log]


def test_an_aborted_run_raises_with_its_error_and_interlock() -> None:
    fake = FakeBench(steps=2, end_as="aborted")
    with _bench(fake) as bench, pytest.raises(RunFailedError) as caught:
        bench.run_plan(HOLD_EXAMPLE)
    err = caught.value
    assert err.run.outcome == "aborted"
    assert len(err.run.results) == 2
    assert err.interlock is not None
    assert err.interlock.name == "tendon_force"
    assert "aborted after 2/2 steps: interlock tendon_force: 14.2 N > 12 N" in str(err)


def test_a_halted_engine_queues_nothing() -> None:
    fake = FakeBench(halted=True)
    with _bench(fake) as bench, pytest.raises(EngineHaltedError, match="tendon_force"):
        bench.run_plan(HOLD_EXAMPLE)
    assert fake.queue == []
    assert ("POST", "/api/queue") not in [(m, p) for m, p, _ in fake.log]


def test_a_refused_start_takes_the_plan_off_the_queue() -> None:
    fake = FakeBench(refuse_start="the controller is faulted: reset it before a run")
    with _bench(fake) as bench, pytest.raises(ConflictError) as caught:
        bench.run_plan(HOLD_EXAMPLE)
    assert caught.value.detail == "the controller is faulted: reset it before a run"
    assert any("taken off the queue again" in n for n in caught.value.__notes__)
    assert fake.queue == []


def test_a_run_not_done_in_time_raises_and_goes_on() -> None:
    fake = FakeBench(steps=10_000)
    with _bench(fake) as bench, pytest.raises(RunTimeoutError) as caught:
        bench.run_plan(HOLD_EXAMPLE, timeout_s=0.05)
    assert caught.value.run is not None
    assert "it goes on" in str(caught.value)
    assert fake.active is not None  # nothing was aborted behind the caller's back


def test_run_plan_without_waiting_then_wait_run() -> None:
    fake = FakeBench(steps=2)
    with _bench(fake) as bench:
        sub = bench.run_plan(HOLD_EXAMPLE, wait=False)
        assert sub.item.name == "hold 10 deg"
        assert sub.run_id is not None
        result = bench.wait_run(sub.run_id)
    assert result.outcome == "completed"


def test_engine_commands_go_to_their_endpoints() -> None:
    fake = FakeBench()
    with _bench(fake) as bench:
        bench.pause_run(immediate=True)
        bench.resume_run()
        bench.stop_run()
        bench.abort_run()
        bench.confirm("r-1")
        bench.reset_engine()
        assert bench.engine().state == "idle"
    posts = [(p, b) for m, p, b in fake.log if m == "POST"]
    assert posts == [
        ("/api/runs/pause", {"immediate": True}),
        ("/api/runs/resume", None),
        ("/api/runs/stop", None),
        ("/api/runs/abort", {"reason": ""}),
        ("/api/runs/confirm", {"run_id": "r-1"}),
        ("/api/runs/reset", None),
    ]


def test_the_async_client_runs_the_same_flows() -> None:
    fake = FakeBench(steps=2)

    async def script() -> tuple[Any, ...]:
        async with AsyncBench(URL, token="t", poll_s=0.0, transport=httpx.MockTransport(fake)) as b:
            status = await b.status()
            async with b.record("async-1") as rec:
                await rec.mark("start")
            result = await b.run_plan(Plan.model_validate(HOLD_EXAMPLE))
            try:
                await b.hold(40)
            except InvalidRequestError as exc:
                refused = exc
            return status, rec, result, refused

    status, rec, result, refused = asyncio.run(script())
    assert status.limits.bend_deg == 25.0
    assert rec.stopped.id == "async-1"
    assert result.outcome == "completed"
    assert len(result.rows("hold")) == 2
    assert refused.status_code == 422
    assert all(h["authorization"] == "Bearer t" for h in fake.headers)
