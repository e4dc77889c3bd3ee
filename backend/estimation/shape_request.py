"""One shape solve as a request and a response: the body of ``POST /api/shape/solve`` and the
input file of ``needlebench shape solve``."""

from __future__ import annotations

import math
import re
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from backend.config import ConfigError, FbgNeedleConfig, load_needle
from backend.models import fbg
from backend.models.shape import ActiveArea, CurvatureNoise, ShapeInputError, ShapeSolver

NEEDLE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class AreaIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    distance_from_tip_mm: float = Field(gt=0, le=2000, allow_inf_nan=False)
    curvature_per_m: tuple[float, float] = Field(description="(k1, k2) measured, 1/m")
    weight: float | None = Field(None, gt=0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _finite(self) -> AreaIn:
        if not all(math.isfinite(v) for v in self.curvature_per_m):
            raise ValueError("curvature_per_m must be finite")
        return self


class ShapeSolveRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "insertion_depth_mm": 125.0,
                    "model": "single",
                    "active_areas": [
                        {
                            "distance_from_tip_mm": 10,
                            "curvature_per_m": [-0.49, 0.2],
                            "weight": 0.216,
                        },
                        {
                            "distance_from_tip_mm": 30,
                            "curvature_per_m": [-0.38, 0.2],
                            "weight": 0.683,
                        },
                        {
                            "distance_from_tip_mm": 65,
                            "curvature_per_m": [0.04, 0.2],
                            "weight": 0.075,
                        },
                        {
                            "distance_from_tip_mm": 100,
                            "curvature_per_m": [0.78, 0.2],
                            "weight": 0.025,
                        },
                    ],
                }
            ]
        },
    )

    insertion_depth_mm: float = Field(gt=0, le=1000, allow_inf_nan=False)
    model: Literal["single", "double", "s"] = "single"
    layer_boundary_mm: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="double layer: s*"
    )
    turn_depth_mm: float | None = Field(None, gt=0, allow_inf_nan=False, description="S-shape: s*")
    needle: str | None = Field(None, description="needle file in configs/needles (without .yaml)")
    active_areas: list[AreaIn] | None = Field(None, min_length=1, max_length=64)
    wavelengths_nm: list[list[float]] | None = Field(
        None, description="channels x active areas, with the needle's reference and calibration"
    )
    curvature_noise_per_m: float | None = Field(
        None,
        gt=0,
        le=100,
        allow_inf_nan=False,
        description="i.i.d. noise of each curvature component, 1/m: the active areas are then "
        "weighed by inverse variance with their reliability (generalised eq. 11); None: by "
        "reliability weights alone",
    )

    @model_validator(mode="after")
    def _consistent(self) -> ShapeSolveRequest:
        if (self.active_areas is None) == (self.wavelengths_nm is None):
            raise ValueError(
                "give either active_areas (curvatures) or wavelengths_nm, not both or neither"
            )
        if self.wavelengths_nm is not None and self.needle is None:
            raise ValueError("wavelengths_nm need a needle (its calibration and reference)")
        if self.needle is not None and not NEEDLE_NAME.match(self.needle):
            raise ValueError(f"needle {self.needle!r} is not a file name in configs/needles")
        if self.model == "double" and self.layer_boundary_mm is None:
            raise ValueError("the double-layer model needs layer_boundary_mm")
        if self.model == "s" and self.turn_depth_mm is None:
            raise ValueError("the S-shape model needs turn_depth_mm")
        s_star = self.s_star_mm
        if s_star is not None and s_star >= self.insertion_depth_mm:
            raise ValueError(
                f"s* = {s_star} mm must lie inside the insertion depth {self.insertion_depth_mm} mm"
            )
        return self

    @property
    def s_star_mm(self) -> float | None:
        return {"single": None, "double": self.layer_boundary_mm, "s": self.turn_depth_mm}[
            self.model
        ]


class Residual(BaseModel):
    distance_from_tip_mm: float
    inserted: bool
    residual_per_m: tuple[float, float] | None


class ShapeParameters(BaseModel):
    omega_init_per_mm: tuple[float, float, float]
    kappa_c_per_mm: list[float]


class ShapeSolveResponse(BaseModel):
    model: str
    insertion_depth_mm: float
    s_star_mm: float | None
    arclength_mm: list[float]
    points_mm: list[tuple[float, float, float]]
    tip_mm: tuple[float, float, float]
    tip_bend_deg: float
    parameters: ShapeParameters
    residuals: list[Residual]
    iterations: int
    solve_ms: float


