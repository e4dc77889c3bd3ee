"""Headless replay of a long session: rate, seek latency and memory.

The session: synthetic, ``--minutes`` long (default 60) at the bench's full rates: FBG 1 kHz
(3 channels x 3 peaks), EM 255 Hz (2 tools), two motors and the controller at 500 Hz, an
operator event every minute, in the order the bench core's tick publishes them (motors, the
streams drained, the controller), a stream sample's receive time before the tick's, as live.
No ultrasound frames: their replay cost is OpenCV's JPEG decoding, not this reader's, and the
issue's figure is for non-image topics.

It is written straight into MCAP the way ``SessionRecorder`` writes it (the same schemas,
channels, metadata, chunk size and compression, log time = host time, publish time = device
time, sequence = seq), but with bodies formatted from templates rather than by
``encode.encode``, checked byte for byte against ``encode`` on the first ticks (about two and a
half minutes for an hour here, most of it the mcap package's writer).

Figures (the replay ones each in a fresh process, so that peaks do not carry over):
  replay_x_realtime   session seconds per wall second, iterating and decoding every message of
                      every topic (target >= 100); ``_cpu``: per second of the replaying
                      thread's CPU time, what an unshared core would give (this machine is
                      shared)
                      ``_by_tenth``: the same over each tenth of the session, in order
  seek_ms_median/max  ``latest_before`` (every topic) at 50 random times (target <= 50 ms)
  play_first_ms       from ``messages(start_s=t)`` to its first message, median at the same times
  rss_mb_10pct/100pct peak RSS growth over the reader's opening while iterating the first 10 %
                      and the whole session (flat: the same); ``rss_now_growth``: the same for
                      the resident set sampled as it goes (a peak set while opening could hide
                      growth), ``rss_base_mb``: the process's resident set once the reader is open
  open_s              opening the session (its summary: the chunk indexes)
  series_fbg_...      a whole-session timeline of one FBG peak in 1000 bins (min/max/last)

Also: ``load_avg_1min`` before and after (the machine is shared: others' load lowers the wall
figures), ``write_s`` (None for a kept session measured again). ``--repeat N`` replays the whole
session N times, each in a fresh process, and reports the median (``replay_x_realtime``, its
``_cpu``) with every run's figure (``replay_x_realtime_runs``): on a shared machine one run can
be a third off.

Prints one JSON line. Usage: python bench/replay.py [--minutes 60] [--keep FILE] [--repeat N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mcap.writer import CompressionType, Writer  # noqa: E402

from backend.recording.encode import encode  # noqa: E402
from backend.recording.reader import IMAGE_SCHEMA, SessionReader  # noqa: E402
from backend.recording.writer import CHUNK_BYTES, PROFILE, SEQ_MASK  # noqa: E402
from backend.records import ControlRecord, OperatorEvent  # noqa: E402
from hardware.samples import FbgSample, MotorSample, PoseSample, ToolPose  # noqa: E402

LOOP_HZ = 500.0
FBG_HZ = 1000.0
EM_HZ = 255.0
EVENT_EVERY_S = 60.0
BENCH_T0_S = 5000.0  # the bench clock (monotonic) when the session starts
SEEKS = 50
VERIFY_TICKS = 2000  # ticks whose bodies are checked against encode()

# -- the synthetic bench: values and their bodies -----------------------------------------------


class Noise:
    """Cheap reproducible noise: a table of Gaussian floats walked cyclically."""

    def __init__(self, seed: int = 8, size: int = 65_521) -> None:
        rng = random.Random(seed)
        self.table = [rng.gauss(0.0, 1.0) for _ in range(size)]
        self.k = 0

    def __call__(self, scale: float) -> float:
        self.k = (self.k + 1) % len(self.table)
        return self.table[self.k] * scale


def motor(seq: int, t: float, pos: float, vel: float, cur: float) -> MotorSample:
    return MotorSample(
        seq=seq, host_time_s=t, position=pos, velocity=vel, current_a=cur,
        state="operation_enabled", mode="csp", enabled=True, homing="homed",
    )  # fmt: skip


def motor_body(seq: int, t: float, pos: float, vel: float, cur: float) -> bytes:
    return (
        f'{{"seq":{seq},"host_time_s":{t!r},"device_time_s":null,"quality":"ok",'
        f'"position":{pos!r},"velocity":{vel!r},"current_a":{cur!r},"unit":"mm",'
        '"state":"operation_enabled","mode":"csp","enabled":true,"fault_code":null,'
        '"fault":null,"homing":"homed"}'
    ).encode()


def fbg(seq: int, t: float, dev: float, peaks: list[list[float]]) -> FbgSample:
    return FbgSample.from_lists(peaks, seq=seq, host_time_s=t, device_time_s=dev)


def fbg_body(seq: int, t: float, dev: float, peaks: list[list[float]]) -> bytes:
    chans = ",".join("[" + ",".join(repr(p) for p in ch) + "]" for ch in peaks)
    return (
        f'{{"seq":{seq},"host_time_s":{t!r},"device_time_s":{dev!r},"quality":"ok",'
        f'"wavelengths_nm":[{chans}]}}'
    ).encode()


TOOLS = ("distal", "proximal")


def pose(seq: int, t: float, dev: float, xyz: list[list[float]]) -> PoseSample:
    tools = tuple(
        ToolPose(name, (p[0], p[1], p[2]), (p[3], p[4], p[5], p[6]), rms_error_mm=p[7])
        for name, p in zip(TOOLS, xyz, strict=True)
    )
    return PoseSample(seq=seq, host_time_s=t, device_time_s=dev, tools=tools)


def pose_body(seq: int, t: float, dev: float, xyz: list[list[float]]) -> bytes:
    tools = ",".join(
        f'{{"name":"{name}","position_mm":[{p[0]!r},{p[1]!r},{p[2]!r}],'
        f'"quaternion_wxyz":[{p[3]!r},{p[4]!r},{p[5]!r},{p[6]!r}],"quality":"ok",'
        f'"rms_error_mm":{p[7]!r}}}'
        for name, p in zip(TOOLS, xyz, strict=True)
    )
    return (
        f'{{"seq":{seq},"host_time_s":{t!r},"device_time_s":{dev!r},"quality":"ok",'
        f'"tools":[{tools}]}}'
    ).encode()


def control(seq: int, t: float, v: list[float]) -> ControlRecord:
    return ControlRecord(
        seq=seq, host_time_s=t, state="running", reference_deg=v[0], measured_deg=v[1],
        error_deg=v[2], command_deg=v[3], p=v[4], i=v[5], d=v[6], tendon_cmd_mm=(v[7], v[8]),
        u_c_deg=v[9], u_d_deg=v[10],
    )  # fmt: skip


def control_body(seq: int, t: float, v: list[float]) -> bytes:
    return (
        f'{{"seq":{seq},"host_time_s":{t!r},"device_time_s":null,"quality":"ok",'
        f'"state":"running","reference_deg":{v[0]!r},"measured_deg":{v[1]!r},'
        f'"error_deg":{v[2]!r},"command_deg":{v[3]!r},"p":{v[4]!r},"i":{v[5]!r},'
        f'"d":{v[6]!r},"tendon_cmd_mm":[{v[7]!r},{v[8]!r}],"u_c_deg":{v[9]!r},'
        f'"u_d_deg":{v[10]!r},"tendon_force_n":null,"current_cmd_a":null}}'
    ).encode()


def event(seq: int, t: float) -> OperatorEvent:
    return OperatorEvent(seq=seq, host_time_s=t, label=f"mark {seq}", note="synthetic")


def event_body(seq: int, t: float) -> bytes:
    return (
        f'{{"seq":{seq},"host_time_s":{t!r},"device_time_s":null,"quality":"ok",'
        f'"label":"mark {seq}","note":"synthetic"}}'
    ).encode()


# (topic, body, the sample's builder for the first ticks' check (False after), seq, host time,
# device time)
Item = tuple[str, bytes, Callable[[], Any] | bool, int, float, float | None]


def bench_ticks(seconds: float, verify_ticks: int) -> Iterator[Item]:
    """Every message of the session in the order the core's tick publishes them."""
    noise = Noise()
    ticks = round(seconds * LOOP_HZ)
    em_seq = 0
    ev_seq = 0
    for k in range(ticks):
        t = BENCH_T0_S + k / LOOP_HZ
        check = k < verify_ticks
        ph = 2.0 * math.pi * 0.1 * (t - BENCH_T0_S)
        bend = 10.0 * math.sin(ph)
        for m, name in enumerate(("devices/tendon_pos", "devices/tendon_neg")):
            sign = 1.0 if m == 0 else -1.0
            a = (sign * 0.05 * bend + noise(1e-4), sign * 0.3 * math.cos(ph), 0.02 + noise(1e-3))
            yield name, motor_body(k, t, *a), check and partial(motor, k, t, *a), k, t, None
        for j in range(2):  # the interrogator's thread received them during the last period
            seq = 2 * k + j
            th = t - 0.0015 + 0.001 * j
            dev = th - 0.0002
            peaks = [[1540.0 + 10.0 * c + 3.0 * p + 0.01 * bend + noise(1e-4) for p in range(3)]
                     for c in range(3)]  # fmt: skip
            build: Callable[[], Any] | bool = check and partial(fbg, seq, th, dev, peaks)
            yield "devices/fbg", fbg_body(seq, th, dev, peaks), build, seq, th, dev
        while (em_seq + 1) / EM_HZ <= k / LOOP_HZ:
            em_seq += 1
            te = BENCH_T0_S + em_seq / EM_HZ
            th = te + 0.0008
            xyz = [
                [1.0 + noise(0.05), 2.0 + bend * 0.1 + noise(0.05), 100.0 + 20.0 * i + noise(0.05),
                 0.999 + noise(1e-4), noise(0.01), noise(0.01), noise(0.01), 0.05 + noise(1e-3)]
                for i in range(2)
            ]  # fmt: skip
            build = check and partial(pose, em_seq, th, te, xyz)
            yield "devices/em", pose_body(em_seq, th, te, xyz), build, em_seq, th, te
        if k and k % round(EVENT_EVERY_S * LOOP_HZ) == 0:
            ev_seq += 1
            yield "events", event_body(ev_seq, t), partial(event, ev_seq, t), ev_seq, t, None
        meas = bend + noise(0.05)
        v = [bend, meas, bend - meas, bend + noise(0.1), noise(0.1), noise(0.1), noise(0.01),
             0.5 * bend, -0.5 * bend, noise(0.1), noise(0.1)]  # fmt: skip
        yield "controller", control_body(k, t, v), check and partial(control, k, t, v), k, t, None


