"""The papers' mechanics (models issue): flexure, tendon, lead screw, stylet, bicycle model."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import viser.transforms as vtf
from hypothesis import example, given, settings
from hypothesis import strategies as st

from backend.config import StyletConfig, load_needle
from backend.control.allocation import TendonAllocator
from backend.models import lead_screw
from backend.models.bicycle import (
    BicycleParams,
    InsertionStep,
    SteeringFitError,
    SteeringTrial,
    fit_bicycle,
    planar_tip_path,
    simulate,
)
from backend.models.flexure import neutral_axis_mm
from backend.models.section import cut_tube_section
from backend.models.stylet import StyletDesign, StyletJoints, UnreachableTargetError
from backend.models.tendon import BendCalibration
from tests.conftest import ROOT

FS1 = load_needle(ROOT / "configs/needles/fs1.yaml").design()
_stylet_cfg = load_needle(ROOT / "configs/needles/stylet.yaml")
assert isinstance(_stylet_cfg, StyletConfig)
STYLET = _stylet_cfg.design()


# -- seed 000 ---------------------------------------------------------------------------------
def test_fs2_file_gives_the_paper_figures() -> None:
    fs2 = load_needle(ROOT / "configs/needles/fs2.yaml").design()
    assert round(math.degrees(fs2.notch_angle_rad), 2) == 14.13  # seed 000, section 2.1
    assert (
        round(6 * round(math.degrees(fs2.notch_angle_rad), 2), 2) == 84.78
    )  # paper multiplies rounded


@pytest.mark.parametrize(
    ("r_o", "r_i", "d"), [(1.0, 0.75, 1.68), (1.0, 0.8, 1.33), (0.7, 0.45, 0.76)]
)
def test_eq1_neutral_axis_is_the_centroid_of_the_cut_section(
    r_o: float, r_i: float, d: float
) -> None:
    section = cut_tube_section(r_o, r_i, d)
    assert section.centroid_offset_mm == pytest.approx(neutral_axis_mm(r_o, r_i, d), rel=1e-10)


def test_fs1_tendon_quantities() -> None:
    kin = FS1.kinematics
    assert kin.moment_arm_mm == pytest.approx(
        1.68 - 0.25 - 0.05
    )  # eq. 8 with the looped 0.10 mm wire
    assert kin.force_n(math.radians(20)) == pytest.approx(0.2743 * 20)  # eq. 11, theta in degrees
    assert kin.retraction_mm(math.radians(20)) == pytest.approx(
        6 * kin.moment_arm_mm * math.sin(math.radians(20) / 6)
        + kin.compliance_mm_per_n * 0.2743 * 20
    )


@given(st.floats(min_value=-math.radians(30), max_value=math.radians(30)))
def test_allocation_is_symmetric_and_never_pushes(theta: float) -> None:
    alloc = TendonAllocator(FS1.kinematics, pretension_n=0.3)
    a, b = alloc.allocate(theta), alloc.allocate(-theta)
    assert a.positive_mm == pytest.approx(b.negative_mm, abs=1e-12)
    assert a.negative_mm == pytest.approx(b.positive_mm, abs=1e-12)
    # the slack tendon keeps exactly its pretension stretch beyond its path: taut, not pushing
    slack = min(a.positive_mm, a.negative_mm)
    assert slack == pytest.approx(
        -FS1.kinematics.kinematic_mm(theta) + 0.3 * FS1.kinematics.compliance_mm_per_n
    )


def test_fig8_calibration_per_direction() -> None:
    x = np.linspace(0, 3, 13)
    left, right = 0.5 + 9.0 * x - 0.6 * x * x, 0.2 + 8.0 * x - 0.4 * x * x
    cal = BendCalibration.fit(np.concatenate([x, x]), np.concatenate([left, -right]))
    assert cal.positive.coefficients == pytest.approx((0.5, 9.0, -0.6))
    assert cal.negative.coefficients == pytest.approx((0.2, 8.0, -0.4))
    assert cal.angle_deg(1.0, -1) == pytest.approx(-(0.2 + 8.0 - 0.4))
    symmetric = BendCalibration.fit(np.concatenate([x, x]), np.concatenate([left, -left]))
    assert symmetric.positive.coefficients == pytest.approx(symmetric.negative.coefficients)


def test_lead_screw_against_the_worked_example() -> None:
    # seed 000's inputs: 22 N, 8 mm screw, f = 0.25, square thread; the paper gives no lead
    t = lead_screw.raising_torque_nm(22.0, 8.0, 1.0, 0.25)
    assert t == pytest.approx(0.02576, abs=1e-5)
    # the paper's 0.41 N m would take a 51 mm lead in the standard form
    assert lead_screw.raising_torque_nm(22.0, 8.0, 51.19, 0.25) == pytest.approx(0.41, abs=1e-3)
    # the bench spindle, M3 x 0.5 with a 30 deg flank: self-locking
    m3 = (2.675, 0.5, 0.25, math.radians(30))
    assert lead_screw.raising_torque_nm(22.0, *m3) == pytest.approx(0.010424, abs=1e-6)
    assert lead_screw.lowering_torque_nm(22.0, *m3) == pytest.approx(0.006630, abs=1e-6)
    assert lead_screw.is_self_locking(*m3)
    with pytest.raises(ValueError, match="non-negative"):
        lead_screw.raising_torque_nm(-1.0, *m3)


# -- seed 003 ---------------------------------------------------------------------------------
K_MAX = STYLET.max_kappa_per_mm
CURVATURES = st.one_of(
    st.just(0.0),  # straight: the tip on the axis, beta undetermined
    st.floats(min_value=0.0, max_value=1e-6),  # near straight, down to subnormals
    st.floats(min_value=0.0, max_value=K_MAX),
    st.just(K_MAX),  # the workspace's edge
)
WORKSPACE = st.tuples(
    st.floats(min_value=-math.pi + 1e-6, max_value=math.pi),
    CURVATURES,
    st.floats(min_value=0.0, max_value=150.0),
)


@settings(max_examples=300, deadline=None)
@given(WORKSPACE)
@example((0.3, 0.0, 0.0))
@example((-1.0, 1e-9, 150.0))
@example((math.pi, K_MAX, 0.0))
@example((2.0, K_MAX, 150.0))
def test_stylet_forward_inverse_round_trip(joints: tuple[float, float, float]) -> None:
    beta, kappa, p = joints
    target = STYLET.tip_mm(StyletJoints(beta, kappa, p))
    solved = STYLET.inverse(target)
    assert np.linalg.norm(STYLET.tip_mm(solved) - target) < 1e-9
    assert 0.0 <= solved.kappa_per_mm <= K_MAX
    assert solved.kappa_per_mm == pytest.approx(kappa, rel=1e-7, abs=1e-12)
    assert solved.insertion_mm == pytest.approx(p, abs=1e-7)
    if math.hypot(target[0], target[1]) >= np.finfo(float).tiny:  # beta shows only off the axis
        assert math.cos(solved.beta_rad - beta) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("kappa", [1e-12, 1e-10, 1e-9, 1.1e-9, 1e-8, 1e-6])
def test_stylet_forward_kinematics_is_exact_near_straight(kappa: float) -> None:
    # eqs 1-3 and 7-8 by their Taylor series in ks, whose next terms are below 1e-30 mm here
    s, a, b, p = STYLET.arc_length_mm, STYLET.base_to_cutouts_mm, STYLET.cutouts_to_tip_mm, 40.0
    ks = kappa * s
    lead = b + p
    y = -kappa * s * s / 2.0 * (1.0 - ks * ks / 12.0) - lead * ks * (1.0 - ks * ks / 6.0)
    z = a + s * (1.0 - ks * ks / 6.0) + lead * (1.0 - ks * ks / 2.0)
    tip = STYLET.tip_mm(StyletJoints(0.0, kappa, p))
    assert tip[0] == 0.0
    assert abs(tip[1] - y) < 1e-13  # the series form cut over at ks 1e-9 and erred by 5e-8 mm
    assert abs(tip[2] - z) < 1e-13


def test_stylet_straight_ahead_and_unreachable() -> None:
    j = STYLET.inverse([0.0, 0.0, 100.0])
    assert j.kappa_per_mm == 0.0
    assert j.insertion_mm == pytest.approx(100.0 - 5.0 - 17.84 - 28.0)
    with pytest.raises(UnreachableTargetError, match="needs more deflection"):
        STYLET.inverse([0.0, -60.0, 60.0])
    with pytest.raises(UnreachableTargetError, match="negative insertion"):
        STYLET.inverse([0.0, -0.5, 20.0])


def test_stylet_paper_figures() -> None:
    theta = math.radians(14.05)
    # "the previous model predicts a tendon retraction of 0.22 mm" at 14.05 deg (kinematics only)
    assert STYLET.kinematic_retraction_mm(theta) == pytest.approx(0.22, rel=0.06)
    # with the measured 23.75 N, eq. 18 gives the measured 4.67 mm to within 1 %
    assert STYLET.retraction_mm(theta, force_n=23.75) == pytest.approx(4.67, rel=0.01)
    # the force model is within 5 % of the measured force at that bend
    assert STYLET.tendon_force_n(theta) == pytest.approx(23.75, rel=0.05)
    assert math.degrees(STYLET.max_bend_rad) > 9.0  # the design requirement of section II-A


def _fibre_stresses_mpa(design: StyletDesign, bend_rad: float) -> tuple[float, float, float]:
    """(back wall, cut face, catheter) bending stresses at a bend: eq. 5's cutout curvature
    times E times each fibre's distance from the neutral axis."""
    sec = cut_tube_section(
        design.tube_outer_radius_mm, design.tube_inner_radius_mm, design.cutout_depth_mm
    )
    k_c = design.cutout_curvature_per_mm(bend_rad)
    e_tube = design.tube_youngs_modulus_gpa * 1e3
    back = e_tube * k_c * (design.tube_outer_radius_mm - sec.centroid_offset_mm)
    cut = (
        e_tube
        * k_c
        * (design.tube_outer_radius_mm - design.cutout_depth_mm + sec.centroid_offset_mm)
    )
    catheter = (
        design.catheter_youngs_modulus_gpa
        * 1e3
        * (bend_rad / design.arc_length_mm)
        * design.catheter_outer_diameter_mm
        / 2.0
    )
    return back, cut, catheter


