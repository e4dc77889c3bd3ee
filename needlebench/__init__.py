"""The Python client of a needlebench server, for scripted experiments (issue 9).

``Bench`` (sync) and ``AsyncBench`` wrap the REST API: the controller (references, stop,
e-stop), recordings (``record`` as a context manager, events), the live shape, plans (validate,
queue, ``run_plan`` followed to its typed ``RunResult``) and the run engine (pause, resume,
stop, abort, confirm). Errors are ``needlebench.errors``; results ``needlebench.models``.

Of the server's code the client uses only ``backend.plans`` (the typed ``Plan`` a script may
build, and the ``PlanReport`` it gets back), so a plan written against the client is checked
by the same model the bench uses.
"""

from backend.plans import Plan, PlanReport
from needlebench.client import AsyncBench, AsyncRecording, Bench, Recording
from needlebench.errors import (
    BadResponseError,
    BenchError,
    BenchHTTPError,
    BenchUnreachableError,
    ConflictError,
    EngineHaltedError,
    InvalidRequestError,
    NotFoundError,
    PlanInputError,
    PlanRejectedError,
    RunFailedError,
    RunTimeoutError,
    UnauthorizedError,
)
from needlebench.models import (
    BenchStatus,
    CommandResult,
    EngineStatus,
    QueueItem,
    RunResult,
    RunStatus,
    Shape,
    StepResult,
    Submission,
)

__all__ = [
    "AsyncBench",
    "AsyncRecording",
    "BadResponseError",
    "Bench",
    "BenchError",
    "BenchHTTPError",
    "BenchStatus",
    "BenchUnreachableError",
    "CommandResult",
    "ConflictError",
    "EngineHaltedError",
    "EngineStatus",
    "InvalidRequestError",
    "NotFoundError",
    "Plan",
    "PlanInputError",
    "PlanRejectedError",
    "PlanReport",
    "QueueItem",
    "Recording",
    "RunFailedError",
    "RunResult",
    "RunStatus",
    "RunTimeoutError",
    "Shape",
    "StepResult",
    "Submission",
    "UnauthorizedError",
]
