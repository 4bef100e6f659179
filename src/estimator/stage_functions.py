"""The CasADi functions of the problem's stages: each model residual of ``models.residuals``
wrapped as ``(z, theta) -> out`` with dense column inputs, cached per process, and the
sensor-frame forms of the joint, hinge, hip-range, leg-length, calibration and arrival terms."""

from __future__ import annotations

import casadi as ca
import numpy as np

from gnssmocap.models import residuals as R



def _split(vec: ca.SX, shapes: list[tuple[int, int]]) -> list[ca.SX]:
    out, off = [], 0
    for r, c in shapes:
        n = r * c
        part = vec[off : off + n]
        out.append(ca.reshape(part, r, c) if c > 1 else part)
        off += n
    return out


_FUN_CACHE: dict = {}


def _cached(builder):
    """Build each stage function once per process (all problem sizes share it and its derivatives)."""

    def wrapper(*args, **kw):
        key = (builder.__name__, args, tuple(sorted(kw.items())))
        if key not in _FUN_CACHE:
            _FUN_CACHE[key] = builder(*args, **kw)
        return _FUN_CACHE[key]

    wrapper.__name__ = builder.__name__
    wrapper.__doc__ = builder.__doc__
    return wrapper


def _wrap_model(name: str, model: str, z_names: tuple, th_names: tuple, flag: bool = False) -> ca.Function:
    key = ("wrap", name, model, z_names, th_names, flag)
    if key not in _FUN_CACHE:
        _FUN_CACHE[key] = _wrap(name, getattr(R, f"build_{model}")(), list(z_names), list(th_names), flag)
    return _FUN_CACHE[key]


def _wrap(name: str, fun: ca.Function, z_names: list[str], th_names: list[str], flag: bool = False) -> ca.Function:
    """A stage function from a model Function: inputs ``z_names`` from z, ``th_names`` from theta.

    With ``flag`` the last theta entry multiplies the residual (presence flag 0/1).
    """
    z_shapes = [fun.size_in(n) for n in z_names]
    th_shapes = [fun.size_in(n) for n in th_names]
    nz = sum(r * c for r, c in z_shapes)
    nt = sum(r * c for r, c in th_shapes) + (1 if flag else 0)
    z = ca.SX.sym("z", nz)
    th = ca.SX.sym("th", nt)
    args = dict(zip(z_names, _split(z, z_shapes)))
    args.update(zip(th_names, _split(th, th_shapes)))
    missing = set(fun.name_in()) - set(args)
    if missing:
        raise ValueError(f"stage {name}: model inputs not bound: {sorted(missing)}")
    res = fun.call(args)
    out = ca.vertcat(*[res[n] for n in fun.name_out()])
    if flag:
        out = th[nt - 1] * out
    return ca.Function(name, [z, th], [out])


@_cached
def _sensor_segment_joint_fun() -> ca.Function:
    """c_bio (eq. 2.6) between two *sensors'* segments (rigid placement, eq. 2.5)."""
    seg = R.build_segment_from_sensor()
    joint = R.build_joint()
    z = ca.SX.sym("z", 14)
    th = ca.SX.sym("th", 21)
    p_m, q_m, p_n, q_n = z[0:3], z[3:7], z[7:10], z[10:14]
    r_mS, q_mS, r_m, r_nS, q_nS, r_n, sig = th[0:3], th[3:7], th[7:10], th[10:13], th[13:17], th[17:20], th[20]
    pBm, qBm = seg(p_m, q_m, r_mS, q_mS)
    pBn, qBn = seg(p_n, q_n, r_nS, q_nS)
    c = joint(pBm, qBm, r_m, pBn, qBn, r_n, sig)
    return ca.Function("joint_via_sensors", [z, th], [c])


@_cached
def _sensor_hinge_fun() -> ca.Function:
    hinge = R.build_hinge()
    z = ca.SX.sym("z", 8)
    th = ca.SX.sym("th", 9)
    from gnssmocap.models.quaternion import qconj, qmul

    q_m = qmul(z[0:4], qconj(th[0:4]))
    q_n = qmul(z[4:8], qconj(th[4:8]))
    return ca.Function("hinge_via_sensors", [z, th], [hinge(q_m, q_n, th[8])])


