"""Playing a session back through a bench core: the clock, the pacing, play/pause/seek/rate/loop.

The session is read in file order, which is the order the live bus published in: each loop
tick's messages end with its ``controller`` record. So the player cuts the session into ticks
at those records and, for each, hands the tick's device samples to the replaying devices,
replays the operator's commands that arrived before it (``commands`` topic, at their recorded
times), republishes the operator's events, and runs the core's tick at the recorded tick time.
The estimators and the controller compute everything else again; with the same parameters the
controller's output reproduces the recorded one (``Comparison`` keeps score), with new ones it
shows what they would have commanded on the same sensor data (open loop: the recorded needle
does not answer new commands).

Pacing maps session time to wall time at ``rate`` (0.1x and up, or ``math.inf``: as fast as
possible). A seek restarts the pipeline (``BenchCore.restart_pipeline``) ``WARMUP_S`` before
the seek time, gives every device its latest sample there, puts the controller through the
session's commands up to there, in order, at their times, and plays the warm-up fast: every
view shows the latest of each topic at the seek time, and the estimators and the controller
arrive there settled (a play from the start reproduces the recording exactly; after a seek the
controller's integrator has had half a second of history, not all of it).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from backend.control.loop import LoopTiming
from backend.core.bench import BenchCore, CommandError
from backend.recording.reader import SessionMessage, SessionReader
from backend.records import CommandRecord, ControlRecord, OperatorEvent
from backend.replay.devices import Replayed, ReplayMotor, ReplayStream
from hardware.clock import SimClock

log = logging.getLogger(__name__)

WARMUP_S = 0.5  # a seek restarts the pipeline this long before, to settle
IDLE_PERIOD_S = 0.02  # paused: how often the core still answers commands and sends telemetry
MIN_RATE = 0.1


class ReplayClock(SimClock):
    """Session time: set by the player at each tick and command (back, too, on a seek),
    never by the wall."""

    def set(self, t_s: float) -> None:
        self._now = float(t_s)


@dataclass
class Comparison:
    """The re-run controller's output against the recorded one, tick by tick."""

    ticks: int = 0
    compared: int = 0  # ticks where both had a command
    max_command_diff_deg: float = 0.0
    max_tendon_diff_mm: float = 0.0
    max_current_diff_a: float = 0.0
    max_measured_diff_deg: float = 0.0
    state_mismatches: int = 0
    # a session recorded from before the estimators and the controller held any state
    # reproduces from its first tick; one started mid-run converges: after the last mismatch
    first_mismatch_s: float | None = None
    last_mismatch_s: float | None = None
    tolerance: float = 1e-9

    def add(self, recorded: ControlRecord, rerun: ControlRecord) -> None:
        self.ticks += 1
        if recorded.state != rerun.state:
            self.state_mismatches += 1
            self._mismatch(recorded.host_time_s)
        diffs = (
            ("max_command_diff_deg", (recorded.command_deg,), (rerun.command_deg,)),
            ("max_measured_diff_deg", (recorded.measured_deg,), (rerun.measured_deg,)),
            ("max_tendon_diff_mm", recorded.tendon_cmd_mm, rerun.tendon_cmd_mm),
            ("max_current_diff_a", recorded.current_cmd_a, rerun.current_cmd_a),
        )
        had = False
        for attr, a, b in diffs:
            if a is None and b is None:
                continue
            if a is None or b is None or len(a) != len(b):
                self._mismatch(recorded.host_time_s)
                continue
            pairs = list(zip(a, b, strict=True))
            if any((x is None) != (y is None) for x, y in pairs):
                self._mismatch(recorded.host_time_s)
                continue
            gaps = [abs(float(x) - float(y)) for x, y in pairs if x is not None and y is not None]
            if not gaps:
                continue
            d = max(gaps)
            had = had or attr == "max_command_diff_deg"
            if d > getattr(self, attr):
                setattr(self, attr, d)
            if d > self.tolerance:
                self._mismatch(recorded.host_time_s)
        self.compared += had

    def _mismatch(self, t_s: float) -> None:
        if self.first_mismatch_s is None:
            self.first_mismatch_s = t_s
        self.last_mismatch_s = t_s

    @property
    def reproduced(self) -> bool:
        return self.ticks > 0 and self.first_mismatch_s is None

    def as_dict(self) -> dict[str, Any]:
        return {
            "ticks": self.ticks,
            "compared": self.compared,
            "reproduced": self.reproduced,
            "tolerance": self.tolerance,
            "max_command_diff_deg": self.max_command_diff_deg,
            "max_measured_diff_deg": self.max_measured_diff_deg,
            "max_tendon_diff_mm": self.max_tendon_diff_mm,
            "max_current_diff_a": self.max_current_diff_a,
            "state_mismatches": self.state_mismatches,
            "first_mismatch_s": self.first_mismatch_s,
            "last_mismatch_s": self.last_mismatch_s,
        }


