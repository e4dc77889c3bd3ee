"""Recording the whole simulated bench (simulated clock): every sample of every topic, with the
counts the bus counted live, read back with the `mcap` package itself."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from backend.config import load_bench
from backend.core.bench import BenchCore, CommandError
from hardware.clock import SimClock
from tests.conftest import sim_clock_bench_file


@pytest.fixture
def core(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[BenchCore]:
    path = sim_clock_bench_file(tmp_path)
    data = yaml.safe_load(path.read_text())
    data["server"]["data_dir"] = str(tmp_path / "data")
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    c = BenchCore(load_bench(path), SimClock())
    c.connect()
    try:
        yield c
    finally:
        c.close()


def written(core: BenchCore, topic: str) -> int:
    status = core.snapshot(core.clock.now())["recording"]
    return int(status["topics"].get(topic, {}).get("written", 0)) if status else 0


def wait_until(condition: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_every_sample_of_the_bench_is_recorded(core: BenchCore, tmp_path: Path) -> None:
    core.run_for(0.5)
    before = {name: core.bus.topic(name).count for name in core.bus.names()}
    started = core.command("recording_start", {"name": "run-1", "operator": "ana"})
    assert started["path"].endswith("sessions/run-1.mcap")
    with pytest.raises(CommandError, match="already recording"):
        core.command("recording_start", {})
    core.command("set_reference", {"waveform": "sine", "amplitude_deg": 10, "period_s": 4})
    core.run_for(1.5)
    mark = core.command("event", {"label": "puncture", "note": "felt it"})
    assert mark["recorded"] is True
    with pytest.raises(CommandError, match="label"):
        core.command("event", {"label": " "})
    # the writer is a process of its own and starts in its own (wall-clock) time
    assert wait_until(lambda: written(core, "controller") > 0, 60.0), "nothing written"
    core.run_for(1.5)
    after = {name: core.bus.topic(name).count for name in core.bus.names()}
    summary = core.command("recording_stop", {"notes": "sine"})
    assert summary["finishing"] is True  # the file is completed off the loop's thread
    assert core.wait_recording_finished(10.0)
    assert core.command("recording_status", {}) == {"recording": None, "finishing": None}
    live = {n: after[n] - before.get(n, 0) for n in after if after[n] > before.get(n, 0)}
    assert {"controller", "devices/motor_pos", "devices/em", "estimates/em_fused"} <= set(live)
    path = Path(summary["path"])
    with path.open("rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
        assert info is not None
        assert info.statistics is not None
        counts = {
            info.channels[cid].topic: n for cid, n in info.statistics.channel_message_counts.items()
        }
        assert counts == live  # nothing dropped: the file has what the bus counted
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata["session"]["operator"] == "ana"
        assert metadata["session"]["bench"] == core.bench.file.name
        for topic, raw in metadata["drops"].items():
            d = json.loads(raw)
            assert d["backpressure"] == 0, topic
            assert d["errors"] == 0, topic
        names = [a.name for a in reader.iter_attachments()]
        assert any(n.startswith("bench/") for n in names)
        assert any(n.startswith("needle/") for n in names)
    with path.open("rb") as f:
        events = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(["events"])]
    assert [(e["label"], e["note"]) for e in events] == [("puncture", "felt it")]
    with pytest.raises(CommandError, match="no recording"):
        core.command("recording_stop", {})
    with pytest.raises(CommandError, match="exists already"):
        core.command("recording_start", {"name": "run-1"})
    with pytest.raises(CommandError, match="session name"):
        core.command("recording_start", {"name": "../escape"})
