"""Experiment plans over REST (issue 9): validate one against the served bench.

Validation happens here, on the web side, against the bench file the server was started with
(``runtime.bench``): nothing is asked of the bench core, nothing moves. The answer is the report
whether the plan is valid or not (``ok`` says which); only a body that is not JSON is refused
(422). A large plan takes a while to expand, so the handler runs on the worker threads, never
on the event loop.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Request

from backend.api.deps import RuntimeDep
from backend.config import Bench
from backend.plans import Plan, PlanReport, validate_plan
from backend.plans.model import HOLD_EXAMPLE, SWEEP_EXAMPLE
from backend.plans.validate import validate_plan_text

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


YAML_TYPES = frozenset({"application/yaml", "application/x-yaml", "text/yaml", "text/x-yaml"})
YAML_EXAMPLE = """name: hold 10 deg
steps:
  - step: set_reference
    reference: {waveform: constant, offset_deg: 10.0}
  - step: hold
    duration_s: 5.0
"""
# the plan as YAML text too (the console sends its editor's text as it is): documented beside
# the JSON body FastAPI describes
YAML_BODY: dict[str, Any] = {
    "requestBody": {
        "content": {
            "application/yaml": {
                "schema": {"type": "string", "description": "a plan file's text"},
                "example": YAML_EXAMPLE,
            }
        }
    }
}


def plan_report(request: Request, body: Any, bench: Bench) -> PlanReport:
    """The report on a plan body: JSON data, or YAML (or JSON) text that FastAPI handed over
    as bytes (problems then name their lines in it). Any other body is refused (422)."""
    if not isinstance(body, bytes):
        return validate_plan(body, bench)
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media not in YAML_TYPES:
        raise HTTPException(
            422, "the body must be a JSON plan (application/json) or its YAML (application/yaml)"
        )
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise HTTPException(422, "the YAML body is not UTF-8 text") from None
    return validate_plan_text(text, bench)


@router.post(
    "/api/plans/validate",
    response_model=PlanReport,
    summary="Check a plan against the bench",
    responses={422: {"description": "the body is neither a JSON plan nor YAML text"}},
    openapi_extra=YAML_BODY,
)
def validate(
    request: Request,
    runtime: RuntimeDep,
    # Plan for the schema and the docs; any JSON is accepted and judged by the report
    body: Annotated[Plan | Any, Body(openapi_examples=BODY_EXAMPLES)],
) -> PlanReport:
    """Expand the plan's repeats and sweeps and check every concrete step against the bench's
    limits and devices; every problem is listed with its path (and the parameter values that
    led there, and its line in YAML text), not the first only."""
    return plan_report(request, body, runtime.bench)
