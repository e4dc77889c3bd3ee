"""The twin's insertion and spin axes: the bevel-tip bicycle of seed 002 in the medium."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
import viser.transforms as vtf
from hypothesis import given
from hypothesis import strategies as st

from backend.config import (
    DriveTrainConfig,
    NotchedNeedleConfig,
    SteeringConfig,
    TwinConfig,
    load_needle,
)
from backend.models.bicycle import (
    BicycleParams,
    InsertionStep,
    planar_tip_path,
    simulate,
    step_transform,
)
from backend.models.notched_needle import NotchedNeedle
from backend.twin import Twin
from backend.twin.relay import RemoteWorld, TwinRelay
from backend.twin.steering import SteeredPath, Steering, step_matrices
from hardware import quaternion
from hardware.clock import SimClock
from hardware.sim.params import ServoParams
from hardware.sim.servo import ServoLaw
from tests.conftest import ROOT


def _fs1() -> NotchedNeedle:
    cfg = load_needle(ROOT / "configs/needles/fs1.yaml")
    assert isinstance(cfg, NotchedNeedleConfig)
    return cfg.design()


FS1 = _fs1()
STEERING = SteeringConfig()
PARAMS = BicycleParams(math.radians(STEERING.phi_deg), STEERING.l1_mm, STEERING.l2_mm)
KAPPA = PARAMS.curvature_per_mm
L2 = PARAMS.l2_mm
INSERT_STEP_MM = 0.05  # one substep at ~25 mm/s is 0.01 mm; coarser keeps the tests quick
SPIN_STEP_RAD = 0.01


def run_plan(path: SteeredPath, plan: list[tuple[str, float]], chunk: int = 5) -> None:
    """Feed the path a plan of ("insert", mm) (negative: retract) and ("spin", rad) moves as
    successive substep states, ``chunk`` substeps per tick."""
    q, psi = [], []
    q_now, psi_now = path.insertion_mm, path.spin_rad
    for kind, amount in plan:
        size = INSERT_STEP_MM if kind == "insert" else SPIN_STEP_RAD
        n = max(1, math.ceil(abs(amount) / size))
        for k in range(1, n + 1):
            q.append(q_now + (amount * k / n if kind == "insert" else 0.0))
            psi.append(psi_now + (amount * k / n if kind == "spin" else 0.0))
        q_now, psi_now = q[-1], psi[-1]
    for i in range(0, len(q), chunk):
        path.follow(q[i : i + chunk], psi[i : i + chunk])


def tip_positions(path: SteeredPath, depths_mm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Where the tip was at each depth, read back from the shaft (the point depth - d behind)."""
    shaft = path.shaft()
    return shaft.frames(shaft.depth_mm - depths_mm)[1]


def steering_frame() -> vtf.SE3:
    """seed 002's frame B when the tip n is at the entry point: l2 behind it (eq. 2)."""
    return vtf.SE3.from_translation(np.array([0.0, 0.0, -L2]))


# -- the model ---------------------------------------------------------------------------------
STEPS = st.lists(
    st.tuples(st.floats(0.0, 5.0), st.floats(-math.pi, math.pi)), min_size=1, max_size=8
)  # (insert mm, spin rad) per step, alone or together


@given(st.floats(0.0, 0.05), STEPS)
def test_the_twin_steps_by_the_models_transform(
    curvature_per_mm: float, steps: list[tuple[float, float]]
) -> None:
    """The twin's batched step matrices are seed 002's eq. 3 as ``bicycle.step_transform``
    computes it, not a copy that could drift from it."""
    insert_mm, spin_rad = (np.array(v) for v in zip(*steps, strict=True))
    got = step_matrices(curvature_per_mm, insert_mm, spin_rad)
    assert got.shape == (len(steps), 4, 4)
    for matrix, (u1, u2) in zip(got, steps, strict=True):
        want = step_transform(curvature_per_mm, InsertionStep(insert_mm=u1, spin_rad=u2))
        np.testing.assert_allclose(matrix, want.as_matrix(), rtol=0.0, atol=1e-12)


