"""The session reader against sessions the recorder wrote: every sample kind back as it went
in, in file order; windows, seeks, the latest sample of each topic, timeline series; and the
files it must refuse, clearly."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.records import Message
from mcap.writer import CompressionType, Writer

from backend.recording import reader as reader_module
from backend.recording.reader import (
    SessionReader,
    SessionReadError,
    UnfinishedSessionError,
)
from backend.recording.repair import repair
from backend.recording.writer import Attachment, SessionRecorder
from backend.records import AngleEstimate, ControlRecord, OperatorEvent, ShapeEstimate
from hardware.samples import FbgSample, FrameSample, MotorSample, PoseSample, Quality, ToolPose

T0_S = 100.0  # the fake bench clock when recording starts
TICK_S = 0.01
TICKS = 400  # 4 s of session
EM_STOPS_S = T0_S + 2.5  # the EM tracker stops early (unplugged)
CHUNK_BYTES = 8 * 1024  # small chunks: many of them in a few seconds


class FakeClock:
    def __init__(self, t_s: float) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def _image(k: int, colour: bool) -> np.ndarray:
    yy, xx = np.mgrid[0:24, 0:32]
    grey = (xx * 4 + yy * 2 + k % 50).astype(np.uint8)  # smooth: JPEG keeps it closely
    if not colour:
        return grey
    return np.stack([grey, grey[::-1] // 2 + 60, np.full_like(grey, 128)], axis=-1)


def _tick_samples(k: int) -> Iterator[tuple[str, Any]]:
    """One tick's samples in the order the core publishes them: motors, then what the streams
    received since the last tick (earlier host times: file order is not log-time order), then
    estimates and the controller."""
    t = T0_S + k * TICK_S
    for name, sign in (("devices/tendon_pos", 1.0), ("devices/tendon_neg", -1.0)):
        yield name, MotorSample(
            seq=k, host_time_s=t, position=sign * math.sin(0.05 * k), velocity=0.3 * sign,
            current_a=0.02 + 1e-4 * (k % 7), state="operation_enabled", mode="csp",
            enabled=True, homing="homed",
            fault="overcurrent" if k == 123 else None, fault_code=0x2310 if k == 123 else None,
        )  # fmt: skip
    for j in range(2):
        th = t - 0.007 + 0.005 * j
        peaks = [[1540.0 + 10 * c + 3 * p + 1e-3 * math.sin(k + c) for p in range(3)]
                 for c in range(3)]  # fmt: skip
        if k == 57 and j == 1:
            peaks[1][2] = math.nan  # a lost peak: non-finite, written as null
        yield (
            "devices/fbg",
            FbgSample.from_lists(peaks, seq=2 * k + j, host_time_s=th, device_time_s=th - 0.0002),
        )
    if k % 2 == 0 and t < EM_STOPS_S:
        th = t - 0.003
        tools = (
            ToolPose("distal", (1.0, 2.0 + 0.01 * k, 3.0), (1.0, 0.0, 0.0, 0.0), Quality.OK, 0.1),
            ToolPose("proximal", (0.5, 1.5, 2.5 + 0.02 * k), (0.0, 1.0, 0.0, 0.0),
                     Quality.DEGRADED if k % 10 == 0 else Quality.OK, None),
        )  # fmt: skip
        yield (
            "devices/em",
            PoseSample(seq=k // 2, host_time_s=th, device_time_s=th - 0.008, tools=tools),
        )
        yield (
            "estimates/em",
            AngleEstimate(
                seq=k // 2, host_time_s=th, source="em", angle_deg=10.0 * math.sin(0.05 * k)
            ),
        )
    if k % 20 == 0:
        yield "devices/ultrasound", FrameSample(
            seq=k // 20, host_time_s=t - 0.001, image=_image(k, colour=k % 40 == 0),
            device_time_s=None if k % 40 == 0 else t - 0.02,
        )  # fmt: skip
    if k % 50 == 0:
        yield "shapes/fbg", ShapeEstimate(
            seq=k // 50, host_time_s=t, source="fbg", model="single", insertion_depth_mm=90.0,
            omega_init_per_mm=(0.001, 0.0, 0.0), kappa_c_per_mm=(0.002,),
            tip_mm=(1.0, 2.0, 90.0), tip_bend_deg=3.5,
            points_mm=((0.0, 0.0, 0.0), (0.1, 0.2, 45.0)) if k % 100 == 0 else None,
            markers_mm=None, residual_per_m=((0.01, 0.02), (0.03, 0.04)), solve_ms=4.2,
        )  # fmt: skip
    if k in (50, 210, 390):
        yield "events", OperatorEvent(seq=k, host_time_s=t, label=f"mark {k}", note="n")
    running = k >= 10
    yield "controller", ControlRecord(
        seq=k, host_time_s=t, state="running" if running else "idle",
        reference_deg=10.0 if running else None, measured_deg=9.5 + 0.01 * (k % 13),
        error_deg=0.5 if running else None, command_deg=10.2 if running else None,
        p=math.nan if k == 77 else 0.1 * (k % 5), i=0.2, d=-0.01 * k,
        tendon_cmd_mm=(0.1 * k, -0.1 * k) if running else None,
    )  # fmt: skip


@dataclass
class Recorded:
    path: Path
    samples: list[tuple[str, Any]]  # in the order offered (the bus's order)
    summary: dict[str, Any]
    epoch_offset_s: float


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    path = tmp_path_factory.mktemp("reader") / "session.mcap"
    clock = FakeClock(T0_S)
    rec = SessionRecorder(
        path,
        {"operator": "ana", "bench": "test"},
        [Attachment("bench/test.yaml", "application/yaml", b"name: test\n")],
        clock=clock,
        chunk_bytes=CHUNK_BYTES,
    )
    samples = [s for k in range(TICKS) for s in _tick_samples(k)]
    for topic, sample in samples:
        rec.offer(topic, sample)
    clock.t_s = T0_S + TICKS * TICK_S
    summary = rec.stop(notes="done")
    assert summary["problem"] is None
    return Recorded(path, samples, summary, rec.epoch_offset_s)


@pytest.fixture
def reader(recorded: Recorded) -> Iterator[SessionReader]:
    with SessionReader(recorded.path) as r:
        yield r


def _same(a: Any, b: Any) -> bool:
    """Equal as records (arrays by value, NaN equal to NaN; frames approximately: JPEG)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, FbgSample):
        return (a.seq, a.host_time_s, a.device_time_s, a.quality) == (
            b.seq, b.host_time_s, b.device_time_s, b.quality,
        ) and len(a.wavelengths_nm) == len(b.wavelengths_nm) and all(
            np.array_equal(x, y, equal_nan=True) and not y.flags.writeable
            for x, y in zip(a.wavelengths_nm, b.wavelengths_nm, strict=True)
        )  # fmt: skip
    if isinstance(a, FrameSample):
        return (
            a.seq == b.seq
            and a.host_time_s == pytest.approx(b.host_time_s, abs=1e-6)
            and (a.device_time_s is None) == (b.device_time_s is None)
            and (a.device_time_s is None or abs(a.device_time_s - b.device_time_s) < 1e-6)
            and a.image.shape == b.image.shape
            and float(np.mean(np.abs(a.image.astype(int) - b.image.astype(int)))) < 3.0
        )
    if isinstance(a, ControlRecord) and math.isnan(a.p):  # NaN != NaN: the rest, then p
        return _fields(a, "p") == _fields(b, "p") and math.isnan(b.p)
    return bool(a == b)


