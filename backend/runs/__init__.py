"""The run engine (issue 9): plans queued, run step by step in the bench core, paused, resumed,
stopped, aborted, suspended by interlocks. ``install(core)`` gives a core its commands."""

from backend.runs.engine import EngineError, RunEngine, install
from backend.runs.states import RunEvent, RunState

__all__ = ["EngineError", "RunEngine", "RunEvent", "RunState", "install"]
