"""FBG shape solve: this project's solver against PyPI needle-shape-sensing 1.1.3, in one run.

Same synthetic measurements for both: the curvatures at the four active areas (10, 30, 65,
100 mm from the tip) of a high-accuracy integration (DOP853, rtol 1e-12) of known parameters,
for a single layer, a double layer and an S-shape at 125 mm, without and with 0.05 1/m noise.
For each: median and p90 ms per cold solve (nothing carried over) and per warm solve (a stream
of fresh noisy samples, each started from the previous solution), the speed ratio, and shape
agreement: RMSE between the two solvers' shapes and of each against the true shape. The noisy
cases also give this project's RMSE over many draws (mean, p90), fitted with the reliability
weights alone and with the noise declared (``CurvatureNoise``: the maximum-likelihood weights).

Driving the reference the way its conventions want (read from its source):
- its double-layer ``z_crit`` is the depth of the layer boundary along the insertion axis (it
  finds the boundary's arclength where its single-layer shape crosses z = z_crit, on its
  0.5 mm grid), while our s* is the boundary's arclength: the bench passes the true shape's
  z(s*) (59.96 mm for s* = 60 mm here; on its grid the same point);
- for a double layer it turns the shape it returns by 180 deg about the insertion axis after
  the fit (``get_needle_shape`` multiplies R_init by Rz(pi)), so its points are in a frame
  turned from the one its curvatures are measured in: the bench turns them back. That turn
  was the 4.2 mm it was off the truth; in the measurement frame it is 0.025 mm.
- the S-shape's turn depth ``s_double_bend`` is an arclength, like ours.

The reference package is a bench-only dependency that is not installed by ``make test``:
``make bench-deps`` installs it without its declared tensorflow/torch dependencies, which its
shape-sensing modules never import. Without it this prints only this project's figures.

Usage: python bench/shape.py [--quick] [--cold N] [--warm N] [--reference-runs N] [--draws N]
[--noise-draws N]. ``--quick`` is a check in under a minute (20 cold, 50 warm, one reference
run and draw per case, 50 noise draws).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np

from backend.models.shape import (
    ActiveArea,
    CurvatureNoise,
    ShapeFit,
    ShapeSolver,
    reference_shape,
    resample,
    rmse_mm,
)

AA = (10.0, 30.0, 65.0, 100.0)
WEIGHTS = (0.216, 0.683, 0.075, 0.025)
NEEDLE_LENGTH_MM = 200.0
DEPTH = 125.0
CASES = {
    "single": ((0.002, 0.0005, 0.0), (0.003,), None),
    "double": ((0.002, 0.0003, 0.0), (0.0025, 0.004), 60.0),
    "s": ((0.001, 0.0002, 0.0), (0.003,), 65.0),
}
NOISE_PER_M = 0.05


_TRUE_CURVATURES: dict[str, np.ndarray] = {}


def measured(model: str, noise_per_m: float, rng: np.random.Generator | None) -> np.ndarray:
    """The true curvatures at the active areas (integrated once per model), plus noise."""
    if model not in _TRUE_CURVATURES:
        w_init, kc, s_star = CASES[model]
        s_eval = np.array([DEPTH - d for d in AA])
        _, om, _ = reference_shape(model, DEPTH, w_init, kc, s_star, s_eval_mm=s_eval)  # type: ignore[arg-type]
        _TRUE_CURVATURES[model] = om[:2]
    k = _TRUE_CURVATURES[model]
    if not noise_per_m:
        return k
    assert rng is not None
    return k + rng.normal(0.0, noise_per_m * 1e-3, k.shape)


def ours(model: str, k: np.ndarray, solver: ShapeSolver, warm: bool) -> ShapeFit:
    _, _, s_star = CASES[model]
    areas = [
        ActiveArea(d, (float(k[0, j]), float(k[1, j])), w)
        for j, (d, w) in enumerate(zip(AA, WEIGHTS, strict=True))
    ]
    return solver.solve(model, DEPTH, areas, s_star, warm=warm)  # type: ignore[arg-type]


def pct(values: list[float]) -> dict[str, float]:
    return {
        "median": round(float(np.median(values)), 4),
        "p90": round(float(np.percentile(values, 90)), 4),
        "n": len(values),
    }


class Reference:
    """needle-shape-sensing 1.1.3 driven through its ShapeSensingFBGNeedle, as its ROS node does."""

    def __init__(self) -> None:
        from needle_shape_sensing import intrinsics
        from needle_shape_sensing.shape_sensing import ShapeSensingFBGNeedle

        self.intrinsics = intrinsics
        locs = [NEEDLE_LENGTH_MM - d for d in AA]
        self.needle = ShapeSensingFBGNeedle(
            length=NEEDLE_LENGTH_MM,
            serial_number="bench",
            num_channels=3,
            sensor_location=locs,
            calibration_mats={loc: np.zeros((2, 3)) for loc in locs},
            weights=dict(zip(locs, WEIGHTS, strict=True)),
            diameter=1.27,
            Emod=83e3,
            pratio=0.33,
            ds=0.5,
        )
        self.needle.ref_wavelengths = np.full(
            12, 1550.0
        )  # marks it calibrated; curvatures are set directly

    def solve(self, model: str, k: np.ndarray, start: tuple[tuple[float, ...], np.ndarray] | None):  # type: ignore[no-untyped-def]
        """Its shape (points in the frame the curvatures are measured in) and its fitted
        (kappa_c, omega_init), to warm-start the next solve."""
        n, st = self.needle, self.intrinsics.SHAPETYPE
        _, kc, s_star = CASES[model]
        n.current_depth = DEPTH
        n.current_curvatures = k.copy()
        if model == "single":
            n.update_shapetype(st.SINGLEBEND_SINGLELAYER)
        elif model == "double":
            n.update_shapetype(st.SINGLEBEND_DOUBLELAYER, boundary_depth_mm(model))
        else:
            n.update_shapetype(st.DOUBLEBEND_SINGLELAYER, s_star)  # an arclength, like ours
        kc0, w0 = start if start is not None else ((0.002,) * len(kc), np.array([0.002, 0.0, 0.0]))
        pmat, _ = n.get_needle_shape(*kc0, w0)
        pts = np.array(pmat, dtype=float)
        if model == "double":  # undo its 180 deg turn about the insertion axis (module docstring)
            pts[:, :2] *= -1.0
        return pts, (tuple(n.current_kc), np.asarray(n.current_winit))


_BOUNDARY_DEPTH_MM: dict[str, float] = {}


def boundary_depth_mm(model: str) -> float:
    """Depth along the insertion axis (z) of the true shape at s*: the reference's z_crit."""
    if model not in _BOUNDARY_DEPTH_MM:
        w_init, kc, s_star = CASES[model]
        assert s_star is not None
        _, _, pts = reference_shape(model, DEPTH, w_init, kc, s_star, s_eval_mm=np.array([s_star]))  # type: ignore[arg-type]
        _BOUNDARY_DEPTH_MM[model] = float(pts[0, 2])
    return _BOUNDARY_DEPTH_MM[model]


