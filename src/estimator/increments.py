"""IMU samples -> processing-rate increments dq, dv, dp with bias Jacobians (thesis eq. 2.2, 2.4).

The estimator's dynamics model (eq. 2.4) between processing instants t_k and t_{k+1} = t_k + T:

    p_{k+1} = p_k + T v_k + R_k dp + T^2/2 g_L,
    v_{k+1} = v_k + R_k dv + T g_L,
    q_{k+1} = q_k ⊗ dq,

with R_k = R(q_LS(t_k)) and the increments preintegrated in the sensor frame S_k at t_k
(Lupton & Sukkarieh 2012, Forster et al. 2017), tau in [0, T]:

    dR(tau)' = dR(tau) [omega_S(tau) - bw_lin]x,                   dR(0) = I, dq = q(dR(T)),
    dv = int_0^T dR(tau) (f_S(tau) - ba_lin) dtau,
    dp = int_0^T (T - tau) dR(tau) (f_S(tau) - ba_lin) dtau.

Bias corrections are first order with right perturbations (Forster et al. 2017, eq. 44):
``dq(b) = dq ⊗ Exp(J_q_bw (b_w - bw_lin))``, ``dv(b) = dv + J_v_bw db_w + J_v_ba db_a``,
``dp(b) = dp + J_p_bw db_w + J_p_ba db_a``. With theta(tau) = J_R(tau) db_w the right
perturbation of dR(tau), the Jacobians obey the linear ODEs

    J_R'   = -[omega_S - bw_lin]x J_R - I,          J_q_bw = J_R(T),
    J_v_bw' = -dR [f_S - ba_lin]x J_R,              J_v_ba' = -dR,
    J_p_bw' = J_v_bw,                               J_p_ba' = J_v_ba.

Integration scheme (why not Savage's two-sample formulas verbatim): Savage (1998) assumes
the sensor delivers *integrated* increments (delta-theta, delta-v) per sample; our streams
hold *instantaneous* samples (``ImuStream`` docstring), processing boundaries fall between
samples, and the number of samples per interval varies (x-io data is ~397.4 Hz with jitter).
So we take the signals as piecewise linear between samples (the thesis' "linearity between
the samples", section 2.2.1), split every interval at the sample times into sub-intervals on
which omega_S and f_S are exactly linear, and integrate the ODEs above exactly as written —
attitude, velocity, position and all five Jacobians together — with one classical RK4 step per
sub-interval. That is the "equivalent higher-order integration" of the interpolated samples:
the coning term (1/2 alpha x omega) and the sculling terms that Savage's algorithms add to a
first-order sum are contained in the ODE solution, to 4th order in the sub-step (local error
O((|omega| h)^5), ~1e-8 rad per step at 10 rad/s and 240 Hz), and the Jacobians are those of
the same discrete scheme's continuous limit. The computation is vectorised across all
intervals: the Python loop runs over the (at most ~25-45) sub-intervals of one interval,
shorter intervals are padded with zero-length sub-intervals (an RK4 step of length 0 is the
identity).

Units: s, rad/s, m/s^2, m/s, m; quaternions Hamilton, scalar first (``gnssmocap.models.frames``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.io.session import ImuStream, Session
from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize, skew

#: processing instants may lie this far (s) outside the samples (float round-off of a grid)
_TIME_TOL_S = 1e-6


@dataclass
class Increments:
    """Preintegrated IMU increments of one sensor on the processing grid.

    t_s: (K+1,) processing instants (session clock, s); T_s: nominal interval (s).
    dq: (K, 4) unit quaternion q_{S_k S_{k+1}}; dv: (K, 3) m/s and dp: (K, 3) m, in the sensor
    frame at t_k, computed with the samples minus ``bw_lin`` (3,) rad/s and ``ba_lin`` (3,) m/s^2.
    J_q_bw (rad per rad/s), J_v_bw, J_v_ba, J_p_bw, J_p_ba: (K, 3, 3) first-order bias
    Jacobians (right perturbation, module docstring).
    omega_S: (K+1, 3) rad/s and f_S: (K+1, 3) m/s^2, measured (raw, bias not removed) values
    at each instant, interpolated like the integration (cubic by default). n_samples: (K,) samples with t_k <= t_i < t_{k+1}.
    dt_s: (K,) actual interval lengths t_{k+1} - t_k (s); equal to T_s on a uniform grid.
    """

    t_s: np.ndarray
    T_s: float
    dq: np.ndarray
    dv: np.ndarray
    dp: np.ndarray
    bw_lin: np.ndarray
    ba_lin: np.ndarray
    J_q_bw: np.ndarray
    J_v_bw: np.ndarray
    J_v_ba: np.ndarray
    J_p_bw: np.ndarray
    J_p_ba: np.ndarray
    omega_S: np.ndarray
    f_S: np.ndarray
    n_samples: np.ndarray
    dt_s: np.ndarray

    @property
    def K(self) -> int:
        """Number of intervals."""
        return int(self.dq.shape[0])

    def corrected(self, bw: np.ndarray, ba: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Increments (dq, dv, dp) for constant biases ``bw`` (rad/s), ``ba`` (m/s^2), first order.

        ``bw`` may be (3,) or (K, 3) (a bias per interval). The estimator does the same
        symbolically; this numpy version serves initial guesses and tests.
        """
        dbw = np.broadcast_to(np.asarray(bw, float) - self.bw_lin, (self.K, 3))
        dba = np.broadcast_to(np.asarray(ba, float) - self.ba_lin, (self.K, 3))
        dq = quat_normalize(quat_mul(self.dq, quat_exp(np.einsum("kij,kj->ki", self.J_q_bw, dbw))))
        dv = self.dv + np.einsum("kij,kj->ki", self.J_v_bw, dbw) + np.einsum("kij,kj->ki", self.J_v_ba, dba)
        dp = self.dp + np.einsum("kij,kj->ki", self.J_p_bw, dbw) + np.einsum("kij,kj->ki", self.J_p_ba, dba)
        return dq, dv, dp


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """R(q) for (K, 4) quaternions that are only approximately unit (RK4 stages).

    Uses the homogeneous form divided by |q|^2, so an RK4 stage quaternion that has drifted
    off the unit sphere by O(h^5) still gives an exact rotation.
    """
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    n2 = w * w + x * x + y * y + z * z
    s = 2.0 / n2
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - s * (y * y + z * z)
    R[:, 0, 1] = s * (x * y - w * z)
    R[:, 0, 2] = s * (x * z + w * y)
    R[:, 1, 0] = s * (x * y + w * z)
    R[:, 1, 1] = 1 - s * (x * x + z * z)
    R[:, 1, 2] = s * (y * z - w * x)
    R[:, 2, 0] = s * (x * z - w * y)
    R[:, 2, 1] = s * (y * z + w * x)
    R[:, 2, 2] = 1 - s * (x * x + y * y)
    return R


