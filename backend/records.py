"""Records the backend publishes on the bus besides device samples: estimates and controller
steps. Like device samples they are frozen and carry a sequence number and times."""

from __future__ import annotations

from dataclasses import dataclass

from hardware.samples import Sample


@dataclass(frozen=True, slots=True, kw_only=True)
class AngleEstimate(Sample):
    """A bend angle (deg) from one feedback source; ``host_time_s`` is when the sample it came
    from was received, so its age is what the stale-feedback interlock checks."""

    source: str
    angle_deg: float


@dataclass(frozen=True, slots=True, kw_only=True)
class TipEstimate(Sample):
    """Where the tip is and which way it points, from one tracker frame (tracker frame, mm;
    the MR scanner's for MR tracking coils, seed 003 Fig. 11). ``direction`` is a unit
    vector; ``angle_deg`` the bend the same frame gave (its ``AngleEstimate``), so that the
    pose and the angle read together in a session. Published on ``estimates/<source>/tip``."""

    source: str
    tip_mm: tuple[float, float, float]
    direction: tuple[float, float, float]
    angle_deg: float
    out_of_plane_deg: float = 0.0  # the direction's angle out of the bending plane
    distal_mm: tuple[float, float, float] | None = None  # the markers it was extrapolated from
    proximal_mm: tuple[float, float, float] | None = None
    spacing_mm: float | None = None  # between them


@dataclass(frozen=True, slots=True, kw_only=True)
class PlaneTipEstimate(Sample):
    """The needle's centre in a transverse ultrasound image, one frame (seed 000, section 2.2:
    the tip in the y-z image plane): offsets (mm) from where the straight needle crosses,
    ``lateral_mm`` toward the bench's +x, ``depth_mm`` down (out of the bending plane), the
    pixel it was found at (x right, y down) and the detector's confidence; ``angle_deg`` the
    bend the same frame gave. Published on ``estimates/<source>/tip``."""

    source: str
    lateral_mm: float
    depth_mm: float
    x_px: float
    y_px: float
    confidence: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class Fault:
    """Why the controller left normal operation."""

    code: str  # stale_feedback, bend_limit, axis_fault, position_limit, device_error, estop
    message: str
    device: str | None = None
    at_s: float = 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class ControlRecord(Sample):
    state: str
    reference_deg: float | None
    measured_deg: float | None
    error_deg: float | None
    command_deg: float | None
    p: float
    i: float
    d: float
    tendon_cmd_mm: tuple[float, float] | None
    u_c_deg: float | None = None
    u_d_deg: float | None = None
    tendon_force_n: tuple[float, float] | None = None
    current_cmd_a: tuple[float, float] | None = None  # current actuation: the puller's u_c, u_d


@dataclass(frozen=True, slots=True, kw_only=True)
class ShapeEstimate(Sample):
    """The needle's shape fitted to one FBG peak set (seed 001): parameters, and for the samples
    the view draws the centre line (entry at the origin, along +z, mm) sampled every few mm and
    the active areas on it (``None`` otherwise: the parameters determine the shape)."""

    source: str
    model: str
    insertion_depth_mm: float
    omega_init_per_mm: tuple[float, ...]
    kappa_c_per_mm: tuple[float, ...]
    tip_mm: tuple[float, ...]
    tip_bend_deg: float
    points_mm: tuple[tuple[float, ...], ...] | None
    markers_mm: tuple[tuple[float, ...], ...] | None
    residual_per_m: tuple[tuple[float, ...], ...]
    solve_ms: float
    source_seq: int = -1  # the FBG peak set it was fitted to (the solver skips scans)


@dataclass(frozen=True, slots=True, kw_only=True)
class OperatorEvent(Sample):
    """A mark the operator (or a plan) puts on the session: "puncture", "target reached"..."""

    label: str
    note: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class CommandRecord(Sample):
    """A command the core was given that changes what the bench does (the controller's
    reference, gains, state; a drive's jog), as JSON, with whether it was accepted. A session
    carries them so that replay can put the controller through what the operator did."""

    name: str
    args_json: str
    ok: bool
    error: str = ""