def _fields(r: Any, but: str) -> dict[str, Any]:
    return {name: getattr(r, name) for name in r.__dataclass_fields__ if name != but}


def _assert_same_sequence(got: list[tuple[str, Any]], want: list[tuple[str, Any]]) -> None:
    assert [t for t, _s in got] == [t for t, _s in want]
    for k, ((topic, g), (_t, w)) in enumerate(zip(got, want, strict=True)):
        assert _same(w, g), f"message {k} of {topic}: {g!r} != {w!r}"


# -- round trip ---------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ["fast", "generic"])
def test_every_sample_kind_reads_back_as_it_went_in_and_in_file_order(
    recorded: Recorded, path: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    if path == "generic":  # the builder from the type hints alone, without msgspec's decoder
        monkeypatch.setattr(reader_module, "fast_decoder", lambda cls: None)
    with SessionReader(recorded.path) as r:
        messages = list(r.messages())
    got = [(m.topic, m.sample) for m in messages]
    _assert_same_sequence(got, recorded.samples)
    times = [m.log_time_s for m in messages]
    assert times == pytest.approx([s.host_time_s for _t, s in recorded.samples], abs=1e-6)
    # file order is not log-time order: the streams' samples arrive before the tick's motors
    assert any(b < a for a, b in itertools.pairwise(times))
    kinds = {type(s) for _t, s in got}
    assert kinds == {MotorSample, FbgSample, PoseSample, AngleEstimate, FrameSample,
                     ShapeEstimate, OperatorEvent, ControlRecord}  # fmt: skip
    frames = [s for t, s in got if t == "devices/ultrasound"]
    assert {f.image.ndim for f in frames} == {2, 3}  # grey stays grey
    assert all(not f.image.flags.writeable for f in frames)
    nan_peak = next(s for t, s in got if t == "devices/fbg" and s.seq == 2 * 57 + 1)
    assert math.isnan(nan_peak.wavelengths_nm[1][2])
    control = next(s for t, s in got if t == "controller" and s.seq == 77)
    assert math.isnan(control.p)
    em = next(s for t, s in got if t == "devices/em")
    assert isinstance(em.tools, tuple)
    assert isinstance(em.tools[0].position_mm, tuple)
    assert em.tools[0].quality is Quality.OK


def test_what_the_file_says_about_itself(recorded: Recorded, reader: SessionReader) -> None:
    counts: dict[str, int] = {}
    for topic, _s in recorded.samples:
        counts[topic] = counts.get(topic, 0) + 1
    assert {t: i.message_count for t, i in reader.topics.items()} == counts
    assert {t: c["written"] for t, c in recorded.summary["topics"].items()} == counts
    assert reader.topics["devices/ultrasound"].schema_name == "foxglove.CompressedImage"
    assert reader.topics["devices/em"].schema_name == "needlebench.PoseSample"
    assert reader.clock_offset_s == pytest.approx(recorded.epoch_offset_s, abs=1e-6)
    assert reader.start_s == pytest.approx(T0_S, abs=1e-5)
    assert reader.end_s == pytest.approx(T0_S + TICKS * TICK_S, abs=1e-5)
    assert reader.start_epoch_s == pytest.approx(T0_S + recorded.epoch_offset_s, abs=1e-5)
    assert reader.end_epoch_s - reader.start_epoch_s == pytest.approx(reader.duration_s)
    assert reader.metadata["session"]["operator"] == "ana"
    assert reader.metadata["session_end"]["notes"] == "done"
    assert [(round(e.t_s, 6), e.label, e.note) for e in reader.events] == [
        (round(T0_S + k * TICK_S, 6), f"mark {k}", "n") for k in (50, 210, 390)
    ]
    assert reader.chunk_count > 20


# -- windows and seeks ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("start_s", "end_s", "topics"),
    [
        (T0_S + 1.234, T0_S + 2.0, None),
        (T0_S + 3.5, None, ["devices/fbg", "controller"]),
        (None, T0_S + 0.5, ["devices/em"]),
        (T0_S + 1.0, T0_S + 1.0, None),  # empty
        (T0_S + 2.0, T0_S + 3.0, ["devices/em", "nope"]),  # the EM stopped at 2.5 s
    ],
)
def test_a_window_is_every_message_logged_in_it_in_file_order(
    recorded: Recorded,
    reader: SessionReader,
    start_s: float | None,
    end_s: float | None,
    topics: list[str] | None,
) -> None:
    lo = -math.inf if start_s is None else start_s
    hi = math.inf if end_s is None else end_s
    # log time = host time; a sample exactly at a bound is in at the start, out at the end
    want = [
        (t, s)
        for t, s in recorded.samples
        if (topics is None or t in topics) and lo - 1e-7 <= s.host_time_s < hi - 1e-7
    ]
    got = [(m.topic, m.sample) for m in reader.messages(start_s, end_s, topics)]
    _assert_same_sequence(got, want)


