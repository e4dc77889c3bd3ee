"""Needle-tip detection in rendered ultrasound screens, and the bend angle from it.

The frames are the bench's own renderer's (``SimUltrasound`` over ``hardware.ultrasound.render``)
looking at the FS I needle held at a bend set by hand (a small World double built on the twin's
``NeedleWorld``): speckle, the bath's floor and walls, comet tail, reverberation, side lobes,
drifting specks and the scanner's overlay. The acceptance of issue 6: over 2,000 frames spanning
-30..+30 deg in the water bath and the gel phantom, the bend from the detection is within 0.2 deg
of the truth on average, no detection is farther than 1 mm from the true centre, and frames
without the needle give no position at all.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from backend.config import (
    ConfigError,
    NotchedNeedleConfig,
    UltrasoundAngleConfig,
    UltrasoundDetectorConfig,
    load_bench,
    load_needle,
)
from backend.estimation.us_angle import (
    DEGRADED_BELOW_CONFIDENCE,
    PlaneCrossingBend,
    UltrasoundBendAngle,
)
from backend.estimation.us_tip import (
    FrameError,
    GreyImage,
    Outcome,
    TipDetector,
    as_grey,
    depth_scale,
    find_image_region,
    image_region,
    overlay,
    scale_from_calibration_image,
    scale_from_targets,
)
from backend.recording.decode import fast_decoder
from backend.recording.encode import encode
from backend.records import AngleEstimate, PlaneTipEstimate
from backend.twin.world import PosedNeedle
from hardware.clock import SimClock
from hardware.registry import DeviceContext
from hardware.samples import FrameSample, Quality
from hardware.sim.params import SimUltrasoundParams
from hardware.sim.ultrasound import SimUltrasound
from hardware.ultrasound.params import UltrasoundEmulatorParams
from hardware.ultrasound.render import depth_ticks
from tests.conftest import ROOT

_FS1 = load_needle(ROOT / "configs/needles/fs1.yaml")
assert isinstance(_FS1, NotchedNeedleConfig)
FS1 = _FS1.design()


def scanner(medium: str, seed: int = 1, **params: object) -> tuple[PosedNeedle, SimUltrasound]:
    world = PosedNeedle(FS1, medium, seed)
    p = SimUltrasoundParams(**params)
    us = SimUltrasound("us", p, DeviceContext(clock=SimClock(), world=world))
    us.connect()
    return world, us


def frame_at(
    world: PosedNeedle, us: SimUltrasound, bend_deg: float, k: int = 0
) -> npt.NDArray[np.uint8]:
    world.theta_rad = math.radians(bend_deg)
    return us.render(0.0, k)


def angle_config(us: SimUltrasound, **kw: object) -> UltrasoundAngleConfig:
    p, lay = us.params, us.renderer.layout
    return UltrasoundAngleConfig(
        name="us_angle",
        kind="ultrasound_angle",
        device="us",
        plane_z_mm=p.plane_z_mm,
        straight_px=lay.pixel_of(0.0, p.needle_depth_mm),
        **kw,
    )


def angles(records: list[Any]) -> list[AngleEstimate]:
    """The bend estimates among what the estimator gave (the tip in the plane goes beside)."""
    return [r for r in records if isinstance(r, AngleEstimate)]


def sample(image: npt.NDArray[np.generic], k: int) -> FrameSample:
    return FrameSample(
        seq=k,
        host_time_s=k / 30.0,
        device_time_s=k / 30.0,
        image=image,  # type: ignore[arg-type]  # bad frames too, on purpose
    )


@dataclass(frozen=True)
class Shot:
    image: npt.NDArray[np.uint8]
    bend_deg: float | None  # None: the plane misses the needle
    centre_px: tuple[float, float] | None


def sweep_with_gaps(us: SimUltrasound, world: PosedNeedle, n: int, gap: int) -> Iterator[Shot]:
    """n frames sweeping -30..+30 deg, with ``gap`` needle-free frames in the middle (while the
    detector is tracking) and ``gap`` more at the end."""
    bends = np.linspace(-30.0, 30.0, n)
    for k, bend in enumerate(bends):
        if k == n // 2:
            for j in range(gap):
                yield Shot(us.renderer.render_section(None, k + j), None, None)
        world.theta_rad = math.radians(float(bend))
        yield Shot(us.render(0.0, k), float(bend), us.tip_pixel(0.0))
    for j in range(gap):
        yield Shot(us.renderer.render_section(None, n + j), None, None)


# -- the acceptance -----------------------------------------------------------------------------
@dataclass
class SweepErrors:
    """What a sweep of rendered frames gave against the truth."""

    angle_err_deg: list[float]
    pos_err_mm: list[float]
    missed: int
    needle_free: int
    false_positions: int

    @property
    def needle_frames(self) -> int:
        return len(self.angle_err_deg) + self.missed


def sweep_errors(
    total: int, seeds: tuple[int, ...], gap: int, jpeg_quality: int | None = None
) -> SweepErrors:
    """``total`` needle frames sweeping -30..+30 deg in the water bath and the gel phantom,
    ``len(seeds)`` sweeps in each, with needle-free frames (``sweep_with_gaps``); each frame
    through a JPEG of ``jpeg_quality`` first and decoded to BGR, as the emulated grabber
    stream reaches the capture driver, when given."""
    out = SweepErrors([], [], 0, 0, 0)
    per = total // (2 * len(seeds))
    for medium in ("water", "air"):  # the bath of seed 000, and an air world's gel phantom
        for seed in seeds:
            world, us = scanner(medium, seed)
            mm = us.renderer.layout.mm_per_px
            est = UltrasoundBendAngle(angle_config(us), FS1)  # scale from the depth scale
            for k, shot in enumerate(sweep_with_gaps(us, world, per, gap=gap)):
                image = (
                    shot.image if jpeg_quality is None else through_jpeg(shot.image, jpeg_quality)
                )
                got = angles(est.update(sample(image, k)))
                assert est.latest is not None
                det = est.latest.detection
                if shot.bend_deg is None:
                    out.needle_free += 1
                    out.false_positions += int(det.found or bool(got))
                    continue
                if not got:
                    out.missed += 1
                    continue
                assert det.x_px is not None
                assert det.y_px is not None
                assert shot.centre_px
                out.angle_err_deg.append(abs(got[0].angle_deg - shot.bend_deg))
                dist = math.hypot(det.x_px - shot.centre_px[0], det.y_px - shot.centre_px[1])
                out.pos_err_mm.append(dist * mm)
            assert est.mm_per_px == pytest.approx(mm, rel=1e-3)
    return out


def through_jpeg(image: npt.NDArray[np.uint8], quality: int) -> npt.NDArray[np.uint8]:
    ok, buf = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    assert ok
    return np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), np.uint8)


def assert_within_issue_6_bounds(got: SweepErrors, total: int, needle_free: int) -> None:
    assert got.needle_frames == total
    assert got.missed <= 0.005 * total, f"{got.missed} needle frames not found"
    assert float(np.mean(got.angle_err_deg)) <= 0.2
    assert max(got.pos_err_mm) <= 1.0
    assert got.needle_free == needle_free
    assert got.false_positions == 0


def test_bend_from_2000_rendered_frames_within_0_2_deg_and_1_mm_and_no_false_positions() -> None:
    t0 = time.perf_counter()
    seeds = (1, 2, 3, 4)
    got = sweep_errors(2000, seeds, gap=15)
    assert_within_issue_6_bounds(got, 2000, needle_free=2 * len(seeds) * 30)
    assert time.perf_counter() - t0 < 60.0


def test_the_same_bounds_hold_through_the_grabber_streams_jpeg() -> None:
    """The emulated scanner streams its screen as JPEG (``UltrasoundEmulatorParams``'s
    quality): its 8 x 8 blocks and quantised speckle must not move the ring's centre either."""
    quality = UltrasoundEmulatorParams().jpeg_quality
    assert quality < 100  # lossy, or this would test nothing
    seeds = (1, 2)
    got = sweep_errors(300, seeds, gap=8, jpeg_quality=quality)
    assert_within_issue_6_bounds(got, 300, needle_free=2 * len(seeds) * 16)
    # the JPEG is really lossy where the needle is: the frames differ from the rendered ones
    world, us = scanner("water", 1)
    raw = frame_at(world, us, 10.0)
    assert np.abs(as_grey(through_jpeg(raw, quality)).astype(int) - raw).mean() > 0.5


