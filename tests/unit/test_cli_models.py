"""The models in the user's hands: needle show, needle ik, fit bicycle."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from backend.cli import build
from tests.conftest import ROOT
from tests.unit.test_mechanics import simulated_trials

NEEDLES = ROOT / "configs" / "needles"


def run(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(build(), list(args))
    return result.exit_code, result.stdout, result.stderr


def test_needle_show_fs1_prints_the_paper_figures() -> None:
    code, out, _ = run("needle", "show", str(NEEDLES / "fs1.yaml"), "--json")
    assert code == 0
    data = json.loads(out)
    assert round(data["notch_angle_deg"], 2) == 14.48
    assert round(data["max_bend_deg"], 2) == 86.88
    assert data["neutral_axis_mm"] == pytest.approx(0.8202, abs=1e-4)


def test_needle_show_retractions() -> None:
    code, out, _ = run("needle", "show", str(NEEDLES / "fs1.yaml"), "--theta-deg", "20", "--json")
    assert code == 0
    data = json.loads(out)
    assert data["retraction_total_mm"] > data["retraction_kinematic_mm"] > 0
    assert data["tendon_force_n"] == pytest.approx(0.2743 * 20)
    code, out, _ = run(
        "needle",
        "show",
        str(NEEDLES / "stylet.yaml"),
        "--theta-deg",
        "14.05",
        "--force-n",
        "23.75",
        "--json",
    )
    assert code == 0
    data = json.loads(out)
    assert data["retraction_total_mm"] == pytest.approx(4.67, rel=0.01)
    assert data["force_source"] == "given"


def test_needle_ik_reaches_its_target() -> None:
    code, out, _ = run(
        "needle", "ik", str(NEEDLES / "stylet.yaml"), "--target-mm", "3", "-8", "70", "--json"
    )
    assert code == 0
    data = json.loads(out)
    assert data["tip_mm"] == pytest.approx([3.0, -8.0, 70.0], abs=1e-6)
    assert data["tip_error_mm"] < 1e-9
    assert data["retraction_total_mm"] > data["retraction_kinematic_mm"]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (
            ("needle", "ik", str(NEEDLES / "stylet.yaml"), "--target-mm", "40", "-90", "30"),
            "needs more deflection",
        ),
        (
            ("needle", "ik", str(NEEDLES / "fs1.yaml"), "--target-mm", "0", "0", "50"),
            "ik solves the deflectable stylet",
        ),
        (
            ("needle", "show", str(NEEDLES / "fs1.yaml"), "--theta-deg", "95"),
            "every notch is closed",
        ),
        (
            ("needle", "show", str(NEEDLES / "stylet.yaml"), "--theta-deg", "-3"),
            "bends one way only",
        ),
        (
            ("needle", "show", str(NEEDLES / "fs1.yaml"), "--theta-deg", "5", "--force-n", "-1"),
            "non-negative",
        ),
        (("needle", "show", "no/such/needle.yaml"), "file not found"),
    ],
)
def test_impossible_values_exit_2_with_a_message(args: tuple[str, ...], fragment: str) -> None:
    code, out, err = run(*args)
    assert code == 2
    assert fragment in err
    assert "Traceback" not in out + err


def test_bad_needle_file_names_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        (NEEDLES / "fs1.yaml").read_text().replace("outer_radius_mm: 1.00", "outer_radius_mm: -1.0")
    )
    code, _, err = run("needle", "show", str(bad))
    assert code == 2
    assert "tube.outer_radius_mm" in err
    assert "greater than 0" in err


def write_csv(path: Path, trials) -> None:  # type: ignore[no-untyped-def]
    lines = ["trial,kind,spin_depth_mm,insertion_depth_mm,z_mm,y_mm"]
    for t in trials:
        spin = "" if t.spin_depth_mm is None else f"{t.spin_depth_mm}"
        lines += [
            f"{t.name},{t.kind},{spin},{t.insertion_depth_mm},{z:.3f},{y:.3f}"
            for z, y in zip(t.z_mm, t.y_mm, strict=True)
        ]
    path.write_text("\n".join(lines) + "\n")


def test_fit_bicycle_from_csv(tmp_path: Path) -> None:
    csv_path = tmp_path / "trials.csv"
    write_csv(csv_path, simulated_trials(np.random.default_rng(7)))
    code, out, _ = run("fit", "bicycle", str(csv_path), "--json")
    assert code == 0, out
    data = json.loads(out)
    assert data["curvature_per_mm"] == pytest.approx(0.0044345, rel=0.02)
    assert data["phi_deg"] is None
    assert data["l1_mm"] is None
    assert "not separately identifiable" in data["identifiability"]
    assert len(data["trials"]) == 13
    assert data["mse_mm2"] == pytest.approx(1.0, rel=0.5)
    assert data["curvature_determined"] is True
    assert 0.0 < data["curvature_std_per_mm"] < 0.02 * data["curvature_per_mm"]
    assert data["l2_mm"] == pytest.approx(20.3, abs=3.0)


HEADER = "trial,kind,spin_depth_mm,insertion_depth_mm,z_mm,y_mm\n"


def fit_json(path: Path, rows: list[str]) -> dict[str, Any]:
    """Run ``fit bicycle --json`` on a CSV of these rows; it must succeed with valid JSON."""
    path.write_text(HEADER + "\n".join(rows) + "\n")
    code, out, err = run("fit", "bicycle", str(path), "--json")
    assert code == 0, err
    assert "Traceback" not in out + err
    data = json.loads(out)  # strict JSON: no NaN or Infinity slipped through
    assert isinstance(data, dict)
    return data


def test_fit_bicycle_says_when_points_are_too_few(tmp_path: Path) -> None:
    data = fit_json(
        tmp_path / "three.csv",
        ["a,single,,100,10,0.2", "a,single,,100,50,5", "a,single,,100,90,18"],
    )
    assert data["curvature_determined"] is False
    assert data["curvature_std_per_mm"] is None  # not 0.0 as if known exactly
    assert data["curvature_per_mm"] > 0
    assert "curvature not determined: 3 points for 4 parameters" in data["identifiability"]


def test_fit_bicycle_says_when_the_curvature_sits_at_its_bound(tmp_path: Path) -> None:
    rows = [f"s{i},single,,200,{z},{0.1 * i}" for i in range(3) for z in range(10, 200, 10)]
    data = fit_json(tmp_path / "straight.csv", rows)
    assert data["curvature_determined"] is False
    assert data["curvature_std_per_mm"] is None
    assert data["tip_path_radius_std_mm"] is None
    assert "stopped at its lower bound" in data["identifiability"]


def test_fit_bicycle_reports_an_unbounded_std_as_null(tmp_path: Path) -> None:
    # each trial at two depths only: its entry offset and angle absorb any curvature, so the
    # fit's Jacobian is singular along it; the JSON says null (and why), never Infinity
    rows = [
        f"t{i},double,40,100,{z},{y + i}"
        for i in range(3)
        for z, y in ((10, 0.0), (10, 0.3), (60, 4.0), (60, 4.2))
    ]
    data = fit_json(tmp_path / "two_depths.csv", rows)
    assert data["curvature_std_per_mm"] is None
    assert data["l2_mm"] is None
    assert data["l2_std_mm"] is None
    assert "no trial has points at three or more depths" in data["identifiability"]
    # the same result for a person: no traceback, the statement printed
    code, out, err = run("fit", "bicycle", str(tmp_path / "two_depths.csv"))
    assert code == 0, err
    assert "curvature not determined" in out


@pytest.mark.parametrize(
    ("rows", "fragment"),
    [
        (  # the audit's wild.csv
            [
                "a,single,,100,-10,1e6",
                "a,single,,100,-20,-1e6",
                "a,single,,100,5000,3",
                "a,single,,100,6000,3",
            ],
            "trial 'a': 2 point(s) at z < 0",
        ),
        (
            ["a,single,,100,10,1e6", "a,single,,100,20,-1e6", "a,single,,100,30,3"],
            "trial 'a': its points span 2e+06 mm in y",
        ),
        (
            ["a,single,,100,10,1", "a,single,,100,50,2", "a,single,,100,6000,3"],
            "trial 'a': 1 point(s) beyond its insertion depth of 100 mm",
        ),
        (
            ["a,single,,100,10,1", "a,single,,100,10,2", "a,single,,100,10,3"],
            "trial 'a': all 3 points at z = 10",
        ),
    ],
)
def test_fit_bicycle_refuses_paths_no_needle_makes(
    tmp_path: Path, rows: list[str], fragment: str
) -> None:
    csv_path = tmp_path / "bad.csv"
    csv_path.write_text(HEADER + "\n".join(rows) + "\n")
    code, out, err = run("fit", "bicycle", str(csv_path), "--json")
    assert code == 2
    assert f"{csv_path}: {fragment}" in err
    assert "Traceback" not in out + err
    assert out == ""


def test_fit_bicycle_reports_every_bad_line(tmp_path: Path) -> None:
    csv_path = tmp_path / "bad.csv"
    csv_path.write_text(
        "trial,kind,spin_depth_mm,insertion_depth_mm,z_mm,y_mm\n"
        "a,single,,235,10,1.0\n"
        "a,single,,235,abc,2.0\n"
        "b,triple,,235,10,1.0\n"
        "c,double,,250,10,1.0\n"
    )
    code, _, err = run("fit", "bicycle", str(csv_path))
    assert code == 2
    assert "line 3: z_mm 'abc' is not a number" in err
    assert "line 4: kind 'triple'" in err
    assert "line 5: a double bend needs a positive spin_depth_mm" in err
    missing = tmp_path / "cols.csv"
    missing.write_text("trial,z_mm,y_mm\na,1,2\n")
    code, _, err = run("fit", "bicycle", str(missing))
    assert code == 2
    assert "missing column(s) kind, spin_depth_mm, insertion_depth_mm" in err
