"""Experiment plans (issue 9, deliverable 1): the model, the expansion, the checks against a
bench, and their CLI and REST entry points."""

from __future__ import annotations

import contextlib
import copy
import json
import math
import time
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import typer
from fastapi import FastAPI
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from backend.api.deps import get_runtime
from backend.api.plans import router
from backend.cli import plan as plan_cli
from backend.config import Bench, load_bench
from backend.control.references import ReferenceSpec
from backend.plans import (
    Plan,
    PlanError,
    PlanReport,
    expand,
    validate_plan,
    validate_plan_file,
)
from backend.plans.model import (
    HOLD_EXAMPLE,
    STEP_ADAPTER,
    STEP_KINDS,
    SWEEP_EXAMPLE,
    CalibrateStep,
    EventStep,
    HoldStep,
    HomeStep,
    InsertStep,
    RampStep,
    RecordStartStep,
    RecordStopStep,
    ReferenceTemplate,
    RepeatStep,
    SetReferenceStep,
    SpinStep,
    SweepStep,
    SysidOptions,
    WaitAngleStep,
    WaitOperatorStep,
    substitutable_fields,
)
from backend.plans.validate import MAX_DEPTH
from tests.conftest import ROOT

with warnings.catch_warnings():  # this starlette would rather have httpx2; httpx is what we have
    warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient

EXAMPLES = ROOT / "examples" / "plans"


@pytest.fixture(scope="module")
def sim() -> Bench:
    return load_bench(ROOT / "configs" / "sim.yaml")


@pytest.fixture(scope="module")
def steering() -> Bench:
    return load_bench(ROOT / "configs" / "sim-steering.yaml")


def plan(*steps: dict[str, Any], **top: Any) -> dict[str, Any]:
    return {"name": "test", "steps": list(steps), **top}


def const(offset: float | str) -> dict[str, Any]:
    return {"step": "set_reference", "reference": {"waveform": "constant", "offset_deg": offset}}


def found(report: PlanReport) -> set[tuple[str, str]]:
    return {(p.path, p.code) for p in report.problems}


# -- the model ------------------------------------------------------------------------------
STEPS: dict[str, tuple[dict[str, Any], type]] = {
    "set_reference": (
        {
            "step": "set_reference",
            "reference": {"waveform": "sine", "amplitude_deg": 5, "period_s": 4, "cycles": 2},
        },
        SetReferenceStep,
    ),
    "hold": ({"step": "hold", "duration_s": 2.5}, HoldStep),
    "ramp": ({"step": "ramp", "to_deg": -10, "duration_s": 3}, RampStep),
    "insert": ({"step": "insert", "depth_mm": 40, "speed_mm_s": 5}, InsertStep),
    "spin": ({"step": "spin", "angle_deg": 180}, SpinStep),
    "home": ({"step": "home", "axes": ["motor_pos", "motor_neg"]}, HomeStep),
    "record_start": ({"step": "record_start", "name": "s-1", "notes": "n"}, RecordStartStep),
    "record_stop": ({"step": "record_stop", "notes": "done"}, RecordStopStep),
    "event": ({"step": "event", "label": "mark", "note": "why"}, EventStep),
    "calibrate": ({"step": "calibrate", "what": "fbg_baseline"}, CalibrateStep),
    "wait_angle": (
        {"step": "wait_angle", "tolerance_deg": 0.5, "timeout_s": 5, "settle_s": 1},
        WaitAngleStep,
    ),
    "wait_operator": ({"step": "wait_operator", "prompt": "needle in?"}, WaitOperatorStep),
    "repeat": (
        {"step": "repeat", "times": 2, "steps": [{"step": "hold", "duration_s": 1}]},
        RepeatStep,
    ),
    "sweep": (
        {"step": "sweep", "over": {"a": [1, 2]}, "steps": [{"step": "hold", "duration_s": "$a"}]},
        SweepStep,
    ),
}


SUBSTITUTABLE = (
    ReferenceTemplate,
    HoldStep,
    RampStep,
    InsertStep,
    SpinStep,
    CalibrateStep,
    SysidOptions,
    WaitAngleStep,
    WaitOperatorStep,
    RepeatStep,
    SweepStep,
    EventStep,
    HomeStep,
    RecordStartStep,
)


