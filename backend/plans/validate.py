"""Validation of a plan against a bench before anything moves (issue 9, deliverable 1).

``validate_plan`` never stops at the first problem. It reports, in this order:

1. structure: every pydantic error of the plan, each with its path (``steps[2].duration_s``);
   the top-level steps that do parse are still expanded and checked;
2. expansion: repeats and sweeps unrolled to concrete steps with their parameter values
   (``expand``, what a run engine executes); unknown ``$parameters``, empty sweeps, nesting
   deeper than ``MAX_DEPTH``, and more than ``MAX_STEPS`` concrete steps (counted before
   unrolling where the counts are literal, so a huge plan is a problem, never a hang);
3. the bench: each concrete step against the bench's limits and devices, in order (a
   recording must be started before it is stopped, a wait for the angle needs a reference).

A problem's ``path`` names the concrete step where expansion gave it one, with the parameter
values that led there: ``steps[2].sweep(angle=30).steps[0].reference.offset_deg``; the same
problem in several passes is listed once with its ``count``. Warnings (the plan runs, but
perhaps not as meant) do not make a plan invalid.

The estimated duration is an upper bound: holds, ramps and references that come to rest
(``cycles`` x period), moves at their speed from where the plan last left the axis (from home
at first), calibrations, homing and waits at their timeouts. A wait for an operator without a
timeout has no bound: its path is listed in ``open_ended``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from backend.config import Bench, FbgShapeEstimatorConfig, format_loc, line_for
from backend.control.references import ReferenceSpec
from backend.control.sysid import design_chirp
from backend.plans.model import (
    STEP_ADAPTER,
    STEP_KINDS,
    Action,
    CalibrateStep,
    EventStep,
    HoldStep,
    HomeStep,
    InsertStep,
    LineIndex,
    Plan,
    PlanFileError,
    RampStep,
    RecordStartStep,
    RecordStopStep,
    RepeatStep,
    SetReferenceStep,
    SpinStep,
    SweepStep,
    SysidOptions,
    WaitAngleStep,
    WaitOperatorStep,
    is_param,
    parse_plan_text,
    read_plan_file,
    substitutable_fields,
)
from hardware.protocols import DeviceKind

MAX_STEPS = 100_000  # concrete steps: a day of 1 s holds, far beyond an overnight sweep
MAX_DEPTH = 16  # nested repeats and sweeps
MAX_PROBLEMS = 500  # listed; the rest are counted in one last problem
MAX_COMBINATIONS = 1000  # listed in the report
SYSID_TAIL_S = 0.5  # SysidPlan.tail_s: recorded after the sweep ends

ProblemCode = Literal[
    "file",
    "structure",
    "parameter",
    "sweep",
    "size",
    "limit",
    "axis",
    "device",
    "recording",
    "wait",
    "calibration",
]
Loc = tuple[int | str, ...]


class Problem(BaseModel):
    """One thing wrong with a plan: where (``path``, and ``line`` in its file when known),
    what and why (``message``, with the limit it breaks), and its kind (``code``)."""

    model_config = ConfigDict(frozen=True)

    path: str = Field(description="'' for the plan as a whole")
    message: str
    code: ProblemCode
    line: int | None = None
    count: int = Field(1, description="concrete steps with this problem; path names the first")


class PlanReport(BaseModel):
    """The verdict on a plan for one bench. ``ok``: no problems (warnings allowed)."""

    model_config = ConfigDict(frozen=True)

    ok: bool
    name: str | None = Field(None, description="the plan's name, if it has one")
    bench: str = Field(description="the bench file's name")
    problems: list[Problem]
    warnings: list[Problem]
    step_count: int = Field(description="concrete steps after expansion")
    estimated_duration_s: float = Field(description="an upper bound; see open_ended")
    open_ended: list[str] = Field(description="steps without a bound on their duration")
    parameters: dict[str, list[float]] = Field(description="each sweep parameter, its values")
    combination_count: int = Field(description="distinct parameter combinations")
    combinations: list[dict[str, float]] = Field(
        description=f"the combinations in run order (the first {MAX_COMBINATIONS})"
    )


@dataclass(frozen=True)
class ConcreteStep:
    """A step as the run engine executes it: no repeat or sweep, every ``$parameter``
    substituted. ``path``: where expansion put it (``steps[1].repeat(2).steps[0]``); ``loc``:
    the step's place in the plan as written; ``params``: the values in scope (read only)."""

    path: str
    loc: Loc
    step: Action
    params: dict[str, float] = field(default_factory=dict)


