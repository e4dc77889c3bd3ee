"""Bend angle from the needle's cross-section in transverse ultrasound frames (seed 000,
section 2.2, Fig. 4; closing the loop on it, section 3.2).

The probe's image plane is perpendicular to the straight shaft and cuts it at ``plane_z_mm``
from the needle's base (the needle model's frame: base at the origin, shaft along +z, a positive
bend ``theta`` moving the tip toward +x). As the flexure bends, the point where the centre line
crosses that plane moves sideways; the detector (``backend.estimation.us_tip``) finds it in the
image, and

    x_mm = column_sign * (column - straight_column) * mm_per_px

is its lateral offset from where the straight needle crosses. The bend is the ``theta`` at
which the model's centre line (``NotchedNeedle.centerline_mm``) crosses ``z = plane_z_mm`` at
that ``x``: a 1-D root, found by bracketing in a table of the crossing over the reachable range
(where it moves monotonically) and refining with Brent's method on the model itself. An offset
no bend within that range produces is "unreachable": no estimate, never a clipped one. The row
gives the depth offset, out of the bending plane; the tendons cannot produce one, so an offset
of more than the needle's radius flags the estimate DEGRADED (the probe or the needle has
moved) instead of entering the angle. So does a detection less confident than
the detector's ``degraded_below``; one below its ``min_confidence`` gives no estimate.

Each frame the bend comes from gives two records: the ``AngleEstimate`` and the needle's
centre in the image plane as a ``PlaneTipEstimate`` (lateral and depth offsets, pixel,
confidence), which the bench publishes on ``estimates/<name>/tip``. The image scale is the
configured ``mm_per_px``, or one measured once on a wire phantom's ``calibration_image``
(``scale_from_calibration_image``), or else the scanner's depth scale read off the first frame
that shows it.

Detection runs on the caller's thread by default; after ``start()`` it runs on a worker thread
(OpenCV releases the interpreter lock), ``update`` only hands the newest frame over (an older
frame still waiting is skipped and counted) and ``poll`` returns the estimates made since.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import brentq

from backend.config import UltrasoundAngleConfig
from backend.estimation.us_tip import (
    DepthScale,
    FrameError,
    Outcome,
    TipDetection,
    TipDetector,
    as_grey,
    depth_scale,
    overlay,
    scale_from_calibration_image,
)
from backend.models.notched_needle import NotchedNeedle
from backend.records import AngleEstimate, PlaneTipEstimate
from hardware.samples import FrameSample, Quality
from hardware.ultrasound.render import plane_section

log = logging.getLogger(__name__)

# the default of UltrasoundDetectorConfig.degraded_below, for tests and tools
DEGRADED_BELOW_CONFIDENCE = 0.75
# the annotated frames for the console and viser: small, a few a second
OVERLAY_JPEG_HZ = 5.0
OVERLAY_JPEG_WIDTH_PX = 480
OVERLAY_JPEG_QUALITY = 80
TABLE_STEP_RAD = math.radians(0.25)
ROOT_TOL_RAD = 1e-8  # 6e-7 deg: far below what a pixel resolves


def plane_crossing_x_mm(centerline_mm: npt.NDArray[np.float64], plane_z_mm: float) -> float | None:
    """Lateral position (mm) where a base-to-tip centre line first crosses ``z = plane_z_mm``,
    linear between its points (as the renderer finds it); None if it never reaches the plane."""
    hit = plane_section(centerline_mm, plane_z_mm)
    return None if hit is None else float(hit[0][0])


class PlaneCrossingBend:
    """The needle model inverted at one image plane: lateral offset (mm) -> bend (rad)."""

    def __init__(self, needle: NotchedNeedle, plane_z_mm: float) -> None:
        self.needle = needle
        self.plane_z_mm = plane_z_mm
        if self.x_mm(0.0) is None:
            raise ValueError(
                f"the image plane at z = {plane_z_mm} mm does not cut the straight needle "
                f"(it is {needle.length_mm} mm long)"
            )
        pos = self._branch(+1.0)
        neg = self._branch(-1.0)
        self._theta = np.concatenate((neg[0][::-1], pos[0][1:]))
        self._x = np.concatenate((neg[1][::-1], pos[1][1:]))

    def x_mm(self, theta_rad: float) -> float | None:
        return plane_crossing_x_mm(self.needle.centerline_mm(theta_rad), self.plane_z_mm)

    def _branch(self, sign: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Bends from 0 toward ``sign`` while the crossing exists and keeps moving outward."""
        thetas, xs = [0.0], [self.x_mm(0.0) or 0.0]
        n = int(self.needle.max_bend_rad / TABLE_STEP_RAD)
        for k in range(1, n + 1):
            th = sign * k * TABLE_STEP_RAD
            x = self.x_mm(th)
            if x is None or sign * (x - xs[-1]) <= 0:
                break
            thetas.append(th)
            xs.append(x)
        return np.asarray(thetas), np.asarray(xs)

    @property
    def reach_mm(self) -> tuple[float, float]:
        """Lateral offsets (mm) of the most negative and most positive reachable bends."""
        return float(self._x[0]), float(self._x[-1])

    @property
    def reach_rad(self) -> tuple[float, float]:
        return float(self._theta[0]), float(self._theta[-1])

    def theta_rad(self, x_mm: float) -> float | None:
        """The bend whose centre line crosses the plane at ``x_mm``; None if none can."""
        if not math.isfinite(x_mm) or not self._x[0] <= x_mm <= self._x[-1]:
            return None
        i = int(np.searchsorted(self._x, x_mm))
        if i < len(self._x) and self._x[i] == x_mm:
            return float(self._theta[i])
        lo, hi = float(self._theta[i - 1]), float(self._theta[i])

        def f(th: float) -> float:
            x = self.x_mm(th)
            # inside a bracket of the table the crossing exists; guard all the same
            return (x if x is not None else math.copysign(math.inf, th)) - x_mm

        return float(brentq(f, lo, hi, xtol=ROOT_TOL_RAD))