def test_single_bend_is_the_arc_of_eq1() -> None:
    path = SteeredPath(PARAMS, entry_mm=0.0)
    run_plan(path, [("insert", 100.0)])
    depths = np.linspace(0.0, 100.0, 201)
    zy = planar_tip_path(KAPPA, L2, 100.0, None, direction=-1.0, spacing_mm=0.5)
    got = tip_positions(path, depths)
    assert np.abs(got[:, 0]).max() < 1e-12  # it stays in the y-z plane
    np.testing.assert_allclose(got[:, [2, 1]], zy, atol=1e-3)
    # frame B turns at kappa = tan(phi)/l1 per mm about its x: the tip's circle is concentric
    # with B's (centre 1/kappa toward -y of the entry, l2 behind it), of radius sqrt(1/k^2+l2^2)
    centre = np.array([0.0, -1.0 / KAPPA, -L2])
    radii = np.linalg.norm(path.rows[:, 5:8] - centre, axis=1)
    np.testing.assert_allclose(radii, math.hypot(1.0 / KAPPA, L2), rtol=1e-9)
    rot, _ = path.shaft().frames(np.zeros(1))
    heading = math.atan2(-rot[0, 1, 2], rot[0, 2, 2])
    assert heading == pytest.approx(KAPPA * 100.0, rel=1e-9)
    assert path.rows.shape[0] == pytest.approx(101, abs=2)  # a sample every ~1 mm, and the tip


def test_a_180_deg_spin_halfway_gives_an_s_in_its_plane() -> None:
    path = SteeredPath(PARAMS, entry_mm=0.0)
    run_plan(path, [("insert", 50.0), ("spin", math.pi), ("insert", 50.0)])
    got = tip_positions(path, np.linspace(0.0, 100.0, 201))
    zy = planar_tip_path(KAPPA, L2, 100.0, 50.0, direction=-1.0, spacing_mm=0.5)
    assert np.abs(got[:, 0]).max() < 1e-9
    np.testing.assert_allclose(got[:, [2, 1]], zy, atol=1e-3)
    single = planar_tip_path(KAPPA, L2, 100.0, None, direction=-1.0, spacing_mm=0.5)
    assert got[-1, 1] - single[-1, 1] > 10.0  # the second half bent back: an S, not an arc


def test_a_90_deg_spin_leaves_the_plane() -> None:
    path = SteeredPath(PARAMS, entry_mm=0.0)
    plan = [("insert", 50.0), ("spin", math.pi / 2.0), ("insert", 50.0)]
    run_plan(path, plan)
    ref, _ = simulate(
        PARAMS,
        [InsertionStep(insert_mm=50.0), InsertionStep(spin_rad=math.pi / 2), InsertionStep(50.0)],
        start=steering_frame(),
    )
    tip = path.shaft().frames(np.zeros(1))[1][0]
    np.testing.assert_allclose(tip, ref[-1], atol=1e-6)
    # spinning +90 deg about the tip's z turns the bevel from curving toward -y to toward +x
    assert tip[0] > 4.0


def test_retracting_goes_back_along_the_path() -> None:
    path = SteeredPath(PARAMS, entry_mm=0.0)
    run_plan(path, [("insert", 40.0), ("spin", math.pi), ("insert", 40.0)])
    way_in = tip_positions(path, np.array([30.0, 60.0]))
    rot_in, _ = path.shaft().frames(np.array([50.0]))  # the shaft where the tip was at 30
    run_plan(path, [("insert", -50.0)])
    shaft = path.shaft()
    rot, pos = shaft.frames(np.zeros(1))
    assert shaft.depth_mm == pytest.approx(30.0)
    np.testing.assert_allclose(pos[0], way_in[0], atol=1e-9)
    np.testing.assert_allclose(rot[0], rot_in[0], atol=1e-9)  # same frame, spin and all
    assert path.rows[-2, 0] <= 30.0 < path.rows[-2, 0] + 1.01  # the deeper part is forgotten
    np.testing.assert_allclose(shaft.path_mm()[-1], pos[0])
    # in again from there: as if it had gone to 30 mm, spun, and gone on
    run_plan(path, [("insert", 30.0)])
    ref, _ = simulate(
        PARAMS,
        [InsertionStep(insert_mm=30.0), InsertionStep(spin_rad=math.pi), InsertionStep(30.0)],
        start=steering_frame(),
    )
    np.testing.assert_allclose(path.shaft().frames(np.zeros(1))[1][0], ref[-1], atol=1e-3)
    assert np.linalg.norm(ref[-1] - way_in[1]) > 1.0  # which is not where it was at 60 mm
    # out of the medium altogether: straight along the entry direction, nothing left inside
    run_plan(path, [("insert", -70.0)])
    np.testing.assert_allclose(path.shaft().frames(np.zeros(1))[1][0], [0.0, 0.0, -10.0])
    assert path.shaft().path_mm().shape == (1, 3)