def _qdot(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """1/2 q ⊗ (0, w) for (K, 4) q and (K, 3) w."""
    qw, qx, qy, qz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    return 0.5 * np.stack(
        [
            -qx * wx - qy * wy - qz * wz,
            qw * wx + qy * wz - qz * wy,
            qw * wy - qx * wz + qz * wx,
            qw * wz + qx * wy - qy * wx,
        ],
        axis=1,
    )


_EYE3 = np.eye(3)


def _deriv(state: tuple[np.ndarray, ...], w: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, ...]:
    """Right-hand side of the preintegration + Jacobian ODEs (module docstring)."""
    q, v, _p, JR, Jvw, Jva, _Jpw, _Jpa = state
    R = _quat_to_matrix(q)
    RSf = R @ skew(f)
    return (
        _qdot(q, w),
        np.einsum("kij,kj->ki", R, f),
        v,
        -(skew(w) @ JR) - _EYE3,
        -(RSf @ JR),
        -R,
        Jvw,
        Jva,
    )


def _rk4_step(state, h, w0, wm, w1, f0, fm, f1):
    """One classical RK4 step of length h (K,) given the inputs at the start, middle and end."""
    hh = h[:, None]
    h3 = h[:, None, None]

    def axpy(s, d, c):
        return tuple(si + (c * (hh if si.ndim == 2 else h3)) * di for si, di in zip(s, d))

    k1 = _deriv(state, w0, f0)
    k2 = _deriv(axpy(state, k1, 0.5), wm, fm)
    k3 = _deriv(axpy(state, k2, 0.5), wm, fm)
    k4 = _deriv(axpy(state, k3, 1.0), w1, f1)
    out = []
    for s, a, b, c, d in zip(state, k1, k2, k3, k4):
        hs = hh if s.ndim == 2 else h3
        out.append(s + hs / 6.0 * (a + 2.0 * b + 2.0 * c + d))
    q = out[0]
    out[0] = q / np.linalg.norm(q, axis=1, keepdims=True)
    return tuple(out)


def interpolate_samples(t_query: np.ndarray, t: np.ndarray, y: np.ndarray, order: str = "cubic") -> np.ndarray:
    """Interpolate (N, 3) samples ``y`` at times ``t_query`` (any shape) -> (..., 3).

    ``"linear"``: piecewise linear. ``"cubic"``: on each sample interval [t_i, t_i+1] the
    Lagrange cubic through the samples i-1 .. i+2 (the stencil shifted inwards at the ends;
    non-uniform spacing allowed). It passes through every sample and is continuous; its
    error is O(h^4 |y^(4)|) instead of O(h^2 |y''|). Queries are clamped to [t_0, t_N-1].
    """
    flat = np.clip(t_query.ravel(), t[0], t[-1])
    n = len(t)
    if order == "linear" or n < 4:
        out = np.stack([np.interp(flat, t, y[:, i]) for i in range(y.shape[1])], axis=-1)
        return out.reshape(t_query.shape + (y.shape[1],))
    i = np.clip(np.searchsorted(t, flat, side="right") - 1, 0, n - 2)
    s = np.clip(i - 1, 0, n - 4)
    nodes = s[:, None] + np.arange(4)[None, :]  # (Q, 4) stencil indices
    tn = t[nodes]
    x = flat
    wts = np.ones((len(flat), 4))
    for a in range(4):
        for b in range(4):
            if a != b:
                wts[:, a] *= (x - tn[:, b]) / (tn[:, a] - tn[:, b])
    out = np.einsum("qa,qac->qc", wts, y[nodes])
    return out.reshape(t_query.shape + (y.shape[1],))


def _check_stream(stream: ImuStream) -> None:
    where = f"/imu/{stream.name}"
    t = np.asarray(stream.t_s, float)
    if t.ndim != 1 or len(t) < 2:
        raise InputError("an IMU stream needs at least 2 samples", field=f"{where}/t_s")
    if not np.all(np.isfinite(t)):
        raise InputError("sample times are not finite", field=f"{where}/t_s")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise InputError(f"time is not strictly increasing at sample {bad[0] + 1}", field=f"{where}/t_s")
    for name in ("acc_S", "gyr_S"):
        a = np.asarray(getattr(stream, name), float)
        if a.shape != (len(t), 3):
            raise InputError(f"shape {a.shape}, expected ({len(t)}, 3)", field=f"{where}/{name}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"non-finite value at sample {np.flatnonzero(~np.isfinite(a).all(1))[0]}", field=f"{where}/{name}")


def _check_grid(stream: ImuStream, t_proc: np.ndarray, t_offset_s: float, interpolation: str) -> tuple[np.ndarray, np.ndarray]:
    if interpolation not in ("cubic", "linear"):
        raise InputError(f"interpolation must be 'cubic' or 'linear', got {interpolation!r}", field="interpolation")
    _check_stream(stream)
    t = np.asarray(stream.t_s, float) + float(t_offset_s)
    tk = np.asarray(t_proc, float)
    if tk.ndim != 1 or len(tk) < 2 or np.any(np.diff(tk) <= 0):
        raise InputError("processing instants must be a strictly increasing (K+1,) array with K >= 1", field="t_proc")
    if tk[0] < t[0] - _TIME_TOL_S or tk[-1] > t[-1] + _TIME_TOL_S:
        raise InputError(
            f"processing instants [{tk[0]:.6f}, {tk[-1]:.6f}] s reach outside the samples "
            f"[{t[0]:.6f}, {t[-1]:.6f}] s",
            field=f"/imu/{stream.name}/t_s",
        )
    return t, tk


def _preintegrate(t, tk, gyr, acc, bw, ba, interpolation, sample_mask=None):
    """The scheme of the module docstring over every interval [t_k, t_k+1] at once.

    Returns the final state (dq, dv, dp, J_R, J_v_bw, J_v_ba, J_p_bw, J_p_ba) and, with
    ``sample_mask`` (N,) bool over the samples, the sums over the masked samples strictly
    inside each interval of (count, tau, dv(tau), J_v_bw(tau), J_v_ba(tau), |omega - bw|,
    dR(tau), dR(tau) [omega - bw]x), and dq at the middle one: the velocity increment from t_k to each such sample and
    what turns a lever arm's rate into L (``StanceSampleMeans``)."""
    K = len(tk) - 1
    t0k, t1k = tk[:-1], tk[1:]
    # Samples strictly inside each interval are the inner breakpoints.
    lo = np.searchsorted(t, t0k, side="right")
    hi = np.searchsorted(t, t1k, side="left")
    n_in = np.maximum(hi - lo, 0)
    n_max = int(n_in.max()) if K else 0
    m = np.arange(n_max)
    idx = np.minimum(lo[:, None] + m[None, :], len(t) - 1)
    inner = m[None, :] < n_in[:, None]
    B = np.empty((K, n_max + 2))
    B[:, 0] = t0k
    B[:, 1:-1] = np.where(inner, t[idx], t1k[:, None])
    B[:, -1] = t1k
    # Signal values at the breakpoints (the samples themselves at sample times) and at the
    # sub-interval midpoints (RK4's middle stages).
    Mid = 0.5 * (B[:, :-1] + B[:, 1:])
    W = interpolate_samples(B, t, gyr, interpolation) - bw  # (K, n_max+2, 3)
    F = interpolate_samples(B, t, acc, interpolation) - ba
    Wm = interpolate_samples(Mid, t, gyr, interpolation) - bw  # (K, n_max+1, 3)
    Fm = interpolate_samples(Mid, t, acc, interpolation) - ba

    state = (
        np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (K, 1)),
        np.zeros((K, 3)),
        np.zeros((K, 3)),
        np.zeros((K, 3, 3)),
        np.zeros((K, 3, 3)),
        np.zeros((K, 3, 3)),
        np.zeros((K, 3, 3)),
        np.zeros((K, 3, 3)),
    )
    sums = None
    if sample_mask is not None:
        sel = inner & np.asarray(sample_mask, bool)[idx]  # (K, n_max): masked inner samples
        sums = [np.zeros(K), np.zeros(K), np.zeros((K, 3)), np.zeros((K, 3, 3)), np.zeros((K, 3, 3)), np.zeros(K),
                np.zeros((K, 3, 3)), np.zeros((K, 3, 3)), np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (K, 1))]
        half = (sel.sum(axis=1) + 1) // 2  # the middle stance sample of each interval
    for j in range(n_max + 1):
        # dp is integrated as p' = v from p(0) = 0, which is the (T - tau)-weighted integral of
        # the docstring; zero-length (padding) steps leave the state unchanged.
        h = B[:, j + 1] - B[:, j]
        state = _rk4_step(state, h, W[:, j], Wm[:, j], W[:, j + 1], F[:, j], Fm[:, j], F[:, j + 1])
        if sums is not None and j < n_max:  # the state is now at the inner sample j
            w = sel[:, j].astype(float)
            sums[0] += w
            sums[1] += w * (B[:, j + 1] - t0k)
            sums[2] += w[:, None] * state[1]
            sums[3] += w[:, None, None] * state[4]
            sums[4] += w[:, None, None] * state[5]
            sums[5] += w * np.linalg.norm(W[:, j + 1], axis=1)
            dR = _quat_to_matrix(state[0])
            sums[6] += w[:, None, None] * dR
            sums[7] += w[:, None, None] * (dR @ skew(W[:, j + 1]))
            mid = sel[:, j] & (sums[0] == half)
            sums[8][mid] = state[0][mid]
    return state, sums