def test_every_step_kind_parses() -> None:
    assert set(STEPS) == set(STEP_KINDS)
    for kind, (data, cls) in STEPS.items():
        step = STEP_ADAPTER.validate_python(data)
        assert type(step) is cls, kind
        assert step.step == kind
    sysid = STEP_ADAPTER.validate_python(
        {"step": "calibrate", "what": "sysid", "sysid": {"offset_deg": 10, "end_hz": 8}}
    )
    assert isinstance(sysid, CalibrateStep)
    assert sysid.sysid is not None
    assert sysid.sysid.end_hz == 8
    assert sysid.measuring_s == 120.0
    whole = Plan.model_validate(plan(*(d for d, _ in STEPS.values())))
    assert [s.step for s in whole.steps] == list(STEP_KINDS)
    assert whole.on_interlock == "pause"
    spec = whole.steps[0].reference  # type: ignore[union-attr]
    assert isinstance(spec, ReferenceSpec)
    assert spec.duration_s == 8.0


def test_plans_are_frozen_and_forbid_unknown_fields() -> None:
    p = Plan.model_validate(HOLD_EXAMPLE)
    with pytest.raises(ValueError, match="frozen"):
        p.name = "other"  # type: ignore[misc]
    with pytest.raises(ValueError, match="Extra inputs"):
        Plan.model_validate({**HOLD_EXAMPLE, "extra": 1})


def test_json_schema_lists_every_step_and_has_examples() -> None:
    schema = Plan.model_json_schema()
    assert schema["examples"] == [SWEEP_EXAMPLE, HOLD_EXAMPLE]
    mapping = schema["properties"]["steps"]["items"]["discriminator"]["mapping"]
    assert set(mapping) == set(STEP_KINDS)
    # a substitutable number: the number with its bounds, or a parameter reference
    hold = schema["$defs"]["HoldStep"]["properties"]["duration_s"]["anyOf"]
    assert {"type": "number", "exclusiveMinimum": 0} in hold
    assert any(b.get("pattern") == r"^\$[a-z_][a-z0-9_]*$" for b in hold)
    ref = schema["$defs"]["SetReferenceStep"]["properties"]["reference"]
    assert "anyOf" in ref  # overlapping members: oneOf would call a plain reference invalid


def test_the_substitutable_fields_are_those_the_docstring_lists() -> None:
    assert {m.__name__: sorted(substitutable_fields(m)) for m in SUBSTITUTABLE} == {
        "ReferenceTemplate": [
            "amplitude_deg", "chirp_end_hz", "chirp_start_hz", "cycles", "offset_deg", "period_s"
        ],
        "HoldStep": ["duration_s"],
        "RampStep": ["duration_s", "to_deg"],
        "InsertStep": ["depth_mm", "speed_mm_s"],
        "SpinStep": ["angle_deg", "speed_deg_s"],
        "CalibrateStep": ["duration_s"],
        "SysidOptions": ["amplitude_deg", "end_hz", "offset_deg", "settle_s", "start_hz"],
        "WaitAngleStep": ["settle_s", "timeout_s", "tolerance_deg"],
        "WaitOperatorStep": ["timeout_s"],
        "RepeatStep": ["times"],
        "SweepStep": [],
        "EventStep": [],
        "HomeStep": [],
        "RecordStartStep": [],
    }  # fmt: skip
    # an optional one is substituted like the others
    steps = expand(
        Plan.model_validate(
            plan(
                {
                    "step": "sweep",
                    "over": {"v": [2.5]},
                    "steps": [
                        {"step": "insert", "depth_mm": 1, "speed_mm_s": "$v"},
                        {"step": "wait_operator", "prompt": "go", "timeout_s": "$v"},
                        {"step": "calibrate", "what": "sysid", "sysid": {"amplitude_deg": "$v"}},
                    ],
                }
            )
        )
    )
    insert, wait, sysid = (c.step for c in steps)
    assert isinstance(insert, InsertStep)
    assert insert.speed_mm_s == 2.5
    assert isinstance(wait, WaitOperatorStep)
    assert wait.timeout_s == 2.5
    assert isinstance(sysid, CalibrateStep)
    assert sysid.sysid is not None
    assert sysid.sysid.amplitude_deg == 2.5


