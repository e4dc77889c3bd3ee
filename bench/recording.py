"""Recording the whole simulated bench at its maximum rates.

The bench: configs/sim.yaml with its devices in process on the wall clock, at the rates the
issue asks for (FBG 1 kHz, EM 2 sensors at 255 Hz, ultrasound 30 fps at 640 x 480, two EPOS4s
and the controller at 500 Hz), following a 10 deg sine. Two phases of ``--minutes`` each, in one
run so that their figures compare on this machine: without recording, then with.

Figures:
  samples           per topic, what the bus tap offered the recorder and what the file holds
  dropped           sequence gaps + back-pressure + encode errors, over every topic (target 0)
  writer_cpu_share  the writer process's CPU time / the recording's wall time
  sender_cpu_share  the same of the thread that pickles samples to it, in the loop's process
  mb_per_minute     the session file's size per minute
  jitter_ms         the loop's period jitter p50 / p99 / max without and with recording, and the
                    p99 ratio (target: within 10 %)

Prints one JSON line. Usage: python bench/recording.py [--minutes 10]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from backend.config import load_bench  # noqa: E402
from backend.core.bench import BenchCore, _timing_dict  # noqa: E402
from backend.core.process import SWITCH_INTERVAL_S  # noqa: E402
from backend.experiments.simclock import sim_clock_data  # noqa: E402
from hardware.clock import WallClock  # noqa: E402


def bench_file(tmp: Path) -> Path:
    data = sim_clock_data(load_bench(ROOT / "configs" / "sim.yaml"), keep_shape_estimators=True)
    for dev in data["devices"]:
        if dev["backend"] == "em-sim":
            dev["params"]["rate_hz"] = 255.0
        elif dev["backend"] == "ultrasound-sim":
            dev["params"].update(fps=30.0, width_px=640, height_px=480)
            dev["params"].pop("bmode_fps", None)  # every screen a new image: the worst case
        elif dev["backend"] == "fbg-sim":
            dev["params"]["rate_hz"] = 1000.0
    data["server"]["data_dir"] = str(tmp / "data")
    path = tmp / "max-rates.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of another process (Linux: /proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def phase(core: BenchCore, seconds: float) -> dict[str, Any]:
    core.command("reset_timing", {})
    time.sleep(seconds)
    return _timing_dict(core.timing(core.clock.now(), max_age_s=0.0))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args()
    seconds = a.minutes * 60.0
    # as the core process runs the loop (backend.core.process)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    with tempfile.TemporaryDirectory() as d:
        core = BenchCore(load_bench(bench_file(Path(d))), WallClock())
        core.connect()
        runner = threading.Thread(target=core.run, name="loop")
        runner.start()
        try:
            time.sleep(2.0)
            core.command("set_reference", {"waveform": "sine", "amplitude_deg": 10, "period_s": 10})
            time.sleep(1.0)
            without = phase(core, seconds)
            started = core.command("recording_start", {"name": "bench"})
            recorder = core.recorder
            assert recorder is not None
            t0 = time.monotonic()
            with_rec = phase(core, seconds)
            ident = recorder._thread.ident
            assert ident is not None
            assert recorder.writer_pid is not None
            # before they end: the sender thread here, the writer process there
            sender_cpu = time.clock_gettime(time.pthread_getcpuclockid(ident))
            writer_cpu = process_cpu_s(recorder.writer_pid)
            wall = time.monotonic() - t0
            core.command("recording_stop", {})
            assert core.wait_recording_finished(120.0)
            summary = recorder.summary()
        finally:
            core.stop()
            runner.join()
            core.close()
        path = Path(started["path"])
        size = path.stat().st_size
        with path.open("rb") as f:
            info = make_reader(f).get_summary()
        assert info is not None
        assert info.statistics is not None
        in_file = {
            info.channels[c].topic: n for c, n in info.statistics.channel_message_counts.items()
        }
    topics = summary["topics"]
    # what the bus tap handed the recorder, topic by topic, against what the file holds
    live = {n: c["offered"] for n, c in topics.items()}
    dropped = sum(c["sequence_gaps"] + c["backpressure"] + c["errors"] for c in topics.values())
    missing = sum(max(0, live[n] - in_file.get(n, 0)) for n in live)
    print(
        json.dumps(
            {
                "minutes": a.minutes,
                "samples": {
                    n: {"offered": live[n], "file": in_file.get(n, 0)} for n in sorted(live)
                },
                "dropped": dropped,
                "missing_from_file": missing,
                "writer_cpu_share": round(writer_cpu / wall, 4),
                "sender_cpu_share": round(sender_cpu / wall, 4),
                "mb_per_minute": round(size / 1e6 / (wall / 60.0), 2),
                "jitter_ms": {
                    "without": without["jitter_ms"],
                    "with": with_rec["jitter_ms"],
                    "p99_ratio": round(
                        with_rec["jitter_ms"]["p99"] / max(without["jitter_ms"]["p99"], 1e-9), 3
                    ),
                },
                "rate_hz": {"without": without["rate_hz"], "with": with_rec["rate_hz"]},
                "overruns": {"without": without["overruns"], "with": with_rec["overruns"]},
            }
        )
    )


if __name__ == "__main__":
    main()
