"""Tip extrapolation and bend from two MR tracking coils (seed 003, Fig. 11): the geometry,
its noise against the paper's 0.6 mm, and the bend against the twin's truth, over loopback."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given
from hypothesis import strategies as st

from backend.config import MriBendAngleConfig, NotchedNeedleConfig, TwinConfig, load_needle
from backend.estimation.mri_tip import (
    MriBendAngle,
    bend_error_std_deg,
    extrapolate_tip,
    tip_error_std_mm,
)
from backend.models.notched_needle import NotchedNeedle
from backend.recording.encode import encode
from backend.recording.reader import SessionReader
from backend.recording.writer import SessionRecorder
from backend.records import AngleEstimate, TipEstimate
from backend.twin import Twin
from hardware.clock import SimClock, WallClock
from hardware.errors import BenchError
from hardware.mri.emulator import IgtlCoilEmulator
from hardware.mri.igtl import IgtlCoilTracker
from hardware.mri.params import IgtlCoilEmulatorParams, IgtlCoilParams
from hardware.registry import DeviceContext
from hardware.samples import PoseSample, Quality, ToolPose
from hardware.sim.params import ServoParams
from hardware.sim.servo import ServoLaw
from tests.conftest import ROOT

pytestmark = pytest.mark.timeout(30)

_FS1 = load_needle(ROOT / "configs/needles/fs1.yaml")
assert isinstance(_FS1, NotchedNeedleConfig)
FS1 = _FS1.design()
# coils 5 and 25 mm from the tip, both on a rigid distal segment past the flexure (seed 003)
LONG_TIP = dataclasses.replace(FS1, tip_length_mm=30.0)
DISTAL_MM, PROXIMAL_MM = 5.0, 25.0
NOISE_MM = 0.6  # seed 003, section IV-C
RAD_PER_MM = 2 * math.pi * 16 / 0.5  # GP 8 S: 16:1 onto an M3 x 0.5 spindle
ID = (1.0, 0.0, 0.0, 0.0)


def cfg(**kw: Any) -> MriBendAngleConfig:
    return MriBendAngleConfig(name="mri_angle", kind="mri_bend_angle", device="mri", **kw)


def frame(
    distal: npt.ArrayLike, proximal: npt.ArrayLike, seq: int = 1, **quality: Quality
) -> PoseSample:
    def pose(name: str, pos: npt.ArrayLike, q: Quality) -> ToolPose:
        pos = np.asarray(pos, dtype=float)
        return ToolPose(name, (float(pos[0]), float(pos[1]), float(pos[2])), ID, q)

    return PoseSample(
        seq=seq,
        host_time_s=float(seq),
        device_time_s=100.0 + seq,
        tools=(
            pose("coil_distal", distal, quality.get("d", Quality.OK)),
            pose("coil_proximal", proximal, quality.get("p", Quality.OK)),
        ),
    )


def bent_twin(needle: NotchedNeedle, tendon: str, bend_deg: float, seed: int = 0) -> Twin:
    """The real twin, one tendon pulled toward ``bend_deg`` through its drive, advanced 1 s."""
    clock = SimClock()
    twin = Twin(TwinConfig(seed=seed), needle, clock)
    servo = ServoLaw(ServoParams(), current_limit_a=0.3)
    twin.actuator(tendon).attach_drive(servo)
    servo.set_position(0.0, needle.kinematics.retraction_mm(math.radians(bend_deg)) * RAD_PER_MM)
    clock.advance(1.0)
    twin.advance_to(clock.now())
    return twin


finite = st.floats(-200.0, 200.0, allow_nan=False)


@given(
    st.tuples(finite, finite, finite),
    st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.floats(2.0, 50.0),
    st.floats(0.0, 30.0),
)
def test_the_tip_lies_on_the_coils_line_past_the_distal_coil(
    proximal: tuple[float, float, float],
    direction: tuple[float, float, float],
    spacing_mm: float,
    beyond_mm: float,
) -> None:
    u = np.asarray(direction) / np.linalg.norm(direction)
    p_p = np.asarray(proximal)
    p_d = p_p + spacing_mm * u
    line = extrapolate_tip(p_d, p_p, beyond_mm)
    eps = 64 * np.finfo(float).eps * (1.0 + np.abs(p_p).max() + spacing_mm + beyond_mm)
    np.testing.assert_allclose(line.direction, u, atol=eps / spacing_mm)
    np.testing.assert_allclose(line.tip_mm, p_p + (spacing_mm + beyond_mm) * u, atol=eps * 4)
    assert line.spacing_mm == pytest.approx(spacing_mm, rel=1e-12)


@pytest.mark.parametrize(("tendon", "bend_deg"), [("tendon_pos", 12.0), ("tendon_neg", 8.0)])
def test_bend_and_tip_match_the_twins_truth_exactly_without_noise(
    tendon: str, bend_deg: float
) -> None:
    twin = bent_twin(LONG_TIP, tendon, bend_deg)
    truth_deg = twin.truth().bend_deg
    assert abs(truth_deg) > 5.0
    assert math.copysign(1.0, truth_deg) == (1.0 if tendon == "tendon_pos" else -1.0)
    d, _ = twin.body_pose(DISTAL_MM)
    p, _ = twin.body_pose(PROXIMAL_MM)
    est = MriBendAngle(cfg(tip_beyond_distal_mm=DISTAL_MM))
    angle, _tip = est.update(frame(d, p))
    assert angle.angle_deg == pytest.approx(truth_deg, abs=1e-9)
    assert angle.quality is Quality.OK
    assert (angle.seq, angle.device_time_s, angle.source) == (1, 101.0, "mri_angle")
    tip, _ = twin.body_pose(0.0)
    assert est.latest_tip is not None
    np.testing.assert_allclose(est.latest_tip.tip_mm, tip, atol=1e-9)
    assert est.latest_tip.out_of_plane_deg == pytest.approx(0.0, abs=1e-9)
    assert est.latest_tip.spacing_mm == pytest.approx(PROXIMAL_MM - DISTAL_MM, abs=1e-9)


def test_each_frame_gives_the_bend_and_the_tip_pose_as_frozen_records() -> None:
    """The bend for the controller, and beside it the pose the bend came from (seed 003,
    Fig. 11): tip, unit direction, the coils, stamped like the frame."""
    p_p = np.array([2.0, -1.0, 80.0])
    u = np.array([math.sin(0.2), 0.0, math.cos(0.2)])
    p_d = p_p + 20.0 * u
    est = MriBendAngle(cfg(tip_beyond_distal_mm=5.0))
    angle, tip = est.update(frame(p_d, p_p, seq=7))
    assert isinstance(angle, AngleEstimate)
    assert isinstance(tip, TipEstimate)
    assert (tip.seq, tip.host_time_s, tip.device_time_s) == (7, 7.0, 107.0)
    assert (tip.source, tip.quality) == ("mri_angle", Quality.OK)
    assert (angle.seq, angle.host_time_s, angle.device_time_s) == (7, 7.0, 107.0)
    np.testing.assert_allclose(tip.tip_mm, p_d + 5.0 * u, atol=1e-12)
    np.testing.assert_allclose(tip.direction, u, atol=1e-12)
    assert math.fsum(v * v for v in tip.direction) == pytest.approx(1.0, abs=1e-12)
    assert tip.angle_deg == angle.angle_deg == pytest.approx(math.degrees(0.2), abs=1e-9)
    assert tip.distal_mm == tuple(p_d)
    assert tip.proximal_mm == tuple(p_p)
    assert tip.spacing_mm == pytest.approx(20.0, abs=1e-12)
    assert est.latest_tip is tip
    with pytest.raises(dataclasses.FrozenInstanceError):
        tip.tip_mm = (0.0, 0.0, 0.0)  # type: ignore[misc]


def test_tip_estimates_are_recorded_and_read_back_from_a_session(tmp_path: Path) -> None:
    """The recorder writes every bus topic: a TipEstimate gets its JSON schema from its fields
    and reads back as the same record (the reader knows ``backend.records``)."""
    est = MriBendAngle(cfg())
    tips = []
    for k in range(5):
        p_p = np.array([0.1 * k, 0.0, 0.0])
        _angle, tip = est.update(frame(p_p + np.array([1.0, 0.2, 20.0]), p_p, seq=k + 1))
        assert isinstance(tip, TipEstimate)
        tips.append(tip)
    encoded = encode(tips[0])
    assert encoded.schema_name == "needlebench.TipEstimate"
    assert encoded.schema["properties"]["tip_mm"]["type"] == "array"
    assert encoded.schema["properties"]["direction"]["items"]["type"] == "number"
    path = tmp_path / "tips.mcap"
    rec = SessionRecorder(path, {"bench": "test"})
    for tip in tips:
        rec.offer("estimates/mri_angle/tip", tip)
    summary = rec.stop()
    assert summary["topics"]["estimates/mri_angle/tip"]["written"] == len(tips)
    with SessionReader(path) as reader:
        back = [m.sample for m in reader.messages(topics=["estimates/mri_angle/tip"])]
    assert back == tips
    assert all(type(b) is TipEstimate and b.quality is Quality.OK for b in back)


def test_coils_straddling_the_flexure_read_the_chord_not_the_bend() -> None:
    """On FS I (3 mm tip) the coils at 5 and 25 mm have most of the flexure beyond the distal
    coil: the estimator measures their chord exactly, which turns by only 0.11 of the bend."""
    twin = bent_twin(FS1, "tendon_pos", 12.0)
    truth_deg = twin.truth().bend_deg
    d, _ = twin.body_pose(DISTAL_MM)
    p, _ = twin.body_pose(PROXIMAL_MM)
    angle, _tip = MriBendAngle(cfg()).update(frame(d, p))
    chord = np.asarray(d) - np.asarray(p)
    assert angle.angle_deg == pytest.approx(math.degrees(math.atan2(chord[0], chord[2])), abs=1e-9)
    assert angle.angle_deg / truth_deg == pytest.approx(0.111, abs=0.005)


def test_noise_of_tip_and_bend_follows_the_papers_coil_precision() -> None:
    """0.6 mm per axis on each coil (seed 003): the tip errs 0.6 mm along the line and
    0.6 sqrt((1 + d/L)^2 + (d/L)^2) across it, the bend ~0.6 sqrt(2) / L rad."""
    rng = np.random.default_rng(3)
    theta = math.radians(9.0)
    u = np.array([math.sin(theta), 0.0, math.cos(theta)])
    p_p = np.array([1.0, 0.0, 95.0])
    spacing, beyond, n = PROXIMAL_MM - DISTAL_MM, DISTAL_MM, 20000
    p_d = p_p + spacing * u
    tip = p_d + beyond * u
    est = MriBendAngle(cfg(tip_beyond_distal_mm=beyond))
    noise = rng.normal(0.0, NOISE_MM, (n, 2, 3))
    tips, angles = [], []
    for i in range(n):
        t = est.tip(frame(p_d + noise[i, 0], p_p + noise[i, 1], seq=i + 1))
        assert t is not None
        tips.append(t.tip_mm)
        angles.append(t.angle_deg)
    err = np.asarray(tips) - tip
    along = err @ u
    across = err - np.outer(along, u)
    along_std, across_std = tip_error_std_mm(NOISE_MM, spacing, beyond)
    assert along.std() == pytest.approx(along_std, rel=0.03)
    assert np.sqrt((across**2).sum(axis=1).mean() / 2) == pytest.approx(across_std, rel=0.03)
    assert np.abs(err.mean(axis=0)).max() < 0.03  # unbiased
    assert np.std(angles) == pytest.approx(bend_error_std_deg(NOISE_MM, spacing), rel=0.03)
    assert np.mean(angles) == pytest.approx(9.0, abs=0.05)
    assert est.rejected == 0


def test_axes_in_a_rotated_scanner_frame() -> None:
    """The needle along the scanner's -y, bending toward +z: configured so, the same angle."""
    theta = math.radians(7.0)
    shaft, bend = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    p_p = np.array([10.0, 20.0, 30.0])
    p_d = p_p + 20.0 * (math.cos(theta) * shaft + math.sin(theta) * bend)
    est = MriBendAngle(cfg(shaft_axis=tuple(shaft), bend_axis=(0.0, 0.3, 2.0)))
    angle, _tip = est.update(frame(p_d, p_p))
    assert angle.angle_deg == pytest.approx(7.0, abs=1e-9)
    flipped = MriBendAngle(cfg(shaft_axis=tuple(shaft), bend_axis=tuple(-bend)))
    assert flipped.update(frame(p_d, p_p))[0].angle_deg == pytest.approx(-7.0, abs=1e-9)


