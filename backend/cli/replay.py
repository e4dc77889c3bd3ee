"""``needlebench replay FILE``: serve a recorded session through the live pipeline, or re-run it
headless with new parameters (software in the loop)."""

from __future__ import annotations

import logging
import math
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from backend.cli.common import emit
from backend.cli.common import fail as _fail
from backend.recording.reader import SessionReadError
from backend.replay.bench import ReplayBenchError, replay_bench
from backend.settings import Settings
from hardware.errors import BenchError


def register(app: typer.Typer) -> None:
    app.command()(replay)


def _rate(text: str) -> float:
    if text == "max":
        return math.inf
    try:
        rate = float(text)
    except ValueError:
        raise typer.BadParameter(f"{text!r}: a number (x real time) or 'max'") from None
    if not rate >= 0.1:
        raise typer.BadParameter(f"{text!r}: from 0.1 (x real time) up, or 'max'")
    return rate


def replay(
    file: Annotated[Path, typer.Argument(help="the session (.mcap)")],
    config: Annotated[
        Path | None,
        typer.Option("--config", "-c", help="a bench file to replay on (new parameters)"),
    ] = None,
    rerun: Annotated[
        bool,
        typer.Option("--rerun", help="headless, as fast as possible; report the comparison"),
    ] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="with --rerun: write what it computed here")
    ] = None,
    rate: Annotated[str, typer.Option(help="x real time from 0.1, or 'max'")] = "1",
    loop: Annotated[bool, typer.Option("--loop", help="start again at the end")] = False,
    paused: Annotated[bool, typer.Option("--paused", help="start paused")] = False,
    host: Annotated[str | None, typer.Option(help="address to bind (default 127.0.0.1)")] = None,
    port: Annotated[int | None, typer.Option(help="console and REST port (default 8000)")] = None,
    viser_port: Annotated[
        int | None, typer.Option("--viser-port", help="3D view port (default 8080)")
    ] = None,
    no_viz: Annotated[bool, typer.Option("--no-viz", help="do not start the viser view")] = False,
    log_level: Annotated[str, typer.Option(help="debug, info, warning, error")] = "info",
    as_json: Annotated[
        bool, typer.Option("--json", help="with --rerun: the report as JSON")
    ] = False,
) -> None:
    """Replay a recorded session: the console, REST API and 3D view on it (play, pause, seek,
    rate, loop), or with --rerun the whole pipeline headless, compared with what was recorded."""
    if not file.is_file():
        raise _fail(f"{file}: no such file")
    if config is not None and not config.is_file():
        raise _fail(f"{config}: no such bench file")
    if out is not None and not rerun:
        raise _fail("--out writes a re-run's session: give --rerun too")
    if out is not None and out.exists():
        raise _fail(f"{out} exists already: a session is never overwritten")
    if rerun:
        _rerun(file, config, out, as_json)
        return
    speed = _rate(rate)
    with tempfile.TemporaryDirectory(prefix="needlebench-replay-") as work:
        try:
            bench = replay_bench(file, Path(work), config)
        except (ReplayBenchError, SessionReadError) as exc:
            raise _fail(str(exc)) from None
        settings = Settings(
            config=bench.path,
            host=host or bench.file.server.host,
            port=bench.file.server.port if port is None else port,
            viser_port=viser_port,
            viz=not no_viz,
            log_level=log_level,
            replay=file.resolve(),
            replay_rate=speed,
            replay_loop=loop,
            replay_paused=paused,
        )
        _serve(settings)


def _rerun(file: Path, config: Path | None, out: Path | None, as_json: bool) -> None:
    from backend.replay.rerun import rerun as run

    try:
        report = run(file, out, config)
    except (ReplayBenchError, SessionReadError, BenchError) as exc:
        raise _fail(str(exc)) from None
    if as_json:
        emit(report, True)
        return
    cmp = report["comparison"]
    rows: dict[str, Any] = {
        "session": report["session"],
        "bench": report["config"] or "the session's own",
        "ticks": report["ticks"],
        "session_s": report["session_s"],
        "wall_s": report["wall_s"],
        "x_realtime": report["x_realtime"],
        "reproduced": "yes" if cmp["reproduced"] else "no",
        "max_command_diff_deg": f"{cmp['max_command_diff_deg']:.3g}",
        "max_tendon_diff_mm": f"{cmp['max_tendon_diff_mm']:.3g}",
        "first_mismatch_s": cmp["first_mismatch_s"],
        "last_mismatch_s": cmp["last_mismatch_s"],
        "refused_commands": len(report["refused_commands"]),
        "out": report["out"] or "-",
    }
    emit(rows, False)


def _serve(settings: Settings) -> None:

    from backend.api.access_policy import AccessConfigError
    from backend.app import create_app
    from backend.cli.serve import run_web

    logging.basicConfig(
        level=settings.log_level.upper(),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    assert settings.port is not None
    try:
        web = create_app(settings)  # refuses an open server on a non-loopback address
    except AccessConfigError as exc:
        raise _fail(str(exc)) from None
    if not run_web(web, settings.host or "127.0.0.1", settings.port, settings.log_level):
        raise _fail("needlebench: the replay server did not start (see above)", status=1)