def write_session(path: Path, seconds: float) -> dict[str, Any]:
    """The synthetic session, as the recorder would write it."""
    offset = time.time() - BENCH_T0_S

    def ns(t: float) -> int:
        return max(0, round((t + offset) * 1e9))

    counts: dict[str, int] = {}
    with path.open("xb") as f:
        w = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="needlebench")
        w.add_metadata(
            "session",
            {
                "operator": "bench",
                "bench": "synthetic full-rate bench (bench/replay.py)",
                "start_time_epoch_s": f"{BENCH_T0_S + offset:.6f}",
                "clock_offset_s": f"{offset:.9f}",
            },
        )
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        add = w.add_message
        for topic, body, build, seq, host, dev in bench_ticks(seconds, VERIFY_TICKS):
            if build:
                assert callable(build)
                enc = encode(build(), frame_id=topic)
                if enc.data != body:
                    raise AssertionError(f"{topic}: template differs from encode():\n{body!r}\n"
                                         f"{enc.data!r}")  # fmt: skip
                if topic not in channels:
                    if enc.schema_name not in schemas:
                        schemas[enc.schema_name] = w.register_schema(
                            enc.schema_name, "jsonschema", json.dumps(enc.schema).encode()
                        )
                    channels[topic] = w.register_channel(topic, "json", schemas[enc.schema_name])
            lt = ns(host)
            add(channels[topic], lt, body, ns(dev) if dev is not None else lt, seq & SEQ_MASK)
            counts[topic] = counts.get(topic, 0) + 1
        w.add_metadata(
            "drops",
            {
                t: json.dumps({"sequence_gaps": 0, "backpressure": 0, "errors": 0, "written": n})
                for t, n in counts.items()
            },
        )
        w.add_metadata(
            "session_end",
            {
                "stop_time_epoch_s": f"{BENCH_T0_S + seconds + offset:.6f}",
                "duration_s": f"{seconds:.6f}",
                "notes": "",
            },
        )
        w.finish()
    return counts