def test_plateau_stresses_limit_the_bend() -> None:
    # seed 003, section II-B: 540 / -750 MPa for tube and tendon, 85 / -90 for the catheter
    paper = replace(
        STYLET,
        tube_lower_plateau_stress_mpa=-750.0,
        catheter_plateau_stress_mpa=85.0,
        catheter_lower_plateau_stress_mpa=-90.0,
    )
    assert paper.max_bend_rad == STYLET.max_bend_rad  # the tendon binds first either way
    assert paper.max_bend_limit.startswith("tendon")
    strong_tendon = replace(paper, tendon_plateau_stress_mpa=1e5)
    back, cut, _ = _fibre_stresses_mpa(strong_tendon, strong_tendon.max_bend_rad)
    assert back == pytest.approx(540.0, rel=1e-9)  # the stretched back wall yields first
    assert cut < 750.0
    assert "upper plateau" in strong_tendon.max_bend_limit
    weak_cut = replace(strong_tendon, tube_lower_plateau_stress_mpa=-100.0)
    assert _fibre_stresses_mpa(weak_cut, weak_cut.max_bend_rad)[1] == pytest.approx(100.0)
    assert "lower plateau" in weak_cut.max_bend_limit
    strong_tube = replace(
        strong_tendon, tube_plateau_stress_mpa=5e3, tube_lower_plateau_stress_mpa=None
    )
    catheter = _fibre_stresses_mpa(strong_tube, strong_tube.max_bend_rad)[2]
    assert catheter == pytest.approx(85.0, rel=1e-9)
    assert strong_tube.max_bend_limit.startswith("catheter")
    with pytest.raises(ValueError, match="compressive stress"):
        replace(STYLET, tube_lower_plateau_stress_mpa=750.0)


