"""The run engine's states and its transition table (Bluesky's RunEngine is the model: a run
pauses at a step boundary or at once, resumes, stops after its step, or aborts now).

    idle       nothing runs; ``start`` takes the queue's first plan
    running    a plan's steps execute one after another
    pausing    a pause was asked for; it takes effect when the current step ends
    paused     between steps, or mid-step with the axes holding; waiting for ``resume``
    resuming   re-establishing what the paused step needs (reference, moves, fresh feedback)
    stopping   the current step finishes, then the bench is made safe and the run ends
    aborting   the bench is being made safe now
    halted     the run was aborted or failed; the bench is safe; ``reset`` returns to idle

Operators ask with the requests ``start pause pause_now resume stop abort reset``; the engine
moves itself on with ``boundary`` (a step ended while pausing), ``resumed``, ``finished`` (the
plan or the stopping step ended) and ``safe`` (the abort's safe state reached).
"""

from __future__ import annotations

from enum import StrEnum


class RunState(StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    PAUSING = "pausing"
    PAUSED = "paused"
    RESUMING = "resuming"
    STOPPING = "stopping"
    ABORTING = "aborting"
    HALTED = "halted"


class RunEvent(StrEnum):
    START = "start"
    PAUSE = "pause"
    PAUSE_NOW = "pause_now"
    RESUME = "resume"
    STOP = "stop"
    ABORT = "abort"
    RESET = "reset"
    BOUNDARY = "boundary"
    RESUMED = "resumed"
    FINISHED = "finished"
    SAFE = "safe"


OPERATOR_EVENTS = frozenset(
    {
        RunEvent.START,
        RunEvent.PAUSE,
        RunEvent.PAUSE_NOW,
        RunEvent.RESUME,
        RunEvent.STOP,
        RunEvent.ABORT,
        RunEvent.RESET,
    }
)

S, E = RunState, RunEvent
ACTIVE = frozenset({S.RUNNING, S.PAUSING, S.PAUSED, S.RESUMING, S.STOPPING})

TRANSITIONS: dict[tuple[RunState, RunEvent], RunState] = {
    (S.IDLE, E.START): S.RUNNING,
    (S.RUNNING, E.PAUSE): S.PAUSING,
    (S.RUNNING, E.PAUSE_NOW): S.PAUSED,
    (S.PAUSING, E.PAUSE_NOW): S.PAUSED,
    (S.PAUSING, E.BOUNDARY): S.PAUSED,
    (S.PAUSING, E.RESUME): S.RUNNING,  # asked back before the step ended
    (S.RESUMING, E.PAUSE_NOW): S.PAUSED,  # an interlock while re-establishing
    (S.PAUSED, E.RESUME): S.RESUMING,
    (S.RESUMING, E.RESUMED): S.RUNNING,
    (S.RUNNING, E.FINISHED): S.IDLE,
    (S.PAUSING, E.FINISHED): S.IDLE,  # the last step ended: nothing left to pause
    (S.STOPPING, E.FINISHED): S.IDLE,
    (S.ABORTING, E.SAFE): S.HALTED,
    (S.HALTED, E.RESET): S.IDLE,
}
for _s in (S.RUNNING, S.PAUSING, S.PAUSED, S.RESUMING):
    TRANSITIONS[(_s, E.STOP)] = S.STOPPING
for _s in ACTIVE:
    TRANSITIONS[(_s, E.ABORT)] = S.ABORTING
del _s


class RunTransitionError(Exception):
    """A request the table does not allow in the present state."""

    def __init__(self, state: RunState, event: RunEvent) -> None:
        self.state, self.event = state, event
        allowed = ", ".join(e.value for e in allowed_events(state)) or "none"
        super().__init__(
            f"the run engine is {state.value}: {event.value} is not possible now "
            f"(possible: {allowed})"
        )


def allowed_events(state: RunState) -> list[RunEvent]:
    """The operator's requests the table allows in ``state``, in a stable order."""
    return [e for e in RunEvent if e in OPERATOR_EVENTS and (state, e) in TRANSITIONS]


def next_state(state: RunState, event: RunEvent) -> RunState:
    try:
        return TRANSITIONS[(state, event)]
    except KeyError:
        raise RunTransitionError(state, event) from None
