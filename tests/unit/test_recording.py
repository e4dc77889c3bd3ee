"""The session recorder and repair, read back with the `mcap` package itself."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from typer.testing import CliRunner

from backend.cli import build
from backend.recording import writer as writer_module
from backend.recording.repair import repair
from backend.recording.writer import Attachment, SessionRecorder
from backend.records import AngleEstimate
from hardware.samples import FbgSample, FrameSample, MotorSample, PoseSample, ToolPose


def _samples(n: int) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    image = np.zeros((48, 64), np.uint8)
    image[20:28, 30:38] = 255
    for k in range(n):
        t = 1.0 + k * 0.002
        out.append(("devices/motor_pos", MotorSample(seq=k, host_time_s=t, position=0.1 * k,
                                                     velocity=0.0, current_a=0.02)))  # fmt: skip
        if k % 2 == 0:
            pose = ToolPose("distal", (0.0, 1.0, 2.0), (1.0, 0.0, 0.0, 0.0), 0.1)
            out.append(("devices/em", PoseSample(seq=k // 2, host_time_s=t, device_time_s=t - 0.008,
                                                 tools=(pose,))))  # fmt: skip
        out.append(("devices/fbg", FbgSample.from_lists([[1550.0, 1551.0], [1552.5]], seq=k,
                                                        host_time_s=t)))  # fmt: skip
        if k % 10 == 0:
            out.append(("devices/ultrasound", FrameSample(seq=k // 10, host_time_s=t, image=image)))
        out.append(("estimates/em_angle", AngleEstimate(seq=k, host_time_s=t, source="em",
                                                        angle_deg=float(np.sin(k)))))  # fmt: skip
    return out


def test_a_session_reads_back_with_every_channel_schema_and_count(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    bench = b"name: test bench\n"
    rec = SessionRecorder(
        path,
        {"operator": "ana", "bench": "test", "software": "needlebench 0.1.0"},
        [Attachment("bench.yaml", "application/yaml", bench)],
    )
    samples = _samples(200)
    # a device that lost two samples: the gap is counted, what arrived is written
    samples.append(("devices/motor_pos", MotorSample(seq=202, host_time_s=9.0, position=0.0,
                                                     velocity=0.0, current_a=0.0)))  # fmt: skip
    for topic, s in samples:
        rec.offer(topic, s)
    summary = rec.stop(notes="first light")
    counts: dict[str, int] = {}
    for topic, _s in samples:
        counts[topic] = counts.get(topic, 0) + 1
    with path.open("rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
        assert info is not None
        by_topic = {c.topic: c for c in info.channels.values()}
        assert set(by_topic) == set(counts)
        stats = info.statistics
        assert stats is not None
        for topic, channel in by_topic.items():
            assert stats.channel_message_counts[channel.id] == counts[topic]
            assert summary["topics"][topic]["written"] == counts[topic]
            assert summary["topics"][topic]["offered"] == counts[topic]
            schema = info.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
        assert info.schemas[by_topic["devices/ultrasound"].schema_id].name == (
            "foxglove.CompressedImage"
        )
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata["session"]["operator"] == "ana"
        assert float(metadata["session_end"]["duration_s"]) >= 0
        assert metadata["session_end"]["notes"] == "first light"
        drops = json.loads(metadata["drops"]["devices/motor_pos"])
        assert drops["sequence_gaps"] == 2
        assert drops["backpressure"] == 0
        attachments = list(reader.iter_attachments())
        assert [(a.name, a.data) for a in attachments] == [("bench.yaml", bench)]
        # the messages: log time = host time, publish time = device time, sequence kept
        offset = float(metadata["session"]["clock_offset_s"])
        em = [(m.log_time, m.publish_time, m.sequence, json.loads(m.data))
              for _s, c, m in reader.iter_messages(topics=["devices/em"])]  # fmt: skip
        assert em[3][2] == 3
        assert em[3][0] == pytest.approx((1.012 + offset) * 1e9, abs=1e3)
        assert em[3][0] - em[3][1] == pytest.approx(0.008e9, abs=1e3)
        assert em[3][3]["tools"][0]["name"] == "distal"
        _s, _c, image = next(iter(reader.iter_messages(topics=["devices/ultrasound"])))
        assert json.loads(image.data)["format"] == "jpeg"


def test_a_writer_that_falls_behind_costs_counted_drops_never_a_wait(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    gate = threading.Event()
    real_send = SessionRecorder._send_batch

    def stuck(self: SessionRecorder, batch: list[Any]) -> bool:
        gate.wait(5.0)  # the pipe to the writer is full
        return real_send(self, batch)

    monkeypatch.setattr(SessionRecorder, "_send_batch", stuck)
    rec = SessionRecorder(tmp_path / "bp.mcap", {}, queue_size=10)
    samples = _samples(20)
    t0 = time.monotonic()
    for topic, s in samples:
        rec.offer(topic, s)  # the writer is stuck: the queue fills, the rest is counted
    assert time.monotonic() - t0 < 1.0  # never waited for the gate
    stats = rec.stats()
    dropped = sum(c["backpressure"] for c in stats.values())
    # 10 queued, at most 10 more in the sender's hands (the batch it took before it stuck)
    assert dropped >= len(samples) - 20
    gate.set()
    summary = rec.stop()
    written = sum(c["written"] for c in summary["topics"].values())
    assert written + dropped == len(samples)
    assert summary["problem"] is None


def test_a_sample_that_cannot_be_encoded_is_counted_and_the_rest_written(
    tmp_path: Path,
) -> None:
    rec = SessionRecorder(tmp_path / "bad.mcap", {})
    rec.offer("odd", object())  # not a record
    rec.offer("estimates/a", AngleEstimate(seq=0, host_time_s=1.0, source="a", angle_deg=1.0))
    summary = rec.stop()
    assert summary["topics"]["odd"]["errors"] == 1
    assert summary["topics"]["estimates/a"]["written"] == 1


def test_an_existing_session_is_never_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        SessionRecorder(path, {})
    assert path.read_bytes() == b"precious"


KILL_AFTER_WRITTEN = 2000  # messages the writer has reported written before the kill


def _record_until_killed(path: str, ready: Any, writer_pid: Any) -> None:
    writer_module.FLUSH_EVERY_S = 0.05
    rec = SessionRecorder(Path(path), {"operator": "kill test"}, chunk_bytes=16 * 1024)
    writer_pid.value = rec.writer_pid
    k = 0
    while True:
        for topic, s in _samples(50):
            rec.offer(topic, s)
        k += 1
        # the writer process starts in its own time (its imports take a second or more on a
        # loaded machine): the kill comes once it has written, not after so much offered
        if sum(c["written"] for c in rec.stats().values()) >= KILL_AFTER_WRITTEN:
            ready.set()
        time.sleep(0.005)


def _kill_while_recording(path: Path, also_the_writer: bool) -> None:
    """A process recording flat out, killed with SIGKILL (its writer process too: a power
    cut, or only the owner: a crash of the server)."""
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    writer_pid = ctx.Value("i", 0)
    proc = ctx.Process(target=_record_until_killed, args=(str(path), ready, writer_pid))
    proc.start()
    try:
        assert ready.wait(60.0)
        time.sleep(0.3)  # a few more flushes: the last chunk is what a kill may cost
    finally:
        if also_the_writer and writer_pid.value:
            os.kill(writer_pid.value, signal.SIGKILL)
        assert proc.pid is not None
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(10.0)


@pytest.mark.timeout(120)
def test_kill_9_then_repair_recovers_everything_up_to_the_last_chunk(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    _kill_while_recording(path, also_the_writer=True)
    size = path.stat().st_size
    assert size > 16 * 1024
    with path.open("rb") as f:
        try:  # unfinished: no footer, no summary section (the reader says so, one way or another)
            cut_summary = make_reader(f).get_summary()
        except McapError:
            cut_summary = None
        assert cut_summary is None
    out = tmp_path / "repaired.mcap"
    result = CliRunner().invoke(build(), ["recording", "repair", str(path), "--out", str(out),
                                          "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["messages"] >= KILL_AFTER_WRITTEN - 200  # at most the unflushed chunk lost
    with out.open("rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
        assert info is not None
        assert info.statistics is not None
        assert info.statistics.message_count == report["messages"]
        topics = {c.topic for c in info.channels.values()}
        assert {"devices/motor_pos", "devices/em", "devices/fbg"} <= topics
        seqs = [m.sequence for _s, _c, m in reader.iter_messages(topics=["devices/motor_pos"])]
        assert seqs == sorted(seqs)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata["session"]["operator"] == "kill test"
        assert metadata["repair"]["source"] == "killed.mcap"
    again = CliRunner().invoke(build(), ["recording", "repair", str(path), "--out", str(out)])
    assert again.exit_code == 2
    assert "exists" in again.output
    missing = CliRunner().invoke(build(), ["recording", "repair", str(tmp_path / "nope.mcap")])
    assert missing.exit_code == 2
    assert "no such file" in missing.output


@pytest.mark.timeout(120)
def test_when_its_owner_is_killed_the_writer_finishes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "orphan.mcap"
    _kill_while_recording(path, also_the_writer=False)
    deadline = time.monotonic() + 30.0
    summary = None
    while summary is None and time.monotonic() < deadline:
        with path.open("rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except McapError:
                time.sleep(0.1)  # the writer is still finishing
    assert summary is not None
    assert summary.statistics is not None
    assert summary.statistics.message_count >= KILL_AFTER_WRITTEN  # all it had, and more
    with path.open("rb") as f:
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert metadata["session_end"]["notes"] == writer_module.ORPHANED
    assert metadata["session"]["operator"] == "kill test"


def test_repair_of_a_complete_session_keeps_every_message(tmp_path: Path) -> None:
    path = tmp_path / "whole.mcap"
    rec = SessionRecorder(path, {"operator": "b"})
    for topic, s in _samples(30):
        rec.offer(topic, s)
    rec.stop()
    report = repair(path, tmp_path / "copy.mcap")
    assert report.stopped_by == "end of file"
    assert report.messages == len(_samples(30))