def compute_increments(
    stream: ImuStream,
    t_proc: np.ndarray,
    bw_lin: np.ndarray | None = None,
    ba_lin: np.ndarray | None = None,
    t_offset_s: float = 0.0,
    interpolation: str = "cubic",
) -> Increments:
    """Preintegrate one IMU stream over the processing intervals [t_k, t_{k+1}] (eq. 2.2).

    stream: the sensor's samples; ``stream.t_s + t_offset_s`` are their session-clock times.
    t_proc: (K+1,) strictly increasing processing instants (session clock, s), inside the
    samples' time span. bw_lin (rad/s), ba_lin (m/s^2): bias linearisation points (default 0),
    subtracted from the samples before integration. interpolation: ``"cubic"`` (default) or
    ``"linear"`` (the thesis' assumption) signal model between samples (``interpolate_samples``).
    Returns ``Increments`` (see the module docstring for the equations and the scheme).
    """
    t, tk = _check_grid(stream, t_proc, t_offset_s, interpolation)
    bw = np.zeros(3) if bw_lin is None else np.asarray(bw_lin, float).reshape(3)
    ba = np.zeros(3) if ba_lin is None else np.asarray(ba_lin, float).reshape(3)
    gyr = np.asarray(stream.gyr_S, float)
    acc = np.asarray(stream.acc_S, float)
    t0k, t1k = tk[:-1], tk[1:]
    state, _ = _preintegrate(t, tk, gyr, acc, bw, ba, interpolation)
    dq, dv, dp, JR, Jvw, Jva, Jpw, Jpa = state
    dq = dq * np.where(dq[:, :1] < 0, -1.0, 1.0)

    dt = t1k - t0k
    n_samples = np.searchsorted(t, t1k, side="left") - np.searchsorted(t, t0k, side="left")
    return Increments(
        t_s=tk.copy(),
        T_s=float(np.median(dt)),
        dq=dq,
        dv=dv,
        dp=dp,
        bw_lin=bw,
        ba_lin=ba,
        J_q_bw=JR,
        J_v_bw=Jvw,
        J_v_ba=Jva,
        J_p_bw=Jpw,
        J_p_ba=Jpa,
        omega_S=interpolate_samples(tk, t, gyr, interpolation),
        f_S=interpolate_samples(tk, t, acc, interpolation),
        n_samples=n_samples.astype(int),
        dt_s=dt,
    )


