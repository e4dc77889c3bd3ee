"""The in-process ultrasound backend against the emulated scanner (issue 7).

On the simulated clock the bench reads ``ultrasound-sim`` where it would read the capture
driver on the emulator's MJPEG stream; the feedback's noise must be the same (seed 000, section
4: the ultrasound bend fluctuates by about +/-0.5 deg). So: the same world and parameters give
the same needle in the same place in both (the probe's sway included), the backend delivers
``bmode_fps`` new images a second numbered and stamped as the capture driver numbers and stamps
the ones it keeps, and with sway the detected tip wanders by the sway's standard deviation in
pixels while its depth stays put.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Iterator

import cv2
import numpy as np
import numpy.typing as npt
import pytest
from pydantic import ValidationError

from backend.config import (
    NotchedNeedleConfig,
    TwinConfig,
    UltrasoundAngleConfig,
    UltrasoundDetectorConfig,
    load_needle,
)
from backend.estimation.us_angle import UltrasoundBendAngle
from backend.estimation.us_tip import TipDetector
from backend.records import AngleEstimate
from backend.twin import Twin
from hardware.clock import SimClock, WallClock
from hardware.errors import DeviceInitError
from hardware.protocols import FrameSource
from hardware.registry import DeviceContext
from hardware.samples import FrameSample, Quality
from hardware.sim.params import SimUltrasoundParams
from hardware.sim.ultrasound import SimUltrasound, bmode_frame_of
from hardware.ultrasound.emulator import UltrasoundEmulator
from hardware.ultrasound.params import UltrasoundCaptureParams, UltrasoundEmulatorParams
from tests.conftest import ROOT

_FS1 = load_needle(ROOT / "configs/needles/fs1.yaml")
assert isinstance(_FS1, NotchedNeedleConfig)
FS1 = _FS1.design()
NAME = "ultrasound"  # the bench gives the emulator and the backend the device's name
SHIPPED_SWAY_MM = 0.02  # configs/sim-us.yaml
BEND_DEG = 6.0


def twin(clock: SimClock, seed: int = 4, bend_deg: float = BEND_DEG) -> Twin:
    world = Twin(TwinConfig(seed=seed, medium="water"), FS1, clock)
    world.bending.theta = math.radians(bend_deg)
    return world


def sim(clock: SimClock, world: Twin, name: str = NAME, **params: object) -> SimUltrasound:
    us = SimUltrasound(
        name, SimUltrasoundParams.model_validate(params), DeviceContext(clock=clock, world=world)
    )
    us.connect()
    return us


def sim_params_of(emu: UltrasoundEmulatorParams) -> SimUltrasoundParams:
    """The emulator's parameters as the bench hands them to the backend on the simulated clock."""
    return SimUltrasoundParams.model_validate(
        emu.model_dump(include=set(SimUltrasoundParams.model_fields))
    )


@contextlib.contextmanager
def started(emu: UltrasoundEmulator) -> Iterator[UltrasoundEmulator]:
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()


def new_frames(fps: float, bmode_fps: float | None, n_display: int) -> list[tuple[int, int]]:
    """(display frame, B-mode frame) of every display frame that shows a new B-mode image, from
    the scanner's timing itself: B-mode frame m is ready at m / bmode_fps and shown from the
    first display tick k / fps at or after it."""
    if bmode_fps is None:
        return [(k, k) for k in range(n_display)]
    out: list[tuple[int, int]] = []
    m = 0
    while True:
        k = math.ceil(m * fps / bmode_fps - 1e-9)
        if k >= n_display:
            return out
        out.append((k, m))
        m += 1


