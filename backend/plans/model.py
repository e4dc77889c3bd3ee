"""Experiment plans as data (issue 9): a plan is a list of steps, read from YAML or JSON files or
from API bodies, and validated against a bench before anything moves (``backend.plans.validate``).

A step is a mapping whose ``step`` field names its kind (the union's discriminator):

    set_reference  follow a reference (any ``ReferenceSpec`` waveform)
    hold           keep the current reference for a while
    ramp           from where the reference is to ``to_deg``, linearly
    insert         the insertion axis to a depth (mm)
    spin           the spin axis to an angle (deg)
    home           home motor axes, by device name
    record_start   start a recorded session
    record_stop    stop it
    event          mark an event (in the session, when one is recorded)
    calibrate      an FBG baseline (unstrained peaks) or a system identification (chirp)
    wait_angle     until the measured bend is within tolerance of the reference
    wait_operator  until an operator confirms
    repeat         the nested steps ``times`` times
    sweep          the nested steps once per combination of parameter values

Parameters. Inside a ``sweep`` or ``repeat`` the nested steps may write a parameter reference,
the string ``"$name"``, in place of a number, in exactly these fields (every other field is
literal, strings included):

- every number field of a step: ``hold.duration_s``, ``ramp.to_deg`` and ``duration_s``,
  ``insert.depth_mm`` and ``speed_mm_s``, ``spin.angle_deg`` and ``speed_deg_s``,
  ``calibrate.duration_s`` and the numbers of ``calibrate.sysid``, ``wait_angle.tolerance_deg``,
  ``timeout_s`` and ``settle_s``, ``wait_operator.timeout_s``, and ``repeat.times`` (a whole
  number);
- the scalar numbers of ``set_reference.reference`` (``amplitude_deg``, ``period_s``,
  ``offset_deg``, ``cycles``, ``chirp_start_hz``, ``chirp_end_hz``); not a csv table's
  ``points``, not a sweep's own values.

``$name`` is a parameter of an enclosing sweep (its ``over`` mapping), or the index of an
enclosing repeat, ``$repeat`` by default (0 for the first pass; ``index`` renames it so that
nested repeats can tell theirs apart). An inner definition hides an outer one of the same name.
Values are substituted at expansion and the step is then checked with the same rules as a
literal one; an unknown name is a problem of the plan, never a silent zero.

Numbers are strict: ``"5"`` (a string) and ``true`` are not numbers, and no number may be
infinite or NaN.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, get_args, get_origin

import annotated_types
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    GetCoreSchemaHandler,
    GetJsonSchemaHandler,
    Tag,
    TypeAdapter,
    create_model,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, core_schema

from backend.config import Identifier, line_index
from backend.control.references import ReferenceSpec
from backend.control.sysid import Envelope

PARAM_PATTERN = r"^\$[a-z_][a-z0-9_]*$"
_PARAM = re.compile(PARAM_PATTERN)
SESSION_NAME = r"^[A-Za-z0-9][A-Za-z0-9._\-]{0,100}$"  # what the core's recording_start takes
FBG_BASELINE_S = 2.0  # 2,000 spectra at 1 kHz: the 0.5 pm peak noise averages to ~0.01 pm
MAX_LISTED_STEPS = 10_000  # in one list of steps; repeats and sweeps make more of them
SYSID_DURATION_S = 120.0  # SysidPlan's default sweep: the damping ratio's error ~3 % (EM, air)

LineIndex = dict[tuple[int | str, ...], int]


def is_param(value: object) -> bool:
    """``value`` is a parameter reference (``"$name"``)."""
    return isinstance(value, str) and _PARAM.match(value) is not None


@dataclass(frozen=True)
class Substitutable:
    """Annotation of a number field a ``$parameter`` may stand for: the field holds a strict,
    finite number within the bounds, or a parameter reference (substituted at expansion, then
    checked against the same bounds). One error names what was expected, not one per branch."""

    integer: bool = False
    gt: float | None = None
    ge: float | None = None
    le: float | None = None

    @property
    def expected(self) -> str:
        kept = [
            f"{op} {v:g}"
            for op, v in ((">", self.gt), (">=", self.ge), ("<=", self.le))
            if v is not None
        ]
        what = "a whole number" if self.integer else "a finite number"
        return f"{what}{' ' + ' and '.join(kept) if kept else ''}, or a $parameter"

    def __get_pydantic_core_schema__(
        self, _source: Any, _handler: GetCoreSchemaHandler
    ) -> CoreSchema:
        number: CoreSchema
        if self.integer:
            number = core_schema.int_schema(
                strict=True,
                gt=None if self.gt is None else int(self.gt),
                ge=None if self.ge is None else int(self.ge),
                le=None if self.le is None else int(self.le),
            )
        else:
            number = core_schema.float_schema(
                strict=True, allow_inf_nan=False, gt=self.gt, ge=self.ge, le=self.le
            )
        return core_schema.union_schema(
            [number, core_schema.str_schema(pattern=PARAM_PATTERN)],
            mode="left_to_right",
            custom_error_type="number_or_parameter",
            custom_error_message=self.expected,
        )


def _marked(tp: Any) -> bool:
    if get_origin(tp) is Annotated:
        base, *meta = get_args(tp)
        return any(isinstance(m, Substitutable) for m in meta) or _marked(base)
    return any(_marked(a) for a in get_args(tp))


@functools.cache
def substitutable_fields(model: type[BaseModel]) -> frozenset[str]:
    """The fields of ``model`` a ``$parameter`` may stand for (optional ones too)."""
    return frozenset(
        name
        for name, info in model.model_fields.items()
        if any(isinstance(m, Substitutable) for m in info.metadata) or _marked(info.annotation)
    )


Number = Annotated[float | str, Substitutable()]
Seconds = Annotated[float | str, Substitutable(gt=0)]
SecondsOrZero = Annotated[float | str, Substitutable(ge=0)]
Positive = Annotated[float | str, Substitutable(gt=0)]
BendDeg = Annotated[float | str, Substitutable(ge=-90, le=90)]
Count = Annotated[int | str, Substitutable(integer=True, ge=1)]
SweepValue = Annotated[float, Field(strict=True, allow_inf_nan=False)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# -- the reference, with parameters --------------------------------------------------------
class _ReferenceTemplateBase(_Model):
    """A ``ReferenceSpec`` whose scalar numbers may be ``$parameters``; expansion substitutes
    them and validates the result as a ``ReferenceSpec``."""


def _template_field(info: Any) -> tuple[Any, Any]:
    """``ReferenceSpec``'s field as a template field: a scalar number becomes substitutable,
    within the same bounds; anything else is taken as it is."""
    ann = info.annotation
    if ann not in (float, int, int | None):
        return ann, info
    bounds: dict[str, float] = {}
    for m in info.metadata:
        if isinstance(m, annotated_types.Gt | annotated_types.Ge | annotated_types.Le):
            name = type(m).__name__.lower()
            bounds[name] = getattr(m, name)
    marker = Substitutable(integer=ann is not float, **bounds)
    typ: Any = Annotated[int | str, marker] if marker.integer else Annotated[float | str, marker]
    if ann == int | None:
        typ = typ | None
    return typ, Field(info.default, description=info.description)


if TYPE_CHECKING:
    ReferenceTemplate = _ReferenceTemplateBase
else:  # derived from ReferenceSpec, so that its waveforms are defined once (references.py)
    ReferenceTemplate = create_model(
        "ReferenceTemplate",
        __base__=_ReferenceTemplateBase,
        __doc__=_ReferenceTemplateBase.__doc__,
        **{n: _template_field(f) for n, f in ReferenceSpec.model_fields.items()},
    )


def _reference_tag(value: Any) -> str:
    if isinstance(value, _ReferenceTemplateBase):
        return "template"
    if isinstance(value, dict) and any(is_param(v) for v in value.values()):
        return "template"
    return "spec"


class _AnyOf:
    """JSON Schema ``anyOf`` for a union whose members overlap (a reference without parameters
    is a valid template too): ``oneOf`` would call such a body invalid."""

    def __get_pydantic_json_schema__(
        self, schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        out = dict(handler(schema))
        if "oneOf" in out:
            out["anyOf"] = out.pop("oneOf")
        return out


Reference = Annotated[
    Annotated[ReferenceSpec, Tag("spec")] | Annotated[ReferenceTemplate, Tag("template")],
    Discriminator(_reference_tag),
    _AnyOf(),
]


# -- steps ---------------------------------------------------------------------------------
class SetReferenceStep(_Model):
    """Follow ``reference`` from now on, closed loop. A reference that comes to rest (``cycles``
    given, or a csv table) is waited out: the step ends when it rests. One that runs on
    (constant, or periodic without ``cycles``) is set and the step ends at once; it goes on
    under the steps that follow (``hold``, ``wait_angle``). Its peak (|offset| + amplitude, a
    table's largest |angle|) must be within the bench's ``controller.limits.bend_deg``."""

    step: Literal["set_reference"]
    reference: Reference


class HoldStep(_Model):
    """Keep the current reference (or, with none, the bench as it is) for ``duration_s``."""

    step: Literal["hold"]
    duration_s: Seconds


class RampStep(_Model):
    """From where the reference is when the step starts to ``to_deg``, linearly over
    ``duration_s``; the reference then rests at ``to_deg``."""

    step: Literal["ramp"]
    to_deg: BendDeg
    duration_s: Seconds


class InsertStep(_Model):
    """Move the insertion axis (the bench file's ``axes.insertion``) to ``depth_mm`` from its
    home, at ``speed_mm_s`` (default: the drive's profile speed); the step ends on arrival."""

    step: Literal["insert"]
    depth_mm: Number
    speed_mm_s: Positive | None = None


class SpinStep(_Model):
    """Turn the spin axis (``axes.spin``) to ``angle_deg`` from its home, at ``speed_deg_s``
    (default: the drive's profile speed); the step ends on arrival."""

    step: Literal["spin"]
    angle_deg: Number
    speed_deg_s: Positive | None = None


class HomeStep(_Model):
    """Home these motor devices (names from the bench file's ``devices``), in order."""

    step: Literal["home"]
    axes: tuple[Identifier, ...] = Field(min_length=1)


class RecordStartStep(_Model):
    """Start recording a session (every topic, to ``server.data_dir/sessions/NAME.mcap``);
    without a name the engine names it. One recording at a time: stop it before the next."""

    step: Literal["record_start"]
    name: str | None = Field(None, pattern=SESSION_NAME)
    notes: str = Field("", max_length=2000)


class RecordStopStep(_Model):
    """Stop the running recording; ``notes`` go into its metadata."""

    step: Literal["record_stop"]
    notes: str = Field("", max_length=2000)


class EventStep(_Model):
    """Mark an event (on the ``events`` topic, recorded when a recording runs). The engine adds
    the step's parameter values, so ``label`` itself is literal text."""

    step: Literal["event"]
    label: str = Field(min_length=1, max_length=200, pattern=r"\S")
    note: str = Field("", max_length=2000)


class SysidOptions(_Model):
    """The chirp of a system identification (``backend.experiments.identify.SysidPlan``, seed
    000 section 2.4): about ``offset_deg``, sweeping ``start_hz`` to ``end_hz``."""

    offset_deg: BendDeg = 8.0
    amplitude_deg: Positive | None = Field(
        None, description="at the sweep's low end; default 3 deg, at most half the offset"
    )
    start_hz: Positive = 1.0
    end_hz: Positive = 12.0
    settle_s: SecondsOrZero = Field(2.0, description="at the offset before the sweep")
    envelope: Envelope = "rate"
    method: Literal["linear", "logarithmic"] = "logarithmic"


class CalibrateStep(_Model):
    """``fbg_baseline``: take the FBG needle's unstrained reference peaks, averaged over
    ``duration_s`` (default 2 s), from ``estimator`` (an ``fbg_shape`` estimator; default the
    bench's only one). ``sysid``: identify the observer's nominal plant from a chirp of
    ``duration_s`` (default 120 s) shaped by ``sysid``, measured by ``estimator`` (default: the
    feedback's raw sensor); the controller is idle afterwards."""

    step: Literal["calibrate"]
    what: Literal["fbg_baseline", "sysid"]
    estimator: Identifier | None = None
    duration_s: Seconds | None = None
    sysid: SysidOptions | None = Field(None, description="what: sysid only")

    @model_validator(mode="after")
    def _options(self) -> CalibrateStep:
        if self.what != "sysid" and self.sysid is not None:
            raise ValueError(f"'sysid' options belong to what: sysid, not to {self.what}")
        return self

    @property
    def measuring_s(self) -> float | str:
        if self.duration_s is not None:
            return self.duration_s
        return FBG_BASELINE_S if self.what == "fbg_baseline" else SYSID_DURATION_S


class WaitAngleStep(_Model):
    """Wait until the measured bend has stayed within ``tolerance_deg`` of the reference for
    ``settle_s``; give up (a problem of the run) after ``timeout_s``."""

    step: Literal["wait_angle"]
    tolerance_deg: Annotated[float | str, Substitutable(gt=0, le=90)]
    timeout_s: Seconds
    settle_s: SecondsOrZero = 0.0


class WaitOperatorStep(_Model):
    """Wait for an operator to confirm ``prompt`` (the console, the API); with a timeout the
    run gives up after it, without one it waits as long as it takes."""

    step: Literal["wait_operator"]
    prompt: str = Field(min_length=1, max_length=500)
    timeout_s: Seconds | None = None


class RepeatStep(_Model):
    """The nested steps ``times`` times; ``$repeat`` (or ``$<index>``) is the pass, from 0."""

    step: Literal["repeat"]
    times: Count
    index: Identifier = Field("repeat", description="the parameter naming the pass")
    steps: tuple[Step, ...] = Field(min_length=1, max_length=MAX_LISTED_STEPS)


class SweepStep(_Model):
    """The nested steps once per combination of ``over``'s values: one parameter runs through
    its list; several run through their product, in order (the first parameter slowest, the
    last fastest, like nested loops written in that order)."""

    step: Literal["sweep"]
    over: dict[Identifier, tuple[SweepValue, ...]] = Field(
        min_length=1, description="parameter name -> its values"
    )
    steps: tuple[Step, ...] = Field(min_length=1, max_length=MAX_LISTED_STEPS)


Action = (
    SetReferenceStep
    | HoldStep
    | RampStep
    | InsertStep
    | SpinStep
    | HomeStep
    | RecordStartStep
    | RecordStopStep
    | EventStep
    | CalibrateStep
    | WaitAngleStep
    | WaitOperatorStep
)
Step = Annotated[Action | RepeatStep | SweepStep, Field(discriminator="step")]
STEP_KINDS = (
    "set_reference",
    "hold",
    "ramp",
    "insert",
    "spin",
    "home",
    "record_start",
    "record_stop",
    "event",
    "calibrate",
    "wait_angle",
    "wait_operator",
    "repeat",
    "sweep",
)
RepeatStep.model_rebuild()
SweepStep.model_rebuild()


SWEEP_EXAMPLE: dict[str, Any] = {
    "name": "bend sweep",
    "description": "bend to 0, 5, ... 25 deg, hold 10 s each, recorded; 3 times",
    "steps": [
        {"step": "record_start", "name": "bend-sweep"},
        {
            "step": "repeat",
            "times": 3,
            "steps": [
                {
                    "step": "sweep",
                    "over": {"angle": [0, 5, 10, 15, 20, 25]},
                    "steps": [
                        {
                            "step": "set_reference",
                            "reference": {"waveform": "constant", "offset_deg": "$angle"},
                        },
                        {"step": "wait_angle", "tolerance_deg": 1.0, "timeout_s": 10.0},
                        {"step": "event", "label": "holding"},
                        {"step": "hold", "duration_s": 10.0},
                    ],
                }
            ],
        },
        {"step": "ramp", "to_deg": 0.0, "duration_s": 5.0},
        {"step": "record_stop"},
    ],
}
HOLD_EXAMPLE: dict[str, Any] = {
    "name": "hold 10 deg",
    "steps": [
        {"step": "set_reference", "reference": {"waveform": "constant", "offset_deg": 10.0}},
        {"step": "hold", "duration_s": 5.0},
    ],
}


class Plan(_Model):
    """An experiment: its steps in order, and what an interlock (lost feedback, an axis fault,
    tendon force, e-stop) does to the run: ``pause`` (axes hold, the operator resumes) or
    ``abort`` (safe now)."""

    model_config = ConfigDict(json_schema_extra={"examples": [SWEEP_EXAMPLE, HOLD_EXAMPLE]})

    name: str = Field(min_length=1, max_length=200)
    description: str = Field("", max_length=5000)
    steps: tuple[Step, ...] = Field(min_length=1, max_length=MAX_LISTED_STEPS)
    on_interlock: Literal["pause", "abort"] = "pause"
    metadata: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="free annotations, recorded with the run"
    )


STEP_ADAPTER: TypeAdapter[Action | RepeatStep | SweepStep] = TypeAdapter(Step)


# -- files ---------------------------------------------------------------------------------
class PlanFileError(Exception):
    """A plan file that cannot be read or parsed: ``line`` when the parser knows it."""

    def __init__(self, path: Path | str, message: str, line: int | None = None) -> None:
        self.path, self.line = path, line
        super().__init__(f"{path}{f':{line}' if line else ''}: {message}")
        self.message = message


def read_plan_file(path: Path) -> tuple[Any, LineIndex]:
    """The data of a plan file (``.json`` as JSON, anything else as YAML) and the line of
    each key path (YAML only), so that a problem can name its line."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanFileError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanFileError(path, f"cannot read: {exc}") from None
    return parse_plan_text(text, path, as_json=path.suffix.lower() == ".json")


def parse_plan_text(text: str, source: Path | str, as_json: bool) -> tuple[Any, LineIndex]:
    """The data of a plan's text (a file's, or a request body's; ``source`` names it in
    errors) and, for YAML, the line of each key path. YAML is read by PyYAML here, whoever
    wrote it: the console sends its editor's text as it is."""
    if as_json:
        try:
            return json.loads(text), {}
        except json.JSONDecodeError as exc:
            raise PlanFileError(source, f"not valid JSON: {exc.msg}", exc.lineno) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc)
        raise PlanFileError(
            source, f"not valid YAML: {problem}", mark.line + 1 if mark else None
        ) from None
    return data, line_index(text)
