"""Opening a session for replay, and the headless re-run (software in the loop).

``open_replay`` builds the replay bench (``backend.replay.bench``), a core on the session's
clock and the player. ``rerun`` plays the whole session through it as fast as possible, with
the session's own parameters (the commands must come out as recorded: the comparison says
whether, to 1e-9) or a bench file's (what these would have commanded on the same sensor data),
and writes what it computed as a new session with the original's clock offset, so that the two
line up in time for an A/B view.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.core.bench import BenchCore
from backend.recording.reader import SessionReader
from backend.replay.bench import replay_bench
from backend.replay.devices import replay_registry
from backend.replay.player import ReplayClock, ReplayLoop, SessionPlayer


@dataclass
class Replay:
    core: BenchCore
    player: SessionPlayer
    reader: SessionReader

    def close(self) -> None:
        self.core.close()
        self.reader.close()


def open_replay(session: Path, work_dir: Path, config: Path | None = None) -> Replay:
    """A connected core replaying ``session`` (on its own bench file, or ``config``'s)."""
    bench = replay_bench(session, work_dir, config)
    reader = SessionReader(session)
    try:
        core = BenchCore(bench, ReplayClock(reader.start_s), registry=replay_registry())
        core.connect()
        player = SessionPlayer(reader, core)
    except BaseException:
        reader.close()
        raise
    return Replay(core, player, reader)


def rerun(session: Path, out: Path | None = None, config: Path | None = None) -> dict[str, Any]:
    """Play ``session`` through the pipeline headless; write ``out`` if given. The report:
    ticks, wall time and multiple of real time, the comparison with the recorded controller,
    recorded commands this bench refused, and the new session's summary."""
    with tempfile.TemporaryDirectory(prefix="needlebench-rerun-") as work:
        replay = open_replay(session, Path(work), config)
        core, player = replay.core, replay.player
        loop = ReplayLoop(player, rate=math.inf, headless=True)
        core.loop = loop  # type: ignore[assignment]
        recording: dict[str, Any] | None = None
        try:
            if out is not None:
                metadata = {
                    "rerun_of": session.name,
                    "config": str(config) if config is not None else "the session's own",
                    "operator": "needlebench replay --rerun",
                    "notes": f"software-in-the-loop re-run of {session.name}",
                }
                core.record_to(out, metadata, epoch_offset_s=replay.reader.clock_offset_s)
            t0 = time.monotonic()
            loop.run()
            wall = time.monotonic() - t0
            if out is not None:
                recording = core.stop_recording_now(f"re-run of {session.name}")
        finally:
            replay.close()
    span = player.position_s - player.start_s
    return {
        "session": str(session),
        "config": None if config is None else str(config),
        "out": None if out is None else str(out),
        "ticks": player.ticks,
        "session_s": round(span, 6),
        "wall_s": round(wall, 3),
        "x_realtime": round(span / wall, 2) if wall > 0 else None,
        "comparison": player.comparison.as_dict(),
        "refused_commands": player.refused,
        "recording": recording,
    }
