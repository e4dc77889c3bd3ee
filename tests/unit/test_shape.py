"""The Lie-group shape model (seed 001): accuracy against an adaptive reference, the S-shape
jump, the fit with and without noise, metrics, and FBG processing and calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.models import fbg
from backend.models.shape import (
    ActiveArea,
    CurvatureNoise,
    Grid,
    ShapeInputError,
    ShapeSolver,
    in_plane_error_mm,
    integrate_mu,
    intrinsic_basis,
    omega_from_mu,
    out_of_plane_error_mm,
    reference_shape,
    resample,
    rmse_mm,
    shape_from_omega,
)

AA = (10.0, 30.0, 65.0, 100.0)
PAPER_WEIGHTS = (0.216, 0.683, 0.075, 0.025)
CASES = [
    ("single", (0.002, 0.0005, 0.0), (0.003,), None),
    ("double", (0.002, 0.0003, 0.0), (0.0025, 0.004), 60.0),
    ("s", (0.001, 0.0002, 0.0), (0.003,), 65.0),
]


def measurements(model, depth, w_init, kc, s_star, weights=PAPER_WEIGHTS, noise=0.0, rng=None):  # type: ignore[no-untyped-def]
    inside = [d for d in AA if d <= depth]
    _, om, _ = reference_shape(
        model, depth, w_init, kc, s_star, s_eval_mm=np.array([depth - d for d in inside])
    )
    out = []
    for j, d in enumerate(inside):
        k = om[:2, j] + (rng.normal(0.0, noise, 2) if noise else 0.0)
        out.append(ActiveArea(d, (float(k[0]), float(k[1])), weights[AA.index(d)]))
    return out


def truth(model, depth, w_init, kc, s_star, n=251):  # type: ignore[no-untyped-def]
    s = np.linspace(0.0, depth, n)
    return s, reference_shape(model, depth, w_init, kc, s_star, s_eval_mm=s)[2]


@pytest.mark.parametrize(("model", "w_init", "kc", "s_star"), CASES)
@pytest.mark.parametrize("depth", [125.0, 95.0, 70.0])
def test_noise_free_shape_within_0_01_mm(model, w_init, kc, s_star, depth) -> None:  # type: ignore[no-untyped-def]
    if s_star is not None and s_star >= depth:
        s_star = depth / 2
    fit = ShapeSolver().solve(model, depth, measurements(model, depth, w_init, kc, s_star), s_star)
    s, true_pts = truth(model, depth, w_init, kc, s_star)
    assert fit.points_mm is not None
    assert rmse_mm(resample(fit.s_mm, fit.points_mm, s), true_pts) <= 0.01
    assert fit.kappa_c_per_mm == pytest.approx(kc, rel=1e-4)
    assert fit.omega_init_per_mm[:2] == pytest.approx(w_init[:2], rel=1e-4, abs=1e-9)


NOISE_PER_MM = 5e-5  # 0.05 1/m, acceptance 2 of issue 4
NOISY_DRAWS = 200
# the linearised Cramer-Rao p90 of the shape RMSE at that noise (backend/models/shape.py): no
# unbiased fit of four active areas does better, so this is what "RMSE <= 0.2 mm" can mean
# per draw; the acceptance figure is the expected (mean) RMSE
P90_FLOOR_MM = {"single": 0.256, "double": 0.325, "s": 0.244}


@pytest.mark.parametrize(("model", "w_init", "kc", "s_star"), CASES)
def test_noisy_curvatures_within_0_2_mm(model, w_init, kc, s_star) -> None:  # type: ignore[no-untyped-def]
    """Acceptance 2, read as: 0.05 1/m i.i.d. noise on every curvature, the needle's own
    reliability weights (0.216/0.683/0.075/0.025) in the request and the noise declared to the
    solver; over 200 draws the mean shape RMSE is <= 0.2 mm and the p90 within 10 % of the
    Cramer-Rao floor. The same draws fitted with the reliability weights alone (the cost the
    reference package minimises) come out worse on both counts."""
    ml = ShapeSolver(noise=CurvatureNoise(NOISE_PER_MM))
    reliability_only = ShapeSolver()
    s, true_pts = truth(model, 125.0, w_init, kc, s_star)
    exact = measurements(model, 125.0, w_init, kc, s_star)
    rng = np.random.default_rng(20240)
    errors: dict[str, list[float]] = {"ml": [], "reliability": []}
    for _ in range(NOISY_DRAWS):
        areas = []
        for a in exact:
            k1, k2 = np.add(a.curvature_per_mm, rng.normal(0.0, NOISE_PER_MM, 2)).tolist()
            areas.append(ActiveArea(a.distance_from_tip_mm, (k1, k2), a.weight))
        for name, solver in (("ml", ml), ("reliability", reliability_only)):
            fit = solver.solve(model, 125.0, areas, s_star)
            assert fit.points_mm is not None
            errors[name].append(rmse_mm(resample(fit.s_mm, fit.points_mm, s), true_pts))
    mean_ml, p90_ml = float(np.mean(errors["ml"])), float(np.percentile(errors["ml"], 90))
    assert mean_ml <= 0.2, f"{model}: mean RMSE {mean_ml:.3f} mm over {NOISY_DRAWS} draws"
    assert p90_ml <= 1.1 * P90_FLOOR_MM[model], f"{model}: p90 RMSE {p90_ml:.3f} mm"
    assert mean_ml < np.mean(errors["reliability"])
    assert p90_ml < np.percentile(errors["reliability"], 90)


def test_noise_model_limits_are_the_two_classic_costs() -> None:
    """sigma_c = 0 weighs every area alike (eq. 11 as printed); sigma_n = 0 weighs by the
    reliability weights, so the fit equals the solver's no-noise-model fit."""
    r = np.array(PAPER_WEIGHTS)
    assert CurvatureNoise(NOISE_PER_MM).fit_weights(r) == pytest.approx(
        np.full(4, NOISE_PER_MM**-2)
    )
    w = CurvatureNoise(0.0, 1e-4).fit_weights(r)
    assert w / w.sum() == pytest.approx(r / r.sum())
    mixed = CurvatureNoise(NOISE_PER_MM, NOISE_PER_MM).fit_weights(r)
    assert np.all(np.diff(mixed[np.argsort(r)]) > 0)  # more reliable, more weight ...
    assert mixed.max() / mixed.min() < r.max() / r.min()  # ... but less spread than r
    _, w_init, kc, s_star = CASES[1]
    areas = measurements(
        "double", 125.0, w_init, kc, s_star, rng=np.random.default_rng(1), noise=5e-5
    )
    by_reliability = ShapeSolver().solve("double", 125.0, areas, s_star)
    by_calibration = ShapeSolver(noise=CurvatureNoise(0.0, 1e-4)).solve(
        "double", 125.0, areas, s_star
    )
    assert by_calibration.eta == pytest.approx(by_reliability.eta, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        ((-1e-5, 0.0), "finite standard deviations >= 0"),
        ((0.0, 0.0), "not both 0"),
        ((math.nan, 1e-5), "finite standard deviations"),
    ],
)
def test_bad_noise_model_says_why(args: tuple[float, float], fragment: str) -> None:
    with pytest.raises(ShapeInputError, match=re_escape(fragment)):
        CurvatureNoise(*args)