def test_needle_free_screens_never_give_a_position() -> None:
    """Fresh detectors on needle-free screens, many specks in the bath and a bright gain."""
    for medium, params in (
        ("water", {"particles_per_frame": 60}),
        ("air", {"gain_db": 10.0}),
        ("water", {"coupling": "none"}),  # the probe in air: nothing but its own ring-down
    ):
        _, us = scanner(medium, 5, **params)
        for k in range(us.params.speckle_frames):
            det = TipDetector(UltrasoundDetectorConfig(), us.params.mm_per_px)
            got = det.detect(us.renderer.render_section(None, k))
            assert not got.found, (medium, params, k, got)
            assert got.x_px is None
            assert got.outcome is Outcome.NOT_FOUND


# -- gating ---------------------------------------------------------------------------------------
def test_gating_refuses_a_distractor_far_from_the_tip_and_reacquires_after_n_misses() -> None:
    world, us = scanner("water", 2)
    cfg = UltrasoundDetectorConfig(lost_after_frames=5, gate_mm=2.0)
    det = TipDetector(cfg, us.params.mm_per_px)
    here = [frame_at(world, us, -25.0, k) for k in range(8)]
    truth_here = us.tip_pixel(0.0)
    far = [frame_at(world, us, 25.0, k) for k in range(8)]  # 4.6 mm to the right
    truth_far = us.tip_pixel(0.0)
    assert truth_here is not None
    assert truth_far is not None
    for k in range(3):
        got = det.detect(here[k])
        assert got.found
        assert got.x_px == pytest.approx(truth_here[0], abs=0.3)
    # both rings on one screen (same background): the tracked one wins, the other is ignored
    both = np.maximum(here[3], far[3])
    got = det.detect(both)
    assert got.found
    assert got.x_px == pytest.approx(truth_here[0], abs=0.5)
    # the tracked ring gone, a confident ring outside the gate: refused, counted as such
    for k in range(cfg.lost_after_frames):
        got = det.detect(far[k])
        assert got.outcome is Outcome.REJECTED, got
        assert got.x_px is None
        assert got.confidence >= cfg.min_confidence
        assert "gate" in got.reason
    # lost after N misses: the search opens to the whole region and finds it again
    assert not det.tracking
    got = det.detect(far[5])
    assert got.found
    assert got.x_px == pytest.approx(truth_far[0], abs=0.3)
    assert det.tracking


