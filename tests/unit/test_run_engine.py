"""The run engine on the simulated bench, on the simulated clock: plans run step by step;
pause, resume, stop and abort mid-step; interlocks suspend or abort as the plan says."""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from backend.config import load_bench
from backend.control.states import State
from backend.core.bench import BenchCore, CommandError
from backend.records import Fault
from backend.runs import RunEngine, RunState, install
from backend.runs.states import TRANSITIONS, RunEvent, allowed_events
from hardware.clock import SimClock
from tests.conftest import sim_clock_bench_file

PERIOD_S = 1 / 500


@pytest.fixture
def core(tmp_path: Path) -> Iterator[BenchCore]:
    path = sim_clock_bench_file(tmp_path)
    data = yaml.safe_load(path.read_text())
    data["server"]["data_dir"] = str(tmp_path / "data")
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    c = BenchCore(load_bench(path), SimClock())
    c.connect()
    install(c)
    c.run_for(0.3)  # the trackers' first samples
    try:
        yield c
    finally:
        c.close()


def engine_of(core: BenchCore) -> RunEngine:
    engine: RunEngine = core.run_engine  # type: ignore[attr-defined]
    return engine


def hold_plan(angle_deg: float = 8.0, hold_s: float = 1.0, **extra: Any) -> dict[str, Any]:
    return {
        "name": "hold",
        "steps": [
            {
                "step": "set_reference",
                "reference": {"waveform": "constant", "offset_deg": angle_deg},
            },
            {"step": "wait_angle", "tolerance_deg": 1.0, "timeout_s": 5.0},
            {"step": "hold", "duration_s": hold_s},
            {"step": "ramp", "to_deg": 0.0, "duration_s": 0.5},
        ],
        **extra,
    }


def run_until(core: BenchCore, done: Any, timeout_s: float = 20.0) -> None:
    end = core.clock.now() + timeout_s
    while not done():
        assert core.clock.now() < end, f"not within {timeout_s} s: {engine_of(core).status()}"
        core.run_for(0.05)


def start(core: BenchCore, plan: dict[str, Any]) -> str:
    core.command("queue_add", {"plan": plan})
    status = core.command("run_start", {})
    assert status["state"] == "running"
    return str(status["run_id"])


def current_kind(core: BenchCore) -> str | None:
    runner = engine_of(core).runner
    return None if runner is None else runner.c.step.step


def test_the_transition_table_is_explicit_and_closed() -> None:
    assert allowed_events(RunState.IDLE) == [RunEvent.START]
    assert set(allowed_events(RunState.RUNNING)) == {
        RunEvent.PAUSE,
        RunEvent.PAUSE_NOW,
        RunEvent.STOP,
        RunEvent.ABORT,
    }
    assert allowed_events(RunState.HALTED) == [RunEvent.RESET]
    assert allowed_events(RunState.ABORTING) == []
    for (state, _event), target in TRANSITIONS.items():
        assert allowed_events(target) or target is RunState.ABORTING, (state, target)


def test_a_plan_runs_to_completion_with_a_results_table(core: BenchCore, tmp_path: Path) -> None:
    run_id = start(core, hold_plan())
    engine = engine_of(core)
    run_until(core, lambda: engine.run is None)
    detail = core.command("run_status", {"id": run_id})
    assert detail["outcome"] == "completed", detail["error"]
    assert engine.state is RunState.IDLE
    kinds = [r["kind"] for r in detail["results"]]
    assert kinds == ["set_reference", "wait_angle", "hold", "ramp"]
    hold = detail["results"][2]
    assert hold["active_s"] == pytest.approx(1.0, abs=3 * PERIOD_S)
    assert hold["reference_deg"] == pytest.approx(8.0)
    assert abs(hold["measured_mean_deg"] - 8.0) < 1.0
    assert hold["samples"] > 400
    # the run ends with the bench safe: controller idle, tendon drives off
    assert core.controller.state is State.IDLE
    assert core.snapshot(core.clock.now())["controller"]["drives_enabled"] is False
    assert engine.wait_written(10.0)
    rows = list(csv.DictReader(Path(detail["files"]["results"]).read_text().splitlines()))
    assert [r["kind"] for r in rows] == kinds
    saved = json.loads(Path(detail["files"]["run"]).read_text())
    assert saved["plan"]["name"] == "hold"


def test_a_run_owns_the_bench_while_it_is_active(core: BenchCore) -> None:
    start(core, hold_plan(hold_s=0.5))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    with pytest.raises(CommandError, match="owns the bench: set_reference is refused"):
        core.command("set_reference", {"waveform": "constant", "offset_deg": 3.0})
    with pytest.raises(CommandError, match="owns the bench"):
        core.command("set_gains", {"kp": 1.0, "ki": 0.0, "kd": 0.0})
    run_until(core, lambda: engine.run is None)
    core.command("set_reference", {"waveform": "constant", "offset_deg": 3.0})  # its own again


