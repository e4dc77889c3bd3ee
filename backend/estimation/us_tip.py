"""The needle's cross-section in transverse ultrasound frames (seed 000, section 2.2, Fig. 4).

Seed 000 finds the tip in each frame by "a series of image processing techniques" (Fig. 4a)
inside a region of interest (the white box of Fig. 4c), marks it with a red circle, and gives
the y-z image plane millimetres from the pixel count. The same chain here, each step chosen for
what a water bath, a gel phantom and a metal tube do to a B-mode image:

1. region of interest: the B-mode image less the scanner's overlay (banner, parameter column,
   depth scale), found from the screen or configured; while tracking only a window around the
   previous tip (the gate), which is also what makes a frame cost a fraction of a millisecond;
2. denoising: area down-sampling to about ``WORK_RADIUS_PX`` per needle radius, which averages
   speckle (and makes the search four times cheaper);
3. thresholding: a centre-surround (difference of box means, one needle wide against two) is
   the matched statistic for a bright ring of known size; it is thresholded at a multiple of
   its own robust spread, so the level follows the frame's speckle and gain;
4. morphology: a grey dilation keeps only local maxima one needle apart (non-maximum
   suppression);
5. candidate blobs scored at full resolution: the needle is a ring of its outer radius, hollow
   (the lumen is darker than the wall), bright all the way round, brighter than what lies above
   and beside it, with an acoustic shadow beneath where there is echo to shadow;
6. the best candidate's centre to sub-pixel precision from its edges: along rays from the
   centre, the crossings of the half level into and out of the wall, with two concentric
   ellipses fitted to them (an oblique needle's cross-section is stretched sideways);
7. gating by the previous position: a candidate farther than ``gate_mm`` is refused, until
   ``lost_after_frames`` misses in a row re-open the search to the whole region.

Every answer carries a confidence in [0, 1]; below ``min_confidence`` the detector says "not
found" (or "rejected" when it saw something needle-like and refused it) rather than guess.

Pixel coordinates: x is the column (to the right), y the row (down), and a pixel's centre is at
integer coordinates (OpenCV's drawing convention), so (0, 0) is the top-left pixel's centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from backend.config import UltrasoundDetectorConfig

GreyImage = npt.NDArray[np.uint8]
Box = tuple[int, int, int, int]  # x, y, width, height

# -- the scanner's screen ----------------------------------------------------------------------
DEPTH_TICK_MM = 5.0  # spacing of the depth scale's ticks (every other one longer, at whole cm)
TICK_MIN_LEVEL = 160  # overlay marks are drawn bright on black
MIN_DEPTH_TICKS = 4
TICK_COLUMNS_TRIED = 12  # columns with the most tick-like marks, each tried as the scale
TEXTURED_LEVEL = 4  # grey above the overlay's black: what the probe images
TEXTURED_FRACTION = 0.4  # ... in at least this share of a column (or row) of the image

# -- detection ---------------------------------------------------------------------------------
WORK_RADIUS_PX = 5.0  # the needle's radius after down-sampling: enough to find it, 4x cheaper
DETECT_SIGMAS = 6.0  # centre-surround threshold, in robust standard deviations of itself
MIN_RESPONSE_LEVEL = 4.0  # ... and never below this many grey levels
MAX_CANDIDATES = 3  # hollow local maxima scored per frame, strongest first
MAX_PEAKS = 12  # local maxima looked at per frame
SURE_CONFIDENCE = 0.8  # a candidate this confident ends the search (strongest first)
RING_MID_RADII = 0.875  # the wall's middle for FS I (r_i / r_o = 0.75), in outer radii
CONTRAST_FULL_LEVEL = 60.0  # ring over surroundings at which contrast stops adding confidence
SHADOW_MIN_LEVEL = 40.0  # echo beside the shadow needed to judge it (water has none)
SHADOW_FULL = 0.25  # a shadow that removes a quarter of the echo (log scale) counts fully
SHADOW_WEIGHT = 0.15  # how much the shadow moves the confidence, either way
SEARCH_PAD_RADII = 3.0  # a tracking window reaches this many radii beyond the gate
EDGE_RAYS = 48  # rays along which the sub-pixel step finds the wall's edges
MIN_EDGE_RAYS = 16  # ... at least this many must cross each edge
EDGE_OUTLIER_PX = 1.0  # edge points farther than this from their fitted circle are dropped
RAY_SPAN_RADII = (0.15, 1.7)  # rays run between these radii from the centre
RAY_STEP_PX = 0.25
EDGE_PASSES = 3  # at most; each from the last one's centre and width
EDGE_SETTLED_PX = 0.05  # ... until the centre moves less than this


class Outcome(StrEnum):
    FOUND = "found"
    NOT_FOUND = "not_found"  # nothing needle-like in the region
    REJECTED = "rejected"  # something needle-like, refused: outside the gate or not confident


@dataclass(frozen=True, slots=True)
class TipDetection:
    """One frame's answer, in full-resolution pixels (see the module docstring). ``roi_px`` is
    the region of interest, ``search_px`` the part of it searched in this frame (a window
    while tracking). ``confidence`` is the best candidate's, also when it was refused;
    ``reason`` says why a frame gave no tip."""

    outcome: Outcome
    roi_px: Box
    search_px: Box
    x_px: float | None = None
    y_px: float | None = None
    radius_px: float | None = None
    elongation: float | None = None  # width over height of the cross-section
    confidence: float = 0.0
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.outcome is Outcome.FOUND


class FrameError(ValueError):
    """A frame the detector cannot read (wrong type, shape or size); says what and why."""


def as_grey(image: npt.NDArray[np.generic]) -> GreyImage:
    """A uint8 H x W view of a grey, BGR or BGRA frame; ``FrameError`` for anything else."""
    if not isinstance(image, np.ndarray):
        raise FrameError(f"a frame must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise FrameError(f"a frame must be 8-bit (uint8), got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return np.asarray(cv2.cvtColor(np.asarray(image, np.uint8), code), dtype=np.uint8)
    if image.ndim != 2:
        raise FrameError(f"a frame must be H x W or H x W x 3, got shape {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise FrameError(f"a frame of {image.shape[1]} x {image.shape[0]} px is too small")
    return np.asarray(image, dtype=np.uint8)


# -- pixel-to-mm calibration -------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class DepthScale:
    """The scanner's depth scale found on its screen. ``zero_row_px`` is the row of its first
    tick, 0 mm: the probe face; ``columns_px`` the (first, one past last) columns its ticks
    span; ``residual_px`` the rms distance of the ticks from a regular comb."""

    mm_per_px: float
    zero_row_px: float
    ticks: int
    columns_px: tuple[int, int]
    residual_px: float


def _fit_comb(rows: npt.NDArray[np.float64]) -> tuple[float, float, int, float] | None:
    """Spacing (px), first position, count and rms residual of a regular comb through sorted
    positions (one may be missing or spurious here and there); None when they are not one."""
    if rows.size < MIN_DEPTH_TICKS:
        return None
    step = float(np.median(np.diff(rows)))
    if step < 4.0:
        return None
    tol = max(1.5, 0.1 * step)

    def on(anchor: float, spacing: float) -> npt.NDArray[np.bool_]:
        return np.abs(rows - anchor - np.round((rows - anchor) / spacing) * spacing) <= tol

    # anchored at the row most others agree with (a stray mark may come first), and the
    # median gap (a whole-pixel gap) refined over the whole comb
    anchor = float(rows[int(np.argmax([np.count_nonzero(on(float(r), step)) for r in rows]))])
    agree = rows[on(anchor, step)]
    span = float(agree[-1] - agree[0])
    if span > 0:
        step = span / max(1.0, round(span / step))
    slope, intercept = step, anchor
    for _ in range(2):
        index = np.round((rows - intercept) / slope)
        on_comb = np.abs(rows - intercept - index * slope) <= max(1.5, 0.1 * slope)
        hits = int(np.count_nonzero(on_comb))
        if hits < MIN_DEPTH_TICKS or hits < 0.8 * rows.size:
            return None
        k, y = index[on_comb], rows[on_comb]
        if np.unique(k).size != k.size:
            return None
        slope, intercept = (float(v) for v in np.polyfit(k, y, 1))
    resid = float(np.sqrt(np.mean((y - (intercept + slope * k)) ** 2)))
    if resid > 1.0:
        return None
    return slope, intercept + slope * float(k.min()), hits, resid


def depth_scale(
    image: npt.NDArray[np.generic], tick_mm: float = DEPTH_TICK_MM
) -> DepthScale | None:
    """The screen's depth scale (short bright horizontal ticks every ``tick_mm``, one above
    the other, anywhere on the screen) and the image scale it gives; None if there is none.

    A tick is a one-pixel-thin bright run; the columns holding the most of them are tried as
    the scale, and the one whose ticks form the longest regular comb wins. The ticks are drawn
    at whole pixels, so each is up to half a pixel off; the scale is the slope of a line fitted
    through all of them, good to a fraction of a percent over a 4 cm image. Where every other
    tick is longer (whole centimetres), the comb is taken from the columns all ticks cross."""
    grey = as_grey(image)
    bright = grey >= TICK_MIN_LEVEL
    dark = grey < TICK_MIN_LEVEL // 2
    thin = bright.copy()  # a mark on the overlay's black, one pixel thick
    thin[1:] &= dark[:-1]
    thin[:-1] &= dark[1:]
    thin[0] = thin[-1] = False
    # part of a horizontal run: a lone bright pixel is speckle, not a tick
    run = thin.copy()
    run[:, 1:-1] &= thin[:, :-2] | thin[:, 2:]
    counts = np.count_nonzero(run, axis=0)
    best: DepthScale | None = None
    for col in np.argsort(-counts, kind="stable")[:TICK_COLUMNS_TRIED]:
        if counts[col] < MIN_DEPTH_TICKS:
            break
        rows = np.nonzero(run[:, col])[0].astype(np.float64)
        fit = _fit_comb(rows)
        if fit is None:
            continue
        slope, first, ticks, resid = fit
        if best is not None and (ticks, -resid) <= (best.ticks, -best.residual_px):
            continue
        spans = [_run_span(run[int(r)], int(col)) for r in rows]
        best = DepthScale(
            mm_per_px=tick_mm / slope,
            zero_row_px=first,
            ticks=ticks,
            columns_px=(min(a for a, _ in spans), max(b for _, b in spans)),
            residual_px=resid,
        )
    return best


def _run_span(row: npt.NDArray[np.bool_], col: int) -> tuple[int, int]:
    """First and one-past-last column of the run of True through ``col``."""
    a = col
    while a > 0 and row[a - 1]:
        a -= 1
    b = col + 1
    while b < row.size and row[b]:
        b += 1
    return a, b


def _longest_run(mask: npt.NDArray[np.bool_]) -> tuple[int, int]:
    """First and one-past-last index of the longest run of True (0, 0 if none)."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts, stops = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    if starts.size == 0:
        return 0, 0
    i = int(np.argmax(stops - starts))
    return int(starts[i]), int(stops[i])