def image_rect(us: SimUltrasound, img: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    x, y, w, h = us.renderer.layout.image_rect_px
    return img[y : y + h, x : x + w]


def would_keep(a: npt.NDArray[np.uint8], b: npt.NDArray[np.uint8]) -> bool:
    """The capture driver's test for a new frame (its defaults: every 4th pixel, mean absolute
    difference above 0.75 grey)."""
    p = UltrasoundCaptureParams()
    d = p.duplicate_decimation
    sa, sb = np.ascontiguousarray(a[::d, ::d]), np.ascontiguousarray(b[::d, ::d])
    return bool(cv2.norm(sa, sb, cv2.NORM_L1) / sa.size > p.duplicate_threshold)


# -- parameters ---------------------------------------------------------------------------------
def test_defaults_keep_each_side_as_it_was() -> None:
    sim_p, emu_p = SimUltrasoundParams(), UltrasoundEmulatorParams()
    assert sim_p.bmode_fps is None
    assert sim_p.probe_sway_mm == 0.0
    assert emu_p.bmode_fps == 20.0
    assert emu_p.probe_sway_mm == 0.0
    assert isinstance(emu_p, SimUltrasoundParams)
    sway_doc = UltrasoundEmulatorParams.model_fields["probe_sway_mm"].description or ""
    assert "per B-mode frame" in sway_doc
    assert "+/-0.5 deg" in sway_doc
    assert sim_params_of(UltrasoundEmulatorParams(probe_sway_mm=0.02)).probe_sway_mm == 0.02
    # the shipped sim-clock bench keeps a display rate of 30 new frames a second
    assert SimUltrasoundParams(fps=30, plane_z_mm=118.0).bmode_fps is None


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"bmode_fps": 40.0}, "bmode_fps 40 exceeds the display rate fps 30"),
        ({"fps": 10.0}, "bmode_fps 20 exceeds the display rate fps 10"),
        ({"bmode_fps": 0.0}, "greater than 0"),
        ({"probe_sway_mm": -0.1}, "greater than or equal to 0"),
        ({"probe_sway_mm": 3.0}, "less than or equal to 2"),
    ],
)
def test_bad_rates_and_sway_are_refused_clearly(params: dict[str, float], match: str) -> None:
    model = UltrasoundEmulatorParams if "fps" in params else SimUltrasoundParams
    with pytest.raises(ValidationError, match=match):
        model.model_validate(params)
    if "fps" not in params:
        with pytest.raises(ValidationError, match=match):
            UltrasoundEmulatorParams.model_validate(params)


def test_default_backend_renders_every_display_frame_as_before() -> None:
    clock = SimClock()
    world = twin(clock)
    us = sim(clock, world)
    clock.advance(0.5)
    frames = us.drain()
    p = us.params
    # due once imaged latency_s ago: display frames 0..13 by 0.5 s at 30 fps and 50 ms
    assert [f.seq for f in frames] == list(range(14))
    assert us.duplicates_dropped == 0
    for k, f in enumerate(frames):
        t_k = k / p.fps
        assert f.host_time_s == pytest.approx(t_k + p.latency_s)
        # the renderer's own frame k of the world at t_k, unswayed (the clock: when grabbed)
        before = us.renderer.render(world, t_k, k)
        assert np.array_equal(image_rect(us, f.image), image_rect(us, before))
        assert np.array_equal(
            f.image, us.renderer.render_section(us.section(t_k), k, f.host_time_s)
        )


# -- the same needle in the same place ----------------------------------------------------------
def test_backend_frames_are_the_emulators_frames_sway_included() -> None:
    clock = SimClock()
    world = twin(clock)
    emu_p = UltrasoundEmulatorParams(latency_s=0.03, probe_sway_mm=0.1)
    us = SimUltrasound(NAME, sim_params_of(emu_p), DeviceContext(clock=clock, world=world))
    us.connect()
    clock.advance(1.0)
    frames = us.drain()
    expected = new_frames(emu_p.fps, emu_p.bmode_fps, n_display=30)  # imaged by 0.97 s
    assert len(frames) == len(expected) == 20
    # the emulator as the bench runs it (wall clock, its display thread rendering meanwhile)
    emu = UltrasoundEmulator(NAME, emu_p, DeviceContext(clock=WallClock(), world=world))
    mm = emu_p.mm_per_px
    straight = us.tip_pixel(0.0)
    assert straight is not None
    det_sim = TipDetector(UltrasoundDetectorConfig(), mm)
    det_emu = TipDetector(UltrasoundDetectorConfig(), mm)
    offsets_px = []
    with started(emu):
        for f, (k, m) in zip(frames, expected, strict=True):
            t_k = k / emu_p.fps
            assert f.host_time_s == pytest.approx(t_k + emu_p.latency_s)
            assert emu.scanner.sway_mm(m) == us.scanner.sway_mm(m)
            assert emu.scanner.section(t_k, m) == us.section(t_k, m)
            shown = emu.frame(t_k, m, clock_s=f.host_time_s)
            assert np.array_equal(f.image, shown)  # pixel for pixel
            a, b = det_sim.detect(f.image), det_emu.detect(shown)
            assert a.found
            assert b.found
            assert (a.x_px, a.y_px) == (b.x_px, b.y_px)
            truth = us.tip_pixel(t_k, m)
            assert truth is not None
            assert a.x_px == pytest.approx(truth[0], abs=0.1)
            offsets_px.append(truth[0] - straight[0])
            assert truth[0] - straight[0] == pytest.approx(us.scanner.sway_mm(m) / mm)
    assert np.std(offsets_px) > 0.3  # the sway is there: 1 px expected