@dataclass
class StanceSampleMeans:
    """The velocity increments from each instant t_k to the stance samples inside (t_k, t_k+1),
    averaged over those samples (the summary of the every-stance-sample zero velocity,
    ``residuals.stance_samples_residual``).

    n: (K,) number of stance samples strictly inside interval k (0: the term is off there);
    tau_s: (K,) their mean time after t_k (s); dv: (K, 3) the mean of dv(t_k -> t_i) (m/s, in S
    at t_k, samples minus ``bw_lin``/``ba_lin`` of the instants' ``Increments``); J_v_bw,
    J_v_ba: (K, 3, 3) the means of its bias Jacobians (the same right-perturbation ODEs as
    ``Increments``); omega_radps: (K,) the mean |omega - bw_lin| over the samples (rad/s);
    dR: (K, 3, 3) the mean rotation S_i -> S_k; dR_omega: (K, 3, 3) the mean of
    dR_i [omega_i - bw_lin]x (rad/s): a point fixed at r (S) relative to the sensor moves
    relative to it at R_k dR_omega r on average (the contact point's lever, rad/s); dq_mid:
    (K, 4) the rotation S_k -> S_i at the middle stance sample (where the rolling law places
    the interval's pivot; identity without stance samples).
    Means of quantities linear in the states, so the mean residual is exact: the mean over the
    samples of v_k + R_k dv_i + g_L tau_i is v_k + R_k mean(dv_i) + g_L mean(tau_i).
    """

    n: np.ndarray
    tau_s: np.ndarray
    dv: np.ndarray
    J_v_bw: np.ndarray
    J_v_ba: np.ndarray
    omega_radps: np.ndarray
    dR: np.ndarray
    dR_omega: np.ndarray
    dq_mid: np.ndarray