def image_region(image: npt.NDArray[np.generic]) -> Box:
    """Where the screen shows the B-mode image (``find_image_region``), or the whole frame
    when nothing looks like one (a frame without an overlay, or one all black)."""
    grey = as_grey(image)
    found = find_image_region(grey)
    return found if found is not None else (0, 0, grey.shape[1], grey.shape[0])


def find_image_region(image: npt.NDArray[np.generic]) -> Box | None:
    """Where the screen shows the B-mode image: the largest block of columns, and within it of
    rows, that are mostly above the overlay's black (text and scale marks are sparse, the
    image is not, even in a water bath where electronic noise fills it), "black" being the
    frame's darkest grey. None when no block covers a fifth of the frame."""
    grey = as_grey(image)
    h, w = grey.shape
    sub = grey[::2, ::2]
    black = _quantile(sub.ravel(), 0.02)  # the overlay's background, whatever the grabber's
    lit = sub > black + TEXTURED_LEVEL
    c0, c1 = _longest_run(lit.mean(axis=0) >= TEXTURED_FRACTION)
    r0, r1 = _longest_run(lit[:, c0:c1].mean(axis=1) >= TEXTURED_FRACTION) if c1 > c0 else (0, 0)
    x0, x1 = 2 * c0, min(w, 2 * c1)
    y0, y1 = 2 * r0, min(h, 2 * r1)
    if (x1 - x0) * (y1 - y0) < 0.2 * w * h:
        return None
    return x0, y0, x1 - x0, y1 - y0