class PlanError(Exception):
    """``expand`` was given a plan that does not expand; ``problems`` says why."""

    def __init__(self, problems: Sequence[Problem]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(f"{p.path}: {p.message}" for p in self.problems))


# -- problems ------------------------------------------------------------------------------
@dataclass
class _Found:
    path: str
    line: int | None
    count: int = 1


class _Problems:
    """Problems and warnings, each listed once per place in the plan and message."""

    def __init__(self, lines: LineIndex | None) -> None:
        self.lines = lines or {}
        self._found: dict[tuple[bool, Loc, ProblemCode, str], _Found] = {}

    def add(
        self,
        path: str,
        loc: Loc,
        code: ProblemCode,
        message: str,
        warning: bool = False,
        line: int | None = None,
    ) -> None:
        key = (warning, loc, code, message)
        if key in self._found:
            self._found[key].count += 1
        else:
            where = line if line is not None or not loc else line_for(self.lines, loc)
            self._found[key] = _Found(path, where)

    def _listed(self, warning: bool) -> list[Problem]:
        items = [(key, f) for key, f in self._found.items() if key[0] is warning]
        out = [
            Problem(path=f.path, message=message, code=code, line=f.line, count=f.count)
            for (_, _, code, message), f in items[:MAX_PROBLEMS]
        ]
        rest = items[MAX_PROBLEMS:]
        if rest:
            out.append(
                Problem(
                    path="",
                    message=f"... and {len(rest)} more not listed",
                    code=rest[0][0][2],
                    count=sum(f.count for _, f in rest),
                )
            )
        return out

    @property
    def problems(self) -> list[Problem]:
        return self._listed(False)

    @property
    def warnings(self) -> list[Problem]:
        return self._listed(True)

    def any(self) -> bool:
        return any(not w for w, *_ in self._found)


def _clean_loc(loc: Sequence[int | str]) -> Loc:
    """A pydantic error location as a path in the plan: without the union tags pydantic puts
    after a step's index (its kind) and after ``reference`` (spec or template)."""
    out: list[int | str] = []
    prev: int | str | None = None
    for part in loc:
        if isinstance(part, str) and (
            (isinstance(prev, int) and part in STEP_KINDS)
            or (prev == "reference" and part in ("spec", "template"))
        ):
            continue
        out.append(part)
        prev = part
    return tuple(out)


def _error_message(err: Any) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    loc = err["loc"]
    if kind == "extra_forbidden" and loc:
        return f"unknown field {loc[-1]!r} (check its spelling and indentation)"
    if kind == "missing":
        return "required, missing"
    if kind == "union_tag_not_found" and ctx.get("discriminator") == "'step'":
        return f"a step needs 'step': its kind, one of {', '.join(STEP_KINDS)}"
    if kind == "union_tag_invalid" and ctx.get("discriminator") == "'step'":
        return f"unknown step kind {ctx.get('tag')!r} (kinds: {', '.join(STEP_KINDS)})"
    message = str(err["msg"])
    value = err.get("input")
    if not isinstance(value, dict | list | tuple | BaseModel):
        got = repr(value)
        message += f" (got {got if len(got) <= 80 else got[:77] + '...'})"
    return message


def _structure(exc: ValidationError, problems: _Problems, prefix: str = "", base: Loc = ()) -> None:
    errors = exc.errors()
    for err in errors:
        if err["type"] == "too_short" and any(
            len(other["loc"]) > len(err["loc"]) and other["loc"][: len(err["loc"])] == err["loc"]
            for other in errors
        ):
            continue  # pydantic counts only the items that passed: the items' errors say why
        loc = (*base, *_clean_loc(err["loc"]))
        tail = format_loc(_clean_loc(err["loc"]))
        path = f"{prefix}.{tail}" if prefix and tail else prefix or tail
        problems.add(path, loc, "structure", _error_message(err))


# -- parsing -------------------------------------------------------------------------------
# kinds of step that change what later steps are checked against (the recording, the
# reference); when one of them does not parse, those checks would guess, and are left out
_STATEFUL = frozenset(
    {"set_reference", "ramp", "record_start", "record_stop", "calibrate", "repeat", "sweep"}
)


