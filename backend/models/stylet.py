"""Tendon-actuated deflectable stylet, seed 003 (IEEE/ASME TMECH 2022), eqs 1-18.

Frames and units: the base frame sits where the stylet leaves its guide, z along the stylet; the
cutouts bend it toward -y of the frame rotated by ``beta`` about z (seed 003, Fig. 3 and 7).
Lengths in mm, angles in rad, forces in N, moduli in N/mm^2 inside (GPa in the design record).

Forward kinematics (eqs 1-8): T = Tz,a(beta) T(kappa, s) Tz,b Tz,p, with the deflectable region a
constant-curvature arc of length s = n h + c (n - 1) (eq. 4) and the tip direction kappa s, then a
straight run b to the tip and the insertion p along it (eq. 8: the stylet travels straight).

Inverse kinematics (eqs 9-11), derived again from eq. 1 because two printed forms are off:
beta = atan2(x_d, -y_d) (eq. 9); with Y = y_d cos(beta) - x_d sin(beta) (<= 0) and Z = z_d - a,

    g(kappa) = cos(kappa s) (1 + kappa Y) + kappa Z sin(kappa s) - 1 = 0       (eq. 10)

(the paper prints y_d where Z belongs in the second term), solved for its non-trivial root, and

    p = [kappa Z cos(kappa s) - sin(kappa s) (1 + kappa Y)] / kappa - b      (eq. 11)

(the printed eq. 11 has the opposite sign of the bracket and of b: it gives b - (p + b)).

Mechanics: only the cutouts bend, each by theta_c = kappa s / n, with the cutout curvature of
eq. 5, kappa_c = theta_c / (h - y_bar theta_c), y_bar from seed 000 eq. 1; the tendon retracts by
eq. 6 per cutout, dl = h - 2 (1/kappa_c - r_i) sin(theta_c / 2). The tendon force follows from the
strain energy of bending (eqs 13-14, 17): F_T = dU/dtheta / (eta^(2n) L), and the tendon's
elongation c_T F_T = L_T F_T / (A_T E_T) adds to the retraction (eqs 12, 18).

Assumptions where the paper is open, each stated once here:
- eta (eq. 17, "a lumped term") is capstan friction at the two edges of each non-cutout region,
  eta = exp(-mu gamma) with gamma = theta_c / 2 the edge's deformation angle; mu defaults to 0.1.
- The moment arm L is the tendon's distance from the cutout's neutral axis: the tendon lies
  against the lumen wall on the cut side, L = y_bar + r_i - d_t / 2.
- The tendon's own elongation energy (U_T,elong in eq. 14) is not put inside dU/dtheta: the force
  it would feed back on satisfies c F F' = eta L F - U_b'(theta), which for these numbers has no
  real solution (for linear U_b' = k theta its discriminant eta^2 L^2 - 4 c_T k is negative). The
  elongation is accounted for where it acts, in the retraction (eq. 18).
- dU/dtheta is taken by a backward finite difference, as the paper does.
- The bend is limited by whichever plateau stress (section II-B) is reached first: the tendon's
  upper plateau; a cutout's back wall at the tube's upper plateau or its cut face at the lower,
  compressive one (without a lower plateau the tube is taken as strong in compression as in
  tension); the catheter's outer fibre at its weaker plateau, when its plateaus are given.
With these, the model needs 24.7 N for the paper's 14.05 deg (measured 23.75 N; at 23.75 N it
predicts 13.5 deg, the paper's model 14.43 deg), and a total retraction of 4.70 mm at the measured
23.75 N (measured 4.67 mm; the kinematic term alone, the "previous model", gives 0.21 mm against
the paper's 0.22 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt
from scipy import optimize

from backend.models import flexure
from backend.models.section import cut_tube_section

GPA = 1e3  # N/mm^2


def _sinc(x: float) -> float:
    """sin(x) / x, 1 at 0; exact to rounding however small x is (sin x rounds to x below 1e-8)."""
    return math.sin(x) / x if x != 0.0 else 1.0


def arc_offsets_mm(kappa_per_mm: float, arc_length_mm: float) -> tuple[float, float]:
    """The end of a constant-curvature arc in its own frame, eq. 3's translation:
    ((cos(ks) - 1) / k, sin(ks) / k), written as (-k s^2/2 sinc^2(ks/2), s sinc(ks)), the same
    numbers without the cancellation of cos(ks) - 1 near straight nor the rounding of a tiny k s,
    and well defined at k = 0."""
    k, s = kappa_per_mm, arc_length_mm
    half = k * s / 2.0
    return -k * s * s / 2.0 * _sinc(half) ** 2, s * _sinc(2.0 * half)


class UnreachableTargetError(ValueError):
    """The stylet cannot reach the target; the message says why."""


@dataclass(frozen=True, slots=True)
class StyletJoints:
    beta_rad: float  # rotation about the stylet's axis
    kappa_per_mm: float  # curvature of the deflectable region
    insertion_mm: float  # p: straight insertion past the tip's starting point

    @property
    def beta_deg(self) -> float:
        return math.degrees(self.beta_rad)


@dataclass(frozen=True)
class StyletDesign:
    tube_outer_radius_mm: float
    tube_inner_radius_mm: float
    tube_youngs_modulus_gpa: float
    tube_plateau_stress_mpa: float
    cutout_count: int
    cutout_length_mm: float  # h
    cutout_spacing_mm: float  # c
    cutout_depth_mm: float
    tendon_diameter_mm: float
    tendon_length_mm: float  # L_T, solder joint to the handle
    tendon_youngs_modulus_gpa: float
    tendon_plateau_stress_mpa: float
    catheter_inner_diameter_mm: float
    catheter_outer_diameter_mm: float
    catheter_youngs_modulus_gpa: float
    base_to_cutouts_mm: float  # a
    cutouts_to_tip_mm: float  # b
    friction_coefficient: float = 0.1
    # compressive plateau (negative); None: as strong in compression as in tension
    tube_lower_plateau_stress_mpa: float | None = None
    # the catheter's plateaus (tension, compression); None: the catheter never limits the bend
    catheter_plateau_stress_mpa: float | None = None
    catheter_lower_plateau_stress_mpa: float | None = None

    def __post_init__(self) -> None:
        flexure.neutral_axis_mm(
            self.tube_outer_radius_mm, self.tube_inner_radius_mm, self.cutout_depth_mm
        )
        if self.cutout_count < 1 or self.cutout_length_mm <= 0 or self.cutout_spacing_mm < 0:
            raise ValueError("a stylet needs at least one cutout of positive length")
        if self.tendon_diameter_mm >= 2 * self.tube_inner_radius_mm:
            raise ValueError(
                f"a {self.tendon_diameter_mm} mm tendon does not fit the "
                f"{2 * self.tube_inner_radius_mm} mm lumen"
            )
        if self.catheter_inner_diameter_mm < 2 * self.tube_outer_radius_mm:
            raise ValueError("the stylet does not fit inside its catheter")
        if self.base_to_cutouts_mm < 0 or self.cutouts_to_tip_mm < 0:
            raise ValueError("distances a and b must be non-negative")
        for name in ("tube_lower_plateau_stress_mpa", "catheter_lower_plateau_stress_mpa"):
            value = getattr(self, name)
            if value is not None and not value < 0:
                raise ValueError(f"{name} is a compressive stress: negative, got {value} MPa")
        upper = self.catheter_plateau_stress_mpa
        if upper is not None and not upper > 0:
            raise ValueError(f"catheter_plateau_stress_mpa must be positive, got {upper} MPa")

    # -- geometry --------------------------------------------------------------------------
    @property
    def arc_length_mm(self) -> float:
        """s = n h + c (n - 1), seed 003 eq. 4."""
        n = self.cutout_count
        return n * self.cutout_length_mm + self.cutout_spacing_mm * (n - 1)

    @cached_property
    def neutral_axis_mm(self) -> float:
        """y_bar of a cutout (seed 000 eq. 1, the neutral axis the stylet paper's eq. 5 uses)."""
        return flexure.neutral_axis_mm(
            self.tube_outer_radius_mm, self.tube_inner_radius_mm, self.cutout_depth_mm
        )

    @cached_property
    def _cutout_section_mm4(self) -> float:
        return cut_tube_section(
            self.tube_outer_radius_mm, self.tube_inner_radius_mm, self.cutout_depth_mm
        ).second_moment_mm4

    @property
    def tendon_area_mm2(self) -> float:
        return math.pi * self.tendon_diameter_mm**2 / 4.0

    @property
    def tendon_compliance_mm_per_n(self) -> float:
        """c_T = L_T / (A_T E_T), from eqs 12 and 18."""
        return self.tendon_length_mm / (self.tendon_area_mm2 * self.tendon_youngs_modulus_gpa * GPA)

    @property
    def moment_arm_mm(self) -> float:
        return self.neutral_axis_mm + self.tube_inner_radius_mm - self.tendon_diameter_mm / 2.0

    @property
    def tendon_force_limit_n(self) -> float:
        return self.tendon_plateau_stress_mpa * self.tendon_area_mm2

    # -- kinematics, eqs 1-11 -----------------------------------------------------------------
    def transform(self, joints: StyletJoints) -> npt.NDArray[np.float64]:
        """T = Tz,a T(kappa, s) Tz,b Tz,p (eqs 1-3, 7, 8), 4 x 4 homogeneous, mm."""
        b, k, s = joints.beta_rad, joints.kappa_per_mm, self.arc_length_mm
        t_a = np.eye(4)
        t_a[:2, :2] = [[math.cos(b), -math.sin(b)], [math.sin(b), math.cos(b)]]
        t_a[2, 3] = self.base_to_cutouts_mm  # eq. 2
        ks = k * s
        t_arc = np.eye(4)
        t_arc[1:3, 1:3] = [[math.cos(ks), -math.sin(ks)], [math.sin(ks), math.cos(ks)]]
        t_arc[1, 3], t_arc[2, 3] = arc_offsets_mm(k, s)  # eq. 3
        t_b = np.eye(4)
        t_b[2, 3] = self.cutouts_to_tip_mm  # eq. 7
        t_p = np.eye(4)
        t_p[2, 3] = joints.insertion_mm  # eq. 8
        out: npt.NDArray[np.float64] = t_a @ t_arc @ t_b @ t_p
        return out

    def tip_mm(self, joints: StyletJoints) -> npt.NDArray[np.float64]:
        return self.transform(joints)[:3, 3]

    @property
    def max_kappa_per_mm(self) -> float:
        return self.max_bend_rad / self.arc_length_mm

    def inverse(self, target_mm: npt.ArrayLike) -> StyletJoints:
        """beta, kappa and p that put the tip on ``target_mm`` (eqs 9-11); raises
        ``UnreachableTargetError`` with the reason when no such joints exist."""
        x, y, z = (float(v) for v in np.asarray(target_mm, dtype=float).reshape(3))
        if not all(math.isfinite(v) for v in (x, y, z)):
            raise UnreachableTargetError(f"target ({x}, {y}, {z}) mm is not a finite point")
        lateral = math.hypot(x, y)
        beta = math.atan2(x, -y) if lateral > 0 else 0.0  # eq. 9
        big_y = y * math.cos(beta) - x * math.sin(beta)  # = -lateral
        big_z = z - self.base_to_cutouts_mm
        s = self.arc_length_mm

        def g(k: float) -> float:
            # eq. 10 divided by kappa, its (cos(ks) - 1) / k in the cancellation-free form
            return arc_offsets_mm(k, s)[0] + big_y * math.cos(k * s) + big_z * math.sin(k * s)

        k_max = self.max_kappa_per_mm
        # g's rounding error: a few ulps of its terms (|(cos(ks) - 1)/k| <= s) and of the target
        g_tol = 16.0 * np.finfo(float).eps * (s + abs(big_y) + abs(big_z))
        if lateral == 0.0:
            kappa = 0.0
        else:
            grid = np.linspace(0.0, k_max, 65)
            values = [g(float(k)) for k in grid]
            crossing = next(
                (i for i in range(len(grid) - 1) if values[i] * values[i + 1] <= 0.0), None
            )
            if crossing is not None:
                kappa = float(
                    optimize.brentq(
                        g,
                        grid[crossing],
                        grid[crossing + 1],
                        xtol=1e-16,
                        rtol=4 * np.finfo(float).eps,
                    )
                )
            elif abs(values[-1]) <= g_tol:  # on the workspace's edge, within rounding
                kappa = k_max
            else:
                raise UnreachableTargetError(
                    f"target ({x:g}, {y:g}, {z:g}) mm needs more deflection than the stylet's "
                    f"{math.degrees(self.max_bend_rad):.1f} deg ({self.max_bend_limit})"
                )
        ks = kappa * s
        # eq. 11 (in its corrected form, module notes) with the bracket divided through by kappa
        p = (
            big_z * math.cos(ks)
            - big_y * math.sin(ks)
            - arc_offsets_mm(kappa, s)[1]
            - self.cutouts_to_tip_mm
        )
        if p < -1e-9:
            raise UnreachableTargetError(
                f"target ({x:g}, {y:g}, {z:g}) mm lies {-p:.2f} mm short of where the deflected "
                "tip already is: it would need a negative insertion"
            )
        return StyletJoints(beta, kappa, max(p, 0.0))

    # -- mechanics, eqs 5, 6, 12-18 ---------------------------------------------------------
    def cutout_angle_rad(self, bend_rad: float) -> float:
        """Each cutout's share of the tip deflection (only the cutouts bend)."""
        return abs(bend_rad) / self.cutout_count

    def cutout_curvature_per_mm(self, bend_rad: float) -> float:
        """kappa_c = theta_c / (h - y_bar theta_c), seed 003 eq. 5."""
        th = self.cutout_angle_rad(bend_rad)
        return th / (self.cutout_length_mm - self.neutral_axis_mm * th)

    def retraction_per_cutout_mm(self, bend_rad: float) -> float:
        """dl = h - 2 (1/kappa_c - r_i) sin(kappa_c h / (2 (1 + y_bar kappa_c))), seed 003 eq. 6."""
        if bend_rad == 0.0:
            return 0.0
        k = self.cutout_curvature_per_mm(bend_rad)
        h, y_bar = self.cutout_length_mm, self.neutral_axis_mm
        return h - 2.0 * (1.0 / k - self.tube_inner_radius_mm) * math.sin(
            k * h / (2.0 * (1.0 + y_bar * k))
        )

    def kinematic_retraction_mm(self, bend_rad: float) -> float:
        """n dl, the first term of eq. 18."""
        return self.cutout_count * self.retraction_per_cutout_mm(bend_rad)

    def bending_energy_nmm(self, bend_rad: float) -> float:
        """U = U_T,kappa + U_c,kappa + n U_s,kappa (eq. 14 without the elongation term, see the
        module notes): tendon and catheter bend with the region's mean curvature over s, each
        cutout with its own curvature over its neutral-axis length."""
        th = abs(bend_rad)
        s = self.arc_length_mm
        kappa = th / s
        i_tendon = math.pi * self.tendon_diameter_mm**4 / 64.0
        i_catheter = (
            math.pi
            * (self.catheter_outer_diameter_mm**4 - self.catheter_inner_diameter_mm**4)
            / 64.0
        )
        u_tendon = 0.5 * self.tendon_youngs_modulus_gpa * GPA * i_tendon * kappa**2 * s
        u_catheter = 0.5 * self.catheter_youngs_modulus_gpa * GPA * i_catheter * kappa**2 * s
        th_c = self.cutout_angle_rad(th)
        k_c = self.cutout_curvature_per_mm(th)
        na_length = self.cutout_length_mm - self.neutral_axis_mm * th_c
        u_cutout = (
            0.5 * self.tube_youngs_modulus_gpa * GPA * self._cutout_section_mm4 * k_c**2 * na_length
        )
        return u_tendon + u_catheter + self.cutout_count * u_cutout

    def friction_factor(self, bend_rad: float) -> float:
        """eta^(2n) with eta = exp(-mu theta_c / 2) (the assumption stated above)."""
        return math.exp(-self.friction_coefficient * self.cutout_angle_rad(bend_rad) / 2.0) ** (
            2 * self.cutout_count
        )

    def tendon_force_n(self, bend_rad: float, step_rad: float = 1e-6) -> float:
        """F_T = (dU/dtheta) / (eta^(2n) L), eq. 17, dU/dtheta by a backward difference."""
        th = abs(bend_rad)
        if th == 0.0:
            return 0.0
        h = min(step_rad, th)
        du = (self.bending_energy_nmm(th) - self.bending_energy_nmm(th - h)) / h
        return du / (self.friction_factor(th) * self.moment_arm_mm)

    def retraction_mm(self, bend_rad: float, force_n: float | None = None) -> float:
        """Total tendon retraction, eq. 18: n dl + L_T F_T / (A_T E_T), at the model's force for
        this bend unless a measured ``force_n`` is given."""
        f = self.tendon_force_n(bend_rad) if force_n is None else force_n
        if f < 0:
            raise ValueError(f"tendon force must be non-negative, got {f} N")
        return self.kinematic_retraction_mm(bend_rad) + self.tendon_compliance_mm_per_n * f

    def bend_at_force_rad(self, force_n: float) -> float:
        """The bend the model predicts for a tendon force (inverse of eq. 17)."""
        if force_n <= 0:
            return 0.0
        hi = math.radians(89.0)
        if self.tendon_force_n(hi) < force_n:
            raise ValueError(f"{force_n} N bends the stylet beyond the model's range")
        return float(
            optimize.brentq(lambda t: self.tendon_force_n(t) - force_n, 1e-9, hi, xtol=1e-12)
        )

    def _tube_limit_rad(self) -> tuple[float, str]:
        """The bend at which a cutout's wall reaches a plateau stress. The tendon pulls the cut
        shut, so the cut face is compressed (toward the lower plateau) and the back wall
        stretched (toward the upper one), each at its distance from the centroid."""
        sec = cut_tube_section(
            self.tube_outer_radius_mm, self.tube_inner_radius_mm, self.cutout_depth_mm
        )
        cut_face = (self.tube_outer_radius_mm - self.cutout_depth_mm) + sec.centroid_offset_mm
        back_wall = self.tube_outer_radius_mm - sec.centroid_offset_mm
        e = self.tube_youngs_modulus_gpa * GPA
        upper = self.tube_plateau_stress_mpa
        lower = self.tube_lower_plateau_stress_mpa
        squeeze = upper if lower is None else -lower
        k_stretch, k_squeeze = upper / (e * back_wall), squeeze / (e * cut_face)
        k_c = min(k_stretch, k_squeeze)
        th_c = k_c * self.cutout_length_mm / (1.0 + self.neutral_axis_mm * k_c)  # eq. 5 inverted
        if lower is None:
            which = f"{upper:g} MPa plateau stress"
        elif k_stretch <= k_squeeze:
            which = f"{upper:g} MPa upper plateau stress on its back"
        else:
            which = f"{lower:g} MPa lower plateau stress at the cut"
        return self.cutout_count * th_c, f"cutout wall at its {which}"

    def _catheter_limit_rad(self) -> tuple[float, str]:
        """The bend at which the catheter's outer fibre reaches its plateau stress, bending with
        the region's mean curvature (its section is symmetric: the weaker side binds)."""
        plateaus = [
            abs(v)
            for v in (self.catheter_plateau_stress_mpa, self.catheter_lower_plateau_stress_mpa)
            if v is not None
        ]
        if not plateaus:
            return math.inf, "catheter (no plateau stress given)"
        stress = min(plateaus)
        strain = stress / (self.catheter_youngs_modulus_gpa * GPA)
        kappa = strain / (self.catheter_outer_diameter_mm / 2.0)
        return kappa * self.arc_length_mm, f"catheter at its {stress:g} MPa plateau stress"

    @cached_property
    def _limits(self) -> tuple[float, str]:
        try:
            by_tendon = self.bend_at_force_rad(self.tendon_force_limit_n)
        except ValueError:  # the tendon holds more than any bend the force model covers
            by_tendon = math.inf
        tendon = (by_tendon, f"tendon at its {self.tendon_plateau_stress_mpa:g} MPa plateau stress")
        return min((tendon, self._tube_limit_rad(), self._catheter_limit_rad()), key=lambda t: t[0])

    @property
    def max_bend_rad(self) -> float:
        return self._limits[0]

    @property
    def max_bend_limit(self) -> str:
        return self._limits[1]
