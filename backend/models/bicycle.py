"""Bevel-tip needle steering as a nonholonomic bicycle on SE(3), seed 002 (Webster et al., ISER 2004).

Frames: B is the needle's "back wheel" at the tip, C the "front wheel" l1 ahead along B's z axis
and turned by phi about B's x axis; the tip n sits l2 along B's z axis. Body-velocity inputs are
insertion u1 and shaft spin u2 (eq. 1):

    V1 = (v, w) = (e3, (tan(phi) / l1) e1),   V2 = (0, e3),   g' = g (u1 V1^ + u2 V2^),
    n = R l2 e3 + p                                                              (eq. 2)

and the discrete model advances g by exp((u1 V1 + u2 V2) dt) per step (eq. 3). Twists are
(v, w) with v first, as ``viser.transforms.SE3`` orders them.

Identifiability, which follows from V1 itself: phi and l1 enter the motion only through the
curvature kappa = tan(phi) / l1, so no tip path can tell them apart. A single bend's tip runs on
a circle of radius R = sqrt(1/kappa^2 + l2^2) about the centre of B's, heading atan(l2 kappa)
ahead of B; the trial's free entry angle absorbs that lead, so single bends determine R only,
and kappa only with l2 assumed. The kink a 180 deg spin puts in the tip's path, of
2 atan(l2 kappa), separates the two: double bends determine kappa and l2. The fit says which of
these its data determine (and when points are too few, or the curvature sits at a bound) rather
than print an estimate as if it were known.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import viser.transforms as vtf
from scipy import optimize


@dataclass(frozen=True, slots=True)
class BicycleParams:
    phi_rad: float
    l1_mm: float
    l2_mm: float

    @property
    def curvature_per_mm(self) -> float:
        return math.tan(self.phi_rad) / self.l1_mm


@dataclass(frozen=True, slots=True)
class InsertionStep:
    """Insert by ``insert_mm`` (u1 dt), or spin the shaft by ``spin_rad`` (u2 dt)."""

    insert_mm: float = 0.0
    spin_rad: float = 0.0


def step_transform(curvature_per_mm: float, step: InsertionStep) -> vtf.SE3:
    """exp((u1 V1 + u2 V2) dt) for one step of eq. 3."""
    twist = np.array(
        [0.0, 0.0, step.insert_mm, curvature_per_mm * step.insert_mm, 0.0, step.spin_rad]
    )
    return vtf.SE3.exp(twist)


def simulate(
    params: BicycleParams,
    plan: Sequence[InsertionStep],
    start: vtf.SE3 | None = None,
    max_step_mm: float = 1.0,
) -> tuple[npt.NDArray[np.float64], list[vtf.SE3]]:
    """Tip positions (eq. 2) and frames B after each sub-step of ``plan``; insertions are split
    into sub-steps no longer than ``max_step_mm`` so the path is sampled finely."""
    g = start if start is not None else vtf.SE3.identity()
    kappa = params.curvature_per_mm
    frames = [g]
    for step in plan:
        if step.insert_mm:
            n = max(1, math.ceil(abs(step.insert_mm) / max_step_mm))
            sub = InsertionStep(insert_mm=step.insert_mm / n, spin_rad=step.spin_rad / n)
            for _ in range(n):
                g = g @ step_transform(kappa, sub)
                frames.append(g)
        elif step.spin_rad:
            g = g @ step_transform(kappa, step)
            frames.append(g)
    tips = np.array(
        [f.rotation().apply(np.array([0.0, 0.0, params.l2_mm])) + f.translation() for f in frames]
    )
    return tips, frames


def planar_tip_path(
    curvature_per_mm: float,
    l2_mm: float,
    depth_mm: float,
    spin_depth_mm: float | None,
    direction: float,
    entry_y_mm: float = 0.0,
    entry_angle_rad: float = 0.0,
    spacing_mm: float = 0.5,
) -> npt.NDArray[np.float64]:
    """The tip path in the (z, y) plane, closed form: what ``simulate`` gives for a needle that
    bends in that plane and, for a double bend, spins 180 deg once. The tip enters at z = 0,
    y = ``entry_y_mm`` heading ``entry_angle_rad`` from +z toward +y; ``direction`` (+1/-1) is the
    side it first curves to. Returns (N, 2) points (z, y) at tip insertion depths 0..depth."""
    u = np.linspace(0.0, depth_mm, max(2, math.ceil(depth_mm / spacing_mm) + 1))
    k = curvature_per_mm
    # heading of frame B; with a spin the curvature changes sign at spin_depth
    if spin_depth_mm is None:
        psi = entry_angle_rad + direction * k * u
    else:
        psi_spin = entry_angle_rad + direction * k * spin_depth_mm
        psi = np.where(
            u <= spin_depth_mm,
            entry_angle_rad + direction * k * u,
            psi_spin - direction * k * (u - spin_depth_mm),
        )
    # frame B starts l2 behind the entry point; integrate dp/du = (cos psi, sin psi) exactly
    b0 = np.array([0.0, entry_y_mm]) - l2_mm * np.array(
        [math.cos(entry_angle_rad), math.sin(entry_angle_rad)]
    )

    def arc(
        p0: npt.NDArray[np.float64], psi0: float, curv: float, du: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        if abs(curv) < 1e-12:
            return p0 + du[:, None] * np.array([math.cos(psi0), math.sin(psi0)])
        ps = psi0 + curv * du
        return p0 + np.stack(
            [(np.sin(ps) - math.sin(psi0)) / curv, -(np.cos(ps) - math.cos(psi0)) / curv], axis=1
        )

    if spin_depth_mm is None:
        b = arc(b0, entry_angle_rad, direction * k, u)
    else:
        first = u <= spin_depth_mm
        b = np.empty((u.size, 2))
        b[first] = arc(b0, entry_angle_rad, direction * k, u[first])
        b_spin = arc(b0, entry_angle_rad, direction * k, np.array([spin_depth_mm]))[0]
        b[~first] = arc(b_spin, float(psi_spin), -direction * k, u[~first] - spin_depth_mm)
    tips = b + l2_mm * np.stack([np.cos(psi), np.sin(psi)], axis=1)
    return np.asarray(tips)


# -- fitting (seed 002, section 3.2: eq. 4 over all trials, two nuisance parameters per trial) --
@dataclass(frozen=True)
class SteeringTrial:
    """Measured tip path of one insertion: points (z, y) in mm, z from the entry point along the
    insertion axis; a double bend spun 180 deg at ``spin_depth_mm``."""

    name: str
    kind: str  # "single" or "double"
    insertion_depth_mm: float
    spin_depth_mm: float | None
    z_mm: npt.NDArray[np.float64]
    y_mm: npt.NDArray[np.float64]


@dataclass(frozen=True)
class TrialFit:
    name: str
    kind: str
    direction: int  # +1: first curves toward +y
    entry_offset_mm: float
    entry_angle_deg: float
    mse_mm2: float
    points: int


@dataclass(frozen=True)
class BicycleFit:
    """What the fit found and what the data determine. ``curvature_std_per_mm`` is None when the
    curvature is not determined (``curvature_determined`` False; the statement says why),
    ``l2_mm`` / ``l2_std_mm`` are None when l2 is not, and ``tip_path_radius_std_mm`` is None
    when the radius of the tip's circle is not."""

    curvature_per_mm: float
    curvature_std_per_mm: float | None
    curvature_determined: bool
    l2_mm: float | None
    l2_std_mm: float | None
    tip_path_radius_mm: float  # R = sqrt(1/kappa^2 + l2^2), what single bends do determine
    tip_path_radius_std_mm: float | None
    mse_mm2: float
    trials: list[TrialFit]
    statement: str

    @property
    def radius_mm(self) -> float:
        return 1.0 / self.curvature_per_mm