@dataclass(frozen=True, slots=True)
class UltrasoundTip:
    """One frame's tip in the image plane and the bend from it: offsets (mm) from the straight
    needle's crossing, ``lateral_mm`` along the bench's +x, ``depth_mm`` down (out of plane)."""

    seq: int
    detection: TipDetection
    lateral_mm: float | None = None
    depth_mm: float | None = None
    angle_deg: float | None = None
    quality: Quality | None = None


@dataclass
class UltrasoundStats:
    """What became of the frames (each frame counts once in frames, and once in found,
    not_found, rejected, bad_frames or uncalibrated)."""

    frames: int = 0
    found: int = 0
    not_found: int = 0
    rejected: int = 0  # a confident ring refused: beyond the gate, or its offset unreachable
    unreachable: int = 0  # of the rejected: no bend in range gives that offset
    bad_frames: int = 0  # unreadable images
    uncalibrated: int = 0  # frames before the depth scale was found (no mm_per_px given)
    skipped: int = 0  # frames replaced by a newer one before the worker got to them
    errors: int = 0
    last_error: str | None = None
    detect_ms: deque[float] = field(default_factory=lambda: deque(maxlen=600))

    def as_dict(self) -> dict[str, Any]:
        ms = np.asarray(self.detect_ms) if self.detect_ms else np.zeros(1)
        return {
            "frames": self.frames,
            "found": self.found,
            "not_found": self.not_found,
            "rejected": self.rejected,
            "unreachable": self.unreachable,
            "bad_frames": self.bad_frames,
            "uncalibrated": self.uncalibrated,
            "skipped": self.skipped,
            "errors": self.errors,
            "last_error": self.last_error,
            "detect_ms_p50": round(float(np.median(ms)), 3),
            "detect_ms_p99": round(float(np.percentile(ms, 99)), 3),
        }