@dataclass
class _Parsed:
    name: str | None
    steps: list[tuple[int, Any]]  # (index in the plan, the step) for the steps that parse
    complete: bool  # no step that the order-dependent checks follow was left out


def _parse(data: Any, problems: _Problems) -> _Parsed:
    if isinstance(data, Plan):
        return _Parsed(data.name, list(enumerate(data.steps)), True)
    try:
        plan = Plan.model_validate(data)
    except ValidationError as exc:
        _structure(exc, problems)
    else:
        return _Parsed(plan.name, list(enumerate(plan.steps)), True)
    # salvage: the steps that parse on their own are still expanded and checked
    raw = data.get("steps") if isinstance(data, dict) else None
    name = data.get("name") if isinstance(data, dict) else None
    if not isinstance(raw, list):
        return _Parsed(name if isinstance(name, str) else None, [], False)
    good: list[tuple[int, Any]] = []
    in_order = True
    for i, item in enumerate(raw):
        try:
            good.append((i, STEP_ADAPTER.validate_python(item)))
        except ValidationError:  # reported above, with the plan's errors
            kind = item.get("step") if isinstance(item, dict) else None
            in_order = in_order and kind not in _STATEFUL
    return _Parsed(name if isinstance(name, str) else None, good, in_order)


# -- expansion -----------------------------------------------------------------------------
def _static_size(steps: Sequence[Any]) -> int | None:
    """Concrete steps these expand to, or None where a repeat's ``times`` is a parameter."""
    total = 0
    for s in steps:
        if isinstance(s, RepeatStep | SweepStep):
            inner = _static_size(s.steps)
            if inner is None:
                return None
            if isinstance(s, RepeatStep):
                if isinstance(s.times, str):
                    return None
                total += s.times * inner
            else:
                total += math.prod(len(v) for v in s.over.values()) * inner
        else:
            total += 1
    return total


def _number(value: float) -> float:
    """A parameter's value as it goes into a field: whole numbers as ints, so that an integer
    field (``times``, ``cycles``) takes ``3.0``."""
    return int(value) if float(value).is_integer() else value


def _has_params(model: BaseModel) -> bool:
    marked = substitutable_fields(type(model))
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel) and _has_params(value):
            return True
        if name in marked and is_param(value):
            return True
    return False


def _substitute(
    model: BaseModel, scope: Mapping[str, float], used: set[str]
) -> tuple[dict[str, Any], list[tuple[Loc, str]]]:
    """``model``'s fields with every parameter replaced by its value in ``scope``; and the
    parameters that are not in scope, with their field."""
    out: dict[str, Any] = {}
    missing: list[tuple[Loc, str]] = []
    marked = substitutable_fields(type(model))
    for name in type(model).model_fields:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            out[name], inner = _substitute(value, scope, used)
            missing += [((name, *loc), p) for loc, p in inner]
        elif name in marked and isinstance(value, str) and is_param(value):
            param = value[1:]
            used.add(param)
            if param in scope:
                out[name] = _number(scope[param])
            else:
                missing.append(((name,), param))
        else:
            out[name] = value
    return out, missing


class _TooManyStepsError(Exception):
    pass