def test_out_of_plane_motion_is_left_out_of_the_angle() -> None:
    p_p = np.zeros(3)
    p_d = np.array([math.sin(0.1), math.sin(0.05), math.cos(0.1)]) * 20.0
    est = MriBendAngle(cfg())
    angle, _tip = est.update(frame(p_d, p_p))
    assert angle.angle_deg == pytest.approx(math.degrees(math.atan2(p_d[0], p_d[2])), abs=1e-9)
    assert est.latest_tip is not None
    # the bending plane's normal is shaft x bend = z x x = +y
    expected = math.degrees(math.asin(p_d[1] / np.linalg.norm(p_d)))
    assert est.latest_tip.out_of_plane_deg == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize(
    ("distal", "proximal", "quality", "reason"),
    [
        ((0, 0, 20), (math.nan,) * 3, {"p": Quality.INVALID}, "coil_invalid"),
        ((0, 0, 20), (math.nan, 0, 0), {}, "not_finite"),
        ((0, 0, 20), (0, 0, 19.5), {}, "coils_too_close"),
        ((0, 0, 0), (0, 0, 20), {}, "points_backward"),
    ],
)
def test_unusable_frames_give_no_angle_and_keep_the_last_tip(
    distal: tuple[float, ...], proximal: tuple[float, ...], quality: dict[str, Quality], reason: str
) -> None:
    est = MriBendAngle(cfg())
    good = est.update(frame((1.0, 0.0, 20.0), (0.0, 0.0, 0.0)))
    assert [type(r) for r in good] == [AngleEstimate, TipEstimate]
    kept = est.latest_tip
    assert est.update(frame(distal, proximal, seq=2, **quality)) == []
    assert est.rejected == 1
    assert est.rejected_reasons == {reason: 1}
    assert est.latest_tip is kept  # the console keeps the last good tip, with its time