# -- seed 002 ---------------------------------------------------------------------------------
PAPER = BicycleParams(math.radians(9.96), 39.6, 20.3)


def test_se3_model_matches_the_closed_form_planar_path() -> None:
    tips, _ = simulate(
        PAPER,
        [
            InsertionStep(insert_mm=83.3),
            InsertionStep(spin_rad=math.pi),
            InsertionStep(insert_mm=166.7),
        ],
    )
    planar = planar_tip_path(PAPER.curvature_per_mm, PAPER.l2_mm, 250.0, 83.3, direction=-1.0)
    # simulate() starts frame B at the origin, the planar path starts the tip there
    assert tips[-1][2] - PAPER.l2_mm == pytest.approx(planar[-1][0], abs=1e-9)
    assert tips[-1][1] == pytest.approx(planar[-1][1], abs=1e-9)
    assert abs(tips[-1][0]) < 1e-9  # a 180 deg spin keeps the path in its plane


def test_spin_by_ninety_degrees_leaves_the_plane() -> None:
    tips, frames = simulate(
        PAPER,
        [
            InsertionStep(insert_mm=50),
            InsertionStep(spin_rad=math.pi / 2),
            InsertionStep(insert_mm=50),
        ],
    )
    assert abs(tips[-1][0]) > 1.0
    assert np.allclose(
        frames[-1].rotation().as_matrix() @ frames[-1].rotation().as_matrix().T, np.eye(3)
    )


