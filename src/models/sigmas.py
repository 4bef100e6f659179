"""Default standard deviations of every term of eq. 2.21, with their reasoning.

``Sigmas`` holds the configurable values in the units people quote them in (deg, ug/sqrt(Hz),
...); ``Sigmas.for_step(T)`` turns them into the per-step SI sigmas that the whitened
residuals of ``gnssmocap.models.residuals`` take as inputs (``StepSigmas``). Each residual is
divided by its sigma, so in the cost it carries weight 1/sigma^2 and in a hard constraint the
sigma only scales g (the same sigma means the same thing in both modes).

Dynamics (eq. 2.4) from the IMU noise densities over one step of length T, assuming white
noise of density n (Xsens MTw Awinda data sheet: gyroscope 0.01 deg/s/sqrt(Hz),
accelerometer 200 ug/sqrt(Hz)):
    sigma_q = n_g sqrt(T)          (angle random walk, rad)
    sigma_v = n_a sqrt(T)          (velocity random walk, m/s)
    sigma_p = n_a T^(3/2) / sqrt(3)  (twice-integrated white noise, m)
plus a model-error floor added in quadrature. Sensor noise alone is tiny at T = 0.1 s
(5.5e-5 rad, 6.2e-4 m/s, 3.6e-5 m): the floor stands for what the white-noise model leaves
out — scale-factor and misalignment errors (~0.1 % and ~0.1 deg on an MTw: 0.02-0.04 deg of
attitude per 0.1 s step at 200 deg/s; 0.3 % of 30 m/s^2 running impacts over 0.1 s is
~0.01 m/s), vibration and discretisation residue — and it bounds the conditioning of the
problem against the metre-level GNSS terms. The floors are given per step at
``step_ref_s`` and scale like the random walks they stand in for: sqrt(T/T_ref) for q and v,
(T/T_ref)^(3/2) for p.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.models.frames import G_MAGNITUDE

_DEG = math.pi / 180.0
_UG = 1e-6 * G_MAGNITUDE  # one micro-g in m/s^2


@dataclass(frozen=True)
class StepSigmas:
    """Per-step sigmas in SI units, named after the residual inputs they feed.

    Scalars unless stated; ``position_prior_m`` and ``orientation_prior_rad`` have shape (3,)
    (east, north, up — the orientation prior's error vector is in L, see
    ``residuals.build_orientation_prior``).
    """

    T_s: float
    dyn_p_m: float  # dynamics sig_p
    dyn_v_mps: float  # dynamics sig_v
    dyn_q_rad: float  # dynamics sig_q
    gyro_bias_walk_radps: float  # gyro_bias_walk sig (per step)
    acc_bias_prior_mps2: float  # acc_bias_prior sig
    position_prior_m: np.ndarray  # position_prior sig[3]
    orientation_prior_rad: np.ndarray  # orientation_prior sig[3]
    zero_velocity_mps: float  # zero_velocity / contact_velocity sig (still foot; ``zero_velocity_sigma``)
    zero_velocity_turn_m: float  # lever of the turning part of that sig
    stance_tilt_rad: float  # stance_tilt sig (sine of an angle, ~rad)
    stance_height_m: float  # stance_height sig
    joint_m: float  # joint sig
    hinge: float  # hinge sig (sine of an angle, ~rad)
    placement_p_m: float  # placement sig_p
    placement_q_rad: float  # placement sig_q
    hip_abd_rad: float  # hip_range_prior sig_abd
    hip_rot_rad: float  # hip_range_prior sig_rot
    mag_heading: float  # mag_heading sig (sine of an angle, ~rad)
    gnss_hor_floor_m: float
    gnss_vert_floor_m: float
    gnss_speed_floor_mps: float
    #: stance_samples sig of a still foot (``stance_samples_sigma``)
    stance_samples_mps: float = 0.02
    #: lever of the turning part of the per-stride rule's zero velocity (``stride_zero_velocity_sigma``)
    zero_velocity_stride_turn_m: float = 0.2


@dataclass(frozen=True)
class Sigmas:
    """Configurable standard deviations (1 sigma) of every term, with documented defaults.

    Every field must be positive and finite (checked in ``__post_init__``).
    """

    #: gyroscope white-noise density (deg/s/sqrt(Hz)); Xsens MTw Awinda: 0.01.
    gyro_noise_dps_rthz: float = 0.01
    #: accelerometer white-noise density (ug/sqrt(Hz)); Xsens MTw Awinda: 200.
    acc_noise_ug_rthz: float = 200.0
    #: the step length (s) at which the dynamics floors below are stated (the thesis' 10 Hz).
    step_ref_s: float = 0.1
    #: attitude model-error floor per step at step_ref_s (deg): scale/misalignment, see module doc.
    dyn_q_floor_deg: float = 0.05
    #: velocity-increment model-error floor per step at step_ref_s (m/s).
    dyn_v_floor_mps: float = 0.005
    #: position-increment model-error floor per step at step_ref_s (m): ~ dyn_v_floor * T / sqrt(12) plus margin.
    dyn_p_floor_m: float = 5e-4
    #: gyroscope bias random walk (deg/s/sqrt(s)); 1e-3 lets the bias wander ~0.008 deg/s in
    #: a minute, a little above the MTw's 10 deg/h (0.003 deg/s) in-run stability, to absorb
    #: temperature drift.
    gyro_bias_rw_dps_rts: float = 1e-3
    #: prior on each sensor's gyroscope bias at the first instant, about its linearisation point
    #: (deg/s): the mean gyroscope reading over the initial still period (>= 1 s at the MTw's
    #: 0.01 deg/s/sqrt(Hz) pins the bias to ~0.01 deg/s; 0.1 allows for residual motion and for
    #: sessions without a still period). Without it a constant bias about the vertical is free
    #: wherever the heading is weakly observable (a static foot).
    gyro_bias_init_dps: float = 0.1
    #: weak prior on every sensor's initial velocity about zero (m/s): it only makes the
    #: first instant well-posed on its own (the filter's first step), a person starts slower.
    init_vel_mps: float = 5.0
    #: prior on each (constant) accelerometer bias about its prior value (m/s^2); a factory-
    #: calibrated MEMS accelerometer's turn-on bias is a few mg (MTw: < 0.05 m/s^2).
    acc_bias_prior_mps2: float = 0.05
    #: initial-position prior, horizontal (m): the first GNSS fix's accuracy (thesis: ~2.1 m).
    init_pos_hor_m: float = 2.0
    #: initial-position prior, vertical (m) (thesis: sigma_vert ~3 m).
    init_pos_vert_m: float = 3.0
    #: initial roll/pitch prior (deg): accelerometer levelling in the still period.
    init_tilt_deg: float = 1.0
    #: initial heading prior (deg): magnetometer heading of a body-worn sensor, 5-10 deg.
    init_heading_deg: float = 8.0
    #: zero-velocity pseudo-measurement in stance (m/s): foot roll and detector edges, 0.01-0.05.
    zero_velocity_mps: float = 0.02
    #: the zero-velocity sigma's turning part (m): at an instant where the foot turns at omega
    #: the sigma is hypot(zero_velocity_mps, |omega - b_w| * this), the velocity error of a
    #: contact point misplaced by this much (the rolling law's pivot is a blend between heel and
    #: toe, ~0.25 m apart; the sensor point sits ~0.1 m above the ground). A still foot keeps
    #: zero_velocity_mps; a real foot rolling at 6-25 deg/s in stance (x-io walks) gets
    #: 0.02-0.05 m/s. Measured on the x-io walks and Xsens trials (docs/foot-terms.md).
    zero_velocity_turn_m: float = 0.1
    #: the per-stride rule's zero velocity (``stance.every_stance``): the turning part's lever (m)
    #: at an instant the rule added to a stance the detector found no still moment in, in place of
    #: ``zero_velocity_turn_m``: sigma = hypot(zero_velocity_mps, |omega - b_w| * this). Such a
    #: foot rolls through its stance (Voisard et al. 10-1: 0.3-1.6 rad/s at the chosen instants,
    #: 0.07-0.32 m/s), so where on the sole it pivots is known less well than at a still moment:
    #: anywhere between the heel and the ball (0.675 foot lengths apart, 0.17 m for a 0.26 m
    #: foot), the sensor 5-10 cm above it; 0.2 m. Measured in docs/real-recordings.md.
    zero_velocity_stride_turn_m: float = 0.2
    #: zero velocity at every stance sample (m/s), a still foot's: the mean over an interval's
    #: stance samples of the sensor's (contact point's) velocity, summarising 1-40 samples of the
    #: same foot whose errors (roll, detector edges) are correlated, so the instants' 0.02 m/s; the
    #: turning part (``zero_velocity_turn_m``) and the increment's own noise are added in
    #: quadrature (``stance_samples_sigma``).
    stance_samples_mps: float = 0.02
    #: tilt from gravity in stance (deg): the direction of the specific force averaged over a
    #: 0.1 s stance interval against gravity in the sensor frame. Accelerometer noise alone is
    #: 200 ug/sqrt(Hz) over 0.1 s = 0.006 m/s^2 (0.04 deg); what dominates is the foot's
    #: residual motion in stance: a foot that still rolls at 6-25 deg/s (x-io short_walk) with the
    #: sensor ~5 cm above the pivot accelerates by ~0.05-0.15 m/s^2 (0.3-0.9 deg), plus the
    #: accelerometer's misalignment (~0.1 deg). 0.7 deg: the middle of 0.5-1 deg.
    stance_tilt_deg: float = 0.7
    #: stance-height prior (m): a foot's sensor height at foot-flat against the same foot's
    #: previous foot-flat. A level floor repeats within a few mm (sole compression, where the
    #: foot is quietest); 5 mm. Under a robust loss (``terms.stance_height``) with scale
    #: ``robust.scale`` sigmas, a change beyond ~1.5 cm (a kerb, a stair, a slope) is let go.
    stance_height_m: float = 0.005
    #: joint c_bio (eq. 2.6) penalty sigma (m), also the scale of the hard constraint.
    joint_m: float = 1e-2
    #: knee hinge (eq. 2.7) deviation (deg): a knee has a few degrees of ab/adduction and
    #: axial laxity, plus the sensor-to-segment alignment error.
    hinge_deg: float = 3.0
    #: sensor-to-segment position (eq. 2.5a, m): soft-tissue motion of a skin-mounted sensor, 1-2 cm.
    placement_pos_m: float = 0.02
    #: sensor-to-segment orientation (eq. 2.5b, deg): soft-tissue artefact, a few degrees.
    placement_ori_deg: float = 3.0
    #: body calibration: prior on the correction of an N-pose-calibrated mount (deg per axis,
    #: eq. 2.5 as a prior): how well a subject holds the N-pose, a few degrees per segment.
    mount_calibration_deg: float = 3.0
    #: body calibration: prior on the mount corrections that no term of the problem observes
    #: (deg; ``calibration.UNOBSERVABLE_MOUNT_AXES``: the pelvis frame's pitch about the hip
    #: axis, a foot frame's rotation about the ankle). Not a physical spread: it pins them to the
    #: N-pose calibration (a free unobservable unknown only lets the iterates wander along the
    #: null space). Set it to ``mount_calibration_deg`` to see that the data say nothing about them.
    mount_unobservable_deg: float = 0.01
    #: body calibration: a segment length the subject measured (tape measure between bony
    #: landmarks, m): the landmarks are found to ~5 mm (a measured length is a tight prior).
    measured_length_m: float = 0.005
    #: soft hip ab/adduction prior (deg): walking stays within ~+-10 deg (Kadaba et al. 1990).
    hip_abd_deg: float = 10.0
    #: soft hip internal/external rotation prior (deg): looser, rotation is the least observable.
    hip_rot_deg: float = 15.0
    #: minimum accepted receiver horizontal sigma (m): receivers under-report in multipath.
    gnss_hor_floor_m: float = 0.3
    #: minimum accepted receiver vertical sigma (m).
    gnss_vert_floor_m: float = 0.5
    #: minimum accepted receiver speed sigma (m/s).
    gnss_speed_floor_mps: float = 0.05
    #: GNSS error model ``markov`` (``config.GnssError``): stationary 1-sigma of the receiver's
    #: time-correlated horizontal position error per axis (m). 2.1 m: the receiver-reported
    #: horizontal accuracy the thesis observed while walking (fig. 4.8; SPEC section 6), the
    #: same as the simulator's ``GnssModel.sigma_hor_m``; autonomous single-frequency fixes are
    #: typically 1.5-3 m 1-sigma horizontally in open sky.
    gnss_err_hor_m: float = 2.1
    #: ... vertical (m): 3.0 m, the thesis' reported vertical accuracy (vertical errors of
    #: autonomous fixes are 1.5-2x the horizontal ones: satellite geometry).
    gnss_err_vert_m: float = 3.0
    #: correlation time of the horizontal position error (s), first-order Gauss-Markov. The
    #: error of an autonomous fix is dominated by multipath (seconds to minutes), residual
    #: ionospheric/tropospheric delay and orbit/clock errors (tens of minutes), so it decorrelates
    #: over tens of seconds to minutes; GNSS/INS filters model it with correlation times of
    #: 30-300 s (e.g. Groves, Principles of GNSS, Inertial and Multisensor Integrated Navigation
    #: Systems, 2nd ed. 2013, ch. 9 and 14). 30 s: the short end, which a short session can
    #: resolve and which the simulator's default (``GnssModel.tau_pos_s``) uses; a longer tau
    #: makes the model trust the fixes' *changes* more. Fit per session with
    #: ``gnss.estimate_params``.
    gnss_err_tau_hor_s: float = 30.0
    #: ... vertical (s).
    gnss_err_tau_vert_s: float = 30.0
    #: GNSS error model ``markov``: the initial-position prior's sigma (m, each axis) about the
    #: first fix. Under ``markov`` the first fix's error is the error state e_0, whose stationary
    #: prior (gnss_err_*_m) and the fix itself already say where the first position is; the
    #: thesis' 2 m prior about the same fix would count that fix a second time (as an extra,
    #: independent error-free look at e_0 = 0, which pins the still phase's error into the
    #: position). 10 m: wide against sigma_e (it adds 4 % / 9 % of e_0's prior information,
    #: horizontal / vertical) and keeps the first instant well posed without a fix; much wider
    #: (100 m) puts its information below the filter covariance's pseudo-inverse cutoff (1e-12
    #: of the largest, the dynamics'), which then reports a collapsed pelvis covariance for the
    #: first instants (NEES 1e7 at 0.2 s on a 25-s walk).
    init_pos_markov_m: float = 10.0
    #: magnetometer heading term (deg), when switched on: indoor/urban field disturbances.
    mag_heading_deg: float = 10.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok or not math.isfinite(value) or value <= 0:
                raise InputError(f"must be a positive finite number, got {value!r}", field=f"sigmas.{f.name}")
        if self.hinge_deg >= 90.0 or self.mag_heading_deg >= 90.0 or self.stance_tilt_deg >= 90.0:
            raise InputError("angles used through their sine must be below 90 deg", field="sigmas")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, file: str | None = None, prefix: str = "sigmas") -> "Sigmas":
        """Defaults overridden by ``values`` (e.g. a TOML table); unknown keys are an ``InputError``."""
        known = {f.name for f in fields(cls)}
        for key in values:
            if key not in known:
                raise InputError(f"unknown sigma; known: {sorted(known)}", file=file, field=f"{prefix}.{key}")
        try:
            return cls(**dict(values))
        except InputError as err:
            raise InputError(err.detail, file=file, field=err.field) from None

    def as_dict(self) -> dict[str, float]:
        """Field name -> value, for writing into result files."""
        return asdict(self)

    def for_step(self, T_s: float) -> StepSigmas:
        """Per-step SI sigmas for a processing step of ``T_s`` seconds (formulas in the module doc)."""
        T = float(T_s)
        if not math.isfinite(T) or T <= 0:
            raise InputError(f"step length must be a positive finite number, got {T_s!r}", field="T_s")
        n_g = self.gyro_noise_dps_rthz * _DEG  # rad/s/sqrt(Hz)
        n_a = self.acc_noise_ug_rthz * _UG  # m/s^2/sqrt(Hz)
        ratio = T / self.step_ref_s
        sig_q = math.hypot(n_g * math.sqrt(T), self.dyn_q_floor_deg * _DEG * math.sqrt(ratio))
        sig_v = math.hypot(n_a * math.sqrt(T), self.dyn_v_floor_mps * math.sqrt(ratio))
        sig_p = math.hypot(n_a * T**1.5 / math.sqrt(3.0), self.dyn_p_floor_m * ratio**1.5)
        return StepSigmas(
            T_s=T,
            dyn_p_m=sig_p,
            dyn_v_mps=sig_v,
            dyn_q_rad=sig_q,
            gyro_bias_walk_radps=self.gyro_bias_rw_dps_rts * _DEG * math.sqrt(T),
            acc_bias_prior_mps2=self.acc_bias_prior_mps2,
            position_prior_m=np.array([self.init_pos_hor_m, self.init_pos_hor_m, self.init_pos_vert_m]),
            orientation_prior_rad=np.array([self.init_tilt_deg, self.init_tilt_deg, self.init_heading_deg]) * _DEG,
            zero_velocity_mps=self.zero_velocity_mps,
            zero_velocity_turn_m=self.zero_velocity_turn_m,
            stance_tilt_rad=math.sin(self.stance_tilt_deg * _DEG),
            stance_height_m=self.stance_height_m,
            joint_m=self.joint_m,
            hinge=math.sin(self.hinge_deg * _DEG),
            placement_p_m=self.placement_pos_m,
            placement_q_rad=self.placement_ori_deg * _DEG,
            hip_abd_rad=self.hip_abd_deg * _DEG,
            hip_rot_rad=self.hip_rot_deg * _DEG,
            mag_heading=math.sin(self.mag_heading_deg * _DEG),
            gnss_hor_floor_m=self.gnss_hor_floor_m,
            gnss_vert_floor_m=self.gnss_vert_floor_m,
            gnss_speed_floor_mps=self.gnss_speed_floor_mps,
            stance_samples_mps=self.stance_samples_mps,
            zero_velocity_stride_turn_m=self.zero_velocity_stride_turn_m,
        )

    def floor_gnss(
        self, sigma_hor_m: np.ndarray, sigma_vert_m: np.ndarray, sigma_speed_mps: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Receiver-reported sigmas raised to the floors (elementwise max; NaN stays NaN)."""
        return (
            _floor(sigma_hor_m, self.gnss_hor_floor_m),
            _floor(sigma_vert_m, self.gnss_vert_floor_m),
            _floor(sigma_speed_mps, self.gnss_speed_floor_mps),
        )