def test_numbers_are_strict_and_finite(sim: Bench) -> None:
    report = validate_plan(
        plan(
            {"step": "hold", "duration_s": "5"},
            {"step": "hold", "duration_s": True},
            {"step": "hold", "duration_s": math.inf},
            {"step": "ramp", "to_deg": math.nan, "duration_s": 1},
            {"step": "wait_angle", "tolerance_deg": 0, "timeout_s": -1},
            {"step": "repeat", "times": 2.5, "steps": [{"step": "hold", "duration_s": 1}]},
        ),
        sim,
    )
    assert found(report) == {
        ("steps[0].duration_s", "structure"),
        ("steps[1].duration_s", "structure"),
        ("steps[2].duration_s", "structure"),
        ("steps[3].to_deg", "structure"),
        ("steps[4].tolerance_deg", "structure"),
        ("steps[4].timeout_s", "structure"),
        ("steps[5].times", "structure"),
    }
    by_path = {p.path: p.message for p in report.problems}
    assert by_path["steps[2].duration_s"] == "a finite number > 0, or a $parameter (got inf)"
    assert by_path["steps[5].times"].startswith("a whole number >= 1, or a $parameter")


def test_structural_errors_are_all_listed_with_their_paths(sim: Bench) -> None:
    report = validate_plan(
        {
            "steps": [
                {"step": "hold", "duration": 1},
                {"step": "bogus"},
                {"duration_s": 1},
                {"step": "repeat", "times": 2, "steps": [{"step": "hold", "duration_s": -2}]},
                {"step": "set_reference", "reference": {"waveform": "square"}},
                {"step": "record_start", "name": "has space"},
                {"step": "calibrate", "what": "fbg_baseline", "sysid": {}},
            ],
            "on_interlock": "ignore",
            "colour": "red",
        },
        sim,
    )
    assert not report.ok
    paths = {p.path: p.message for p in report.problems}
    assert paths["name"] == "required, missing"
    assert paths["colour"].startswith("unknown field 'colour'")
    assert "on_interlock" in paths
    assert paths["steps[0].duration"].startswith("unknown field 'duration'")
    assert paths["steps[0].duration_s"] == "required, missing"
    assert paths["steps[1]"].startswith("unknown step kind 'bogus'")
    assert paths["steps[2]"].startswith("a step needs 'step'")
    assert paths["steps[3].steps[0].duration_s"].startswith("a finite number > 0")
    assert "steps[4].reference.waveform" in paths
    assert "steps[5].name" in paths
    assert "sysid" in paths["steps[6]"]
    assert all(p.code == "structure" for p in report.problems)


def test_bad_data_gives_a_report_never_an_exception(sim: Bench) -> None:
    bad: list[Any] = [
        None,
        [],
        "plan",
        3,
        {"name": "x", "steps": "hold"},
        {"name": "x", "steps": []},
    ]
    for data in bad:
        report = validate_plan(data, sim)
        assert not report.ok, data
        assert report.problems, data
        assert report.step_count == 0, data


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=20,
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    path=st.lists(
        st.integers(0, 5) | st.sampled_from(["steps", "over", "reference", "times"]), max_size=6
    ),
    value=json_values,
)
def test_mangled_plans_give_a_report(sim: Bench, path: list[Any], value: Any) -> None:
    """Any value put anywhere in the example sweep: a report, never an exception."""
    data: Any = copy.deepcopy(SWEEP_EXAMPLE)
    node = data
    for key in path[:-1]:
        try:
            node = node[key]
        except (KeyError, IndexError, TypeError):
            break
    with contextlib.suppress(IndexError, TypeError):
        node[path[-1] if path else "steps"] = value
    report = validate_plan(data, sim)
    assert isinstance(report, PlanReport)
    assert report.ok == (not report.problems)


