"""Session -> everything the estimator needs on the processing grid (SPEC section 4).

``preprocess(session, cfg)`` runs, in order:

1. the processing grid t_k = t_0 + k / rate_hz over the span where every selected suit sensor
   has data (``increments.processing_grid``), optionally cropped;
2. the first still interval (>= ``min_still_s``, all selected sensors still by the SHOE
   statistic, averaged over at most ``max_still_s``) at or after t_0 (``alignment``);
3. the gyroscope bias linearisation point per sensor: the mean gyroscope reading over that
   still interval (``gyro_bias_from_still``; a linearisation point for the first-order bias
   corrections, not a prior), the accelerometer's is 0; a foot sensor's component about "up"
   over its whole first still run instead (``bias_up_from_run``);
4. increments dq, dv, dp with bias Jacobians per sensor (``increments``, eq. 2.2/2.4);
5. initial orientations q_LS at t_0 from accelerometer + magnetometer over the still interval
   (``alignment.initial_orientation``), carried back to t_0 with the increments when the
   still interval starts after t_0;
6. sensor-to-segment mounts: the session's when it gives them for every selected sensor
   (``use_given_mounts``), else calibrated from the calibration N-pose interval (the
   session's ``calibration`` interval when it has one, else the still interval);
7. the reference point of L (``gnss_prep.choose_reference``) and the GNSS epochs at instants;
8. stance flags per foot sensor: the session's given contacts (``use_given_contacts``) or the
   SHOE detector (``stance``);
9. the magnetometer at the instants (for an optional heading term).

Every step appends a line to ``Preprocessed.log``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.estimator import gnss_prep
from gnssmocap.estimator.alignment import (
    STILL_CONFIG,
    STILL_MARGIN_S,
    STILL_MAX_DURATION_S,
    calibrate_mounts,
    find_still_interval,
    initial_orientation,
)
from gnssmocap.estimator.gnss_prep import GnssAtInstants, PreprocessWarning, choose_reference, gnss_to_instants
from gnssmocap.estimator.increments import (
    Increments,
    interpolate_samples,
    StanceSampleMeans,
    compute_increments,
    stance_sample_means,
    stream_offset_s,
    suit_time_span,
)
from gnssmocap.estimator.stance import (
    StanceConfig,
    detect_stance_instants,
    detect_stance_samples,
    samples_to_instants,
    true_runs,
)
from gnssmocap.io.session import Reference, SensorMount, Session
from gnssmocap.models.body import FEET, BodyDimensions
from gnssmocap.models.rotations import quat_conj, quat_mul, quat_normalize


@dataclass(frozen=True)
class PreprocessConfig:
    """Preprocessing settings (defaults follow the thesis where it says, else as argued).

    rate_hz: processing rate (Hz); the thesis' 10 Hz (section 3.5).
    sensors: the suit sensors to use (names in ``session.imus``); None = all of them.
    t_start_s, t_end_s: optional crop of the processing span (session clock, s).
    interpolation: signal model between IMU samples for the increments, ``"cubic"`` (default:
        4th-order, ~1000x smaller integration error than linear on human motion at 240 Hz,
        see ``docs/preprocessing.md``) or ``"linear"`` (the thesis' assumption).
    gyro_bias_from_still: use the still interval's mean gyroscope reading as the gyro bias
        linearisation point (default True); else 0.
    use_gnss: use the session's GNSS epochs (False = as if there were none).
    gnss_rule: ``"next"`` (thesis 3.5: at the first instant at/after the epoch) or ``"exact"``.
    sigma_hor_min_m, sigma_vert_min_m, sigma_speed_min_mps: floors on the receiver sigmas.
        Defaults 0.10 m / 0.15 m / 0.05 m/s: below these the error budget is dominated by what
        the model leaves out (antenna on a rigid pelvis, the next-instant timing error of up to
        one interval), so a receiver claiming better (RTK: 1 cm) must not be believed more.
    stance: the SHOE detector's settings (``StanceConfig``).
    stance_samples: also integrate the velocity increments from each instant to the stance
        samples of its interval (``Preprocessed.stance_samples``, for ``terms.stance_samples``;
        default False: they cost a second detection and integration pass of each foot).
    use_given_contacts: take foot contacts from the session when it has them (default True);
        else (or without them) detect them with SHOE.
    use_given_mounts: take the sensor mounts from the session when it gives all of them.
    mount_heading: heading of the N-pose, ``"mean"`` or ``"pelvis"`` (``alignment``).
    declination_deg: magnetic declination (deg, east positive) for the initial heading.
    mag_ref_L: reference field direction in L (ENU, any unit); overrides ``declination_deg``.
    still: the SHOE settings that decide "still" for the initial orientation (stricter on the
        gyroscope than ``stance``: ``alignment.STILL_CONFIG``).
    min_still_s, max_still_s: the still interval's minimum length and averaging cap (s);
    still_margin_s: distance kept from motion on either side of a still run (s).
    bias_still_s: None (default): the gyro-bias linearisation point is the mean over the still
        interval (at most ``max_still_s``); a larger value averages each sensor's own first still
        run up to this long instead (orientation and mounts keep the still interval). Measured
        in docs/foot-terms.md (x-io short_walk 0.114 -> 0.052 m, Xsens 1-1's pelvis legs 0.5 m
        shorter): not the default.
    bias_up_from_run: ``"feet"`` (default): a foot sensor's bias linearisation point about "up"
        (the still interval's mean specific force) is the mean over the foot's own whole first
        still run; its tilt components keep the still interval. A foot on the ground does not
        sway but may settle after it is put down (x-io short_walk: 0.5-s means about up -0.28 ->
        -0.03 deg/s over a 14-s run; loop 0.114 -> 0.046 m with the restored weight shift,
        docs/foot-terms.md); a standing body's segments sway (simulated: 0.06-0.19 deg/s of
        error over a 20-s run). ``"all"``: every sensor (experiments); ``"none"``: the interval.
    bias_up_settle_s: with ``bias_up_from_run``, the first this many seconds of the run are
        left out of its mean about up when at least ``min_still_s`` remain (the gyro settling
        after the recording starts or the foot is put down; default 2 s, the still interval's
        length; x-io short_walk / long_walk 0.047 / 0.071 -> 0.033 / 0.064 m horizontally,
        docs/foot-terms.md); 0: the whole run.
    bias_up_settle_rule: ``"test"`` (default): the first ``bias_up_settle_s`` are left out only
        when they differ from the rest of the run beyond its noise (``settle_differs``: one of
        their 1-s means about up lies more than ``SETTLE_Z`` = 3 of the rest's 1-s means' spread
        from the rest's mean); otherwise, and when the rest holds fewer than
        ``SETTLE_MIN_BLOCKS`` = 3 whole 1-s means to judge by, the whole run is kept (a gyro that
        does not settle keeps its full average). ``"always"``: left out whenever ``min_still_s``
        remain (the rule before).
    max_gap_factor: a gap between IMU samples longer than this many median sample periods
        is reported in the log (the increments interpolate across it) and flagged.
    max_gap_s: a longer gap (a dropout, not a few lost packets) inside the processed span is
        refused with an error naming the stream and the time: crop the session around it
        (``t_start_s`` / ``t_end_s``) or split the recording. Default 0.1 s (one step at 10 Hz).
    """

    rate_hz: float = 10.0
    sensors: tuple[str, ...] | None = None
    t_start_s: float | None = None
    t_end_s: float | None = None
    interpolation: str = "cubic"
    gyro_bias_from_still: bool = True
    use_gnss: bool = True
    gnss_rule: str = "next"
    sigma_hor_min_m: float = gnss_prep.SIGMA_HOR_MIN_M
    sigma_vert_min_m: float = gnss_prep.SIGMA_VERT_MIN_M
    sigma_speed_min_mps: float = gnss_prep.SIGMA_SPEED_MIN_MPS
    stance: StanceConfig = field(default_factory=StanceConfig)
    stance_samples: bool = False
    use_given_contacts: bool = True
    use_given_mounts: bool = True
    mount_heading: str = "mean"
    declination_deg: float = 0.0
    mag_ref_L: tuple[float, float, float] | None = None
    still: StanceConfig = STILL_CONFIG
    min_still_s: float = 1.0
    max_still_s: float = STILL_MAX_DURATION_S
    still_margin_s: float = STILL_MARGIN_S
    bias_still_s: float | None = None
    bias_up_from_run: str = "feet"
    bias_up_settle_s: float = STILL_MAX_DURATION_S
    bias_up_settle_rule: str = "test"
    max_gap_factor: float = 5.0
    max_gap_s: float = 0.1
    contact_min_speed_mps: float = 1.0
    contact_reach_legs: float = 1.5

    def __post_init__(self) -> None:
        def positive(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise InputError(f"must be a positive number, got {v!r}", field=f"preprocess.{name}")

        for name in ("rate_hz", "sigma_hor_min_m", "sigma_vert_min_m", "sigma_speed_min_mps", "min_still_s", "max_still_s",
                     "max_gap_factor", "max_gap_s", "contact_min_speed_mps", "contact_reach_legs"):
            positive(name)
        if isinstance(self.bias_up_settle_s, bool) or not (0 <= self.bias_up_settle_s < float("inf")):
            raise InputError(f"must be >= 0 s, got {self.bias_up_settle_s!r}", field="preprocess.bias_up_settle_s")
        if self.max_still_s < self.min_still_s:
            raise InputError(f"max_still_s {self.max_still_s} < min_still_s {self.min_still_s}", field="preprocess.max_still_s")
        choices = {"interpolation": ("cubic", "linear"), "gnss_rule": ("next", "exact"), "mount_heading": ("mean", "pelvis"),
                   "bias_up_from_run": ("feet", "all", "none"), "bias_up_settle_rule": ("test", "always")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise InputError(f"must be one of {allowed}, got {getattr(self, name)!r}", field=f"preprocess.{name}")
        if not np.isfinite(self.declination_deg) or abs(self.declination_deg) > 180:
            raise InputError(f"must be in [-180, 180] deg, got {self.declination_deg!r}", field="preprocess.declination_deg")
        if self.mag_ref_L is not None:
            m = np.asarray(self.mag_ref_L, float)
            if m.shape != (3,) or not np.all(np.isfinite(m)) or np.hypot(m[0], m[1]) == 0:
                raise InputError("must be 3 finite numbers with a horizontal component", field="preprocess.mag_ref_L")
            object.__setattr__(self, "mag_ref_L", tuple(float(x) for x in m))
        if self.sensors is not None:
            if isinstance(self.sensors, str) or not all(isinstance(s, str) for s in self.sensors) or not self.sensors:
                raise InputError("must be a non-empty list of sensor names", field="preprocess.sensors")
            object.__setattr__(self, "sensors", tuple(self.sensors))
        if self.t_start_s is not None and self.t_end_s is not None and not self.t_end_s > self.t_start_s:
            raise InputError(f"t_end_s {self.t_end_s} must be after t_start_s {self.t_start_s}", field="preprocess.t_end_s")
        for name in ("stance", "still"):
            if not isinstance(getattr(self, name), StanceConfig):
                raise InputError("must be a StanceConfig", field=f"preprocess.{name}")
        if not (np.isfinite(self.still_margin_s) and self.still_margin_s >= 0):
            raise InputError(f"must be >= 0, got {self.still_margin_s!r}", field="preprocess.still_margin_s")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PreprocessConfig":
        """Build from a (TOML-style) mapping; nested ``stance`` / ``still`` tables set ``StanceConfig``s."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"unknown key(s) {unknown}; known: {sorted(known)}", field="preprocess")
        kw = dict(d)
        sk = {f.name for f in fields(StanceConfig)}
        for name, base in (("stance", StanceConfig()), ("still", STILL_CONFIG)):
            if isinstance(kw.get(name), Mapping):
                bad = sorted(set(kw[name]) - sk)
                if bad:
                    raise InputError(f"unknown key(s) {bad}; known: {sorted(sk)}", field=f"preprocess.{name}")
                kw[name] = replace(base, **kw[name])
        for name in ("sensors", "mag_ref_L"):
            if kw.get(name) is not None:
                kw[name] = tuple(kw[name])
        return cls(**kw)


@dataclass
class Preprocessed:
    """Everything the estimator takes from a session, on the processing grid t_s (K+1,).

    T_s: processing interval (s). sensors: the sensor names used (order kept everywhere).
    increments: {sensor: Increments}. stance: {foot sensor: (K+1,) bool} for sensors on a
    foot segment; stance_source: {foot sensor: "given" | "detected"}. gnss: the epochs at
    instants, or None. reference: origin of L. q_LS0: {sensor: (4,)} orientation at t_0.
    p_L0_antenna: (3,) the first assigned GNSS fix (ENU, m) or None. mounts: {sensor:
    SensorMount}; mounts_source: "given" | "calibrated". mag_S: {sensor: (K+1, 3) uT} for the
    sensors with a magnetometer, or None when none has one. still: (t0, t1) the still interval
    used (session clock). segments: {sensor: segment}. antenna_segment: the segment carrying
    the GNSS antenna (None without GNSS); antenna_lever_arm_B_m: (3,) the antenna in that
    segment's frame (m): the session's ``gnss.lever_arm_B_m``, or without GNSS the default
    head-worn antenna of ``BodyDimensions.antenna_lever_arm``. log: what was done, one line
    per step.
    """

    t_s: np.ndarray
    T_s: float
    sensors: tuple[str, ...]
    increments: dict[str, Increments]
    stance: dict[str, np.ndarray]
    gnss: GnssAtInstants | None
    reference: Reference
    q_LS0: dict[str, np.ndarray]
    p_L0_antenna: np.ndarray | None
    mounts: dict[str, SensorMount]
    mag_S: dict[str, np.ndarray] | None
    still: tuple[float, float]
    log: list[str]
    segments: dict[str, str] = field(default_factory=dict)
    antenna_segment: str | None = None
    antenna_lever_arm_B_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    imu_gaps: dict = field(default_factory=dict)  # {sensor: (n, 2) [start, end] s of interpolated gaps}
    stance_source: dict[str, str] = field(default_factory=dict)
    #: {foot sensor: StanceSampleMeans}: the velocity increments from each instant to the stance
    #: samples of its interval (per-sample flags: ``stance.sample_min_stance_s``)
    stance_samples: dict[str, StanceSampleMeans] = field(default_factory=dict)
    #: {foot sensor: (K+1,) bool} the stance instants the per-stride rule added
    #: (``stance.every_stance``; their zero velocity takes ``sigmas.stride_zero_velocity_sigma``);
    #: a foot absent: none
    stance_stride: dict[str, np.ndarray] = field(default_factory=dict)
    mounts_source: str = "given"
    config: PreprocessConfig | None = None
    #: {foot sensor: instants} the stance-height pairs' stances when given (a window of the
    #: windowed smoother: the whole recording's, ``spec.stance_height_pairs``); None: from ``stance``
    stance_reps: dict | None = None

    @property
    def K(self) -> int:
        """Number of processing intervals (the grid has K + 1 instants)."""
        return len(self.t_s) - 1


def _grid(t_lo: float, t_hi: float, rate_hz: float, file: str | None) -> np.ndarray:
    K = int(np.floor((t_hi - t_lo) * rate_hz + 1e-9))
    if K < 1:
        raise InputError(
            f"the processing span [{t_lo:.3f}, {t_hi:.3f}] s is shorter than one interval at {rate_hz} Hz",
            file=file,
            field="/imu",
        )
    return t_lo + np.arange(K + 1) / rate_hz


def gnss_contradicted_stances(t_s: np.ndarray, stance: np.ndarray, gnss: GnssAtInstants, reach_m: float,
                              min_speed_mps: float) -> tuple[np.ndarray, list[tuple[float, float, float]]]:
    """Switch off the stance runs that GNSS velocity contradicts (the thesis' future-work "contact
    switch"): while a foot rests, the body can travel at most the leg's reach from it. A run
    [t_a, t_b] is contradicted when the mean horizontal GNSS velocity over the epochs inside it,
    less three of its standard errors, exceeds ``min_speed_mps`` and the travel at that speed
    exceeds ``reach_m``. A walking stance (the pelvis passes over the foot: ~0.8 m at 1.4 m/s)
    and standing still pass; a foot flagged at rest for seconds of riding does not. Runs with
    fewer than two velocity epochs are left alone. Returns (flags, [(t_a, t_b, speed)])."""
    st = np.asarray(stance, bool).copy()
    starts, ends = true_runs(st)
    dropped = []
    k = np.asarray(gnss.k)
    for a, b in zip(starts, ends):
        m = (k >= a) & (k < b) & np.asarray(gnss.vel_valid, bool)
        if m.sum() < 2:
            continue
        v = np.asarray(gnss.v_L)[m, :2].mean(axis=0)
        se = float(np.sqrt(np.mean(np.asarray(gnss.sigma_speed_mps)[m] ** 2) / m.sum()))
        speed = float(np.linalg.norm(v))
        dur = float(t_s[b - 1] - t_s[a])
        if speed - 3.0 * se > min_speed_mps and (speed - 3.0 * se) * dur > reach_m:
            st[a:b] = False
            dropped.append((float(t_s[a]), float(t_s[b - 1]), speed))
    return st, dropped


def _note(log: list[str], msg: str, warn: bool = False) -> None:
    log.append(msg)
    if warn:
        warnings.warn(msg, PreprocessWarning, stacklevel=3)


#: the settle test's block length (s), threshold (in the rest's spreads) and the fewest whole
#: blocks the rest must hold to estimate its spread (``PreprocessConfig.bias_up_settle_rule``)
SETTLE_BLOCK_S = 1.0
SETTLE_Z = 3.0
SETTLE_MIN_BLOCKS = 3


def settle_differs(t: np.ndarray, w: np.ndarray, a: float, b: float, settle_s: float) -> float | None:
    """How far the still run [a, b]'s first ``settle_s`` lie from the rest of it, in the rest's
    noise: the rate ``w`` (any unit, at the sample times ``t``, s) averaged over blocks of
    ``SETTLE_BLOCK_S`` (the first ``settle_s`` in ``max(1, round(settle_s / SETTLE_BLOCK_S))``
    equal blocks, the rest in whole blocks from ``a + settle_s``, its remainder at the end
    dropped); each early block's mean against the rest's, a two-sample test with the rest's
    blocks' spread s_r (n_r of them): z_i = |m_i - mean_r| / (s_r sqrt(1 + 1 / n_r)). Returns
    the largest z_i, or None when the rest has fewer than ``SETTLE_MIN_BLOCKS`` blocks (or a
    block has no sample) and cannot be judged. A gyro with white noise only gives z_i ~ |N(0, 1)|
    (simulated feet, seeds 0-9: at most 2.6); x-io short_walk / long_walk 3.8 / 4.8 (their first
    second -0.21 / +0.11 deg/s against the rest's -0.05 / -0.02, spread 0.04 / 0.02)."""
    n_s = max(1, int(round(settle_s / SETTLE_BLOCK_S)))
    edges_s = a + settle_s * np.arange(n_s + 1) / n_s
    n_r = int(np.floor((b - a - settle_s) / SETTLE_BLOCK_S + 1e-9))
    if n_r < SETTLE_MIN_BLOCKS:
        return None
    edges_r = a + settle_s + SETTLE_BLOCK_S * np.arange(n_r + 1)

    def means(edges: np.ndarray) -> np.ndarray | None:
        out = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (t >= lo) & (t < hi)
            if not np.any(sel):
                return None
            out.append(float(np.mean(w[sel])))
        return np.array(out)

    early, rest = means(edges_s), means(edges_r)
    if early is None or rest is None:
        return None
    s_r = float(np.std(rest, ddof=1))
    if not s_r > 0:
        return None
    return float(np.max(np.abs(early - rest.mean())) / (s_r * np.sqrt(1.0 + 1.0 / n_r)))


def _bias_up_from_run(bw: np.ndarray, n: str, s, m: np.ndarray, t: np.ndarray, cfg: PreprocessConfig, offset_s: float,
                      t_from_s: float, log: list[str]) -> np.ndarray:
    """The gyro-bias linearisation point ``bw`` (rad/s, sensor frame) with its component about
    "up" (the mean specific force of the still interval ``m``) replaced by the mean over the
    sensor's own whole first still run (``PreprocessConfig.bias_up_from_run``); unchanged when
    the sensor has no still run of ``min_still_s``. The run's first ``bias_up_settle_s`` are left
    out when at least ``min_still_s`` remain and ``bias_up_settle_rule`` says so (``"test"``:
    ``settle_differs`` beyond ``SETTLE_Z``; a rest too short to test keeps the whole run)."""
    try:
        a, b = find_still_interval({n: s}, cfg.min_still_s, cfg.still, {n: offset_s}, None, t_from_s=t_from_s,
                                   margin_s=cfg.still_margin_s)
    except InputError:
        return bw
    up = np.mean(np.asarray(s.acc_S, float)[m], axis=0)
    up /= np.linalg.norm(up)
    w = np.asarray(s.gyr_S, float) @ up
    why = ""
    if cfg.bias_up_settle_s > 0 and b - a - cfg.bias_up_settle_s >= cfg.min_still_s:
        if cfg.bias_up_settle_rule == "always":
            a += cfg.bias_up_settle_s
            why = f"; its first {cfg.bias_up_settle_s:g} s left out"
        else:
            z = settle_differs(t, w, a, b, cfg.bias_up_settle_s)
            if z is None:
                why = f"; the whole run (too short a rest after its first {cfg.bias_up_settle_s:g} s to test them)"
            elif z > SETTLE_Z:
                a += cfg.bias_up_settle_s
                why = f"; its first {cfg.bias_up_settle_s:g} s left out (they differ from the rest by {z:.1f} sigma)"
            else:
                why = f"; the whole run (its first {cfg.bias_up_settle_s:g} s within {z:.1f} sigma of the rest)"
    run = (t >= a) & (t <= b)
    w_up = float(np.mean(w[run]))
    _note(log, f"gyro bias {n}: about up {np.rad2deg(w_up):+.3f} deg/s, the still run [{a:.3f}, {b:.3f}] s "
          f"(the still interval: {np.rad2deg(bw @ up):+.3f}){why}")
    return bw + (w_up - bw @ up) * up


def preprocess(session: Session, cfg: PreprocessConfig | None = None) -> Preprocessed:
    """Run the preprocessing chain of the module docstring on ``session``."""
    cfg = cfg or PreprocessConfig()
    file = session.source_path
    log: list[str] = []
    sensors = tuple(session.imus) if cfg.sensors is None else cfg.sensors
    for n in sensors:
        if n not in session.imus:
            raise InputError(f"no IMU stream named {n!r} (have {sorted(session.imus)})", file=file, field="preprocess.sensors")
    streams = {n: session.imus[n] for n in sensors}
    offsets = {n: stream_offset_s(session, s) for n, s in streams.items()}

    # 1. grid
    t_lo, t_hi = suit_time_span(session, sensors)
    if cfg.t_start_s is not None:
        t_lo = max(t_lo, float(cfg.t_start_s))
    if cfg.t_end_s is not None:
        t_hi = min(t_hi, float(cfg.t_end_s))
    t_s = _grid(t_lo, t_hi, cfg.rate_hz, file)
    T_s = 1.0 / cfg.rate_hz
    _note(log, f"grid: {len(t_s)} instants at {cfg.rate_hz:g} Hz over [{t_s[0]:.3f}, {t_s[-1]:.3f}] s, sensors {list(sensors)}")
    imu_gaps: dict[str, np.ndarray] = {}
    for n, s in streams.items():
        ts = np.asarray(s.t_s, float) + offsets.get(n, 0.0)
        dts = np.diff(ts)
        med = float(np.median(dts))
        big = dts > cfg.max_gap_factor * med
        # only gaps that overlap the processed span matter
        big &= (ts[1:] > t_s[0]) & (ts[:-1] < t_s[-1])
        if np.any(big):
            worst = int(np.argmax(np.where(big, dts, 0.0)))
            if dts[worst] > cfg.max_gap_s:
                raise InputError(
                    f"imu {n}: no samples for {dts[worst]:.3f} s from t = {ts[worst]:.3f} s (longest gap accepted "
                    f"{cfg.max_gap_s:g} s, imu_max_gap_s); crop the session around it or split the recording",
                    file=file, field=f"/imu/{n}/t_s")
            imu_gaps[n] = np.column_stack([ts[:-1][big], ts[1:][big]])
            _note(log, f"imu {n}: {int(np.sum(big))} sample gap(s) longer than {cfg.max_gap_factor:g} periods "
                  f"(longest {dts[big].max():.3f} s); interpolated across and flagged", warn=True)
        if s.flags is not None and np.any(np.asarray(s.flags) != 0):
            _note(log, f"imu {n}: {int(np.count_nonzero(s.flags))} sample(s) flagged as repaired by the importer")

    # 2. still interval
    try:
        still = find_still_interval(
            streams, cfg.min_still_s, cfg.still, offsets, cfg.max_still_s, t_from_s=t_s[0], margin_s=cfg.still_margin_s
        )
    except InputError:
        cal = session.calibration
        if cal.t_end_s > cal.t_start_s:
            still = (float(cal.t_start_s), float(cal.t_end_s))
            _note(log, "still: no still interval found; using the calibration interval instead", warn=True)
        else:
            raise InputError(
                f"no interval of {cfg.min_still_s} s with all sensors still after t = {t_s[0]:.3f} s "
                "(needed for the initial orientation) and no calibration interval",
                file=file,
                field="/imu",
            ) from None
    _note(log, f"still: [{still[0]:.3f}, {still[1]:.3f}] s")

    # 3.-4. bias linearisation points and increments
    bias_win = {n: still for n in streams}
    if cfg.gyro_bias_from_still and cfg.bias_still_s is not None and cfg.bias_still_s > cfg.max_still_s:
        for n in streams:
            try:
                bias_win[n] = find_still_interval({n: streams[n]}, cfg.min_still_s, cfg.still, {n: offsets[n]},
                                                  cfg.bias_still_s, t_from_s=t_s[0], margin_s=cfg.still_margin_s)
            except InputError:
                pass
        _note(log, "gyro bias: still runs " + ", ".join(f"{n} [{w[0]:.3f}, {w[1]:.3f}] s" for n, w in bias_win.items()))
    increments: dict[str, Increments] = {}
    for n, s in streams.items():
        bw = np.zeros(3)
        if cfg.gyro_bias_from_still:
            t = np.asarray(s.t_s, float) + offsets[n]
            m = (t >= bias_win[n][0]) & (t <= bias_win[n][1])
            if np.any(m):
                bw = np.mean(np.asarray(s.gyr_S, float)[m], axis=0)
            if np.any(m) and (cfg.bias_up_from_run == "all" or (cfg.bias_up_from_run == "feet" and s.segment.startswith("foot"))):
                bw = _bias_up_from_run(bw, n, s, m, t, cfg, offsets[n], t_s[0], log)
        increments[n] = compute_increments(s, t_s, bw_lin=bw, ba_lin=np.zeros(3), t_offset_s=offsets[n], interpolation=cfg.interpolation)
    _note(
        log,
        "increments: "
        + ", ".join(f"{n} bw_lin={np.rad2deg(increments[n].bw_lin).round(3).tolist()} deg/s" for n in sensors)
        + f" ({cfg.interpolation} interpolation, RK4 per sample interval)",
    )

    # 5. initial orientation at t_0
    q_LS0: dict[str, np.ndarray] = {}
    j = int(np.searchsorted(t_s, still[0] - 1e-9))
    for n, s in streams.items():
        q = initial_orientation(s, still[0], still[1], cfg.mag_ref_L, cfg.declination_deg, offsets[n])
        if j > 0:
            # q(t_j) = q(t_0) ⊗ dq_0 ⊗ ... ⊗ dq_{j-1}  =>  q(t_0) = q(t_j) ⊗ (dq_0 ⊗ ... ⊗ dq_{j-1})^*
            acc = np.array([1.0, 0.0, 0.0, 0.0])
            for k in range(min(j, increments[n].K)):
                acc = quat_mul(acc, increments[n].dq[k])
            q = quat_mul(q, quat_conj(acc))
        q_LS0[n] = quat_normalize(q)
    no_mag = [n for n, s in streams.items() if s.mag_S is None]
    _note(
        log,
        "initial orientation: accelerometer + magnetometer over the still interval"
        + (f", carried back {t_s[j] - t_s[0]:.2f} s to t_0" if j > 0 else "")
        + (f"; no magnetometer on {no_mag}: heading arbitrary" if no_mag else ""),
        warn=bool(no_mag),
    )

    # 6. mounts
    given = session.calibration.mounts
    if cfg.use_given_mounts and given and all(n in given for n in sensors):
        mounts = {n: given[n] for n in sensors}
        mounts_source = "given"
        _note(log, "mounts: from the session")
    else:
        cal = session.calibration
        if cal.t_end_s > cal.t_start_s:
            if cal.pose.lower().replace("-", "") != "npose":
                raise InputError(
                    f"the sensor mounts can only be calibrated from an N-pose, the session's calibration "
                    f"pose is {cal.pose!r}: give the mounts or record an N-pose",
                    file=file,
                    field="/calibration/pose",
                )
            c0, c1, what = float(cal.t_start_s), float(cal.t_end_s), f"calibration {cal.pose} interval"
        else:
            c0, c1, what = still[0], still[1], "still interval (no calibration interval given: assumed an N-pose)"
            _note(log, "mounts: no calibration interval; the still interval is taken as the N-pose", warn=True)
        mounts = calibrate_mounts(
            session, c0, c1, sensors=sensors, heading=cfg.mount_heading,
            m_ref_L=None if cfg.mag_ref_L is None else np.asarray(cfg.mag_ref_L), declination_deg=cfg.declination_deg,
        )
        mounts_source = "calibrated"
        _note(log, f"mounts: calibrated from the {what} [{c0:.3f}, {c1:.3f}] s, heading '{cfg.mount_heading}'")

    # 7. reference and GNSS
    reference = choose_reference(session)
    gnss = None
    p0 = None
    if cfg.use_gnss and session.gnss is not None and len(session.gnss):
        gnss = gnss_to_instants(
            session.gnss, session.clocks, reference, t_s, cfg.gnss_rule,
            cfg.sigma_hor_min_m, cfg.sigma_vert_min_m, cfg.sigma_speed_min_mps, file=file,
        )
        log.extend(gnss.log or [])
        if len(gnss):
            p0 = gnss.p_L[0].copy()
        else:
            _note(log, "GNSS: no epoch inside the processing span", warn=True)
            gnss = None
    if session.gnss is not None:
        antenna_segment = session.gnss.antenna_segment
        lever = np.asarray(session.gnss.lever_arm_B_m, float).reshape(3).copy()
    else:
        antenna_segment = None
        lever = BodyDimensions.from_height(session.subject.height_m, session.subject.segment_lengths_m).antenna_lever_arm()
    if gnss is not None:
        _note(log, f"GNSS antenna: on {antenna_segment} at {lever.round(3).tolist()} m (segment frame)")
    src = "session" if session.reference is not None else ("first valid fix" if session.gnss is not None else "none (no GNSS)")
    _note(log, f"reference: {reference.lat_deg:.7f} deg, {reference.lon_deg:.7f} deg, {reference.height_m:.2f} m ({src})")

    # 8. stance
    stance: dict[str, np.ndarray] = {}
    stance_source: dict[str, str] = {}
    sample_flags: dict[str, np.ndarray] = {}
    stance_samples: dict[str, StanceSampleMeans] = {}
    stance_stride: dict[str, np.ndarray] = {}
    contacts = session.contacts if cfg.use_given_contacts else None
    for n, s in streams.items():
        if s.segment not in FEET:
            continue
        key = s.segment if contacts is not None and s.segment in contacts.in_contact else n
        t_n = np.asarray(s.t_s, float) + offsets[n]
        if contacts is not None and key in contacts.in_contact:
            given_flags = np.asarray(contacts.in_contact[key], bool)
            stance[n] = samples_to_instants(contacts.t_s, given_flags, t_s)
            stance_source[n] = "given"
            if cfg.stance_samples:  # each IMU sample takes the given flag of the last contact sample at or before it
                j = np.clip(np.searchsorted(np.asarray(contacts.t_s, float), t_n + 1e-9, side="right") - 1, 0,
                            len(given_flags) - 1)
                sample_flags[n] = given_flags[j]
        else:
            stance[n], added = detect_stance_instants(s, t_s, cfg.stance, offsets[n])
            if added.any():
                stance_stride[n] = added
            stance_source[n] = "detected"
            if cfg.stance_samples:
                sample_flags[n] = detect_stance_samples(s, cfg.stance, cfg.stance.sample_min_stance_s)
        _note(log, f"stance {n}: {stance_source[n]}, {int(stance[n].sum())} of {len(t_s)} instants"
              + (f" ({int(stance_stride[n].sum())} added by the per-stride rule)" if n in stance_stride else ""))
    if gnss is not None and stance:
        reach = cfg.contact_reach_legs * BodyDimensions.from_height(
            session.subject.height_m, session.subject.segment_lengths_m or None).leg_length_m
        for n in stance:
            stance[n], dropped = gnss_contradicted_stances(t_s, stance[n], gnss, reach, cfg.contact_min_speed_mps)
            if n in stance_stride:
                stance_stride[n] = stance_stride[n] & stance[n]
            for a, b, v in dropped:
                _note(log, f"stance {n}: [{a:.2f}, {b:.2f}] s switched off: GNSS says the body moved at {v:.2f} m/s, "
                           f"{v * (b - a):.2f} m in it (a resting foot allows {reach:.2f} m)")
                if cfg.stance_samples:
                    t_n = np.asarray(streams[n].t_s, float) + offsets[n]
                    sample_flags[n] = sample_flags[n] & ~((t_n > a - T_s) & (t_n < b + T_s))
    # the velocity increments to every stance sample (``terms.stance_samples``)
    for n in stance if cfg.stance_samples else ():
        inc = increments[n]
        stance_samples[n] = stance_sample_means(streams[n], t_s, sample_flags[n], inc.bw_lin, inc.ba_lin, offsets[n],
                                                cfg.interpolation)

    # 9. magnetometer at instants
    mag = {
        n: interpolate_samples(t_s, np.asarray(s.t_s, float) + offsets[n], np.asarray(s.mag_S, float), cfg.interpolation)
        for n, s in streams.items()
        if s.mag_S is not None
    }

    return Preprocessed(
        t_s=t_s,
        T_s=T_s,
        sensors=sensors,
        increments=increments,
        stance=stance,
        gnss=gnss,
        reference=reference,
        q_LS0=q_LS0,
        p_L0_antenna=p0,
        mounts=mounts,
        mag_S=mag or None,
        still=still,
        log=log,
        segments={n: s.segment for n, s in streams.items()},
        antenna_segment=antenna_segment,
        antenna_lever_arm_B_m=lever,
        stance_source=stance_source,
        stance_samples=stance_samples,
        stance_stride=stance_stride,
        mounts_source=mounts_source,
        config=cfg,
        imu_gaps=imu_gaps,
    )