def test_a_black_first_frame_does_not_fix_the_region_of_interest() -> None:
    world, us = scanner("water", 3)
    det = TipDetector(UltrasoundDetectorConfig(), us.params.mm_per_px)
    black = np.zeros((480, 640), np.uint8)
    assert find_image_region(black) is None
    assert image_region(black) == (0, 0, 640, 480)
    assert det.detect(black).outcome is Outcome.NOT_FOUND
    got = det.detect(frame_at(world, us, 3.0))
    assert got.found
    assert got.roi_px == us.renderer.layout.image_rect_px


def test_tracking_window_costs_less_than_a_whole_search() -> None:
    world, us = scanner("air", 3)
    frames = [frame_at(world, us, b, k) for k, b in enumerate(np.linspace(-10, 10, 40))]
    tracker = TipDetector(UltrasoundDetectorConfig(), us.params.mm_per_px)
    tracker.detect(frames[0])
    got = tracker.detect(frames[1])
    assert got.search_px != got.roi_px  # a window around the last tip
    assert got.search_px[2] * got.search_px[3] < 0.4 * got.roi_px[2] * got.roi_px[3]


# -- confidence -----------------------------------------------------------------------------------
@pytest.mark.parametrize("medium", ["water", "air"])
def test_lower_contrast_gives_lower_confidence(medium: str) -> None:
    """Log compression over a wider dynamic range shrinks every contrast on the screen; the
    same needle, bend and speckle then score lower, and washed out far enough not at all."""
    confs = []
    for dr in (60.0, 90.0, 120.0):
        world, us = scanner(medium, 4, dynamic_range_db=dr)
        img = frame_at(world, us, 8.0, 1)
        got = TipDetector(UltrasoundDetectorConfig(), us.params.mm_per_px).detect(img)
        assert got.found
        confs.append(got.confidence)
    assert confs[0] > confs[1] > confs[2]
    # a screen washed towards mid grey: a fifth of the contrast
    world, us = scanner(medium, 4)
    img = frame_at(world, us, 8.0, 1).astype(np.float32)
    faded = np.clip(0.2 * img + 0.8 * float(np.median(img)), 0, 255).astype(np.uint8)
    got = TipDetector(UltrasoundDetectorConfig(), us.params.mm_per_px).detect(faded)
    assert got.confidence < confs[2]
    assert not got.found or got.confidence >= 0.5


