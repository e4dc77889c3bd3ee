"""``needlebench plan ...``: experiment plans (issue 9), checked against a bench before they run.

``plan validate FILE`` expands the plan's repeats and sweeps and checks every concrete step
against the bench file's limits and devices (``backend.plans.validate``): exit status 0 when
the plan is valid (its size and estimated duration printed), 2 with every problem listed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from backend.cli.common import fail
from backend.config import ConfigError, load_bench
from backend.plans import PlanReport, Problem, validate_plan_file
from backend.settings import DEFAULT_CONFIG, find_project_file

SHOWN_VALUES = 12  # of a parameter, on one line

app = typer.Typer(no_args_is_help=True, help="Experiment plans: check them against a bench.")


@app.callback()
def plans() -> None:
    """Experiment plans (YAML or JSON): steps, repeats and sweeps over parameters."""


@app.command("validate")
def validate(
    file: Annotated[Path, typer.Argument(help="the plan (YAML, or JSON for a .json file)")],
    config: Annotated[Path, typer.Option("--config", "-c", help="bench file (YAML)")] = (
        DEFAULT_CONFIG
    ),
    as_json: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
) -> None:
    """Check a plan against a bench: every problem, not the first only."""
    try:
        bench = load_bench(find_project_file(config))
    except ConfigError as exc:
        raise fail(f"the bench file is invalid:\n{exc}") from None
    report = validate_plan_file(file, bench)
    if as_json:
        typer.echo(report.model_dump_json(indent=2))
    else:
        _print(report, file)
    if not report.ok:
        raise typer.Exit(2)


def _where(problem: Problem, file: Path) -> str:
    at = f"{file}:{problem.line}" if problem.line else str(file)
    path = f" {problem.path}:" if problem.path and problem.path != str(file) else ""
    times = f" ({problem.count} times)" if problem.count > 1 else ""
    return f"  {at}:{path} {problem.message}{times}"


def _duration(seconds: float) -> str:
    minutes, s = divmod(round(seconds), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours} h {m:02d} min {s:02d} s" if hours else f"{m} min {s:02d} s"


def _print(report: PlanReport, file: Path) -> None:
    name = repr(report.name) if report.name else str(file)
    verdict = "valid" if report.ok else f"{len(report.problems)} problem(s)"
    typer.echo(f"plan {name} on {report.bench}: {verdict}")
    for p in report.problems:
        typer.echo(_where(p, file))
    if report.warnings:
        typer.echo("warnings:")
        for p in report.warnings:
            typer.echo(_where(p, file))
    if not (report.ok or report.step_count):
        return  # nothing expanded: no figures to give
    bound = " (without the open-ended waits)" if report.open_ended else ""
    typer.echo(f"steps               {report.step_count} concrete")
    typer.echo(f"estimated duration  at most {_duration(report.estimated_duration_s)}{bound}")
    for param, values in report.parameters.items():
        shown = ", ".join(f"{v:g}" for v in values[:SHOWN_VALUES])
        more = f", ... ({len(values)} values)" if len(values) > SHOWN_VALUES else ""
        typer.echo(f"parameter {param:<9} {shown}{more}")
    if report.combination_count:
        typer.echo(f"combinations        {report.combination_count}")