def test_pause_at_the_boundary_then_resume(core: BenchCore) -> None:
    start(core, hold_plan(hold_s=1.0))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    core.run_for(0.2)
    assert core.command("run_pause", {})["state"] == "pausing"
    run_until(core, lambda: engine.state is RunState.PAUSED)
    assert current_kind(core) is None  # between steps: the hold finished
    assert engine.run is not None
    assert engine.run.results[-1]["kind"] == "hold"
    assert core.controller.state is State.PAUSED  # the axes hold
    core.run_for(0.5)
    assert engine.state is RunState.PAUSED
    core.command("run_resume", {})
    run_until(core, lambda: engine.state is RunState.RUNNING)
    run_until(core, lambda: engine.run is None)
    assert list(engine.runs.values())[-1].outcome == "completed"


def test_immediate_pause_mid_step_does_not_count_the_pause(core: BenchCore) -> None:
    run_id = start(core, hold_plan(hold_s=1.0))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    core.run_for(0.4)
    status = core.command("run_pause", {"immediate": True})
    assert status["state"] == "paused"
    assert core.controller.state is State.PAUSED
    assert current_kind(core) == "hold"  # mid-step
    core.run_for(2.0)  # longer than the hold: paused time does not count
    assert current_kind(core) == "hold"
    core.command("run_resume", {})
    run_until(core, lambda: engine.run is None)
    hold = core.command("run_status", {"id": run_id})["results"][2]
    assert hold["active_s"] == pytest.approx(1.0, abs=3 * PERIOD_S)
    assert hold["ended_s"] - hold["started_s"] > 2.9


def test_stop_finishes_the_step_then_makes_safe(core: BenchCore) -> None:
    core.command("queue_add", {"plan": hold_plan()})  # a second plan: stop does not go on to it
    run_id = start(core, hold_plan(hold_s=1.0))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    core.run_for(0.3)
    assert core.command("run_stop", {})["state"] == "stopping"
    core.run_for(0.3)
    assert current_kind(core) == "hold"  # the step is finishing
    run_until(core, lambda: engine.run is None)
    detail = core.command("run_status", {"id": run_id})
    assert detail["outcome"] == "stopped"
    assert [r["kind"] for r in detail["results"]][-1] == "hold"
    assert detail["results"][-1]["outcome"] == "done"
    assert engine.state is RunState.IDLE
    assert len(engine.queue) == 1  # the next plan waits for a start
    assert core.controller.state is State.IDLE


def test_abort_is_safe_within_one_control_period(core: BenchCore) -> None:
    run_id = start(core, hold_plan(hold_s=2.0))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    assert core.snapshot(core.clock.now())["controller"]["drives_enabled"] is True
    core.command("run_abort", {})
    # the abort made the bench safe in its own call, within this period
    assert core.controller.state is State.IDLE
    assert core.snapshot(core.clock.now())["controller"]["drives_enabled"] is False
    core.run_for(PERIOD_S)
    assert engine.state is RunState.HALTED
    detail = core.command("run_status", {"id": run_id})
    assert detail["outcome"] == "aborted"
    assert detail["results"][-1]["outcome"] == "aborted"
    core.command("queue_add", {"plan": hold_plan()})
    with pytest.raises(CommandError, match="halted: start is not possible"):
        core.command("run_start", {})
    core.command("run_reset", {})
    assert engine.state is RunState.IDLE


@pytest.mark.parametrize("on_interlock", ["pause", "abort"])
def test_an_interlock_pauses_or_aborts_as_configured(core: BenchCore, on_interlock: str) -> None:
    run_id = start(core, hold_plan(hold_s=1.0, on_interlock=on_interlock))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    now = core.clock.now()
    # the controller trips as it does on a tendon over its force limit (controller.py)
    core.controller.trip(Fault("tendon_force", "positive tendon tension 9.9 N", at_s=now))
    core._make_drives_follow()
    core.run_for(PERIOD_S)
    assert engine.interlock == {"name": "tendon_force", "reason": "positive tendon tension 9.9 N"}
    if on_interlock == "abort":
        core.run_for(PERIOD_S)
        assert engine.state is RunState.HALTED
        detail = core.command("run_status", {"id": run_id})
        assert detail["outcome"] == "aborted"
        assert "tendon_force" in detail["error"]
        return
    assert engine.state is RunState.PAUSED
    with pytest.raises(CommandError, match=r"faulted.*reset it before resuming"):
        core.command("run_resume", {})
    core.command("reset", {})
    core.command("run_resume", {})
    run_until(core, lambda: engine.state is RunState.RUNNING)
    assert core.controller.state is State.RUNNING  # the plan's reference set again
    run_until(core, lambda: engine.run is None)
    assert core.command("run_status", {"id": run_id})["outcome"] == "completed"