def test_estimate_quality_is_degraded_exactly_when_confidence_is_low() -> None:
    seen: set[Quality] = set()
    world, us = scanner("air", 6)
    img = frame_at(world, us, -12.0, 2).astype(np.float32)
    med = float(np.median(img))
    for k, keep in enumerate(np.linspace(1.0, 0.3, 15)):
        est = UltrasoundBendAngle(angle_config(us, mm_per_px=us.params.mm_per_px), FS1)
        faded = np.clip(keep * img + (1.0 - keep) * med, 0, 255).astype(np.uint8)
        out = angles(est.update(sample(faded, k)))
        assert est.latest is not None
        det = est.latest.detection
        if not out:
            assert not det.found
            continue
        low = det.confidence < DEGRADED_BELOW_CONFIDENCE
        assert out[0].quality is (Quality.DEGRADED if low else Quality.OK)
        seen.add(out[0].quality)
    assert seen == {Quality.OK, Quality.DEGRADED}


# -- calibration ----------------------------------------------------------------------------------
@pytest.mark.parametrize("mm_per_px", [0.05, 0.08, 0.1, 0.13, 0.2])
def test_depth_scale_gives_the_renderers_mm_per_px(mm_per_px: float) -> None:
    world, us = scanner("water", 1, mm_per_px=mm_per_px)
    img = frame_at(world, us, 5.0)
    scale = depth_scale(img)
    assert scale is not None
    assert scale.mm_per_px == pytest.approx(mm_per_px, rel=2e-3)
    assert scale.zero_row_px == pytest.approx(us.renderer.layout.y0_px, abs=0.5)
    assert scale.ticks == len(depth_ticks(us.renderer.layout))
    assert image_region(img) == us.renderer.layout.image_rect_px


def test_no_depth_scale_without_the_overlay() -> None:
    world, us = scanner("air", 1, overlay=False)
    assert depth_scale(frame_at(world, us, 0.0)) is None


def wire_phantom(mm_per_px: float, spacing_mm: float = 5.0, wires: int = 6) -> GreyImage:
    """A wire phantom's image: a vertical line of point targets ``spacing_mm`` apart, slightly
    tilted, on speckle-like noise, at ``mm_per_px``."""
    rng = np.random.default_rng(3)
    img = rng.normal(40, 8, (480, 640)).clip(0, 255).astype(np.uint8)
    for j in range(wires):
        row = 60.0 + j * spacing_mm / mm_per_px
        col = 300.0 + 0.05 * (row - 60.0)
        cv2.circle(img, (round(col * 16), round(row * 16)), 3 * 16, 230, -1, cv2.LINE_AA, 4)
    return img


def noise_image() -> GreyImage:
    return np.random.default_rng(4).normal(40, 8, (480, 640)).clip(0, 255).astype(np.uint8)


def test_scale_from_a_wire_phantom_image() -> None:
    assert scale_from_targets(wire_phantom(0.085), 5.0) == pytest.approx(0.085, rel=0.01)
    with pytest.raises(ValueError, match="targets"):
        scale_from_targets(noise_image(), 5.0)


def test_scale_from_a_calibration_image_file_or_why_not(tmp_path: Path) -> None:
    good = tmp_path / "wires.png"
    cv2.imwrite(str(good), wire_phantom(0.12, spacing_mm=4.0))
    assert scale_from_calibration_image(good, 4.0) == pytest.approx(0.12, rel=0.01)
    assert scale_from_calibration_image(str(good), 8.0) == pytest.approx(0.24, rel=0.01)
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"\x89PNG not really")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), noise_image())
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((8, 8), np.uint8))
    for path, spacing, why in (
        (tmp_path / "absent.png", 5.0, "no such file"),
        (garbage, 5.0, "not an image"),
        (blank, 5.0, "targets"),
        (tiny, 5.0, "too small"),
        (good, 0.0, "must be > 0"),
        (good, math.nan, "must be > 0"),
    ):
        with pytest.raises(ValueError, match=why) as err:
            scale_from_calibration_image(path, spacing)
        assert str(path) in str(err.value)


