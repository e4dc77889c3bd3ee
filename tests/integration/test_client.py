"""The Python client and its examples against the served simulated bench (issue 9, deliverable
4): the real HTTP stack, the core in its own process, the wall clock.

Acceptance: the sweep example (7 angles x 3 repeats, recorded) runs through the client from a
script and produces a session and a results table whose holds measured their references.
The examples run as scripts (a subprocess each), as a user runs them.
"""

from __future__ import annotations

import asyncio
import csv
import itertools
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from needlebench import AsyncBench, AsyncRecording, Bench, RunResult
from needlebench.errors import (
    ConflictError,
    InvalidRequestError,
    NotFoundError,
    PlanRejectedError,
)
from needlebench.models import EventMark, RecordingList
from tests.conftest import ROOT, Served, serve, sim_bench_file

HOLD_S = 0.3
REPEATS = 3
SCRIPT_TIMEOUT_S = 180.0  # ~20 s for the sweep on an idle machine; this one is shared
NEAR_DEG = 1.5  # a 0.3 s hold just after reaching within 1 deg of the reference
SWEPT_DEG = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 25.0)  # 30 clamped to the sim's 25 deg limit


@pytest.fixture(scope="module")
def bench_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One served simulated bench for this module, writing its sessions and runs under tmp."""
    tmp = tmp_path_factory.mktemp("client")
    with serve(tmp, sim_bench_file(tmp)) as served:
        yield served.url


@pytest.fixture(autouse=True)
def _ready(bench_url: str) -> None:
    """Each test from a bench that can move: a fault an earlier test left (a loaded machine can
    starve the feedback) is cleared, and said, so that one failure does not fail the rest."""
    with Bench(bench_url) as bench:
        status = bench.status()
        if status.state in ("faulted", "estopped"):
            print(f"clearing {status.state}: {status.fault}")
            bench.reset()
        if bench.engine().state == "halted":
            bench.reset_engine()


@pytest.fixture
def api(bench_url: str) -> Iterator[httpx.Client]:
    with Served(bench_url, "", Path()).client() as client:
        yield client


def _example(name: str, url: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}  # the client without installing the project
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), "--url", url, *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=SCRIPT_TIMEOUT_S,
        check=False,
    )


def test_server_refusals_become_typed_errors(bench_url: str) -> None:
    too_far = {
        "name": "too far",
        "steps": [
            {"step": "set_reference", "reference": {"waveform": "constant", "offset_deg": 30}},
            {"step": "repeat", "times": 2, "steps": [{"step": "spin", "angle_deg": 5}]},
        ],
    }
    malformed = {"name": "malformed", "steps": [{"step": "hold", "duration_s": -1}]}
    with Bench(bench_url) as bench:
        with pytest.raises(NotFoundError) as missing:
            bench.run("run-that-never-was")
        with pytest.raises(ConflictError) as conflict:
            bench.resume_run()  # the engine is idle: nothing to resume
        with pytest.raises(PlanRejectedError) as rejected:
            bench.queue(too_far)
        with pytest.raises(InvalidRequestError) as unread:  # a PlanRejectedError, or FastAPI's
            bench.queue(malformed)
        with pytest.raises(InvalidRequestError) as refused:
            bench.hold(30.0)
        assert bench.queue_state().items == ()  # nothing was queued
        assert bench.status().state not in ("faulted", "estopped")
    assert missing.value.status_code == 404
    assert "run-that-never-was" in str(missing.value)
    assert conflict.value.status_code == 409
    assert "idle" in str(conflict.value)
    assert rejected.value.status_code == 422
    problems = {p.path: p.message for p in rejected.value.report.problems}
    assert "beyond this bench's bend limit of 25 deg" in problems["steps[0].reference.offset_deg"]
    assert len(problems) >= 2, problems  # every problem, not the first only
    assert all(path in str(rejected.value) for path in problems)
    assert unread.value.status_code == 422
    assert any("duration_s" in p for p in unread.value.problems), unread.value.problems
    assert refused.value.status_code == 422
    assert any("bend limit" in p for p in refused.value.problems)


def test_quick_reference_example(bench_url: str) -> None:
    done = _example("quick_reference.py", bench_url, "--watch-s", "1.5")
    assert done.returncode == 0, done.stderr + done.stdout
    rows = [line.split() for line in done.stdout.splitlines() if line.startswith("t ")]
    assert len(rows) >= 4
    measured = [float(r[6]) for r in rows]
    assert max(measured) - min(measured) > 3.0  # it moved: a 10 deg sine over 1.5 s
    assert "shape fbg_shape: 51 points" in done.stdout
    assert "state='armed'" in done.stdout.splitlines()[-1]  # stopped at the end


def test_sweep_example_records_a_session_and_a_table(
    bench_url: str, api: httpx.Client, tmp_path: Path
) -> None:
    out = tmp_path / "sweep.csv"
    args = ("--hold-s", str(HOLD_S), "--repeats", str(REPEATS), "--out", str(out))
    done = _example("sweep.py", bench_url, *args)
    assert done.returncode == 0, done.stderr + done.stdout
    assert "30 deg is beyond this bench's bend limit, clamped to 25 deg" in done.stdout
    assert "[87/87] finished  completed" in done.stdout

    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(SWEPT_DEG) * REPEATS
    combos = [(float(r["param_repeat"]), float(r["param_angle"])) for r in rows]
    assert combos == list(itertools.product(map(float, range(REPEATS)), SWEPT_DEG))
    for r in rows:
        assert r["outcome"] == "done", r
        assert float(r["reference_deg"]) == float(r["param_angle"])
        assert abs(float(r["measured_mean_deg"]) - float(r["reference_deg"])) < NEAR_DEG, r
        assert int(r["samples"]) > 0

    session = done.stdout.rsplit("session ", 1)[1].split()[0]
    deadline = time.monotonic() + 180.0  # the writer finishes the file after the run's end
    while True:
        listed = {s["id"]: s for s in api.get("/api/recordings").json()["recordings"]}
        assert session in listed
        if not listed[session]["unfinished"] or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert listed[session]["running"] is False
    assert listed[session]["unfinished"] is False
    events = api.get(f"/api/recordings/{session}").json()["events"]
    assert [e["label"] for e in events].count("holding") == len(rows)


def test_async_client_records_and_runs_a_plan(bench_url: str) -> None:
    plan = {
        "name": "async hold",
        "steps": [
            {"step": "set_reference", "reference": {"waveform": "constant", "offset_deg": 8.0}},
            {"step": "wait_angle", "tolerance_deg": 1.0, "settle_s": 0.3, "timeout_s": 10.0},
            {"step": "hold", "duration_s": HOLD_S},
            {"step": "ramp", "to_deg": 0.0, "duration_s": 0.5},
        ],
    }
    seen: list[int] = []

    async def script() -> tuple[float, AsyncRecording, EventMark, RunResult, RecordingList]:
        async with AsyncBench(bench_url) as bench:
            limit_deg = (await bench.status()).limits.bend_deg
            async with bench.record("client-async", notes="the async client") as rec:
                mark = await rec.mark("before the plan")
                result = await bench.run_plan(
                    plan, progress=lambda s: seen.append(s.progress.step_index), timeout_s=60
                )
            return limit_deg, rec, mark, result, await bench.recordings()

    limit_deg, rec, mark, result, listed = asyncio.run(script())
    assert limit_deg == 25.0
    assert mark.recorded is True
    assert result.outcome == "completed"
    (hold,) = result.rows("hold")
    assert hold.measured_mean_deg is not None
    assert abs(hold.measured_mean_deg - 8.0) < NEAR_DEG
    assert seen == sorted(seen)
    assert seen[-1] == 4
    assert rec.stopped is not None
    assert rec.stopped.id == "client-async"
    session = listed.get("client-async")
    assert session is not None
    assert session.running is False
