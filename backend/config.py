"""Bench files and needle files: pydantic models, loading, and errors that say where.

A bench file (``configs/*.yaml``) names its devices (kind, backend, parameters), the needle
design file, the estimators, the controller and the server. Loading validates everything at once
and reports every problem with the file, the field path, the line and the reason.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from backend.models.notched_needle import NotchedNeedle
from backend.models.stylet import StyletDesign
from hardware.protocols import DeviceKind
from hardware.registry import Registry, builtin_registry

Identifier = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]*$", max_length=40)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# -- needle files ---------------------------------------------------------------------------
class TubeConfig(_Model):
    outer_radius_mm: float = Field(gt=0)
    inner_radius_mm: float = Field(gt=0)


class NotchConfig(_Model):
    count: int = Field(ge=1, le=100)
    depth_mm: float = Field(gt=0)
    height_mm: float = Field(gt=0)
    pitch_mm: float = Field(gt=0, description="centre-to-centre spacing along the tube")


class TendonConfig(_Model):
    diameter_mm: float = Field(gt=0)
    strands: int = Field(1, ge=1, le=4)
    length_mm: float = Field(gt=0)
    youngs_modulus_gpa: float = Field(gt=0)
    plateau_stress_mpa: float = Field(gt=0)


class NotchedNeedleConfig(_Model):
    kind: Literal["notched"]
    name: str
    source: str = ""
    tube: TubeConfig
    notches: NotchConfig
    tip_length_mm: float = Field(ge=0)
    length_mm: float = Field(gt=0)
    tendon: TendonConfig
    force_coefficient_n_per_deg: float = Field(0.2743, gt=0, description="seed 000, eq. 11")

    def design(self) -> NotchedNeedle:
        return NotchedNeedle(
            outer_radius_mm=self.tube.outer_radius_mm,
            inner_radius_mm=self.tube.inner_radius_mm,
            notch_depth_mm=self.notches.depth_mm,
            notch_height_mm=self.notches.height_mm,
            notch_count=self.notches.count,
            notch_pitch_mm=self.notches.pitch_mm,
            tip_length_mm=self.tip_length_mm,
            length_mm=self.length_mm,
            tendon_diameter_mm=self.tendon.diameter_mm,
            tendon_strands=self.tendon.strands,
            tendon_length_mm=self.tendon.length_mm,
            tendon_youngs_modulus_gpa=self.tendon.youngs_modulus_gpa,
            tendon_plateau_stress_mpa=self.tendon.plateau_stress_mpa,
            force_coefficient_n_per_deg=self.force_coefficient_n_per_deg,
        )

    @model_validator(mode="after")
    def _geometry(self) -> NotchedNeedleConfig:
        self.design()  # the model's own checks: notch inside the tube, notches not overlapping
        return self


class StyletTubeConfig(_Model):
    outer_radius_mm: float = Field(gt=0)
    inner_radius_mm: float = Field(gt=0)
    youngs_modulus_gpa: float = Field(gt=0)
    plateau_stress_mpa: float = Field(gt=0)
    lower_plateau_stress_mpa: float | None = Field(
        None, lt=0, description="compressive plateau; unset: as strong as in tension"
    )


class CutoutConfig(_Model):
    count: int = Field(ge=1, le=50)
    length_mm: float = Field(gt=0, description="h, along the stylet")
    spacing_mm: float = Field(ge=0, description="c, wall left between cutouts")
    depth_mm: float = Field(gt=0)


class StyletTendonConfig(_Model):
    diameter_mm: float = Field(gt=0)
    length_mm: float = Field(gt=0, description="solder joint to the handle")
    youngs_modulus_gpa: float = Field(gt=0)
    plateau_stress_mpa: float = Field(gt=0)


class CatheterConfig(_Model):
    inner_diameter_mm: float = Field(gt=0)
    outer_diameter_mm: float = Field(gt=0)
    youngs_modulus_gpa: float = Field(gt=0)
    plateau_stress_mpa: float | None = Field(None, gt=0, description="unset: never limits")
    lower_plateau_stress_mpa: float | None = Field(None, lt=0, description="compressive")


class StyletConfig(_Model):
    """Deflectable stylet of seed 003."""

    kind: Literal["stylet"]
    name: str
    source: str = ""
    tube: StyletTubeConfig
    cutouts: CutoutConfig
    tendon: StyletTendonConfig
    catheter: CatheterConfig
    base_to_cutouts_mm: float = Field(ge=0, description="a of eq. 2")
    cutouts_to_tip_mm: float = Field(ge=0, description="b of eq. 7")
    friction_coefficient: float = Field(0.1, ge=0, le=1, description="mu in eta = exp(-mu gamma)")

    def design(self) -> StyletDesign:
        return StyletDesign(
            tube_outer_radius_mm=self.tube.outer_radius_mm,
            tube_inner_radius_mm=self.tube.inner_radius_mm,
            tube_youngs_modulus_gpa=self.tube.youngs_modulus_gpa,
            tube_plateau_stress_mpa=self.tube.plateau_stress_mpa,
            cutout_count=self.cutouts.count,
            cutout_length_mm=self.cutouts.length_mm,
            cutout_spacing_mm=self.cutouts.spacing_mm,
            cutout_depth_mm=self.cutouts.depth_mm,
            tendon_diameter_mm=self.tendon.diameter_mm,
            tendon_length_mm=self.tendon.length_mm,
            tendon_youngs_modulus_gpa=self.tendon.youngs_modulus_gpa,
            tendon_plateau_stress_mpa=self.tendon.plateau_stress_mpa,
            catheter_inner_diameter_mm=self.catheter.inner_diameter_mm,
            catheter_outer_diameter_mm=self.catheter.outer_diameter_mm,
            catheter_youngs_modulus_gpa=self.catheter.youngs_modulus_gpa,
            base_to_cutouts_mm=self.base_to_cutouts_mm,
            cutouts_to_tip_mm=self.cutouts_to_tip_mm,
            friction_coefficient=self.friction_coefficient,
            tube_lower_plateau_stress_mpa=self.tube.lower_plateau_stress_mpa,
            catheter_plateau_stress_mpa=self.catheter.plateau_stress_mpa,
            catheter_lower_plateau_stress_mpa=self.catheter.lower_plateau_stress_mpa,
        )

    @model_validator(mode="after")
    def _geometry(self) -> StyletConfig:
        self.design()
        return self


class FbgActiveAreaConfig(_Model):
    distance_from_tip_mm: float = Field(gt=0)
    weight: float = Field(
        gt=0, le=1, description="reliability weight; the needle's weights sum to 1"
    )
    calibration_per_m_per_nm: tuple[tuple[float, ...], tuple[float, ...]] = Field(
        description="2 x channels: temperature-compensated shifts (nm) to (k_xz, k_yz) in 1/m (eq. 3)"
    )


class FbgNeedleConfig(_Model):
    """FBG-sensorised needle of seed 001: geometry, gratings, calibration."""

    kind: Literal["fbg"]
    name: str
    source: str = ""
    serial_number: str = ""
    length_mm: float = Field(gt=0)
    diameter_mm: float = Field(gt=0)
    youngs_modulus_gpa: float = Field(gt=0)
    poisson_ratio: float = Field(gt=0, lt=0.5)
    channels: int = Field(ge=3, le=16)
    active_areas: tuple[FbgActiveAreaConfig, ...] = Field(min_length=1)
    reference_wavelengths_nm: tuple[tuple[float, ...], ...] | None = Field(
        None, description="channels x areas, the unstrained peaks (measure them per session)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> FbgNeedleConfig:
        for a in self.active_areas:
            if any(len(row) != self.channels for row in a.calibration_per_m_per_nm):
                raise ValueError(
                    f"calibration of the area at {a.distance_from_tip_mm} mm is not 2 x {self.channels}"
                )
            if a.distance_from_tip_mm >= self.length_mm:
                raise ValueError(
                    f"active area at {a.distance_from_tip_mm} mm is beyond the needle's length"
                )
        total = sum(a.weight for a in self.active_areas)
        if abs(total - 1.0) > 0.005:  # the paper's own weights sum to 0.999 after rounding
            raise ValueError(f"reliability weights must sum to 1, they sum to {total:.6f}")
        ref = self.reference_wavelengths_nm
        if ref is not None and (
            len(ref) != self.channels or any(len(r) != len(self.active_areas) for r in ref)
        ):
            raise ValueError(
                f"reference wavelengths must be {self.channels} x {len(self.active_areas)}"
            )
        return self

    @property
    def calibration(self) -> np.ndarray:
        """(areas, 2, channels)."""
        return np.array([a.calibration_per_m_per_nm for a in self.active_areas], dtype=float)

    @property
    def reference(self) -> np.ndarray | None:
        return (
            None
            if self.reference_wavelengths_nm is None
            else np.array(self.reference_wavelengths_nm, dtype=float)
        )

    @property
    def distances_from_tip_mm(self) -> tuple[float, ...]:
        return tuple(a.distance_from_tip_mm for a in self.active_areas)

    @property
    def weights(self) -> tuple[float, ...]:
        """Normalised to sum to exactly 1."""
        total = sum(a.weight for a in self.active_areas)
        return tuple(a.weight / total for a in self.active_areas)


NeedleConfig = Annotated[
    NotchedNeedleConfig | StyletConfig | FbgNeedleConfig, Field(discriminator="kind")
]
_NEEDLE_ADAPTER: TypeAdapter[NotchedNeedleConfig | StyletConfig | FbgNeedleConfig] = TypeAdapter(
    NeedleConfig
)


# -- the twin -------------------------------------------------------------------------------
class MotorPlantConfig(_Model):
    """Maxon RE 8 (8 mm, precious-metal brushes, 0.5 W, 6 V winding), GP 8 S spindle drive
    (M3 x 0.5 spindle, 2-stage planetary 16:1) as the twin models them. The defaults are a
    self-consistent set from maxon's catalogue figures for this motor (no-load speed
    U / k_e = 6 V / 4.5 mV s = 12,700 rpm, stall current 6 V / 17.8 ohm = 0.34 A); check them
    against the data sheet of the winding on your bench."""

    torque_constant_mnm_per_a: float = Field(4.5, gt=0)
    terminal_resistance_ohm: float = Field(17.8, gt=0)
    supply_voltage_v: float = Field(6.0, gt=0)
    rotor_inertia_gcm2: float = Field(0.04, gt=0, description="rotor plus gearhead input stage")
    no_load_current_ma: float = Field(18.0, ge=0)
    gear_ratio: float = Field(16.0, gt=0)
    gear_efficiency: float = Field(0.81, gt=0, le=1)
    lead_mm: float = Field(0.5, gt=0, description="M3 x 0.5 spindle")
    screw_mean_diameter_mm: float = Field(2.675, gt=0, description="M3 pitch diameter")
    screw_friction: float = Field(
        0.25, ge=0, description="steel on dry steel, seed 000 section 2.2"
    )
    thread_half_angle_deg: float = Field(30.0, ge=0, lt=60, description="ISO metric: 30")
    hard_stops_mm: tuple[float, float] | None = Field(
        None, description="ends of the nut's travel (mm from home); None: unlimited"
    )

    @model_validator(mode="after")
    def _stops(self) -> MotorPlantConfig:
        if self.hard_stops_mm is not None and not self.hard_stops_mm[0] < 0 < self.hard_stops_mm[1]:
            raise ValueError(f"hard_stops_mm {self.hard_stops_mm} must bracket home (0 mm)")
        return self


class FlexureDynamicsConfig(_Model):
    """Second-order bending of the flexure about its eq. 11 stiffness."""

    natural_frequency_hz: float = Field(gt=0)
    damping_ratio: float = Field(gt=0)


MEDIUM_DYNAMICS = {
    # a bare nitinol tip in air rings; water adds mass and drag and damps it
    "air": FlexureDynamicsConfig(natural_frequency_hz=6.0, damping_ratio=0.25),
    "water": FlexureDynamicsConfig(natural_frequency_hz=4.0, damping_ratio=0.7),
}


class MismatchConfig(_Model):
    """How the twin's true needle differs from the nominal design the controller assumes."""

    stiffness_scale: float = Field(1.0, gt=0, description="true eq. 11 slope / nominal")
    compliance_scale: float = Field(1.0, gt=0, description="true tendon compliance / nominal")