def test_a_frame_without_one_coil_and_degraded_coils() -> None:
    est = MriBendAngle(cfg())
    only = PoseSample(seq=1, host_time_s=0.0, tools=(ToolPose("coil_distal", (0, 0, 1), ID),))
    assert est.update(only) == []
    assert est.rejected_reasons == {"coil_absent": 1}
    angle, tip = est.update(frame((0, 0, 20), (0, 0, 0), d=Quality.DEGRADED))
    assert angle.quality is Quality.DEGRADED
    assert tip.quality is Quality.DEGRADED


@pytest.mark.parametrize(
    ("shaft", "bend"), [((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), ((0.0, 0.0, 1.0), (0.0, 0.0, -2.0))]
)
def test_degenerate_axes_are_refused(shaft: tuple[float, ...], bend: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="mri_angle"):
        MriBendAngle(cfg(shaft_axis=shaft, bend_axis=bend))


@contextlib.contextmanager
def loopback(twin: Twin) -> Iterator[tuple[IgtlCoilEmulator, IgtlCoilTracker]]:
    emu = IgtlCoilEmulator(
        "mri-emulator", IgtlCoilEmulatorParams(), DeviceContext(WallClock(), twin)
    )
    overrides = emu.start()
    try:
        dev = IgtlCoilTracker("mri", IgtlCoilParams(**overrides), DeviceContext(WallClock()))
        dev.connect()
        try:
            yield emu, dev
        finally:
            dev.close()
    finally:
        emu.stop()


def test_bend_over_loopback_against_the_twins_truth() -> None:
    """Twin -> emulator -> OpenIGTLink -> driver -> estimator: the bend's sign and size, and
    the tip, within what 0.6 mm on each coil allows."""
    twin = bent_twin(LONG_TIP, "tendon_neg", 10.0, seed=5)
    truth_deg = twin.truth().bend_deg
    tip_truth, _ = twin.body_pose(0.0)
    est = MriBendAngle(cfg(tip_beyond_distal_mm=DISTAL_MM))
    samples: list[PoseSample] = []
    with loopback(twin) as (_emu, dev):
        deadline = time.monotonic() + 5.0
        while len(samples) < 24 and time.monotonic() < deadline:
            with contextlib.suppress(BenchError):
                samples += dev.drain()
            time.sleep(0.005)
    assert len(samples) >= 24
    angles = [
        a.angle_deg for s in samples[:24] for a in est.update(s) if isinstance(a, AngleEstimate)
    ]
    assert len(angles) == 24
    assert truth_deg < -5.0
    sigma = bend_error_std_deg(NOISE_MM, PROXIMAL_MM - DISTAL_MM)  # 2.43 deg
    assert abs(np.mean(angles) - truth_deg) < 3 * sigma / math.sqrt(24)
    assert np.std(angles) == pytest.approx(sigma, rel=0.4)
    assert est.latest_tip is not None
    along, across = tip_error_std_mm(NOISE_MM, PROXIMAL_MM - DISTAL_MM, DISTAL_MM)
    assert np.linalg.norm(np.asarray(est.latest_tip.tip_mm) - tip_truth) < 4 * math.hypot(
        along, across, across
    )
