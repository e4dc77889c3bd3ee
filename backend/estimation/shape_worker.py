"""The FBG shape solver in a process of its own.

At 1 kHz a 0.3-1 ms solve is most of a core, and numpy holds the interpreter lock between its
calls, so the solver cannot share the control loop's process. The core hands over batches of
curvature sets through a pipe and gets the solutions back; the worker warm-starts each solve
from the previous one.

Messages: core -> worker ``("solve", {"seq", "host_time_s", "device_time_s", "wavelengths_nm"})``
(peaks as one (samples, channels, areas) array) or ``("stop",)``; worker -> core lists of a few
result dicts (or ``{"seq", "error"}``) as they are solved, then ``"done"``. Small messages
arrive whole, so the core never waits on a half-written one.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from backend.models import fbg
from backend.models.shape import ActiveArea, CurvatureNoise, ShapeInputError, ShapeSolver, resample

POINT_SPACING_MM = 2.5  # what goes to the bus and the view; the solver's grid is finer
RESULT_GROUP = 5  # results per message
WORKER_NICENESS = 5


def solve_request(
    solver: ShapeSolver, req: dict[str, Any], spec: dict[str, Any], with_points: bool = True
) -> dict[str, Any]:
    """One solve. The points (and active-area markers) are only included when asked: a batch
    returns them for its newest sample, the one the view draws; every sample's parameters
    determine its shape exactly, so nothing is lost."""
    t0 = time.perf_counter()
    areas = [
        ActiveArea(d, (k[0] * 1e-3, k[1] * 1e-3), w)
        for d, k, w in zip(
            spec["distances_mm"], req["curvature_per_m"], spec["weights"], strict=True
        )
    ]
    fit = solver.solve(
        spec["model"], spec["insertion_depth_mm"], areas, spec["s_star_mm"], warm=True
    )
    assert fit.points_mm is not None
    length = fit.insertion_depth_mm
    pts = markers = None
    if with_points:
        s_out = np.linspace(0.0, length, max(2, int(length / POINT_SPACING_MM) + 1))
        pts = resample(fit.s_mm, fit.points_mm, s_out).round(5).tolist()
        aa_s = np.array([length - d for d in spec["distances_mm"] if d <= length])
        markers = (
            (resample(fit.s_mm, fit.points_mm, aa_s) if aa_s.size else np.zeros((0, 3)))
            .round(5)
            .tolist()
        )
    bend = math.degrees(fit.tip_bend_in_plane_rad())
    return {
        "seq": req["seq"],
        "host_time_s": req["host_time_s"],
        "device_time_s": req["device_time_s"],
        "omega_init_per_mm": fit.omega_init_per_mm,
        "kappa_c_per_mm": fit.kappa_c_per_mm,
        "tip_mm": fit.tip_mm.tolist(),
        "tip_bend_deg": bend,
        "points_mm": pts,
        "markers_mm": markers,
        "residual_per_m": [(a * 1e3, b * 1e3) for a, b in fit.residuals_per_mm],
        "iterations": fit.iterations,
        "solve_ms": (time.perf_counter() - t0) * 1e3,
    }


def worker_main(conn: Connection, spec: dict[str, Any]) -> None:
    """Entry point of the worker process. ``spec``: model, insertion_depth_mm, s_star_mm,
    distances_mm, weights, poisson_ratio, curvature_noise_per_m (None: reliability weights)."""
    # the solver takes what CPU is left: it must never starve the web side or the emulators
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)
    solver = ShapeSolver(
        poisson_ratio=spec["poisson_ratio"],
        noise=CurvatureNoise.declared(spec.get("curvature_noise_per_m")),
    )
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg[0] == "stop":
                return
            if msg[0] == "reference":  # a new baseline: the solves from here on use it
                spec["reference_nm"] = msg[1]
                continue
            batch = msg[1]
            curv = fbg.curvatures_per_m(
                batch["wavelengths_nm"], spec["reference_nm"], spec["calibration"]
            )
            n = len(batch["seq"])
            group: list[dict[str, Any]] = []
            for i in range(n):
                req = {
                    "seq": batch["seq"][i],
                    "host_time_s": batch["host_time_s"][i],
                    "device_time_s": batch["device_time_s"][i],
                    "curvature_per_m": curv[i],
                }
                try:
                    if not np.all(np.isfinite(curv[i])):
                        raise ValueError("non-finite curvature (a peak out of range?)")
                    group.append(solve_request(solver, req, spec, with_points=i == n - 1))
                except (
                    ShapeInputError,
                    ValueError,
                    FloatingPointError,
                    np.linalg.LinAlgError,
                ) as exc:
                    solver.reset()
                    group.append({"seq": req["seq"], "error": str(exc)})
                if len(group) == RESULT_GROUP or i == n - 1:
                    conn.send(group)  # a few results per message: each arrives whole
                    group = []
            conn.send("done")
    finally:
        conn.close()