class SteeringFitError(ValueError):
    """The trials cannot be fitted as given; the message names the trial and says why."""


RELATIVE_STD_LIMIT = 0.2  # a standard deviation beyond this share of the estimate: not determined
CURVATURE_BOUNDS_PER_MM = (1e-7, 1.0)  # straight within 1e-7 per mm; tighter than a 1 mm radius
L2_BOUNDS_MM = (0.0, 500.0)
ENTRY_ANGLE_LIMIT_RAD = math.pi / 3
# the model path is sampled every 0.5 mm: a 1 m needle is 2000 samples a trial, far beyond
# seed 002's 250 mm; a deeper "insertion" is a unit slip, and would only cost time and memory
MAX_INSERTION_MM = 1000.0
# least_squares differentiates by forward differences, good to about sqrt(eps) of the largest
# singular value: a direction below that cannot be told from one the residuals do not see at all
_RCOND = math.sqrt(float(np.finfo(float).eps))


def check_trial(trial: SteeringTrial) -> None:
    """Refuse, with the trial's name and the reason, a trial the model cannot describe."""
    where = f"trial {trial.name!r}"
    z, y = np.asarray(trial.z_mm, dtype=float), np.asarray(trial.y_mm, dtype=float)
    depth, spin = trial.insertion_depth_mm, trial.spin_depth_mm
    if z.ndim != 1 or z.shape != y.shape:
        raise SteeringFitError(f"{where}: z and y must pair up, got shapes {z.shape}, {y.shape}")
    if trial.kind not in ("single", "double"):
        raise SteeringFitError(f"{where}: kind {trial.kind!r} is neither 'single' nor 'double'")
    if not (math.isfinite(depth) and depth > 0):
        raise SteeringFitError(f"{where}: insertion depth {depth} mm is not a positive number")
    if depth > MAX_INSERTION_MM:
        raise SteeringFitError(
            f"{where}: insertion depth {depth:g} mm is beyond the {MAX_INSERTION_MM:g} mm this fit "
            "models (no needle is that long: are the lengths in mm?)"
        )
    if trial.kind == "double" and not (spin is not None and 0 < spin < depth):
        raise SteeringFitError(
            f"{where}: a double bend needs a spin depth inside (0, {depth:g}) mm"
        )
    if z.size < 3:
        raise SteeringFitError(f"{where}: {z.size} point(s); a fit needs 3")
    if not (np.isfinite(z).all() and np.isfinite(y).all()):
        bad = int(np.sum(~(np.isfinite(z) & np.isfinite(y))))
        raise SteeringFitError(f"{where}: {bad} point(s) not finite")
    if z.min() < 0:
        raise SteeringFitError(
            f"{where}: {int(np.sum(z < 0))} point(s) at z < 0 (down to {z.min():g} mm); z is "
            "measured from the entry point, where the tip path begins"
        )
    if z.max() > depth:
        raise SteeringFitError(
            f"{where}: {int(np.sum(z > depth))} point(s) beyond its insertion depth of {depth:g} mm "
            f"(up to z = {z.max():g} mm): the tip cannot get further along z than it was inserted"
        )
    spread = float(y.max()) - float(y.min())  # Python floats: an overflow is inf, not a warning
    if spread > depth:
        raise SteeringFitError(
            f"{where}: its points span {spread:g} mm in y, more than its insertion depth of "
            f"{depth:g} mm: a tip path is no longer than the needle inserted"
        )
    if np.unique(z).size < 2:
        raise SteeringFitError(
            f"{where}: all {z.size} points at z = {z[0]:g} mm; a path needs two or more depths"
        )