def test_outside_the_medium_the_needle_is_straight_and_a_spin_sets_the_bevel() -> None:
    path = SteeredPath(PARAMS, entry_mm=10.0)
    run_plan(path, [("insert", 6.0), ("spin", math.pi / 2.0)])
    shaft = path.shaft()
    assert shaft.depth_mm == 0.0
    np.testing.assert_allclose(shaft.frames(np.array([0.0, 50.0]))[1], [[0, 0, -4], [0, 0, -54]])
    run_plan(path, [("insert", 24.0)])  # 20 mm into the medium, curving toward +x
    ref, _ = simulate(PARAMS, [InsertionStep(spin_rad=math.pi / 2), InsertionStep(20.0)],
                      start=steering_frame())  # fmt: skip
    np.testing.assert_allclose(path.shaft().frames(np.zeros(1))[1][0], ref[-1], atol=1e-6)


def test_the_path_stays_bounded_in_memory() -> None:
    path = SteeredPath(PARAMS, entry_mm=0.0, capacity=16)
    run_plan(path, [("insert", 50.0)])
    assert path.rows.shape[0] == 16
    zy = planar_tip_path(KAPPA, L2, 50.0, None, direction=-1.0, spacing_mm=50.0)
    tip = path.shaft().frames(np.zeros(1))[1][0]
    np.testing.assert_allclose(tip[[2, 1]], zy[-1], atol=1e-6)
    assert path.rows[0, 0] > 30.0  # the part nearest the entry went first


def test_drive_trains_are_checked() -> None:
    with pytest.raises(ValueError, match="lead_mm"):
        Steering(SteeringConfig(insertion=DriveTrainConfig(gear_ratio=16.0)))
    with pytest.raises(ValueError, match="rotary"):
        Steering(SteeringConfig(spin=DriveTrainConfig(gear_ratio=64.0, lead_mm=1.0)))
    with pytest.raises(ValueError, match="share the name"):
        Steering(SteeringConfig(insertion_actuator="axis", spin_actuator="axis"))
    with pytest.raises(ValueError, match="named 'tendon_pos'"):
        Twin(TwinConfig(steering=SteeringConfig(spin_actuator="tendon_pos")), FS1, SimClock())


# -- the twin ----------------------------------------------------------------------------------
def steered_twin(entry_mm: float = 0.0) -> tuple[Twin, SimClock]:
    clock = SimClock()
    cfg = TwinConfig(steering=SteeringConfig(entry_mm=entry_mm))
    return Twin(cfg, FS1, clock), clock


def drive(twin: Twin, axis: str) -> ServoLaw:
    servo = ServoLaw(ServoParams(), current_limit_a=0.3)
    twin.actuator(axis).attach_drive(servo)
    return servo


def run(twin: Twin, clock: SimClock, seconds: float, tick_s: float = 0.01) -> None:
    for _ in range(round(seconds / tick_s)):
        clock.advance(tick_s)
        twin.advance_to(clock.now())


INSERTION_RAD_PER_MM = 2 * math.pi * STEERING.insertion.gear_ratio / 2.0  # lead 2 mm
SPIN_RAD_PER_RAD = STEERING.spin.gear_ratio
TENDON_RAD_PER_MM = 2 * math.pi * 16 / 0.5


