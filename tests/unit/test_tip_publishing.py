"""The tip beside the angle on the simulated MR-tracked bench (simulated clock): the MRI
estimator's ``TipEstimate`` on ``estimates/<name>/tip`` (never on the angle's topic, which the
controller and the fusion read), in the estimator rows ``/api/estimators`` serves, and as the
marker the viser view draws (seed 003, Fig. 11)."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import pytest
import yaml
from fastapi import FastAPI

from backend.api.estimators import router
from backend.config import load_bench
from backend.core.bench import BenchCore
from backend.core.link import TelemetryMirror
from backend.estimation.mri_tip import tip_error_std_mm
from backend.experiments.simclock import sim_clock_data
from backend.records import AngleEstimate, TipEstimate
from backend.viz.scene import MM, MRI_DIRECTION_MM, VizServer, mri_tip_marker
from hardware.clock import SimClock
from tests.conftest import ROOT, free_port

pytestmark = pytest.mark.timeout(60)

NOISE_MM = 0.6  # seed 003, per axis and coil; the bench file's emulator
SPACING_MM, BEYOND_MM = 20.0, 5.0  # sim-mri.yaml: coils 5 and 25 mm from the tip


@pytest.fixture(scope="module")
def mri_core(tmp_path_factory: pytest.TempPathFactory) -> Iterator[BenchCore]:
    """sim-mri.yaml on the simulated clock (the OpenIGTLink emulator swapped for the
    in-process coils reading the same twin), run for 2 s at rest."""
    path = tmp_path_factory.mktemp("mri") / "sim-mri.yaml"
    data = sim_clock_data(load_bench(ROOT / "configs" / "sim-mri.yaml"))
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    core = BenchCore(load_bench(path), SimClock())
    core.connect()
    try:
        core.run_for(2.0)
        yield core
    finally:
        core.close()


@pytest.fixture(scope="module")
def snapshot(mri_core: BenchCore) -> dict[str, Any]:
    """The snapshot as the web side gets it: through JSON."""
    snap: dict[str, Any] = json.loads(json.dumps(mri_core.snapshot(mri_core.clock.now())))
    return snap


def test_the_tip_pose_goes_on_its_own_topic_beside_the_angle(mri_core: BenchCore) -> None:
    tip = mri_core.bus.latest("estimates/mri_angle/tip")
    angle = mri_core.bus.latest("estimates/mri_angle")
    assert isinstance(tip, TipEstimate)
    assert isinstance(angle, AngleEstimate)  # the feedback's topic holds angles only
    assert (tip.seq, tip.host_time_s, tip.angle_deg) == (
        angle.seq,
        angle.host_time_s,
        angle.angle_deg,
    )
    assert mri_core.clock.now() - tip.host_time_s < 0.2  # 15 Hz, 50 ms latency
    history = list(mri_core.bus.topic("estimates/mri_angle/tip").history)
    assert len(history) >= 20  # ~15 Hz over the 2 s
    # at rest the tip is where the twin's needle ends, within what 0.6 mm per coil allows
    assert mri_core.twin is not None
    truth, _ = mri_core.twin.body_pose(0.0)
    along, across = tip_error_std_mm(NOISE_MM, SPACING_MM, BEYOND_MM)
    err = np.asarray([t.tip_mm for t in history]) - np.asarray(truth)
    assert np.sqrt((err**2).sum(axis=1).mean()) < 1.5 * math.hypot(along, across, across)
    assert np.abs(err.mean(axis=0)).max() < 4 * across / math.sqrt(len(history))
    for t in history:
        assert math.fsum(v * v for v in t.direction) == pytest.approx(1.0, abs=1e-9)
    # nothing but the angles reached the fusion: it took each of them once
    angles = mri_core.bus.topic("estimates/mri_angle")
    assert all(isinstance(a, AngleEstimate) for a in angles.history)
    assert angles.count == len(history) == len(angles.history)
    (fused,) = mri_core.fused_estimators
    assert fused.used + fused.rejected + fused.unmatched == angles.count


def test_the_estimator_rows_carry_the_tip(mri_core: BenchCore, snapshot: dict[str, Any]) -> None:
    rows = {r["name"]: r for r in snapshot["angles"]}
    mri = rows["mri_angle"]
    tip = mri_core.bus.latest("estimates/mri_angle/tip")
    assert isinstance(tip, TipEstimate)
    assert mri["tip_mm"] == pytest.approx(list(tip.tip_mm), abs=1e-6)
    assert mri["direction"] == pytest.approx(list(tip.direction), abs=1e-6)
    assert mri["plane_mm"] is None
    assert 0.0 <= mri["tip_age_s"] < 0.2
    fused = rows["mri_fused"]  # an estimator without a tip of its own
    assert (fused["tip_mm"], fused["direction"], fused["tip_age_s"]) == (None, None, None)


async def _get(app: FastAPI, path: str) -> Any:
    """``GET path`` through the real ASGI stack, in process."""
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as client:
        response = await client.get(path)
    assert response.status_code == 200, response.text
    return response.json()


def test_api_estimators_serves_the_rows_with_the_tip_fields(snapshot: dict[str, Any]) -> None:
    mirror = TelemetryMirror()
    mirror.update(snapshot)
    app = FastAPI()
    app.include_router(router)
    app.state.runtime = SimpleNamespace(mirror=mirror)
    body = asyncio.run(_get(app, "/api/estimators"))
    assert body["feedback"] == "mri_fused"
    rows = {r["name"]: r for r in body["estimators"]}
    assert set(rows) == {"mri_angle", "mri_fused"}
    assert rows["mri_angle"]["tip_mm"] == snapshot["angles"][0]["tip_mm"]
    assert len(rows["mri_angle"]["direction"]) == 3
    for row in rows.values():
        assert {"tip_mm", "direction", "plane_mm", "tip_age_s"} <= set(row)


def test_the_view_draws_the_mri_tip_and_its_direction(snapshot: dict[str, Any]) -> None:
    row = next(r for r in snapshot["angles"] if r["name"] == "mri_angle")
    got = mri_tip_marker(snapshot)
    assert got is not None
    tip, segment = got
    np.testing.assert_allclose(tip, np.asarray(row["tip_mm"]) * MM, atol=1e-12)
    assert segment.shape == (1, 2, 3)
    step = (segment[0, 1] - segment[0, 0]).astype(float)
    np.testing.assert_allclose(
        step, np.asarray(row["direction"]) * MRI_DIRECTION_MM * MM, atol=1e-7
    )
    # a snapshot without an MR tip draws nothing
    assert mri_tip_marker({"angles": [{**row, "tip_mm": None}]}) is None
    assert mri_tip_marker({"angles": [{**row, "kind": "em_bend_angle"}]}) is None
    assert mri_tip_marker({}) is None
    # and the real view, on loopback: the marker appears where the row puts it
    mirror = TelemetryMirror()
    viz = VizServer("127.0.0.1", free_port(), mirror, needle_radius_mm=0.5)
    viz.start()
    try:
        mirror.update(snapshot)
        viz.update()
        assert viz._mri_tip.visible
        np.testing.assert_allclose(viz._mri_tip.position, tip, atol=1e-7)
        mirror.update({**snapshot, "angles": [{**row, "tip_mm": None}]})
        viz.update()
        assert not viz._mri_tip.visible
    finally:
        viz.stop()