# -- expansion ------------------------------------------------------------------------------
def test_expansion_order_and_substitution() -> None:
    p = Plan.model_validate(
        plan(
            {"step": "hold", "duration_s": 1},
            {
                "step": "repeat",
                "times": 2,
                "steps": [
                    {
                        "step": "sweep",
                        "over": {"a": [10, 20], "b": [1, 2, 3]},
                        "steps": [
                            {
                                "step": "set_reference",
                                "reference": {
                                    "waveform": "sine",
                                    "offset_deg": "$a",
                                    "amplitude_deg": "$b",
                                    "cycles": "$b",
                                    "period_s": 2,
                                },
                            },
                            {"step": "hold", "duration_s": "$repeat"},
                        ],
                    }
                ],
            },
        )
    )
    with pytest.raises(PlanError, match="duration_s"):  # $repeat is 0 on the first pass
        expand(p)
    p = Plan.model_validate(json.loads(json.dumps(p.model_dump()).replace('"$repeat"', '"$b"')))
    steps = expand(p)
    assert len(steps) == 1 + 2 * 6 * 2
    assert steps[0].path == "steps[0]"
    assert steps[0].params == {}
    refs = [c for c in steps if isinstance(c.step, SetReferenceStep)]
    specs = [c.step.reference for c in steps if isinstance(c.step, SetReferenceStep)]
    # the first parameter slowest, the last fastest; the repeat outside both
    assert [(c.params["repeat"], c.params["a"], c.params["b"]) for c in refs] == [
        (r, a, b) for r in (0, 1) for a in (10, 20) for b in (1, 2, 3)
    ]
    first = refs[0]
    assert first.path == "steps[1].repeat(0).steps[0].sweep(a=10, b=1).steps[0]"
    assert first.loc == ("steps", 1, "steps", 0, "steps", 0)
    spec = specs[0]
    assert isinstance(spec, ReferenceSpec)
    assert (spec.offset_deg, spec.amplitude_deg, spec.cycles, spec.period_s) == (10, 1, 1, 2)
    last = specs[-1]
    assert isinstance(last, ReferenceSpec)
    assert (last.offset_deg, last.cycles) == (20, 3)
    holds = [c.step for c in steps[1:] if isinstance(c.step, HoldStep)]
    assert [h.duration_s for h in holds[:3]] == [1, 2, 3]


def test_repeat_index_names_and_times_from_a_parameter() -> None:
    p = Plan.model_validate(
        plan(
            {
                "step": "sweep",
                "over": {"n": [1, 3]},
                "steps": [
                    {
                        "step": "repeat",
                        "times": "$n",
                        "index": "outer",
                        "steps": [
                            {
                                "step": "repeat",
                                "times": 2,
                                "steps": [{"step": "ramp", "to_deg": "$outer", "duration_s": 1}],
                            }
                        ],
                    }
                ],
            }
        )
    )
    steps = expand(p)
    assert [(c.params["n"], c.params["outer"], c.params["repeat"]) for c in steps] == [
        (1, 0, 0), (1, 0, 1), (3, 0, 0), (3, 0, 1), (3, 1, 0), (3, 1, 1), (3, 2, 0), (3, 2, 1)
    ]  # fmt: skip
    assert [c.step.to_deg for c in steps if isinstance(c.step, RampStep)][-1] == 2
    assert steps[-1].path == "steps[0].sweep(n=3).steps[0].repeat(2).steps[0].repeat(1).steps[0]"


def test_expand_refuses_what_does_not_expand() -> None:
    p = Plan.model_validate(plan({"step": "hold", "duration_s": "$nowhere"}))
    with pytest.raises(PlanError, match=r"unknown parameter \$nowhere.*in scope: none"):
        expand(p)


def test_the_size_bound_is_a_problem_never_a_hang(sim: Bench) -> None:
    huge = {
        "step": "repeat",
        "times": 1_000_000,
        "steps": [
            {"step": "repeat", "times": 1_000_000, "steps": [{"step": "hold", "duration_s": 1}]}
        ],
    }
    t0 = time.perf_counter()
    report = validate_plan(plan(huge, {"step": "ramp", "to_deg": 40, "duration_s": 1}), sim)
    assert time.perf_counter() - t0 < 1.0
    assert ("steps[0]", "size") in found(report)
    assert "1,000,000,000,000 concrete steps" in report.problems[0].message
    assert ("steps[1].to_deg", "limit") in found(report)  # the rest is still checked
    # a count that only expansion knows (times from a parameter): stopped at the bound
    dynamic = {
        "step": "sweep",
        "over": {"n": [50, 60]},
        "steps": [{"step": "repeat", "times": "$n", "steps": [{"step": "hold", "duration_s": 1}]}],
    }
    report = validate_plan(plan(dynamic), sim, max_steps=100)
    assert found(report) == {("steps", "size")}
    assert report.step_count == 100
    with pytest.raises(PlanError, match="beyond the bound of 100 concrete steps"):
        expand(Plan.model_validate(plan(dynamic)), max_steps=100)
    # the work is bounded too where nothing comes of it: a billion passes of an empty sweep
    hollow = {
        "step": "sweep",
        "over": {"n": [1e9]},
        "steps": [
            {
                "step": "repeat",
                "times": "$n",
                "steps": [{"step": "sweep", "over": {"e": []}, "steps": [const(0)]}],
            }
        ],
    }
    t0 = time.perf_counter()
    report = validate_plan(plan(hollow), sim, max_steps=1000)
    assert time.perf_counter() - t0 < 1.0
    assert ("steps", "size") in found(report)
    assert report.step_count == 0