def _floor(values: Any, floor: float) -> np.ndarray:
    """``max(values, floor)`` elementwise, keeping NaN (an invalid epoch stays invalid)."""
    return np.maximum(np.asarray(values, dtype=float), floor)


def zero_velocity_sigma(sig: StepSigmas, omega_radps: np.ndarray) -> np.ndarray:
    """Per-instant sigma (m/s) of the zero-velocity / contact-velocity term: the still foot's
    ``zero_velocity_mps`` in quadrature with ``|omega| * zero_velocity_turn_m``, omega (n, 3)
    the foot sensor's angular rate at the instants (rad/s, bias linearisation point removed)."""
    w = np.linalg.norm(np.atleast_2d(np.asarray(omega_radps, dtype=float)), axis=1)
    return np.hypot(sig.zero_velocity_mps, w * sig.zero_velocity_turn_m)


def stride_zero_velocity_sigma(sig: StepSigmas, omega_radps: np.ndarray) -> np.ndarray:
    """Per-instant sigma (m/s) of the zero velocity at an instant the per-stride rule added
    (``stance.every_stance``): ``zero_velocity_sigma`` with the lever ``zero_velocity_stride_turn_m``,
    hypot(zero_velocity_mps, |omega| * zero_velocity_stride_turn_m), omega (n, 3) the measured
    angular rate there (rad/s, bias linearisation point removed): the faster the foot rolls at
    the instant, the weaker its update."""
    w = np.linalg.norm(np.atleast_2d(np.asarray(omega_radps, dtype=float)), axis=1)
    return np.hypot(sig.zero_velocity_mps, w * sig.zero_velocity_stride_turn_m)


def stance_samples_sigma(sig: StepSigmas, omega_radps: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
    """Per-interval sigma (m/s) of the zero velocity at every stance sample: ``stance_samples_mps``
    and the turning part of a foot turning at the samples' mean rate ``omega_radps`` (n,)
    (``|omega| zero_velocity_turn_m``, as ``zero_velocity_sigma``) in quadrature with the velocity increment's own noise from t_k to the samples, the dynamics'
    ``dyn_v_mps`` over a step T scaled as a random walk to the samples' mean time ``tau_s`` (n,):
    ``dyn_v_mps sqrt(tau / T)`` (the increments' propagation, ``StepSigmas.T_s``)."""
    w = np.asarray(omega_radps, dtype=float).reshape(-1)
    tau = np.asarray(tau_s, dtype=float).reshape(-1)
    zv = np.hypot(sig.stance_samples_mps, w * sig.zero_velocity_turn_m)
    return np.hypot(zv, sig.dyn_v_mps * np.sqrt(np.maximum(tau, 0.0) / sig.T_s))