@_cached
def _sensor_hip_prior_fun() -> ca.Function:
    prior = R.build_hip_range_prior()
    from gnssmocap.models.quaternion import qconj, qmul

    z = ca.SX.sym("z", 8)
    th = ca.SX.sym("th", 13)
    q_p = qmul(z[0:4], qconj(th[0:4]))
    q_t = qmul(z[4:8], qconj(th[4:8]))
    r = prior(q_p, q_t, th[8], th[9], th[10], th[11], th[12])
    return ca.Function("hip_prior_via_sensors", [z, th], [r])


@_cached
def _sensor_leg_length_fun() -> ca.Function:
    seg = R.build_segment_from_sensor()
    leg = R.build_leg_length()
    z = ca.SX.sym("z", 14)
    th = ca.SX.sym("th", 18)
    pP, qP = seg(z[0:3], z[3:7], th[0:3], th[3:7])
    pF, _ = seg(z[7:10], z[10:14], th[7:10], th[10:14])
    return ca.Function("leg_length_via_sensors", [z, th], [leg(pP, qP, th[14:17], pF, th[17])])


# --- body calibration (gnssmocap.estimator.calibration): lengths b and mount corrections phi
# as variables. A sensor's segment pose uses r_B_S = r0 + C b and q_BS = exp(phi) ⊗ q_BS0;
# theta carries r0 (3), C (3 x nb, column-major), q_BS0 (4) per sensor ("mount block", 7 + 3 nb).
def _cal_segment(p_S, q_S, th_mount, b, phi, nb: int, dr=None):
    r0, C, q0 = th_mount[0:3], ca.reshape(th_mount[3 : 3 + 3 * nb], 3, nb), th_mount[3 + 3 * nb : 7 + 3 * nb]
    r = r0 + (ca.mtimes(C, b) if nb else 0) + (dr if dr is not None else 0)
    q_BS = R.mount_corrected(q0, phi) if phi is not None else q0
    return R.segment_from_sensor(p_S, q_S, r, q_BS)


def _cal_q_segment(q_S, q_BS0, phi):
    from gnssmocap.models.quaternion import qconj, qmul

    q_BS = R.mount_corrected(q_BS0, phi) if phi is not None else q_BS0
    return qmul(q_S, qconj(q_BS))


@_cached
def _cal_joint_fun(nb: int, mounts: bool) -> ca.Function:
    """c_bio (eq. 2.6) between two sensors' segments with calibrated lengths / mounts.

    z = [p_m, q_m, p_n, q_n, b (nb), (phi_m, phi_n, dr_m, dr_n if mounts)];
    theta = [mount block m, r_m0 (3), A (3 x nb), mount block n, r_n (3), sig]."""
    nm = 7 + 3 * nb
    z = ca.SX.sym("z", 14 + nb + (12 if mounts else 0))
    th = ca.SX.sym("th", 2 * nm + 3 + 3 * nb + 3 + 1)
    b = z[14 : 14 + nb]
    phi_m, phi_n, dr_m, dr_n = (z[14 + nb + 3 * i : 17 + nb + 3 * i] for i in range(4)) if mounts else (None,) * 4
    o = 0
    tm = th[o : o + nm]; o += nm
    r_m = th[o : o + 3] + (ca.mtimes(ca.reshape(th[o + 3 : o + 3 + 3 * nb], 3, nb), b) if nb else 0); o += 3 + 3 * nb
    tn = th[o : o + nm]; o += nm
    r_n = th[o : o + 3]; o += 3
    sig = th[o]
    pBm, qBm = _cal_segment(z[0:3], z[3:7], tm, b, phi_m, nb, dr_m)
    pBn, qBn = _cal_segment(z[7:10], z[10:14], tn, b, phi_n, nb, dr_n)
    return ca.Function("joint_via_sensors_cal", [z, th], [R.joint_residual(pBm, qBm, r_m, pBn, qBn, r_n, sig)])