class FbgNeedleTruthConfig(_Model):
    """The FBG needle of the simulated world: inserted into tissue, its true shape the Lie-group
    model's with these parameters (seed 001). kappa_c breathes slowly so the live shape moves."""

    insertion_depth_mm: float = Field(125.0, gt=0)
    model: Literal["single", "double", "s"] = "single"
    s_star_mm: float | None = Field(None, description="layer boundary (double) or turn depth (s)")
    kappa_c_per_mm: tuple[float, ...] = (0.002,)
    omega_init_per_mm: tuple[float, float] = (0.0015, 0.0002)
    poisson_ratio: float = Field(0.33, gt=0, lt=0.5)
    modulation: float = Field(0.3, ge=0, lt=1, description="relative swing of kappa_c")
    modulation_period_s: float = Field(20.0, gt=0)

    @model_validator(mode="after")
    def _shape(self) -> FbgNeedleTruthConfig:
        need = {"single": 1, "double": 2, "s": 1}[self.model]
        if len(self.kappa_c_per_mm) != need:
            raise ValueError(f"the {self.model} model takes {need} kappa_c value(s)")
        if self.model != "single" and (
            self.s_star_mm is None or not 0 < self.s_star_mm < self.insertion_depth_mm
        ):
            raise ValueError(f"the {self.model} model needs s_star_mm inside the insertion depth")
        return self