def test_starting_late_reads_about_one_chunk_not_the_session(reader: SessionReader) -> None:
    before = reader.chunks_read
    first = next(iter(reader.messages(start_s=T0_S + 3.21)))
    assert first.log_time_s >= T0_S + 3.21 - 1e-6
    assert reader.chunks_read - before <= 2
    assert reader.chunk_count > 20


def _latest(recorded: Recorded, t_s: float, lookback_s: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for topic, s in recorded.samples:
        if t_s - lookback_s - 1e-7 <= s.host_time_s <= t_s + 1e-7:
            held = out.get(topic)
            if held is None or s.host_time_s >= held.host_time_s:
                out[topic] = s
    return out


@pytest.mark.parametrize(
    "t_s",
    [T0_S - 1.0, T0_S + 0.0, T0_S + 0.5, T0_S + 1.23, T0_S + 2.0 + 0.005, T0_S + 3.9, T0_S + 9.0],
)
def test_latest_before_is_the_latest_sample_of_each_topic(
    recorded: Recorded, reader: SessionReader, t_s: float
) -> None:
    got = reader.latest_before(t_s)
    want = _latest(recorded, t_s, reader_module.LOOKBACK_S)
    assert set(got) == set(want)
    for topic, sample in want.items():
        assert _same(sample, got[topic]), topic
    exact = reader.latest_before(T0_S + 1.5, ["controller"])  # a sample exactly at t: it
    assert exact["controller"].host_time_s == T0_S + 1.5


def test_a_topic_that_stopped_is_found_within_the_look_back_and_absent_beyond(
    recorded: Recorded, reader: SessionReader
) -> None:
    last_em = [s for t, s in recorded.samples if t == "devices/em"][-1]
    before = reader.chunks_read
    got = reader.latest_before(T0_S + 3.9)
    assert got["devices/em"] == last_em
    # the chunks after the EM stopped hold none of it: their indexes say so, unread
    assert reader.chunks_read - before <= 6
    short = reader.latest_before(T0_S + 3.9, lookback_s=0.5)
    assert "devices/em" not in short
    assert "estimates/em" not in short
    assert {"controller", "devices/fbg", "devices/tendon_pos"} <= set(short)
    assert reader.latest_before(T0_S + 3.9, ["devices/em", "nope"]) == {"devices/em": last_em}


# -- series ---------------------------------------------------------------------------------------


def _numpy_bins(
    t: np.ndarray, v: np.ndarray, start_s: float, end_s: float, bins: int
) -> tuple[np.ndarray, ...]:
    width = (end_s - start_s) / bins
    inside = (t >= start_s) & (t < end_s)
    t, v = t[inside], v[inside]
    k = np.minimum(((t - start_s) / width).astype(int), bins - 1)
    filled = np.unique(k)
    mins = np.array([v[k == b].min() for b in filled])
    maxs = np.array([v[k == b].max() for b in filled])
    last = np.array([v[k == b][-1] for b in filled])
    return start_s + filled * width, mins, maxs, last


@pytest.mark.parametrize(
    ("topic", "field", "pick"),
    [
        ("devices/tendon_pos", "position", lambda s: s.position),
        ("controller", "d", lambda s: s.d),
        ("devices/em", "tools.1.position_mm.2", lambda s: s.tools[1].position_mm[2]),
        ("devices/fbg", "wavelengths_nm.2.0", lambda s: float(s.wavelengths_nm[2][0])),
    ],
)
@pytest.mark.parametrize("batch", [reader_module.SERIES_BATCH, 5])  # one batch, or many
def test_series_min_max_and_last_per_bin_match_numpy(
    recorded: Recorded,
    reader: SessionReader,
    topic: str,
    field: str,
    pick: Any,
    batch: int,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(reader_module, "SERIES_BATCH", batch)
    rows = [(s.host_time_s, pick(s)) for t, s in recorded.samples if t == topic]
    t = np.array([r[0] for r in rows])
    v = np.array([r[1] for r in rows])
    start_s, end_s, bins = T0_S + 0.0123, T0_S + 3.4567, 7
    series = reader.series(topic, field, start_s, end_s, bins=bins)
    assert not series.full_rate
    edges, mins, maxs, last = _numpy_bins(t, v, start_s, end_s, bins)
    np.testing.assert_allclose(series.t_s, edges, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(series.min, mins)
    np.testing.assert_array_equal(series.max, maxs)
    np.testing.assert_array_equal(series.last, last)
    assert series.samples == int(np.sum((t >= start_s) & (t < end_s)))
    assert series.bin_width_s == pytest.approx((end_s - start_s) / bins)


def test_a_short_window_gives_the_samples_themselves(
    recorded: Recorded, reader: SessionReader
) -> None:
    want = [(s.host_time_s, s.measured_deg) for t, s in recorded.samples if t == "controller"
            and T0_S + 1.0 <= s.host_time_s < T0_S + 1.5]  # fmt: skip
    series = reader.series("controller", "measured_deg", T0_S + 1.0, T0_S + 1.5, bins=100)
    assert series.full_rate  # 50 samples < 2 x 100
    assert series.t_s.tolist() == pytest.approx([w[0] for w in want], abs=1e-6)
    assert series.last.tolist() == [w[1] for w in want]
    assert series.min.tolist() == series.max.tolist() == series.last.tolist()
    whole = reader.series("controller", "reference_deg", bins=1000)  # None while idle: left out
    assert whole.full_rate
    assert whole.samples == TICKS - 10
    fbg = reader.series("devices/fbg", "seq", bins=10)  # every sample, those before the start
    assert fbg.samples == reader.topics["devices/fbg"].message_count
    assert fbg.t_s[0] < T0_S < fbg.t_s[1]
    assert fbg.max[-1] == 2 * TICKS - 1


def test_a_series_of_a_field_that_is_not_there_or_not_a_number_says_so(
    reader: SessionReader,
) -> None:
    with pytest.raises(ValueError, match=r"no field 'positon'.*position"):
        reader.series("devices/tendon_pos", "positon")
    with pytest.raises(ValueError, match="'unit' is str, not a number"):
        reader.series("devices/tendon_pos", "unit")
    with pytest.raises(ValueError, match="no topic 'devices/nope'"):
        reader.series("devices/nope", "x")
    with pytest.raises(ValueError, match="bins"):
        reader.series("controller", "d", bins=0)


# -- files it must refuse, and bodies it must not crash on ----------------------------------------


def test_an_unfinished_session_says_to_repair_it(recorded: Recorded, tmp_path: Path) -> None:
    data = recorded.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a kill -9: no summary, no footer
    with pytest.raises(UnfinishedSessionError, match=r"needlebench recording repair .*cut\.mcap"):
        SessionReader(cut)
    fixed = tmp_path / "fixed.mcap"
    report = repair(cut, fixed)
    with SessionReader(fixed) as r:  # repaired, it reads
        got = [(m.topic, m.sample) for m in r.messages()]
    assert len(got) == report.messages > 100
    _assert_same_sequence(got, recorded.samples[: len(got)])
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a session at all, just text" * 3)
    with pytest.raises(SessionReadError, match="not an MCAP file"):
        SessionReader(junk)
    with pytest.raises(SessionReadError, match="cannot open"):
        SessionReader(tmp_path / "missing.mcap")


def _write_mcap(
    path: Path,
    messages: list[tuple[str, str, str, bytes, int]],
    times_ms: list[int] | None = None,
    chunk_bytes: int = 1024 * 1024,
) -> None:
    """(topic, schema name, message encoding, body, sequence) as a finished MCAP file; log
    times 1, 2, 3... ms after the epoch offset (or ``times_ms``)."""
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=chunk_bytes)
        w.start(profile="needlebench", library="test")
        w.add_metadata("session", {"clock_offset_s": "1700000000.000000000"})
        channels: dict[str, int] = {}
        for k, (topic, schema, encoding, body, seq) in enumerate(messages):
            if topic not in channels:
                sid = w.register_schema(schema, "jsonschema", b"{}")
                channels[topic] = w.register_channel(topic, encoding, sid)
            t_ns = 1_700_000_000_000_000_000 + 1_000_000 * (times_ms[k] if times_ms else k + 1)
            w.add_message(channels[topic], t_ns, body, t_ns, seq)
        w.finish()


MOTOR = json.dumps(
    {"seq": 1, "host_time_s": 0.001, "position": 1.5, "velocity": 0.0, "current_a": 0.1}
).encode()


def test_an_unknown_schema_decodes_to_a_plain_dict(tmp_path: Path) -> None:
    path = tmp_path / "other.mcap"
    _write_mcap(path, [
        ("acme/thing", "acme.Thing", "json", b'{"a": 1, "b": [1, 2]}', 1),
        ("acme/list", "acme.List", "json", b"[1, 2]", 2),
        ("acme/proto", "acme.Proto", "protobuf", b"\x08\x96\x01", 3),
        ("devices/motor", "needlebench.MotorSample", "json", MOTOR, 1),
        ("devices/motor", "needlebench.MotorSample", "json",
         MOTOR.replace(b'"current_a"', b'"extra": 3, "current_a"'), 2),
    ])  # fmt: skip
    with SessionReader(path) as r:
        got = [(m.topic, m.sample) for m in r.messages()]
        assert r.start_s == pytest.approx(0.001)
        direct = r.decode(
            "acme.Other", Message(channel_id=99, log_time=0, data=b'{"x": 1}', publish_time=0,
                                  sequence=5)
        )  # fmt: skip
    assert got[0] == ("acme/thing", {"a": 1, "b": [1, 2]})
    assert got[1] == ("acme/list", {"value": [1, 2]})
    assert got[2] == ("acme/proto", {"message_encoding": "protobuf", "data": b"\x08\x96\x01"})
    assert got[3][1] == MotorSample(seq=1, host_time_s=0.001, position=1.5, velocity=0.0,
                                    current_a=0.1)  # fmt: skip
    assert got[4][1] == got[3][1]  # a field it does not know is left out
    assert direct == {"x": 1}


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (b'{"seq": 7, "host_time_s": 0.0, "posit', "not JSON"),
        (MOTOR.replace(b'"position": 1.5', b'"position": "far"'), r"position: expected a number"),
        (MOTOR.replace(b'"seq": 1', b'"seq": 1.5'), r"seq: expected an integer"),
        (MOTOR.replace(b', "current_a": 0.1', b""), r"current_a: missing"),
        (MOTOR.replace(b"}", b', "quality": "great"}'), r"'great' is not a Quality"),
        (b"[1, 2, 3]", "expected an object"),
    ],
)
def test_a_malformed_body_is_a_value_error_naming_topic_sequence_and_reason(
    tmp_path: Path, body: bytes, reason: str
) -> None:
    path = tmp_path / "bad.mcap"
    _write_mcap(path, [
        ("devices/motor", "needlebench.MotorSample", "json", MOTOR, 6),
        ("devices/motor", "needlebench.MotorSample", "json", body, 7),
        ("devices/motor", "needlebench.MotorSample", "json", MOTOR, 8),
    ])  # fmt: skip
    with SessionReader(path) as r:
        it = r.messages()
        assert next(it).sample.position == 1.5
        with pytest.raises(ValueError, match=rf"'devices/motor', sequence 7.*{reason}"):
            next(it)
        with pytest.raises(ValueError, match=reason):
            r.latest_before(0.0025)  # the latest at 2.5 ms is the bad one (at 2 ms)
        assert r.latest_before(0.0035)["devices/motor"].position == 1.5
    with SessionReader(path) as r:
        kept = list(r.messages(skip_malformed=True))
        assert [m.log_time_s for m in kept] == pytest.approx([0.001, 0.003])
        assert r.malformed == {"devices/motor": 1}