def scale_from_targets(
    image: npt.NDArray[np.generic], spacing_mm: float, min_targets: int = 4
) -> float:
    """Image scale (mm per px) from a calibration image of a wire phantom: a line of point
    targets ``spacing_mm`` apart (the distance group of a QA phantom, or wires strung in the
    bath). The targets are the bright compact blobs; the spacing of their centroids along the
    line they form gives the pixels per ``spacing_mm``. ``ValueError`` when fewer than
    ``min_targets`` lie evenly on one line."""
    grey = as_grey(image)
    blur = cv2.GaussianBlur(grey, (5, 5), 0)
    med = float(np.median(blur))
    level = med + 0.5 * (float(blur.max()) - med)
    _, mask = cv2.threshold(blur, level, 255, cv2.THRESH_BINARY)
    n, _, stats, cents = cv2.connectedComponentsWithStats(np.asarray(mask, np.uint8))
    st = np.asarray(stats, np.int64)
    w_px, h_px = st[1:, cv2.CC_STAT_WIDTH], st[1:, cv2.CC_STAT_HEIGHT]
    compact = (w_px <= 3 * h_px + 2) & (h_px <= 3 * w_px + 2) & (st[1:, cv2.CC_STAT_AREA] >= 3)
    pts = np.asarray(cents, np.float64)[1:][compact] if n > 1 else np.zeros((0, 2))
    if len(pts) < min_targets:
        raise ValueError(
            f"{len(pts)} compact bright targets in the calibration image, need {min_targets}"
        )
    centred = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = np.sort(centred @ vt[0])
    across = np.abs(centred @ vt[1])
    if float(across.max()) > 0.25 * float(np.median(np.diff(along))):
        raise ValueError("the calibration targets do not lie on one line")
    fit = _fit_comb(along - along[0])
    if fit is None or fit[2] < min_targets:
        raise ValueError("the calibration targets are not evenly spaced")
    return spacing_mm / fit[0]