def test_nesting_deeper_than_the_bound(sim: Bench) -> None:
    step: dict[str, Any] = {"step": "hold", "duration_s": 1}
    for _ in range(MAX_DEPTH + 4):
        step = {"step": "repeat", "times": 1, "steps": [step]}
    report = validate_plan(plan(step), sim)
    assert [p.code for p in report.problems] == ["size"]
    assert f"nested more than {MAX_DEPTH} deep" in report.problems[0].message


# -- the bench ------------------------------------------------------------------------------
def test_every_bench_problem_at_once(steering: Bench) -> None:
    data = plan(
        {"step": "record_stop"},
        {"step": "wait_angle", "tolerance_deg": 1, "timeout_s": 5},
        {
            "step": "sweep",
            "over": {"angle": [20, 30]},
            "steps": [const("$angle"), {"step": "hold", "duration_s": "$typo"}],
        },
        {
            "step": "set_reference",
            "reference": {"waveform": "sine", "offset_deg": 15, "amplitude_deg": 15},
        },
        {"step": "set_reference", "reference": {"waveform": "step", "amplitude_deg": 26}},
        {"step": "set_reference", "reference": {"waveform": "csv", "points": [[0, 0], [1, -27]]}},
        {"step": "ramp", "to_deg": -26, "duration_s": 2},
        {"step": "insert", "depth_mm": 151, "speed_mm_s": 100},
        {"step": "spin", "angle_deg": -721},
        {"step": "home", "axes": ["insertion", "em", "nope"]},
        {"step": "record_start"},
        {"step": "record_start", "name": "again"},
        {"step": "wait_angle", "tolerance_deg": 1, "timeout_s": 2, "settle_s": 2},
        {"step": "calibrate", "what": "fbg_baseline"},
        {"step": "sweep", "over": {"empty": []}, "steps": [{"step": "hold", "duration_s": 1}]},
        {"step": "record_stop"},
    )
    report = validate_plan(data, steering)
    assert not report.ok
    assert found(report) == {
        ("steps[0]", "recording"),
        ("steps[1]", "wait"),
        ("steps[2].sweep(angle=20).steps[1].duration_s", "parameter"),
        ("steps[2].sweep(angle=30).steps[0].reference.offset_deg", "limit"),
        ("steps[3].reference", "limit"),
        ("steps[4].reference.amplitude_deg", "limit"),
        ("steps[5].reference.points", "limit"),
        ("steps[6].to_deg", "limit"),
        ("steps[7].depth_mm", "limit"),
        ("steps[7].speed_mm_s", "limit"),
        ("steps[8].angle_deg", "limit"),
        ("steps[9].axes[1]", "device"),
        ("steps[9].axes[2]", "device"),
        ("steps[11]", "recording"),
        ("steps[12].timeout_s", "wait"),
        ("steps[13]", "calibration"),
        ("steps[14].over.empty", "sweep"),
    }
    msg = {p.path: p for p in report.problems}
    assert msg["steps[2].sweep(angle=30).steps[0].reference.offset_deg"].message == (
        "the reference reaches 30 deg, beyond this bench's bend limit of 25 deg "
        "(controller.limits.bend_deg)"
    )
    assert msg["steps[2].sweep(angle=20).steps[1].duration_s"].count == 2  # once per angle
    assert "$typo" in msg["steps[2].sweep(angle=20).steps[1].duration_s"].message
    assert "|offset| 15 + amplitude 15 reaches 30 deg" in msg["steps[3].reference"].message
    assert "[0, 150] mm" in msg["steps[7].depth_mm"].message
    assert "25 mm/s" in msg["steps[7].speed_mm_s"].message  # 12,000 rpm / 16 x 2 mm
    assert "[-720, 720] deg" in msg["steps[8].angle_deg"].message
    assert "'em' is a pose_tracker, not a motor" in msg["steps[9].axes[1]"].message
    assert "no device named 'nope'" in msg["steps[9].axes[2]"].message
    assert "still running" in msg["steps[11]"].message
    assert "settle_s 2 s" in msg["steps[12].timeout_s"].message
    assert "no fbg_shape estimator" in msg["steps[13]"].message
    assert {(w.path, w.code) for w in report.warnings} == {("steps[14]", "parameter")}