@_cached
def _cal_prior_fun(dim: int) -> ca.Function:
    """Prior of a calibrated quantity: z = x (dim), theta = [x_prior, sig] (``residuals.build_calibration_prior``)."""
    return _wrap(f"calibration_prior_{dim}", R.build_calibration_prior(dim), ["x"], ["x_prior", "sig"])


@_cached
def _cal_hinge_fun() -> ca.Function:
    """Hinge (eq. 2.7) with calibrated mounts: z = [q_m, q_n, phi_m, phi_n], theta = [q_mS0, q_nS0, sig]."""
    z = ca.SX.sym("z", 14)
    th = ca.SX.sym("th", 9)
    q_m = _cal_q_segment(z[0:4], th[0:4], z[8:11])
    q_n = _cal_q_segment(z[4:8], th[4:8], z[11:14])
    return ca.Function("hinge_via_sensors_cal", [z, th], [R.hinge_residual(q_m, q_n, th[8])])


@_cached
def _cal_hip_prior_fun() -> ca.Function:
    """Hip range prior with calibrated mounts: z = [q_p, q_t, phi_p, phi_t], theta as the uncalibrated one."""
    z = ca.SX.sym("z", 14)
    th = ca.SX.sym("th", 13)
    q_p = _cal_q_segment(z[0:4], th[0:4], z[8:11])
    q_t = _cal_q_segment(z[4:8], th[4:8], z[11:14])
    r = R.hip_range_prior_residual(q_p, q_t, th[8], th[9], th[10], th[11], th[12])
    return ca.Function("hip_prior_via_sensors_cal", [z, th], [r])


@_cached
def _cal_leg_length_fun(nb: int, mounts: bool) -> ca.Function:
    """Pelvis+feet leg bound with calibrated lengths / mounts.

    z = [p_P, q_P, p_F, q_F, b, (phi_P, phi_F, dr_P, dr_F)]; theta = [mount block P, mount block F,
    r_hip0 (3), A_hip (3 x nb), L0, a (nb)]."""
    nm = 7 + 3 * nb
    z = ca.SX.sym("z", 14 + nb + (12 if mounts else 0))
    th = ca.SX.sym("th", 2 * nm + 3 + 3 * nb + 1 + nb)
    b = z[14 : 14 + nb]
    phi_P, phi_F, dr_P, dr_F = (z[14 + nb + 3 * i : 17 + nb + 3 * i] for i in range(4)) if mounts else (None,) * 4
    pP, qP = _cal_segment(z[0:3], z[3:7], th[0:nm], b, phi_P, nb, dr_P)
    pF, _ = _cal_segment(z[7:10], z[10:14], th[nm : 2 * nm], b, phi_F, nb, dr_F)
    o = 2 * nm
    r_hip = th[o : o + 3] + (ca.mtimes(ca.reshape(th[o + 3 : o + 3 + 3 * nb], 3, nb), b) if nb else 0)
    o += 3 + 3 * nb
    L = th[o] + (ca.dot(th[o + 1 : o + 1 + nb], b) if nb else 0)
    return ca.Function("leg_length_via_sensors_cal", [z, th], [R.leg_length_constraint(pP, qP, r_hip, pF, L)])


def _with_scale_param(fun: ca.Function) -> ca.Function:
    """``(z, [theta, c]) -> r(z, theta)``: a stage residual whose theta has one more entry, the
    robust loss scale c (used by the assembly's robust stage kind, ``assembly.robust_rho``)."""
    key = ("scale", id(fun))
    hit = _FUN_CACHE.get(key)
    if hit is not None and hit[0] is fun:
        return hit[1]
    z = ca.SX.sym("z", fun.size1_in(0))
    th = ca.SX.sym("th", fun.size1_in(1) + 1)
    f = ca.Function(fun.name(), [z, th], [fun(z, th[: fun.size1_in(1)])])
    _FUN_CACHE[key] = (fun, f)
    return f


def tangent_dim(n_sensors: int) -> int:
    """Dimension of the arrival prior's error vector: per sensor dp, dv, dq (3), dbw; then dba."""
    return 15 * n_sensors


