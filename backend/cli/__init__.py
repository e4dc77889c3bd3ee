"""The ``needlebench`` command: one sub-module per group of sub-commands."""

from __future__ import annotations

import typer

from backend.cli import (
    experiment,
    fbg,
    fit,
    needle,
    plan,
    recording,
    replay,
    serve,
    shape,
    sim,
    sysid,
    ultrasound,
)


def build() -> typer.Typer:
    app = typer.Typer(
        no_args_is_help=True,
        add_completion=False,
        help="Bench software for tendon-driven active needles.",
    )
    serve.register(app)
    replay.register(app)
    sysid.register(app)
    app.add_typer(needle.app, name="needle")
    app.add_typer(fit.app, name="fit")
    app.add_typer(fbg.app, name="fbg")
    app.add_typer(shape.app, name="shape")
    app.add_typer(sim.app, name="sim")
    app.add_typer(ultrasound.app, name="ultrasound")
    app.add_typer(experiment.app, name="experiment")
    app.add_typer(recording.app, name="recording")
    app.add_typer(plan.app, name="plan")
    return app


def main() -> None:
    build()()