@dataclass
class Tick:
    """One recorded loop tick: what arrived before its ``controller`` record."""

    t_s: float
    recorded: ControlRecord
    commands: list[CommandRecord] = field(default_factory=list)
    events: list[OperatorEvent] = field(default_factory=list)


class SessionPlayer:
    """The session, tick by tick, into a core whose devices are replaying ones."""

    def __init__(self, reader: SessionReader, core: BenchCore) -> None:
        self.reader = reader
        self.core = core
        self.devices: dict[str, Replayed] = {}
        for h in core.devices.values():
            if not isinstance(h.device, ReplayMotor | ReplayStream):
                raise TypeError(f"{h.name}: a replay needs replaying devices, not {h.backend}")
            self.devices[h.topic] = h.device
        recorded = set(reader.topics)
        missing = sorted(set(self.devices) - recorded)
        if missing:
            log.warning("the session has nothing of %s: those devices stay silent", missing)
        if "controller" not in recorded:
            raise ValueError(
                f"{reader.path.name}: no 'controller' topic: the session has no loop ticks to "
                "replay"
            )
        self._topics = [*self.devices, "controller", "commands", "events"]
        self.start_s = reader.start_s
        self.end_s = reader.end_s
        self.position_s = self.start_s
        self.comparison = Comparison()
        self.refused: list[str] = []  # recorded commands this bench refused, and why
        self.ticks = 0
        self._it: Iterator[SessionMessage] = self.reader.messages(topics=self._topics)
        self._held: Tick | None = None  # read ahead by a seek

    # -- reading ---------------------------------------------------------------------------
    def next_tick(self) -> Tick | None:
        """Hand the next tick's device samples over; the tick, or None at the session's end."""
        if self._held is not None:
            held, self._held = self._held, None
            return held
        commands: list[CommandRecord] = []
        events: list[OperatorEvent] = []
        for topic, _t, sample in self._it:
            device = self.devices.get(topic)
            if device is not None:
                device.offer(sample)
            elif topic == "controller" and isinstance(sample, ControlRecord):
                return Tick(sample.host_time_s, sample, commands, events)
            elif topic == "commands" and isinstance(sample, CommandRecord):
                commands.append(sample)
            elif topic == "events" and isinstance(sample, OperatorEvent):
                events.append(sample)
        return None

    def apply(self, tick: Tick) -> None:
        """The tick's commands and events, then the core's tick at the recorded time."""
        clock = self.core.clock
        assert isinstance(clock, ReplayClock)
        for cmd in tick.commands:
            self._command(clock, cmd)
        for ev in tick.events:
            self.core.bus.publish("events", ev)
        clock.set(tick.t_s)
        self.core.tick_with_hooks(tick.t_s)
        self.position_s = tick.t_s
        self.ticks += 1
        last = self.core.bus.latest("controller")
        if isinstance(last, ControlRecord):
            self.comparison.add(tick.recorded, last)

    def _command(self, clock: ReplayClock, cmd: CommandRecord, quiet: bool = False) -> bool:
        """A recorded command again, at its time; whether this bench took it (a refusal is
        kept in ``refused`` unless ``quiet``)."""
        if not cmd.ok:  # refused live: refused again would prove nothing
            return True
        clock.set(cmd.host_time_s)
        try:
            args = json.loads(cmd.args_json)
            self.core.command(cmd.name, args if isinstance(args, dict) else {})
        except (CommandError, ValueError) as exc:
            if not quiet:
                why = f"{cmd.name} at {cmd.host_time_s - self.start_s:.3f} s: {exc}"
                self.refused.append(why)
                log.warning("replay: a recorded command refused: %s", why)
            return False
        return True

    # -- seeking ---------------------------------------------------------------------------
    def seek(self, t_s: float) -> float:
        """Restart at ``t_s`` (clamped to the session); the time it restarted at.

        The pipeline restarts ``WARMUP_S`` before it, with the latest sample of each device
        there and the session's commands up to there, and plays the warm-up as fast as it
        can: the estimators and the controller reach ``t_s`` settled. A command that needs
        what the warm-up has not yet given (fresh feedback) waits for it, in order."""
        t_s = min(max(t_s, self.start_s), self.end_s)
        start = max(self.start_s, t_s - WARMUP_S)
        clock = self.core.clock
        assert isinstance(clock, ReplayClock)
        self.core.restart_pipeline()
        for dev in self.devices.values():
            if isinstance(dev, ReplayStream):
                dev.drain()
        history = deque(
            m.sample
            for m in self.reader.messages(end_s=start, topics=["commands"])
            if isinstance(m.sample, CommandRecord) and m.sample.ok
        )
        clock.set(start)
        for topic, sample in self.reader.latest_before(start, list(self.devices)).items():
            self.devices[topic].offer(sample)
        self.core.tick_with_hooks(start)
        self._held = None
        # from just after ``start``: what is at it was handed over above (the reader's
        # bounds are inclusive to a microsecond)
        self._it = self.reader.messages(start_s=start + 2e-6, topics=self._topics)
        self._catch_up(clock, history)
        while (tick := self.next_tick()) is not None:
            if tick.t_s > t_s:
                self._held = tick  # the first tick after the seek: played next
                break
            self._catch_up(clock, history)
            self.apply(tick)
        for cmd in history:  # what the warm-up could not satisfy: refused, and said so
            self._command(clock, cmd)
        clock.set(t_s)
        self.position_s = t_s
        self.ticks = 0
        self.comparison = Comparison()  # only a play from the start compares like for like
        return t_s

    def _catch_up(self, clock: ReplayClock, pending: deque[CommandRecord]) -> None:
        while pending and self._command(clock, pending[0], quiet=True):
            pending.popleft()


