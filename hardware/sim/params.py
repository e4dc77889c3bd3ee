"""Parameter models of the simulated backends (light: no heavy imports here).

The trackers' latencies (``latency_s``: from the instant the twin's needle is measured to the
sample reaching the bench) are assumptions, not figures from the papers: seed 000 calls its
ultrasound and EM feedback "real time" and gives no delay for either, and seed 003 gives the
MR-tracking rate (~15 Hz) and precision (0.6 mm) but no latency. Each default is the order of
magnitude the measurement chain implies, reasoned in its model's docstring; a bench that
measures its own (a tracker's time stamps against the host's receive times, or a step of the
needle seen by the tracker and by the encoders) should set it in its bench file.
"""

from __future__ import annotations

from typing import Self

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ServoParams(_Params):
    """A drive's cascaded position/velocity loops, in motor units (rad, rad/s, A).

    Defaults suit an RE 8 with a 16:1 GP 8 S: velocity loop ~100 Hz, position loop ~15 Hz."""

    position_kp_per_s: float = Field(94.0, gt=0)
    velocity_kp_a_s_per_rad: float = Field(5.6e-4, gt=0)
    velocity_ki_a_per_rad: float = Field(0.088, ge=0)
    max_speed_rpm: float = Field(12000.0, gt=0, description="motor shaft speed limit")


class SensorMount(_Params):
    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_\-]*$")
    s_from_tip_mm: float = Field(ge=0, description="where on the needle, measured from the tip")


class SimEmParams(_Params):
    """An EM tracker's sensors on the twin's needle (seed 000, section 2.3: NDI 3D Guidance,
    Model 55 sensors), with noise and latency.

    ``latency_s`` = 8 ms is an assumption (the papers give none): a pose is solved from a
    completed measurement cycle of the transmitter's coils and then sent over USB, so when it
    reaches the host it describes the needle between half and one measurement period ago
    (5-10 ms at the 100 Hz here; 2-50 ms over the 20-255 Hz allowed), plus about a
    millisecond of transfer: 6-11 ms at 100 Hz, of which 8 ms is the middle. Seed 000's
    +/-2 deg EM bend fluctuation is noise, not delay; the latency matters for the loop's phase
    margin, not for the accuracy at rest."""

    rate_hz: float = Field(100.0, ge=20, le=255, description="3D Guidance allows 20-255 Hz")
    latency_s: float = Field(
        0.008, ge=0, le=0.5, description="measurement to the host; assumed, see the docstring"
    )
    sensors: tuple[SensorMount, ...] = (
        SensorMount(name="distal", s_from_tip_mm=1.0),
        SensorMount(name="proximal", s_from_tip_mm=40.0),
    )
    position_noise_mm: float = Field(0.3, ge=0)
    angle_noise_deg: float = Field(0.7, ge=0, description="std per sensor and axis")
    origin_mm: tuple[float, float, float] = Field(
        (0.0, 0.0, -200.0), description="needle base in the tracker frame"
    )


class SimMriParams(_Params):
    """Two MR tracking coils on the twin's needle (seed 003, section IV-C: ~15 Hz, 0.6 x 0.6 x
    0.6 mm per coil).

    ``latency_s`` = 50 ms is an assumption (seed 003 gives the rate and the precision, no
    delay): a coil's position exists only once the tracking sequence has acquired its
    projections (seed 003: 3 averages and 4 phase ditherings per projection, a frame every
    ~67 ms), and then the scanner finds the peaks and its bridge sends the result over the
    network; the measurement is time-stamped at acquisition and arrives within about one
    tracking frame, which 50 ms (three quarters of a frame) stands for."""

    rate_hz: float = Field(15.0, gt=0, le=60)
    latency_s: float = Field(
        0.05, ge=0, le=1.0, description="acquisition to the host; assumed, see the docstring"
    )
    coils: tuple[SensorMount, ...] = (
        SensorMount(name="coil_distal", s_from_tip_mm=5.0),
        SensorMount(name="coil_proximal", s_from_tip_mm=25.0),
    )
    position_noise_mm: float = Field(0.6, ge=0, description="seed 003: ~0.6 mm")


