"""Session export: a real recorded session out to CSV and Parquet, read back and compared with
the samples that went in; topic selection, unfinished and malformed files, the command."""

from __future__ import annotations

import csv
import json
import math
import sys
import tracemalloc
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from typer.testing import CliRunner

from backend.cli import build
from backend.recording import export as export_module
from backend.recording.export import ExportError, export_session, flatten, table_name
from backend.recording.repair import repair
from backend.recording.writer import SessionRecorder
from backend.records import AngleEstimate, ControlRecord, OperatorEvent
from hardware.samples import FbgSample, FrameSample, MotorSample, PoseSample, Quality, ToolPose

T0_S = 100.0  # the fake bench clock when the session starts
ABS_S = 2e-6  # times go through the epoch clock in ns and a start written to the microsecond
EVENT_TEXT = ('puncture, "capsule"', "target reached\nsecond line", "retract é 🎯")
FBG_ROWS = ([[1550.1, 1551.2, 1552.3], [1560.5]], [[1550.0], [1560.25, 1561.75]], [[], [1561.0]])


class FakeClock:
    def __init__(self, t_s: float) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


@dataclass
class Session:
    path: Path
    started_s: float
    samples: dict[str, list[Any]]


def _motor(k: int, t: float) -> MotorSample:
    return MotorSample(
        seq=k,
        host_time_s=t,
        device_time_s=t - 0.001 if k % 2 else None,
        position=0.1 * k + 1e-9,
        velocity=-0.25 * k,
        current_a=0.02,
        enabled=k > 3,
        fault_code=0x7500 if k == 7 else None,
        fault="comms" if k == 7 else None,
    )


def _pose(k: int, t: float) -> PoseSample:
    distal = ToolPose("distal", (1.0 + k, 2.0, -3.5), (1.0, 0.0, 0.0, 0.0), Quality.OK, 0.125)
    proximal = ToolPose("proximal", (0.0, 0.5 * k, 9.0), (0.0, 1.0, 0.0, 0.0), Quality.DEGRADED)
    tools = (distal,) if k == 3 else (distal, proximal)  # the proximal sensor left the volume
    return PoseSample(seq=k, host_time_s=t, device_time_s=t - 0.008, tools=tools)


def _control(k: int, t: float) -> ControlRecord:
    running = k >= 5
    return ControlRecord(
        seq=k,
        host_time_s=t,
        state="running" if running else "idle",
        reference_deg=10.0 if running else None,
        measured_deg=9.5 + 0.01 * k if running else None,
        error_deg=0.5 if running else None,
        command_deg=1.5 if running else None,
        p=0.5,
        i=0.0,
        d=0.01,
        tendon_cmd_mm=(0.1 * k, -0.1 * k) if running else None,
    )


def _frame_image(k: int) -> np.ndarray:
    image = np.zeros((48, 64), np.uint8)
    image[10 + k : 20 + k, 30:40] = 255
    return image


