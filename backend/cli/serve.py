"""``needlebench serve`` and ``needlebench check-config``."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import Annotated

import typer

from backend.cli.common import fail as _fail
from backend.config import ConfigError, load_bench
from backend.settings import DEFAULT_CONFIG, Settings, find_project_file

ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="bench file (YAML)")]


def register(app: typer.Typer) -> None:
    app.command()(serve)
    app.command("check-config")(check_config)


def serve(
    config: ConfigOpt = DEFAULT_CONFIG,
    host: Annotated[
        str | None, typer.Option(help="address to bind (default: the bench file's, 127.0.0.1)")
    ] = None,
    port: Annotated[int | None, typer.Option(help="console and REST port (default 8000)")] = None,
    viser_port: Annotated[
        int | None, typer.Option("--viser-port", help="3D view port (default 8080)")
    ] = None,
    log_level: Annotated[str, typer.Option(help="debug, info, warning, error")] = "info",
    no_viz: Annotated[bool, typer.Option("--no-viz", help="do not start the viser view")] = False,
    generate_token: Annotated[
        bool,
        typer.Option(
            "--generate-token",
            help="make an admin token for this run and print it once (needed to bind a "
            "non-loopback address when no operator token is configured)",
        ),
    ] = False,
) -> None:
    """Serve the operator console, the REST API and the 3D view on a bench (simulated by default).

    Bound to loopback with no token configured, anyone on this machine is admin; any other
    address needs a token (server.auth.tokens, NEEDLEBENCH_OPERATOR_TOKEN, or --generate-token).
    """

    from backend.api.access_policy import AccessConfigError
    from backend.api.access_policy import generate_token as new_token
    from backend.app import create_app

    path = find_project_file(config)
    try:
        bench = load_bench(path)
    except ConfigError as exc:
        raise _fail(f"invalid bench file:\n{exc}") from None
    bind_host = host or bench.file.server.host
    bind_port = bench.file.server.port if port is None else port
    run_token = new_token() if generate_token else None
    settings = Settings(
        run_token=run_token,
        config=path,
        host=bind_host,
        port=bind_port,
        viser_port=viser_port,
        viz=not no_viz,
        log_level=log_level,
    )
    logging.basicConfig(
        level=log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        web = create_app(settings)  # refuses an open server on a non-loopback address
    except AccessConfigError as exc:
        raise _fail(str(exc)) from None
    if run_token is not None:
        typer.echo(f"needlebench: admin token for this run (shown once): {run_token}")
    if not run_web(web, bind_host, bind_port, log_level):
        raise _fail("needlebench: the server did not start (see the messages above)", status=1)


def run_web(web: object, host: str, port: int, log_level: str) -> bool:
    """Serve ``web`` with uvicorn until stopped; False if it did not start. The telemetry
    WebSocket is not compressed: per-message deflate is the web process's largest cost per
    message (bench/ws_clients.py: 153 us of 198 with it, 45 without), once per client, for
    1.7 instead of 4.8 kB, which loopback and a lab network carry easily."""
    import uvicorn

    server = uvicorn.Server(
        uvicorn.Config(
            web,  # type: ignore[arg-type]
            host=host,
            port=port,
            log_level=log_level,
            lifespan="on",
            ws_per_message_deflate=False,
        )
    )
    return asyncio.run(serve_until_stopped(server))


async def serve_until_stopped(server: object) -> bool:
    """Run uvicorn, printing the console's URL once it is listening."""
    import uvicorn

    assert isinstance(server, uvicorn.Server)
    task = asyncio.create_task(server.serve())
    while not server.started:
        if task.done():
            await task
            return False
        await asyncio.sleep(0.05)
    sock = server.servers[0].sockets[0].getsockname()
    host = "127.0.0.1" if sock[0] in ("0.0.0.0", "::") else sock[0]
    typer.echo(f"needlebench console: http://{host}:{sock[1]}")
    await task
    return True


def check_config(file: Annotated[Path, typer.Argument(help="bench file to validate")]) -> None:
    """Validate a bench file and its needle file; list every problem with its file, field and line."""
    try:
        bench = load_bench(file)
    except ConfigError as exc:
        raise _fail(str(exc)) from None
    f = bench.file
    typer.echo(
        f"{file}: ok - {f.name!r}, needle {bench.needle_config.name!r}, "
        f"{len(f.devices)} devices ({', '.join(d.name for d in f.devices)}), "
        f"controller {f.controller.rate_hz:g} Hz on {f.controller.feedback!r}"
    )
