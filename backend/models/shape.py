"""Needle shape from FBG curvatures with the Lie-group rod model, seed 001 (Lezcano et al.).

Conventions, written once: arclength ``s`` runs from the entry point (s = 0) to the tip (s = L,
the insertion depth), mm. ``omega = (w1, w2, w3)`` is the body-frame curvature about x and y and
the torsion, 1/mm (eq. 4); R(s) in SO(3) is the body frame with R(0) = I, and the centre line is
r(s) = integral of R e3 (eq. 10): the needle leaves the origin along +z and, with intrinsic
curvature omega_0 = (kappa_0, 0, 0), bends in the y-z plane. B = diag(EI, EI, GJ) with
GJ = EI / (1 + nu), so the shape depends on the material only through Poisson's ratio nu.

The Euler-Poincare equation (eq. 9), d/ds[B (w - w0)] + w x B (w - w0) = 0, is solved for the
scaled internal moment mu = B (w - w0) / EI = (w1 - k0, w2, w3 / (1 + nu)):

    mu1' = nu mu2 mu3,    mu2' = mu3 (k0 - nu mu1),    mu3' = -k0 mu2

mu is continuous everywhere; at an S-shape turn k0 jumps and so does w = (mu1 + k0, mu2,
(1 + nu) mu3), which is the correct jump condition (the internal moment is continuous). The
equation needs no derivative of k0, so the sign of k0' after the turn cannot go wrong.

Discretisation: trapezoidal integration on a grid that contains the active areas and the layer
boundary or turn exactly (the turn twice, with the one-sided k0 on each side), solved by Picard
iteration over the whole grid at once (vectorised; it contracts fast because L |k0| is small).
The rotation is advanced with the midpoint curvature, R_{i+1} = R_i exp(h w_{i+1/2}), not the
previous point's.

The fit (eq. 11) solves for eta = (w1(0), w2(0), kappa_c...) by Gauss-Newton with exact
Jacobians (complex-step, through the same Picard iteration), started from the closed-form
linearisation w1(s) = w1(0) + k0(s) - k0(0), w2 = w2(0) (for a single layer,
w1(0) + kappa_c ((1 - s/L)^2 - 1)).

What eq. 11 weighs each active area by, and why. The paper prints eq. 11 unweighted; its
reliability weights (section III-B, Table I) are fitted so that the weighted mean of the areas'
readings best reproduces the jig shapes, which for independent per-area errors is the
inverse-variance (best linear unbiased) combination: a reliability weight is a *relative*
precision of the area's calibration, up to a common scale. The fit is therefore a generalised
least squares, eq. 11 with each area's residual divided by the standard deviation of its error:

    C(eta) = sum_j |w_j^m - w(s_j)|^2 / (sigma_n^2 + sigma_c^2 / (m r_j))

with sigma_n the i.i.d. measurement noise of every curvature component, r_j the reliability
weights (normalised over the m areas given) and sigma_c the calibration error of an area of
average reliability (r_j = 1/m). That is the maximum-likelihood fit for Gaussian errors, and
its two limits are the two costs in use: sigma_n -> 0 weighs by the reliability weights (the
reference package multiplies each residual by r_j, so it weighs by r_j^2); sigma_c -> 0 gives
eq. 11 exactly as printed (equal weights: the Gauss-Markov optimum for i.i.d. noise, whose
shape error is the Cramer-Rao floor). Without a ``CurvatureNoise`` the solver keeps the
reliability weights. With 0.05 1/m i.i.d. noise on the test needle (125 mm, weights
0.216/0.683/0.075/0.025) the linearised covariance puts the mean shape RMSE at
0.188/0.202/0.187 mm (single/double/S) for the reliability weights and 0.148/0.183/0.143 mm
for inverse-variance ones; the p90 cannot go below 0.26/0.33/0.24 mm for any (linearised)
unbiased fit of four active areas at that noise.

No prior on eta. A zero-mean Gaussian prior of sd 2 1/m per parameter (weak: the curvatures are
a few 1/m) lowers the noisy mean RMSE by at most 0.025 mm but biases the noise-free shape by
0.013-0.09 mm, past the 0.01 mm the model achieves; one that does help (sd 0.1-0.2 1/m) biases
it by 0.8-2.6 mm.

Torsion w3(0) is held at zero (a constraint, not a regularisation): it reaches the measured
curvatures only through second-order coupling (mu2' = mu3 (k0 - nu mu1)), freeing it raises
the fit's condition number up to twelve-fold and the mean noisy RMSE by 0.035-0.085 mm, and
the guide holds the needle's base against twist.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

ShapeModel = Literal["single", "double", "s"]
KC_COUNT = {"single": 1, "double": 2, "s": 1}
GRID_STEP_MM = 1.0
COMPLEX_STEP = 1e-30
PICARD_TOL = 1e-13  # 1/mm: nine orders below the curvatures an FBG resolves
PICARD_MAX = 60
GN_MAX = 12
GN_STEP_TOL = 1e-7  # 1/mm per parameter, the step left unapplied: under 1e-3 mm over 125 mm


class ShapeInputError(ValueError):
    """The request cannot be solved as given (too few active areas inside, bad boundary ...)."""


# -- intrinsic curvature (eqs 5-7) ---------------------------------------------------------------
def intrinsic_basis(
    model: ShapeModel,
    s_mm: npt.NDArray[np.float64],
    side: npt.NDArray[np.int8],
    length_mm: float,
    s_star_mm: float | None,
) -> npt.NDArray[np.float64]:
    """kappa_0(s) = Phi(s) @ kappa_c: columns are the unit-kappa_c curvature of each layer.
    ``side`` is -1 / +1 for the left / right copy of the turn point, 0 elsewhere."""
    length = length_mm
    u = 1.0 - s_mm / length
    if model == "single":  # eq. 5
        return (u * u)[:, None]
    assert s_star_mm is not None
    ss = s_star_mm
    left = (s_mm < ss) | ((s_mm == ss) & (side <= 0))
    if model == "double":  # eq. 6
        first = np.where(left, ((ss - s_mm) / length) ** 2, 0.0)
        second = np.where(
            left, (1.0 - ss / length) * (1.0 + ss / length - 2.0 * s_mm / length), u * u
        )
        return np.stack([first, second], axis=1)
    # eq. 7, the S-shape: the sign flips at the turn, each side scaled by its share of length
    a, b = (ss / length) ** (2.0 / 3.0), ((length - ss) / length) ** (2.0 / 3.0)
    return np.where(left, a * u * u, -b * u * u)[:, None]


# -- the grid ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Grid:
    s_mm: npt.NDArray[np.float64]
    side: npt.NDArray[np.int8]
    h_mm: npt.NDArray[np.float64]  # interval lengths, 0 between the two copies of a turn point
    sensor_index: npt.NDArray[np.intp]  # grid index of each inserted active area

    @staticmethod
    def build(
        length_mm: float,
        sensors_s_mm: npt.NDArray[np.float64],
        s_star_mm: float | None,
        step_mm: float = GRID_STEP_MM,
    ) -> Grid:
        n = max(8, math.ceil(length_mm / step_mm))
        pts = set(np.linspace(0.0, length_mm, n + 1).tolist())
        pts.update(float(v) for v in sensors_s_mm)
        if s_star_mm is not None:
            pts.add(float(s_star_mm))
        s = np.array(sorted(pts))
        side = np.zeros(s.size, dtype=np.int8)
        if s_star_mm is not None:
            k = int(np.searchsorted(s, s_star_mm))
            s = np.insert(s, k, s_star_mm)
            side = np.insert(side, k, -1)
            side[k + 1] = 1
        idx = np.array([int(np.searchsorted(s, v)) for v in sensors_s_mm], dtype=np.intp)
        if s_star_mm is not None:  # a sensor exactly on the turn reads the far (right) side
            idx = np.where(s[idx] == s_star_mm, idx + 1, idx)
        return Grid(s, side, np.diff(s), idx)


# -- the ODE (eq. 9) by Picard iteration ---------------------------------------------------------
def integrate_mu(
    mu0: npt.NDArray[np.complex128] | npt.NDArray[np.float64],
    k0: npt.NDArray[np.complex128] | npt.NDArray[np.float64],
    h: npt.NDArray[np.float64],
    nu: float,
    start: npt.NDArray[np.complex128] | npt.NDArray[np.float64] | None = None,
) -> tuple[npt.NDArray[np.complex128] | npt.NDArray[np.float64], int]:
    """mu on the grid for a batch: mu0 (batch, 3), k0 (batch, points). Returns (batch, 3, points)
    and the number of Picard sweeps."""
    nb, m = k0.shape
    dtype = np.result_type(mu0, k0)
    mu = np.empty((nb, 3, m), dtype=dtype)
    mu[:] = mu0[:, :, None] if start is None else start
    new = np.empty_like(mu)
    f = np.empty_like(mu)
    tmp = np.empty((nb, m), dtype=dtype)
    trap = np.empty((nb, 3, m - 1), dtype=dtype)
    cum = np.zeros_like(mu)
    half_h = 0.5 * h
    base = mu0[:, :, None]
    for sweep in range(1, PICARD_MAX + 1):
        m1, m2, m3 = mu[:, 0], mu[:, 1], mu[:, 2]
        np.multiply(m2, m3, out=f[:, 0])
        f[:, 0] *= nu
        np.multiply(m1, -nu, out=tmp)
        tmp += k0
        np.multiply(m3, tmp, out=f[:, 1])
        np.multiply(k0, m2, out=f[:, 2])
        np.negative(f[:, 2], out=f[:, 2])
        np.add(f[:, :, :-1], f[:, :, 1:], out=trap)
        trap *= half_h
        np.cumsum(trap, axis=2, out=cum[:, :, 1:])
        np.add(base, cum, out=new)
        np.subtract(new, mu, out=f)
        change = float(np.abs(f).max())
        mu, new = new, mu
        if change < PICARD_TOL:
            return mu, sweep
    return mu, PICARD_MAX


def omega_from_mu(mu: npt.NDArray[Any], k0: npt.NDArray[Any], nu: float) -> npt.NDArray[Any]:
    """(batch, 3, points) curvature from the scaled moment."""
    return np.stack([mu[:, 0] + k0, mu[:, 1], (1.0 + nu) * mu[:, 2]], axis=1)


# -- shape from curvature (eqs 4, 10) ------------------------------------------------------------
def shape_from_omega(
    omega: npt.NDArray[np.float64], h: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Points (points, 3) and quaternions (points, 4, wxyz) from curvature (3, points): R advanced
    with the midpoint curvature, r by the trapezoid rule on R e3."""
    m = omega.shape[1]
    rv = 0.5 * (omega[:, :-1] + omega[:, 1:]) * h  # rotation vector of each interval
    ang = np.sqrt(np.sum(rv * rv, axis=0))
    k = np.where(ang < 1e-12, 0.5, np.sin(0.5 * ang) / np.where(ang < 1e-12, 1.0, ang))
    inc = np.concatenate([np.cos(0.5 * ang)[None], k * rv]).T.tolist()  # (intervals, 4)
    quats = np.empty((m, 4))
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    out = [(w, x, y, z)]
    for cw, bx, by, bz in inc:
        w, x, y, z = (
            w * cw - x * bx - y * by - z * bz,
            w * bx + x * cw + y * bz - z * by,
            w * by - x * bz + y * cw + z * bx,
            w * bz + x * by - y * bx + z * cw,
        )
        out.append((w, x, y, z))
    quats[:] = out
    qw, qx, qy, qz = quats.T
    tangent = np.stack(
        [2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)],
        axis=1,
    )
    pts = np.zeros((m, 3))
    pts[1:] = np.cumsum(0.5 * (tangent[:-1] + tangent[1:]) * h[:, None], axis=0)
    return pts, quats