def _all_samples() -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k in range(300):  # 3 s of the motor at 100 Hz, the rest slower
        t = T0_S + 0.5 + k * 0.01
        out.append(("devices/motor_pos", _motor(k, t)))
        if k % 25 == 0:
            out.append(("devices/em", _pose(k // 25, t)))
            out.append(("estimates/em_angle", AngleEstimate(seq=k, host_time_s=t, source="em",
                                                            angle_deg=math.sin(k))))  # fmt: skip
        if k % 10 == 0:
            row = FBG_ROWS[(k // 10) % 3]
            out.append(("devices/fbg", FbgSample.from_lists(row, seq=k // 10, host_time_s=t)))
            out.append(("controller", _control(k // 10, t)))
        if k % 60 == 0:
            image = _frame_image(k // 60)
            out.append(("devices/ultrasound", FrameSample(seq=k // 60, host_time_s=t,
                                                          image=image)))  # fmt: skip
        if k in (40, 150, 299):
            text = EVENT_TEXT[(40, 150, 299).index(k)]
            out.append(("events", OperatorEvent(seq=k, host_time_s=t, label=text.split(",")[0],
                                                note=text)))  # fmt: skip
    return out


def _record(path: Path, samples: list[tuple[str, Any]], **kw: Any) -> Session:
    clock = FakeClock(T0_S)
    rec = SessionRecorder(path, {"operator": "export test"}, clock=clock, **kw)
    by_topic: dict[str, list[Any]] = {}
    for topic, s in samples:
        rec.offer(topic, s)
        by_topic.setdefault(topic, []).append(s)
    clock.t_s = T0_S + 4.0
    rec.stop()
    return Session(path, rec.started_s, by_topic)


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    # small chunks: a file cut in half still holds some whole ones
    path = tmp_path_factory.mktemp("session") / "trial.mcap"
    return _record(path, _all_samples(), chunk_bytes=8 * 1024)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _num(cell: str) -> float | None:
    return None if cell == "" else float(cell)


# -- the tables --------------------------------------------------------------------------------
def test_csv_tables_hold_the_recorded_values(session: Session, tmp_path: Path) -> None:
    out = tmp_path / "csv"
    report = export_session(session.path, out, "csv")
    assert report.bad_messages == 0
    assert report.unreadable == ()
    assert report.time_origin.startswith("session metadata")
    by_topic = {t.topic: t for t in report.topics}
    assert set(by_topic) == set(session.samples)
    for topic, samples in session.samples.items():
        assert by_topic[topic].rows == len(samples)
        assert Path(by_topic[topic].output) == out / f"{table_name(topic)}.csv"

    motors = _rows(out / "devices__motor_pos.csv")
    assert list(motors[0])[:3] == ["log_time_s", "publish_time_s", "sequence"]
    for row, s in zip(motors, session.samples["devices/motor_pos"], strict=True):
        assert float(row["log_time_s"]) == pytest.approx(s.host_time_s - session.started_s,
                                                         abs=ABS_S)  # fmt: skip
        device = s.device_time_s if s.device_time_s is not None else s.host_time_s
        assert float(row["publish_time_s"]) == pytest.approx(device - session.started_s,
                                                             abs=ABS_S)  # fmt: skip
        assert int(row["sequence"]) == s.seq
        assert float(row["position"]) == s.position  # exactly: floats written to round-trip
        assert float(row["velocity"]) == s.velocity
        assert row["enabled"] == ("true" if s.enabled else "false")
        assert _num(row["fault_code"]) == s.fault_code
        assert row["fault"] == (s.fault or "")
        assert _num(row["device_time_s"]) == s.device_time_s

    poses = _rows(out / "devices__em.csv")
    columns = list(poses[0])
    assert "tools.distal.position_mm.0" in columns
    assert "tools.proximal.quaternion_wxyz.3" in columns
    assert not any(c.endswith(".name") for c in columns)  # the name is the column's
    for row, s in zip(poses, session.samples["devices/em"], strict=True):
        for tool_name in ("distal", "proximal"):
            tool = s.tool(tool_name)
            for i in range(3):
                cell = row[f"tools.{tool_name}.position_mm.{i}"]
                assert _num(cell) == (tool.position_mm[i] if tool else None)
            assert row[f"tools.{tool_name}.quality"] == (tool.quality.value if tool else "")
            rms = row[f"tools.{tool_name}.rms_error_mm"]
            assert _num(rms) == (tool.rms_error_mm if tool else None)


def test_ragged_fbg_channels_fill_up_to_the_widest_row(session: Session, tmp_path: Path) -> None:
    export_session(session.path, tmp_path, "csv", topics=["devices/fbg"])
    rows = _rows(tmp_path / "devices__fbg.csv")
    peaks = [c for c in rows[0] if c.startswith("wavelengths_nm.")]
    assert peaks == ["wavelengths_nm.0.0", "wavelengths_nm.0.1", "wavelengths_nm.0.2",
                     "wavelengths_nm.1.0", "wavelengths_nm.1.1"]  # fmt: skip
    for row, s in zip(rows, session.samples["devices/fbg"], strict=True):
        for ch, width in ((0, 3), (1, 2)):
            have = list(s.wavelengths_nm[ch])
            assert [_num(row[f"wavelengths_nm.{ch}.{i}"]) for i in range(width)] == [
                *have,
                *([None] * (width - len(have))),
            ]


def test_none_fields_and_text_survive(session: Session, tmp_path: Path) -> None:
    export_session(session.path, tmp_path, "csv", topics=["controller", "events"])
    rows = _rows(tmp_path / "controller.csv")
    columns = list(rows[0])
    # None in some rows, a pair in others: the pair's columns only; always None: its own column
    assert "tendon_cmd_mm" not in columns
    assert {"tendon_cmd_mm.0", "tendon_cmd_mm.1", "tendon_force_n"} <= set(columns)
    for row, s in zip(rows, session.samples["controller"], strict=True):
        assert _num(row["reference_deg"]) == s.reference_deg
        assert _num(row["measured_deg"]) == s.measured_deg
        cmd = s.tendon_cmd_mm or (None, None)
        assert (_num(row["tendon_cmd_mm.0"]), _num(row["tendon_cmd_mm.1"])) == cmd
        assert row["tendon_force_n"] == ""
        assert row["state"] == s.state
    events = _rows(tmp_path / "events.csv")
    assert [(r["label"], r["note"]) for r in events] == [
        (s.label, s.note) for s in session.samples["events"]
    ]


def test_frames_are_an_index_and_on_request_images(session: Session, tmp_path: Path) -> None:
    report = export_session(session.path, tmp_path, "csv", topics=["devices/ultrasound"],
                            images=True)  # fmt: skip
    (topic,) = report.topics
    assert topic.kind == "frames"
    rows = _rows(tmp_path / "devices__ultrasound.csv")
    frames = session.samples["devices/ultrasound"]
    assert list(rows[0]) == ["log_time_s", "publish_time_s", "sequence", "format", "bytes",
                             "file"]  # fmt: skip
    assert len(rows) == len(frames) == topic.rows
    for k, (row, s) in enumerate(zip(rows, frames, strict=True)):
        assert int(row["sequence"]) == s.seq
        assert row["format"] == "jpeg"
        jpeg = (tmp_path / row["file"]).read_bytes()
        assert int(row["bytes"]) == len(jpeg)
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert image is not None
        assert image.shape == s.image.shape
        # JPEG is lossy: the bright block is where it was
        assert np.abs(image.astype(int) - _frame_image(k).astype(int)).mean() < 8


def test_parquet_tables_are_typed_and_equal_the_samples(
    session: Session, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(export_module, "ROW_GROUP_ROWS", 64)
    report = export_session(session.path, tmp_path, "parquet", topics=["devices/*", "controller"])
    assert {t.topic for t in report.topics} == {
        "devices/motor_pos", "devices/em", "devices/fbg", "devices/ultrasound", "controller"
    }  # fmt: skip
    motor_file = pq.ParquetFile(tmp_path / "devices__motor_pos.parquet")
    assert motor_file.metadata.num_row_groups == math.ceil(300 / 64)  # streamed, not one block
    motors = motor_file.read()
    schema = motors.schema
    assert str(schema.field("position").type) == "double"
    assert str(schema.field("seq").type) == "int64"
    assert str(schema.field("enabled").type) == "bool"
    assert str(schema.field("state").type) == "string"
    for row, s in zip(motors.to_pylist(), session.samples["devices/motor_pos"], strict=True):
        assert row["log_time_s"] == pytest.approx(s.host_time_s - session.started_s, abs=ABS_S)
        assert row["sequence"] == s.seq
        assert (row["position"], row["velocity"], row["enabled"]) == (
            s.position,
            s.velocity,
            s.enabled,
        )
        assert (row["fault_code"], row["fault"], row["device_time_s"]) == (
            s.fault_code,
            s.fault,
            s.device_time_s,
        )
    poses = pq.read_table(tmp_path / "devices__em.parquet").to_pylist()
    for row, s in zip(poses, session.samples["devices/em"], strict=True):
        proximal = s.tool("proximal")
        assert row["tools.distal.position_mm.0"] == s.tools[0].position_mm[0]
        assert row["tools.proximal.position_mm.1"] == (
            proximal.position_mm[1] if proximal else None
        )
    fbg = pq.read_table(tmp_path / "devices__fbg.parquet").to_pylist()
    for row, s in zip(fbg, session.samples["devices/fbg"], strict=True):
        assert [row[f"wavelengths_nm.0.{i}"] for i in range(3)] == [
            *s.wavelengths_nm[0].tolist(),
            *([None] * (3 - len(s.wavelengths_nm[0]))),
        ]
    control = pq.read_table(tmp_path / "controller.parquet")
    assert str(control.schema.field("tendon_force_n").type) == "null"
    assert control.column("reference_deg").to_pylist() == [
        s.reference_deg for s in session.samples["controller"]
    ]
    frames = pq.read_table(tmp_path / "devices__ultrasound.parquet")
    assert frames.column("format").to_pylist() == ["jpeg"] * len(
        session.samples["devices/ultrasound"]
    )
    assert min(frames.column("bytes").to_pylist()) > 0


def test_flatten_keys_by_name_only_when_every_name_is_distinct() -> None:
    named = flatten({"tools": [{"name": "a", "x": 1}, {"name": "b", "x": 2}]})
    assert named == [("tools.a.x", 1), ("tools.b.x", 2)]
    twice = flatten({"tools": [{"name": "a", "x": 1}, {"name": "a", "x": 2}]})
    assert [n for n, _v in twice] == ["tools.0.name", "tools.0.x", "tools.1.name", "tools.1.x"]
    assert flatten({"a": {}, "b": [], "c": [[1], []], "d": None}) == [
        ("a", None),
        ("b", None),
        ("c.0.0", 1),
        ("c.1", None),
        ("d", None),
    ]


# -- choosing topics ---------------------------------------------------------------------------
def test_topics_by_name_and_glob_and_unknown_ones_listed(session: Session, tmp_path: Path) -> None:
    report = export_session(session.path, tmp_path / "a", "csv", topics=["devices/*", "events"])
    assert sorted(t.topic for t in report.topics) == sorted(
        [t for t in session.samples if t.startswith("devices/")] + ["events"]
    )
    assert not (tmp_path / "a" / "controller.csv").exists()
    with pytest.raises(ExportError) as err:
        export_session(session.path, tmp_path / "b", "csv", topics=["devices/em", "devices/gps"])
    message = str(err.value)
    assert "'devices/gps'" in message
    for topic in session.samples:
        assert topic in message  # what the file has
    assert not (tmp_path / "b").exists()


def test_an_earlier_export_is_not_overwritten_unless_asked(
    session: Session, tmp_path: Path
) -> None:
    export_session(session.path, tmp_path, "csv", topics=["events"])
    with pytest.raises(ExportError, match="exists"):
        export_session(session.path, tmp_path, "csv", topics=["events"])
    again = export_session(session.path, tmp_path, "csv", topics=["events"], overwrite=True)
    assert again.topics[0].rows == len(session.samples["events"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["events.csv"]  # no .partial left


# -- files that are not whole ------------------------------------------------------------------
def test_an_unfinished_session_asks_for_repair(session: Session, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = session.path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ExportError, match="needlebench recording repair"):
        export_session(cut, tmp_path / "out", "csv")
    repaired = tmp_path / "cut.repaired.mcap"
    repair(cut, repaired)
    report = export_session(repaired, tmp_path / "out", "csv", topics=["devices/motor_pos"])
    assert 0 < report.topics[0].rows < 300
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    with pytest.raises(ExportError, match="not an MCAP file"):
        export_session(not_mcap, tmp_path / "out2", "csv")


def _malformed_file(path: Path) -> None:
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="needlebench", library="test")
        w.add_metadata("session", {"start_time_epoch_s": "1000.000000"})
        schema = w.register_schema("needlebench.MotorSample", "jsonschema", b'{"type":"object"}')
        motor = w.register_channel("devices/m", "json", schema)
        image_schema = w.register_schema("foxglove.CompressedImage", "jsonschema", b"{}")
        frames = w.register_channel("devices/us", "json", image_schema)
        bodies = [
            b'{"seq":0,"position":1.5}',
            b'{"seq":1,"position":',  # cut short
            b"[1,2,3]",  # not an object
            b'{"seq":3,"deep":' + b"[" * 40 + b"]" * 40 + b"}",  # absurdly nested
            b'{"seq":4,"position":2.5}',
            b'{"seq":5,"position":3.5,"label":"x\\ud800y"}',  # a lone surrogate: no character
        ]
        for k, body in enumerate(bodies):
            t_ns = 1_000_000_000_000 + k * 10_000_000
            w.add_message(motor, log_time=t_ns, data=body, publish_time=t_ns, sequence=k)
        images = [b'{"format":"jpeg","data":"/9j/4AAQ"}', b'{"format":"jpeg","data":"*not*"}']
        for k, body in enumerate(images):
            t_ns = 1_000_500_000_000 + k
            w.add_message(frames, log_time=t_ns, data=body, publish_time=t_ns, sequence=k)
        w.finish()


def test_malformed_messages_are_counted_listed_and_skipped(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    _malformed_file(path)
    for fmt in ("csv", "parquet"):
        report = export_session(path, tmp_path / fmt, fmt)
        by_topic = {t.topic: t for t in report.topics}
        assert (by_topic["devices/m"].rows, by_topic["devices/m"].bad_messages) == (3, 3)
        assert (by_topic["devices/us"].rows, by_topic["devices/us"].bad_messages) == (1, 1)
        why = {(b.topic, b.sequence): b.why for b in report.bad}
        assert set(why) == {("devices/m", 1), ("devices/m", 2), ("devices/m", 3), ("devices/us", 1)}
        assert "not JSON" in why[("devices/m", 1)]
        assert "not an object" in why[("devices/m", 2)]
        assert "nested deeper" in why[("devices/m", 3)]
        assert "base64" in why[("devices/us", 1)]
        assert report.bad[0].log_time_s == pytest.approx(0.01)
    rows = _rows(tmp_path / "csv" / "devices__m.csv")
    assert [(r["sequence"], r["position"]) for r in rows] == [("0", "1.5"), ("4", "2.5"),
                                                              ("5", "3.5")]  # fmt: skip
    assert "deep" not in rows[0]  # a bad message adds no columns
    assert float(rows[1]["log_time_s"]) == pytest.approx(0.04)
    assert rows[2]["label"] == "x\\ud800y"  # spelled out, never a crash
    table = pq.read_table(tmp_path / "parquet" / "devices__m.parquet")
    assert table.column("label").to_pylist() == [None, None, "x\\ud800y"]
    assert table.column("position").to_pylist() == [1.5, 2.5, 3.5]


def test_a_corrupt_chunk_is_reported_and_the_rest_exported(tmp_path: Path) -> None:
    samples = [(t, s) for t, s in _all_samples() if t == "devices/motor_pos"]
    path = _record(tmp_path / "s.mcap", samples, chunk_bytes=2048).path
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    data = bytearray(path.read_bytes())
    victim = chunks[1]
    middle = victim.chunk_start_offset + victim.chunk_length // 2
    data[middle : middle + 16] = bytes(16)  # a bad sector in the second chunk
    path.write_bytes(bytes(data))
    report = export_session(path, tmp_path / "out", "csv")
    assert len(report.unreadable) == 1
    assert f"byte {victim.chunk_start_offset}" in report.unreadable[0]
    rows = _rows(tmp_path / "out" / "devices__motor_pos.csv")
    assert 0 < len(rows) < len(samples)
    seqs = [int(r["sequence"]) for r in rows]
    assert seqs == sorted(seqs)
    assert seqs[-1] == len(samples) - 1  # the chunks after the bad one are there


def test_parquet_without_pyarrow_says_how_to_get_it(
    session: Session, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)  # import now fails
    with pytest.raises(ExportError, match="pip install pyarrow"):
        export_session(session.path, tmp_path / "p", "parquet")
    report = export_session(session.path, tmp_path / "c", "csv", topics=["events"])
    assert report.topics[0].rows == 3


# -- memory ------------------------------------------------------------------------------------
def _peak_bytes(path: Path, out: Path, fmt: str) -> int:
    tracemalloc.start()
    try:
        export_session(path, out, fmt)  # type: ignore[arg-type]
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _motor_samples(n: int) -> Iterator[tuple[str, MotorSample]]:
    for k in range(n):
        yield "devices/motor_pos", _motor(k, T0_S + 0.5 + k * 0.001)


@pytest.fixture(scope="module")
def short_and_long(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("lengths")
    short = _record(folder / "short.mcap", list(_motor_samples(2_000))).path
    long = _record(folder / "long.mcap", list(_motor_samples(8_000))).path
    return short, long


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_memory_does_not_grow_with_the_session(
    fmt: str,
    short_and_long: tuple[Path, Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(export_module, "ROW_GROUP_ROWS", 500)
    short, long = short_and_long
    peak_short = _peak_bytes(short, tmp_path / "s", fmt)
    peak_long = _peak_bytes(long, tmp_path / "l", fmt)  # four times the rows
    assert peak_long < 1.5 * peak_short + 256 * 1024, (peak_short, peak_long)


# -- the command -------------------------------------------------------------------------------
def test_the_command_exports_and_fails_with_one_line(session: Session, tmp_path: Path) -> None:
    source = tmp_path / "trial.mcap"
    source.write_bytes(session.path.read_bytes())
    runner = CliRunner()
    ok = runner.invoke(build(), ["recording", "export", str(source), "--topics", "devices/em,events",
                                 "--topics", "controller", "--json"])  # fmt: skip
    assert ok.exit_code == 0, ok.output
    report = json.loads(ok.output)
    assert sorted(t["topic"] for t in report["topics"]) == ["controller", "devices/em", "events"]
    assert report["out_dir"] == str(tmp_path / "trial-export")  # next to the file
    assert (tmp_path / "trial-export" / "devices__em.csv").is_file()
    parquet = runner.invoke(build(), ["recording", "export", str(source), "--format", "parquet",
                                      "--topics", "devices/ultrasound", "--images", "--out",
                                      str(tmp_path / "pq")])  # fmt: skip
    assert parquet.exit_code == 0, parquet.output
    assert len(list((tmp_path / "pq" / "devices__ultrasound").glob("*.jpg"))) == 5
    assert "devices/ultrasound" in parquet.output  # the person's report names the topic

    def fails(args: list[str], words: str) -> None:
        result = runner.invoke(build(), ["recording", "export", *args])
        assert result.exit_code == 2, result.output
        assert words in result.output
        assert "Traceback" not in result.output
        assert len(result.output.strip().splitlines()) == 1

    fails([str(source), "--topics", "nope/*"], "it has: controller, devices/em")
    fails([str(source), "--topics", "events"], "exists")  # the first export wrote it
    fails([str(tmp_path / "missing.mcap")], "no such file")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(source.read_bytes()[:5000])
    fails([str(cut)], f"needlebench recording repair {cut}")
    again = runner.invoke(build(), ["recording", "export", str(source), "--topics", "events",
                                    "--overwrite"])  # fmt: skip
    assert again.exit_code == 0, again.output