def test_sway_is_per_frame_and_per_stream() -> None:
    """Frame m's sway does not depend on what was drawn before it (the emulator's display skips
    frames when late; a drain may come at any time), and devices of other names sway apart."""
    clock = SimClock()
    world = twin(clock)
    a = sim(clock, world, bmode_fps=20.0, probe_sway_mm=0.1)
    b = sim(clock, world, bmode_fps=20.0, probe_sway_mm=0.1)
    other = sim(clock, world, name="us2", bmode_fps=20.0, probe_sway_mm=0.1)
    forward = [a.scanner.sway_mm(m) for m in range(40)]
    backward = [b.scanner.sway_mm(m) for m in reversed(range(40))][::-1]
    assert forward == backward
    assert forward != [other.scanner.sway_mm(m) for m in range(40)]
    with pytest.raises(ValueError, match="counted from 0"):
        a.scanner.sway_mm(-1)
    # drained in steps or at once: the same frames
    c = sim(clock, world, bmode_fps=20.0, probe_sway_mm=0.1)
    d = sim(clock, world, bmode_fps=20.0, probe_sway_mm=0.1)
    stepped: list[FrameSample] = []
    for _ in range(100):
        clock.advance(0.0107)
        stepped += c.drain()
    at_once = d.drain()
    assert [(f.seq, f.host_time_s) for f in stepped] == [(f.seq, f.host_time_s) for f in at_once]
    assert all(np.array_equal(x.image, y.image) for x, y in zip(stepped, at_once, strict=True))


# -- the rate and the stamps --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("fps", "bmode_fps"), [(30.0, 20.0), (30.0, 30.0), (30.0, None), (25.0, 10.0), (60.0, 23.5)]
)
def test_backend_delivers_bmode_fps_new_images_a_second(
    fps: float, bmode_fps: float | None
) -> None:
    clock = SimClock()
    world = twin(clock)
    us = sim(clock, world, fps=fps, bmode_fps=bmode_fps, latency_s=0.0)
    assert isinstance(us, FrameSource)
    frames: list[FrameSample] = []
    # drained off the display's beat, up to 5 ms past its tick at 3 s (short of the next)
    duration_s, end_s, step_s = 3.0, 3.005, 0.013
    while clock.now() < end_s:
        clock.advance(min(step_s, end_s - clock.now()))
        frames += us.drain()
    rate = bmode_fps if bmode_fps is not None else fps
    n_display = round(duration_s * fps) + 1  # display frames 0 .. 3 s
    expected = new_frames(fps, bmode_fps, n_display)
    assert len(frames) == len(expected)
    assert len(frames) == pytest.approx(rate * duration_s, abs=1.0)
    assert [bmode_frame_of(k, us.params) for k, _ in expected] == [m for _, m in expected]
    # numbered and stamped as the capture driver keeps frames of the emulator's stream
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert all(f.device_time_s is None and f.quality is Quality.OK for f in frames)
    hosts = np.array([f.host_time_s for f in frames])
    assert hosts == pytest.approx([k / fps for k, _ in expected])
    gaps = np.diff(hosts) * fps  # whole display periods: a new image waits for the next tick
    assert gaps == pytest.approx(np.round(gaps), abs=1e-9)
    assert float(np.mean(np.diff(hosts))) == pytest.approx(1.0 / rate, rel=0.02)
    assert us.frames_kept == len(frames)
    assert us.duplicates_dropped == n_display - len(frames)
    # every image delivered is one the capture driver would have kept
    assert all(would_keep(a.image, b.image) for a, b in itertools.pairwise(frames))
    assert frames[0].image.shape == (480, 640)
    assert not frames[0].image.flags.writeable