def test_estop_always_aborts(core: BenchCore) -> None:
    start(core, hold_plan(hold_s=1.0))
    engine = engine_of(core)
    run_until(core, lambda: current_kind(core) == "hold")
    core.command("estop", {"reason": "test"})
    core.run_for(2 * PERIOD_S)
    assert engine.state is RunState.HALTED
    assert engine.interlock is not None
    assert engine.interlock["name"] == "estop"


def test_a_step_that_cannot_complete_fails_the_run(core: BenchCore) -> None:
    plan = {
        "name": "unreachable",
        "steps": [
            {"step": "set_reference", "reference": {"waveform": "constant", "offset_deg": 5.0}},
            {"step": "wait_angle", "tolerance_deg": 0.001, "timeout_s": 0.5, "settle_s": 0.4},
        ],
    }
    run_id = start(core, plan)
    engine = engine_of(core)
    run_until(core, lambda: engine.state is RunState.HALTED)
    detail = core.command("run_status", {"id": run_id})
    assert detail["outcome"] == "failed"
    assert "did not settle within 0.001 deg" in detail["error"]
    assert core.controller.state is State.IDLE


def test_wait_operator_waits_for_a_confirmation(core: BenchCore) -> None:
    plan = {"name": "ask", "steps": [{"step": "wait_operator", "prompt": "needle in the phantom?"}]}
    start(core, plan)
    engine = engine_of(core)
    core.run_for(0.5)
    assert engine.status()["prompt"] == "needle in the phantom?"
    core.command("run_confirm", {})
    core.run_for(2 * PERIOD_S)
    assert engine.run is None
    assert list(engine.runs.values())[-1].outcome == "completed"
    with pytest.raises(CommandError, match="no step is waiting"):
        core.command("run_confirm", {})


def test_a_recorded_run_carries_its_plan_and_events(core: BenchCore) -> None:
    from mcap.reader import make_reader

    plan = hold_plan(hold_s=0.3)
    plan["steps"] = [{"step": "record_start", "name": "run-rec"}, *plan["steps"]]
    plan["steps"].append({"step": "record_stop"})
    run_id = start(core, plan)
    engine = engine_of(core)
    run_until(core, lambda: engine.run is None)
    detail = core.command("run_status", {"id": run_id})
    assert detail["outcome"] == "completed", detail["error"]
    assert detail["session"] == "run-rec"
    assert core.wait_recording_finished(20.0)
    path = core.bench.data_path("sessions", "run-rec.mcap")
    with path.open("rb") as f:
        reader = make_reader(f)
        names = [a.name for a in reader.iter_attachments()]
        assert "plan/hold.json" in names
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["session"]["run"] == run_id
    with path.open("rb") as f:
        labels = [
            json.loads(m.data)["label"] for _s, _c, m in make_reader(f).iter_messages(["events"])
        ]
    assert "run step" in labels


def test_bad_requests_are_refused_clearly(core: BenchCore) -> None:
    with pytest.raises(CommandError, match="queue is empty"):
        core.command("run_start", {})
    with pytest.raises(CommandError, match="not a plan"):
        core.command("queue_add", {"plan": {"name": "x", "steps": []}})
    with pytest.raises(CommandError, match="idle: resume is not possible"):
        core.command("run_resume", {})
    with pytest.raises(CommandError, match="no queued plan"):
        core.command("queue_remove", {"id": "q-99"})
    item = core.command("queue_add", {"plan": hold_plan()})
    assert core.command("queue_list", {})["items"][0]["id"] == item["id"]
    assert core.command("queue_remove", {"id": item["id"]})["id"] == item["id"]
    with pytest.raises(CommandError, match="no run"):
        core.command("run_status", {"id": "run-x"})


def test_a_system_identification_step_fits_and_sets_the_observers_plant(core: BenchCore) -> None:
    plan = {
        "name": "identify",
        "steps": [
            {
                "step": "calibrate",
                "what": "sysid",
                "duration_s": 4.0,
                "sysid": {"start_hz": 1.0, "end_hz": 4.0, "settle_s": 0.5},
            }
        ],
    }
    run_id = start(core, plan)
    engine = engine_of(core)
    run_until(core, lambda: engine.run is None, timeout_s=30.0)
    detail = core.command("run_status", {"id": run_id})
    assert detail["outcome"] == "completed", detail["error"]
    fit = detail["results"][0]["result"]
    assert fit["gain"] > 0  # the wiring, not the fit's quality (test_sysid_bench: 60-120 s)
    plant = core.controller.plant  # the observer's nominal plant is the one identified
    assert plant is not None
    assert plant.gain == pytest.approx(fit["gain"])
    assert plant.natural_frequency_hz == pytest.approx(fit["natural_frequency_hz"])
    assert "run step steps[0]" in plant.identified
    assert core.controller.state is State.IDLE