def test_a_calibration_image_goes_with_its_spacing_and_instead_of_mm_per_px(
    tmp_path: Path,
) -> None:
    image = tmp_path / "wires.png"
    cv2.imwrite(str(image), wire_phantom(0.1))
    base = {
        "name": "us_angle",
        "kind": "ultrasound_angle",
        "device": "us",
        "plane_z_mm": 118.0,
        "straight_px": (320.0, 240.0),
    }
    cfg = UltrasoundAngleConfig(**base, calibration_image=str(image), target_spacing_mm=5.0)
    assert cfg.calibration_image == str(image)
    # relative to the bench file's directory when one is loaded
    rel = UltrasoundAngleConfig.model_validate(
        {**base, "calibration_image": "wires.png", "target_spacing_mm": 5.0},
        context={"bench_dir": tmp_path},
    )
    assert rel.calibration_image == str(image.resolve())
    for extra, why in (
        ({"calibration_image": str(image)}, "go together"),
        ({"target_spacing_mm": 5.0}, "go together"),
        ({"calibration_image": str(image), "target_spacing_mm": 5.0, "mm_per_px": 0.1}, "not both"),
        ({"calibration_image": str(tmp_path / "nope.png"), "target_spacing_mm": 5.0}, "not found"),
        ({"calibration_image": str(image), "target_spacing_mm": 0.0}, "greater than 0"),
    ):
        with pytest.raises(ValidationError, match=why):
            UltrasoundAngleConfig(**base, **extra)


def test_the_estimator_takes_its_scale_from_the_calibration_image(tmp_path: Path) -> None:
    """A screen without a depth scale, the scale measured once on the wire phantom."""
    world, us = scanner("water", 2, overlay=False)
    image = tmp_path / "wires.png"
    cv2.imwrite(str(image), wire_phantom(us.params.mm_per_px))
    cfg = angle_config(us, calibration_image=str(image), target_spacing_mm=5.0)
    est = UltrasoundBendAngle(cfg, FS1)
    assert est.mm_per_px == pytest.approx(us.params.mm_per_px, rel=0.01)
    assert est.summary()["scale_from"] == "calibration image"
    (angle,) = angles(est.update(sample(frame_at(world, us, 12.0), 0)))
    assert angle.angle_deg == pytest.approx(12.0, abs=0.3)
    assert est.stats.uncalibrated == 0
    cv2.imwrite(str(image), noise_image())  # a phantom image that shows no targets
    with pytest.raises(ValueError, match=r"estimator 'us_angle': calibration image .*targets"):
        UltrasoundBendAngle(cfg, FS1)


def test_a_bench_files_calibration_image_is_relative_to_it(tmp_path: Path) -> None:
    src = ROOT / "configs" / "sim-us.yaml"
    data = yaml.safe_load(src.read_text())
    data["needle"] = str(src.parent / data["needle"])
    observer = data["controller"]["observer"]
    observer["plant_file"] = str(src.parent / observer["plant_file"])
    us = next(e for e in data["estimators"] if e["name"] == "us_angle")
    us.update(calibration_image="calib/wires.png", target_spacing_mm=5.0)
    bench_file = tmp_path / "bench.yaml"
    bench_file.write_text(yaml.safe_dump(data, sort_keys=False))
    (tmp_path / "calib").mkdir()
    cv2.imwrite(str(tmp_path / "calib" / "wires.png"), wire_phantom(0.1))
    loaded = next(e for e in load_bench(bench_file).file.estimators if e.name == "us_angle")
    assert isinstance(loaded, UltrasoundAngleConfig)
    assert loaded.calibration_image == str((tmp_path / "calib" / "wires.png").resolve())
    (tmp_path / "calib" / "wires.png").unlink()
    with pytest.raises(ConfigError, match=r"calibration image 'calib/wires\.png' not found"):
        load_bench(bench_file)