class SimUltrasoundParams(_Params):
    """The scanner's screen as the bench receives it, read from the twin.

    ``fps`` is the display the grabber samples; ``bmode_fps`` the scanner's B-mode rate: below
    ``fps`` the display repeats frames, as the real scanner does, and only the new ones reach
    the bench (the capture driver drops the repeats). The in-process backend and the emulator
    share these fields, so a bench on the simulated clock sees the emulated scanner's noise.

    ``latency_s`` = 50 ms is an assumption (seed 000, section 2.2, grabs the ECO 5's frames
    "in real time" through the Epiphan Av.io HD and gives no delay): the scanner forms and
    scan-converts a B-mode image, shows it on its video output, and the grabber captures
    that display and sends it over USB (UVC); each of the display and the capture holds a
    frame for up to a frame period, 33 ms at 30 fps, so an image reaches the host about one
    to two display frames after the echoes were received, and 50 ms is the middle of that."""

    fps: float = Field(30.0, gt=0, le=120)
    bmode_fps: float | None = Field(
        None,
        gt=0,
        le=120,
        description="the scanner's B-mode rate, at most fps; None: a new image every display frame",
    )
    probe_sway_mm: float = Field(
        0.0,
        ge=0,
        le=2.0,
        description="standard deviation of the probe's sideways sway against the needle, per "
        "B-mode frame (the bath and the probe's mount move): the needle wanders in the image "
        "while the bend does not. Seed 000 reports the ultrasound bend fluctuating by about "
        "+/-0.5 deg; 0.02 mm at the shipped plane gives that",
    )
    width_px: int = Field(640, ge=64, le=4096)
    height_px: int = Field(480, ge=64, le=4096)
    mm_per_px: float = Field(0.1, gt=0)
    plane_z_mm: float = Field(118.0, description="where the transverse image plane cuts the needle")
    needle_depth_mm: float = Field(20.0, gt=0, description="probe face to needle axis")
    latency_s: float = Field(
        0.05, ge=0, le=1.0, description="echoes to the host; assumed, see the docstring"
    )
    speckle_frames: int = Field(8, ge=1, le=64)
    # The scanner as hardware.ultrasound.render draws it (seed 000, section 2.2: an L7 linear
    # probe on a CHISON ECO 5, the needle in a water bath).
    coupling: str = Field(
        "auto",
        pattern=r"^(auto|water|phantom|none)$",
        description="what carries the sound to the needle: auto = the world's water bath, or in "
        "an air world a tissue-mimicking gel phantom around the needle; none = the probe in air, "
        "which images nothing but its own ring-down",
    )
    overlay: bool = Field(True, description="the scanner's screen around the image (text, scale)")
    field_width_mm: float = Field(40.0, gt=0, le=200, description="the linear array's aperture")
    frequency_mhz: float = Field(7.5, gt=0, le=30)
    gain_db: float = Field(0.0, ge=-40, le=40)
    tgc_db_per_cm: float | None = Field(
        None, ge=-10, le=20, description="time-gain slope; None: the medium's attenuation + 1 dB/cm"
    )
    dynamic_range_db: float = Field(60.0, ge=20, le=120, description="log compression range")
    needle_outer_radius_mm: float = Field(
        1.0, gt=0, le=5, description="FS I tube, seed 000 Table I"
    )
    needle_inner_radius_mm: float = Field(0.75, ge=0, le=5)
    slice_thickness_mm: float = Field(
        0.5, ge=0, le=5, description="elevation beam width: smears an oblique needle sideways"
    )
    tank_floor_mm: float | None = Field(
        38.0, gt=0, description="probe face to the water bath's floor; None: out of reach"
    )
    tank_walls_x_mm: tuple[float, ...] = Field(
        (-17.0,), description="bench x (mm) of the bath's walls the probe sees, in water"
    )
    reverberation_db: float | None = Field(
        -32.0, le=0, description="probe-needle multiple echo relative to the needle; None: off"
    )
    comet_tail_db: float | None = Field(
        -8.0, le=0, description="first echo of the ring-down inside the tube; None: off"
    )
    side_lobe_db: float | None = Field(
        -36.0, le=0, description="side-lobe clutter at the needle's depth; None: off"
    )
    particles_per_frame: int = Field(
        6, ge=0, le=500, description="bright specks: bubbles and dust drifting in the bath"
    )

    @model_validator(mode="after")
    def _rates(self) -> Self:
        if self.bmode_fps is not None and self.bmode_fps > self.fps:
            raise ValueError(
                f"bmode_fps {self.bmode_fps:g} exceeds the display rate fps {self.fps:g}: the "
                "grabber would miss B-mode frames"
            )
        return self


class FbgArrayParams(_Params):
    """The gratings of an FBG needle as an emulator models them (see hardware.sim.fbg_physics)."""

    channels: int = Field(3, ge=1, le=16)
    active_areas_from_tip_mm: tuple[float, ...] = (10.0, 30.0, 65.0, 100.0)
    base_wavelength_nm: float = Field(1530.0, gt=1000, lt=1700)
    wavelength_step_nm: float = Field(5.0, gt=0, description="spacing of gratings")
    fiber_radius_mm: float = Field(0.3, gt=0)
    fiber_angle_offsets_deg: tuple[float, ...] | None = Field(
        None, description="channels x areas, row by row: how far each fibre sits off 120 deg"
    )
    gains: tuple[float, ...] | None = Field(None, description="channels x areas, near 1")
    noise_pm: float = Field(0.5, ge=0, description="peak noise, standard deviation")
    body: str = Field("fbg_needle", description="which needle of the twin carries the fibres")


class SimFbgParams(FbgArrayParams):
    rate_hz: float = Field(1000.0, gt=0, le=5000)
