"""Tip and bend from two MR tracking coils (seed 003, section II-E and Fig. 11).

Seed 003 mounts two micro-coils on the stylet's distal segment, past the cutouts (section II-B,
Fig. 2), and draws the tip "linearly extrapolated from the locations determined from the
MR-Tracking provided by the MRT coils" (Fig. 11). With ``p_d``, ``p_p`` the distal and proximal
coil positions (scanner frame, mm) and ``d`` the tip's distance past the distal coil:

    u = (p_d - p_p) / |p_d - p_p|        the tip's direction
    p_tip = p_d + d u                     the extrapolated tip

The bend is the signed angle of ``u`` to the straight shaft ``a`` in the bending plane spanned
by ``a`` and the bend direction ``b`` (``b`` made orthogonal to ``a``): ``atan2(u.b, u.a)``;
the part of ``u`` out of that plane, which the tendons cannot produce, is reported beside it
(``out_of_plane_deg``) and left out of the angle. Both are exact when the coils sit on a rigid
segment distal of all bending, as in seed 003; coils that straddle the flexure measure the
chord between them, not the tip (on FS I with coils 5 and 25 mm from the tip the chord turns
by 0.11 of the bend).

Noise (seed 003, section IV-C: 0.6 x 0.6 x 0.6 mm per coil): with ``sigma`` per axis and
coil spacing ``L``, the extrapolated tip errs by ``sigma`` along the line and by
``sigma sqrt((1 + d/L)^2 + (d/L)^2)`` across it, and the bend by about ``sigma sqrt(2) / L`` rad
(``tip_error_std_mm``, ``bend_error_std_deg``).

Each usable frame gives two records: the bend as an ``AngleEstimate`` (what the controller
closes on) and the tip pose as a ``TipEstimate`` (tip, direction, the coils it came from), which
the bench publishes on ``estimates/<name>/tip`` for the console, the view and the session.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from backend.config import MriBendAngleConfig
from backend.records import AngleEstimate, TipEstimate
from hardware.samples import PoseSample, Quality, ToolPose

Vec = npt.NDArray[np.float64]

# Coils closer than this give no direction worth having: at 0.6 mm per axis the line's angle
# would err by 25 deg or more. Seed 003's coils sit in 12.7 mm grooves, 8 mm long each.
MIN_COIL_SPACING_MM = 2.0


@dataclass(frozen=True, slots=True)
class CoilLine:
    """The line through the coils and the tip on it (scanner frame, mm)."""

    tip_mm: Vec
    direction: Vec  # unit, proximal coil to distal coil
    spacing_mm: float


def extrapolate_tip(
    distal_mm: npt.ArrayLike, proximal_mm: npt.ArrayLike, beyond_mm: float
) -> CoilLine:
    """The tip ``beyond_mm`` past the distal coil along the coils' line (seed 003, Fig. 11).
    ``ValueError`` if the coils coincide or a position is not finite."""
    p_d = np.asarray(distal_mm, dtype=np.float64)
    p_p = np.asarray(proximal_mm, dtype=np.float64)
    if not (np.all(np.isfinite(p_d)) and np.all(np.isfinite(p_p))):
        raise ValueError("a coil position is not finite")
    chord = p_d - p_p
    spacing = float(np.linalg.norm(chord))
    if spacing <= np.finfo(np.float64).eps * max(1.0, float(np.linalg.norm(p_d))):
        raise ValueError("the coils coincide: their line has no direction")
    u = chord / spacing
    return CoilLine(p_d + beyond_mm * u, u, spacing)


def bending_frame(shaft_axis: npt.ArrayLike, bend_axis: npt.ArrayLike) -> tuple[Vec, Vec, Vec]:
    """Unit shaft direction ``a``, bend direction ``b`` (orthogonalised against ``a``) and the
    plane's normal ``a x b``; ``ValueError`` if the axes are zero or parallel."""
    a = np.asarray(shaft_axis, dtype=np.float64)
    b = np.asarray(bend_axis, dtype=np.float64)
    na = float(np.linalg.norm(a))
    if not math.isfinite(na) or na == 0.0:
        raise ValueError(f"shaft_axis {a.tolist()} has no direction")
    a = a / na
    b = b - float(b @ a) * a
    nb = float(np.linalg.norm(b))
    if not math.isfinite(nb) or nb < 1e-6 * max(1.0, float(np.linalg.norm(bend_axis))):
        raise ValueError(f"bend_axis {np.asarray(bend_axis).tolist()} is parallel to the shaft")
    b = b / nb
    return a, b, np.cross(a, b)


def bend_angle_rad(direction: npt.ArrayLike, shaft: Vec, bend: Vec) -> float:
    """Signed angle of ``direction`` to the shaft in the (shaft, bend) plane, positive toward
    ``bend``; ``shaft`` and ``bend`` orthonormal (``bending_frame``)."""
    u = np.asarray(direction, dtype=np.float64)
    return math.atan2(float(u @ bend), float(u @ shaft))


