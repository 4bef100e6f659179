"""Stance (zero-velocity) detection on a foot IMU: the SHOE detector (Skog et al. 2010).

Skog, Händel, Nilsson, Rantakokko, "Zero-velocity detection — an algorithm evaluation",
IEEE Trans. Biomed. Eng. 57(11), 2010, eq. (11): the stance hypothesis test (SHOE), a
generalised likelihood-ratio test of "the IMU is stationary" under white Gaussian noise,
over a window Omega_n of W samples centred on sample n:

    T_n = 1/W sum_{k in Omega_n} ( ||y_a,k - g ybar_a / ||ybar_a|| ||^2 / sigma_a^2
                                   + ||y_w,k||^2 / sigma_w^2 ),

with ybar_a the window mean of the specific force and g the local gravity magnitude. The
sample is stationary when T_n < gamma. Only the ratios sqrt(gamma) sigma_a and
sqrt(gamma) sigma_w matter for the decision: a still foot may show at most about that much
specific-force deviation (m/s^2) or angular rate (rad/s), window-averaged in the squared sense.

Gravity-consistency test on long runs (beyond Skog et al.). Over a window as short as W, a foot
that moves slowly without turning much (a bicycle pedal at low cadence: ~0.1 rad/s, ~0.2 m/s^2)
is as quiet as a standing one, so SHOE's stance runs at a bike's stop run on for ~2 s into the
ride. Over a longer time they are not: at rest the specific force is gravity, fixed in L, so
rotated into one frame with the gyroscope,

    f_W,n = R_WS,n y_a,n,   R_WS,n = prod_{k<n} Exp(y_w,k dt_k)   (any fixed frame W),

it stays constant; a moving foot's a_L changes (the crank turns the pedal's centripetal
acceleration). Every stance run at least ``consistency_min_run_s`` long must therefore satisfy

    D_n = sqrt( mean_{k in Omega'_n} ||f_W,k - mean_{Omega'_n} f_W||^2 ) <= consistency_acc_mps2,

Omega'_n the samples of a window of ``consistency_window_s`` centred on n, clipped to the run.
Samples that fail are removed and D recomputed on what is left, until nothing fails (the run is
peeled back from the moving end to where the foot is still). Shorter runs — a walking or running
foot-flat phase (< 1 s) — are left to SHOE alone: on real feet the heel and toe rockers give
them D of 0.25-0.5 m/s^2 (lever-arm accelerations the gyroscope does not compensate).
Gait-context test on short runs (beyond Skog et al.). A foot that moves at a nearly constant
velocity without turning is as quiet as a resting one over any window, and SHOE cannot tell the
two apart: a pedalling foot passes the test for 0.06-0.12 s at a time at 2.3-2.6 m/s (simulated
rides, two such blips a minute). What does tell them apart is what comes before and after: a
walking or running foot that comes to rest for less than ``consistency_min_run_s`` has just
swung and will swing again, turning at 4.5-16 rad/s within 0.6 s of the stance (x-io and Awinda
walks; 8.2 rad/s simulated), while a pedalling foot turns at 1-2.5 rad/s at most (ankling). A
short run is therefore kept only if the foot's angular rate exceeds ``swing_gyr_radps`` within
``swing_window_s`` of it; short quiet moments without a swing (fidgeting while standing) lose
their update, which costs little.
Per-stride rule (beyond Skog et al.; ``every_stance``, on by default): gait alternates stance and
swing, so a stance lies between two swings of a foot; where the detector flags no processing
instant in it, its quietest instant (``every_stance_instants``) becomes a zero-velocity update
too, with a weaker sigma (``sigmas.stride_zero_velocity_sigma``).
Pivot test (beyond Skog et al.; ``pivot_gyr_radps``, 1 rad/s by default): a foot turning on its
sole about the vertical (a U-turn) passes SHOE's test with the rate's tilt part alone while its
rate about up stays below the limit (``pivot_still``).
``StanceConfig`` documents the defaults; ``docs/preprocessing.md`` the measurements behind them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.io.session import ImuStream
from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize, quat_rotate


@dataclass(frozen=True)
class StanceConfig:
    """Parameters of the SHOE stance detector (one default for every session).

    window_s: length of the test window Omega_n (s); W = the odd number of samples closest
        to ``window_s * rate`` (at least 3). Default 0.05 s (W = 13 at 240 Hz, 5 at 100 Hz):
        long enough to average sensor noise, short against a running stance (~0.2 s) so the
        stance edges move by at most ~W/2 samples.
    sigma_acc_mps2, sigma_gyr_radps: the noise standard deviations of the test statistic
        (defaults 0.02 m/s^2 and 0.014 rad/s). They are tuning values, not the sensor's noise
        (OpenShoe, the reference implementation of Skog et al., uses 0.01 m/s^2 and 0.1 deg/s
        with gamma = 3e4, i.e. limits of 1.7 m/s^2 and 0.3 rad/s). With gamma below they give
        the limits sqrt(gamma) sigma_a = 1.0 m/s^2 and sqrt(gamma) sigma_w = 0.7 rad/s
        (40 deg/s): above MEMS noise (~0.02 m/s^2, ~0.2 deg/s at 240 Hz), gyro biases
        (~1 deg/s) and accelerometer scale errors at rest; below a moving foot (swing:
        > 5 m/s^2 and > 3 rad/s; pedalling: ~10 m/s^2 of centripetal acceleration). The gyro
        limit is set by real feet: the quietest 0.05 s of a foot-flat phase of the Voisard et
        al. trial 1-1 still turns at 0.1-0.35 rad/s, and the test's sum of squares shares the
        budget with the specific force; at 0.5 rad/s 3 of its 16 left-foot stances got no
        zero-velocity instant, at 0.7 none is missed and none falls in a swing. A foot rocking
        at 0.7 rad/s about a point 0.1 m away moves at 0.07 m/s.
    gamma: the threshold on T_n (dimensionless). Default 2500 (with the sigmas above).
    gravity_mps2: g in the test (m/s^2), unless ``gravity_from_rest`` finds the sensor's own.
    gravity_from_rest: use the accelerometer's reading at rest as g (default True): the median
        of ||y_a|| over the quiet samples (window-RMS angular rate below 0.1 rad/s and
        specific-force scatter below 0.1 m/s^2), when there are at least 0.5 s of them and it
        lies within 10 % of ``gravity_mps2``. A scale error is otherwise charged to every
        sample: the left-foot MTw of the Voisard et al. trials 1-1 and 10-1 reads 10.27 m/s^2
        at rest, (0.46 / sigma_a)^2 = 530 of the 2500 budget, and loses 3 of 16 stances.
    min_stance_s: stationary runs shorter than this (s) are dropped (0 keeps all). Default
        0.06 s: a momentary dip of the statistic in a swing or a pedal stroke (measured: a
        0.046 s dip at 3.2 m/s on a simulated bike) is not a stance; the simulator's running
        foot-flat phases (0.14 s) are detected as ~0.1 s, real foot-flat lasts longer.
    erode_s: shrink every stationary run by this much (s) at both ends (default 0): a positive
        value trades recall for precision (a missed zero-velocity instant costs little, a false
        one pins a moving foot).
    consistency_window_s: window of the gravity-consistency test D_n (module docstring), s;
        0 switches the test off. Default 1.0 s: long against the pedal-stroke changes it must
        see (at 0.25 m/s a 1 s window sees D ~0.4 m/s^2 on the simulated bike), short enough
        that a gyroscope bias of 1 deg/s turns g by only 1 deg in it (D ~0.05 m/s^2).
    consistency_acc_mps2: the limit on D_n (m/s^2). Default 0.2: four times D on a still foot
        (0.05 m/s^2: MTw-class noise and bias over 1 s, simulated and real alike); the median
        D of the real Voisard et al. standing periods is 0.04-0.07 m/s^2.
    consistency_min_run_s: stance runs at least this long (s) get the test. Default 1.0 s:
        longer than any foot-flat phase of gait (~0.1-0.6 s), so walking and running stances
        are decided by SHOE alone; standing, and a pedal at a stop, are tested.
    swing_gyr_radps: the gait-context test (module docstring): a run shorter than
        ``consistency_min_run_s`` is kept only if the foot turns faster than this (rad/s)
        within ``swing_window_s`` of it, or another stance run lies within that distance. Default 3.0 rad/s (170 deg/s): below every swing of the
        real walks (4.5 rad/s at least), above pedalling (1 rad/s simulated, ~2.5 rad/s of
        ankling at 90 rpm). 0 switches the test off.
    swing_window_s: how far before and after a short run the swing is looked for (s).
        Default 0.6 s (a swing is adjacent to its stance; a slow walker's stance edges lie
        within ~0.3 s of the detected run).
    """

    window_s: float = 0.05
    sigma_acc_mps2: float = 0.02
    sigma_gyr_radps: float = 0.014
    gamma: float = 2500.0
    gravity_mps2: float = 9.81
    gravity_from_rest: bool = True
    min_stance_s: float = 0.06
    erode_s: float = 0.0
    consistency_window_s: float = 1.0
    consistency_acc_mps2: float = 0.2
    consistency_min_run_s: float = 1.0
    swing_gyr_radps: float = 3.0
    swing_window_s: float = 0.6
    #: rolling-foot test (``rolling_still``): window-RMS angular rate below ``rolling_gyr_radps``
    #: and window-RMS specific-force deviation below ``rolling_acc_mps2``, each on its own (a
    #: box, where SHOE's single statistic is an ellipse that trades one against the other);
    #: a sample passing it is stationary too. 0 switches it off.
    rolling_gyr_radps: float = 0.0
    rolling_acc_mps2: float = 1.0
    #: ``restore_peeled_next_to_swing``: the ends of a long run that the gravity-consistency test
    #: removed are put back when a swing (``swing_gyr_radps``) lies within ``swing_window_s``
    #: beyond them (a walking foot shifting its weight before its first step); False: as removed
    swing_restores_peeled: bool = True
    #: the minimum run length (s) of the per-sample stance flags that the zero velocity at every
    #: stance sample uses (``terms.stance_samples``; ``min_stance_s`` then applies to the
    #: instants only). Default 0: a 1-5-sample pass of a fast walker's rolling stance counts
    #: (the gait-context test still drops a run with no swing beside it).
    sample_min_stance_s: float = 0.0
    #: the per-stride rule (``every_stance_instants``): between two swings of a foot there is
    #: one stance; where the detector flags no instant in it, the instant of it whose
    #: window-RMS angular rate (``window_s``) is smallest becomes a zero-velocity update too,
    #: with the weaker sigma of ``sigmas.stride_zero_velocity_sigma``. On by default (Voisard et al.
    #: 10-1: 6/16 and 4/15 stances updated without it, 16/16 and 15/15 with it; nothing added on
    #: 1-1, 2-1 or the x-io walks; simulated walks within 0.2 %; docs/real-recordings.md)
    every_stance: bool = True
    #: a swing of the rule: a run of angular rate above ``swing_gyr_radps`` (its dips below the
    #: limit shorter than ``every_stance_swing_merge_s`` merged: a swinging foot's rate passes
    #: through a minimum where its rotation reverses) lasting at least ``every_stance_swing_min_s``
    every_stance_swing_merge_s: float = 0.1
    every_stance_swing_min_s: float = 0.15
    #: the rule's stance: the time between two swings, at most this long (s; longer is standing,
    #: or no gait at all: left to the detector)
    every_stance_max_s: float = 1.5
    #: the rule takes no instant whose window-RMS rate exceeds this (rad/s): a foot turning faster
    #: is not on the ground (Voisard et al. 10-1: its stances' quietest instants <= 1.0 rad/s)
    every_stance_max_gyr_radps: float = 1.5
    #: nor an instant followed within ``every_stance_impact_s`` by a heel strike's jolt, a window-RMS
    #: specific-force deviation from g above ``every_stance_impact_mps2``: a foot in terminal swing
    #: turns as slowly as a rolling stance (Voisard et al. 1-1 and 2-1: 0.4-1.2 rad/s within 0.05 s
    #: of the annotated heel strike) but has its impact (9-15 m/s^2) ahead of it, a foot on the
    #: ground behind it (10-1's chosen instants: < 6 m/s^2 within 0.15 s after them)
    every_stance_impact_mps2: float = 6.0
    every_stance_impact_s: float = 0.15
    #: the same heel-strike guard for the detector's own flags (``impact_ahead``): a stationary
    #: sample followed within ``every_stance_impact_s`` by a window-RMS specific-force deviation
    #: above ``every_stance_impact_mps2`` is terminal swing (a foot that lands was in the air), and
    #: is dropped before the runs are cleaned. Off by default (``docs/real-recordings.md``)
    impact_guard: bool = False
    #: pivot test (``pivot_still``): SHOE's statistic with the angular rate's part about the
    #: window's mean specific force (up) left out, and that part's window RMS below this (rad/s):
    #: a foot turning on the ground about the vertical (a U-turn). Default 1.0 rad/s (Voisard et al.
    #: 2-1 foot_r's U-turn stance turns at 0.6-0.8 rad/s about up; 1.5 and 2 rad/s flag the same
    #: stances; no flag in a swing on any trial; the simulated feet do not pivot). 0 switches it off
    pivot_gyr_radps: float = 1.0

    def __post_init__(self) -> None:
        for name in ("every_stance", "impact_guard"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"must be true or false, got {getattr(self, name)!r}", field=f"stance.{name}")
        for name in ("consistency_acc_mps2",):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and not np.isnan(v)):
                raise InputError(f"must be a positive number (inf: no limit), got {v!r}", field=f"stance.{name}")
        for name in ("window_s", "sigma_acc_mps2", "sigma_gyr_radps", "gamma", "gravity_mps2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise InputError(f"must be a positive number, got {v!r}", field=f"stance.{name}")
        for name in ("min_stance_s", "erode_s", "consistency_window_s", "consistency_min_run_s", "swing_gyr_radps",
                     "swing_window_s", "rolling_gyr_radps", "rolling_acc_mps2", "sample_min_stance_s",
                     "every_stance_swing_merge_s", "every_stance_swing_min_s", "every_stance_max_s",
                     "every_stance_max_gyr_radps", "every_stance_impact_mps2", "every_stance_impact_s", "pivot_gyr_radps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise InputError(f"must be a non-negative number, got {v!r}", field=f"stance.{name}")

    @property
    def acc_limit_mps2(self) -> float:
        """sqrt(gamma) sigma_a: the specific-force deviation alone that reaches the threshold."""
        return float(np.sqrt(self.gamma) * self.sigma_acc_mps2)

    @property
    def gyr_limit_radps(self) -> float:
        """sqrt(gamma) sigma_w: the angular rate alone that reaches the threshold."""
        return float(np.sqrt(self.gamma) * self.sigma_gyr_radps)

    def window_samples(self, rate_hz: float) -> int:
        """W: the odd sample count closest to ``window_s * rate_hz``, at least 3."""
        n = max(3, int(round(self.window_s * rate_hz)))
        return n if n % 2 == 1 else n + 1


def _moving_sum(x: np.ndarray, W: int) -> np.ndarray:
    """Centred moving sum over W (odd) samples along axis 0, edges padded by replication."""
    half = W // 2
    xp = np.concatenate([np.repeat(x[:1], half, axis=0), x, np.repeat(x[-1:], half, axis=0)], axis=0)
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), xp], axis=0), axis=0)
    return c[W:] - c[:-W]


def shoe_statistic(acc_S: np.ndarray, gyr_S: np.ndarray, W: int, cfg: StanceConfig, gravity_mps2: float | None = None
                   ) -> np.ndarray:
    """SHOE test statistic T_n (Skog et al. 2010, eq. 11) per sample, window W centred on n;
    g = ``gravity_mps2``, default ``cfg.gravity_mps2``.

    Uses sum ||y_a - g u||^2 = sum ||y_a||^2 - 2 g u . sum y_a + W g^2 with u = ybar_a/||ybar_a||,
    and u . sum y_a = W ||ybar_a||, so every term is a moving sum.
    """
    acc = np.asarray(acc_S, float)
    gyr = np.asarray(gyr_S, float)
    g = cfg.gravity_mps2 if gravity_mps2 is None else float(gravity_mps2)
    S_a = _moving_sum(acc, W)  # (N, 3)
    S_a2 = _moving_sum(np.sum(acc * acc, axis=1), W)
    S_w2 = _moving_sum(np.sum(gyr * gyr, axis=1), W)
    acc_term = np.maximum(S_a2 - 2.0 * g * np.linalg.norm(S_a, axis=1) + W * g * g, 0.0)
    return (acc_term / cfg.sigma_acc_mps2**2 + S_w2 / cfg.sigma_gyr_radps**2) / W


def rolling_still(acc_S: np.ndarray, gyr_S: np.ndarray, W: int, cfg: StanceConfig, gravity_mps2: float,
                  rms=None) -> np.ndarray:
    """(N,) bool: a foot on the ground that may roll — the window-RMS angular rate below
    ``cfg.rolling_gyr_radps`` and the window-RMS deviation of the specific force from g along
    its mean direction (SHOE's accelerometer term) below ``cfg.rolling_acc_mps2``.

    A foot rolling over its heel or toe turns at up to ~1 rad/s with its sensor nearly
    unaccelerated (Voisard et al. trial 10-1: the quietest 0.05 s of a stance turns at
    0.1-0.9 rad/s with a deviation of 0.2-1.7 m/s^2), which SHOE's joint statistic
    (sqrt(gamma) sigma_w = 0.7 rad/s alone) refuses; a swinging foot exceeds both limits
    (measured: <= 2 swing samples of 31 swings flagged at 1 rad/s and 1 m/s^2). Use it with
    the contact-point zero velocity (``terms.contact_point = "rolling"``): at the sensor point
    a rolling foot's zero-velocity update removes real progression. ``rms``: ``window_rms``'s
    result for these arguments when the caller has it.
    """
    w_rms, a_rms = window_rms(acc_S, gyr_S, W, gravity_mps2) if rms is None else rms
    return (w_rms < cfg.rolling_gyr_radps) & (a_rms < cfg.rolling_acc_mps2)


def pivot_still(acc_S: np.ndarray, gyr_S: np.ndarray, W: int, cfg: StanceConfig, gravity_mps2: float,
                rms=None) -> np.ndarray:
    """(N,) bool: a foot turning on the ground about the vertical — SHOE's test (``shoe_statistic``)
    on the specific force and on the angular rate's *tilt* part (perpendicular to the window's
    mean specific force, i.e. to up), passing, and the window-RMS rate *about* up below
    ``cfg.pivot_gyr_radps``.

    In a U-turn a standing foot spins on its sole (Voisard et al. trial 2-1, foot_r's stance
    16.09-16.73 s: its quietest 0.05 s turns at 0.6-0.8 rad/s about up, <= 0.1 rad/s of tilt,
    0.44-0.54 m/s^2 of deviation), which SHOE's joint budget (0.7 rad/s alone) refuses; a swinging
    foot pitches (its tilt part exceeds SHOE's limit). The sensor of a pivoting foot moves at
    omega x r about the pivot; the turning zero-velocity sigma (``sigmas.zero_velocity_turn_m``)
    grows with the rate and so weakens the update accordingly. ``rms``: ``window_rms``'s result
    for these arguments when the caller has it.
    """
    acc = np.asarray(acc_S, float)
    gyr = np.asarray(gyr_S, float)
    S_a = _moving_sum(acc, W)
    u = S_a / np.maximum(np.linalg.norm(S_a, axis=1), 1e-12)[:, None]
    outer = _moving_sum((gyr[:, :, None] * gyr[:, None, :]).reshape(len(gyr), 9), W).reshape(-1, 3, 3)
    up2 = np.maximum(np.einsum("ni,nij,nj->n", u, outer, u), 0.0)  # sum over the window of (w_k . u_n)^2
    tilt2 = np.maximum(np.trace(outer, axis1=1, axis2=2) - up2, 0.0)
    _, a_rms = window_rms(acc, gyr, W, gravity_mps2) if rms is None else rms
    T = (W * a_rms**2 / cfg.sigma_acc_mps2**2 + tilt2 / cfg.sigma_gyr_radps**2) / W
    return (T < cfg.gamma) & (np.sqrt(up2 / W) < cfg.pivot_gyr_radps)


def window_rms(acc_S: np.ndarray, gyr_S: np.ndarray, W: int, gravity_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,), (N,): the window-RMS angular rate (rad/s) and the window-RMS deviation of the
    specific force from ``gravity_mps2`` along its window mean direction (m/s^2; SHOE's
    accelerometer term), over ``W``-sample windows (``_moving_sum``)."""
    acc = np.asarray(acc_S, float)
    gyr = np.asarray(gyr_S, float)
    g = float(gravity_mps2)
    w_rms = np.sqrt(_moving_sum(np.sum(gyr * gyr, axis=1), W) / W)
    S_a = _moving_sum(acc, W)
    S_a2 = _moving_sum(np.sum(acc * acc, axis=1), W)
    a_rms = np.sqrt(np.maximum(S_a2 - 2.0 * g * np.linalg.norm(S_a, axis=1) + W * g * g, 0.0) / W)
    return w_rms, a_rms


#: quiet-sample limits of ``rest_gravity_mps2``: window-RMS angular rate (rad/s), specific-force
#: scatter about its window mean (m/s^2), the least quiet time (s), the accepted relative deviation
REST_GYR_RADPS = 0.1
REST_ACC_SCATTER_MPS2 = 0.1
REST_MIN_S = 0.5
REST_MAX_REL_DEV = 0.1


def rest_gravity_mps2(acc_S: np.ndarray, gyr_S: np.ndarray, W: int, rate_hz: float, nominal_mps2: float) -> float:
    """The accelerometer's ||y_a|| at rest (m/s^2): its median over the quiet samples (limits
    above, over windows of W samples), or ``nominal_mps2`` when there are fewer than
    ``REST_MIN_S`` of them or the median is more than ``REST_MAX_REL_DEV`` off."""
    acc = np.asarray(acc_S, float)
    gyr = np.asarray(gyr_S, float)
    w_rms = np.sqrt(_moving_sum(np.sum(gyr * gyr, axis=1), W) / W)
    mean = _moving_sum(acc, W) / W
    scatter = np.sqrt(np.maximum(_moving_sum(np.sum(acc * acc, axis=1), W) / W - np.sum(mean * mean, axis=1), 0.0))
    quiet = (w_rms < REST_GYR_RADPS) & (scatter < REST_ACC_SCATTER_MPS2)
    if np.sum(quiet) < REST_MIN_S * rate_hz:
        return float(nominal_mps2)
    g = float(np.median(np.linalg.norm(acc[quiet], axis=1)))
    return g if abs(g / nominal_mps2 - 1.0) <= REST_MAX_REL_DEV else float(nominal_mps2)


def true_runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the True runs of a boolean array."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def clean_runs(t_s: np.ndarray, mask: np.ndarray, min_duration_s: float, erode_s: float = 0.0) -> np.ndarray:
    """Erode True runs by ``erode_s`` at both ends, then drop runs shorter than ``min_duration_s``."""
    out = np.zeros_like(mask, dtype=bool)
    starts, ends = true_runs(mask)
    for a, b in zip(starts, ends):
        ta, tb = t_s[a] + erode_s, t_s[b - 1] - erode_s
        if tb - ta + 1e-12 < min_duration_s or tb < ta:
            continue
        out[np.searchsorted(t_s, ta - 1e-12) : np.searchsorted(t_s, tb + 1e-12, side="right")] = True
    return out


def gyro_frame_specific_force(t_s: np.ndarray, acc_S: np.ndarray, gyr_S: np.ndarray) -> np.ndarray:
    """(N, 3) f_W,n = R_WS,n y_a,n: the specific force rotated into the sensor frame at the first
    sample by the integrated gyroscope, R_WS,n = Exp(y_w,0 dt_0) ... Exp(y_w,n-1 dt_n-1).

    The products are formed as a parallel prefix product (Hillis-Steele, log2 N vectorised
    quaternion products, Hamilton convention of ``models.rotations``). Zero-order hold of the
    rate over each sample interval: the test only compares f_W within ~1 s, where the
    integration error (< 1e-3 rad at 5 rad/s and 100 Hz per interval, systematic only in
    coning) is far below its 0.2 m/s^2 (1.2 deg) limit.
    """
    t = np.asarray(t_s, float)
    gyr = np.asarray(gyr_S, float)
    q = np.empty((len(t), 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    q[1:] = quat_exp(gyr[:-1] * np.diff(t)[:, None])
    n = 1
    while n < len(q):
        q[n:] = quat_mul(q[:-n], q[n:])  # the right side is evaluated before the assignment
        n *= 2
    return quat_rotate(quat_normalize(q), np.asarray(acc_S, float))


def clipped_window_deviation(f_W: np.ndarray, mask: np.ndarray, half_width: int) -> np.ndarray:
    """(N,) D_n: RMS deviation of ``f_W`` from its mean over samples n-h..n+h clipped to the True
    run of ``mask`` containing n (NaN outside runs). Cumulative sums: O(N)."""
    N = len(mask)
    idx = np.arange(N)
    run_lo = np.zeros(N, np.int64)
    run_hi = np.zeros(N, np.int64)
    for a, b in zip(*true_runs(mask)):
        run_lo[a:b] = a
        run_hi[a:b] = b
    lo = np.maximum(idx - half_width, run_lo)
    hi = np.minimum(idx + half_width + 1, run_hi)
    c1 = np.vstack([np.zeros((1, 3)), np.cumsum(f_W, axis=0)])
    c2 = np.r_[0.0, np.cumsum(np.sum(f_W * f_W, axis=1))]
    n = np.maximum(hi - lo, 1)
    mean = (c1[hi] - c1[lo]) / n[:, None]
    # E|f|^2 - |E f|^2 cancels catastrophically for |f| ~ 9.8 and D ~ 0.05 only below ~1e-6 m/s^2
    d = np.sqrt(np.maximum((c2[hi] - c2[lo]) / n - np.sum(mean * mean, axis=1), 0.0))
    d[~mask] = np.nan
    return d


def gravity_consistent(t_s: np.ndarray, f_W: np.ndarray, still: np.ndarray, cfg: StanceConfig, rate_hz: float,
                       max_rounds: int = 200) -> np.ndarray:
    """Peel the stance runs of at least ``cfg.consistency_min_run_s`` back to where D_n <=
    ``cfg.consistency_acc_mps2`` (module docstring); shorter runs are kept as they are."""
    still = still.copy()
    h = max(1, int(round(0.5 * cfg.consistency_window_s * rate_hz)))
    t = np.asarray(t_s, float)
    tested = np.zeros(len(still), bool)
    for a, b in zip(*true_runs(still)):
        if t[b - 1] - t[a] + 1e-12 >= cfg.consistency_min_run_s:
            tested[a:b] = True
    for _ in range(max_rounds):
        m = still & tested
        if not m.any():
            break
        bad = m & (clipped_window_deviation(f_W, m, h) > cfg.consistency_acc_mps2)
        if not bad.any():
            break
        still &= ~bad
    return still


def restore_peeled_next_to_swing(t_s: np.ndarray, gyr_S: np.ndarray, shoe: np.ndarray, peeled: np.ndarray,
                                 cfg: StanceConfig) -> np.ndarray:
    """Put back the end of a long stance run that the gravity-consistency test removed when a
    swing (angular rate above ``cfg.swing_gyr_radps``) follows within ``cfg.swing_window_s`` of
    the run's end, and likewise its start when a swing precedes it (module docstring).

    ``shoe``: the runs before the test, ``peeled``: after it. A walking foot shifts its weight
    before its first step and settles after its last: the specific force wobbles about gravity
    (x-io short_walk, the 1.4 s before the first step: D 0.37-0.54 m/s^2, turning at 4-25
    deg/s, mean of f_W unchanged) while the foot stays where it is; a pedal starting to turn is
    not followed by a swing (pedalling: 1-2.5 rad/s), so the bike's stops keep their trimmed
    ends."""
    if not (cfg.swing_gyr_radps > 0):
        return peeled
    t = np.asarray(t_s, float)
    fast = np.linalg.norm(np.asarray(gyr_S, float), axis=1) > cfg.swing_gyr_radps
    c_fast = np.r_[0, np.cumsum(fast)]
    out = peeled.copy()
    for a, b in zip(*true_runs(shoe)):
        if t[b - 1] - t[a] + 1e-12 < cfg.consistency_min_run_s or peeled[a:b].all():
            continue
        kept = np.flatnonzero(peeled[a:b])
        lo_keep, hi_keep = (a + kept[0], a + kept[-1] + 1) if len(kept) else (a, b)
        after = np.searchsorted(t, t[b - 1] + cfg.swing_window_s + 1e-12, side="right")
        before = np.searchsorted(t, t[a] - cfg.swing_window_s - 1e-12)
        if c_fast[after] - c_fast[b] > 0:
            out[hi_keep if len(kept) else a : b] = True
        if c_fast[a] - c_fast[before] > 0:
            out[a : lo_keep if len(kept) else b] = True
    return out


def gait_context(t_s: np.ndarray, gyr_S: np.ndarray, still: np.ndarray, cfg: StanceConfig) -> np.ndarray:
    """Drop the stance runs shorter than ``cfg.consistency_min_run_s`` with neither a swing
    (angular rate above ``cfg.swing_gyr_radps``) nor another stance run within
    ``cfg.swing_window_s`` of them (module docstring)."""
    if not (cfg.swing_gyr_radps > 0):
        return still
    t = np.asarray(t_s, float)
    fast = np.linalg.norm(np.asarray(gyr_S, float), axis=1) > cfg.swing_gyr_radps
    c_fast = np.r_[0, np.cumsum(fast)]
    c_still = np.r_[0, np.cumsum(still)]
    out = still.copy()
    for a, b in zip(*true_runs(still)):
        if t[b - 1] - t[a] + 1e-12 >= cfg.consistency_min_run_s:
            continue
        lo = np.searchsorted(t, t[a] - cfg.swing_window_s - 1e-12)
        hi = np.searchsorted(t, t[b - 1] + cfg.swing_window_s + 1e-12, side="right")
        other_still = (c_still[hi] - c_still[lo]) - (b - a)
        if c_fast[hi] - c_fast[lo] == 0 and other_still == 0:
            out[a:b] = False
    return out


def detect_stance_samples(stream: ImuStream, cfg: StanceConfig | None = None, min_stance_s: float | None = None) -> np.ndarray:
    """(N,) bool: the SHOE decision T_n < gamma at every sample of ``stream`` (g the sensor's
    reading at rest with ``gravity_from_rest``), runs shorter than ``min_stance_s`` dropped, long runs peeled by the
    gravity-consistency test, short runs without a swing beside them dropped (gait context), then eroded.
    ``min_stance_s`` given replaces the configuration's (the per-sample flags of the zero velocity
    at every stance sample use ``cfg.sample_min_stance_s``)."""
    cfg = cfg or StanceConfig()
    if min_stance_s is not None:
        cfg = dataclasses.replace(cfg, min_stance_s=float(min_stance_s))
    t = np.asarray(stream.t_s, float)
    if len(t) < 3:
        raise InputError("stance detection needs at least 3 samples", field=f"/imu/{stream.name}/t_s")
    W = cfg.window_samples(stream.rate_hz)
    g = cfg.gravity_mps2
    if cfg.gravity_from_rest:
        g = rest_gravity_mps2(stream.acc_S, stream.gyr_S, W, stream.rate_hz, cfg.gravity_mps2)
    T = shoe_statistic(stream.acc_S, stream.gyr_S, W, cfg, g)
    still = T < cfg.gamma
    # the window-RMS rate and specific-force deviation, once for the tests that use them
    rms = (window_rms(stream.acc_S, stream.gyr_S, W, g)
           if cfg.rolling_gyr_radps > 0 or cfg.pivot_gyr_radps > 0 or cfg.impact_guard else None)
    if cfg.rolling_gyr_radps > 0:
        still |= rolling_still(stream.acc_S, stream.gyr_S, W, cfg, g, rms=rms)
    if cfg.pivot_gyr_radps > 0:
        still |= pivot_still(stream.acc_S, stream.gyr_S, W, cfg, g, rms=rms)
    if cfg.min_stance_s > 0:
        still = clean_runs(t, still, cfg.min_stance_s)
    if cfg.consistency_window_s > 0 and np.isfinite(cfg.consistency_acc_mps2) and still.any():
        f_W = gyro_frame_specific_force(t, stream.acc_S, stream.gyr_S)
        shoe = still
        still = gravity_consistent(t, f_W, still, cfg, stream.rate_hz)
        if cfg.swing_restores_peeled:
            still = restore_peeled_next_to_swing(t, stream.gyr_S, shoe, still, cfg)
    if still.any():
        still = gait_context(t, stream.gyr_S, still, cfg)
    if cfg.impact_guard and still.any():
        still &= ~impact_ahead(t, rms[1], cfg.every_stance_impact_mps2, cfg.every_stance_impact_s)
    if cfg.min_stance_s > 0 or cfg.erode_s > 0 or cfg.impact_guard:
        still = clean_runs(t, still, cfg.min_stance_s, cfg.erode_s)
    return still


def impact_ahead(t_s: np.ndarray, a_rms: np.ndarray, limit_mps2: float, horizon_s: float) -> np.ndarray:
    """(N,) bool: a sample followed within ``horizon_s`` (the samples after it up to t + horizon_s)
    by one whose window-RMS specific-force deviation ``a_rms`` exceeds ``limit_mps2``: a heel
    strike's jolt lies ahead, so the foot is still in the air (``StanceConfig.impact_guard``: the
    test the per-stride rule's guard makes at its instants, ``every_stance_instants``)."""
    t = np.asarray(t_s, float)
    c = np.r_[0, np.cumsum(np.asarray(a_rms, float) > limit_mps2)]
    hi = np.searchsorted(t, t + horizon_s + 1e-12, side="right")
    return c[hi] - c[np.arange(1, len(t) + 1)] > 0


def swing_runs(t_s: np.ndarray, gyr_S: np.ndarray, cfg: StanceConfig) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) sample indices of the swings of the per-stride rule: runs of
    angular rate above ``cfg.swing_gyr_radps``, merged across dips shorter than
    ``cfg.every_stance_swing_merge_s``, kept when at least ``cfg.every_stance_swing_min_s`` long."""
    t = np.asarray(t_s, float)
    fast = np.linalg.norm(np.asarray(gyr_S, float), axis=1) > cfg.swing_gyr_radps
    a, b = true_runs(fast)
    if len(a) == 0:
        return a, b
    keep = np.r_[True, t[a[1:]] - t[b[:-1] - 1] >= cfg.every_stance_swing_merge_s]  # a run that starts a swing
    starts = a[keep]
    ends = np.r_[b[np.flatnonzero(keep)[1:] - 1], b[-1]]
    long = t[ends - 1] - t[starts] + 1e-12 >= cfg.every_stance_swing_min_s
    return starts[long], ends[long]


def every_stance_instants(t_s: np.ndarray, acc_S: np.ndarray, gyr_S: np.ndarray, flags_k: np.ndarray,
                          t_proc: np.ndarray, cfg: StanceConfig, rate_hz: float, gravity_mps2: float) -> np.ndarray:
    """(K+1,) bool: the instants the per-stride rule adds (``StanceConfig.every_stance``).

    Gait alternates stance and swing, so between the end of one swing and the start of the next
    (``swing_runs``, at most ``cfg.every_stance_max_s`` apart) the foot is on the ground once.
    Where none of the instants ``t_proc`` strictly between them is flagged (``flags_k``), the one
    whose angular rate, RMS over the detector's window (``window_s``) centred on the sample
    nearest it, is smallest is added. Candidates are only instants turning at most
    ``cfg.every_stance_max_gyr_radps`` and with no heel-strike jolt ahead of them: the window-RMS
    deviation of the specific force from ``gravity_mps2`` along its mean direction (SHOE's
    accelerometer term) stays below ``cfg.every_stance_impact_mps2`` over the samples up to
    ``cfg.every_stance_impact_s`` after the instant (a foot in terminal swing turns as slowly as
    a rolling stance). ``t_s`` on the clock of ``t_proc``. A fast walker's foot rolls through its
    stance without a still moment (Voisard et al. trial 10-1: 0.46-0.55 rad/s at the quietest
    0.05 s); the update it gets has the weaker sigma of ``sigmas.stride_zero_velocity_sigma``."""
    t = np.asarray(t_s, float)
    tk = np.asarray(t_proc, float)
    flags = np.asarray(flags_k, bool)
    added = np.zeros(len(tk), bool)
    starts, ends = swing_runs(t, gyr_S, cfg)
    if len(starts) < 2:
        return added
    w_rms, a_rms = window_rms(acc_S, gyr_S, cfg.window_samples(rate_hz), gravity_mps2)
    near = np.clip(np.searchsorted(t, tk), 0, len(t) - 1)
    prev = np.clip(near - 1, 0, len(t) - 1)
    near = np.where(np.abs(t[prev] - tk) < np.abs(t[near] - tk), prev, near)
    lo_i = np.searchsorted(t, tk, side="right")
    hi_i = np.searchsorted(t, tk + cfg.every_stance_impact_s + 1e-12, side="right")
    for e, a in zip(ends[:-1], starts[1:]):
        t_lo, t_hi = t[e - 1], t[a]
        if t_hi - t_lo > cfg.every_stance_max_s:
            continue
        ks = np.flatnonzero((tk > t_lo) & (tk < t_hi))
        if len(ks) == 0 or flags[ks].any():
            continue
        ok = [k for k in ks if w_rms[near[k]] <= cfg.every_stance_max_gyr_radps
              and a_rms[lo_i[k]:hi_i[k]].max(initial=0.0) <= cfg.every_stance_impact_mps2]
        if ok:
            added[ok[int(np.argmin(w_rms[near[ok]]))]] = True
    return added


def samples_to_instants(t_samples: np.ndarray, flags: np.ndarray, t_proc: np.ndarray) -> np.ndarray:
    """Per-sample flags -> per-instant flags: True at t_k iff the samples bracketing t_k are True.

    When t_k is a sample time both brackets are that sample. Instants outside the samples
    take the first/last sample's flag.
    """
    t = np.asarray(t_samples, float)
    f = np.asarray(flags, bool)
    tk = np.asarray(t_proc, float)
    i1 = np.clip(np.searchsorted(t, tk - 1e-9, side="left"), 0, len(t) - 1)  # first sample >= t_k
    i0 = np.clip(np.searchsorted(t, tk + 1e-9, side="right") - 1, 0, len(t) - 1)  # last sample <= t_k
    return f[i0] & f[i1]


def detect_stance(
    stream: ImuStream, t_proc: np.ndarray, cfg: StanceConfig | None = None, t_offset_s: float = 0.0
) -> np.ndarray:
    """(K+1,) bool: the foot is stationary at processing instant t_k (session clock).

    Stationary at t_k means: the sample-rate SHOE decisions of the samples bracketing t_k are
    both stationary (``samples_to_instants``). ``t_offset_s`` maps the stream's clock onto the
    session clock.
    """
    return detect_stance_instants(stream, t_proc, cfg, t_offset_s)[0]


def detect_stance_instants(stream: ImuStream, t_proc: np.ndarray, cfg: StanceConfig | None = None,
                           t_offset_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(flags, added)``, each (K+1,) bool: ``detect_stance``'s flags, and which of them the
    per-stride rule added (``StanceConfig.every_stance``; all False when it is off)."""
    cfg = cfg or StanceConfig()
    still = detect_stance_samples(stream, cfg)
    t = np.asarray(stream.t_s, float) + t_offset_s
    flags = samples_to_instants(t, still, t_proc)
    added = np.zeros(len(flags), bool)
    if cfg.every_stance and cfg.swing_gyr_radps > 0:
        W = cfg.window_samples(stream.rate_hz)
        g = cfg.gravity_mps2
        if cfg.gravity_from_rest:
            g = rest_gravity_mps2(stream.acc_S, stream.gyr_S, W, stream.rate_hz, cfg.gravity_mps2)
        added = every_stance_instants(t, stream.acc_S, stream.gyr_S, flags, t_proc, cfg, stream.rate_hz, g)
    return flags | added, added


@dataclass(frozen=True)
class StanceAgreement:
    """Zero-velocity flags against annotated swings (the two figures a navigation filter needs).

    stances: annotated stances inside the counted span (heel strike of one swing to the toe-off
    of the next); stances_with_zupt: those with at least one flagged time inside (edges
    included); share_stances_with_zupt = their ratio. flagged: flagged times inside the span;
    flagged_in_swing: those strictly inside an annotated swing (toe-off < t < heel-strike);
    share_flagged_in_swing = their ratio (0 when nothing is flagged).
    """

    stances: int
    stances_with_zupt: int
    share_stances_with_zupt: float
    flagged: int
    flagged_in_swing: int
    share_flagged_in_swing: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def stance_agreement(t_s: np.ndarray, flags: np.ndarray, swings_s: np.ndarray, span_s: tuple[float, float]) -> StanceAgreement:
    """Compare per-time zero-velocity ``flags`` at ``t_s`` (samples or processing instants, same
    clock as the events) with annotated swings ``swings_s`` (M, 2) [toe-off, heel-strike] (s),
    counting only times within ``span_s`` (e.g. the annotated trial)."""
    t = np.asarray(t_s, float)
    f = np.asarray(flags, bool)
    sw = np.asarray(swings_s, float).reshape(-1, 2)
    if t.shape != f.shape:
        raise InputError(f"flags {f.shape} do not match times {t.shape}", field="stance_agreement.flags")
    lo, hi = float(span_s[0]), float(span_s[1])
    inside = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    stances = [(b, a) for b, a in zip(sw[:-1, 1], sw[1:, 0]) if b >= lo - 1e-9 and a <= hi + 1e-9]
    hit = sum(bool(np.any(f & (t >= b - 1e-9) & (t <= a + 1e-9))) for b, a in stances)
    in_swing = np.zeros(len(t), bool)
    for a, b in sw:
        in_swing |= (t > a + 1e-9) & (t < b - 1e-9)
    n_flag = int(np.sum(f & inside))
    n_bad = int(np.sum(f & inside & in_swing))
    return StanceAgreement(
        stances=len(stances),
        stances_with_zupt=int(hit),
        share_stances_with_zupt=hit / len(stances) if stances else float("nan"),
        flagged=n_flag,
        flagged_in_swing=n_bad,
        share_flagged_in_swing=n_bad / n_flag if n_flag else 0.0,
    )
