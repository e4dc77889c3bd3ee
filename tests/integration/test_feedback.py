"""Choosing and fusing the feedback on the simulated bench (simulated clock)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from backend.config import load_bench
from backend.core.bench import BenchCore, CommandError
from backend.records import ControlRecord
from hardware.clock import SimClock
from tests.conftest import sim_clock_bench_file


@pytest.fixture
def core(tmp_path: Path) -> Iterator[BenchCore]:
    c = BenchCore(load_bench(sim_clock_bench_file(tmp_path)), SimClock())
    c.connect()
    c.run_for(0.2)
    try:
        yield c
    finally:
        c.close()


def _errors(core: BenchCore, seconds: float) -> dict[str, float]:
    """Mean absolute error against the twin's truth of the raw and the fused EM angle, and of
    the true bend against the reference, over ``seconds`` after 10 s of settling."""
    assert core.twin is not None
    twin = core.twin
    rows: list[tuple[float, float, float, float, float]] = []

    def on(_topic: str, s: ControlRecord) -> None:
        raw, fused = core.bus.latest("estimates/em_angle"), core.bus.latest("estimates/em_fused")
        if raw is None or fused is None or s.reference_deg is None:
            return
        rows.append(
            (s.host_time_s, twin.truth().bend_deg, raw.angle_deg, fused.angle_deg, s.reference_deg)
        )

    core.bus.subscribe("controller", on)
    core.command("set_reference", {"waveform": "sine", "amplitude_deg": 20, "period_s": 10})
    core.run_for(10.0 + seconds)
    a = np.array(rows)
    a = a[a[:, 0] > a[0, 0] + 10.0]
    _t, truth, raw, fused, ref = a.T
    return {
        "raw": float(np.mean(np.abs(raw - truth))),
        "fused": float(np.mean(np.abs(fused - truth))),
        "tracking": float(np.mean(np.abs(truth - ref))),
    }


def test_fused_em_angle_has_at_most_half_the_raw_error(core: BenchCore) -> None:
    """Issue 6's acceptance, with the loop closed on the raw EM angle (the paper's bench) so
    the comparison is of estimators on the same motion."""
    core.command("set_feedback", {"estimator": "em_angle"})
    e = _errors(core, 20.0)
    print(f"EM bend error vs truth: raw {e['raw']:.3f} deg, fused {e['fused']:.3f} deg")
    assert e["raw"] > 0.5  # the EM tracker's +/-2 deg fluctuation (seed 000, section 4)
    assert e["fused"] <= 0.5 * e["raw"], e
    fused = core.fused_estimators[0]
    assert 0.8 < fused.scale < 1.0  # it learnt that the real needle bends less than designed
    assert fused.rejected == 0


def test_closing_the_loop_on_the_fused_angle_tracks_better(core: BenchCore) -> None:
    assert core.feedback == "em_fused"  # the shipped bench's default
    fused = _errors(core, 10.0)
    core.command("stop", {})
    core.command("disarm", {})
    core.command("set_feedback", {"estimator": "em_angle"})
    raw = _errors(core, 10.0)
    print(
        f"tracking error: on em_fused {fused['tracking']:.3f} deg, on em_angle {raw['tracking']:.3f} deg"
    )
    assert fused["tracking"] < 0.6 * raw["tracking"]


def test_feedback_switches_only_while_idle(core: BenchCore) -> None:
    with pytest.raises(CommandError, match="no bend-angle estimator named 'nope'") as exc:
        core.command("set_feedback", {"estimator": "nope"})
    assert exc.value.status == 422
    core.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    with pytest.raises(CommandError, match="only while idle \\(the controller is running\\)"):
        core.command("set_feedback", {"estimator": "em_angle"})
    assert core.feedback == "em_fused"
    core.command("stop", {})
    core.command("disarm", {})
    core.command("set_feedback", {"estimator": "em_angle"})
    snap = core.snapshot(core.clock.now())
    assert snap["controller"]["feedback"] == "em_angle"
    assert set(snap["controller"]["feedback_options"]) == {"em_angle", "em_fused"}
    core.command("set_reference", {"waveform": "constant", "offset_deg": 5})
    core.run_for(3.0)
    assert core.controller.state.value == "running"
    assert abs(core.twin.truth().bend_deg - 5.0) < 1.5  # type: ignore[union-attr]


def test_a_lost_tracker_silences_the_fused_angle_and_the_loop_holds(core: BenchCore) -> None:
    core.command("set_reference", {"waveform": "constant", "offset_deg": 8})
    core.run_for(3.0)
    core.devices["em"].device.unplug("distal")
    core.run_for(0.12)
    last = core.bus.latest("estimates/em_fused")
    assert core.clock.now() - last.host_time_s > 0.0  # no fused estimate after the tracker died
    core.run_for(0.2)
    fault = core.controller.fault
    assert fault is not None
    assert fault.code == "stale_feedback"
    assert "em_fused" in fault.message
    held = core.bus.latest("devices/motor_pos").position
    core.run_for(0.5)
    s = core.bus.latest("devices/motor_pos")
    assert s.enabled
    assert s.position == pytest.approx(held, abs=0.002)
    # the tracker comes back: the fused angle returns, and a reset lets the loop close again
    core.devices["em"].device.unplug("distal", missing=False)
    core.run_for(0.2)
    assert core.clock.now() - core.bus.latest("estimates/em_fused").host_time_s < 0.01
    core.command("reset", {})
    core.command("set_reference", {"waveform": "constant", "offset_deg": 8})
    core.run_for(2.0)
    assert core.controller.state.value == "running"


# -- the FBG shape's tip angle as the feedback ----------------------------------------------------
FBG_GAPS = (0, 2, 3, 5)  # the notches whose gaps carry an active area, tip first
FBG_FIBRE_RADIUS_MM = 0.02
FBG_GRATING_STEP_NM = 10.0
FBG_SOLVE_RATE_HZ = 200.0
FBG_MAX_LAG_S = 0.02


def _fbg_on_the_flexure(tmp_path: Path) -> Path:
    """The shipped bench on the simulated clock, its FBG fibres moved onto the tendon needle.

    The twin's own FBG needle bends by itself, so closing the loop on it could not track. Here
    the fibres of ``fbg-sim`` run along FS I and have an active area in four of its six notch
    gaps, where all its bending is (the walls between are rigid). For the bend angle the
    notched section is then the rod made of its gaps, n h = 2.76 mm long, of constant
    curvature: the needle file below gives the shape solver that rod (active areas at the
    gaps' places in it, insertion depth n h) and the exact calibration of the emulated
    gratings, turned so the flexure's bending plane is the model's y-z plane. A fibre 0.02 mm
    off the axis keeps the notches' strain (0.16 1/mm at 25 deg) at 0.3 %, and 10 nm between
    gratings keeps their peaks apart."""
    import yaml

    from backend.experiments.simclock import sim_clock_data
    from hardware.sim.fbg_physics import FbgArrayPhysics
    from tests.conftest import SIM

    bench = load_bench(SIM)
    flexure = bench.needle
    spans = flexure.notch_spans_from_tip_mm()
    on_flexure = tuple(0.5 * (spans[j][0] + spans[j][1]) for j in FBG_GAPS)
    in_rod = tuple((j + 0.5) * flexure.notch_height_mm for j in FBG_GAPS)
    physics = FbgArrayPhysics.nominal(
        on_flexure, fiber_radius_mm=FBG_FIBRE_RADIUS_MM, wavelength_step_nm=FBG_GRATING_STEP_NM
    )
    per_curvature = physics.shift_per_curvature_nm_mm()  # (areas, channels, 2), nm per 1/mm
    compensate = np.eye(physics.channels) - 1.0 / physics.channels
    # the model's (w1, w2) = the flexure's (k_y, -k_x): a positive bend is a positive w1
    turn = np.array([[0.0, 1.0], [-1.0, 0.0]])
    needle = {
        "kind": "fbg",
        "name": "FS I with fibres in its notches",
        "length_mm": flexure.length_mm,
        "diameter_mm": 2.0,
        "youngs_modulus_gpa": 83.0,
        "poisson_ratio": 0.33,
        "channels": physics.channels,
        "active_areas": [
            {
                "distance_from_tip_mm": d,
                "weight": 1.0 / len(in_rod),
                "calibration_per_m_per_nm": (
                    1e3 * turn @ np.linalg.pinv(compensate @ per_curvature[a])
                ).tolist(),
            }
            for a, d in enumerate(in_rod)
        ],
        "reference_wavelengths_nm": physics.base_wavelength_nm.tolist(),
    }
    (tmp_path / "fbg-on-fs1.yaml").write_text(yaml.safe_dump(needle))
    data = sim_clock_data(bench, keep_shape_estimators=True)
    (fbg,) = [d for d in data["devices"] if d["name"] == "fbg"]
    assert fbg["backend"] == "fbg-sim"
    params = {
        k: v for k, v in fbg["params"].items() if k not in ("fiber_angle_offsets_deg", "gains")
    }
    fbg["params"] = params | {
        "body": "flexure",
        "active_areas_from_tip_mm": list(on_flexure),
        "fiber_radius_mm": FBG_FIBRE_RADIUS_MM,
        "wavelength_step_nm": FBG_GRATING_STEP_NM,
    }
    (est,) = [e for e in data["estimators"] if e["kind"] == "fbg_shape"]
    est |= {
        "needle": str(tmp_path / "fbg-on-fs1.yaml"),
        "model": "single",
        "insertion_depth_mm": flexure.notch_count * flexure.notch_height_mm,
        "max_solve_rate_hz": FBG_SOLVE_RATE_HZ,
    }
    path = tmp_path / "fbg-feedback.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_closing_the_loop_on_the_fbg_tip_angle_tracks(tmp_path: Path) -> None:
    """The whole FBG path in the loop: peaks from the twin's flexure, the shape solved in the
    estimator's worker process, its tip angle the controller's feedback, the tendons moving the
    flexure the fibres read. The worker runs on the wall clock and the simulated clock ~3x
    faster, so the bench waits 2 ms whenever the newest angle is more than 20 ms (simulated)
    old: without that the loop would fault on stale feedback on a busy machine, which says
    nothing about the estimator."""
    import time

    core = BenchCore(load_bench(_fbg_on_the_flexure(tmp_path)), SimClock())
    core.connect()
    try:
        (shape,) = core.shape_estimators
        core.run_for(0.2)
        deadline = time.monotonic() + 20.0  # the worker process starts (imports) first
        while shape.latest is None and time.monotonic() < deadline:
            time.sleep(0.01)
            core.run_for(0.002)
        assert shape.latest is not None, shape.stats.last_error

        def keep_pace(now: float) -> None:
            fb = core.bus.latest("estimates/fbg_shape")
            if fb is not None and now - fb.host_time_s > FBG_MAX_LAG_S:
                time.sleep(0.002)

        core.after_tick.append(keep_pace)
        core.command("set_feedback", {"estimator": "fbg_shape"})
        core.run_for(0.1)  # its angles are published from now on
        assert core.snapshot(core.clock.now())["controller"]["feedback"] == "fbg_shape"
        twin = core.twin
        assert twin is not None
        rows: list[tuple[float, float, float, float]] = []

        def on(_topic: str, s: ControlRecord) -> None:
            fb = core.bus.latest("estimates/fbg_shape")
            if fb is not None and s.reference_deg is not None:
                rows.append((s.host_time_s, twin.truth().bend_deg, fb.angle_deg, s.reference_deg))

        core.bus.subscribe("controller", on)
        # a held bend first: the estimate's own accuracy, free of any lag
        core.command("set_reference", {"waveform": "constant", "offset_deg": 10.0})
        core.run_for(2.0)
        held = np.array(rows)[-250:]  # the last 0.5 s
        core.command("stop", {})
        core.command("disarm", {})
        core.command("set_reference", {"waveform": "sine", "amplitude_deg": 15, "period_s": 5})
        start = core.clock.now()
        core.run_for(10.0)
        assert core.controller.state.value == "running", core.controller.fault
        a = np.array([r for r in rows if r[0] > start + 2.0])
        _t, truth, fbg, ref = a.T
        estimate_error = float(np.mean(np.abs(fbg - truth)))
        tracking = float(np.mean(np.abs(truth - ref)))
        print(
            f"FBG feedback: held 10 deg, |fbg - truth| {np.mean(np.abs(held[:, 2] - held[:, 1])):.4f}"
            f" deg; 15 deg sine, |fbg - truth| {estimate_error:.3f} deg, |truth - reference| "
            f"{tracking:.3f} deg; {shape.stats.solved} solves, {shape.stats.skipped} skipped"
        )
        assert np.mean(np.abs(held[:, 1] - 10.0)) < 0.05  # it holds the bend it is asked for
        assert np.mean(np.abs(held[:, 2] - held[:, 1])) < 0.03  # and the fibres see it
        # on the sine (mean rate 12 deg/s) the estimate lags by its 10 ms peak batches and by
        # the solve, which the pacing keeps under 20 ms: at most ~0.4 deg on average
        assert estimate_error < 0.5
        assert tracking < 0.5
        assert shape.stats.failed == 0
        assert shape.stats.solved > 0.8 * FBG_SOLVE_RATE_HZ * 10.0
    finally:
        core.close()