# -- measuring --------------------------------------------------------------------------------


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def rss_mb() -> float:
    """The resident set now (Linux), to see growth that a peak set earlier would hide."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def measure_replay(path: Path, fraction: float) -> dict[str, Any]:
    """In this (fresh) process: iterate and decode every non-image message of the first
    ``fraction`` of the session."""
    reader = SessionReader(path)
    topics = [t for t, i in reader.topics.items() if i.schema_name != IMAGE_SCHEMA]
    end_s = reader.start_s + fraction * reader.duration_s
    base = max_rss_mb()
    base_now = top_now = rss_mb()
    n = 0
    t0 = time.perf_counter()
    c0 = time.thread_time()
    # the rate per tenth of the session too: on a shared machine it varies within one run
    step_s = (end_s - reader.start_s) / 10.0
    mark_s, mark_wall = reader.start_s + step_s, t0
    tenths: list[float] = []
    for m in reader.messages(end_s=end_s, topics=topics):
        n += 1
        if n % 200_000 == 0:
            top_now = max(top_now, rss_mb())
        if m.log_time_s >= mark_s:
            now = time.perf_counter()
            tenths.append(round(step_s / (now - mark_wall), 1))
            mark_s, mark_wall = mark_s + step_s, now
    wall = time.perf_counter() - t0
    if len(tenths) < 10:  # the last tenth ends with the session
        tenths.append(round((end_s - (mark_s - step_s)) / (t0 + wall - mark_wall), 1))
    return {
        "messages": n,
        "wall_s": wall,
        "cpu_s": time.thread_time() - c0,
        "session_s": end_s - reader.start_s,
        "x_by_tenth": tenths,
        "rss_growth_mb": max_rss_mb() - base,
        "rss_now_growth_mb": top_now - base_now,
        "rss_base_mb": base_now,
        "chunks_read": reader.chunks_read,
    }


def in_child(path: Path, fraction: float) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, __file__, "--measure", str(path), "--fraction", str(fraction)],
        check=True,
        capture_output=True,
        text=True,
    )
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def measure_seeks(path: Path) -> dict[str, float]:
    t0 = time.perf_counter()
    reader = SessionReader(path)
    open_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    series = reader.series("devices/fbg", "wavelengths_nm.0.0", bins=1000)
    series_s = time.perf_counter() - t0
    assert series.samples == reader.topics["devices/fbg"].message_count
    rng = random.Random(88)
    times = [rng.uniform(reader.start_s, reader.end_s) for _ in range(SEEKS)]
    seek_ms: list[float] = []
    first_ms: list[float] = []
    found = 0
    for t in times:
        t0 = time.perf_counter()
        latest = reader.latest_before(t)
        seek_ms.append((time.perf_counter() - t0) * 1e3)
        found += len(latest)
        t0 = time.perf_counter()
        next(iter(reader.messages(start_s=t)), None)
        first_ms.append((time.perf_counter() - t0) * 1e3)
    return {
        "seek_ms_median": round(statistics.median(seek_ms), 2),
        "seek_ms_max": round(max(seek_ms), 2),
        "play_first_ms_median": round(statistics.median(first_ms), 2),
        "seek_topics_found_mean": round(found / SEEKS, 2),
        "open_s": round(open_s, 3),
        "series_fbg_1000_bins_s": round(series_s, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument(
        "--keep",
        type=Path,
        help="write the session here and keep it; measure it again if it exists",
    )
    ap.add_argument("--repeat", type=int, default=1, help="whole-session replays (median)")
    ap.add_argument("--measure", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--fraction", type=float, default=1.0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be at least 1")
    if a.measure is not None:
        print(json.dumps(measure_replay(a.measure, a.fraction)))
        return
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as d:
        path = a.keep if a.keep is not None else Path(d) / "replay.mcap"
        write_s = None
        if not path.exists():
            t0 = time.perf_counter()
            counts = write_session(path, a.minutes * 60.0)
            write_s = round(time.perf_counter() - t0, 1)
        size_mb = path.stat().st_size / 1e6
        with SessionReader(path) as reader:
            in_file = {t: i.message_count for t, i in reader.topics.items()}
            chunks = reader.chunk_count
            events = len(reader.events)
            minutes = round(reader.duration_s / 60.0, 3)
        if write_s is None:
            counts = in_file  # a kept session, measured again
        assert in_file == counts, (in_file, counts)
        tenth = in_child(path, 0.1)
        runs = [in_child(path, 1.0) for _ in range(a.repeat)]
        wall = [r["session_s"] / r["wall_s"] for r in runs]
        whole = runs[sorted(range(len(runs)), key=wall.__getitem__)[len(runs) // 2]]  # median
        cpu_x = statistics.median(r["session_s"] / r["cpu_s"] for r in runs)
        seeks = measure_seeks(path)
    print(
        json.dumps(
            {
                "minutes": minutes,
                "messages": sum(counts.values()),
                "replay_x_realtime": round(whole["session_s"] / whole["wall_s"], 1),
                **{k: seeks[k] for k in ("seek_ms_median", "seek_ms_max")},
                "rss_mb_10pct": round(tenth["rss_growth_mb"], 1),
                "rss_mb_100pct": round(whole["rss_growth_mb"], 1),
                "rss_now_growth_mb_10pct_100pct": [
                    round(tenth["rss_now_growth_mb"], 2),
                    round(whole["rss_now_growth_mb"], 2),
                ],
                "rss_base_mb": round(whole["rss_base_mb"], 1),
                "replay_x_realtime_cpu": round(cpu_x, 1),
                "replay_x_realtime_runs": [round(x, 1) for x in wall],
                "replay_x_by_tenth": whole["x_by_tenth"],
                "play_first_ms_median": seeks["play_first_ms_median"],
                "open_s": seeks["open_s"],
                "series_fbg_1000_bins_s": seeks["series_fbg_1000_bins_s"],
                "messages_per_s": round(whole["messages"] / whole["wall_s"]),
                "replayed": whole["messages"],
                "topics": counts,
                "images": "none: non-image topics only (frames cost JPEG decoding)",
                "events": events,
                "file_mb": round(size_mb, 1),
                "chunks": chunks,
                "write_s": write_s,
                "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            }
        )
    )


if __name__ == "__main__":
    main()