@dataclass
class _Expansion:
    problems: _Problems
    max_steps: int
    steps: list[ConcreteStep] = field(default_factory=list)
    parameters: dict[str, dict[float, None]] = field(default_factory=dict)  # ordered sets
    defined: dict[str, tuple[str, Loc]] = field(default_factory=dict)  # param -> first sweep
    used: set[str] = field(default_factory=set)
    visited: int = 0  # steps walked, repeats and sweeps included
    _plain: dict[int, bool] = field(default_factory=dict)  # id(step) -> has no parameters

    def run(self, steps: Sequence[tuple[int, Any]]) -> bool:
        """Expand ``steps`` (index in the plan, step); whether all of them were expanded."""
        kept = self._within_bound(steps)
        complete = len(kept) == len(steps)
        try:
            self._walk(kept, "", (), {}, 0)
        except _TooManyStepsError:
            complete = False
            self.problems.add(
                "steps",
                ("steps",),
                "size",
                f"unrolling the plan's repeats and sweeps goes beyond the bound of "
                f"{self.max_steps:,} concrete steps: split it into several plans",
            )
        for name, (path, loc) in self.defined.items():
            if name not in self.used:
                self.problems.add(
                    path,
                    loc,
                    "parameter",
                    f"parameter {name!r} is swept but no step uses ${name}",
                    warning=True,
                )
        return complete

    def _within_bound(self, steps: Sequence[tuple[int, Any]]) -> list[tuple[int, Any]]:
        """``steps`` less the largest of them while their literal count exceeds the bound
        (each left out is a problem): the others are still expanded and checked."""
        sizes = {i: _static_size([s]) for i, s in steps}
        total = sum(n or 1 for n in sizes.values())
        if total <= self.max_steps:
            return list(steps)
        dropped: list[int] = []
        for i in sorted(sizes, key=lambda i: sizes[i] or 0, reverse=True):
            if total <= self.max_steps:
                break
            total -= sizes[i] or 1
            dropped.append(i)
        whole = sum(n or 1 for n in sizes.values())
        for i in sorted(dropped):
            self.problems.add(
                f"steps[{i}]",
                ("steps", i),
                "size",
                f"expands to {sizes[i]:,} concrete steps (the plan to {whole:,}), beyond the "
                f"bound of {self.max_steps:,}: split it into several plans (not checked "
                "further)",
            )
        return [(i, s) for i, s in steps if i not in dropped]

    def _walk(
        self,
        steps: Sequence[tuple[int, Any]],
        prefix: str,
        base: Loc,
        scope: dict[str, float],
        depth: int,
    ) -> None:
        for i, step in steps:
            self.visited += 1  # a bound on the work, also where nothing comes of it
            if self.visited > 2 * self.max_steps:
                raise _TooManyStepsError
            path, loc = f"{prefix}steps[{i}]", (*base, "steps", i)
            if isinstance(step, RepeatStep | SweepStep):
                if depth >= MAX_DEPTH:
                    self.problems.add(
                        path,
                        loc,
                        "size",
                        f"repeats and sweeps nested more than {MAX_DEPTH} deep",
                    )
                    continue
                if isinstance(step, RepeatStep):
                    self._repeat(step, path, loc, scope, depth)
                else:
                    self._sweep(step, path, loc, scope, depth)
            else:
                self._action(step, path, loc, scope)

    def _repeat(
        self, step: RepeatStep, path: str, loc: Loc, scope: dict[str, float], depth: int
    ) -> None:
        times = step.times
        if isinstance(times, str):
            resolved = self._times(times, path, loc, scope)
            if resolved is None:
                return
            times = resolved
        for k in range(times):
            inner = {**scope, step.index: float(k)}
            self._walk(list(enumerate(step.steps)), f"{path}.repeat({k}).", loc, inner, depth + 1)

    def _times(self, ref: str, path: str, loc: Loc, scope: Mapping[str, float]) -> int | None:
        """A repeat's ``times`` given as a parameter, or None (and the problem)."""
        param = ref[1:]
        self.used.add(param)
        where, at = f"{path}.times", (*loc, "times")
        if param not in scope:
            known = ", ".join(f"${n}" for n in sorted(scope)) or "none"
            self.problems.add(
                where,
                at,
                "parameter",
                f"unknown parameter {ref}: no enclosing sweep or repeat "
                f"defines it (in scope: {known})",
            )
            return None
        value = scope[param]
        if not (float(value).is_integer() and value >= 1):
            self.problems.add(
                where,
                at,
                "parameter",
                f"{ref} is {value:g}: a repeat runs a whole number >= 1 of times",
            )
            return None
        return int(value)

    def _sweep(
        self, step: SweepStep, path: str, loc: Loc, scope: dict[str, float], depth: int
    ) -> None:
        empty = [n for n, values in step.over.items() if not values]
        for name in empty:
            self.problems.add(
                f"{path}.over.{name}",
                (*loc, "over", name),
                "sweep",
                f"the sweep over {name!r} has no values: its steps would never run",
            )
        for name, values in step.over.items():
            self.defined.setdefault(name, (path, (*loc, "over", name)))
            self.parameters.setdefault(name, {}).update(dict.fromkeys(values))
        if empty:
            return
        names = list(step.over)
        for combo in itertools.product(*(step.over[n] for n in names)):
            label = ", ".join(f"{n}={v:g}" for n, v in zip(names, combo, strict=True))
            inner = {**scope, **dict(zip(names, combo, strict=True))}
            self._walk(
                list(enumerate(step.steps)), f"{path}.sweep({label}).", loc, inner, depth + 1
            )

    def _action(self, step: Any, path: str, loc: Loc, scope: dict[str, float]) -> None:
        concrete = self._concrete(step, path, loc, scope)
        if concrete is None:
            return
        if len(self.steps) >= self.max_steps:
            raise _TooManyStepsError
        self.steps.append(ConcreteStep(path, loc, concrete, dict(scope)))

    def _concrete(self, step: Any, path: str, loc: Loc, scope: Mapping[str, float]) -> Any:
        """``step`` with its parameters substituted and validated again; None if that fails
        (the problems are reported at the concrete path)."""
        plain = self._plain.get(id(step))
        if plain is None:
            plain = self._plain[id(step)] = not _has_params(step)
        if plain:
            return step
        data, missing = _substitute(step, scope, self.used)
        for field_loc, param in missing:
            known = ", ".join(f"${n}" for n in sorted(scope)) or "none"
            self.problems.add(
                f"{path}.{format_loc(field_loc)}",
                (*loc, *field_loc),
                "parameter",
                f"unknown parameter ${param}: no enclosing sweep or repeat defines it "
                f"(in scope: {known})",
            )
        if missing:
            return None
        try:
            return type(step).model_validate(data)
        except ValidationError as exc:
            _structure(exc, self.problems, path, loc)
            return None