def test_a_malformed_frame_or_array_is_a_value_error_too(tmp_path: Path) -> None:
    frame = {"timestamp": {"sec": 1, "nsec": 0}, "frame_id": "us", "format": "jpeg"}
    fbg = {"seq": 3, "host_time_s": 0.0}
    path = tmp_path / "bad-kinds.mcap"
    _write_mcap(path, [
        ("devices/us", "foxglove.CompressedImage", "json",
         json.dumps({**frame, "data": "bm90IGEganBlZw=="}).encode(), 1),  # "not a jpeg"
        ("devices/us2", "foxglove.CompressedImage", "json",
         json.dumps({**frame, "data": "%%%"}).encode(), 2),
        ("devices/fbg", "needlebench.FbgSample", "json",
         json.dumps({**fbg, "wavelengths_nm": [[1550.0, "x"]]}).encode(), 3),
        ("devices/fbg2", "needlebench.FbgSample", "json",
         json.dumps({**fbg, "wavelengths_nm": [[1550.0, True]]}).encode(), 4),
    ])  # fmt: skip
    reasons = {
        "devices/us": "not a decodable",
        "devices/us2": "not base64",
        "devices/fbg": r"wavelengths_nm\.0\.1: expected a number, got str",
        "devices/fbg2": r"wavelengths_nm\.0\.1: expected a number, got bool",
    }
    with SessionReader(path) as r:
        for topic, reason in reasons.items():
            with pytest.raises(ValueError, match=rf"{topic}'.*{reason}"):
                list(r.messages(topics=[topic]))


