"""A plan as the client accepts it (a ``backend.plans.Plan``, a mapping, or a YAML/JSON file)
turned into the JSON body the API takes, and the bench's problems traced back to file lines.

The client does not judge the plan: the bench does (``POST /api/plans/validate``, and again
when it is queued), against its own limits and devices. A file is read here because the server
never sees the file, only its data; the line index read with it lets a refusal say
``sweep.yaml:23`` instead of a key path alone.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backend.plans import Plan, PlanFileError, PlanReport, read_plan_file
from needlebench.errors import PlanInputError

PlanLike = Plan | Mapping[str, Any] | str | os.PathLike[str]
LineIndex = dict[tuple[int | str, ...], int]

# one part of a problem's path: a key, an [index], or an expansion's mark (repeat(2), sweep(a=5))
_PART = re.compile(r"\.?(?:(?P<key>[A-Za-z_][A-Za-z0-9_]*)(?P<mark>\([^)]*\))?|\[(?P<index>\d+)\])")


@dataclass(frozen=True)
class PlanBody:
    """The plan's JSON data, where it came from (for messages) and, from a YAML file, the line
    of each key path."""

    data: Any
    source: str
    lines: LineIndex = field(default_factory=dict)


def plan_body(plan: PlanLike) -> PlanBody:
    """The body for ``plan``. A ``str`` is always a file's path (plans are never inline text);
    a ``.json`` file is JSON, any other YAML."""
    if isinstance(plan, Plan):
        return PlanBody(plan.model_dump(mode="json", exclude_unset=True), f"<plan {plan.name!r}>")
    if isinstance(plan, str | os.PathLike):
        path = Path(plan)
        try:
            data, lines = read_plan_file(path)
        except PlanFileError as exc:
            raise PlanInputError(f"plan file {exc}") from None
        return PlanBody(_json_ready(data, str(path)), str(path), lines)
    if isinstance(plan, Mapping):
        return PlanBody(_json_ready(dict(plan), "<plan mapping>"), "<plan mapping>")
    raise PlanInputError(
        f"a plan is a backend.plans.Plan, a mapping or a file path, not {type(plan).__name__}"
    )


def _json_ready(data: Any, source: str) -> Any:
    """``data`` as it will be sent, or a clear error now rather than a TypeError mid-request
    (YAML reads dates and sets; JSON has neither, nor NaN)."""
    try:
        return json.loads(json.dumps(data, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise PlanInputError(f"{source}: the plan cannot be sent as JSON: {exc}") from None


def loc_of(path: str) -> tuple[int | str, ...] | None:
    """A problem's path (``steps[1].repeat(0).steps[0].offset_deg``) as the key path in the plan
    as written (``("steps", 1, "steps", 0, "offset_deg")``); None if it does not parse."""
    loc: list[int | str] = []
    at = 0
    while at < len(path):
        m = _PART.match(path, at)
        if m is None or m.end() == at:
            return None
        at = m.end()
        if m["index"] is not None:
            loc.append(int(m["index"]))
        elif m["mark"] is None:  # repeat(2) and sweep(angle=5) are expansion, not the file's keys
            loc.append(m["key"])
    return tuple(loc)


def line_of(path: str, lines: LineIndex) -> int | None:
    """The file line of a problem's path: the deepest key of it the file has."""
    loc = loc_of(path)
    if loc is None:
        return None
    for n in range(len(loc), 0, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def with_lines(report: PlanReport, body: PlanBody) -> PlanReport:
    """``report`` with each problem and warning given its file line, where the server could not
    know it (it saw the data, not the file)."""
    if not body.lines:
        return report

    def fill(problems: list[Any]) -> list[Any]:
        return [
            p if p.line is not None else p.model_copy(update={"line": line_of(p.path, body.lines)})
            for p in problems
        ]

    return report.model_copy(
        update={"problems": fill(report.problems), "warnings": fill(report.warnings)}
    )