def scale_from_calibration_image(
    path: str | Path, spacing_mm: float, min_targets: int = 4
) -> float:
    """``scale_from_targets`` on an image file (a bench file's ``calibration_image``, the
    CLI's ``--calibration-image``); ``ValueError`` naming the file and why it gives no scale
    (absent, not an image, too few targets, not on a line, not evenly spaced)."""
    where = Path(path)
    if not math.isfinite(spacing_mm) or spacing_mm <= 0:
        raise ValueError(f"calibration image {where}: target spacing {spacing_mm} mm must be > 0")
    if not where.is_file():
        raise ValueError(f"calibration image {where}: no such file")
    image = cv2.imread(str(where), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError(f"calibration image {where}: not an image OpenCV can decode")
    try:
        return scale_from_targets(np.asarray(image, np.uint8), spacing_mm, min_targets)
    except ValueError as exc:  # FrameError too: a frame too small to hold targets
        raise ValueError(f"calibration image {where}: {exc}") from None


# -- the detector ------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class _Candidate:
    """A scored candidate at full resolution."""

    x_px: float
    y_px: float
    radius_px: float  # the wall's middle, along the depth
    elongation: float  # width over height: the plane cuts an oblique needle as an ellipse
    confidence: float
    level: float  # the wall's grey level and its surroundings', for the edge step
    background: float


def _quantile(values: npt.NDArray[Any], q: float) -> float:
    """The ``q`` quantile (nearest rank) of a 1-D array: one partial sort, none of
    ``np.percentile``'s generality, which costs more than the rest of a candidate's score."""
    k = min(values.size - 1, max(0, int(q * values.size)))
    return float(np.partition(values, k)[k])


def _clip_box(x: int, y: int, w: int, h: int, bounds: Box) -> Box:
    bx, by, bw, bh = bounds
    x0, y0 = max(x, bx), max(y, by)
    x1, y1 = min(x + w, bx + bw), min(y + h, by + bh)
    return x0, y0, max(0, x1 - x0), max(0, y1 - y0)


def _odd(v: float) -> int:
    return max(3, round(v) | 1)


class TipDetector:
    """Finds the needle's cross-section frame after frame, gating each answer by the last.

    ``mm_per_px`` sets the expected ring size and the gate; ``reset`` forgets the track. The
    region of interest is ``cfg.roi_px`` or, without one, ``find_image_region`` of the first
    frame that shows an image (found again when the frame size changes)."""

    def __init__(self, cfg: UltrasoundDetectorConfig, mm_per_px: float) -> None:
        if not (mm_per_px > 0 and math.isfinite(mm_per_px)):
            raise ValueError(f"mm_per_px must be positive, got {mm_per_px}")
        self.cfg = cfg
        self.mm_per_px = mm_per_px
        self.radius_px = cfg.needle_radius_mm / mm_per_px
        if self.radius_px < 3.0:
            raise ValueError(
                f"the needle's radius is {self.radius_px:.1f} px at {mm_per_px} mm/px: too "
                "small to tell its ring from speckle (at least 3 px are needed)"
            )
        self.gate_px = cfg.gate_mm / mm_per_px
        self.scale = max(1, min(4, int(self.radius_px / WORK_RADIUS_PX)))
        r_work = self.radius_px / self.scale
        self._inner_k = _odd(2.0 * r_work)  # one needle across
        self._outer_k = _odd(4.0 * r_work)  # and its surroundings
        self._nms = cv2.getStructuringElement(cv2.MORPH_RECT, (self._inner_k, self._inner_k))
        ang = np.linspace(0.0, 2.0 * math.pi, EDGE_RAYS, endpoint=False)
        self._ray_cos, self._ray_sin = np.cos(ang), np.sin(ang)
        lo, hi = RAY_SPAN_RADII
        self._ray_t = np.arange(lo, hi, RAY_STEP_PX / self.radius_px)
        self._roi: tuple[tuple[int, int], Box] | None = None
        self._prev: tuple[float, float] | None = None
        self._misses = 0

    # -- track state -----------------------------------------------------------------------
    def reset(self) -> None:
        self._prev = None
        self._misses = 0

    @property
    def tracking(self) -> bool:
        """True while answers are gated by a previous tip."""
        return self._prev is not None and self._misses < self.cfg.lost_after_frames

    @property
    def previous_px(self) -> tuple[float, float] | None:
        return self._prev

    # -- regions ---------------------------------------------------------------------------
    def roi(self, grey: GreyImage) -> Box:
        """The region of interest (x, y, width, height) in this frame."""
        h, w = grey.shape
        if self._roi is not None and self._roi[0] == (h, w):
            return self._roi[1]
        if self.cfg.roi_px is not None:
            x, y, rw, rh = self.cfg.roi_px
            found: Box | None = _clip_box(x, y, rw, rh, (0, 0, w, h))
        else:
            found = find_image_region(grey)
        box = found if found is not None else (0, 0, w, h)
        if box[2] < 4 * self.radius_px or box[3] < 4 * self.radius_px:
            raise FrameError(
                f"the region of interest {box} of a {w} x {h} frame is too small for a "
                f"{self.radius_px:.1f} px needle"
            )
        if found is not None:  # a frame that shows no image (all black) is asked again
            self._roi = ((h, w), box)
        return box

    def _search_box(self, roi: Box) -> Box:
        if not self.tracking:
            return roi
        assert self._prev is not None
        reach = self.gate_px + SEARCH_PAD_RADII * self.radius_px
        x, y = self._prev
        side = int(2 * reach) + 1
        # the shadow is judged below the ring: reach further down
        return _clip_box(int(x - reach), int(y - reach), side, side + int(3 * self.radius_px), roi)

    # -- detection -------------------------------------------------------------------------
    def detect(self, image: npt.NDArray[np.generic]) -> TipDetection:
        """The tip in one frame (``FrameError`` if the frame is unreadable)."""
        grey = as_grey(image)
        roi = self.roi(grey)
        search = self._search_box(roi)
        cands = self._find(grey, search)
        if (
            self.tracking
            and search != roi
            and not any(c.confidence >= self.cfg.min_confidence for c in cands)
        ):
            # nothing in the window: look at the whole region so that a refusal is counted
            # as one (a needle-like blob elsewhere) rather than as "no needle"
            cands = cands + self._find(grey, roi)
        return self._choose(grey, roi, search, cands)

    def _choose(
        self, grey: GreyImage, roi: Box, search: Box, cands: list[_Candidate]
    ) -> TipDetection:
        if not cands:
            return self._miss(roi, search, [], "nothing of the needle's size and brightness")
        gated = cands
        if self.tracking:
            gated = [c for c in cands if self._within_gate(c)]
            if not gated:
                return self._miss(roi, search, cands, "farther than the gate from the last tip")
        best = max(gated, key=lambda c: c.confidence)
        if best.confidence < self.cfg.min_confidence:
            return self._miss(roi, search, gated, "confidence below the minimum")
        fit = self._subpixel(grey, best)
        if fit is None:
            return self._miss(roi, search, [], "the edges found do not make a ring")
        x, y, elong = fit
        self._prev = (x, y)
        self._misses = 0
        return TipDetection(
            Outcome.FOUND,
            roi,
            search,
            x_px=x,
            y_px=y,
            radius_px=best.radius_px,
            elongation=elong,
            confidence=best.confidence,
        )

    def _miss(self, roi: Box, search: Box, seen: list[_Candidate], reason: str) -> TipDetection:
        self._misses += 1
        conf = max((c.confidence for c in seen), default=0.0)
        plausible = conf >= self.cfg.min_confidence
        if seen and not plausible:
            reason = "confidence below the minimum"
        outcome = Outcome.REJECTED if plausible else Outcome.NOT_FOUND
        return TipDetection(outcome, roi, search, confidence=conf, reason=reason)

    def _find(self, grey: GreyImage, box: Box) -> list[_Candidate]:
        """Scored candidates in one box of the frame (full-resolution coordinates)."""
        bx, by, bw, bh = box
        s = self.scale
        if bw < self._outer_k * s or bh < self._outer_k * s:
            return []
        crop = grey[by : by + bh, bx : bx + bw]
        if s > 1:
            crop = np.asarray(
                cv2.resize(crop, (bw // s, bh // s), interpolation=cv2.INTER_AREA), np.uint8
            )
        work = crop.astype(np.float32)
        ki, ko = self._inner_k, self._outer_k
        ring = np.asarray(cv2.boxFilter(work, -1, (ki, ki)), np.float32)
        resp = ring - np.asarray(cv2.boxFilter(work, -1, (ko, ko)))
        spread = 1.4826 * _quantile(np.abs(resp[::3, ::3]).ravel(), 0.5)
        level = max(DETECT_SIGMAS * spread, MIN_RESPONSE_LEVEL)
        peaks = (resp >= np.asarray(cv2.dilate(resp, self._nms))) & (resp > level)
        ys, xs = np.nonzero(peaks)
        if ys.size == 0:
            return []
        order = np.argsort(-resp[ys, xs], kind="stable")
        out: list[_Candidate] = []
        taken: list[tuple[float, float]] = []
        scored = 0
        for i in order:
            yi, xi = int(ys[i]), int(xs[i])
            cx = bx + (xi + 0.5) * s - 0.5
            cy = by + (yi + 0.5) * s - 0.5
            if any(math.hypot(cx - tx, cy - ty) < self.radius_px for tx, ty in taken):
                continue  # a plateau's second maximum
            taken.append((cx, cy))
            if len(taken) > MAX_PEAKS:
                break
            if not self._hollow_at(work, ring, xi, yi):
                continue
            cand = self._score(grey, cx, cy)
            scored += 1
            if cand is not None:
                out.append(cand)
                if cand.confidence >= SURE_CONFIDENCE and self._within_gate(cand):
                    break  # the strongest ring is clearly the needle: no need to look on
            if scored >= MAX_CANDIDATES:
                break
        return out

    def _within_gate(self, cand: _Candidate) -> bool:
        if not self.tracking:
            return True
        assert self._prev is not None
        return math.hypot(cand.x_px - self._prev[0], cand.y_px - self._prev[1]) <= self.gate_px

    def _hollow_at(
        self, work: npt.NDArray[np.float32], ring: npt.NDArray[np.floating], x: int, y: int
    ) -> bool:
        """A quick look before scoring: the lumen (the middle third of the needle's box) is
        darker than the needle's box as a whole. A speck, a bubble or a line through the point
        is brightest in its middle and is passed over."""
        k = max(1, self._inner_k // 6)
        lumen = work[max(0, y - k) : y + k + 1, max(0, x - k) : x + k + 1]
        return float(lumen.mean()) < float(ring[y, x])

    def _score(self, grey: GreyImage, cx: float, cy: float) -> _Candidate | None:
        """Confidence that a ring centred near (cx, cy) is the needle, measured at full
        resolution on the image itself.

        The centre is first moved to the centroid of the bright pixels near (cx, cy), and the
        width over height taken from how far the ring reaches sideways and upward (not from
        moments: the wall is brighter at top and bottom, where it faces the beam); then, in
        coordinates where that ellipse is round, the radial profile's brightest annulus is the
        wall. The lumen must be darker than the wall (a bubble or a grain is solid), the wall
        bright all the way round (a band through the annulus lights two sides only; the
        second-dimmest of eight sectors is taken, so one dark sector is forgiven), brighter
        than each of what lies above, left and right of it, and shadowed beneath where the
        background beside is echo rather than noise."""
        r0 = self.radius_px
        h, w = grey.shape
        reach = math.ceil(2.2 * r0 * 1.6)
        below = math.ceil(5.0 * r0)
        x0, x1 = max(0, int(cx) - reach), min(w, int(cx) + reach + 1)
        y0, y1 = max(0, int(cy) - math.ceil(2.2 * r0)), min(h, int(cy) + below + 1)
        if x1 - x0 < 3 * r0 or y1 - y0 < 3 * r0:
            return None
        win = grey[y0:y1, x0:x1].astype(np.float32)
        dx0 = np.arange(x0, x1, dtype=np.float32)[None, :] - np.float32(cx)
        dy0 = np.arange(y0, y1, dtype=np.float32)[:, None] - np.float32(cy)
        near = (np.abs(dx0) < 1.4 * 1.6 * r0) & (np.abs(dy0) < 1.3 * r0)
        vals = win[near]
        if vals.size < 16:
            return None
        hi, lo = _quantile(vals, 0.9), _quantile(vals, 0.2)
        mid = 0.5 * (hi + lo)
        wt = np.where(near, np.maximum(win - mid, 0.0), 0.0)
        total = float(wt.sum())
        if total <= 0:
            return None
        mx = float((wt * dx0).sum() / total)
        my = float((wt * dy0).sum() / total)
        cx, cy = cx + mx, cy + my
        e = self._elongation(win, cx - x0, cy - y0, mid)
        dx, dy = np.broadcast_arrays((dx0 - np.float32(mx)) / np.float32(e), dy0 - np.float32(my))
        d = np.sqrt(dx * dx + dy * dy)
        # the wall: brightest annulus, 0.5 to 1.2 outer radii, in tenth-radius bins
        inside = d < 1.3 * r0
        bins = (d[inside] * (10.0 / r0)).astype(np.int32)
        prof = np.bincount(bins, weights=win[inside], minlength=14) / np.maximum(
            np.bincount(bins, minlength=14), 1
        )
        k = 5 + int(np.argmax(prof[5:12]))
        r_ring = (k + 0.5) * r0 / 10.0
        band = np.abs(d - r_ring) <= 0.2 * r0
        lumen = d < max(0.2 * r0, r_ring - 0.45 * r0)
        # what lies above, left and right of the ring (below is shadow and comet tail); it
        # must stand out from each, so an edge or a band beside it is not taken for one
        around = (d > r_ring + 0.6 * r0) & (d < r_ring + 1.1 * r0)
        above = around & (dy < -0.5 * r0)
        left = around & (np.abs(dy) <= 0.5 * r0) & (dx < 0)
        right = around & (np.abs(dy) <= 0.5 * r0) & (dx > 0)
        if not (band.any() and lumen.any() and above.any() and left.any() and right.any()):
            return None
        level = float(win[band].mean())
        background = max(_quantile(win[m], 0.5) for m in (above, left, right))
        rise = level - background
        if rise <= 0:
            return None
        sector = ((np.arctan2(dy[band], dx[band]) + math.pi) * (4.0 / math.pi)).astype(np.int32)
        sector = np.minimum(sector, 7)
        sec = np.bincount(sector, weights=win[band], minlength=8) / np.maximum(
            np.bincount(sector, minlength=8), 1
        )
        closed = float(np.clip((np.sort(sec)[1] - background) / rise, 0.0, 1.0))
        hollow = float(np.clip((level - float(win[lumen].mean())) / rise, 0.0, 1.0))
        contrast = min(1.0, rise / CONTRAST_FULL_LEVEL)
        size = math.exp(-0.5 * ((r_ring / r0 - RING_MID_RADII) / 0.2) ** 2)
        shadow = self._shadow(win, dx, dy, r_ring)
        base = math.sqrt(contrast * hollow * closed * size)
        conf = base * (1.0 - SHADOW_WEIGHT + SHADOW_WEIGHT * shadow)
        return _Candidate(
            x_px=cx,
            y_px=cy,
            radius_px=r_ring,
            elongation=e,
            confidence=float(np.clip(conf, 0.0, 1.0)),
            level=level,
            background=background,
        )

    def _elongation(self, win: npt.NDArray[np.float32], cx: float, cy: float, mid: float) -> float:
        """Width over height of the ring centred at (cx, cy) of ``win``: its outer reach (the
        last sample above ``mid``, less half a wall) left and right along the centre row, over
        its reach upward along the centre column."""
        r0 = self.radius_px
        band = max(1, round(0.15 * r0))
        ci, ri = round(cx), round(cy)
        h, w = win.shape
        if not (band <= ri < h - band and band <= ci < w - band):
            return 1.0
        row = win[ri - band : ri + band + 1].mean(axis=0)
        col = win[:, ci - band : ci + band + 1].mean(axis=1)
        left = _reach(row[ci::-1], mid, r0)
        right = _reach(row[ci:], mid, r0)
        up = _reach(col[ri::-1], mid, r0)
        if left is None or right is None or up is None or up <= 0:
            return 1.0
        return float(np.clip(0.5 * (left + right) / up, 0.8, 1.6))

    def _shadow(
        self,
        win: npt.NDArray[np.float32],
        dx: npt.NDArray[np.float32],
        dy: npt.NDArray[np.float32],
        r_ring: float,
    ) -> float:
        """1 for a clear acoustic shadow under the ring, 0 for none, 0.5 where it cannot be
        judged (nothing but noise beside it, as in a water bath)."""
        r0 = self.radius_px
        top, bottom = r_ring + 0.5 * r0, r_ring + 4.0 * r0
        rows = (dy > top) & (dy < bottom)
        under = rows & (np.abs(dx) < 0.5 * r0)
        beside = rows & (np.abs(dx) > 1.5 * r0) & (np.abs(dx) < 2.3 * r0)
        if np.count_nonzero(under) < 16 or np.count_nonzero(beside) < 16:
            return 0.5
        side_level = _quantile(win[beside], 0.5)
        if side_level < SHADOW_MIN_LEVEL:
            return 0.5
        drop = 1.0 - _quantile(win[under], 0.5) / side_level
        return float(np.clip(drop / SHADOW_FULL, 0.0, 1.0))

    def _subpixel(self, grey: GreyImage, cand: _Candidate) -> tuple[float, float, float] | None:
        """The ring's centre to a fraction of a pixel, and its width over height, from its
        edges at full resolution.

        Along ``EDGE_RAYS`` rays from the centre each profile rises through the half level
        between the surroundings and that ray's brightest wall sample, and falls through it
        again; those crossings, interpolated between samples, are the wall's inner and outer
        edges. Two concentric ellipses fitted to them by least squares (in coordinates where
        the last estimate of the cross-section is round) give the centre; points more than
        ``EDGE_OUTLIER_PX`` off (a grain on the wall, reverberation touching it) are dropped
        and the fit repeated. An edge moves far less with the speckle on the wall than the
        wall's brightness does, so this is several times steadier than an intensity-weighted
        centroid. Up to ``EDGE_PASSES`` passes, each from the last one's centre and width, until
        it settles. None when too few
        rays cross both edges."""
        r = cand.radius_px
        t = (r * self._ray_t / RING_MID_RADII).astype(np.float32)
        lo, hi = (int(np.searchsorted(t, v * r)) for v in (0.55, 1.35))
        x, y, e = cand.x_px, cand.y_px, cand.elongation
        for _ in range(EDGE_PASSES):
            mx = (x + e * self._ray_cos[:, None] * t[None, :]).astype(np.float32)
            my = (y + self._ray_sin[:, None] * t[None, :]).astype(np.float32)
            prof = np.asarray(
                cv2.remap(grey, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
                np.float32,
            )
            edges = _ring_edges(prof, t, cand.background, lo, hi)
            if edges is None:
                return None
            rad, ray, outer = edges
            fit = _concentric_fit(rad * self._ray_cos[ray], rad * self._ray_sin[ray], outer)
            if fit is None:
                return None
            fx, fy, q = fit
            x, y = x + e * fx, y + fy
            e_new = float(np.clip(e / math.sqrt(q), 0.8, 2.0))
            settled = math.hypot(e * fx, fy) < EDGE_SETTLED_PX and abs(e_new - e) < 0.01
            e = e_new
            if settled:
                break
        return x, y, e


def _reach(profile: npt.NDArray[np.float32], level: float, r0: float) -> float | None:
    """How far from its start (index 0, the ring's centre) the wall's middle lies along a
    profile: half way between where it first rises above ``level`` and where it next falls
    below it, within 2.5 radii; None if it never rises."""
    n = min(profile.size, math.ceil(2.5 * r0))
    above = profile[:n] >= level
    if not above.any():
        return None
    start = int(np.argmax(above))  # the wall's inner edge
    below = ~above[start:]
    end = start + (int(np.argmax(below)) if below.any() else n - start)
    return max(0.5 * (start + end), 1.0)


def _ring_edges(
    prof: npt.NDArray[np.float32], t: npt.NDArray[np.float32], background: float, lo: int, hi: int
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64], npt.NDArray[np.bool_]] | None:
    """A ring's edges in ray profiles (rays x samples at radii ``t``): the radius of each
    crossing, its ray, and whether it is the outer edge. On each ray the wall is the brightest
    sample between indices ``lo`` and ``hi``, and the level is half way from ``background`` to
    it; the inner edge is the last sample below that level before the wall, the outer the
    first one after it. A ray whose wall is not clearly above the background gives none."""
    n_rays, n = prof.shape
    j = np.arange(n)[None, :]
    peak_i = lo + np.argmax(prof[:, lo:hi], axis=1)
    rows = np.arange(n_rays)
    peak = prof[rows, peak_i]
    mid = (0.5 * (peak + background))[:, None]
    clear = (peak - background) > 0.25 * _quantile(peak - background, 0.5)
    dark = prof < mid
    before = dark & (j < peak_i[:, None])
    after = dark & (j > peak_i[:, None])
    has_in = before.any(axis=1) & clear
    has_out = after.any(axis=1) & clear
    if np.count_nonzero(has_in) < MIN_EDGE_RAYS or np.count_nonzero(has_out) < MIN_EDGE_RAYS:
        return None
    step = t[1] - t[0]
    m = mid[:, 0]
    i_in = n - 1 - np.argmax(before[:, ::-1], axis=1)  # last dark sample inside the wall
    a, b = prof[rows, i_in], prof[rows, np.minimum(i_in + 1, n - 1)]
    r_in = t[i_in] + step * (m - a) / np.maximum(b - a, 1e-3)
    i_out = np.maximum(np.argmax(after, axis=1), 1)  # first dark sample outside it
    a, b = prof[rows, i_out - 1], prof[rows, i_out]
    r_out = t[i_out - 1] + step * (a - m) / np.maximum(a - b, 1e-3)
    rad = np.concatenate((r_in[has_in], r_out[has_out])).astype(np.float32)
    ray = np.concatenate((rows[has_in], rows[has_out]))
    outer = np.concatenate(
        (np.zeros(np.count_nonzero(has_in), bool), np.ones(np.count_nonzero(has_out), bool))
    )
    return rad, ray, outer


def _concentric_fit(
    px: npt.NDArray[np.floating], py: npt.NDArray[np.floating], outer: npt.NDArray[np.bool_]
) -> tuple[float, float, float] | None:
    """Common centre (a, b) and shape ``q`` of two concentric, axis-aligned ellipses of the same
    shape through two sets of points: ``q (x - a)^2 + (y - b)^2 = R^2``, one R per set, which is
    linear in (q, 2 q a, 2 b, and one constant per set), solved by least squares; refitted once
    without the points farther than ``EDGE_OUTLIER_PX`` from their ellipse. The axes are the
    image's: the needle bends in the plane of the columns, so its cross-section stretches
    along them (``q`` = (height / width)^2)."""
    x, y = px.astype(np.float64), py.astype(np.float64)
    a = np.stack((x * x, -x, -y, -(~outer).astype(float), -outer.astype(float)), axis=1)
    rhs = -(y * y)
    keep = np.ones(x.size, bool)
    out: tuple[float, float, float] | None = None
    for _ in range(2):
        n_in = np.count_nonzero(keep & ~outer)
        n_out = np.count_nonzero(keep & outer)
        if min(n_in, n_out) < MIN_EDGE_RAYS // 2:
            return None
        ak = a[keep]
        try:
            sol = np.linalg.solve(ak.T @ ak, ak.T @ rhs[keep])
        except np.linalg.LinAlgError:
            return None
        q = float(sol[0])
        if not 0.2 < q < 5.0:
            return None
        cx, cy = float(sol[1]) / (2.0 * q), float(sol[2]) / 2.0
        r_sq = sol[3:] + q * cx * cx + cy * cy
        if np.any(r_sq <= 0):
            return None
        rho = np.sqrt(q * (x - cx) ** 2 + (y - cy) ** 2)
        keep = np.abs(rho - np.sqrt(r_sq)[outer.astype(np.int64)]) <= EDGE_OUTLIER_PX
        out = (cx, cy, q)
    return out


# -- overlay -----------------------------------------------------------------------------------
ROI_COLOUR_BGR = (255, 255, 255)  # the white box of seed 000, Fig. 4c
TIP_COLOUR_BGR = (0, 0, 255)  # ... and its red circle
SEARCH_COLOUR_BGR = (160, 160, 160)
REFUSED_COLOUR_BGR = (0, 200, 255)


def overlay(image: npt.NDArray[np.generic], det: TipDetection | None) -> npt.NDArray[np.uint8]:
    """A BGR copy of the frame with the region of interest (white box), the search window
    while tracking (grey box), the tip (red circle and centre cross) when found, and the
    outcome with its confidence."""
    grey = as_grey(image)
    out = np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    if det is None:
        return out
    x, y, w, h = det.roi_px
    cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), ROI_COLOUR_BGR, 1)
    if det.search_px != det.roi_px:
        sx, sy, sw, sh = det.search_px
        cv2.rectangle(out, (sx, sy), (sx + sw - 1, sy + sh - 1), SEARCH_COLOUR_BGR, 1)
    if det.found and det.x_px is not None and det.y_px is not None:
        shift = 4
        one = 1 << shift
        centre = (round(det.x_px * one), round(det.y_px * one))
        ry = ((det.radius_px or 5.0) / RING_MID_RADII + 4.0) * one
        axes = (round(ry * (det.elongation or 1.0)), round(ry))
        cv2.ellipse(out, centre, axes, 0.0, 0.0, 360.0, TIP_COLOUR_BGR, 2, cv2.LINE_AA, shift)
        cv2.drawMarker(
            out, (round(det.x_px), round(det.y_px)), TIP_COLOUR_BGR, cv2.MARKER_CROSS, 6, 1
        )
    colour = TIP_COLOUR_BGR if det.found else REFUSED_COLOUR_BGR
    label = f"{det.outcome.value} {det.confidence:.2f}"
    org = (x + 4, y + h - 6)
    cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return out