def test_drives_move_the_stage_as_the_drive_train_says() -> None:
    twin, clock = steered_twin(entry_mm=10.0)
    insertion, spin = drive(twin, "insertion"), drive(twin, "spin")
    insertion.set_position(0.0, 40.0 * INSERTION_RAD_PER_MM)
    spin.set_position(0.0, math.pi * SPIN_RAD_PER_RAD)
    run(twin, clock, 0.06)
    m = STEERING.insertion.motor
    no_load_motor_rad_s = m.supply_voltage_v / (m.torque_constant_mnm_per_a * 1e-3)
    lead_mm, gear = 2.0, STEERING.insertion.gear_ratio
    # linear: mm = motor rad / (2 pi gear) * lead, at up to the motor's no-load speed (26.5 mm/s)
    ins = twin.actuator("insertion")
    speed_mm_s = ins.motor_speed_rad_s * lead_mm / (2 * math.pi * gear)
    no_load_mm_s = no_load_motor_rad_s * lead_mm / (2 * math.pi * gear)
    assert 0.85 * no_load_mm_s < speed_mm_s < no_load_mm_s
    truth = twin.truth()
    assert truth.insertion_mm == pytest.approx(ins.motor_angle_rad * lead_mm / (2 * math.pi * gear))
    # rotary: output rad = motor rad / gear (20.8 rad/s unloaded)
    sp = twin.actuator("spin")
    spin_rad_s = sp.motor_speed_rad_s / SPIN_RAD_PER_RAD
    assert (
        0.85 * no_load_motor_rad_s / SPIN_RAD_PER_RAD
        < spin_rad_s
        < no_load_motor_rad_s / SPIN_RAD_PER_RAD
    )
    assert truth.spin_deg == pytest.approx(math.degrees(sp.motor_angle_rad / SPIN_RAD_PER_RAD))
    run(twin, clock, 2.5)
    truth = twin.truth()
    assert truth.insertion_mm == pytest.approx(40.0, abs=0.01)
    assert truth.depth_mm == pytest.approx(30.0, abs=0.01)
    assert truth.spin_deg == pytest.approx(180.0, abs=0.1)
    assert truth.bend_deg == 0.0  # the tendons were never pulled
    # spun 180 deg before it met the medium: the bevel curves it toward +y
    assert truth.depth_mm is not None
    assert truth.steered_tip_mm is not None
    zy = planar_tip_path(KAPPA, L2, truth.depth_mm, None, direction=1.0, spacing_mm=100.0)
    np.testing.assert_allclose(np.array(truth.steered_tip_mm)[[0, 2, 1]], [0.0, *zy[-1]], atol=1e-3)


