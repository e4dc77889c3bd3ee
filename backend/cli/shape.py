"""``needlebench shape solve``: the API's shape solve, offline, with timing."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from pydantic import ValidationError

from backend.cli.common import fail
from backend.estimation.shape_request import (
    ShapeSolveRequest,
    areas_of,
    load_fbg_needle,
    solve,
    solver_for,
)
from backend.models.shape import ShapeInputError
from backend.settings import find_project_file

app = typer.Typer(no_args_is_help=True, help="FBG needle shape (seed 001).")


@app.command("solve")
def solve_cmd(
    input_file: Annotated[
        Path, typer.Option("--input", help="request JSON, as POST /api/shape/solve takes")
    ],
    repeat: Annotated[
        int, typer.Option(min=0, help="also time N cold solves of the solver alone")
    ] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Solve one shape from curvatures or wavelengths; with --repeat report timing_ms."""
    try:
        req = ShapeSolveRequest.model_validate_json(input_file.read_text())
    except OSError as exc:
        raise fail(f"{input_file}: {exc}") from None
    except ValidationError as exc:
        raise fail(f"{input_file}: invalid request:\n{exc}") from None
    needles = find_project_file(Path("configs/needles"))
    try:
        result = solve(req, needles)
        out = result.model_dump(mode="json")
        if repeat:
            needle = load_fbg_needle(needles, req.needle) if req.needle else None
            areas = areas_of(req, needle)
            solver = solver_for(req, needle)
            times = []
            for _ in range(repeat):
                solver.reset()
                t0 = time.perf_counter()
                solver.solve(req.model, req.insertion_depth_mm, areas, req.s_star_mm)
                times.append((time.perf_counter() - t0) * 1e3)
            out["timing_ms"] = {
                "median": float(np.median(times)),
                "p90": float(np.percentile(times, 90)),
                "n": repeat,
            }
    except ShapeInputError as exc:
        raise fail(f"{input_file}: {exc}") from None
    if as_json:
        typer.echo(json.dumps(out, indent=2))
    else:
        typer.echo(
            f"model {out['model']} at {out['insertion_depth_mm']} mm: tip {out['tip_mm']} mm, "
            f"bend {out['tip_bend_deg']:.3f} deg, kappa_c {out['parameters']['kappa_c_per_mm']}"
        )
        for r in out["residuals"]:
            typer.echo(f"  area {r['distance_from_tip_mm']} mm: residual {r['residual_per_m']} 1/m")
        if "timing_ms" in out:
            typer.echo(
                f"  solve median {out['timing_ms']['median']:.3f} ms, p90 {out['timing_ms']['p90']:.3f} ms"
            )