class DriveTrainConfig(_Model):
    """A motor driving an insertion stage (linear, through a lead screw) or the needle's spin
    (rotary, through a gearhead). The motor is the twin's RE 8 unless ``motor`` says otherwise."""

    gear_ratio: float = Field(gt=0)
    lead_mm: float | None = Field(None, gt=0, description="linear stage: mm per output turn")
    motor: MotorPlantConfig = MotorPlantConfig()


class SteeringConfig(_Model):
    """Insertion and spin axes that move the needle in the medium like a bevel-tip needle
    (seed 002's bicycle model): the tip advances along its own z and turns about its x at
    kappa = tan(phi)/l1, and spinning the shaft turns the bevel."""

    insertion_actuator: Identifier = "insertion"
    spin_actuator: Identifier = "spin"
    insertion: DriveTrainConfig = DriveTrainConfig(gear_ratio=16.0, lead_mm=2.0)
    spin: DriveTrainConfig = DriveTrainConfig(gear_ratio=64.0)
    phi_deg: float = Field(9.96, gt=0, lt=90, description="seed 002's fit")
    l1_mm: float = Field(39.6, gt=0)
    l2_mm: float = Field(20.3, ge=0)
    entry_mm: float = Field(0.0, ge=0, description="insertion at which the tip meets the medium")


class TwinConfig(_Model):
    seed: int = 0
    medium: Literal["air", "water"] = "air"
    substep_s: float = Field(
        0.0004, gt=0, le=0.002, description="physics step (drive loop 2.5 kHz)"
    )
    dynamics: FlexureDynamicsConfig | None = None
    mismatch: MismatchConfig = MismatchConfig()
    motor: MotorPlantConfig = MotorPlantConfig()
    actuators: tuple[Identifier, Identifier] = Field(
        ("tendon_pos", "tendon_neg"),
        description="actuator pulling toward +theta, and the one pulling toward -theta",
    )
    temperature_c: float = 22.0
    temperature_drift_c: float = Field(0.3, ge=0, description="amplitude of a slow drift")
    fbg_needle: FbgNeedleTruthConfig | None = None
    steering: SteeringConfig | None = None

    @property
    def flexure_dynamics(self) -> FlexureDynamicsConfig:
        return self.dynamics or MEDIUM_DYNAMICS[self.medium]


# -- devices, estimators, controller, server -------------------------------------------------
class EmulatorConfig(_Model):
    """A protocol-level emulator the core starts for this device before the driver connects;
    what it returns (host, ports, bus channel) overrides the driver's parameters."""

    backend: str
    params: dict[str, Any] = Field(default_factory=dict)


class DeviceConfig(_Model):
    name: Identifier
    kind: DeviceKind
    backend: str
    params: dict[str, Any] = Field(default_factory=dict)
    emulator: EmulatorConfig | None = None


class EmBendAngleConfig(_Model):
    """Bend angle as the distal EM sensor's rotation relative to the proximal one (seed 000,
    section 2.3)."""

    name: Identifier
    kind: Literal["em_bend_angle"]
    device: Identifier
    distal: str = "distal"
    proximal: str = "proximal"


class FbgShapeEstimatorConfig(_Model):
    """Live needle shape from an FBG interrogator (seed 001)."""

    name: Identifier
    kind: Literal["fbg_shape"]
    device: Identifier
    needle: str = Field(description="FBG needle file (kind: fbg), relative to the bench file")
    model: Literal["single", "double", "s"] = "single"
    insertion_depth_mm: float = Field(gt=0)
    s_star_mm: float | None = Field(
        None, gt=0, description="layer boundary (double) or turn depth (s)"
    )
    max_pending: int = Field(
        50, ge=1, le=10000, description="samples waiting for the solver before skipping"
    )
    max_solve_rate_hz: float | None = Field(
        None,
        gt=0,
        description="solve at most this often (samples in between are skipped and "
        "counted); None solves every sample the solver can take",
    )
    curvature_noise_per_m: float | None = Field(
        None,
        gt=0,
        le=100,
        description="the interrogator's i.i.d. curvature noise, 1/m: areas weighed by inverse "
        "variance with their reliability (generalised eq. 11); None: reliability weights alone",
    )

    @model_validator(mode="after")
    def _boundary(self) -> FbgShapeEstimatorConfig:
        if self.model != "single" and (
            self.s_star_mm is None or self.s_star_mm >= self.insertion_depth_mm
        ):
            raise ValueError(f"the {self.model} model needs s_star_mm inside the insertion depth")
        return self


