"""Seed 000 numbers the twin and the controller rest on (the models issue adds the rest)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from backend.config import NotchedNeedleConfig, load_needle
from backend.control.allocation import TendonAllocator
from backend.models import flexure, lead_screw
from backend.models.notched_needle import NotchedNeedle
from backend.models.tendon import BendCalibration, DisplacementPolynomial
from tests.conftest import ROOT


def _notched(name: str) -> NotchedNeedle:
    cfg = load_needle(ROOT / "configs" / "needles" / name)
    assert isinstance(cfg, NotchedNeedleConfig)
    return cfg.design()


FS1 = _notched("fs1.yaml")
FS2 = _notched("fs2.yaml")


def test_fs1_notch_angles_match_the_paper() -> None:
    # seed 000, section 2.1: 14.48 deg per notch, 86.88 deg for six notches
    assert math.degrees(FS1.notch_angle_rad) == pytest.approx(14.48, abs=0.005)
    assert math.degrees(FS1.max_bend_rad) == pytest.approx(86.88, abs=0.005)


def test_fs2_notch_angle_matches_the_paper() -> None:
    theta = flexure.notch_angle_rad(1.00, 0.80, 1.33, 0.42)
    assert math.degrees(theta) == pytest.approx(14.13, abs=0.005)


def test_notch_outside_the_tube_is_refused() -> None:
    with pytest.raises(ValueError, match="must cut into the lumen"):
        flexure.neutral_axis_mm(1.0, 0.75, 0.2)
    with pytest.raises(ValueError, match="smaller than outer"):
        flexure.neutral_axis_mm(1.0, 1.2, 1.5)


NEEDLES = pytest.mark.parametrize("needle", [FS1, FS2], ids=["FS I", "FS II"])


@NEEDLES
@given(st.floats(min_value=0.0, max_value=math.radians(80)))
def test_retraction_inverts(needle: NotchedNeedle, theta: float) -> None:
    kin = needle.kinematics
    assert kin.angle_rad(kin.retraction_mm(theta)) == pytest.approx(theta, abs=1e-9)


@NEEDLES
@given(
    st.floats(min_value=0.0, max_value=math.radians(79)), st.floats(min_value=1e-4, max_value=0.01)
)
def test_retraction_is_monotonic(needle: NotchedNeedle, theta: float, dtheta: float) -> None:
    kin = needle.kinematics
    assert kin.retraction_mm(theta + dtheta) > kin.retraction_mm(theta)


@NEEDLES
@given(st.floats(min_value=0.0, max_value=math.radians(80)), st.floats(0.0, 2.0))
def test_bending_either_way_mirrors(
    needle: NotchedNeedle, theta: float, pretension_n: float
) -> None:
    kin = needle.kinematics
    assert kin.retraction_mm(-theta) == kin.retraction_mm(theta)
    assert kin.force_n(-theta) == kin.force_n(theta)
    alloc = TendonAllocator(kin, pretension_n)
    toward, away = alloc.allocate(theta), alloc.allocate(-theta)
    # the tendons swap roles, with the same displacements and the same pulling force
    assert (away.positive_mm, away.negative_mm) == (toward.negative_mm, toward.positive_mm)
    assert away.pulling_force_n == toward.pulling_force_n
    assert toward.positive_mm >= toward.negative_mm


QUADRATIC = st.tuples(
    st.floats(-1.0, 1.0), st.floats(2.0, 20.0), st.floats(-0.5, 0.0)
)  # deg, deg/mm, deg/mm^2: positive bends over 0-3 mm, as in seed 000 Fig. 8


@settings(deadline=None)
@given(
    QUADRATIC,
    QUADRATIC,
    st.lists(st.integers(0, 30), min_size=3, max_size=12, unique=True),  # 0.1 mm steps
    st.floats(0.0, 3.0),
)
def test_calibration_of_mirrored_data_is_mirrored(
    left: tuple[float, float, float],
    right: tuple[float, float, float],
    steps: list[int],
    probe_mm: float,
) -> None:
    """Bending data taken the other way round (every angle negated) calibrates to the mirror
    image: the two directions swap their polynomials, and each signed angle flips its sign."""
    xs = 0.1 * np.array(steps, dtype=float)
    pos = np.polyval(left[::-1], xs)
    neg = -np.polyval(right[::-1], xs)
    keep_pos, keep_neg = pos > 0, neg < 0  # a bend's sign says which tendon made it
    assume(np.unique(xs[keep_pos]).size >= 3 and np.unique(xs[keep_neg]).size >= 3)
    data_x = np.concatenate([xs[keep_pos], xs[keep_neg]])
    data_deg = np.concatenate([pos[keep_pos], neg[keep_neg]])
    cal = BendCalibration.fit(data_x, data_deg)
    mirror = BendCalibration.fit(data_x, -data_deg)
    assert mirror.positive == cal.negative
    assert mirror.negative == cal.positive
    for direction in (1, -1):
        assert mirror.angle_deg(probe_mm, direction) == -cal.angle_deg(probe_mm, -direction)
    assert cal.positive.coefficients == pytest.approx(left, abs=1e-6)
    assert cal.negative.coefficients == pytest.approx(right, abs=1e-6)


def test_polynomial_fit_recovers_a_quadratic() -> None:
    x = [0.0, 0.5, 1.0, 1.5, 2.0]
    poly = DisplacementPolynomial.fit(x, [1.0 + 8.0 * v - 0.5 * v * v for v in x])
    assert poly.coefficients == pytest.approx((1.0, 8.0, -0.5))


def test_lead_screw_standard_form() -> None:
    # square thread, 22 N, 8 mm screw, f = 0.25 (seed 000's worked inputs), 1 mm lead
    t_r = lead_screw.raising_torque_nm(22.0, 8.0, 1.0, 0.25)
    expected = 22.0 * 0.004 * (1.0 + math.pi * 0.25 * 8.0) / (math.pi * 8.0 - 0.25 * 1.0)
    assert t_r == pytest.approx(expected)
    assert lead_screw.is_self_locking(2.675, 0.5, 0.25)
    assert lead_screw.lowering_torque_nm(10.0, 2.675, 0.5, 0.25) > 0.0


def test_centerline_tip_direction_matches_the_bend() -> None:
    theta = math.radians(20)
    pts = FS1.centerline_mm(theta)
    assert pts[0] == pytest.approx([0, 0, 0])
    _, heading = FS1.frame_at(0.0, theta)
    assert heading == pytest.approx(theta)
    seg = pts[-1] - pts[-2]
    assert math.atan2(seg[0], seg[2]) == pytest.approx(theta, abs=1e-9)
    assert FS1.frame_at(0.0, theta)[0] == pytest.approx(pts[-1])