def distance_to_polyline(point: npt.NDArray[np.float64], line: npt.NDArray[np.float64]) -> float:
    a, b = line[:-1], line[1:]
    ab = b - a
    w = np.clip(np.sum((point - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    return float(np.linalg.norm(a + w[:, None] * ab - point, axis=1).min())


def test_body_pose_and_centerline_combine_path_and_bend() -> None:
    twin, clock = steered_twin()
    insertion, spin, tendon = (
        drive(twin, "insertion"),
        drive(twin, "spin"),
        drive(twin, "tendon_pos"),
    )
    insertion.set_position(0.0, 60.0 * INSERTION_RAD_PER_MM)
    spin.set_position(0.0, math.radians(90.0) * SPIN_RAD_PER_RAD)
    tendon.set_position(0.0, 1.0 * TENDON_RAD_PER_MM)
    run(twin, clock, 3.0)
    theta = twin.theta_at()
    assert math.degrees(theta) > 5.0
    truth = twin.truth()
    assert truth.steered_tip_mm is not None
    assert truth.steered_tip_wxyz is not None
    tip_pos = np.array(truth.steered_tip_mm)
    tip_rot = vtf.SO3(np.array(truth.steered_tip_wxyz)).as_matrix()
    centerline = twin.centerline_mm()
    pos0, quat0 = twin.body_pose(0.0)
    np.testing.assert_allclose(centerline[-1], pos0, atol=1e-12)
    base, _ = twin.body_pose(FS1.length_mm)
    np.testing.assert_allclose(centerline[0], base, atol=1e-12)
    np.testing.assert_allclose(base, [0.0, 0.0, 60.0 - FS1.length_mm], atol=1e-9)  # straight out
    length = np.linalg.norm(np.diff(centerline, axis=0), axis=1).sum()
    assert length == pytest.approx(FS1.length_mm, rel=0.005)  # the model's l2 lengthens it a bit
    # the bend is the needle model's, relative to the steered tip frame
    model_tip, heading = FS1.frame_at(0.0, theta)
    local = tip_rot.T @ (pos0 - tip_pos)
    np.testing.assert_allclose(local, model_tip - np.array([0.0, 0.0, FS1.length_mm]), atol=1e-9)
    rel = tip_rot.T @ vtf.SO3(quat0).as_matrix()
    np.testing.assert_allclose(rel, vtf.SO3.from_y_radians(heading).as_matrix(), atol=1e-9)
    # proximal of the flexure the shaft lies on the traced path
    shaft_pose, _ = twin.body_pose(30.0)
    assert distance_to_polyline(shaft_pose, twin.steering_path_mm()) < 1e-9


def test_history_reports_the_steered_past() -> None:
    twin, clock = steered_twin()
    drive(twin, "insertion").set_position(0.0, 30.0 * INSERTION_RAD_PER_MM)
    run(twin, clock, 0.6)
    t_past, (past_pos, _) = clock.now(), twin.body_pose(0.0)
    run(twin, clock, 0.3)
    now_pos, _ = twin.body_pose(0.0)
    assert np.linalg.norm(now_pos - past_pos) > 5.0
    # the tip was the live end of the path then, it lies between samples now: a 1 mm chord
    np.testing.assert_allclose(twin.body_pose(0.0, t_past)[0], past_pos, atol=1e-3)


def test_without_steering_nothing_changes() -> None:
    clock = SimClock()
    twin = Twin(TwinConfig(), FS1, clock)
    drive(twin, "tendon_pos").set_position(0.0, 1.0 * TENDON_RAD_PER_MM)
    run(twin, clock, 1.0)
    theta = twin.theta_at()
    np.testing.assert_array_equal(twin.centerline_mm(), FS1.centerline_mm(theta))
    pos, heading = FS1.frame_at(5.0, theta)
    np.testing.assert_array_equal(twin.body_pose(5.0)[0], pos)
    np.testing.assert_array_equal(twin.body_pose(5.0)[1], quaternion.about_y(heading))
    truth = twin.truth()
    assert truth.insertion_mm is None
    assert truth.steered_tip_mm is None
    assert twin.steering_path_mm().shape == (0, 3)
    with pytest.raises(KeyError):
        twin.actuator("insertion")


def test_remote_world_sees_the_steered_needle() -> None:
    twin, clock = steered_twin()
    insertion, spin, tendon = (
        drive(twin, "insertion"),
        drive(twin, "spin"),
        drive(twin, "tendon_pos"),
    )
    insertion.set_position(0.0, 50.0 * INSERTION_RAD_PER_MM)
    tendon.set_position(0.0, 1.0 * TENDON_RAD_PER_MM)
    relay = TwinRelay(twin)
    remote = RemoteWorld(relay.name, relay.records, twin.config, FS1)
    try:

        def tick(seconds: float) -> None:
            for _ in range(round(seconds / 0.01)):
                clock.advance(0.01)
                twin.advance_to(clock.now())
                relay.publish()

        tick(1.0)
        spin.hold(math.radians(120.0) * SPIN_RAD_PER_RAD)
        tick(0.5)
        # the past, from the records (per tick) and from the twin's history (per substep)
        t_moving = clock.now() - 0.1
        twin_past, _ = twin.body_pose(0.0, t_moving)
        np.testing.assert_allclose(remote.body_pose(0.0, t_moving)[0], twin_past, atol=1e-3)
        tick(2.0)
        insertion.hold(35.0 * INSERTION_RAD_PER_MM)  # and back a little (no feed-forward)
        tick(1.0)
        assert twin.truth().insertion_mm == pytest.approx(35.0, abs=0.01)
        for s in (0.0, 2.0, 8.0, 40.0, FS1.length_mm):
            pos, quat = twin.body_pose(s)
            r_pos, r_quat = remote.body_pose(s)
            np.testing.assert_allclose(r_pos, pos, atol=1e-12)
            np.testing.assert_allclose(r_quat, quat, atol=1e-12)
        np.testing.assert_allclose(remote.centerline_mm(), twin.centerline_mm(), atol=1e-12)
        path = twin.steering_path_mm()
        assert path.shape[0] < 40  # the retraction reached the remote copy too
        np.testing.assert_allclose(remote.steering_path_mm(), path, atol=1e-12)
    finally:
        remote.close()
        relay.close()
