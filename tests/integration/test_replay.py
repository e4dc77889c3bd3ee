"""Replay through the live pipeline: software in the loop, seeking, the served replay.

The session: ``tests.replay_sessions.record_em_session``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import httpx
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from backend.cli import build
from backend.records import CommandRecord, ControlRecord
from backend.replay.bench import ReplayBenchError, replay_bench
from backend.replay.player import ReplayLoop
from backend.replay.rerun import open_replay, rerun
from tests.conftest import serving
from tests.replay_sessions import GAINS_2, em_bench, record_em_session


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_em_session(tmp_path_factory.mktemp("replay"))


def controller_records(path: Path) -> list[dict[str, Any]]:
    with path.open("rb") as f:
        return [
            json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["controller"])
        ]


def test_the_session_carries_the_operators_commands(session: Path) -> None:
    with session.open("rb") as f:
        commands = [
            json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["commands"])
        ]
    assert [c["name"] for c in commands] == ["arm", "set_reference", "set_gains", "stop"]
    assert all(c["ok"] for c in commands)
    assert json.loads(commands[2]["args_json"]) == GAINS_2


def test_a_rerun_with_the_same_parameters_reproduces_every_command(
    session: Path, tmp_path: Path
) -> None:
    out = tmp_path / "rerun.mcap"
    report = rerun(session, out)
    cmp = report["comparison"]
    recorded = controller_records(session)
    assert report["ticks"] == len(recorded) > 2000
    assert cmp["reproduced"], cmp
    assert cmp["compared"] > 1500  # ticks with a command: the sine, after the arm
    assert cmp["max_command_diff_deg"] <= 1e-9
    assert cmp["max_tendon_diff_mm"] <= 1e-9
    assert report["refused_commands"] == []
    # the new session: what the pipeline computed, on the original's clock, with its commands
    again = controller_records(out)
    assert len(again) == len(recorded)
    assert [r["command_deg"] for r in again] == [r["command_deg"] for r in recorded]
    assert [r["host_time_s"] for r in again] == [r["host_time_s"] for r in recorded]
    with out.open("rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        names = {a.name for a in reader.iter_attachments()}
    assert meta["session"]["rerun_of"] == session.name
    assert any(n.startswith("bench/") for n in names)


def test_a_rerun_with_new_gains_commands_otherwise_on_the_same_data(
    session: Path, tmp_path: Path
) -> None:
    config = em_bench(tmp_path, gains={**GAINS_2, "kp": 0.8})
    out = tmp_path / "kp08.mcap"
    report = rerun(session, out, config)
    cmp = report["comparison"]
    assert not cmp["reproduced"]
    assert cmp["max_command_diff_deg"] > 0.01
    assert cmp["max_measured_diff_deg"] <= 1e-9  # the same sensor data, the same estimates
    again, recorded = controller_records(out), controller_records(session)
    assert len(again) == len(recorded)
    assert again[-1]["state"] == recorded[-1]["state"] == "armed"


def test_seek_shows_the_latest_of_each_topic_and_the_operators_state(
    session: Path, tmp_path: Path
) -> None:
    replay = open_replay(session, tmp_path)
    try:
        player, core = replay.player, replay.core
        t = player.start_s + 3.001  # between two ticks
        latest = replay.reader.latest_before(t, ["devices/motor_pos", "devices/em"])
        player.seek(t)
        assert player.position_s == pytest.approx(t)
        motor = core.bus.latest("devices/motor_pos")
        assert motor == latest["devices/motor_pos"]
        em = core.bus.latest("devices/em")
        assert em.host_time_s <= t
        assert t - em.host_time_s < 0.1
        # the commands up to 3 s: armed at 0.2 s, the sine at 0.7 s -> running on the sine
        assert core.controller.state.value == "running"
        assert core.controller.reference is not None
        assert core.controller.reference.waveform == "sine"
        assert player.refused == []
        # no twin behind a replay: the 3D view's needle is the measured one
        needle = core.snapshot(t)["needle"]
        assert needle["measured"] is True
        assert len(needle["points_mm"]) > 5
        # and it plays on from there, tick by tick at the recorded times
        nxt = player.next_tick()
        assert nxt is not None
        assert nxt.t_s > t
        player.apply(nxt)
        step = core.controller.last
        assert step is not None
        assert step.command_deg is not None
        assert math.isfinite(step.command_deg)
    finally:
        replay.close()


def test_a_headless_loop_plays_to_the_end_and_stops(session: Path, tmp_path: Path) -> None:
    replay = open_replay(session, tmp_path)
    try:
        loop = ReplayLoop(replay.player, rate=math.inf, headless=True)
        loop.run()
        assert loop.at_end
        assert replay.player.position_s == pytest.approx(replay.reader.end_s, abs=0.01)
        with pytest.raises(ValueError, match="rate"):
            loop.set_rate(0.01)
    finally:
        replay.close()


def test_a_session_without_its_bench_or_a_bad_config_is_refused_with_why(
    session: Path, tmp_path: Path
) -> None:
    bare = tmp_path / "bare.mcap"
    from backend.recording.writer import SessionRecorder

    rec = SessionRecorder(bare, {})
    rec.offer("commands", CommandRecord(seq=1, host_time_s=0.0, name="arm", args_json="{}",
                                        ok=True))  # fmt: skip
    rec.stop()
    with pytest.raises(ReplayBenchError, match="no bench file attached"):
        replay_bench(bare, tmp_path / "w1")
    odd = tmp_path / "odd.yaml"
    odd.write_text("name: x\ndevices:\n  - {name: a, kind: laser, backend: x}\n")
    with pytest.raises(ReplayBenchError, match=r"devices\[0\]\.kind 'laser'"):
        replay_bench(session, tmp_path / "w2", odd)
    with pytest.raises(ValueError, match="no 'controller' topic"):
        open_replay(bare, tmp_path / "w3", em_bench(tmp_path))


def test_the_cli_reruns_and_refuses_bad_arguments(session: Path, tmp_path: Path) -> None:
    cli = build()
    result = CliRunner().invoke(cli, ["replay", str(session), "--rerun", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["comparison"]["reproduced"] is True
    assert report["x_realtime"] > 1.0
    out = tmp_path / "x.mcap"
    out.write_bytes(b"")
    taken = CliRunner().invoke(cli, ["replay", str(session), "--rerun", "--out", str(out)])
    assert taken.exit_code == 2
    assert "exists already" in taken.output
    missing = CliRunner().invoke(cli, ["replay", str(tmp_path / "nope.mcap")])
    assert missing.exit_code == 2
    assert "no such file" in missing.output
    lone = CliRunner().invoke(cli, ["replay", str(session), "--out", str(tmp_path / "y.mcap")])
    assert lone.exit_code == 2
    assert "--rerun" in lone.output


def test_the_served_replay_plays_pauses_seeks_and_plots(session: Path, tmp_path: Path) -> None:
    with (
        serving(tmp_path, "replay", str(session), "--no-viz", "--loop") as served,
        served.client() as api,
    ):
        st = api.get("/api/replay").json()
        assert st["file"] == "trial.mcap"
        assert st["loop"] is True
        assert [e["label"] for e in st["events"]] == ["puncture", "target reached"]
        assert st["duration_s"] == pytest.approx(5.0, abs=0.01)
        r = api.post("/api/replay/pause")
        assert r.status_code == 200
        assert r.json()["playing"] is False
        r = api.post("/api/replay/seek", json={"event": "puncture"})
        assert r.status_code == 200, r.text
        assert api.post("/api/replay/seek", json={"event": "nothing"}).status_code == 404
        assert api.post("/api/replay/seek", json={"t_s": 99.0}).status_code == 422
        assert api.post("/api/replay/seek", json={}).status_code == 422
        pos = _wait_for(api, lambda s: abs(s["position_s"] - st["events"][0]["t_s"]) < 0.01)
        assert pos["playing"] is False
        ctl = api.get("/api/controller").json()
        assert ctl["state"] == "running"  # the operator's state at the puncture
        assert api.post("/api/replay/rate", json={"rate": 0.01}).status_code == 422
        assert api.post("/api/replay/rate", json={"rate": "max"}).json()["rate"] == "max"
        assert api.post("/api/replay/rate", json={"rate": 2}).json()["rate"] == 2.0
        api.post("/api/replay/play")
        _wait_for(api, lambda s: s["position_s"] > pos["position_s"] + 0.2)
        series = api.get(
            "/api/replay/series",
            params={"topic": "controller", "field": "command_deg", "bins": 50},
        ).json()
        assert series["full_rate"] is False
        assert 40 <= len(series["t_s"]) <= 50
        assert max(series["max"]) > 5.0
        assert min(series["min"]) < -5.0
        zoom = api.get(
            "/api/replay/series",
            params={"topic": "controller", "field": "command_deg", "start_s": 2.0,
                    "end_s": 2.1, "bins": 50},
        ).json()  # fmt: skip
        assert zoom["full_rate"] is True
        assert len(zoom["t_s"]) == 50  # 500 Hz for 0.1 s
        bad = api.get("/api/replay/series", params={"topic": "controller", "field": "nope"})
        assert bad.status_code == 422
        assert "no field" in bad.json()["detail"]


def test_a_live_bench_has_no_replay(served_bench: Any) -> None:
    r = httpx.get(f"{served_bench.url}/api/replay", timeout=10.0)
    assert r.status_code == 404
    assert "needlebench replay" in r.json()["detail"]


def _wait_for(api: httpx.Client, ok: Any, timeout_s: float = 15.0) -> dict[str, Any]:
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        st: dict[str, Any] = api.get("/api/replay").json()
        if ok(st):
            return st
        if time.monotonic() > deadline:
            pytest.fail(f"replay never got there: {st}")
        time.sleep(0.05)


def test_recorded_controller_records_decode(session: Path) -> None:
    from backend.recording.reader import SessionReader

    with SessionReader(session) as reader:
        rec = next(iter(reader.messages(topics=["controller"]))).sample
    assert isinstance(rec, ControlRecord)