class UltrasoundDetectorConfig(_Model):
    """The needle-tip detector's tuning (``backend.estimation.us_tip``); defaults suit a 1 mm
    needle radius at about 0.1 mm per pixel."""

    roi_px: tuple[int, int, int, int] | None = Field(
        None,
        description="x, y, width, height of the region searched; None: the image less its overlay",
    )
    needle_radius_mm: float = Field(
        1.0, gt=0, description="outer radius of the needle's cross-section"
    )
    min_confidence: float = Field(
        0.5, gt=0, le=1, description="below this a detection is not found"
    )
    degraded_below: float = Field(
        0.75,
        gt=0,
        le=1,
        description="a detection less confident than this gives a DEGRADED estimate",
    )
    gate_mm: float = Field(
        4.0, gt=0, description="a candidate farther than this from the previous tip is rejected"
    )
    lost_after_frames: int = Field(
        15, ge=1, description="consecutive misses after which gating restarts from the whole ROI"
    )


class UltrasoundAngleConfig(_Model):
    """Bend angle from the needle's cross-section in transverse ultrasound frames (seed 000,
    section 2.2, Fig. 4): the tip's offset in the image plane, through the needle model."""

    name: Identifier
    kind: Literal["ultrasound_angle"]
    device: Identifier
    plane_z_mm: float = Field(
        gt=0,
        description="where the image plane cuts the straight needle, from its base along the shaft",
    )
    straight_px: tuple[float, float] = Field(
        description="pixel (column, row) of the straight needle's centre in the image"
    )
    mm_per_px: float | None = Field(
        None,
        gt=0,
        description="image scale; None: from calibration_image, else the scanner's depth scale",
    )
    depth_tick_mm: float = Field(
        5.0, gt=0, description="spacing of the depth scale's ticks on the scanner's screen"
    )
    column_sign: Literal[1, -1] = Field(
        1, description="+1 if image columns increase toward the bench's +x (positive bend)"
    )
    calibration_image: str | None = Field(
        None,
        description="image scale from a wire phantom's image instead: a line of point targets "
        "target_spacing_mm apart (a file relative to the bench file)",
    )
    target_spacing_mm: float | None = Field(
        None, gt=0, description="spacing of the calibration image's targets"
    )
    detector: UltrasoundDetectorConfig = Field(default_factory=UltrasoundDetectorConfig)

    @field_validator("calibration_image")
    @classmethod
    def _image_path(cls, value: str | None, info: ValidationInfo) -> str | None:
        """Relative to the bench file when loading one (``load_bench`` passes its directory
        as ``bench_dir``), so the path stays right wherever the bench runs from."""
        if value is None:
            return None
        base = (info.context or {}).get("bench_dir")
        path = Path(value).expanduser()
        if base is not None and not path.is_absolute():
            path = Path(base) / path
        if not path.is_file():
            raise ValueError(f"calibration image {value!r} not found (looked for {path})")
        return str(path.resolve()) if base is not None else value

    @model_validator(mode="after")
    def _one_scale(self) -> UltrasoundAngleConfig:
        if (self.calibration_image is None) != (self.target_spacing_mm is None):
            raise ValueError("calibration_image and target_spacing_mm go together: give both")
        if self.calibration_image is not None and self.mm_per_px is not None:
            raise ValueError("give mm_per_px or a calibration_image, not both")
        return self


class MriBendAngleConfig(_Model):
    """Tip and bend from two MR tracking coils (seed 003, Fig. 11): the tip extrapolated along
    the line through the coils, the bend as that line's angle to the straight shaft."""

    name: Identifier
    kind: Literal["mri_bend_angle"]
    device: Identifier
    distal: str = "coil_distal"
    proximal: str = "coil_proximal"
    tip_beyond_distal_mm: float = Field(
        5.0, ge=0, description="tip's distance past the distal coil along the coils' line"
    )
    shaft_axis: tuple[float, float, float] = Field(
        (0.0, 0.0, 1.0), description="the straight needle's direction in the scanner frame"
    )
    bend_axis: tuple[float, float, float] = Field(
        (1.0, 0.0, 0.0), description="the direction a positive bend moves the tip, scanner frame"
    )

    @model_validator(mode="after")
    def _axes(self) -> MriBendAngleConfig:
        a, b = np.asarray(self.shaft_axis, float), np.asarray(self.bend_axis, float)
        na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        if not (na > 0 and nb > 0):
            raise ValueError("shaft_axis and bend_axis need a direction (not zero vectors)")
        if np.linalg.norm(np.cross(a, b)) < 1e-6 * na * nb:
            raise ValueError("bend_axis is parallel to shaft_axis: they span no bending plane")
        return self


class FusedAngleConfig(_Model):
    """A tracker's bend fused with the tendon encoders through the tendon kinematics
    (``backend.estimation.fused_angle``): the encoders' precision, the tracker's truth."""

    name: Identifier
    kind: Literal["fused_angle"]
    tracker: Identifier = Field(description="the estimator whose bend angle is fused")
    flexure_dynamics: FlexureDynamicsConfig | None = Field(
        None, description="nominal second-order bending of the flexure; None: quasi-static"
    )
    tracker_noise_deg: float = Field(1.0, gt=0, description="the tracker bend's standard deviation")
    initial_scale_std: float = Field(
        0.2, gt=0, description="how far the kinematics may be off, 1 sigma"
    )
    initial_offset_std_deg: float = Field(2.0, gt=0)
    scale_drift_per_s: float = Field(
        0.002, ge=0, description="random walk of the scale, per sqrt(s)"
    )
    offset_drift_deg_per_s: float = Field(
        0.02, ge=0, description="random walk of the offset, per sqrt(s)"
    )
    max_tracker_age_s: float = Field(
        0.1, gt=0, description="no tracker estimate this long: no fused estimate either"
    )
    history_s: float = Field(1.0, gt=0, le=10, description="encoder history kept for late samples")
    tracker_time: Literal["auto", "device", "host"] = Field(
        "auto",
        description="when a tracker sample was measured: its device time (a tracker on the bench "
        "clock), its host receive time less tracker_latency_s, or auto: the device time if it "
        "falls within the encoder history, else the host time",
    )
    tracker_latency_s: float = Field(
        0.0, ge=0, le=1.0, description="measurement to receipt, for the host time"
    )


