"""``needlebench fit bicycle``: the bevel-tip steering model fitted to measured tip paths."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from backend.cli.common import emit, fail
from backend.experiments.steering_csv import SteeringDataError, read_steering_csv
from backend.models.bicycle import SteeringFitError, fit_bicycle

app = typer.Typer(no_args_is_help=True, help="Fit models to measured data.")

SIGNIFICANT_DIGITS = 6  # a fixed number of decimals would print a small std as 0.0


def _figure(value: float | None) -> float | None:
    """``value`` to a few significant digits; None stays None (JSON null: not determined)."""
    if value is None:
        return None
    if not math.isfinite(value):  # the model reports these as None; never print one as a number
        return None
    return float(f"{value:.{SIGNIFICANT_DIGITS}g}")


@app.command("bicycle")
def bicycle(
    csv_file: Annotated[
        Path, typer.Argument(help="trial,kind,spin_depth_mm,insertion_depth_mm,z_mm,y_mm")
    ],
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Fit curvature (tan(phi)/l1) and l2 of seed 002's model, with an entry offset and angle per
    trial, and say which parameters the data determine (null: not determined)."""
    try:
        fit = fit_bicycle(read_steering_csv(csv_file))
    except SteeringDataError as exc:
        raise fail(str(exc)) from None
    except SteeringFitError as exc:
        raise fail(f"{csv_file}: {exc}") from None
    emit(
        {
            "file": str(csv_file),
            "trials_fitted": len(fit.trials),
            "curvature_per_mm": _figure(fit.curvature_per_mm),
            "curvature_std_per_mm": _figure(fit.curvature_std_per_mm),
            "curvature_determined": fit.curvature_determined,
            "radius_mm": _figure(fit.radius_mm),
            "tip_path_radius_mm": _figure(fit.tip_path_radius_mm),
            "tip_path_radius_std_mm": _figure(fit.tip_path_radius_std_mm),
            "phi_deg": None,
            "l1_mm": None,
            "l2_mm": _figure(fit.l2_mm),
            "l2_std_mm": _figure(fit.l2_std_mm),
            "mse_mm2": _figure(fit.mse_mm2),
            "identifiability": fit.statement,
            "trials": [
                {
                    "trial": t.name,
                    "kind": t.kind,
                    "direction": t.direction,
                    "entry_offset_mm": _figure(t.entry_offset_mm),
                    "entry_angle_deg": _figure(t.entry_angle_deg),
                    "mse_mm2": _figure(t.mse_mm2),
                    "points": t.points,
                }
                for t in fit.trials
            ],
        },
        as_json,
    )