def stance_sample_means(
    stream: ImuStream,
    t_proc: np.ndarray,
    sample_flags: np.ndarray,
    bw_lin: np.ndarray | None = None,
    ba_lin: np.ndarray | None = None,
    t_offset_s: float = 0.0,
    interpolation: str = "cubic",
) -> StanceSampleMeans:
    """``StanceSampleMeans`` of one stream: the increments' integration (same scheme, same
    linearisation points) read at every sample flagged in ``sample_flags`` (N,) bool."""
    t, tk = _check_grid(stream, t_proc, t_offset_s, interpolation)
    flags = np.asarray(sample_flags, bool)
    if flags.shape != t.shape:
        raise InputError(f"stance flags of shape {flags.shape} for {len(t)} samples", field=f"/imu/{stream.name}/t_s")
    bw = np.zeros(3) if bw_lin is None else np.asarray(bw_lin, float).reshape(3)
    ba = np.zeros(3) if ba_lin is None else np.asarray(ba_lin, float).reshape(3)
    _, sums = _preintegrate(t, tk, np.asarray(stream.gyr_S, float), np.asarray(stream.acc_S, float), bw, ba,
                            interpolation, flags)
    n, tau, dv, Jvw, Jva, w, dR, dRw, dq_mid = sums
    d = np.maximum(n, 1.0)
    d3 = d[:, None, None]
    return StanceSampleMeans(n=n.astype(int), tau_s=tau / d, dv=dv / d[:, None], J_v_bw=Jvw / d3,
                             J_v_ba=Jva / d3, omega_radps=w / d, dR=dR / d3, dR_omega=dRw / d3,
                             dq_mid=dq_mid * np.where(dq_mid[:, :1] < 0, -1.0, 1.0))