def load_fbg_needle(needles_dir: Path, name: str) -> FbgNeedleConfig:
    path = needles_dir / f"{name}.yaml"
    if not path.is_file():
        raise ShapeInputError(f"no needle file {name!r} in {needles_dir.name}/")
    try:
        cfg = load_needle(path)
    except ConfigError as exc:
        raise ShapeInputError(str(exc)) from None
    if not isinstance(cfg, FbgNeedleConfig):
        raise ShapeInputError(f"needle {name!r} is a {cfg.kind} needle, not an FBG needle")
    return cfg


def areas_of(req: ShapeSolveRequest, needle: FbgNeedleConfig | None) -> list[ActiveArea]:
    if req.active_areas is not None:
        by_distance = (
            {}
            if needle is None
            else dict(zip(needle.distances_from_tip_mm, needle.weights, strict=True))
        )
        return [
            ActiveArea(
                a.distance_from_tip_mm,
                (a.curvature_per_m[0] * 1e-3, a.curvature_per_m[1] * 1e-3),
                a.weight if a.weight is not None else by_distance.get(a.distance_from_tip_mm, 1.0),
            )
            for a in req.active_areas
        ]
    assert needle is not None
    assert req.wavelengths_nm is not None
    lam = np.asarray(req.wavelengths_nm, dtype=float)
    n_areas = len(needle.active_areas)
    if lam.shape != (needle.channels, n_areas):
        raise ShapeInputError(
            f"wavelengths_nm is {lam.shape[0]} x {lam.shape[1] if lam.ndim > 1 else 0}; "
            f"needle {needle.name!r} needs {needle.channels} x {n_areas}"
        )
    if not np.all(np.isfinite(lam)):
        raise ShapeInputError("wavelengths_nm contains non-finite values")
    if needle.reference is None:
        raise ShapeInputError(f"needle {needle.name!r} has no reference wavelengths")
    k = fbg.curvatures_per_m(lam, needle.reference, needle.calibration)
    return [
        ActiveArea(d, (float(k[j, 0]) * 1e-3, float(k[j, 1]) * 1e-3), w)
        for j, (d, w) in enumerate(zip(needle.distances_from_tip_mm, needle.weights, strict=True))
    ]


def solver_for(req: ShapeSolveRequest, needle: FbgNeedleConfig | None) -> ShapeSolver:
    """The solver a request asks for: the needle's Poisson ratio, and its declared noise."""
    return ShapeSolver(
        poisson_ratio=needle.poisson_ratio if needle else 0.33,
        noise=CurvatureNoise.declared(req.curvature_noise_per_m),
    )


def solve(
    req: ShapeSolveRequest, needles_dir: Path, solver: ShapeSolver | None = None
) -> ShapeSolveResponse:
    """Raises ``ShapeInputError`` with the reason when the request cannot be solved."""
    needle = load_fbg_needle(needles_dir, req.needle) if req.needle is not None else None
    areas = areas_of(req, needle)
    solver = solver or solver_for(req, needle)
    t0 = time.perf_counter()
    fit = solver.solve(req.model, req.insertion_depth_mm, areas, req.s_star_mm)
    solve_ms = (time.perf_counter() - t0) * 1e3
    assert fit.points_mm is not None
    keep = np.concatenate([[True], np.diff(fit.s_mm) > 0])
    res_iter = iter(fit.residuals_per_mm)
    residuals = []
    for a, ins in zip(areas, fit.inserted, strict=True):
        r = next(res_iter) if ins else None
        residuals.append(
            Residual(
                distance_from_tip_mm=a.distance_from_tip_mm,
                inserted=ins,
                residual_per_m=None if r is None else (r[0] * 1e3, r[1] * 1e3),
            )
        )
    tip = fit.tip_mm
    return ShapeSolveResponse(
        model=req.model,
        insertion_depth_mm=req.insertion_depth_mm,
        s_star_mm=req.s_star_mm,
        arclength_mm=[round(float(v), 6) for v in fit.s_mm[keep]],
        points_mm=[
            (round(float(p[0]), 6), round(float(p[1]), 6), round(float(p[2]), 6))
            for p in fit.points_mm[keep]
        ],
        tip_mm=(float(tip[0]), float(tip[1]), float(tip[2])),
        tip_bend_deg=math.degrees(fit.tip_bend_in_plane_rad()),
        parameters=ShapeParameters(
            omega_init_per_mm=fit.omega_init_per_mm, kappa_c_per_mm=list(fit.kappa_c_per_mm)
        ),
        residuals=residuals,
        iterations=fit.iterations,
        solve_ms=solve_ms,
    )