def _circle_curvature(z: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> float:
    """Curvature of the least-squares circle through points (Kasa's algebraic fit)."""
    a = np.stack([z, y, np.ones_like(z)], axis=1)
    (d, e, f), *_ = np.linalg.lstsq(a, -(z * z + y * y), rcond=None)
    r2 = d * d / 4.0 + e * e / 4.0 - f
    return 1.0 / math.sqrt(r2) if r2 > 0 else 0.0


def _initial_shape(trial: SteeringTrial) -> tuple[int, float, float, float]:
    """(direction, curvature, entry offset, entry angle) from the part of the path before any
    spin: a circle for the curvature, a quadratic for the side it curves to and the entry. Points
    at only two depths give a line and no curvature to start from."""
    z, y = trial.z_mm, trial.y_mm
    mask = np.ones_like(z, dtype=bool) if trial.spin_depth_mm is None else z <= trial.spin_depth_mm
    if np.unique(z[mask]).size < 3:
        mask = np.ones_like(z, dtype=bool)
    depths = np.unique(z[mask]).size
    if depths < 3:
        c1, c0 = np.polyfit(z[mask], y[mask], 1)
        return 1, 0.0, float(c0), math.atan(float(c1))
    c2, c1, c0 = np.polyfit(z[mask], y[mask], 2)
    direction = 1 if c2 >= 0 else -1
    curvature = _circle_curvature(z[mask], y[mask]) if depths >= 4 else abs(2.0 * c2)
    return direction, float(curvature), float(c0), math.atan(float(c1))


def _trial_residuals(
    trial: SteeringTrial, direction: int, kappa: float, l2: float, y0: float, psi0: float
) -> npt.NDArray[np.float64]:
    path = planar_tip_path(
        kappa, l2, trial.insertion_depth_mm, trial.spin_depth_mm, direction, y0, psi0
    )
    zp, yp = path[:, 0], path[:, 1]
    # y(z) is a function only while the path keeps advancing in z: stop where it turns back
    back = np.nonzero(np.diff(zp) <= 0.0)[0]
    if back.size:
        zp, yp = zp[: back[0] + 1], yp[: back[0] + 1]
    pred = np.interp(trial.z_mm, zp, yp)
    # a point beyond the path's reach costs its distance, so the fit cannot ignore it
    beyond = np.maximum(trial.z_mm - zp.max(), 0.0)
    return np.asarray(trial.y_mm - pred + np.sign(trial.y_mm - pred + 1e-300) * beyond)


def _grouped_jacobian(
    residuals: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]],
    x: npt.NDArray[np.float64],
    upper: npt.NDArray[np.float64],
    rows_per_trial: Sequence[int],
) -> npt.NDArray[np.float64]:
    """Forward-difference Jacobian of the stacked residuals in five evaluations however many
    trials there are: a trial's rows depend only on kappa, l2 and its own entry offset and
    angle, so every trial's offset (then every trial's angle) can be stepped at once. Steps are
    sqrt(eps) max(1, |x|), taken backward where a forward step would leave the bounds."""
    r0 = residuals(x)
    h = _RCOND * np.maximum(1.0, np.abs(x))
    h = np.where(x + h > upper, -h, h)
    ends = np.cumsum(rows_per_trial)
    starts = ends - np.asarray(rows_per_trial)
    jac = np.zeros((r0.size, x.size))
    for group in ([0], [1], range(2, x.size, 2), range(3, x.size, 2)):
        stepped = x.copy()
        stepped[list(group)] += h[list(group)]
        dr = residuals(stepped) - r0
        for j in group:
            rows = slice(None) if j < 2 else slice(starts[(j - 2) // 2], ends[(j - 2) // 2])
            jac[rows, j] = dr[rows] / (stepped[j] - x[j])  # the step as represented
    return jac


def _combination_std(
    jac: npt.NDArray[np.float64], sigma2: float, combos: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Standard deviations of linear combinations ``combos @ x`` of the parameters (one per row),
    sqrt(sigma^2 c^T (J^T J)^+ c), from the SVD of J with its columns scaled to unit norm so the
    parameters' units do not matter; inf for a combination with a share in a direction the
    residuals do not see, whose variance is unbounded."""
    n = jac.shape[1]
    if not (np.isfinite(jac).all() and math.isfinite(sigma2)):
        return np.full(combos.shape[0], np.inf)
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0.0] = 1.0
    _, sv, vt = np.linalg.svd(jac / scale, full_matrices=True)
    seen = np.zeros(n, dtype=bool)  # rows of vt beyond the residual count are unseen too
    if sv.size and sv[0] > 0:
        seen[: sv.size] = sv > sv[0] * _RCOND
    c = (combos / scale).T  # c . (scale x) = combos . x
    size = np.linalg.norm(c, axis=0)
    blind = np.linalg.norm(vt[~seen] @ c, axis=0) > _RCOND * size
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow means "unbounded" here
        var = sigma2 * np.sum(((vt[seen] @ c) / sv[seen[: sv.size], None]) ** 2, axis=0)
        std = np.sqrt(var)
    std[blind] = np.inf
    return np.asarray(std)


@dataclass(frozen=True, slots=True)
class _Spread:
    """What the fit's residuals and Jacobian say about curvature, l2 and the tip path radius."""

    kappa: float
    l2: float
    kappa_std: float
    l2_std: float
    radius: float  # R = sqrt(1/kappa^2 + l2^2), the radius of the tip's own circle (eq. 2)
    radius_std: float


def _spread(x: npt.NDArray[np.float64], jac: npt.NDArray[np.float64], sigma2: float) -> _Spread:
    kappa, l2 = float(x[0]), float(x[1])
    radius = math.hypot(1.0 / kappa, l2)
    combos = np.zeros((3, x.size))
    combos[0, 0] = combos[1, 1] = 1.0
    combos[2, :2] = (-1.0 / (kappa**3 * radius), l2 / radius)  # dR/d(kappa, l2)
    k_std, l2_std, r_std = (float(v) for v in _combination_std(jac, sigma2, combos))
    return _Spread(kappa, l2, k_std, l2_std, radius, r_std)


def _curvature_problem(
    fit: _Spread, bound: int, points: int, params: int, trials: Sequence[SteeringTrial]
) -> str | None:
    """Why the data do not determine the curvature, or None when they do."""
    if points < params:
        return (
            f"curvature not determined: {points} points for {params} parameters (curvature, l2, "
            f"and an entry offset and angle for each of {len(trials)} trial(s)), so many "
            "curvatures pass through every point"
        )
    if points == params:
        return (
            f"curvature not determined: {points} points for as many parameters leave no residual "
            "to judge the fit or its uncertainty by"
        )
    lo, hi = CURVATURE_BOUNDS_PER_MM
    if bound < 0:
        return (
            f"curvature not determined: the fit stopped at its lower bound of {lo:g} per mm, "
            "so these paths show no bend the model can resolve"
        )
    if bound > 0:
        return (
            f"curvature not determined: the fit stopped at its upper bound of {hi:g} per mm "
            f"(a {1.0 / hi:g} mm radius), so these paths bend more tightly than the model allows"
        )
    few_depths = all(np.unique(t.z_mm).size < 3 for t in trials)
    blind = "curvature not determined: the data cannot tell it from the other parameters"
    if few_depths:
        return (
            f"{blind}, as no trial has points at three or more depths (each trial's entry "
            "offset and angle fit its two depths exactly, whatever the curvature)"
        )
    if not any(t.kind == "double" for t in trials):
        # a single bend's tip runs on a circle of radius R about B's centre; its entry angle
        # absorbs the lead atan(l2 kappa) of the tip over B, so only R reaches the data
        radius = (
            f"R = {fit.radius:.1f} +/- {fit.radius_std:.1f} mm"
            if math.isfinite(fit.radius_std)
            else f"R (estimate {fit.radius:.1f} mm, not determined either)"
        )
        return (
            "curvature not determined: single bends alone fix only the tip path's radius "
            f"sqrt(1/kappa^2 + l2^2), {radius}, and kappa = 1/sqrt(R^2 - l2^2) only together "
            f"with l2: {1.0 / fit.radius:.6g} per mm at l2 = 0, rising with l2 (the fit settled "
            f"on l2 = {fit.l2:.1f} mm); double-bend trials determine both"
        )
    if not math.isfinite(fit.kappa_std):
        return f"{blind} (a change of curvature is matched by the entry offsets and angles, or l2)"
    if fit.kappa_std > RELATIVE_STD_LIMIT * fit.kappa:
        return (
            f"curvature not determined: its standard deviation {fit.kappa_std:.3g} per mm is "
            f"{100.0 * fit.kappa_std / fit.kappa:.0f} % of the estimate"
        )
    return None


def _statement(fit: _Spread, problem: str | None, l2_ok: bool, n_double: int) -> str:
    head = (
        "phi and l1 are not separately identifiable: the model depends on them only through "
        "curvature_per_mm = tan(phi)/l1 (seed 002, eq. 1)"
    )
    if problem is not None:
        return (
            f"{head}, and {problem} (estimate {fit.kappa:.6g} per mm); phi, l1 and l2 are "
            "therefore not determined either."
        )
    example_l1 = math.tan(math.radians(9.96)) / fit.kappa
    l2_part = (
        f"l2 = {fit.l2:.1f} +/- {fit.l2_std:.1f} mm is determined, by the kink the 180 deg spin "
        f"of {n_double} double-bend trial(s) puts in the tip path."
        if l2_ok
        else f"l2 is not determined by these data (estimate {fit.l2:.1f} mm, "
        + (f"+/- {fit.l2_std:.1f} mm" if math.isfinite(fit.l2_std) else "error unbounded")
        + "): the double-bend trials do not pin it down."
    )
    return (
        f"{head}; every pair on l1_mm = tan(phi)/{fit.kappa:.6g} fits these data equally well "
        f"(e.g. phi = 9.96 deg with l1 = {example_l1:.1f} mm). {l2_part}"
    )


def _trial_fits(
    trials: Sequence[SteeringTrial],
    directions: Sequence[int],
    centres_mm: Sequence[float],
    x: npt.NDArray[np.float64],
    r: npt.NDArray[np.float64],
) -> list[TrialFit]:
    fits = []
    offset = 0
    for i, (t, d) in enumerate(zip(trials, directions, strict=True)):
        k = t.z_mm.size
        ri = r[offset : offset + k]
        offset += k
        fits.append(
            TrialFit(
                t.name,
                t.kind,
                d,
                float(x[2 + 2 * i]) + centres_mm[i],
                math.degrees(x[3 + 2 * i]),
                float(ri @ ri / k),
                k,
            )
        )
    return fits


def fit_bicycle(trials: Sequence[SteeringTrial], l2_guess_mm: float = 10.0) -> BicycleFit:
    """Fit curvature and l2 over all trials at once, with an entry offset and angle per trial,
    minimising eq. 4's squared y error. Reports what the data determine (see the module notes);
    raises ``SteeringFitError`` for trials the model cannot describe."""
    if not trials:
        raise SteeringFitError("no trials to fit")
    for t in trials:
        check_trial(t)
    # the entry offset moves a path rigidly in y: fit about each trial's middle, add it back after
    centres = [
        float(t.y_mm.min()) + (float(t.y_mm.max()) - float(t.y_mm.min())) / 2 for t in trials
    ]
    trials = [replace(t, y_mm=t.y_mm - c) for t, c in zip(trials, centres, strict=True)]
    starts = [_initial_shape(t) for t in trials]
    directions = [s[0] for s in starts]
    kappa0 = float(np.median([s[1] for s in starts])) or 1e-3
    x0 = [kappa0, l2_guess_mm]
    lo, hi = (
        [CURVATURE_BOUNDS_PER_MM[0], L2_BOUNDS_MM[0]],
        [CURVATURE_BOUNDS_PER_MM[1], L2_BOUNDS_MM[1]],
    )
    for _, _, y0, psi0 in starts:
        x0 += [y0, psi0]
        lo += [-np.inf, -ENTRY_ANGLE_LIMIT_RAD]
        hi += [np.inf, ENTRY_ANGLE_LIMIT_RAD]

    def residuals(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return np.concatenate(
            [
                _trial_residuals(t, d, x[0], x[1], x[2 + 2 * i], x[3 + 2 * i])
                for i, (t, d) in enumerate(zip(trials, directions, strict=True))
            ]
        )

    def jacobian(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return _grouped_jacobian(residuals, x, np.array(hi), [t.z_mm.size for t in trials])

    x0_arr = np.clip(np.array(x0, dtype=float), np.array(lo) + 1e-12, np.array(hi) - 1e-12)
    sol = optimize.least_squares(
        residuals,
        x0_arr,
        jac=jacobian,
        bounds=(lo, hi),
        x_scale="jac",
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
    )
    r = np.asarray(sol.fun, dtype=float)
    if not (np.isfinite(sol.x).all() and np.isfinite(r @ r)):
        raise SteeringFitError(
            "the fit found no finite solution: the points lie too far from any tip path"
        )
    m, n = r.size, sol.x.size
    spread = _spread(sol.x, np.asarray(sol.jac, dtype=float), float(r @ r) / max(m - n, 1))
    problem = _curvature_problem(spread, int(sol.active_mask[0]), m, n, trials)
    l2_ok = (
        problem is None
        and sol.active_mask[1] == 0
        and spread.l2 > 0
        and spread.l2_std < RELATIVE_STD_LIMIT * spread.l2
    )
    radius_ok = m > n and sol.active_mask[0] == 0 and math.isfinite(spread.radius_std)
    return BicycleFit(
        curvature_per_mm=spread.kappa,
        curvature_std_per_mm=spread.kappa_std if problem is None else None,
        curvature_determined=problem is None,
        l2_mm=spread.l2 if l2_ok else None,
        l2_std_mm=spread.l2_std if l2_ok else None,
        tip_path_radius_mm=spread.radius,
        tip_path_radius_std_mm=spread.radius_std if radius_ok else None,
        mse_mm2=float(r @ r / m),
        trials=_trial_fits(trials, directions, centres, sol.x, r),
        statement=_statement(spread, problem, l2_ok, sum(t.kind == "double" for t in trials)),
    )