EstimatorConfig = Annotated[
    EmBendAngleConfig
    | FbgShapeEstimatorConfig
    | UltrasoundAngleConfig
    | MriBendAngleConfig
    | FusedAngleConfig,
    Field(discriminator="kind"),
]


class PidGainsConfig(_Model):
    kp: float = Field(0.5, ge=0, description="deg of correction per deg of error")
    ki: float = Field(2.0, ge=0, description="per second")
    kd: float = Field(0.0, ge=0, description="seconds")
    derivative_filter_hz: float = Field(10.0, gt=0)
    output_limit_deg: float = Field(10.0, gt=0, description="largest correction the PID may add")


class ControllerLimitsConfig(_Model):
    bend_deg: float = Field(30.0, gt=0, le=90, description="largest |reference| accepted")
    trip_bend_deg: float = Field(35.0, gt=0, le=90, description="measured bend that trips a fault")
    stale_feedback_s: float = Field(0.1, gt=0, description="no fresh feedback this long: fault")
    tendon_speed_mm_s: float = Field(
        4.0, gt=0, description="fastest tendon motion the controller asks of the drives"
    )
    tendon_force_n: float | None = Field(
        None,
        gt=0,
        description="tendon tension that trips a fault; default: the tendon's plateau stress "
        "times its cross-section (the needle file), the force beyond which nitinol yields",
    )
    tendon_force_trip_s: float = Field(
        0.02, ge=0, description="the tension estimate must stay above the limit this long"
    )
    current_saturation_s: float = Field(
        0.25,
        gt=0,
        description="a tendon drive at its current limit this long trips a fault (a jam, a hard "
        "stop, a tendon caught): the drive caps the current, the bench stops asking",
    )

    @model_validator(mode="after")
    def _order(self) -> ControllerLimitsConfig:
        if self.trip_bend_deg < self.bend_deg:
            raise ValueError(
                f"trip_bend_deg {self.trip_bend_deg} must not be below bend_deg {self.bend_deg}"
            )
        return self


class PlantModelConfig(_Model):
    """The nominal plant the disturbance observer inverts (seed 000 eq. 12-13): from the
    controller's output ``u`` to the bend it produces, ``P_n(s) = K wn^2 / (s^2 + 2 zeta wn s +
    wn^2) e^(-s delay)``. With the position cascade ``u`` is the bend command (deg) and ``K`` is
    ~1 (the kinematic feed-forward is right up to the needle's mismatch); with current commands
    it is deg per A. ``needlebench sysid`` fits it from a chirp."""

    gain: float = Field(gt=0, allow_inf_nan=False, description="K: deg of bend per unit of u")
    natural_frequency_hz: float = Field(gt=0, le=200, allow_inf_nan=False)
    damping_ratio: float = Field(gt=0, le=10, allow_inf_nan=False)
    delay_s: float = Field(0.0, ge=0, le=1.0, description="feedback latency and drive lag")
    actuation: Literal["position", "current"] = Field(
        "position", description="the actuation structure this model was identified with"
    )
    fit_percent: float | None = Field(None, description="NRMSE fit of the identification, %")
    identified: str = Field("", description="how and when it was identified")


class ObserverConfig(_Model):
    """Disturbance observer (seed 000 eq. 13-14): ``u_d = Q (u - P_n^-1 y)``, ``u = u_c + u_d``
    with ``Q(s) = wc^2 / (s^2 + 2 wc s + wc^2)``."""

    enabled: bool = False
    cutoff_hz: float = Field(2.0, gt=0, le=50, description="Q's wc / 2 pi")
    plant: PlantModelConfig | None = Field(None, description="the nominal plant, inline")
    plant_file: str | None = Field(
        None,
        description="the nominal plant in a calibration file, relative to the bench file "
        "(what `needlebench sysid --write` writes)",
    )
    output_limit_deg: float = Field(
        5.0, gt=0, description="largest |u_d| the observer may add (in u's units)"
    )

    @model_validator(mode="after")
    def _one_plant(self) -> ObserverConfig:
        if self.plant is not None and self.plant_file is not None:
            raise ValueError("give the plant inline or as plant_file, not both")
        return self


class CurrentActuationConfig(_Model):
    """Current commands (``actuation: current``): the nominal drive train the observer's plant
    and the feed-forward come from, and the observer on the stroke (backend.control.current)."""

    drive: MotorPlantConfig = Field(
        MotorPlantConfig(), description="nominal motor, gearhead and spindle (RE 8, GP 8 S)"
    )
    cutoff_hz: float = Field(15.0, gt=0, le=100, description="Q's cut-off for the stroke observer")
    damping_ratio: float = Field(
        0.7, gt=0, le=5, description="of the nominal current-to-stroke plant the observer enforces"
    )
    max_current_a: float | None = Field(
        None, gt=0, description="largest current commanded; default: the drives' current limit"
    )
    swap_hysteresis_deg: float = Field(
        0.3, ge=0, le=5, description="the bend command crosses zero by this before tendons swap"
    )
    feedforward: Literal["linear", "screw"] = Field(
        "screw",
        description="linear: the nominal plant's static inverse, friction left to the observer "
        "(seed 000 eqs 12-14); screw: eq. 5's raising and lowering torques for the tension of "
        "eq. 11, by direction of motion (not combined with the observer)",
    )
    direction_rate_deg_s: float = Field(
        0.5,
        gt=0,
        description="how fast the bend command must grow or shrink to count as pulling in or "
        "paying out (the feed-forward blends eq. 5's raising and lowering torques over it)",
    )


class PlantFile(_Model):
    """A calibration file holding the observer's nominal plant."""

    plant: PlantModelConfig


class TendonAxesConfig(_Model):
    positive: Identifier = Field(description="motor device pulling toward +theta")
    negative: Identifier = Field(description="motor device pulling toward -theta")
    pretension_n: float = Field(0.3, ge=0, description="tension kept on the slack tendon")