def expand(plan: Plan, max_steps: int = MAX_STEPS) -> list[ConcreteStep]:
    """The concrete steps of ``plan`` in run order; ``PlanError`` if it does not expand
    (an unknown parameter, a substituted value out of bounds, an empty sweep, too many
    steps). The bench is not consulted: ``validate_plan`` does that."""
    problems = _Problems(None)
    expansion = _Expansion(problems, max_steps)
    expansion.run(list(enumerate(plan.steps)))
    if problems.any():
        raise PlanError(problems.problems)
    return expansion.steps


# -- the bench -----------------------------------------------------------------------------
def _axis_speed_limit(params: Any) -> float | None:
    """The fastest the axis can move (units/s): the motor's top speed through the gearhead
    and the screw (``hardware.epos4.units``)."""
    geometry = getattr(params, "geometry", None)
    rpm = getattr(params, "max_motor_speed_rpm", None)
    if geometry is None or rpm is None:
        return None
    return float(geometry.speed_from_rpm(rpm))


def _home_of(params: Any) -> float:
    homing = getattr(params, "homing", None)
    return float(getattr(homing, "home_position", 0.0))


class _Checker:
    """Walks the concrete steps in order with what the bench will be doing: the recording,
    the reference, where each axis was left."""

    def __init__(self, bench: Bench, problems: _Problems, in_order: bool) -> None:
        self.bench = bench
        self.problems = problems
        self.in_order = in_order  # every step parsed: order-dependent checks hold
        self.limit_deg = bench.file.controller.limits.bend_deg
        self.recording: ConcreteStep | None = None  # the record_start of the running one
        self.sessions: dict[str, str] = {}
        self.reference = False  # a reference (or ramp) is being followed
        self.positions: dict[str, float] = {}
        self.duration_s = 0.0
        self.open_ended: list[str] = []
        self._chirps: dict[tuple[Any, ...], str | ReferenceSpec] = {}

    def problem(
        self, c: ConcreteStep, fld: Loc, code: ProblemCode, msg: str, warning: bool = False
    ) -> None:
        path = f"{c.path}.{format_loc(fld)}" if fld else c.path
        self.problems.add(path, (*c.loc, *fld), code, msg, warning)

    def run(self, steps: Sequence[ConcreteStep]) -> None:
        for c in steps:
            self._check(c)
        if self.recording is not None and self.in_order:
            self.problem(
                self.recording,
                (),
                "recording",
                "this recording is never stopped: the run engine stops it when the plan ends",
                warning=True,
            )

    def _check(self, c: ConcreteStep) -> None:
        s = c.step
        if isinstance(s, SetReferenceStep):
            self._reference(c, s)
        elif isinstance(s, HoldStep):
            self.duration_s += float(s.duration_s)
        elif isinstance(s, RampStep):
            if abs(float(s.to_deg)) > self.limit_deg:
                self.problem(
                    c, ("to_deg",), "limit", self._beyond(abs(float(s.to_deg)), "ramps to")
                )
            self.duration_s += float(s.duration_s)
            self.reference = True
        elif isinstance(s, InsertStep):
            self._move(c, "insertion", float(s.depth_mm), s.speed_mm_s, "depth_mm", "mm")
        elif isinstance(s, SpinStep):
            self._move(c, "spin", float(s.angle_deg), s.speed_deg_s, "angle_deg", "deg")
        elif isinstance(s, HomeStep):
            self._home(c, s)
        elif isinstance(s, RecordStartStep):
            self._record_start(c, s)
        elif isinstance(s, RecordStopStep):
            if self.recording is None and self.in_order:
                self.problem(
                    c,
                    (),
                    "recording",
                    "record_stop without a record_start before it: no recording is running",
                )
            self.recording = None
        elif isinstance(s, EventStep):
            if self.recording is None and self.in_order:
                self.problem(
                    c,
                    (),
                    "recording",
                    "no recording runs: the event is published, not recorded",
                    warning=True,
                )
        elif isinstance(s, CalibrateStep):
            self._calibrate(c, s)
        elif isinstance(s, WaitAngleStep):
            self._wait_angle(c, s)
        elif isinstance(s, WaitOperatorStep):
            if s.timeout_s is None:
                self.open_ended.append(c.path)
                self.problem(
                    c,
                    (),
                    "wait",
                    "waits for the operator without a timeout: the run's duration has no bound",
                    warning=True,
                )
            else:
                self.duration_s += float(s.timeout_s)

    def _beyond(self, peak_deg: float, what: str) -> str:
        # AngleController.check_reference's rule, so that the core will not refuse it mid-run
        return (
            f"{what} {peak_deg:g} deg, beyond this bench's bend limit of "
            f"{self.limit_deg:g} deg (controller.limits.bend_deg)"
        )

    def _reference(self, c: ConcreteStep, s: SetReferenceStep) -> None:
        spec = s.reference
        assert isinstance(spec, ReferenceSpec)  # expansion made it one
        if spec.peak_deg > self.limit_deg:
            if spec.waveform == "csv":
                fld: Loc = ("reference", "points")
                what = "the table reaches"
            elif spec.amplitude_deg == 0:
                fld, what = ("reference", "offset_deg"), "the reference reaches"
            elif spec.offset_deg == 0:
                fld, what = ("reference", "amplitude_deg"), "the reference reaches"
            else:
                fld = ("reference",)
                what = (
                    f"|offset| {abs(spec.offset_deg):g} + amplitude {spec.amplitude_deg:g} reaches"
                )
            self.problem(c, fld, "limit", self._beyond(spec.peak_deg, what))
        self.duration_s += spec.duration_s or 0.0
        self.reference = True

    def _move(
        self,
        c: ConcreteStep,
        role: Literal["insertion", "spin"],
        target: float,
        speed: float | str | None,
        fld: str,
        unit: str,
    ) -> None:
        name = getattr(self.bench.file.axes, role)
        if name is None:
            self.problem(
                c,
                (),
                "axis",
                f"this bench has no {role} axis (axes.{role} in "
                f"{self.bench.path.name}) for this step to move",
            )
            return
        params = self.bench.device_params.get(name)
        lo, hi = getattr(params, "min_position", None), getattr(params, "max_position", None)
        if lo is not None and hi is not None and not lo <= target <= hi:
            self.problem(
                c,
                (fld,),
                "limit",
                f"{target:g} {unit} is beyond the {role} axis {name!r}'s "
                f"travel [{lo:g}, {hi:g}] {unit} (its min_position and max_position)",
            )
        top = _axis_speed_limit(params)
        speed_field = f"speed_{unit}_s"
        if speed is not None and top is not None and float(speed) > top:
            self.problem(
                c,
                (speed_field,),
                "limit",
                f"{float(speed):g} {unit}/s is faster than the "
                f"{role} axis {name!r} can move: {top:.3g} {unit}/s (max_motor_speed_rpm "
                "through its gearhead)",
            )
        v = float(speed) if speed is not None else getattr(params, "profile_speed", None)
        start = self.positions.get(name, _home_of(params))
        if v:
            self.duration_s += abs(target - start) / min(v, top or v)
        self.positions[name] = target

    def _home(self, c: ConcreteStep, s: HomeStep) -> None:
        devices = {d.name: d for d in self.bench.file.devices}
        motors = ", ".join(n for n, d in devices.items() if d.kind is DeviceKind.MOTOR)
        for j, name in enumerate(s.axes):
            dev = devices.get(name)
            if dev is None:
                self.problem(
                    c,
                    ("axes", j),
                    "device",
                    f"no device named {name!r} on this bench (motors: {motors})",
                )
                continue
            if dev.kind is not DeviceKind.MOTOR:
                self.problem(
                    c,
                    ("axes", j),
                    "device",
                    f"{name!r} is a {dev.kind.value}, not a motor: "
                    f"it has no home (motors: {motors})",
                )
                continue
            params = self.bench.device_params.get(name)
            homing = getattr(params, "homing", None)
            self.duration_s += float(getattr(homing, "timeout_s", 0.0))  # upper bound
            self.positions[name] = _home_of(params)

    def _record_start(self, c: ConcreteStep, s: RecordStartStep) -> None:
        if self.recording is not None and self.in_order:
            self.problem(
                c,
                (),
                "recording",
                f"nested record_start: the recording started at "
                f"{self.recording.path} is still running (record_stop it first)",
            )
        if s.name is not None:
            first = self.sessions.setdefault(s.name, c.path)
            if first != c.path:
                self.problem(
                    c,
                    ("name",),
                    "recording",
                    f"a session named {s.name!r} is started "
                    f"again (first at {first}): the core refuses an existing name; leave "
                    "name out, or start it outside the repeat or sweep",
                )
        self.recording = c

    def _calibrate(self, c: ConcreteStep, s: CalibrateStep) -> None:
        estimators = {e.name: e for e in self.bench.file.estimators}
        if s.what == "fbg_baseline":
            fbg = [n for n, e in estimators.items() if isinstance(e, FbgShapeEstimatorConfig)]
            if s.estimator is not None and s.estimator not in fbg:
                what = (
                    f"is a {estimators[s.estimator].kind} estimator"
                    if s.estimator in estimators
                    else "is not an estimator of this bench"
                )
                self.problem(
                    c,
                    ("estimator",),
                    "calibration",
                    f"{s.estimator!r} {what}: an FBG baseline "
                    f"needs an fbg_shape estimator ({', '.join(fbg) or 'none here'})",
                )
            elif s.estimator is None and not fbg:
                self.problem(
                    c,
                    (),
                    "calibration",
                    "this bench has no fbg_shape estimator: there is no "
                    "FBG needle to take a baseline of",
                )
            elif s.estimator is None and len(fbg) > 1:
                self.problem(
                    c,
                    ("estimator",),
                    "calibration",
                    f"this bench has {len(fbg)} fbg_shape "
                    f"estimators ({', '.join(fbg)}): name the one to calibrate",
                )
            self.duration_s += float(s.measuring_s)
            return
        self._sysid(c, s, estimators)

    def _sysid(self, c: ConcreteStep, s: CalibrateStep, estimators: Mapping[str, Any]) -> None:
        actuation = self.bench.file.controller.actuation
        if actuation != "position":
            self.problem(
                c,
                (),
                "calibration",
                f"this bench actuates in {actuation}: the chirp "
                "identifies the position cascade's plant (backend.experiments.identify)",
            )
        if s.estimator is not None:
            est = estimators.get(s.estimator)
            if est is None or isinstance(est, FbgShapeEstimatorConfig):
                self.problem(
                    c,
                    ("estimator",),
                    "calibration",
                    f"{s.estimator!r} is not a bend angle "
                    f"estimator of this bench ({', '.join(sorted(estimators)) or 'none'})",
                )
        opts = s.sysid or SysidOptions()
        duration_s = float(s.measuring_s)
        spec = self._chirp(opts, duration_s)
        if isinstance(spec, str):
            self.problem(c, ("sysid",), "calibration", f"the chirp cannot be run: {spec}")
        elif spec.peak_deg > self.limit_deg:
            self.problem(c, ("sysid",), "limit", self._beyond(spec.peak_deg, "the chirp reaches"))
        self.duration_s += float(opts.settle_s) + duration_s + SYSID_TAIL_S
        self.reference = False  # identification leaves the controller idle

    def _chirp(self, opts: SysidOptions, duration_s: float) -> str | ReferenceSpec:
        """The excitation ``backend.experiments.identify`` would run (``design_chirp``), or
        why it cannot be designed; cached, a repeat asks the same many times."""
        key = (*opts.model_dump().values(), duration_s)
        if key not in self._chirps:
            try:
                chirp = design_chirp(
                    self.bench.needle.kinematics,
                    self.bench.file.controller.limits.tendon_speed_mm_s,
                    float(opts.offset_deg),
                    float(opts.start_hz),
                    float(opts.end_hz),
                    duration_s,
                    amplitude_deg=None if opts.amplitude_deg is None else float(opts.amplitude_deg),
                    method=opts.method,
                    envelope=opts.envelope,
                )
                self._chirps[key] = chirp.spec
            except ValueError as exc:
                self._chirps[key] = str(exc)
        return self._chirps[key]

    def _wait_angle(self, c: ConcreteStep, s: WaitAngleStep) -> None:
        if not self.reference and self.in_order:
            self.problem(
                c,
                (),
                "wait",
                "no reference is set before it: there is nothing to be within "
                "tolerance of (set_reference or ramp first)",
            )
        settle, timeout = float(s.settle_s), float(s.timeout_s)
        if settle >= timeout:
            self.problem(
                c,
                ("timeout_s",),
                "wait",
                f"cannot be met: the angle must stay within "
                f"tolerance for settle_s {settle:g} s, and the wait gives up after {timeout:g} s",
            )
        self.duration_s += timeout