def test_axes_the_bench_does_not_have(sim: Bench) -> None:
    report = validate_plan(
        plan({"step": "insert", "depth_mm": 10}, {"step": "spin", "angle_deg": 90}), sim
    )
    assert found(report) == {("steps[0]", "axis"), ("steps[1]", "axis")}
    assert "no insertion axis (axes.insertion in sim.yaml)" in report.problems[0].message


def test_calibrations(sim: Bench, steering: Bench) -> None:
    ok = plan({"step": "calibrate", "what": "fbg_baseline", "estimator": "fbg_shape"})
    assert validate_plan(ok, sim).ok
    report = validate_plan(
        plan(
            {"step": "calibrate", "what": "fbg_baseline", "estimator": "em_angle"},
            {"step": "calibrate", "what": "sysid", "estimator": "fbg_shape"},
            {"step": "calibrate", "what": "sysid", "sysid": {"start_hz": 5, "end_hz": 2}},
            {"step": "calibrate", "what": "sysid", "sysid": {"offset_deg": 24, "amplitude_deg": 3}},
            {"step": "calibrate", "what": "sysid", "sysid": {"offset_deg": 10}, "duration_s": 30},
        ),
        sim,
    )
    assert found(report) == {
        ("steps[0].estimator", "calibration"),
        ("steps[1].estimator", "calibration"),
        ("steps[2].sysid", "calibration"),
        ("steps[3].sysid", "limit"),
    }
    assert "the sweep must rise" in report.problems[2].message
    assert "27 deg" in report.problems[3].message
    # settle 2 s + the sweep + the 0.5 s tail, for each of the four that design a chirp
    assert report.estimated_duration_s == pytest.approx(2.0 + 4 * 122.5 - 120 + 30)
    # the controller is idle after an identification: a wait for the angle has nothing to wait for
    after = validate_plan(
        plan(
            const(5),
            {"step": "calibrate", "what": "sysid"},
            {"step": "wait_angle", "tolerance_deg": 1, "timeout_s": 5},
        ),
        sim,
    )
    assert found(after) == {("steps[2]", "wait")}
    assert not validate_plan(plan({"step": "calibrate", "what": "fbg_baseline"}), steering).ok


def test_session_names_once_per_plan(sim: Bench) -> None:
    report = validate_plan(
        plan(
            {
                "step": "repeat",
                "times": 3,
                "steps": [{"step": "record_start", "name": "same"}, {"step": "record_stop"}],
            }
        ),
        sim,
    )
    assert found(report) == {("steps[0].repeat(1).steps[0].name", "recording")}
    assert report.problems[0].count == 2
    unnamed = plan(
        {"step": "repeat", "times": 3, "steps": [{"step": "record_start"}, {"step": "record_stop"}]}
    )
    assert validate_plan(unnamed, sim).ok


def test_order_checks_stay_quiet_when_a_step_they_follow_does_not_parse(sim: Bench) -> None:
    """A record_start with a bad name is reported; the record_stop after it is not a second
    (false) problem. Steps that do parse are still checked against the bench."""
    report = validate_plan(
        plan(
            {"step": "record_start", "name": "bad name"},
            {"step": "ramp", "to_deg": 40, "duration_s": 1},
            {"step": "record_stop"},
        ),
        sim,
    )
    assert found(report) == {("steps[0].name", "structure"), ("steps[1].to_deg", "limit")}
    # a broken step that follows nothing: the order checks still run
    report = validate_plan(plan({"step": "hold", "duration_s": -1}, {"step": "record_stop"}), sim)
    assert found(report) == {("steps[0].duration_s", "structure"), ("steps[1]", "recording")}