class ControllerConfig(_Model):
    rate_hz: float = Field(500.0, ge=10, le=5000)
    feedback: Identifier = Field(description="estimator whose angle closes the loop")
    gains: PidGainsConfig = PidGainsConfig()
    limits: ControllerLimitsConfig = ControllerLimitsConfig()
    tendons: TendonAxesConfig
    actuation: Literal["position", "current"] = Field(
        "position",
        description="position: the outer angle loop commands tendon displacements through the "
        "kinematic feed-forward and the drives' own position loops follow (DESIGN.md); current: "
        "the loop's output is the pulling motor's current (seed 000 Fig. 7a, u -> i -> torque -> "
        "stroke), the antagonist paying out in position",
    )
    observer: ObserverConfig = ObserverConfig()
    current: CurrentActuationConfig = CurrentActuationConfig()
    telemetry_hz: float = Field(60.0, ge=1, le=200)

    on_fault: Literal["hold", "release"] = Field(
        "hold",
        description="after a fault, the healthy tendon drives hold where they are, or pay the "
        "tendons out to home (needle straight) and power off; an e-stop always powers off",
    )
    realtime_priority: int = Field(
        0, ge=0, le=99, description="SCHED_FIFO priority for the loop thread; 0 leaves it normal"
    )

    @model_validator(mode="after")
    def _observer_has_a_plant(self) -> ControllerConfig:
        obs = self.observer
        if (
            self.actuation == "position"
            and obs.enabled
            and obs.plant is None
            and obs.plant_file is None
        ):
            raise ValueError(
                "observer: the position cascade's observer needs a nominal plant: `plant` or "
                "`plant_file` (run `needlebench sysid --config FILE --write` to identify one); "
                "with current actuation the plant is the nominal drive train's"
            )
        if self.actuation == "current" and obs.enabled and self.current.feedforward == "screw":
            raise ValueError(
                "observer: with current actuation the observer works with the linear "
                "feed-forward (current.feedforward: linear); the screw feed-forward already "
                "compensates what it would estimate"
            )
        return self


class AxesConfig(_Model):
    """Motor devices with a role besides the tendons (``controller.tendons``): a steering
    insertion (seed 002) needs an insertion stage in mm and a spin axis in deg."""

    insertion: Identifier | None = Field(None, description="motor device inserting the needle, mm")
    spin: Identifier | None = Field(None, description="motor device spinning the shaft, deg")


class AuthTokenConfig(_Model):
    """One access token (``backend/api/access.py``): a name (what the audit log records, never
    the token) and a role. Give the token through an environment variable (``token_env``): a
    bench file is attached to every recorded session, so a token written in it travels along."""

    name: Identifier
    role: Literal["viewer", "operator", "admin"]
    token: SecretStr | None = Field(None, description="the token itself (prefer token_env)")
    token_env: str | None = Field(
        None,
        pattern=r"^[A-Za-z_][A-Za-z0-9_]*$",
        description="the environment variable holding the token",
    )

    @model_validator(mode="after")
    def _one_source(self) -> AuthTokenConfig:
        if (self.token is None) == (self.token_env is None):
            raise ValueError("give token_env (the variable holding the token) or token, not both")
        return self


class AuthConfig(_Model):
    """Who may use the server and how (``backend/api/access.py``). No tokens and a loopback
    bind: open, every local client is admin. Any other bind needs an operator or admin token."""

    tokens: list[AuthTokenConfig] = Field(default_factory=list)
    anonymous: Literal["none", "viewer"] = Field(
        "none", description="what a request without a token may do when tokens are configured"
    )
    lock_timeout_s: float = Field(
        3.0, gt=0, le=60, description="the control lock lapses, and motion halts, without heartbeat"
    )
    audit_log: str = Field("audit.jsonl", description="JSON lines, under data_dir")

    @model_validator(mode="after")
    def _unique_names(self) -> AuthConfig:
        names = [t.name for t in self.tokens]
        if len(set(names)) != len(names):
            raise ValueError(f"token names must differ: {names}")
        return self


class ServerConfig(_Model):
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    viser_port: int = Field(8080, ge=0, le=65535)
    data_dir: str = "data"
    auth: AuthConfig = AuthConfig()
    cors_origins: list[str] = Field(
        default_factory=list,
        description="browser origins allowed besides the console's own (http://host:port)",
    )


class BenchFile(_Model):
    name: str
    description: str = ""
    needle: str = Field(description="needle design file, relative to this bench file")
    twin: TwinConfig | None = None
    devices: list[DeviceConfig] = Field(min_length=1)
    estimators: list[EstimatorConfig] = Field(default_factory=list)
    controller: ControllerConfig
    axes: AxesConfig = AxesConfig()
    server: ServerConfig = ServerConfig()


# -- loading ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConfigIssue:
    file: str
    path: str
    message: str
    line: int | None = None

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line else self.file
        return f"{where}: {self.path or '<top level>'}: {self.message}"


class ConfigError(Exception):
    """A bench or needle file is invalid. ``issues`` lists every problem found."""

    def __init__(self, issues: Sequence[ConfigIssue]) -> None:
        self.issues = list(issues)
        super().__init__("\n".join(str(i) for i in self.issues))


@dataclass(frozen=True)
class Bench:
    """A validated bench file with its needle, ready to build."""

    path: Path
    file: BenchFile
    needle_path: Path
    needle_config: NotchedNeedleConfig
    device_params: dict[str, BaseModel]
    emulator_params: dict[str, BaseModel] = field(default_factory=dict)
    estimator_needles: dict[str, FbgNeedleConfig] = field(default_factory=dict)
    plant: PlantModelConfig | None = None  # the observer's nominal plant, from file or inline

    @property
    def needle(self) -> NotchedNeedle:
        return self.needle_config.design()

    def referenced_files(self) -> list[tuple[str, str, Path]]:
        """The files this bench is made of, as ``(role, reference, path)``: the bench file
        itself (its own name), and what it names relative to itself, as it names them (the
        needle, the observer's plant, each FBG estimator's needle). A session attaches them
        as ``role/reference``; a replay puts them back where the bench file looks."""
        base = self.path.parent
        files = [
            ("bench", self.path.name, self.path),
            ("needle", self.file.needle, self.needle_path),
        ]
        plant_file = self.file.controller.observer.plant_file
        if plant_file is not None:
            files.append(("calibration", plant_file, base / plant_file))
        for est in self.file.estimators:
            if isinstance(est, FbgShapeEstimatorConfig):
                files.append(("estimator-needle", est.needle, base / est.needle))
        return files

    def data_path(self, *parts: str) -> Path:
        """Under ``server.data_dir`` (relative to the working directory of whoever runs the
        bench: the core writes there, the web side serves from there)."""
        return Path(self.file.server.data_dir).resolve().joinpath(*parts)

    def device(self, name: str) -> DeviceConfig:
        for d in self.file.devices:
            if d.name == name:
                return d
        raise KeyError(name)


