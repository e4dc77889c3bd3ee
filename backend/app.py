"""``create_app(settings)``: the web process. Its lifespan owns the bench: it starts the core
process, links to it, starts the viser view, and on the way out makes the drives safe."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from backend import __version__
from backend.api import (
    access,
    axes,
    controller,
    devices,
    estimators,
    experiments,
    health,
    plans,
    recordings,
    replay,
    runs,
    schemas,
    shape,
    telemetry,
)
from backend.api.deps import Runtime
from backend.config import load_bench
from backend.core.link import CoreLink, CoreProcess, CoreUnavailableError, TelemetryMirror
from backend.experiments import track
from backend.replay.devices import replay_registry
from backend.replay.serve import ReplaySettings
from backend.runs import install as install_runs
from backend.settings import Settings
from backend.twin.fbg_needle import FbgNeedleTruth
from backend.viz.scene import VizServer

log = logging.getLogger(__name__)

FIRST_TELEMETRY_TIMEOUT_S = 10.0


def _replay_build(settings: Settings) -> ReplaySettings | None:
    if settings.replay is None:
        return None
    return ReplaySettings(
        settings.replay.resolve(),
        rate=settings.replay_rate,
        loop=settings.replay_loop,
        playing=not settings.replay_paused,
    )


def create_app(settings: Settings) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        replay = _replay_build(settings)
        bench = load_bench(
            settings.config_path(), registry=None if replay is None else replay_registry()
        )
        server = bench.file.server
        host = settings.host or server.host
        viser_port = server.viser_port if settings.viser_port is None else settings.viser_port
        twin = bench.file.twin
        mirror = TelemetryMirror(
            fbg_truth=FbgNeedleTruth(twin.fbg_needle) if twin and twin.fbg_needle else None
        )
        core = CoreProcess(
            bench.path,
            log_level=logging.getLevelName(settings.log_level.upper()),
            installers=(track.install, install_runs) if replay is None else (),
            build=replay,
        )
        endpoints = await asyncio.to_thread(core.start)
        link = CoreLink(endpoints, mirror)
        viz: VizServer | None = None
        try:
            await link.start()
            for _ in range(int(FIRST_TELEMETRY_TIMEOUT_S / 0.05)):
                if mirror.latest is not None:
                    break
                await asyncio.sleep(0.05)
            if settings.viz:
                viz = VizServer(host, viser_port, mirror, bench.needle.outer_radius_mm)
                await asyncio.to_thread(viz.start)
            app.state.runtime = Runtime(
                settings,
                bench,
                core,
                link,
                mirror,
                viser_port if viz else None,
                viz_status=viz.status if viz else None,
            )
            yield
        finally:
            app.state.runtime = None
            if viz is not None:
                await asyncio.to_thread(viz.stop)
            try:
                await link.request("shutdown", timeout_s=2.0)
            except CoreUnavailableError:
                log.warning("the bench core did not acknowledge shutdown")
            await link.close()
            await asyncio.to_thread(core.stop)

    app = FastAPI(
        title="needlebench",
        version=__version__,
        description="Bench server for tendon-driven active needles: drives, trackers, closed loop.",
        lifespan=lifespan,
    )
    app.state.runtime = None
    # tokens and roles, the control lock and its watchdog, the audit log, CORS (api/access.py)
    access.install(app, settings)
    for router in (
        health.router,
        devices.router,
        controller.router,
        experiments.router,
        plans.router,
        recordings.router,
        replay.router,
        runs.router,
        axes.router,
        estimators.router,
        shape.router,
        telemetry.router,
    ):
        app.include_router(router)
    schemas.document_error_bodies(app)
    app.mount("/", StaticFiles(directory=settings.static_path(), html=True), name="console")
    return app