def test_estimated_duration_is_an_upper_bound(steering: Bench) -> None:
    report = validate_plan(
        plan(
            {"step": "hold", "duration_s": 5},
            {"step": "ramp", "to_deg": 10, "duration_s": 2},
            {
                "step": "set_reference",
                "reference": {"waveform": "sine", "amplitude_deg": 5, "period_s": 4, "cycles": 3},
            },
            const(5),  # runs on: takes no time itself
            {"step": "wait_angle", "tolerance_deg": 1, "timeout_s": 10},
            {"step": "insert", "depth_mm": 50, "speed_mm_s": 5},  # from home, 0 mm
            {"step": "insert", "depth_mm": 30},  # at the drive's profile speed, 10 mm/s
            {"step": "spin", "angle_deg": 180},  # 90 deg/s
            {"step": "home", "axes": ["insertion"]},  # its homing timeout, 30 s
            {"step": "wait_operator", "prompt": "ok?", "timeout_s": 7},
            {"step": "wait_operator", "prompt": "really?"},
        ),
        steering,
    )
    assert report.ok, report.problems
    assert report.estimated_duration_s == pytest.approx(5 + 2 + 12 + 10 + 10 + 2 + 2 + 30 + 7)
    assert report.open_ended == ["steps[10]"]
    assert [(w.path, w.code) for w in report.warnings] == [("steps[10]", "wait")]
    assert report.step_count == 11
    assert report.combination_count == 0


def test_problems_name_their_lines_in_a_yaml_file(sim: Bench, tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text(
        "name: lines\n"
        "steps:\n"
        "  - step: hold\n"
        "    duration_s: -1\n"
        "  - step: sweep\n"
        "    over: {angle: [10, 40]}\n"
        "    steps:\n"
        "      - step: set_reference\n"
        "        reference:\n"
        "          waveform: constant\n"
        "          offset_deg: $angle\n"
    )
    report = validate_plan_file(f, sim)
    lines = {p.path: p.line for p in report.problems}
    assert lines == {
        "steps[0].duration_s": 4,
        "steps[1].sweep(angle=40).steps[0].reference.offset_deg": 11,
    }
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsteps: [\n")
    report = validate_plan_file(bad, sim)
    assert [(p.code, p.line) for p in report.problems] == [("file", 3)]
    assert validate_plan_file(tmp_path / "none.yaml", sim).problems[0].message == "no such file"
    j = tmp_path / "p.json"
    j.write_text(json.dumps(HOLD_EXAMPLE))
    assert validate_plan_file(j, sim).ok


# -- the examples ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("example", "config", "count"),
    [
        ("sweep.yaml", "sim.yaml", 2 + 5 * 6 * 4 + 1),
        ("hold.yaml", "sim.yaml", 7),
        ("hold.yaml", "sim-steering.yaml", 7),
        ("steering-depths.yaml", "sim-steering.yaml", 2 + 3 * (3 + 5 * 6 * 4) + 3),
    ],
)
def test_the_examples_validate_clean(example: str, config: str, count: int) -> None:
    report = validate_plan_file(EXAMPLES / example, load_bench(ROOT / "configs" / config))
    assert report.ok, report.problems
    assert report.warnings == []
    assert report.step_count == count


def test_the_issues_sweep_to_30_deg_is_refused_where_it_would_go(sim: Bench) -> None:
    data = yaml_data(EXAMPLES / "sweep.yaml")
    data["steps"][1]["steps"][0]["over"]["angle"].append(30)
    report = validate_plan(data, sim)
    assert found(report) == {
        ("steps[1].repeat(0).steps[0].sweep(angle=30).steps[0].reference.offset_deg", "limit")
    }
    assert report.problems[0].count == 5  # once per repeat
    assert report.parameters == {"angle": [0, 5, 10, 15, 20, 25, 30]}
    assert report.combination_count == 5 * 7


def test_the_depth_sweep_needs_the_steering_bench(sim: Bench) -> None:
    report = validate_plan_file(EXAMPLES / "steering-depths.yaml", sim)
    assert {p.code for p in report.problems} == {"device", "axis"}


def yaml_data(path: Path) -> Any:
    import yaml

    return yaml.safe_load(path.read_text())


# -- the CLI --------------------------------------------------------------------------------
def cli(*args: str) -> tuple[int, str, str]:
    root = typer.Typer()
    root.add_typer(plan_cli.app, name="plan")  # as backend.cli.build() mounts it
    result = CliRunner().invoke(root, ["plan", *args])
    return result.exit_code, result.stdout, result.stderr


def test_cli_validate_exit_codes(tmp_path: Path) -> None:
    sweep = str(EXAMPLES / "sweep.yaml")
    code, out, _ = cli("validate", sweep, "--config", str(ROOT / "configs" / "sim.yaml"))
    assert code == 0
    assert "plan 'bend sweep' on sim.yaml: valid" in out
    assert "123 concrete" in out
    assert "at most 10 min 05 s" in out
    code, out, _ = cli("validate", sweep, "--json")
    assert code == 0
    assert json.loads(out)["step_count"] == 123
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: bad\nsteps:\n  - {step: ramp, to_deg: 40, duration_s: 1}\n  - {step: record_stop}\n"
    )
    code, out, _ = cli("validate", str(bad))
    assert code == 2
    assert "2 problem(s)" in out
    assert f"{bad}:3: steps[0].to_deg: ramps to 40 deg" in out
    assert f"{bad}:4: steps[1]: record_stop without a record_start" in out
    code, out, _ = cli("validate", str(bad), "--json")
    assert code == 2
    assert len(json.loads(out)["problems"]) == 2
    code, out, _ = cli("validate", str(tmp_path / "missing.yaml"))
    assert code == 2
    assert "no such file" in out
    code, _, err = cli("validate", sweep, "--config", str(tmp_path / "nobench.yaml"))
    assert code == 2
    assert "the bench file is invalid" in err