def format_loc(loc: Iterable[int | str]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def line_index(text: str) -> dict[tuple[int | str, ...], int]:
    """Map each key path of a YAML document to its 1-based line."""
    index: dict[tuple[int | str, ...], int] = {}
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return index

    def walk(node: yaml.Node, path: tuple[int | str, ...]) -> None:
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                sub = (*path, str(key.value))
                index[sub] = key.start_mark.line + 1
                walk(value, sub)
        elif isinstance(node, yaml.SequenceNode):
            for i, value in enumerate(node.value):
                sub = (*path, i)
                index[sub] = value.start_mark.line + 1
                walk(value, sub)

    if root is not None:
        walk(root, ())
    return index


def line_for(index: dict[tuple[int | str, ...], int], loc: tuple[int | str, ...]) -> int | None:
    for n in range(len(loc), 0, -1):
        if loc[:n] in index:
            return index[loc[:n]]
    return None


def _read_yaml(path: Path) -> tuple[Any, dict[tuple[int | str, ...], int]]:
    name = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([ConfigIssue(name, "", "file not found")]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([ConfigIssue(name, "", f"cannot read: {exc}")]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(
            [ConfigIssue(name, "", f"not valid YAML: {problem}", mark.line + 1 if mark else None)]
        ) from None
    if not isinstance(data, dict):
        raise ConfigError(
            [ConfigIssue(name, "", "expected a mapping of settings at the top level")]
        )
    return data, line_index(text)


def _issues_from(
    exc: ValidationError,
    file: str,
    index: dict[tuple[int | str, ...], int],
    prefix: tuple[int | str, ...] = (),
    tags: tuple[str, ...] = (),
) -> list[ConfigIssue]:
    issues = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        if loc and loc[0] in tags:  # the union's tag pydantic puts first is not a field of the file
            loc = loc[1:]
        loc = (*prefix, *loc)
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown setting (check its spelling and indentation)"
        issues.append(ConfigIssue(file, format_loc(loc), msg, line_for(index, loc)))
    return issues


def load_needle(path: Path) -> NotchedNeedleConfig | StyletConfig | FbgNeedleConfig:
    """A needle design file: ``kind: notched`` (seed 000), ``stylet`` (seed 003) or ``fbg`` (seed 001)."""
    data, index = _read_yaml(path)
    try:
        return _NEEDLE_ADAPTER.validate_python(data)
    except ValidationError as exc:
        raise ConfigError(
            _issues_from(exc, str(path), index, tags=("notched", "stylet", "fbg"))
        ) from None


def load_bench(path: str | Path, registry: Registry | None = None) -> Bench:
    """Load and validate a bench file and its needle; raise ``ConfigError`` listing every problem."""
    path = Path(path)
    registry = registry or builtin_registry()
    data, index = _read_yaml(path)
    name = str(path)
    try:
        # files the bench names are relative to it (UltrasoundAngleConfig.calibration_image)
        bench = BenchFile.model_validate(data, context={"bench_dir": path.parent})
    except ValidationError as exc:
        raise ConfigError(_issues_from(exc, name, index)) from None

    issues: list[ConfigIssue] = []

    def issue(loc: tuple[int | str, ...], message: str) -> None:
        issues.append(ConfigIssue(name, format_loc(loc), message, line_for(index, loc)))

    needle_path = (path.parent / bench.needle).resolve()
    needle: NotchedNeedleConfig | None = None
    try:
        loaded = load_needle(needle_path)
    except ConfigError as exc:
        issue(("needle",), f"needle file {bench.needle!r} is invalid")
        issues.extend(exc.issues)
    else:
        if isinstance(loaded, NotchedNeedleConfig):
            needle = loaded
        else:
            issue(
                ("needle",),
                f"{bench.needle!r} is a {loaded.kind}; the bench's bend controller "
                "drives a notched tendon needle (kind: notched)",
            )

    names: dict[str, int] = {}
    device_params: dict[str, BaseModel] = {}
    emulator_params: dict[str, BaseModel] = {}
    estimator_needles: dict[str, FbgNeedleConfig] = {}
    for i, dev in enumerate(bench.devices):
        if dev.name in names:
            issue(
                ("devices", i, "name"),
                f"duplicate device name {dev.name!r} (also devices[{names[dev.name]}])",
            )
        names.setdefault(dev.name, i)
        if dev.backend not in registry:
            issue(
                ("devices", i, "backend"),
                f"unknown backend {dev.backend!r}; known for {dev.kind.value}: "
                f"{', '.join(registry.names(dev.kind)) or 'none'}",
            )
            continue
        spec = registry.get(dev.backend)
        if spec.kind != dev.kind:
            issue(
                ("devices", i, "backend"),
                f"backend {dev.backend!r} drives a {spec.kind.value}, not a {dev.kind.value}",
            )
            continue
        if spec.needs_world and bench.twin is None:
            issue(
                ("devices", i, "backend"),
                f"backend {dev.backend!r} is simulated and needs a 'twin' section in the bench file",
            )
        try:
            device_params[dev.name] = spec.params_model.model_validate(dev.params)
        except ValidationError as exc:
            issues.extend(_issues_from(exc, name, index, ("devices", i, "params")))
        if dev.emulator is not None:
            if dev.emulator.backend not in registry.emulator_names():
                issue(
                    ("devices", i, "emulator", "backend"),
                    f"unknown emulator {dev.emulator.backend!r} (known: "
                    f"{', '.join(registry.emulator_names()) or 'none'})",
                )
                continue
            espec = registry.emulator(dev.emulator.backend)
            if espec.needs_world and bench.twin is None:
                issue(
                    ("devices", i, "emulator"),
                    "the emulator is fed by the twin: add a 'twin' section",
                )
            try:
                emulator_params[dev.name] = espec.params_model.model_validate(dev.emulator.params)
            except ValidationError as exc:
                issues.extend(_issues_from(exc, name, index, ("devices", i, "emulator", "params")))

    def kind_of(device: str) -> DeviceKind | None:
        return bench.devices[names[device]].kind if device in names else None

    est_names = {e.name for e in bench.estimators}
    seen: dict[str, EstimatorConfig] = {}
    for j, est in enumerate(bench.estimators):
        if est.name in seen:
            issue(("estimators", j, "name"), f"a second estimator named {est.name!r}")
        if isinstance(est, FusedAngleConfig):
            tracker = seen.get(est.tracker)
            if tracker is None:
                issue(
                    ("estimators", j, "tracker"),
                    f"no estimator named {est.tracker!r} before this one (list it first)",
                )
            elif isinstance(tracker, FbgShapeEstimatorConfig | FusedAngleConfig):
                issue(
                    ("estimators", j, "tracker"),
                    f"{est.tracker!r} is a {tracker.kind} estimator, not a tracker's bend angle",
                )
            seen[est.name] = est
            continue
        seen[est.name] = est
        want = (
            DeviceKind.POSE_TRACKER
            if isinstance(est, EmBendAngleConfig | MriBendAngleConfig)
            else DeviceKind.FRAME_SOURCE
            if isinstance(est, UltrasoundAngleConfig)
            else DeviceKind.FBG_INTERROGATOR
        )
        if kind_of(est.device) is not want:
            issue(
                ("estimators", j, "device"),
                f"{est.device!r} is not a {want.value} device of this bench",
            )
        if isinstance(est, FbgShapeEstimatorConfig):
            est_path = (path.parent / est.needle).resolve()
            try:
                est_needle = load_needle(est_path)
            except ConfigError as exc:
                issue(("estimators", j, "needle"), f"needle file {est.needle!r} is invalid")
                issues.extend(exc.issues)
                continue
            if not isinstance(est_needle, FbgNeedleConfig):
                issue(
                    ("estimators", j, "needle"),
                    f"{est.needle!r} is a {est_needle.kind} needle, not kind: fbg",
                )
            elif est_needle.reference_wavelengths_nm is None:
                issue(
                    ("estimators", j, "needle"),
                    f"{est.needle!r} has no reference wavelengths: calibrate it",
                )
            else:
                estimator_needles[est.name] = est_needle
    ctl = bench.controller
    if ctl.feedback not in est_names:
        issue(
            ("controller", "feedback"),
            f"no estimator named {ctl.feedback!r} (estimators: {', '.join(sorted(est_names)) or 'none'})",
        )
    for side in ("positive", "negative"):
        dev_name = getattr(ctl.tendons, side)
        if kind_of(dev_name) is not DeviceKind.MOTOR:
            issue(
                ("controller", "tendons", side), f"{dev_name!r} is not a motor device of this bench"
            )
    if ctl.tendons.positive == ctl.tendons.negative:
        issue(("controller", "tendons"), "the two tendons must be driven by different motors")

    def unit_of(device: str) -> str | None:
        return getattr(device_params.get(device), "unit", None)

    for side in ("positive", "negative"):
        dev_name = getattr(ctl.tendons, side)
        if unit_of(dev_name) not in (None, "mm"):
            issue(
                ("controller", "tendons", side),
                f"{dev_name!r} moves in {unit_of(dev_name)}; a tendon axis moves in mm",
            )
    roles = {"tendon": {ctl.tendons.positive, ctl.tendons.negative}}
    for role, unit in (("insertion", "mm"), ("spin", "deg")):
        dev_name = getattr(bench.axes, role)
        if dev_name is None:
            continue
        if kind_of(dev_name) is not DeviceKind.MOTOR:
            issue(("axes", role), f"{dev_name!r} is not a motor device of this bench")
        elif any(dev_name in names for names in roles.values()):
            issue(("axes", role), f"{dev_name!r} already has a role on this bench")
        elif unit_of(dev_name) not in (None, unit):
            issue(
                ("axes", role),
                f"{dev_name!r} moves in {unit_of(dev_name)}; the {role} axis moves in {unit}",
            )
        roles[role] = {dev_name}
    if needle is not None:
        design = needle.design()
        top = math.degrees(min(design.max_bend_rad, design.force_limited_bend_rad))
        if ctl.limits.trip_bend_deg > top:
            issue(
                ("controller", "limits", "trip_bend_deg"),
                f"{ctl.limits.trip_bend_deg} deg is beyond what the needle can take: {top:.1f} deg "
                f"(notches closed, or the tendon at its plateau stress)",
            )
    plant = ctl.observer.plant
    if ctl.observer.plant_file is not None:
        try:
            plant = load_plant(path.parent / ctl.observer.plant_file)
        except ConfigError as exc:
            issue(("controller", "observer", "plant_file"), "the plant file is invalid")
            issues.extend(exc.issues)
    if plant is not None and plant.actuation != ctl.actuation:
        issue(
            ("controller", "observer"),
            f"the plant was identified with {plant.actuation} actuation; this bench uses "
            f"{ctl.actuation} (identify it again with `needlebench sysid`)",
        )
    if issues:
        raise ConfigError(issues)
    assert needle is not None
    return Bench(
        path=path,
        file=bench,
        needle_path=needle_path,
        needle_config=needle,
        device_params=device_params,
        emulator_params=emulator_params,
        estimator_needles=estimator_needles,
        plant=plant,
    )


def load_plant(path: Path) -> PlantModelConfig:
    """A nominal plant file (``plant:`` mapping, as ``needlebench sysid --write`` writes it)."""
    if not path.is_file():
        raise ConfigError([ConfigIssue(str(path), "", "no such file")])
    data, index = _read_yaml(path)
    try:
        return PlantFile.model_validate(data).plant
    except ValidationError as exc:
        raise ConfigError(_issues_from(exc, str(path), index)) from None