class UltrasoundBendAngle:
    """The bend from each frame of one frame source (see the module docstring). ``latest``
    is the last frame's tip and detection, ``overlay()`` that frame with them drawn,
    ``summary()`` both with the counters, for the API and the console."""

    def __init__(self, cfg: UltrasoundAngleConfig, needle: NotchedNeedle) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.bend = PlaneCrossingBend(needle, cfg.plane_z_mm)
        self.stats = UltrasoundStats()
        self.scale: DepthScale | None = None
        self.mm_per_px: float | None = cfg.mm_per_px
        self.scale_from = "option" if cfg.mm_per_px is not None else "depth scale"
        if cfg.calibration_image is not None and cfg.target_spacing_mm is not None:
            try:
                self.mm_per_px = scale_from_calibration_image(
                    cfg.calibration_image, cfg.target_spacing_mm
                )
            except ValueError as exc:
                raise ValueError(f"estimator {cfg.name!r}: {exc}") from None
            self.scale_from = "calibration image"
            log.info("%s: %.4f mm/px from %s", self.name, self.mm_per_px, cfg.calibration_image)
        self.detector: TipDetector | None = (
            TipDetector(cfg.detector, self.mm_per_px) if self.mm_per_px is not None else None
        )
        self.latest: UltrasoundTip | None = None
        self._latest_image: npt.NDArray[np.uint8] | None = None
        self._overlay_cache: tuple[int, npt.NDArray[np.uint8]] | None = None
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._pending: FrameSample | None = None
        self._results: deque[AngleEstimate | PlaneTipEstimate] = deque(maxlen=64)
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._jpeg: tuple[int, bytes] | None = None  # the newest overlay, encoded
        self._jpeg_at = -math.inf

    # -- estimator interface -------------------------------------------------------------
    def start(self) -> None:
        """Run detection on a worker thread from now on (``update`` hands frames over)."""
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(
            target=self._work, name=f"us-angle-{self.name}", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        thread = self._thread
        if thread is None:
            return
        with self._wake:
            self._stopping = True
            self._wake.notify()
        thread.join(timeout=5.0)
        self._thread = None

    def poll(self) -> list[AngleEstimate | PlaneTipEstimate]:
        with self._lock:
            out = list(self._results)
            self._results.clear()
        return out

    def update(self, sample: FrameSample) -> list[AngleEstimate | PlaneTipEstimate]:
        if self._thread is None:
            return self._process(sample)
        with self._wake:
            if self._pending is not None:
                self.stats.skipped += 1
            self._pending = sample
            self._wake.notify()
        return []

    @property
    def rejected(self) -> int:
        """Candidates refused by the gate (the bench's estimator table shows it)."""
        return int(self.stats.rejected)

    # -- what the API shows --------------------------------------------------------------
    def overlay(self) -> npt.NDArray[np.uint8] | None:
        """The latest frame (BGR) with the region of interest and the tip drawn, or None
        before the first frame. Drawn on demand, at the viewer's rate, not the scanner's."""
        with self._lock:
            image, tip = self._latest_image, self.latest
        if image is None or tip is None:
            return None
        cached = self._overlay_cache
        if cached is not None and cached[0] == tip.seq:
            return cached[1]
        out = overlay(image, tip.detection)
        self._overlay_cache = (tip.seq, out)
        return out

    def overlay_jpeg(self) -> tuple[int, bytes] | None:
        """The newest overlay as (frame seq, JPEG bytes). With a worker thread it is encoded
        there, at most ``OVERLAY_JPEG_HZ``; without one (a simulated clock), here."""
        if self._thread is None:
            self._encode_overlay()
        with self._lock:
            return self._jpeg

    def _encode_overlay(self) -> None:
        img = self.overlay()
        tip = self.latest
        if img is None or tip is None or (self._jpeg is not None and self._jpeg[0] == tip.seq):
            return
        height, width = img.shape[:2]
        if width > OVERLAY_JPEG_WIDTH_PX:
            scale = OVERLAY_JPEG_WIDTH_PX / width
            size = (OVERLAY_JPEG_WIDTH_PX, round(height * scale))
            img = np.asarray(cv2.resize(img, size, interpolation=cv2.INTER_AREA), np.uint8)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, OVERLAY_JPEG_QUALITY])
        if ok:
            with self._lock:
                self._jpeg = (tip.seq, buf.tobytes())

    def summary(self) -> dict[str, Any]:
        with self._lock:  # the worker appends to the timing history
            stats = self.stats.as_dict()
        tip = self.latest
        det = tip.detection if tip is not None else None
        return {
            "name": self.name,
            "device": self.cfg.device,
            "mm_per_px": self.mm_per_px,
            "scale_from": self.scale_from,
            "depth_scale": None
            if self.scale is None
            else {
                "ticks": self.scale.ticks,
                "zero_row_px": self.scale.zero_row_px,
                "columns_px": list(self.scale.columns_px),
            },
            "reach_deg": [round(math.degrees(v), 2) for v in self.bend.reach_rad],
            "stats": stats,
            "latest": None
            if tip is None or det is None
            else {
                "seq": tip.seq,
                "outcome": det.outcome.value,
                "reason": det.reason,
                "x_px": det.x_px,
                "y_px": det.y_px,
                "confidence": round(det.confidence, 3),
                "lateral_mm": tip.lateral_mm,
                "depth_mm": tip.depth_mm,
                "angle_deg": tip.angle_deg,
            },
        }

    # -- the work ------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and not self._stopping:
                    self._wake.wait()
                if self._stopping:
                    return
                sample, self._pending = self._pending, None
            assert sample is not None
            try:
                out = self._process(sample)
            except Exception as exc:  # a bug must not silently end the feedback
                log.exception("%s: frame %d failed", self.name, sample.seq)
                self.stats.errors += 1
                self.stats.last_error = repr(exc)
                continue
            if out:
                with self._lock:
                    self._results.extend(out)
            now = time.monotonic()
            if now - self._jpeg_at >= 1.0 / OVERLAY_JPEG_HZ:
                self._jpeg_at = now
                self._encode_overlay()

    def _calibrated(self, grey: npt.NDArray[np.uint8]) -> TipDetector | None:
        if self.detector is not None:
            return self.detector
        scale = depth_scale(grey, self.cfg.depth_tick_mm)
        if scale is None:
            return None
        self.scale = scale
        self.mm_per_px = scale.mm_per_px
        self.detector = TipDetector(self.cfg.detector, scale.mm_per_px)
        log.info(
            "%s: %.4f mm/px from the depth scale (%d ticks)",
            self.name,
            scale.mm_per_px,
            scale.ticks,
        )
        return self.detector

    def _process(self, sample: FrameSample) -> list[AngleEstimate | PlaneTipEstimate]:
        """Detect, convert, count; the estimate and the tip in the plane, or nothing with the
        reason counted."""
        st = self.stats
        st.frames += 1
        try:
            grey = as_grey(sample.image)
        except FrameError as exc:
            st.bad_frames += 1
            st.last_error = f"frame {sample.seq}: {exc}"
            return []
        detector = self._calibrated(grey)
        if detector is None:
            st.uncalibrated += 1
            st.last_error = "no mm_per_px given and no depth scale found in the frame"
            return []
        t0 = time.perf_counter()
        try:
            det = detector.detect(grey)
        except FrameError as exc:
            st.bad_frames += 1
            st.last_error = f"frame {sample.seq}: {exc}"
            return []
        detect_ms = (time.perf_counter() - t0) * 1e3
        tip, records = self._angle(sample, det)
        with self._lock:
            st.detect_ms.append(detect_ms)
            self._latest_image = grey
            self.latest = tip
        return records

    def _angle(
        self, sample: FrameSample, det: TipDetection
    ) -> tuple[UltrasoundTip, list[AngleEstimate | PlaneTipEstimate]]:
        st = self.stats
        if det.outcome is Outcome.NOT_FOUND:
            st.not_found += 1
            return UltrasoundTip(sample.seq, det), []
        if not det.found or det.x_px is None or det.y_px is None:
            st.rejected += 1
            return UltrasoundTip(sample.seq, det), []
        assert self.mm_per_px is not None
        col0, row0 = self.cfg.straight_px
        lateral = self.cfg.column_sign * (det.x_px - col0) * self.mm_per_px
        depth = (det.y_px - row0) * self.mm_per_px
        theta = self.bend.theta_rad(lateral)
        if theta is None:
            st.rejected += 1
            st.unreachable += 1
            return UltrasoundTip(sample.seq, det, lateral, depth), []
        st.found += 1
        confident = det.confidence >= self.cfg.detector.degraded_below
        in_plane = abs(depth) <= self.cfg.detector.needle_radius_mm
        quality = Quality.OK if confident and in_plane else Quality.DEGRADED
        angle_deg = math.degrees(theta)
        tip = UltrasoundTip(sample.seq, det, lateral, depth, angle_deg, quality)
        est = AngleEstimate(
            seq=sample.seq,
            host_time_s=sample.host_time_s,
            device_time_s=sample.device_time_s,
            quality=quality,
            source=self.name,
            angle_deg=angle_deg,
        )
        plane = PlaneTipEstimate(
            seq=est.seq,
            host_time_s=est.host_time_s,
            device_time_s=est.device_time_s,
            quality=quality,
            source=self.name,
            angle_deg=angle_deg,
            lateral_mm=lateral,
            depth_mm=depth,
            x_px=det.x_px,
            y_px=det.y_px,
            confidence=det.confidence,
        )
        return tip, [est, plane]