@_cached
def _arrival_fun(n_sensors: int, n_extra: int = 0, n_tail: int = 0) -> ca.Function:
    """The filter's arrival cost (docs/filter.md) as a quadratic form: ``f = 1/2 (z - z_bar)^T H (z - z_bar)``.

    z = [state of the window's first instant (per sensor p, v, q, bw, then its ``n_extra``
    per-instant extra states, e.g. the GNSS error), then every ba, then ``n_tail`` constant
    unknowns (the windowed smoother's stance heights across the seam, m)]. The
    marginal information Lambda lives on the error vector e = P (z - z_bar) (per sensor
    dp, dv, dtheta = qerr(q_bar, q) = 2 vec(q_bar^* ⊗ q) — linear in q —, dbw; the extras
    and the tail as they are; then dba), so
    H = P^T Lambda P is constant during a solve (``gnssmocap.estimator.filter``).
    theta = [z_bar, g (the linear term), H (column-major, n_a x n_a)]; the cost is
    ``1/2 d^T H d + g^T d`` with d = z - z_bar.
    """
    n_a = 16 * n_sensors + n_extra + n_tail
    z = ca.SX.sym("z", n_a)
    th = ca.SX.sym("th", 2 * n_a + n_a * n_a)
    d = z - th[:n_a]
    g = th[n_a : 2 * n_a]
    H = ca.reshape(th[2 * n_a :], n_a, n_a)
    return ca.Function("arrival", [z, th], [0.5 * ca.dot(d, ca.mtimes(H, d)) + ca.dot(g, d)])


def gnss_error_params(sigmas, T_s: float) -> dict[str, float]:
    """The Gauss-Markov step over one processing step T_s (s): ``a = exp(-T/tau)`` and the
    driving noise's sigma ``sigma_e sqrt(1 - a^2)`` (m), horizontal and vertical
    (``residuals.gnss_error_markov_residual``; values from ``sigmas.gnss_err_*``)."""
    a_h = float(np.exp(-T_s / sigmas.gnss_err_tau_hor_s))
    a_v = float(np.exp(-T_s / sigmas.gnss_err_tau_vert_s))
    return {"a_hor": a_h, "a_vert": a_v,
            "sig_w_hor": sigmas.gnss_err_hor_m * float(np.sqrt(1.0 - a_h * a_h)),
            "sig_w_vert": sigmas.gnss_err_vert_m * float(np.sqrt(1.0 - a_v * a_v))}


def gnss_velocity_sigma_factor(tau_s: float, t_epoch_s: np.ndarray) -> float:
    """The factor on the receiver's velocity sigmas when their errors are first-order
    Gauss-Markov with correlation time ``tau_s`` (s; ``gnss.velocity_tau_s``) at the epochs
    ``t_epoch_s`` (s): ``sqrt((1 + rho) / (1 - rho))``, rho = exp(-median spacing / tau). For
    an AR(1) sequence of M values with correlation rho, a constant (or slowly varying) quantity
    seen through all of them is known to ``sigma^2 (1 + rho) / ((1 - rho) M)`` (the long-run
    variance), which the white residuals reproduce with this factor. 1 for tau = 0 or fewer
    than two epochs."""
    t = np.asarray(t_epoch_s, dtype=float)
    if tau_s <= 0 or len(t) < 2:
        return 1.0
    rho = float(np.exp(-float(np.median(np.diff(t))) / tau_s))
    return float(np.sqrt((1.0 + rho) / (1.0 - rho)))


def gnss_white_sigmas(sigmas, sig_hor: np.ndarray, sig_vert: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The white part of the receiver-reported sigmas (m) under the ``markov`` error model: the
    reported accuracy is the total error, of which sigma_e is the correlated part, so
    ``sqrt(max(reported^2 - sigma_e^2, floor^2))`` with the GNSS sigma floors."""
    h = np.sqrt(np.maximum(np.asarray(sig_hor) ** 2 - sigmas.gnss_err_hor_m**2, sigmas.gnss_hor_floor_m**2))
    v = np.sqrt(np.maximum(np.asarray(sig_vert) ** 2 - sigmas.gnss_err_vert_m**2, sigmas.gnss_vert_floor_m**2))
    return h, v