def out_of_plane_rad(direction: npt.ArrayLike, normal: Vec) -> float:
    """How far ``direction`` leaves the bending plane (signed, toward ``normal``)."""
    u = np.asarray(direction, dtype=np.float64)
    return math.asin(max(-1.0, min(1.0, float(u @ normal) / float(np.linalg.norm(u)))))


def tip_error_std_mm(noise_mm: float, spacing_mm: float, beyond_mm: float) -> tuple[float, float]:
    """Standard deviation of the extrapolated tip along the coils' line and across it (per
    perpendicular axis), for independent coil noise ``noise_mm`` per axis (first order)."""
    r = beyond_mm / spacing_mm
    return noise_mm, noise_mm * math.sqrt((1.0 + r) ** 2 + r**2)


def bend_error_std_deg(noise_mm: float, spacing_mm: float) -> float:
    """Standard deviation of the coils' line angle in a plane (first order)."""
    return math.degrees(noise_mm * math.sqrt(2.0) / spacing_mm)


class MriBendAngle:
    """Bend angle (and the tip) from the two coils of each MR-tracking frame."""

    def __init__(self, cfg: MriBendAngleConfig) -> None:
        self.cfg = cfg
        self.name = cfg.name
        try:
            self._shaft, self._bend, self._normal = bending_frame(cfg.shaft_axis, cfg.bend_axis)
        except ValueError as exc:
            raise ValueError(f"estimator {cfg.name!r}: {exc}") from None
        self.rejected = 0  # frames without a usable pair of coils
        self.rejected_reasons: Counter[str] = Counter()
        self.latest_tip: TipEstimate | None = None

    def start(self) -> None:
        """Nothing to start: the angle is computed on the bench's thread."""

    def close(self) -> None:
        """Nothing to release."""

    def poll(self) -> list[AngleEstimate | TipEstimate]:
        return []

    def update(self, sample: PoseSample) -> list[AngleEstimate | TipEstimate]:
        """The frame's bend (the controller's feedback) and the tip pose it came from (the
        bench publishes it on ``estimates/<name>/tip``); nothing for an unusable frame."""
        tip = self.tip(sample)
        if tip is None:
            return []
        angle = AngleEstimate(
            seq=tip.seq,
            host_time_s=tip.host_time_s,
            device_time_s=tip.device_time_s,
            quality=tip.quality,
            source=self.name,
            angle_deg=tip.angle_deg,
        )
        return [angle, tip]

    def tip(self, sample: PoseSample) -> TipEstimate | None:
        """The tip and bend of one frame, or ``None`` (counted in ``rejected``) when the frame
        has no usable pair of coils. A usable one becomes ``latest_tip``."""
        distal = sample.tool(self.cfg.distal)
        proximal = sample.tool(self.cfg.proximal)
        reason = _unusable(distal, proximal)
        if reason is not None:
            self._reject(reason)
            return None
        assert distal is not None
        assert proximal is not None
        line = extrapolate_tip(
            distal.position_mm, proximal.position_mm, self.cfg.tip_beyond_distal_mm
        )
        if line.spacing_mm < MIN_COIL_SPACING_MM:
            self._reject("coils_too_close")
            return None
        if float(line.direction @ self._shaft) <= 0.0:
            # the needles bend well under 90 deg: the coils are swapped or one is mislocalised
            self._reject("points_backward")
            return None
        quality = (
            Quality.OK
            if distal.quality is Quality.OK and proximal.quality is Quality.OK
            else Quality.DEGRADED
        )
        est = TipEstimate(
            seq=sample.seq,
            host_time_s=sample.host_time_s,
            device_time_s=sample.device_time_s,
            quality=quality,
            source=self.name,
            tip_mm=_triple(line.tip_mm),
            direction=_triple(line.direction),
            distal_mm=distal.position_mm,
            proximal_mm=proximal.position_mm,
            spacing_mm=line.spacing_mm,
            angle_deg=math.degrees(bend_angle_rad(line.direction, self._shaft, self._bend)),
            out_of_plane_deg=math.degrees(out_of_plane_rad(line.direction, self._normal)),
        )
        self.latest_tip = est
        return est

    def _reject(self, reason: str) -> None:
        self.rejected += 1
        self.rejected_reasons[reason] += 1


def _unusable(distal: ToolPose | None, proximal: ToolPose | None) -> str | None:
    if distal is None or proximal is None:
        return "coil_absent"
    if distal.quality is Quality.INVALID or proximal.quality is Quality.INVALID:
        return "coil_invalid"
    if not (np.all(np.isfinite(distal.position_mm)) and np.all(np.isfinite(proximal.position_mm))):
        return "not_finite"
    return None


def _triple(v: Vec) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
