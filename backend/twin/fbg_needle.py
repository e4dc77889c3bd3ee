"""The twin's FBG needle: an 18G needle inserted in tissue whose true shape is the Lie-group
model's (seed 001) for a slowly breathing kappa_c, so that a live solver has something to track.
Curvatures are computed with the shape model's own integrator on a fine grid (1e-4 mm against the
adaptive reference) at knots 5 ms apart and interpolated between. The integrator's cost is its
loop over the grid, nearly the same for one knot as for forty (it is vectorised over times), and
an emulator asks for 10 ms at a time: so the knots of the next 0.2 s are solved in one go and
kept. The truth depends on time alone, so solving ahead changes nothing but the cost."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from backend.config import FbgNeedleTruthConfig
from backend.models.shape import (
    KC_COUNT,
    Grid,
    integrate_mu,
    intrinsic_basis,
    omega_from_mu,
    shape_from_omega,
)

TRUTH_STEP_MM = 1.0
KNOT_S = 0.005  # kappa_c moves over seconds: solve at 5 ms knots, interpolate between
KNOTS_AHEAD = 40  # knots solved per integration: 0.2 s of emulated peaks


class FbgNeedleTruth:
    def __init__(self, cfg: FbgNeedleTruthConfig) -> None:
        self.cfg = cfg
        assert len(cfg.kappa_c_per_mm) == KC_COUNT[cfg.model]
        # sensor positions -> (first knot index, omega at the sensors per knot (knots, 2, n))
        self._knots: dict[bytes, tuple[int, npt.NDArray[np.float64]]] = {}

    def kappa_c(self, t_s: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        c = self.cfg
        swing = 1.0 + c.modulation * np.sin(
            2.0 * math.pi * np.asarray(t_s, dtype=float) / c.modulation_period_s
        )
        return np.asarray(swing[:, None] * np.asarray(c.kappa_c_per_mm)[None, :])

    def curvatures_per_mm(
        self, s_from_tip_mm: npt.NDArray[np.float64], t_s: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        """(times, positions, 2): (w1, w2) at arclengths from the tip; zero outside the tissue."""
        c = self.cfg
        depth = c.insertion_depth_mm
        d = np.asarray(s_from_tip_mm, dtype=float)
        inside = d <= depth
        s = depth - d[inside]
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        out = np.zeros((t.size, d.size, 2))
        if not inside.any():
            return out
        first, at = self._knot_curvatures(
            s, int(np.floor(t.min() / KNOT_S)), int(np.ceil(t.max() / KNOT_S))
        )
        knots = (first + np.arange(at.shape[0])) * KNOT_S
        for j, col in enumerate(np.nonzero(inside)[0]):
            out[:, col, 0] = np.interp(t, knots, at[:, 0, j])
            out[:, col, 1] = np.interp(t, knots, at[:, 1, j])
        return out

    def _knot_curvatures(
        self, s: npt.NDArray[np.float64], lo: int, hi: int
    ) -> tuple[int, npt.NDArray[np.float64]]:
        """(w1, w2) at arclengths ``s`` for knots ``lo..hi`` (indices of KNOT_S): from the kept
        block when it covers them, else from a new block solved from ``lo`` ahead."""
        key = s.tobytes()
        kept = self._knots.get(key)
        if kept is not None and kept[0] <= lo and hi < kept[0] + kept[1].shape[0]:
            return lo, kept[1][lo - kept[0] : hi - kept[0] + 1]
        n = max(hi - lo + 1, KNOTS_AHEAD)
        omega, grid = self._omega((lo + np.arange(n, dtype=np.float64)) * KNOT_S, s)
        block = np.ascontiguousarray(omega[:, :2, grid.sensor_index])  # (knots, 2, sensors)
        if len(self._knots) > 8:  # callers ask at a few sets of positions; bound it anyway
            self._knots.clear()
        self._knots[key] = (lo, block)
        return lo, block[: hi - lo + 1]

    def shape_mm(self, t_s: float) -> npt.NDArray[np.float64]:
        """True centre line (points, 3) at one time, entry at the origin, along +z."""
        omega, grid = self._omega(np.array([t_s]), np.zeros(0))
        pts, _ = shape_from_omega(omega[0], grid.h_mm)
        return pts

    def _omega(
        self, t: npt.NDArray[np.float64], s_sensors: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], Grid]:
        c = self.cfg
        grid = Grid.build(
            c.insertion_depth_mm,
            s_sensors,
            c.s_star_mm if c.model != "single" else None,
            TRUTH_STEP_MM,
        )
        phi = intrinsic_basis(c.model, grid.s_mm, grid.side, c.insertion_depth_mm, c.s_star_mm)
        k0 = self.kappa_c(t) @ phi.T  # (times, points)
        w1, w2 = c.omega_init_per_mm
        mu0 = np.stack([w1 - k0[:, 0], np.full(t.size, w2), np.zeros(t.size)], axis=1)
        mu, _ = integrate_mu(mu0, k0, grid.h_mm, c.poisson_ratio)
        return np.asarray(omega_from_mu(mu, k0, c.poisson_ratio).real), grid