def suit_time_span(session: Session, sensors: tuple[str, ...] | None = None) -> tuple[float, float]:
    """(start, end) s on the session clock where every listed suit sensor (default: all) has data."""
    names = tuple(session.imus) if sensors is None else tuple(sensors)
    if not names:
        raise InputError("the session has no IMU streams", file=session.source_path, field="/imu")
    starts, ends = [], []
    for name in names:
        if name not in session.imus:
            raise InputError(f"no IMU stream named {name!r} (have {sorted(session.imus)})", file=session.source_path, field="/imu")
        s = session.imus[name]
        off = stream_offset_s(session, s)
        if len(s.t_s) < 2:
            raise InputError("an IMU stream needs at least 2 samples", file=session.source_path, field=f"/imu/{name}/t_s")
        starts.append(float(s.t_s[0]) + off)
        ends.append(float(s.t_s[-1]) + off)
    t0, t1 = max(starts), min(ends)
    if not t1 > t0:
        raise InputError(f"the IMU streams {list(names)} do not overlap in time", file=session.source_path, field="/imu")
    return t0, t1


def stream_offset_s(session: Session, stream: ImuStream) -> float:
    """Offset (s) mapping ``stream``'s clock onto the session clock; InputError if it is unknown."""
    info = session.clocks.get(stream.clock)
    if info is None:
        if stream.clock == "suit":
            return 0.0
        raise InputError(f"no mapping of clock {stream.clock!r} onto the session clock", file=session.source_path, field="/clocks")
    if info.source == "unknown":
        raise InputError(
            f"clock {stream.clock!r} is not synchronised to the session clock (source 'unknown'): "
            "run time synchronisation first",
            file=session.source_path,
            field=f"/clocks/{stream.clock}",
        )
    return float(info.offset_s)


def processing_grid(session: Session, rate_hz: float = 10.0, sensors: tuple[str, ...] | None = None) -> np.ndarray:
    """Processing instants t_k = t_start + k / rate_hz (session clock) inside the suit's common span.

    The span is where every suit sensor in ``sensors`` (default: all of ``session.imus``) has
    samples; the grid starts at the latest first sample and its last instant is at or before
    the earliest last sample. Returns (K+1,) with K >= 1.
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"processing rate must be positive, got {rate_hz!r}", field="rate_hz")
    t0, t1 = suit_time_span(session, sensors)
    K = int(np.floor((t1 - t0) * rate_hz + 1e-9))
    if K < 1:
        raise InputError(
            f"the common IMU span ({t1 - t0:.3f} s) is shorter than one processing interval at {rate_hz} Hz",
            file=session.source_path,
            field="/imu",
        )
    return t0 + np.arange(K + 1) / rate_hz