def test_each_frame_with_a_bend_gives_the_tip_in_the_image_plane_beside_it() -> None:
    world, us = scanner("water", 3)
    est = UltrasoundBendAngle(angle_config(us), FS1)
    out = est.update(sample(frame_at(world, us, -14.0, 1), 1))
    assert [type(r) for r in out] == [AngleEstimate, PlaneTipEstimate]
    angle, tip = out
    assert isinstance(tip, PlaneTipEstimate)
    assert est.latest is not None
    det = est.latest.detection
    truth = us.tip_pixel(0.0)
    assert truth is not None
    assert (tip.seq, tip.host_time_s, tip.device_time_s) == (
        angle.seq,
        angle.host_time_s,
        angle.device_time_s,
    )
    assert (tip.source, tip.quality, tip.angle_deg) == ("us_angle", angle.quality, angle.angle_deg)
    assert (tip.x_px, tip.y_px, tip.confidence) == (det.x_px, det.y_px, det.confidence)
    assert math.hypot(tip.x_px - truth[0], tip.y_px - truth[1]) < 0.3
    # the offsets from the straight needle's crossing: where the bend put the crossing (the
    # renderer's plane section), and in the bending plane
    straight = us.renderer.layout.pixel_of(0.0, us.params.needle_depth_mm)
    assert tip.lateral_mm == pytest.approx((truth[0] - straight[0]) * 0.1, abs=0.03)
    assert tip.lateral_mm < -1.0  # a negative bend moves it toward -x
    assert abs(tip.depth_mm) < 0.05
    assert (tip.lateral_mm, tip.depth_mm) == (est.latest.lateral_mm, est.latest.depth_mm)
    assert est.update(sample(us.renderer.render_section(None, 2), 2)) == []  # no needle
    # a session records it like any record, and reads it back as one
    encoded = encode(tip)
    assert encoded.schema_name == "needlebench.PlaneTipEstimate"
    decode = fast_decoder(PlaneTipEstimate)
    assert decode is not None
    assert decode(encoded.data) == tip


# -- bad input and the overlay --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("frame", "what"),
    [
        (np.zeros((480, 640), np.float32), "8-bit"),
        (np.zeros((480, 640, 2), np.uint8), "shape"),
        (np.zeros(640, np.uint8), "shape"),
        (np.zeros((8, 8), np.uint8), "too small"),
        ([[0, 1], [2, 3]], "numpy array"),
    ],
)
def test_unreadable_frames_raise_a_clear_frame_error(frame: object, what: str) -> None:
    det = TipDetector(UltrasoundDetectorConfig(), 0.1)
    with pytest.raises(FrameError, match=what):
        det.detect(frame)  # type: ignore[arg-type]


def test_colour_frames_and_a_given_roi_work_too() -> None:
    world, us = scanner("water", 2)
    img = frame_at(world, us, 14.0)
    truth = us.tip_pixel(0.0)
    assert truth is not None
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    assert as_grey(bgr).shape == img.shape
    cfg = UltrasoundDetectorConfig(roi_px=(200, 150, 240, 200))
    got = TipDetector(cfg, 0.1).detect(bgr)
    assert got.found
    assert got.roi_px == (200, 150, 240, 200)
    assert got.x_px == pytest.approx(truth[0], abs=0.2)
    with pytest.raises(FrameError, match="too small"):
        TipDetector(UltrasoundDetectorConfig(roi_px=(0, 0, 10, 10)), 0.1).detect(img)


def test_overlay_draws_the_roi_box_and_the_tip_circle() -> None:
    world, us = scanner("water", 2)
    img = frame_at(world, us, -6.0)
    det = TipDetector(UltrasoundDetectorConfig(), 0.1).detect(img)
    assert det.found
    assert det.x_px is not None
    assert det.y_px is not None
    out = overlay(img, det)
    assert out.shape == (*img.shape, 3)
    assert out.dtype == np.uint8
    red = (out[:, :, 2] > 200) & (out[:, :, 0] < 60) & (out[:, :, 1] < 60)
    ys, xs = np.nonzero(red[:, : det.roi_px[0] + det.roi_px[2]])
    near = np.hypot(xs - det.x_px, ys - det.y_px) < 20
    assert np.count_nonzero(near) > 40  # the circle around the tip
    x, y, w, _h = det.roi_px
    assert np.all(out[y, x : x + w] == 255)  # the white box's top edge
    assert np.array_equal(overlay(img, None)[:, :, 0], img)