def simulated_trials(
    rng: np.random.Generator, noise_mm: float = 1.0, doubles: int = 5
) -> list[SteeringTrial]:
    trials = []
    for i in range(8 + doubles):
        double = i >= 8
        depth, spin = (250.0, 83.3) if double else (235.0, None)
        direction = 1.0 if rng.random() < 0.5 else -1.0
        path = planar_tip_path(
            PAPER.curvature_per_mm,
            PAPER.l2_mm,
            depth,
            spin,
            direction,
            rng.normal(0.0, 2.0),
            math.radians(rng.normal(0.0, 2.0)),
        )
        z = np.arange(10.0, path[:, 0].max(), 10.0)
        y = np.interp(z, path[:, 0], path[:, 1]) + rng.normal(0.0, noise_mm, z.size)
        trials.append(SteeringTrial(f"t{i}", "double" if double else "single", depth, spin, z, y))
    return trials


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_the_curvature_within_two_percent(seed: int) -> None:
    fit = fit_bicycle(simulated_trials(np.random.default_rng(seed)))
    assert fit.curvature_per_mm == pytest.approx(PAPER.curvature_per_mm, rel=0.02)
    assert fit.l2_mm is not None
    assert fit.l2_mm == pytest.approx(20.3, abs=3.0)
    assert "not separately identifiable" in fit.statement
    assert {t.direction for t in fit.trials} <= {1, -1}


def se3_trials(rng: np.random.Generator, noise_mm: float = 1.0) -> list[SteeringTrial]:
    """Seed 002's 13 insertions (section 3.2) run through the SE(3) model itself (eqs 1-3),
    not the planar closed form the fit uses: each starts with the tip at the entry point, turned
    about its axis by 0 or 180 deg (so it curves toward -y or +y) and tilted by an entry angle."""
    trials = []
    for i in range(13):
        double = i >= 8
        depth, spin = (250.0, 83.3) if double else (235.0, None)
        tilt = vtf.SO3.from_x_radians(-math.radians(rng.normal(0.0, 2.0)))  # toward +y
        rotation = tilt @ vtf.SO3.from_z_radians(math.pi if rng.random() < 0.5 else 0.0)
        tip = np.array([0.0, rng.normal(0.0, 2.0), 0.0])
        start = vtf.SE3.from_rotation_and_translation(
            rotation,
            tip - rotation.apply(np.array([0.0, 0.0, PAPER.l2_mm])),  # eq. 2
        )
        plan = [InsertionStep(insert_mm=depth)]
        if spin is not None:
            plan = [InsertionStep(insert_mm=spin), InsertionStep(spin_rad=math.pi)]
            plan.append(InsertionStep(insert_mm=depth - spin))
        tips, _ = simulate(PAPER, plan, start=start, max_step_mm=2.5)
        assert np.abs(tips[:, 0]).max() < 1e-9  # a 180 deg spin keeps the path in its plane
        z = np.arange(10.0, tips[:, 2].max(), 10.0)
        y = np.interp(z, tips[:, 2], tips[:, 1]) + rng.normal(0.0, noise_mm, z.size)
        trials.append(SteeringTrial(f"t{i}", "double" if double else "single", depth, spin, z, y))
    return trials