# -- the verdict ---------------------------------------------------------------------------
def _combinations(steps: Sequence[ConcreteStep]) -> Iterator[dict[str, float]]:
    seen: set[tuple[tuple[str, float], ...]] = set()
    for c in steps:
        key = tuple(sorted(c.params.items()))
        if key and key not in seen:
            seen.add(key)
            yield c.params


def validate_plan(
    data: Any, bench: Bench, max_steps: int = MAX_STEPS, lines: LineIndex | None = None
) -> PlanReport:
    """Check ``data`` (a ``Plan``, or what a file or an API body holds) against ``bench``;
    every problem found, none raised. ``lines``: the plan file's line of each key path."""
    problems = _Problems(lines)
    parsed = _parse(data, problems)
    expansion = _Expansion(problems, max_steps)
    complete = expansion.run(parsed.steps)
    checker = _Checker(bench, problems, in_order=parsed.complete and complete)
    checker.run(expansion.steps)
    return _report(parsed.name, bench, problems, expansion, checker)


def _report(
    name: str | None,
    bench: Bench,
    problems: _Problems,
    expansion: _Expansion,
    checker: _Checker,
) -> PlanReport:
    combos = list(_combinations(expansion.steps))
    return PlanReport(
        ok=not problems.any(),
        name=name,
        bench=bench.path.name,
        problems=problems.problems,
        warnings=problems.warnings,
        step_count=len(expansion.steps),
        estimated_duration_s=checker.duration_s,
        open_ended=checker.open_ended,
        parameters={n: list(values) for n, values in expansion.parameters.items()},
        combination_count=len(combos),
        combinations=combos[:MAX_COMBINATIONS],
    )


def validate_plan_file(path: Path, bench: Bench, max_steps: int = MAX_STEPS) -> PlanReport:
    """``validate_plan`` for a YAML or JSON file; problems name their lines. A file that
    cannot be read or parsed is a report with that one problem."""
    return _validate_read(lambda: read_plan_file(path), str(path), bench, max_steps)


def validate_plan_text(
    text: str, bench: Bench, as_json: bool = False, max_steps: int = MAX_STEPS
) -> PlanReport:
    """``validate_plan`` for a plan's YAML (or JSON) text, a request body's: problems name
    their lines in it."""
    return _validate_read(lambda: parse_plan_text(text, "body", as_json), "body", bench, max_steps)


def _validate_read(
    read: Callable[[], tuple[Any, LineIndex]], source: str, bench: Bench, max_steps: int
) -> PlanReport:
    try:
        data, lines = read()
    except PlanFileError as exc:
        problems = _Problems(None)
        problems.add(source, (), "file", exc.message, line=exc.line)
        checker = _Checker(bench, problems, in_order=True)
        return _report(None, bench, problems, _Expansion(problems, max_steps), checker)
    return validate_plan(data, bench, max_steps, lines)