# -- the bend from the detection ------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.floats(min_value=-0.85, max_value=0.85))
def test_plane_crossing_round_trip(theta_rad: float) -> None:
    bend = _bend()
    x = bend.x_mm(theta_rad)
    assert x is not None
    back = bend.theta_rad(x)
    assert back is not None
    assert back == pytest.approx(theta_rad, abs=1e-7)


_BEND: list[PlaneCrossingBend] = []


def _bend() -> PlaneCrossingBend:
    if not _BEND:
        _BEND.append(PlaneCrossingBend(FS1, 118.0))
    return _BEND[0]


def test_plane_crossing_reach_and_unreachable_offsets() -> None:
    bend = _bend()
    lo, hi = bend.reach_mm
    assert lo == pytest.approx(-hi)
    assert hi > 2.76
    assert math.degrees(bend.reach_rad[1]) > 45.0
    assert bend.theta_rad(hi + 0.01) is None
    assert bend.theta_rad(math.nan) is None
    assert bend.theta_rad(0.0) == 0.0
    with pytest.raises(ValueError, match="does not cut"):
        PlaneCrossingBend(FS1, FS1.length_mm + 1.0)


def test_estimator_counts_and_unreachable_offsets() -> None:
    world, us = scanner("water", 3)
    lay = us.renderer.layout
    straight = lay.pixel_of(0.0, us.params.needle_depth_mm)
    # a straight column 8 mm to the left: every detection is beyond the needle's reach
    cfg = angle_config(us).model_copy(update={"straight_px": (straight[0] - 80.0, straight[1])})
    est = UltrasoundBendAngle(cfg, FS1)
    assert est.update(sample(frame_at(world, us, 0.0), 0)) == []
    assert est.stats.rejected == 1
    assert est.stats.unreachable == 1
    assert est.latest is not None
    assert est.latest.lateral_mm == pytest.approx(8.0, abs=0.05)
    est = UltrasoundBendAngle(angle_config(us), FS1)
    est.update(sample(us.renderer.render_section(None, 1), 1))
    assert est.stats.not_found == 1
    est.update(sample(np.zeros((480, 640), np.float32), 2))
    assert est.stats.bad_frames == 1
    assert "8-bit" in (est.stats.last_error or "")
    out = angles(est.update(sample(frame_at(world, us, -17.0, 3), 3)))
    assert len(out) == 1
    assert out[0].angle_deg == pytest.approx(-17.0, abs=0.2)
    assert out[0].source == "us_angle"
    assert out[0].seq == 3
    assert out[0].host_time_s == pytest.approx(0.1)
    assert out[0].device_time_s == pytest.approx(0.1)
    assert est.stats.found == 1
    assert est.stats.frames == 3
    summary = est.summary()
    assert summary["latest"]["outcome"] == "found"
    assert summary["stats"]["found"] == 1
    view = est.overlay()
    assert view is not None
    assert view.shape == (480, 640, 3)


def test_estimator_without_a_scale_waits_for_one() -> None:
    world, us = scanner("air", 1, overlay=False)
    est = UltrasoundBendAngle(angle_config(us), FS1)
    assert est.update(sample(frame_at(world, us, 5.0), 0)) == []
    assert est.stats.uncalibrated == 1
    assert est.mm_per_px is None
    assert "depth scale" in (est.stats.last_error or "")


def test_estimator_on_its_worker_thread() -> None:
    world, us = scanner("water", 4)
    est = UltrasoundBendAngle(angle_config(us), FS1)
    est.start()
    try:
        got = []
        for k, bend in enumerate((-5.0, 0.0, 5.0)):
            assert est.update(sample(frame_at(world, us, bend, k), k)) == []
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                out = angles(est.poll())
                if out:
                    got.extend(out)
                    break
                time.sleep(0.002)
        assert [round(e.angle_deg) for e in got] == [-5, 0, 5]
    finally:
        est.close()
    assert est._thread is None
