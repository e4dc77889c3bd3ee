"""The twin's physics: self-locking drives, eq. 6 at rest, dynamics, history."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.config import MismatchConfig, TwinConfig, load_bench, load_needle
from backend.twin import Twin
from backend.twin.fbg_needle import KNOT_S, FbgNeedleTruth
from hardware.clock import SimClock
from hardware.sim.params import ServoParams
from hardware.sim.servo import ServoLaw
from tests.conftest import ROOT

FS1 = load_needle(ROOT / "configs/needles/fs1.yaml").design()


def make_twin(**kw: object) -> tuple[Twin, SimClock]:
    clock = SimClock()
    return Twin(TwinConfig(**kw), FS1, clock), clock  # type: ignore[arg-type]


def drive(twin: Twin, axis: str) -> ServoLaw:
    servo = ServoLaw(ServoParams(), current_limit_a=0.3)
    twin.actuator(axis).attach_drive(servo)
    return servo


RAD_PER_MM = 2 * math.pi * 16 / 0.5


def test_static_bend_follows_eq6() -> None:
    """Pull one tendon to eq. 6's dL(theta) and pay the antagonist out by eq. 7's path
    lengthening: the nominal needle settles at theta."""
    twin, clock = make_twin(mismatch=MismatchConfig())
    pos, neg = drive(twin, "tendon_pos"), drive(twin, "tendon_neg")
    target = math.radians(15.0)
    pos.set_position(0.0, FS1.kinematics.retraction_mm(target) * RAD_PER_MM)
    neg.set_position(0.0, -FS1.kinematics.kinematic_mm(target) * RAD_PER_MM)
    clock.advance(3.0)
    twin.advance_to(clock.now())
    truth = twin.truth()
    assert truth.bend_deg == pytest.approx(15.0, abs=0.05)
    assert truth.tendon_force_n[0] == pytest.approx(0.2743 * 15.0, rel=0.01)  # eq. 11
    assert truth.tendon_force_n[1] == pytest.approx(0.0, abs=0.02)  # paid out: slack, never pushing


def test_unpowered_drive_holds_under_tension() -> None:
    twin, clock = make_twin()
    pos = drive(twin, "tendon_pos")
    pos.set_position(0.0, 2.0 * RAD_PER_MM)
    clock.advance(2.0)
    twin.advance_to(clock.now())
    held = twin.truth()
    assert held.tendon_force_n[0] > 3.0
    pos.off()  # e-stop: no current
    clock.advance(2.0)
    twin.advance_to(clock.now())
    after = twin.truth()
    assert after.motor_current_a[0] == 0.0
    assert after.nut_mm[0] == pytest.approx(held.nut_mm[0], abs=1e-3)  # M3 x 0.5 is self-locking
    assert after.bend_deg == pytest.approx(held.bend_deg, abs=0.05)


def test_drive_speed_is_limited_by_the_supply() -> None:
    twin, clock = make_twin()
    pos = drive(twin, "tendon_pos")
    pos.set_position(0.0, 5.0 * RAD_PER_MM)
    clock.advance(0.3)
    twin.advance_to(clock.now())
    speed_mm_s = twin.actuator("tendon_pos").nut_speed_mm_s
    # no-load speed 6 V / 4.5 mV s = 1333 rad/s -> 6.6 mm/s at the nut; less under load
    assert 3.0 < speed_mm_s < 6.7


def test_history_reports_the_past() -> None:
    twin, clock = make_twin()
    pos = drive(twin, "tendon_pos")
    pos.set_position(0.0, 1.5 * RAD_PER_MM)
    samples = []
    for _ in range(100):
        clock.advance(0.01)
        twin.advance_to(clock.now())
        samples.append((clock.now(), twin.truth().bend_deg))
    t_past, bend_past = samples[60]
    assert math.degrees(twin.theta_at(t_past)) == pytest.approx(bend_past, abs=1e-6)
    assert twin.theta_at(None) == twin.bending.theta


def test_rng_streams_are_reproducible_and_independent() -> None:
    a, _ = make_twin(seed=3)
    b, _ = make_twin(seed=3)
    assert a.rng("em").normal() == b.rng("em").normal()
    assert a.rng("em").normal() != a.rng("fbg").normal()


def test_fbg_needle_curvatures_are_the_knots_solved_ahead_and_interpolated() -> None:
    """The FBG needle solves 0.2 s of 5 ms knots at a time and keeps them: whatever the
    batches an emulator asks for, a time on a knot gets that knot's solution and a time
    between two gets their linear interpolation, as if each were solved on its own."""
    cfg = load_bench(ROOT / "configs/sim.yaml").file.twin
    assert cfg is not None
    fbg = cfg.fbg_needle
    assert fbg is not None
    truth = FbgNeedleTruth(fbg)
    from_tip = np.array([10.0, 30.0, 65.0, 100.0, 130.0])  # the last is outside the tissue
    from_base = fbg.insertion_depth_mm - from_tip[:4]

    def knot(k: int) -> np.ndarray:
        omega, grid = FbgNeedleTruth(fbg)._omega(np.array([k * KNOT_S]), from_base)
        return omega[0, :2, grid.sensor_index]  # (sensors, 2)

    rng = np.random.default_rng(7)
    t0 = 0.0
    for batch in range(60):  # irregular batches, with jumps beyond the kept block
        t = t0 + np.sort(rng.random(int(rng.integers(1, 15)))) * 0.012
        got = truth.curvatures_per_mm(from_tip, t)
        assert np.all(got[:, 4] == 0.0)
        for i, ti in enumerate(t):
            k = int(np.floor(ti / KNOT_S))
            f = ti / KNOT_S - k
            want = (1 - f) * knot(k) + f * knot(k + 1)
            assert got[i, :4] == pytest.approx(want, rel=1e-9, abs=1e-15)
        t0 = t[-1] + (0.5 if batch % 20 == 19 else 0.0)