# -- the API --------------------------------------------------------------------------------
@pytest.fixture
def client(sim: Bench) -> Any:
    app = FastAPI()
    app.include_router(router)
    app.dependency_overrides[get_runtime] = lambda: SimpleNamespace(bench=sim)
    with TestClient(app) as c:
        yield c


def test_api_validates_on_the_web_side(client: Any) -> None:
    r = client.post("/api/plans/validate", json=SWEEP_EXAMPLE)
    assert r.status_code == 200
    body = r.json()
    assert body["ok"]
    assert body["step_count"] == 75
    assert body["bench"] == "sim.yaml"
    invalid = {"name": "x", "steps": [{"step": "hold", "duration_s": -1}, const(40)]}
    r = client.post("/api/plans/validate", json=invalid)
    assert r.status_code == 200
    assert [(p["path"], p["code"]) for p in r.json()["problems"]] == [
        ("steps[0].duration_s", "structure"),
        ("steps[1].reference.offset_deg", "limit"),
    ]
    r = client.post("/api/plans/validate", json=[1, 2])  # JSON, not a plan: the report says
    assert r.status_code == 200
    assert not r.json()["ok"]
    r = client.post(
        "/api/plans/validate", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422
    r = client.post("/api/plans/validate", content=b"hold", headers={"content-type": "text/plain"})
    assert r.status_code == 422
    assert "JSON" in r.json()["detail"]


def test_api_reads_yaml_text_as_the_cli_does(client: Any) -> None:
    """The console sends its editor's text: PyYAML reads it on the server, lines and all."""
    yaml_type = {"content-type": "application/yaml"}
    text = (ROOT / "examples" / "plans" / "hold.yaml").read_text()
    r = client.post("/api/plans/validate", content=text.encode(), headers=yaml_type)
    assert r.status_code == 200, r.text
    assert r.json()["ok"]
    assert r.json()["step_count"] == 7
    broken = text.replace("offset_deg: 10.0", "offset_deg: 40.0").replace("2.0\n", "-2\n")
    r = client.post("/api/plans/validate", content=broken.encode(), headers=yaml_type)
    problems = r.json()["problems"]
    by_path = {p["path"]: p["line"] for p in problems}
    lines = text.splitlines()
    assert "offset_deg: 10.0" in lines[by_path["steps[1].reference.offset_deg"] - 1]
    assert "duration_s: 2.0" in lines[by_path["steps[5].duration_s"] - 1]
    r = client.post("/api/plans/validate", content=b"steps: [a, b\n", headers=yaml_type)
    assert r.status_code == 200
    assert r.json()["problems"][0]["message"].startswith("not valid YAML")
    assert r.json()["problems"][0]["line"] == 2
    r = client.post("/api/plans/validate", content=b"\xff\xfe", headers=yaml_type)
    assert r.status_code == 422
    assert "UTF-8" in r.json()["detail"]
    spec = client.get("/openapi.json").json()
    assert (
        "application/yaml" in spec["paths"]["/api/plans/validate"]["post"]["requestBody"]["content"]
    )


def test_api_documents_the_body_with_examples(client: Any) -> None:
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/api/plans/validate"]["post"]
    content = op["requestBody"]["content"]["application/json"]
    assert {"sweep", "hold"} <= set(content["examples"])
    assert {"$ref": "#/components/schemas/Plan"} in content["schema"]["anyOf"]
    ok = op["responses"]["200"]["content"]["application/json"]["schema"]
    assert ok == {"$ref": "#/components/schemas/PlanReport"}
    assert "SweepStep" in spec["components"]["schemas"]
