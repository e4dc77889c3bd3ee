"""A served replay's core: built in the core process from the replay bench and the session.

``needlebench replay FILE`` serves the console, the REST API and the 3D view on a core whose
devices replay ``FILE`` (``ReplaySettings`` says how it starts). The core's loop is the
player's; the operator steers it with the ``replay_*`` commands (``/api/replay``), and the
telemetry carries its position as ``replay``. Everything else is the live bench's: a recording
started during a replay records what the pipeline computes now (a re-run, by hand).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backend.config import load_bench
from backend.core.bench import BenchCore, CommandError
from backend.recording.reader import SessionReader
from backend.replay.devices import replay_registry
from backend.replay.player import ReplayClock, ReplayLoop, SessionPlayer


@dataclass(frozen=True)
class ReplaySettings:
    """How a served replay starts. Picklable: it crosses into the core process."""

    session: Path
    rate: float = 1.0
    loop: bool = False
    playing: bool = True

    def __call__(self, bench_path: str) -> BenchCore:
        """The core (``core_main``'s ``build``)."""
        bench = load_bench(bench_path, registry=replay_registry())
        reader = SessionReader(self.session)
        core = BenchCore(bench, ReplayClock(reader.start_s), registry=replay_registry())
        player = SessionPlayer(reader, core)
        loop = ReplayLoop(player, rate=self.rate, loop=self.loop, playing=self.playing)
        core.loop = loop  # type: ignore[assignment]
        install_commands(core, loop)
        return core


def parse_rate(value: Any) -> float:
    """A replay rate from a request: a number (x real time) or ``"max"``."""
    if value == "max":
        return math.inf
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandError(f"rate {value!r}: a number (x real time) or 'max'", status=422)
    return float(value)


def install_commands(core: BenchCore, loop: ReplayLoop) -> None:
    """The ``replay_*`` commands and the snapshot's ``replay``."""
    player = loop.player

    def status(_now: float, _args: dict[str, Any]) -> dict[str, Any]:
        return loop.status()

    def play(_now: float, _args: dict[str, Any]) -> dict[str, Any]:
        loop.play()
        return loop.status()

    def pause(_now: float, _args: dict[str, Any]) -> dict[str, Any]:
        loop.pause()
        return loop.status()

    def seek(_now: float, args: dict[str, Any]) -> dict[str, Any]:
        loop.request_seek(player.start_s + _seek_offset(player, args))
        return {**loop.status(), "seeking": True}

    def rate(_now: float, args: dict[str, Any]) -> dict[str, Any]:
        try:
            loop.set_rate(parse_rate(args.get("rate")))
        except ValueError as exc:
            raise CommandError(str(exc), status=422) from None
        return loop.status()

    def set_loop(_now: float, args: dict[str, Any]) -> dict[str, Any]:
        value = args.get("loop")
        if not isinstance(value, bool):
            raise CommandError("replay_loop needs 'loop': true or false", status=422)
        loop.loop = value
        return loop.status()

    core.command_handlers.update(
        {
            "replay_status": status,
            "replay_play": play,
            "replay_pause": pause,
            "replay_seek": seek,
            "replay_rate": rate,
            "replay_loop": set_loop,
        }
    )
    core.snapshot_extras["replay"] = lambda: loop.status(events=False)


def _seek_offset(player: SessionPlayer, args: dict[str, Any]) -> float:
    """Seconds from the session's start: ``t_s``, or the time of ``event`` (its label, the
    first with it, or its index in the session's events)."""
    duration = player.end_s - player.start_s
    if "t_s" in args:
        t = args["t_s"]
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise CommandError(f"t_s {t!r}: seconds from the session's start", status=422)
        if not 0.0 <= t <= duration:
            raise CommandError(f"t_s {t:g}: the session lasts {duration:.3f} s", status=422)
        return float(t)
    event = args.get("event")
    events = player.reader.events
    if isinstance(event, int) and not isinstance(event, bool):
        if not 0 <= event < len(events):
            raise CommandError(f"event {event}: the session has {len(events)} events", 422)
        return events[event].t_s - player.start_s
    if isinstance(event, str):
        for e in events:
            if e.label == event:
                return e.t_s - player.start_s
        labels = sorted({e.label for e in events})
        raise CommandError(f"no event {event!r} in the session (it has {labels})", status=404)
    raise CommandError("replay_seek needs 't_s' (seconds) or 'event' (label or index)", 422)