# -- the fit (eq. 11) ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ActiveArea:
    distance_from_tip_mm: float
    curvature_per_mm: tuple[float, float]  # (w1, w2) measured
    weight: float = 1.0


@dataclass(frozen=True)
class CurvatureNoise:
    """What the measured curvatures' errors are, for the generalised eq. 11 (module docstring).

    ``measurement_std_per_mm``: i.i.d. noise on every curvature component (the interrogator's
    peak noise through the calibration matrices), 1/mm. ``calibration_std_per_mm``: the
    calibration error of an area of average reliability (the calibration report's validation
    error), 1/mm; the reliability weights spread it over the areas."""

    measurement_std_per_mm: float
    calibration_std_per_mm: float = 0.0

    def __post_init__(self) -> None:
        sn, sc = self.measurement_std_per_mm, self.calibration_std_per_mm
        if not (math.isfinite(sn) and math.isfinite(sc) and sn >= 0 and sc >= 0 and sn + sc > 0):
            raise ShapeInputError(
                f"curvature noise needs finite standard deviations >= 0, not both 0 "
                f"(got measurement {sn}, calibration {sc} 1/mm)"
            )

    @staticmethod
    def declared(measurement_std_per_m: float | None) -> CurvatureNoise | None:
        """The noise a bench file or request declares, in 1/m (None: none declared)."""
        if measurement_std_per_m is None:
            return None
        return CurvatureNoise(measurement_std_per_m * 1e-3)

    def fit_weights(self, reliability: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Inverse variances 1 / (sigma_n^2 + sigma_c^2 / (m r_j)) of each area's curvature
        error, r normalised over the m areas given; in 1/(1/mm)^2 (the cost is then chi-square)."""
        r = reliability / reliability.sum()
        var = self.measurement_std_per_mm**2 + self.calibration_std_per_mm**2 / (r.size * r)
        return np.asarray(1.0 / var)


@dataclass(frozen=True)
class ShapeFit:
    model: ShapeModel
    insertion_depth_mm: float
    s_star_mm: float | None
    omega_init_per_mm: tuple[float, float, float]
    kappa_c_per_mm: tuple[float, ...]
    s_mm: npt.NDArray[np.float64] = field(repr=False)
    omega_per_mm: npt.NDArray[np.float64] = field(repr=False)  # (3, points)
    points_mm: npt.NDArray[np.float64] | None = field(repr=False)
    quaternions_wxyz: npt.NDArray[np.float64] | None = field(repr=False)
    residuals_per_mm: tuple[tuple[float, float], ...]  # measured - model, per inserted area
    inserted: tuple[bool, ...]  # per requested area: inside the tissue (s >= 0)
    iterations: int
    picard_sweeps: int
    cost: float

    @property
    def tip_mm(self) -> npt.NDArray[np.float64]:
        assert self.points_mm is not None
        return self.points_mm[-1]

    @property
    def eta(self) -> npt.NDArray[np.float64]:
        return np.array(
            [self.omega_init_per_mm[0], self.omega_init_per_mm[1], *self.kappa_c_per_mm]
        )

    def tip_tangent(self) -> npt.NDArray[np.float64]:
        """Unit tangent at the tip, R(L) e3."""
        assert self.quaternions_wxyz is not None
        qw, qx, qy, qz = self.quaternions_wxyz[-1]
        return np.array(
            [2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)]
        )

    def tip_bend_rad(self) -> float:
        """Angle between the tip's tangent and the entry direction (+z)."""
        return math.acos(max(-1.0, min(1.0, float(self.tip_tangent()[2]))))

    def tip_bend_in_plane_rad(self) -> float:
        """Signed bend in the bending (y-z) plane, positive the way a positive kappa_0 turns the
        tip (toward -y): atan2(-t_y, t_z)."""
        t = self.tip_tangent()
        return math.atan2(-float(t[1]), float(t[2]))


@dataclass
class ShapeSolver:
    """Fits eq. 11 for one needle. Keeps the last solution so that a stream of samples of the
    same insertion warm-starts from it (``warm=True``). With ``noise`` the areas are weighed by
    the inverse variance of their error (the maximum-likelihood fit, module docstring), without
    it by their reliability weights."""

    poisson_ratio: float = 0.33
    grid_step_mm: float = GRID_STEP_MM
    noise: CurvatureNoise | None = None
    # (key, eta, mu, Jacobian, model curvature at the sensors) of the last solve, for warm starts
    _last: (
        tuple[
            tuple[object, ...],
            npt.NDArray[np.float64],
            npt.NDArray[np.float64],
            npt.NDArray[np.float64],
            npt.NDArray[np.float64],
        ]
        | None
    ) = None

    def reset(self) -> None:
        self._last = None

    def solve(
        self,
        model: ShapeModel,
        insertion_depth_mm: float,
        areas: list[ActiveArea],
        s_star_mm: float | None = None,
        warm: bool = False,
        with_shape: bool = True,
    ) -> ShapeFit:
        length = float(insertion_depth_mm)
        if not math.isfinite(length) or length <= 0:
            raise ShapeInputError(f"insertion depth must be positive, got {insertion_depth_mm} mm")
        if model not in KC_COUNT:
            raise ShapeInputError(f"unknown model {model!r} (single, double or s)")
        if model == "single":
            s_star_mm = None
        else:
            what = "layer boundary" if model == "double" else "turn depth"
            if s_star_mm is None or not math.isfinite(s_star_mm) or not 0.0 < s_star_mm < length:
                raise ShapeInputError(
                    f"the {model} model needs a {what} inside (0, {length:g}) mm, got {s_star_mm}"
                )
        inserted = tuple(a.distance_from_tip_mm <= length for a in areas)
        used = [a for a, ins in zip(areas, inserted, strict=True) if ins]
        n_kc = KC_COUNT[model]
        if 2 * len(used) < 2 + n_kc:
            raise ShapeInputError(
                f"{len(used)} active area(s) inside the tissue at {length:g} mm give "
                f"{2 * len(used)} curvatures; the {model} model has {2 + n_kc} unknowns"
            )
        for a, ins in zip(areas, inserted, strict=True):
            if not (math.isfinite(a.weight) and a.weight > 0):
                raise ShapeInputError(
                    f"active area at {a.distance_from_tip_mm} mm has weight {a.weight}: "
                    "a reliability weight is finite and > 0"
                )
            if ins and not all(math.isfinite(k) for k in a.curvature_per_mm):
                raise ShapeInputError(
                    f"active area at {a.distance_from_tip_mm} mm has a non-finite curvature "
                    f"{a.curvature_per_mm}"
                )
        s_sens = np.array([length - a.distance_from_tip_mm for a in used])
        grid = Grid.build(length, s_sens, s_star_mm, self.grid_step_mm)
        phi = intrinsic_basis(model, grid.s_mm, grid.side, length, s_star_mm)  # (points, n_kc)
        meas = np.array([a.curvature_per_mm for a in used]).T  # (2, areas)
        reliability = np.array([a.weight for a in areas])
        fit_w = reliability if self.noise is None else self.noise.fit_weights(reliability)
        sqrt_w = np.sqrt(fit_w[np.array(inserted, dtype=bool)])
        nu = self.poisson_ratio

        key: tuple[object, ...] = (
            model,
            length,
            s_star_mm,
            tuple(s_sens),
            tuple(sqrt_w),
            self.grid_step_mm,
        )
        n_par = 2 + n_kc
        sweeps = 0
        if warm and self._last is not None and self._last[0] == key:
            eta, mu_start, jac, at_sensors = (
                self._last[1].copy(),
                self._last[2],
                self._last[3],
                self._last[4],
            )
            # the first step needs no integration: the last solution's curvature at the sensors
            # against the new measurements
            eta = eta - np.linalg.pinv(jac) @ ((meas - at_sensors) * sqrt_w).ravel()
        else:
            eta = self._linear_start(phi, grid.sensor_index, meas, sqrt_w)
            # exact Jacobian once, by complex steps through the same integration (chord method:
            # the model is so nearly linear in eta that it stays good for the whole solve)
            batch = np.tile(eta.astype(np.complex128), (n_par + 1, 1))
            batch[1:, :] += np.diag(np.full(n_par, 1j * COMPLEX_STEP))
            k0c = batch[:, 2:] @ phi.T
            mu0c = np.stack([batch[:, 0] - k0c[:, 0], batch[:, 1], np.zeros(n_par + 1)], axis=1)
            muc, n_sweeps = integrate_mu(mu0c, k0c, grid.h_mm, nu)
            sweeps += n_sweeps
            omc = omega_from_mu(muc, k0c, nu)[:, :2, grid.sensor_index]
            jac = -(omc[1:].imag / COMPLEX_STEP * sqrt_w).reshape(n_par, -1).T
            mu_start = muc[0].real
            resid0 = ((meas - omc[0].real) * sqrt_w).ravel()
            eta = eta - np.linalg.pinv(jac) @ resid0  # the first Gauss-Newton step, same sweep
        pinv = np.linalg.pinv(jac)
        it = 0
        while it < GN_MAX:
            it += 1
            k0 = phi @ eta[2:]
            mu0 = np.array([[eta[0] - k0[0], eta[1], 0.0]])
            mu, n_sweeps = integrate_mu(mu0, k0[None], grid.h_mm, nu, mu_start[None])
            sweeps += n_sweeps
            mu_start = mu[0]
            omega_all = omega_from_mu(mu, k0[None], nu)[0]
            resid = ((meas - omega_all[:2, grid.sensor_index]) * sqrt_w).ravel()
            step = -(pinv @ resid)
            if np.max(np.abs(step)) < GN_STEP_TOL:
                break  # eta and omega_all agree: the step left is below what matters
            eta = eta + step
        model_at = omega_all[:2, grid.sensor_index]
        resid_pairs = tuple(
            (float(meas[0, j] - model_at[0, j]), float(meas[1, j] - model_at[1, j]))
            for j in range(len(used))
        )
        cost = float(resid @ resid)
        self._last = (key, eta.copy(), mu_start, jac, omega_all[:2, grid.sensor_index].copy())
        pts = quats = None
        if with_shape:
            pts, quats = shape_from_omega(omega_all, grid.h_mm)
        return ShapeFit(
            model=model,
            insertion_depth_mm=length,
            s_star_mm=s_star_mm,
            omega_init_per_mm=(float(eta[0]), float(eta[1]), 0.0),
            kappa_c_per_mm=tuple(float(v) for v in eta[2:]),
            s_mm=grid.s_mm,
            omega_per_mm=omega_all,
            points_mm=pts,
            quaternions_wxyz=quats,
            residuals_per_mm=resid_pairs,
            inserted=inserted,
            iterations=it,
            picard_sweeps=sweeps,
            cost=cost,
        )

    @staticmethod
    def _linear_start(
        phi: npt.NDArray[np.float64],
        idx: npt.NDArray[np.intp],
        meas: npt.NDArray[np.float64],
        sqrt_w: npt.NDArray[np.float64],
    ) -> npt.NDArray[np.float64]:
        """Closed-form first-order solution: w1(s) = w1(0) + k0(s) - k0(0), w2 = w2(0)."""
        a = np.column_stack([np.ones(idx.size), phi[idx] - phi[0]]) * sqrt_w[:, None]
        sol, *_ = np.linalg.lstsq(a, meas[0] * sqrt_w, rcond=None)
        w2 = float(np.sum(meas[1] * sqrt_w**2) / np.sum(sqrt_w**2))
        return np.array([sol[0], w2, *sol[1:]])


# -- a high-accuracy reference, for validation and synthetic data ---------------------------------
def reference_shape(
    model: ShapeModel,
    insertion_depth_mm: float,
    omega_init_per_mm: tuple[float, float, float],
    kappa_c_per_mm: tuple[float, ...],
    s_star_mm: float | None = None,
    poisson_ratio: float = 0.33,
    s_eval_mm: npt.NDArray[np.float64] | None = None,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Integrate eqs 4, 9, 10 with an adaptive 8th-order method (rtol 1e-12), piecewise across
    the turn with mu continuous. Returns (s, omega (3, n), points (n, 3)) at ``s_eval_mm``."""
    from scipy.integrate import solve_ivp

    length = insertion_depth_mm
    nu = poisson_ratio
    s_eval = (
        np.linspace(0.0, length, 501) if s_eval_mm is None else np.asarray(s_eval_mm, dtype=float)
    )
    kc = np.asarray(kappa_c_per_mm, dtype=float)

    def k0(s: float, side: int) -> float:
        return float(
            intrinsic_basis(
                model, np.array([s]), np.array([side], dtype=np.int8), length, s_star_mm
            )[0]
            @ kc
        )

    def rhs(side: int):  # type: ignore[no-untyped-def]
        def f(s: float, y: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            m1, m2, m3, qw, qx, qy, qz = y[:7]
            kk = k0(s, side)
            w1, w2, w3 = m1 + kk, m2, (1.0 + nu) * m3
            dq = 0.5 * np.array(
                [
                    -qx * w1 - qy * w2 - qz * w3,
                    qw * w1 + qy * w3 - qz * w2,
                    qw * w2 - qx * w3 + qz * w1,
                    qw * w3 + qx * w2 - qy * w1,
                ]
            )
            t = [
                2.0 * (qx * qz + qw * qy),
                2.0 * (qy * qz - qw * qx),
                1.0 - 2.0 * (qx * qx + qy * qy),
            ]
            return np.concatenate([[nu * m2 * m3, m3 * (kk - nu * m1), -kk * m2], dq, t])

        return f

    k00 = k0(0.0, -1)
    y0 = np.array(
        [
            omega_init_per_mm[0] - k00,
            omega_init_per_mm[1],
            omega_init_per_mm[2] / (1.0 + nu),
            1.0,
            0,
            0,
            0,
            0,
            0,
            0,
        ]
    )
    pieces = (
        [(0.0, length, -1)]
        if model == "single" or s_star_mm is None
        else [(0.0, s_star_mm, -1), (s_star_mm, length, 1)]
    )
    out_y = np.zeros((10, s_eval.size))
    y = y0
    for a, b, side in pieces:
        mask = (
            (s_eval >= a) & (s_eval <= b)
            if side > 0
            else (s_eval >= a) & (s_eval < b) | ((s_eval == b) & (b == length))
        )
        sol = solve_ivp(
            rhs(side), (a, b), y, method="DOP853", rtol=1e-12, atol=1e-15, dense_output=True
        )
        if mask.any():
            out_y[:, mask] = sol.sol(s_eval[mask])
        y = sol.y[:, -1]
    omega = np.zeros((3, s_eval.size))
    for j, s in enumerate(s_eval):
        side = 1 if (s_star_mm is not None and s >= s_star_mm) else -1
        kk = k0(float(s), side)
        omega[:, j] = [out_y[0, j] + kk, out_y[1, j], (1.0 + nu) * out_y[2, j]]
    return s_eval, omega, out_y[7:10].T.copy()


# -- metrics (eqs 12-14) -------------------------------------------------------------------------
def resample(
    s: npt.NDArray[np.float64], pts: npt.NDArray[np.float64], s_new: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    keep = np.concatenate([[True], np.diff(s) > 0])  # drop the duplicated turn point
    return np.stack([np.interp(s_new, s[keep], pts[keep, k]) for k in range(3)], axis=1)


def rmse_mm(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    """Eq. 12: root mean square distance between corresponding points."""
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def in_plane_error_mm(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    """Eq. 13, the mean distance projected on the bending (y-z) plane. The paper prints a dot
    product with (0 1 1); the projection diag(0, 1, 1) is what its text describes."""
    d = (a - b)[:, 1:]
    return float(np.mean(np.linalg.norm(d, axis=1)))


def out_of_plane_error_mm(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    """Eq. 14, the same projected on the x-z plane."""
    d = (a - b)[:, [0, 2]]
    return float(np.mean(np.linalg.norm(d, axis=1)))
