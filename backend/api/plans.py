"""Experiment plans over REST (issue 9): validate one against the served bench.

Validation happens here, on the web side, against the bench file the server was started with
(``runtime.bench``): nothing is asked of the bench core, nothing moves. The answer is the report
whether the plan is valid or not (``ok`` says which); only a body that is not JSON is refused
(422). A large plan takes a while to expand, so the handler runs on the worker threads, never
on the event loop.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException

from backend.api.deps import RuntimeDep
from backend.plans import Plan, PlanReport, validate_plan
from backend.plans.model import HOLD_EXAMPLE, SWEEP_EXAMPLE

router = APIRouter(tags=["plans"])

BODY_EXAMPLES: dict[str, Any] = {
    "sweep": {
        "summary": "a recorded bend sweep, repeated",
        "description": "bend to 0, 5, ... 25 deg, hold 10 s each, three times, in one session",
        "value": SWEEP_EXAMPLE,
    },
    "hold": {"summary": "a simple hold", "value": HOLD_EXAMPLE},
    "invalid": {
        "summary": "a plan with problems (answered 200, ok false)",
        "value": {
            "name": "too far",
            "steps": [
                {
                    "step": "set_reference",
                    "reference": {"waveform": "sine", "amplitude_deg": 20, "offset_deg": 15},
                },
                {"step": "hold", "duration_s": -1},
                {"step": "record_stop"},
            ],
        },
    },
}


@router.post(
    "/api/plans/validate",
    response_model=PlanReport,
    summary="Check a plan against the bench",
    responses={422: {"description": "the body is not JSON"}},
)
def validate(
    runtime: RuntimeDep,
    # Plan for the schema and the docs; any JSON is accepted and judged by the report
    body: Annotated[Plan | Any, Body(openapi_examples=BODY_EXAMPLES)],
) -> PlanReport:
    """Expand the plan's repeats and sweeps and check every concrete step against the bench's
    limits and devices; every problem is listed with its path (and the parameter values that
    led there), not the first only."""
    if isinstance(body, bytes):  # FastAPI hands over a body it could not read as JSON
        raise HTTPException(422, "the body must be a JSON plan (content-type application/json)")
    return validate_plan(body, runtime.bench)