def test_log_times_that_go_back_in_the_file_still_seek_right(tmp_path: Path) -> None:
    """A device restarted, or a file merged: one topic's log times out of order in the file,
    one message per chunk. The latest by log time is in an earlier chunk than the last one."""
    times_ms = [5, 1, 2, 9, 3]
    path = tmp_path / "back.mcap"
    _write_mcap(path, [
        ("estimates/a", "needlebench.AngleEstimate", "json", json.dumps(
            {"seq": k, "host_time_s": t / 1e3, "source": "a", "angle_deg": float(t)}).encode(), k)
        for k, t in enumerate(times_ms)
    ], times_ms=times_ms, chunk_bytes=1)  # fmt: skip
    with SessionReader(path) as r:
        assert r.chunk_count == 5
        assert r.latest_before(0.004)["estimates/a"].angle_deg == 3.0
        assert r.latest_before(0.008)["estimates/a"].angle_deg == 5.0
        assert r.latest_before(0.0005) == {}
        window = [m.sample.angle_deg for m in r.messages(start_s=0.002, end_s=0.006)]
        assert window == [5.0, 2.0, 3.0]  # file order, not time order
        series = r.series("estimates/a", "angle_deg", 0.0, 0.010, bins=5)
        assert series.full_rate
        assert series.last.tolist() == [5.0, 1.0, 2.0, 9.0, 3.0]


def test_a_corrupt_chunk_is_an_error_naming_the_chunk(recorded: Recorded, tmp_path: Path) -> None:
    with SessionReader(recorded.path) as r:
        index = r._chunks[3]  # the fourth chunk: its compressed bytes overwritten
    data = bytearray(recorded.path.read_bytes())
    middle = index.chunk_start_offset + index.chunk_length // 2
    data[middle : middle + 64] = b"\xff" * 64
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    with SessionReader(bad) as r:
        early = [m.topic for m in r.messages(end_s=T0_S)]  # before the corrupt chunk: fine
        assert early
        with pytest.raises(SessionReadError, match=rf"chunk at byte {index.chunk_start_offset}: "):
            list(r.messages())
        kept = list(r.messages(skip_malformed=True))  # the rest of the session, counted
        assert r.corrupt_chunks == 1
        assert len(recorded.samples) - 200 < len(kept) < len(recorded.samples)