def test_a_zero_reliability_weight_is_refused() -> None:
    areas = [ActiveArea(d, (0.001, 0.0), 0.25) for d in AA]
    areas[3] = ActiveArea(100.0, (0.001, 0.0), 0.0)
    with pytest.raises(ShapeInputError, match="reliability weight is finite and > 0"):
        ShapeSolver().solve("single", 125.0, areas)


def test_warm_start_gives_the_cold_answer() -> None:
    model, w_init, kc, s_star = CASES[0]
    areas = measurements(model, 125.0, w_init, kc, s_star)
    solver = ShapeSolver()
    cold = solver.solve(model, 125.0, areas, s_star)
    nudged = [
        ActiveArea(
            a.distance_from_tip_mm, (a.curvature_per_mm[0] * 1.01, a.curvature_per_mm[1]), a.weight
        )
        for a in areas
    ]
    warm = solver.solve(model, 125.0, nudged, s_star, warm=True)
    fresh = ShapeSolver().solve(model, 125.0, nudged, s_star)
    assert warm.eta == pytest.approx(fresh.eta, abs=2e-7)  # both within the step tolerance
    assert warm.picard_sweeps < cold.picard_sweeps


def test_s_shape_jump_keeps_the_moment_continuous() -> None:
    length, s_star = 125.0, 65.0
    grid = Grid.build(length, np.array([]), s_star)
    k = int(np.nonzero(grid.h_mm == 0)[0][0])  # the duplicated turn point
    phi = intrinsic_basis("s", grid.s_mm, grid.side, length, s_star)
    kc = 0.003
    k0 = (phi @ np.array([kc]))[None].astype(complex)
    mu, _ = integrate_mu(
        np.array([[0.001 - k0[0, 0], 0.0002, 0.0]], dtype=complex), k0, grid.h_mm, 0.33
    )
    omega = omega_from_mu(mu, k0, 0.33)[0].real
    assert mu[0, :, k].real == pytest.approx(
        mu[0, :, k + 1].real, abs=1e-15
    )  # B(w - w0) continuous
    jump = (
        kc
        * (1 - s_star / length) ** 2
        * ((s_star / length) ** (2 / 3) + ((length - s_star) / length) ** (2 / 3))
    )
    assert omega[0, k] - omega[0, k + 1] == pytest.approx(
        jump, rel=1e-12
    )  # w1 jumps with k0 (eq. 7)