# -- the noise ----------------------------------------------------------------------------------
def detect_all(us: SimUltrasound, frames: list[FrameSample]) -> npt.NDArray[np.float64]:
    """(column, row) of the detected tip in every frame, tracked as the estimator tracks it."""
    det = TipDetector(UltrasoundDetectorConfig(), us.params.mm_per_px)
    out = []
    for f in frames:
        got = det.detect(f.image)
        assert got.found, (f.seq, got)
        out.append((got.x_px, got.y_px))
    return np.asarray(out, np.float64)


@pytest.mark.parametrize("sway_mm", [0.0, SHIPPED_SWAY_MM, 0.1])
def test_detected_tip_wanders_with_the_sways_std_in_pixels(sway_mm: float) -> None:
    clock = SimClock()
    world = twin(clock)
    us = sim(clock, world, bmode_fps=20.0, probe_sway_mm=sway_mm, latency_s=0.0)
    clock.advance(10.0)
    frames = us.drain()
    assert len(frames) == 201  # 20 Hz over 0 .. 10 s
    tips = detect_all(us, frames)
    straight = us.tip_pixel(0.0)
    assert straight is not None
    expected_px = sway_mm / us.params.mm_per_px
    n = len(frames)
    # the detector's own scatter on this needle is ~0.01 px: the wander is the sway's
    assert float(np.std(tips[:, 1], ddof=1)) < 0.05  # across the image only, not in depth
    std_x = float(np.std(tips[:, 0], ddof=1))
    if sway_mm == 0.0:
        assert std_x < 0.05
    else:
        # the sample standard deviation of n normal draws: within 3 of its standard errors
        assert std_x == pytest.approx(expected_px, rel=3.0 / math.sqrt(2 * (n - 1)))
    mean_err_px = float(np.mean(tips[:, 0])) - straight[0]
    assert abs(mean_err_px) < 3.0 * expected_px / math.sqrt(n) + 0.05  # about the needle itself
    # frame by frame: where each frame shows the needle
    for f, tip, (k, m) in zip(frames, tips, new_frames(30.0, 20.0, 301), strict=True):
        shown = us.tip_pixel(k / 30.0, m)
        assert shown is not None
        assert f.host_time_s == pytest.approx(k / 30.0)
        assert tip[0] == pytest.approx(shown[0], abs=0.1)


def test_shipped_sway_gives_the_papers_bend_fluctuation() -> None:
    """configs/sim-us.yaml's 0.02 mm at the 118 mm plane: a bend scatter of ~0.23 deg, the
    +/-0.5 deg (two standard deviations) seed 000 reports; the bend's mean stays true."""
    clock = SimClock()
    world = twin(clock)
    us = sim(clock, world, bmode_fps=20.0, probe_sway_mm=SHIPPED_SWAY_MM, plane_z_mm=118.0)
    lay, p = us.renderer.layout, us.params
    config = UltrasoundAngleConfig(
        name="us_angle",
        kind="ultrasound_angle",
        device=NAME,
        plane_z_mm=p.plane_z_mm,
        straight_px=lay.pixel_of(0.0, p.needle_depth_mm),
    )
    est = UltrasoundBendAngle(config, FS1)
    clock.advance(10.0)
    bends = [e.angle_deg for f in us.drain() for e in est.update(f) if isinstance(e, AngleEstimate)]
    assert len(bends) >= 195
    assert float(np.std(bends, ddof=1)) == pytest.approx(0.23, abs=0.05)
    assert float(np.mean(bends)) == pytest.approx(BEND_DEG, abs=0.1)


def test_a_screen_too_small_is_refused_by_both() -> None:
    clock = SimClock()
    world = twin(clock)
    with pytest.raises(DeviceInitError, match="overlay: false"):
        sim(clock, world, width_px=100)
    emu = UltrasoundEmulator(
        NAME, UltrasoundEmulatorParams(width_px=100), DeviceContext(clock=WallClock(), world=world)
    )
    with pytest.raises(DeviceInitError, match="overlay: false"):
        emu.start()
    emu.stop()