class ReplayLoop:
    """Stands in for the core's ``LoopRunner``: ticks at the session's recorded tick times,
    paced against the wall at ``rate``; answers play/pause/seek/rate/loop between ticks."""

    def __init__(
        self,
        player: SessionPlayer,
        rate: float = 1.0,
        loop: bool = False,
        playing: bool = True,
        idle: Callable[[float], None] | None = None,
        headless: bool = False,
    ) -> None:
        self.player = player
        self.period_s = player.core.loop.period_s
        self.timing = LoopTiming(self.period_s)
        self.rate = self._check_rate(rate)
        self.loop = loop
        self.playing = playing
        self.at_end = False
        self.headless = headless  # ends at the session's end (a served replay waits there)
        self._idle = idle or player.core.idle_hooks
        self._running = False
        self._lock = threading.Lock()  # requests come from the command thread (hooks)
        self._seek_to: float | None = None
        self._anchor: tuple[float, float] | None = None  # (wall, session) where pacing restarts
        self.achieved_rate = 0.0
        self._rate_window: tuple[float, float] | None = None

    def time_left_s(self) -> float:
        """As ``LoopRunner.time_left_s``: a replay has no control deadline to protect, so the
        telemetry never waits for a tick with more room."""
        return math.inf

    @staticmethod
    def _check_rate(rate: float) -> float:
        if not (rate >= MIN_RATE):  # NaN too
            raise ValueError(f"rate {rate!r}: from {MIN_RATE} (x real time) up, or 'max'")
        return float(rate)

    # -- requests (from commands, on the loop's own thread) -----------------------------------
    def play(self) -> None:
        if self.at_end:
            self.request_seek(self.player.start_s)
        self.playing = True
        self._anchor = None

    def pause(self) -> None:
        self.playing = False
        self._anchor = None

    def set_rate(self, rate: float) -> None:
        self.rate = self._check_rate(rate)
        self._anchor = None

    def request_seek(self, t_s: float) -> None:
        with self._lock:
            self._seek_to = t_s

    def stop(self) -> None:
        self._running = False

    def status(self, events: bool = True) -> dict[str, Any]:
        """Where the replay is; ``events``: with the session's event marks."""
        p = self.player
        out: dict[str, Any] = {
            "file": p.reader.path.name,
            "start_s": p.start_s,
            "end_s": p.end_s,
            "duration_s": p.end_s - p.start_s,
            "position_s": p.position_s - p.start_s,
            "playing": self.playing,
            "at_end": self.at_end,
            "rate": "max" if math.isinf(self.rate) else self.rate,
            "achieved_rate": round(self.achieved_rate, 3),
            "loop": self.loop,
            "ticks": p.ticks,
            "refused_commands": p.refused[-10:],
        }
        if events:
            out["events"] = [
                {"t_s": e.t_s - p.start_s, "label": e.label, "note": e.note}
                for e in p.reader.events
            ]
        return out

    # -- the loop ----------------------------------------------------------------------------
    def run(self, until_s: float | None = None, realtime_priority: int = 0) -> None:
        self._running = True
        player = self.player
        while self._running:
            with self._lock:
                seek, self._seek_to = self._seek_to, None
            if seek is not None:
                player.seek(seek)
                self.at_end = False
                self._anchor = None
            if not self.playing:
                self._idle(player.position_s)
                time.sleep(IDLE_PERIOD_S)
                continue
            tick = player.next_tick()
            if tick is None:
                if self.loop:
                    self.request_seek(player.start_s)
                    continue
                self.at_end = True
                self.playing = False
                if self.headless:
                    break
                continue
            if until_s is not None and tick.t_s > until_s:
                break
            self._pace(tick.t_s)
            started = time.monotonic()
            player.apply(tick)
            self.timing.record(None, 0.0, time.monotonic() - started)
        self._running = False

    def _pace(self, t_s: float) -> None:
        """Wait until the wall reaches session time ``t_s`` at ``rate`` (answering commands
        meanwhile when that is long), and keep the achieved rate."""
        wall = time.monotonic()
        if self._anchor is None:
            self._anchor = (wall, t_s)
            self._rate_window = (wall, t_s)
        if not math.isinf(self.rate):
            deadline = self._anchor[0] + (t_s - self._anchor[1]) / self.rate
            while self._running and self.playing and self._seek_to is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                if left > IDLE_PERIOD_S:
                    time.sleep(IDLE_PERIOD_S)
                    self._idle(self.player.position_s)
                else:
                    time.sleep(left)
            if time.monotonic() - deadline > 0.5:  # fallen behind: pace from here
                self._anchor = (time.monotonic(), t_s)
        assert self._rate_window is not None
        w0, s0 = self._rate_window
        if wall - w0 >= 1.0:
            self.achieved_rate = (t_s - s0) / (wall - w0)
            self._rate_window = (wall, t_s)