def test_midpoint_rotation_is_exact_for_constant_curvature() -> None:
    s = np.linspace(0.0, 100.0, 51)
    omega = np.zeros((3, s.size))
    omega[0] = 0.004
    pts, _ = shape_from_omega(omega, np.diff(s))
    arc = np.stack(
        [np.zeros_like(s), (np.cos(0.004 * s) - 1) / 0.004, np.sin(0.004 * s) / 0.004], axis=1
    )
    assert np.abs(pts - arc).max() < 2e-3  # trapezoid positions on an exact rotation
    fine = np.linspace(0.0, 100.0, 2001)
    omega_f = np.zeros((3, fine.size))
    omega_f[0] = 0.004
    pts_f, quats = shape_from_omega(omega_f, np.diff(fine))
    arc_f = np.stack(
        [np.zeros_like(fine), (np.cos(0.004 * fine) - 1) / 0.004, np.sin(0.004 * fine) / 0.004],
        axis=1,
    )
    assert np.abs(pts_f - arc_f).max() < 2e-6
    assert quats[-1] == pytest.approx([math.cos(0.2), math.sin(0.2), 0.0, 0.0], abs=1e-12)


def test_metrics() -> None:
    a = np.zeros((5, 3))
    b = np.zeros((5, 3))
    b[:, 0] = 3.0  # out of the bending plane
    b[:, 1] = 4.0  # in it
    assert rmse_mm(a, b) == pytest.approx(5.0)
    assert in_plane_error_mm(a, b) == pytest.approx(4.0)
    assert out_of_plane_error_mm(a, b) == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("single", -5.0, None), "insertion depth must be positive"),
        (("double", 125.0, None), "needs a layer boundary"),
        (("s", 125.0, 130.0), "needs a turn depth inside"),
        (("single", 20.0, None), "1 active area(s) inside the tissue"),
        (("triple", 125.0, None), "unknown model"),
    ],
)
def test_bad_requests_say_why(args: tuple, fragment: str) -> None:  # type: ignore[type-arg]
    model, depth, s_star = args
    areas = [ActiveArea(d, (0.001, 0.0), 0.25) for d in AA]
    with pytest.raises(ShapeInputError, match=re_escape(fragment)):
        ShapeSolver().solve(model, depth, areas, s_star)


def re_escape(text: str) -> str:
    import re

    return re.escape(text)


# -- FBG processing -------------------------------------------------------------------------------
def test_temperature_compensation_removes_a_common_shift() -> None:
    shifts = np.array([[0.1, -0.2], [0.3, 0.0], [-0.1, 0.5]])  # channels x areas
    warmer = shifts + np.array([0.05, -0.02])  # each area warms by its own amount
    assert fbg.temperature_compensate(warmer) == pytest.approx(fbg.temperature_compensate(shifts))
    assert fbg.temperature_compensate(shifts).sum(axis=0) == pytest.approx([0.0, 0.0])


def test_jig_weights_follow_the_paper() -> None:
    assert fbg.jig_weights([[0.5, 0.0], [1.0, 0.0], [0.0, 2.0]]).tolist() == [1.0, 1.0, 1 / 20]


def test_calibration_recovers_the_gratings_and_reports_validation() -> None:
    from backend.experiments.fbg_jig import simulate_jig
    from hardware.sim.fbg_physics import FbgArrayPhysics

    phys = FbgArrayPhysics.nominal(
        AA,
        angle_offsets_deg=np.random.default_rng(0).normal(0, 3, 12),
        gains=1 + np.random.default_rng(1).normal(0, 0.02, 12),
    )
    session = simulate_jig(phys, np.random.default_rng(2))
    report = fbg.calibrate(session.shifts_nm, session.curvature_per_m)
    assert report.validation_curvatures_per_m  # something was held out
    assert np.all(report.validation_error_per_m[:, 0] < 0.01)  # 1/m
    # applied to fresh peaks at a curvature the calibration never saw
    k_true = np.array([0.0007, -0.0011])  # 1/mm
    lam = phys.wavelengths_nm(np.broadcast_to(k_true, (1, 4, 2)).copy(), np.array([25.0]))[0]
    k = fbg.curvatures_per_m(lam, session.reference_nm, report.matrices)
    assert k * 1e-3 == pytest.approx(np.broadcast_to(k_true, (4, 2)), abs=2e-6)


def test_reliability_weights_turn_away_from_a_bad_area() -> None:
    rng = np.random.default_rng(3)
    true = np.array([[k, 0.0] for k in (0.5, 1.0, 2.0, 3.0)] * 3)
    measured = np.repeat(true[:, None, :], 4, axis=1) + rng.normal(0, 0.005, (12, 4, 2))
    measured[:, 2, 0] *= 1.3  # area 3 reads 30 % high
    w = fbg.fit_reliability_weights(measured, true, length_mm=120.0)
    assert w.sum() == pytest.approx(1.0)
    assert w[2] < 0.1
    assert w[2] == min(w)
