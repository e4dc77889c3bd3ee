"""A recorded session to replay, for the replay tests (integration and browser).

The EM-tracked bench (configs/sim-em.yaml) on the simulated clock, recorded from before the
first tick: armed at 0.2 s, a 8 deg / 2 s sine from 0.7 s, a "puncture" event at 2.2 s, new
gains and a "target reached" event at 3.7 s, stopped at 4.7 s; 5 s in all, 500 Hz ticks.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from backend.config import load_bench
from backend.core.bench import BenchCore
from backend.experiments.simclock import sim_clock_data
from hardware.clock import SimClock

ROOT = Path(__file__).resolve().parent.parent
GAINS_2 = {"kp": 0.5, "ki": 2.0, "kd": 0.0, "derivative_filter_hz": 10.0, "output_limit_deg": 8.0}


def em_bench(tmp: Path, name: str = "em.yaml", **controller: Any) -> Path:
    """The EM bench for the simulated clock, its data under ``tmp``; controller overrides."""
    data = sim_clock_data(load_bench(ROOT / "configs" / "sim-em.yaml"))
    data["server"]["data_dir"] = str(tmp / "data")
    data["controller"].update(controller)
    path = tmp / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def record_em_session(tmp: Path, name: str = "trial") -> Path:
    """Record the session into ``tmp/data/sessions/<name>.mcap`` (where a server on
    ``em_bench(tmp)`` lists its recordings); its path."""
    core = BenchCore(load_bench(em_bench(tmp)), SimClock())
    core.connect()
    out = core.bench.data_path("sessions", f"{name}.mcap")
    try:
        core.record_to(out, {"operator": "replay test"})
        core.run_for(0.2)
        core.command("arm", {})
        core.run_for(0.5)
        core.command("set_reference", {"waveform": "sine", "amplitude_deg": 8, "period_s": 2})
        core.run_for(1.5)
        core.command("event", {"label": "puncture", "note": "at 2.2 s"})
        core.run_for(1.5)
        core.command("set_gains", GAINS_2)
        core.command("event", {"label": "target reached"})
        core.run_for(1.0)
        core.command("stop", {})
        core.run_for(0.3)
        core.stop_recording_now("done")
    finally:
        core.close()
    return out