def noisy_rmse(model: str, truth: np.ndarray, s_grid: np.ndarray, draws: int) -> dict[str, object]:
    """This project's shape RMSE over many noise draws (acceptance 2 of issue 4), with the
    reliability weights alone and with the noise declared to the solver."""
    out: dict[str, object] = {}
    for name, noise in (
        ("reliability_weights", None),
        ("noise_declared", CurvatureNoise(NOISE_PER_M * 1e-3)),
    ):
        rng = np.random.default_rng(23)
        e = []
        for _ in range(draws):
            f = ours(model, measured(model, NOISE_PER_M, rng), ShapeSolver(noise=noise), warm=False)
            e.append(rmse_mm(resample(f.s_mm, f.points_mm, s_grid), truth))  # type: ignore[arg-type]
        out[name] = {
            "mean": round(float(np.mean(e)), 4),
            "p90": round(float(np.percentile(e, 90)), 4),
            "n": draws,
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small counts: a check in under a minute")
    ap.add_argument("--cold", type=int, default=None, help="cold solves timed (200; quick 20)")
    ap.add_argument("--warm", type=int, default=None, help="warm solves timed (500; quick 50)")
    ap.add_argument(
        "--reference-runs", type=int, default=None, help="reference solves timed (3; quick 1)"
    )
    ap.add_argument(
        "--draws", type=int, default=None, help="noise draws for the agreement (5; quick 1)"
    )
    ap.add_argument(
        "--noise-draws", type=int, default=None, help="draws for our noisy RMSE (200; quick 50)"
    )
    args = ap.parse_args()
    quick = args.quick

    def count(value: int | None, full: int, small: int) -> int:
        return value if value is not None else (small if quick else full)

    n_cold, n_warm = count(args.cold, 200, 20), count(args.warm, 500, 50)
    n_ref, n_draws = count(args.reference_runs, 3, 1), count(args.draws, 5, 1)
    n_noise = count(args.noise_draws, 200, 50)
    if min(n_cold, n_warm, n_ref, n_draws, n_noise) < 1:
        ap.error("every count must be at least 1")
    warnings.filterwarnings("ignore")
    try:
        ref: Reference | None = Reference()
        ref_error = None
    except ImportError as exc:
        ref, ref_error = None, f"needle-shape-sensing not installed ({exc}); run make bench-deps"

    s_grid = np.linspace(0.0, DEPTH, 251)
    out: dict[str, object] = {
        "benchmark": "shape",
        "insertion_depth_mm": DEPTH,
        "quick": quick,
        "cases": {},
    }
    for model, (w_init, kc, s_star) in CASES.items():
        _, _, truth = reference_shape(model, DEPTH, w_init, kc, s_star, s_eval_mm=s_grid)  # type: ignore[arg-type]
        if ref is not None:
            # the first call compiles its numba kernels: not timed
            ref.solve(model, measured(model, 0.0, None), None)
        for noise in (0.0, NOISE_PER_M):
            rng = np.random.default_rng(7)
            k = measured(model, noise, rng)
            solver = ShapeSolver()
            cold_ms = []
            for _ in range(n_cold):
                solver.reset()
                t0 = time.perf_counter()
                fit = ours(model, k, solver, warm=False)
                cold_ms.append((time.perf_counter() - t0) * 1e3)
            ours_pts = resample(fit.s_mm, fit.points_mm, s_grid)  # type: ignore[arg-type]
            warm_ms = []
            stream = [measured(model, noise, rng) for _ in range(n_warm)]  # a stream of samples
            for kk in stream:
                t0 = time.perf_counter()
                ours(model, kk, solver, warm=True)
                warm_ms.append((time.perf_counter() - t0) * 1e3)
            row: dict[str, object] = {
                "ours_cold_ms": pct(cold_ms),
                "ours_warm_ms": pct(warm_ms),
                "ours_vs_truth_rmse_mm": round(rmse_mm(ours_pts, truth), 5),
            }
            if noise:
                row["ours_noisy_rmse_mm"] = noisy_rmse(model, truth, s_grid, n_noise)
            if ref is not None:
                r_cold, r_warm = [], []
                for _ in range(n_ref):
                    t0 = time.perf_counter()
                    ref_pts, start = ref.solve(model, k, None)
                    r_cold.append((time.perf_counter() - t0) * 1e3)
                warm_start = start
                for _ in range(n_ref):
                    kk = measured(model, noise, rng) if noise else k
                    t0 = time.perf_counter()
                    _, warm_start = ref.solve(model, kk, warm_start)
                    r_warm.append((time.perf_counter() - t0) * 1e3)
                # agreement on the same measurements for both solvers: the timed one first (its
                # reference shape is at hand), then fresh draws
                draw_rng = np.random.default_rng(11)
                draws = [k] + [measured(model, noise, draw_rng) for _ in range(n_draws - 1)]
                e_ours, e_ref, e_both = [], [], []
                for j, kk in enumerate(draws if noise else [k]):
                    f = ours(model, kk, ShapeSolver(), warm=False)
                    o = resample(f.s_mm, f.points_mm, s_grid)  # type: ignore[arg-type]
                    pm = ref_pts if j == 0 else ref.solve(model, kk, None)[0]
                    r = resample(np.linspace(0.0, DEPTH, len(pm)), pm, s_grid)
                    e_ours.append(rmse_mm(o, truth))
                    e_ref.append(rmse_mm(r, truth))
                    e_both.append(rmse_mm(o, r))
                row |= {
                    "reference_cold_ms": pct(r_cold),
                    "reference_warm_ms": pct(r_warm),
                    "cold_speed_ratio": round(float(np.median(r_cold) / np.median(cold_ms)), 1),
                    "warm_speed_ratio": round(float(np.median(r_warm) / np.median(warm_ms)), 1),
                    "agreement_draws": len(e_ours),
                    "ours_vs_truth_mean_rmse_mm": round(float(np.mean(e_ours)), 5),
                    "reference_vs_truth_mean_rmse_mm": round(float(np.mean(e_ref)), 5),
                    "ours_vs_reference_mean_rmse_mm": round(float(np.mean(e_both)), 5),
                }
            out["cases"][f"{model}{'_noisy' if noise else ''}"] = row  # type: ignore[index]
    if ref_error:
        out["reference"] = ref_error
    print(json.dumps(out))


if __name__ == "__main__":
    main()