@pytest.mark.parametrize("seed", [100, 101])
def test_fit_recovers_the_curvature_of_se3_insertions(seed: int) -> None:
    fit = fit_bicycle(se3_trials(np.random.default_rng(seed)))
    assert fit.curvature_determined
    assert fit.curvature_per_mm == pytest.approx(PAPER.curvature_per_mm, rel=0.02)
    assert fit.curvature_std_per_mm is not None
    assert abs(fit.curvature_per_mm - PAPER.curvature_per_mm) < 4.0 * fit.curvature_std_per_mm
    assert fit.l2_mm == pytest.approx(PAPER.l2_mm, abs=3.0)
    assert fit.mse_mm2 == pytest.approx(1.0, rel=0.5)  # the noise, nothing systematic left


def test_single_bends_determine_only_the_tip_path_radius() -> None:
    fit = fit_bicycle(simulated_trials(np.random.default_rng(4), doubles=0))
    truth = math.hypot(1.0 / PAPER.curvature_per_mm, PAPER.l2_mm)
    assert fit.tip_path_radius_mm == pytest.approx(truth, rel=0.01)
    assert fit.tip_path_radius_std_mm is not None
    assert abs(fit.tip_path_radius_mm - truth) < 4.0 * fit.tip_path_radius_std_mm
    assert not fit.curvature_determined
    assert fit.curvature_std_per_mm is None
    assert fit.l2_mm is None
    assert "single bends alone fix only the tip path's radius" in fit.statement
    assert fit.curvature_per_mm >= 1.0 / fit.tip_path_radius_mm  # kappa = 1/R at l2 = 0


def _trial(z: list[float], y: list[float], depth: float = 100.0, name: str = "a") -> SteeringTrial:
    return SteeringTrial(name, "single", depth, None, np.array(z), np.array(y))


def test_too_few_points_leave_the_curvature_undetermined() -> None:
    fit = fit_bicycle([_trial([10.0, 50.0, 90.0], [0.2, 5.0, 18.0])])
    assert not fit.curvature_determined
    assert fit.curvature_std_per_mm is None
    assert fit.tip_path_radius_std_mm is None
    assert "3 points for 4 parameters" in fit.statement
    fit = fit_bicycle([_trial([10.0, 50.0, 90.0], [0.2, 5.0, 18.0], name=n) for n in "ab"])
    assert "6 points for as many parameters" in fit.statement


def test_a_straight_path_puts_the_curvature_at_its_bound() -> None:
    z = list(np.arange(10.0, 200.0, 10.0))
    fit = fit_bicycle([_trial(z, [0.5 + 0.01 * v for v in z], depth=200.0)])
    assert not fit.curvature_determined
    assert fit.curvature_std_per_mm is None
    assert "lower bound" in fit.statement


def test_two_depths_per_trial_cannot_show_a_curvature() -> None:
    trials = [
        _trial([10.0, 10.0, 50.0, 50.0], [0.0, 0.2, 3.0 + i, 3.1 + i], name=f"t{i}")
        for i in range(2)
    ]
    fit = fit_bicycle(trials)
    assert not fit.curvature_determined
    assert fit.curvature_std_per_mm is None
    assert "no trial has points at three or more depths" in fit.statement


@pytest.mark.parametrize(
    ("trial", "fragment"),
    [
        (_trial([-10.0, -20.0, 50.0, 60.0], [1.0, -1.0, 3.0, 3.0]), "2 point(s) at z < 0"),
        (_trial([10.0, 20.0, 5000.0], [1.0, 2.0, 3.0]), "beyond its insertion depth of 100 mm"),
        (_trial([10.0, 20.0, 30.0], [1e300, -1e300, 3.0]), "span 2e+300 mm in y"),
        (_trial([10.0, 10.0, 10.0], [1.0, 2.0, 3.0]), "all 3 points at z = 10 mm"),
        (_trial([10.0, 20.0], [1.0, 2.0]), "2 point(s); a fit needs 3"),
        (_trial([10.0, 20.0, 30.0], [1.0, math.nan, 2.0]), "1 point(s) not finite"),
        (SteeringTrial("d", "double", 100.0, 150.0, np.ones(3), np.ones(3)), "spin depth inside"),
    ],
)
def test_trials_the_model_cannot_describe_are_refused(trial: SteeringTrial, fragment: str) -> None:
    with pytest.raises(SteeringFitError, match=f"trial '{trial.name}'") as err:
        fit_bicycle([trial])
    assert fragment in str(err.value)
