"""Whitened residuals of every term of the MAP problem (thesis eq. 2.21), as CasADi Functions.

Each term has two layers:

* an expression function (``dynamics_residual``, ``joint_residual``, ...) that takes CasADi
  expressions of any type (SX, MX, DM) and returns expressions — ``chain.LowerBodyChain``
  and the assembler can inline them;
* a builder ``build_<term>(mx=False)`` returning a named ``casadi.Function`` whose input and
  output names and order are the interface the estimator codes against. Built in SX by
  default (cheap to evaluate and to differentiate), in MX with ``mx=True``.

Every residual is whitened: divided by the sigma given as an input, so a unit residual is
one standard deviation, and the same sigma means the same thing whether the assembler puts
the residual into the cost (penalty) or into g (hard constraint). Sigmas are inputs, never
constants here; their defaults live in ``gnssmocap.models.sigmas``.

Frames and units: L is ENU (m, m/s), S the sensor frame, B a segment frame (``frames``).
Quaternions are Hamilton, scalar first; ``R(q)`` is ``quaternion.qrot``. Orientation errors
are small rotation vectors (rad) from ``quaternion.qerr`` (a right perturbation, in the
frame of the reference) unless stated. No solver, horizon, file or weight logic lives here.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np

from gnssmocap.models.body import HINGE_N1, HINGE_N2, HINGE_N3
from gnssmocap.models.quaternion import (
    qconj,
    qerr,
    qerr_global,
    qexp_small,
    qexp,
    qmul,
    qrot,
    qrotate,
)

#: Physiological hip range of motion (deg) used when the range is imposed as bounds
#: (``build_hip_range_g``). Normal adult values of the American Academy of Orthopaedic
#: Surgeons (AAOS, *Joint Motion: Method of Measuring and Recording*, 1965; Greene & Heckman,
#: *The Clinical Measurement of Joint Motion*, AAOS 1994): abduction 45, adduction 30,
#: internal rotation 45, external rotation 45. Signs as in ``hip_angles``: abduction and
#: internal rotation positive.
HIP_RANGE_DEG: dict[str, tuple[float, float]] = {
    "abduction": (-30.0, 45.0),
    "internal_rotation": (-45.0, 45.0),
}
#: Centre of the soft hip-range prior (deg). Level walking keeps the hip within about
#: +-10 deg of neutral in ab/adduction and in rotation (Kadaba et al., J. Orthop. Res. 8,
#: 1990, fig. 3), and the segment frames are defined neutral in the calibration N-pose.
HIP_PRIOR_CENTER_DEG: dict[str, float] = {"abduction": 0.0, "internal_rotation": 0.0}

#: Regulariser (uT^4) under the square root of the magnetometer heading's normaliser,
#: negligible against (20 uT)^4 but keeping derivatives finite for a vertical field.
MAG_NORM_EPS_UT4 = 1e-12

#: the rolling law's switch between heel and toe pivot (``contact_point_S``): the sine of the
#: foot's pitch over which the pivot moves from heel to toe (~3 deg). Beyond ~5 deg of pitch
#: the pivot is the heel or the toe; a flat foot turns about the middle of its sole. Measured on
#: the x-io walks (benchmarks/real.py), a sharp switch (0.06 deg: exact for the simulator's
#: heel-only rocking) drifted more than the sensor point (short_walk 0.151 vs 0.131 m),
#: this one less (0.120 m): a real flat foot does not pivot about its heel or toe.
CONTACT_SWITCH_PITCH = 0.05

_N1 = ca.DM(HINGE_N1)
_N2 = ca.DM(HINGE_N2)
_N3 = ca.DM(HINGE_N3)


# --------------------------------------------------------------------------- expressions


def dynamics_residual(
    p0, v0, q0, bw0, ba, p1, v1, q1, dp, dv, dq, Jq_bw, Jv_bw, Jv_ba, Jp_bw, Jp_ba,
    bw_lin, ba_lin, T, g_L, sig_p, sig_v, sig_q,
) -> tuple[Any, Any, Any]:
    """Process-noise residuals (w_p, w_v, w_q) of eq. 2.4 with first-order bias corrections.

    Eq. 2.4 solved for its noises, with the increments corrected for the bias change since
    they were integrated (right-perturbation Jacobians, Forster et al., IEEE T-RO 33, 2017):
        dbw = bw0 - bw_lin,  dba = ba - ba_lin,
        dq_c = dq ⊗ exp(Jq_bw dbw)                 (``qexp_small``),
        dv_c = dv + Jv_bw dbw + Jv_ba dba,
        dp_c = dp + Jp_bw dbw + Jp_ba dba,
        r_p = (R(q0)^T (p1 - p0 - T v0 - T^2/2 g_L) - dp_c) / sig_p     (2.4a, m),
        r_v = (R(q0)^T (v1 - v0 - T g_L) - dv_c) / sig_v                  (2.4b, m/s),
        r_q = qerr(q0 ⊗ dq_c, q1) / sig_q                                 (2.4c, rad).
    p, v in L (m, m/s); q = q_LS; biases in S (rad/s, m/s^2); dp, dv in S at t_k; T (s).
    """
    dbw = bw0 - bw_lin
    dba = ba - ba_lin
    dq_c = qmul(dq, qexp_small(ca.mtimes(Jq_bw, dbw)))
    dv_c = dv + ca.mtimes(Jv_bw, dbw) + ca.mtimes(Jv_ba, dba)
    dp_c = dp + ca.mtimes(Jp_bw, dbw) + ca.mtimes(Jp_ba, dba)
    R0_T = qrot(q0).T
    r_p = (ca.mtimes(R0_T, p1 - p0 - T * v0 - 0.5 * T * T * g_L) - dp_c) / sig_p
    r_v = (ca.mtimes(R0_T, v1 - v0 - T * g_L) - dv_c) / sig_v
    r_q = qerr(qmul(q0, dq_c), q1) / sig_q
    return r_p, r_v, r_q


def segment_from_sensor(p_S, q_LS, r_B_S, q_BS) -> tuple[Any, Any]:
    """Segment pose from its sensor's pose under rigid placement (eq. 2.5 with e = 0).

    ``q_LB = q_LS ⊗ q_BS^*`` and ``p_B = p_S - R(q_LB) r_B_S`` (m, L); ``r_B_S`` is the
    sensor's position in the segment frame, ``q_BS`` the sensor-to-segment rotation.
    """
    q_LB = qmul(q_LS, qconj(q_BS))
    p_B = p_S - qrotate(q_LB, r_B_S)
    return p_B, q_LB


def placement_residual(p_S, q_LS, p_B, q_LB, r_B_S, q_BS, sig_p, sig_q) -> tuple[Any, Any]:
    """Sensor-to-segment residuals (e_p, e_q) of eq. 2.5.

    ``e_p = (R(q_LB)^T (p_S - p_B) - r_B_S) / sig_p`` (2.5a, m in B),
    ``e_q = qerr(q_LB ⊗ q_BS, q_LS) / sig_q`` (2.5b, rad in S).
    """
    e_p = (ca.mtimes(qrot(q_LB).T, p_S - p_B) - r_B_S) / sig_p
    e_q = qerr(qmul(q_LB, q_BS), q_LS) / sig_q
    return e_p, e_q


def joint_residual(p_m, q_m, r_m, p_n, q_n, r_n, sig) -> Any:
    """c_bio of eq. 2.6: ``(p_m + R(q_m) r_m - p_n - R(q_n) r_n) / sig`` (m, L).

    Segments m (parent) and n (child) with the joint at ``r_m`` in B_m and ``r_n`` in B_n.
    """
    return (p_m + qrotate(q_m, r_m) - p_n - qrotate(q_n, r_n)) / sig


def hinge_residual(q_m, q_n, sig) -> Any:
    """Hinge error of eq. 2.7: ``[n1^T; n3^T] R(q_m)^T R(q_n) n2 / sig`` (2x1).

    ``n2`` (segment y, ``body.HINGE_N2``) is the axis the joint bends about; the residual is
    the child's hinge axis seen in the parent frame, projected on n1 (x) and n3 (z): the
    sines of the ab/adduction and axial-rotation deviations (~rad). ``R(q_m)^T R(q_n)`` is
    evaluated as ``R(q_m^* ⊗ q_n)``, identical for the homogeneous ``qrot``.
    """
    a = ca.mtimes(qrot(qmul(qconj(q_m), q_n)), _N2)
    return ca.vertcat(ca.dot(_N1, a), ca.dot(_N3, a)) / sig


def hip_angles(q_pelvis, q_thigh, side) -> tuple[Any, Any, Any]:
    """Hip flexion, abduction and internal rotation (rad) of a thigh against the pelvis.

    Cardan decomposition of the thigh in the pelvis frame, flexion axis first:
        R(q_pelvis)^T R(q_thigh) = R_y(a) R_x(b) R_z(c)
    (intrinsic y, then the floating x, then the thigh's long axis z; segment frames x
    forward, y left, z up), so
        a = atan2(R_02, R_22),  b = atan2(-R_12, sqrt(R_10^2 + R_11^2)),  c = atan2(R_10, R_11).
    A positive rotation about y (left) swings the knee backwards, so ``flex = -a`` (thigh
    forward positive, both sides); ``abd = side b`` (knee away from the midline positive);
    ``rot = -side c`` (internal rotation: knee front turned towards the midline, positive),
    with ``side`` = +1 left, -1 right. All three atan2 are invariant to the scale of the
    homogeneous R, so non-unit quaternions are fine; branch cuts lie at |a| = 180 deg and
    |c| = 180 deg, and the only singularity (gimbal lock) at |b| = 90 deg abduction — all
    far outside the physiological range.
    """
    R = qrot(qmul(qconj(q_pelvis), q_thigh))
    a = ca.atan2(R[0, 2], R[2, 2])
    b = ca.atan2(-R[1, 2], ca.sqrt(R[1, 0] ** 2 + R[1, 1] ** 2))
    c = ca.atan2(R[1, 0], R[1, 1])
    return -a, side * b, -side * c


def hip_range_prior_residual(q_pelvis, q_thigh, side, abd_center, rot_center, sig_abd, sig_rot) -> Any:
    """Soft physiological hip range: ``[(abd - abd_center)/sig_abd; (rot - rot_center)/sig_rot]``.

    Angles (rad) from ``hip_angles``. With ball hips and no magnetometer the pelvis heading
    is otherwise free to drift against the legs (a term beyond eq. 2.21).
    """
    _, abd, rot = hip_angles(q_pelvis, q_thigh, side)
    return ca.vertcat((abd - abd_center) / sig_abd, (rot - rot_center) / sig_rot)


def gnss_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S) -> tuple[Any, Any]:
    """Antenna position and velocity in L from its carrier sensor (m, m/s).

    ``p_ant = p_S + R(q_LS) l_S``, ``v_ant = v_S + R(q_LS) ((omega_meas - bw) × l_S)`` with
    the lever arm ``l_S`` (m, sensor frame) and the bias-corrected measured rate (rad/s, S).
    """
    p_ant = p_S + qrotate(q_LS, l_S)
    v_ant = v_S + qrotate(q_LS, ca.cross(omega_meas - bw, l_S))
    return p_ant, v_ant


def gnss_position_residual(p_S, v_S, q_LS, omega_meas, bw, l_S, dt, y, sig_hor, sig_vert) -> Any:
    """GNSS position residual (thesis 3.4), ``(y - (p_ant + dt v_ant)) ./ (sig_hor, sig_hor, sig_vert)``.

    ``y``: the ENU fix (m); ``dt``: epoch time minus the processing instant (s; 0 under the
    next-instant rule of 3.5). ``l_S = 0`` is the thesis' "no lever arm" model.
    """
    p_ant, v_ant = gnss_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S)
    return (y - (p_ant + dt * v_ant)) / ca.vertcat(sig_hor, sig_hor, sig_vert)


def gnss_position_error_residual(p_S, v_S, q_LS, omega_meas, bw, l_S, e, dt, y, sig_hor, sig_vert) -> Any:
    """GNSS position residual with the receiver's correlated error as a state,
    ``(y - (p_ant + dt v_ant + e)) ./ (sig_hor, sig_hor, sig_vert)``.

    ``e``: the fix's position error (m, L, east/north/up) at the instant; ``sig_hor``,
    ``sig_vert``: the white part of the fix's error (m). Otherwise as ``gnss_position_residual``.
    """
    p_ant, v_ant = gnss_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S)
    return (y - (p_ant + dt * v_ant + e)) / ca.vertcat(sig_hor, sig_hor, sig_vert)


def gnss_error_markov_residual(e0, e1, a_hor, a_vert, sig_w_hor, sig_w_vert) -> Any:
    """First-order Gauss-Markov step of the GNSS position error (m, L):
    ``(e1 - diag(a) e0) ./ sig_w`` with ``a = exp(-dt/tau)`` and the driving noise's sigma
    ``sig_w = sigma_e sqrt(1 - a^2)``, horizontal (east, north) and vertical apart."""
    a = ca.vertcat(a_hor, a_hor, a_vert)
    return (e1 - a * e0) / ca.vertcat(sig_w_hor, sig_w_hor, sig_w_vert)


def gnss_error_prior_residual(e, sig_hor, sig_vert) -> Any:
    """Stationary prior of the GNSS position error at the first instant, ``e ./ sigma_e`` (m)."""
    return e / ca.vertcat(sig_hor, sig_hor, sig_vert)


def gnss_velocity_residual(v_S, q_LS, omega_meas, bw, l_S, y_v, sig_speed) -> Any:
    """GNSS velocity residual (thesis 3.4), ``(y_v - v_ant) / sig_speed`` (m/s, L)."""
    _, v_ant = gnss_antenna(ca.DM.zeros(3, 1), v_S, q_LS, omega_meas, bw, l_S)
    return (y_v - v_ant) / sig_speed


def mag_heading_residual(q_LS, m_S, m_ref_L, sig) -> Any:
    """Magnetometer heading residual: sine of the horizontal angle from ``R(q_LS) m_S`` to ``m_ref_L``, over sig.

    ``a = R(q_LS) m_S`` and ``b = m_ref_L`` (uT, L); with their east-north parts ``a_h, b_h``,
    ``r = (a_h × b_h) / sqrt(|a_h|^2 |b_h|^2 + eps) / sig`` (counter-clockwise positive,
    ~rad for small angles). Scale-free in the field magnitude and in |q|, smooth; it also
    vanishes at 180 deg, so it needs a heading initialised within +-90 deg. Off by default
    (the thesis used the magnetometer for the initial heading only).
    """
    a = qrotate(q_LS, m_S)
    b = m_ref_L
    cross_z = a[0] * b[1] - a[1] * b[0]
    norm2 = (a[0] ** 2 + a[1] ** 2) * (b[0] ** 2 + b[1] ** 2)
    return cross_z / ca.sqrt(norm2 + MAG_NORM_EPS_UT4) / sig


def leg_length_constraint(p_pelvis, q_pelvis, r_hip, p_foot, L) -> Any:
    """Pelvis+feet leg bound: ``(|p_pelvis + R(q_pelvis) r_hip - p_foot|^2 - L^2) / L^2`` (<= 0 feasible).

    ``r_hip``: the hip joint centre in the pelvis frame (m); ``p_foot``: the foot segment's
    origin (the ankle joint centre, m, L); ``L``: the longest hip-ankle distance (m).
    Squared, so it is smooth even when the foot sits on the hip centre.
    """
    d = p_pelvis + qrotate(q_pelvis, r_hip) - p_foot
    return (ca.dot(d, d) - L * L) / (L * L)


def stance_tilt_residual(q_LS, ba, f_S, b1_S, b2_S, sig) -> Any:
    """Tilt in stance: the measured specific-force direction equals gravity's (2x1, ~rad).

    ``f_S``: the specific force averaged over the samples between two stance instants t_k and
    t_k+1, expressed in the sensor frame at t_k (``dv_k / T`` of the increments, m/s^2); the
    accelerometer bias ``ba`` (m/s^2, S) is removed from it. On a foot at rest that average
    is -g seen in S, i.e. ``u_S = R(q_LS)^T e_up``. With ``f_c = f_S - ba``,
        r = [b1; b2]^T (u_S × f_c / |f_c|) / sig,
    the sine of the angle between the two directions projected on ``b1_S, b2_S``: a unit
    pair orthogonal to the measured ``f_S`` (from ``tilt_basis``), so r has two degrees of
    freedom (the heading about gravity is unobserved). Scale-free in |q| up to R's
    homogeneity (q is unit by constraint).
    """
    u = ca.mtimes(qrot(q_LS).T, ca.DM([0.0, 0.0, 1.0]))
    f_c = f_S - ba
    c = ca.cross(u, f_c) / ca.sqrt(ca.dot(f_c, f_c))
    return ca.vertcat(ca.dot(b1_S, c), ca.dot(b2_S, c)) / sig


def tilt_basis(f_S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (each (n, 3)) orthogonal to the rows of ``f_S`` (n, 3) and to each other."""
    f = np.atleast_2d(np.asarray(f_S, float))
    u = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    # a helper axis far from u: the sensor axis along which u has the smallest component
    e = np.eye(3)[np.argmin(np.abs(u), axis=1)]
    b1 = np.cross(u, e)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(u, b1)
    return b1, b2


def stance_height_residual(h0, h1, sig) -> Any:
    """Stance-height prior: ``(h1 - h0) / sig`` (m): a foot's sensor height at one stance
    against its height at that foot's previous stance (used under a robust loss, so a
    consistent change — stairs, a slope, a kerb — is accepted and a drift is not)."""
    return (h1 - h0) / sig


def contact_point_S(q_LS, q_BS, r_B_S, heel_B, toe_B, s0) -> Any:
    """The foot's contact point in the sensor frame (m, S) under the rolling law.

    The foot (frame B: x forward, z up; ``heel_B``, ``toe_B`` its sole's heel and toe points,
    ``r_B_S`` the sensor's position, ``q_BS`` the sensor-to-foot rotation) pivots about its
    heel while its toe is up (after heel strike) and about its toe while its heel is up (push
    off). With ``s = -(R(q_LB) e_x)_z`` the sine of the toe-down pitch (q_LB = q_LS ⊗ q_BS^*),
        w = (1 + tanh(s / s0)) / 2,   c_B = heel_B + w (toe_B - heel_B),
        r_c = R(q_BS)^T (c_B - r_B_S),
    a smooth switch over a pitch of ~s0 (rad). On a flat foot (s ~ 0) c_B is midway, but
    its angular rate is ~0 there, so the predicted sensor velocity is ~0 whatever c_B.
    """
    q_LB = qmul(q_LS, qconj(q_BS))
    x_L = qrotate(q_LB, ca.DM([1.0, 0.0, 0.0]))
    s = -x_L[2] / ca.dot(q_LS, q_LS)  # R(q) scales by |q|^2 (q_BS is unit)
    w = 0.5 * (1 + ca.tanh(s / s0))
    c_B = heel_B + w * (toe_B - heel_B)
    return ca.mtimes(qrot(q_BS).T, c_B - r_B_S)


def contact_velocity_residual(v_S, q_LS, omega_meas, bw, q_BS, r_B_S, heel_B, toe_B, s0, sig) -> Any:
    """Zero velocity at the contact point: ``(v_S + R(q_LS) ((omega_meas - bw) × r_c)) / sig`` (m/s, L).

    The contact point (``contact_point_S``: its position relative to the sensor, in S) does
    not move while the foot is on the ground, the sensor may: for a rigid foot turning at
    ω about it, v_S = ω × (-r_c) = -R(q_LS) (ω_S × r_c). With r_c = 0 this is the
    sensor-point ``zero_velocity``.
    """
    r_c = contact_point_S(q_LS, q_BS, r_B_S, heel_B, toe_B, s0)
    return (v_S + qrotate(q_LS, ca.cross(omega_meas - bw, r_c))) / sig


def stance_samples_residual(v_S, q_LS, bw, ba, dv, Jv_bw, Jv_ba, bw_lin, ba_lin, tau, g_L, dR, dR_omega, dq_mid,
                            q_BS, r_B_S, heel_B, toe_B, s0, use_contact, sig) -> Any:
    """Zero velocity at every stance sample between two instants, through the increments (m/s, L).

    At a stance sample t_i inside (t_k, t_k+1) the foot's contact point is still. The sensor's
    velocity there follows from eq. 2.4b from t_k to t_i, with the velocity increment
    dv_i = dv(t_k -> t_i) preintegrated in S at t_k (``increments``; its bias corrections as
    the dynamics term's, ``dynamics_residual``):
        v(t_i) = v_k + R(q_k) (dv_i + Jv_bw_i dbw + Jv_ba_i dba) + g_L (t_i - t_k),
    and the contact point r_c (relative to the sensor, in S; ``contact_point_S``, the rolling
    law at the middle stance sample's orientation q_k ⊗ dq_mid: a rocker turning at 3-6 rad/s
    passes foot-flat within an interval, and the pivot at t_k would be mid-sole while the
    foot already turns about its toe) is still when v(t_i) + R(q_k) dR_i ((omega_i - bw) × r_c) = 0 (the
    ``contact_velocity`` form at t_i, dR_i the rotation S_i -> S_k). The interval's stance
    samples are summarised by their mean (``increments.StanceSampleMeans``: ``dv``, ``Jv_bw``,
    ``Jv_ba``, ``dR``, ``dR_omega`` = mean dR_i [omega_i - bw_lin]x, ``tau`` the mean
    t_i - t_k, s); with one r_c per interval the residual is linear in those, so this is the mean of
    the per-sample residuals, one 3-vector per interval whatever the number of samples:
        r = (v_k + R(q_k) (dv_c + dR_omega r_c - dR ((bw - bw_lin) × r_c)) + g_L tau) / sig.
    ``use_contact`` = 0 drops the lever (the sensor point, ``terms.contact_point = sensor``).
    v_S in L (m/s); q = q_LS at t_k; biases in S (rad/s, m/s^2) at t_k; sig (m/s).
    """
    dbw = bw - bw_lin
    dv_c = dv + ca.mtimes(Jv_bw, dbw) + ca.mtimes(Jv_ba, ba - ba_lin)
    r_c = use_contact * contact_point_S(qmul(q_LS, dq_mid), q_BS, r_B_S, heel_B, toe_B, s0)
    lever = ca.mtimes(dR_omega, r_c) - ca.mtimes(dR, ca.cross(dbw, r_c))
    return (v_S + ca.mtimes(qrot(q_LS), dv_c + lever) + g_L * tau) / sig


# --------------------------------------------------------------------------- builders


def _function(
    name: str,
    inputs: Sequence[tuple[str, int | tuple[int, int]]],
    outputs: Sequence[str],
    body: Callable[..., Any],
    mx: bool,
) -> ca.Function:
    """Create symbols for ``inputs`` (name, rows or (rows, cols)), call ``body``, wrap as a Function."""
    sym = ca.MX.sym if mx else ca.SX.sym
    args = []
    for in_name, shape in inputs:
        rows, cols = (shape, 1) if isinstance(shape, int) else shape
        args.append(sym(in_name, rows, cols))
    outs = body(*args)
    if not isinstance(outs, (tuple, list)):
        outs = (outs,)
    if len(outs) != len(outputs):  # pragma: no cover - a programming error in this module
        raise RuntimeError(f"{name}: {len(outs)} outputs for names {outputs}")
    return ca.Function(name, args, list(outs), [n for n, _ in inputs], list(outputs))


def build_dynamics(mx: bool = False) -> ca.Function:
    """Function "dynamics" (eq. 2.4, see ``dynamics_residual``) -> r_p[3], r_v[3], r_q[3]."""
    M = (3, 3)
    inputs = [
        ("p0", 3), ("v0", 3), ("q0", 4), ("bw0", 3), ("ba", 3),
        ("p1", 3), ("v1", 3), ("q1", 4),
        ("dp", 3), ("dv", 3), ("dq", 4),
        ("Jq_bw", M), ("Jv_bw", M), ("Jv_ba", M), ("Jp_bw", M), ("Jp_ba", M),
        ("bw_lin", 3), ("ba_lin", 3), ("T", 1), ("g_L", 3),
        ("sig_p", 1), ("sig_v", 1), ("sig_q", 1),
    ]
    return _function("dynamics", inputs, ["r_p", "r_v", "r_q"], dynamics_residual, mx)


def build_gyro_bias_walk(mx: bool = False) -> ca.Function:
    """Function "gyro_bias_walk": ``r = (bw1 - bw0) / sig`` (rad/s); sig per step, sigma_rw sqrt(T)."""
    return _function(
        "gyro_bias_walk", [("bw0", 3), ("bw1", 3), ("sig", 1)], ["r"],
        lambda bw0, bw1, sig: (bw1 - bw0) / sig, mx,
    )


def build_acc_bias_prior(mx: bool = False) -> ca.Function:
    """Function "acc_bias_prior": ``r = (ba - ba_prior) / sig`` (m/s^2, S)."""
    return _function(
        "acc_bias_prior", [("ba", 3), ("ba_prior", 3), ("sig", 1)], ["r"],
        lambda ba, ba_prior, sig: (ba - ba_prior) / sig, mx,
    )


def build_position_prior(mx: bool = False) -> ca.Function:
    """Function "position_prior" (initialisation, eq. 2.21): ``r = (p - p_prior) ./ sig`` (m, L, per axis)."""
    return _function(
        "position_prior", [("p", 3), ("p_prior", 3), ("sig", 3)], ["r"],
        lambda p, p_prior, sig: (p - p_prior) / sig, mx,
    )


def build_orientation_prior(mx: bool = False) -> ca.Function:
    """Function "orientation_prior" (initialisation, eq. 2.21): ``r = qerr_global(q_prior, q) ./ sig``.

    The error rotation vector is expressed in L (``q = exp(e_L) ⊗ q_prior``), so
    ``sig = (s_tilt, s_tilt, s_heading)`` is a prior with loose heading (about L's up axis)
    and tight roll/pitch whatever the sensor's mounting. (The sensor-frame ``qerr`` would
    tie the loose axis to the sensor's z axis, which is horizontal for a sacrum-mounted
    pelvis tracker.) The squared norm equals that of ``qerr(q_prior, q)`` for equal sigmas.
    """
    return _function(
        "orientation_prior", [("q", 4), ("q_prior", 4), ("sig", 3)], ["r"],
        lambda q, q_prior, sig: qerr_global(q_prior, q) / sig, mx,
    )


def build_segment_from_sensor(mx: bool = False) -> ca.Function:
    """Function "segment_from_sensor" (eq. 2.5, e = 0): p_S, q_LS, r_B_S, q_BS -> p_B, q_LB."""
    return _function(
        "segment_from_sensor", [("p_S", 3), ("q_LS", 4), ("r_B_S", 3), ("q_BS", 4)],
        ["p_B", "q_LB"], segment_from_sensor, mx,
    )


def build_placement(mx: bool = False) -> ca.Function:
    """Function "placement" (eq. 2.5 as a residual) -> e_p[3], e_q[3]."""
    return _function(
        "placement",
        [("p_S", 3), ("q_LS", 4), ("p_B", 3), ("q_LB", 4), ("r_B_S", 3), ("q_BS", 4),
         ("sig_p", 1), ("sig_q", 1)],
        ["e_p", "e_q"], placement_residual, mx,
    )


def build_joint(mx: bool = False) -> ca.Function:
    """Function "joint" (c_bio, eq. 2.6) -> c[3]."""
    return _function(
        "joint",
        [("p_m", 3), ("q_m", 4), ("r_m", 3), ("p_n", 3), ("q_n", 4), ("r_n", 3), ("sig", 1)],
        ["c"], joint_residual, mx,
    )


def build_hinge(mx: bool = False) -> ca.Function:
    """Function "hinge" (eq. 2.7) -> e[2]."""
    return _function("hinge", [("q_m", 4), ("q_n", 4), ("sig", 1)], ["e"], hinge_residual, mx)


def build_hip_angles(mx: bool = False) -> ca.Function:
    """Function "hip_angles": q_pelvis, q_thigh, side -> flex, abd, rot (rad; see ``hip_angles``)."""
    return _function(
        "hip_angles", [("q_pelvis", 4), ("q_thigh", 4), ("side", 1)],
        ["flex", "abd", "rot"], hip_angles, mx,
    )


def build_hip_range_prior(mx: bool = False) -> ca.Function:
    """Function "hip_range_prior" -> r[2] (see ``hip_range_prior_residual``)."""
    return _function(
        "hip_range_prior",
        [("q_pelvis", 4), ("q_thigh", 4), ("side", 1), ("abd_center", 1), ("rot_center", 1),
         ("sig_abd", 1), ("sig_rot", 1)],
        ["r"], hip_range_prior_residual, mx,
    )


def build_hip_range_g(mx: bool = False) -> ca.Function:
    """Function "hip_range_g": q_pelvis, q_thigh, side -> g[2] = (abd, rot) (rad).

    For the hip range as hard bounds: ``hip_range_bounds_rad()`` gives lbg, ubg.
    """
    def body(q_pelvis, q_thigh, side):
        _, abd, rot = hip_angles(q_pelvis, q_thigh, side)
        return ca.vertcat(abd, rot)

    return _function("hip_range_g", [("q_pelvis", 4), ("q_thigh", 4), ("side", 1)], ["g"], body, mx)


def hip_range_bounds_rad(range_deg: dict[str, tuple[float, float]] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds (rad, shape (2,)) of ``hip_range_g``'s output, from ``HIP_RANGE_DEG``.

    The angles are signed per side already (abduction and internal rotation positive), so
    one pair of bounds serves both hips.
    """
    rng = HIP_RANGE_DEG if range_deg is None else range_deg
    lo = np.deg2rad([rng["abduction"][0], rng["internal_rotation"][0]])
    hi = np.deg2rad([rng["abduction"][1], rng["internal_rotation"][1]])
    if not np.all(lo < hi):
        raise ValueError(f"hip range lower bounds must be below the upper ones, got {rng}")
    return lo, hi


def build_zero_velocity(mx: bool = False) -> ca.Function:
    """Function "zero_velocity" (contacts, thesis 2.2.3): ``r = v_S / sig`` (m/s, L)."""
    return _function("zero_velocity", [("v_S", 3), ("sig", 1)], ["r"], lambda v_S, sig: v_S / sig, mx)


def build_stance_tilt(mx: bool = False) -> ca.Function:
    """Function "stance_tilt" (tilt from gravity in stance) -> r[2]; see ``stance_tilt_residual``."""
    return _function(
        "stance_tilt", [("q_LS", 4), ("ba", 3), ("f_S", 3), ("b1_S", 3), ("b2_S", 3), ("sig", 1)], ["r"],
        stance_tilt_residual, mx,
    )


def build_stance_height(mx: bool = False) -> ca.Function:
    """Function "stance_height" (stance-height prior) -> r[1]; see ``stance_height_residual``."""
    return _function("stance_height", [("h0", 1), ("h1", 1), ("sig", 1)], ["r"], stance_height_residual, mx)


def build_contact_velocity(mx: bool = False) -> ca.Function:
    """Function "contact_velocity" (zero velocity at the rolling contact point) -> r[3]."""
    return _function(
        "contact_velocity",
        [("v_S", 3), ("q_LS", 4), ("omega_meas", 3), ("bw", 3), ("q_BS", 4), ("r_B_S", 3), ("heel_B", 3),
         ("toe_B", 3), ("s0", 1), ("sig", 1)],
        ["r"], contact_velocity_residual, mx,
    )


def build_stance_samples(mx: bool = False) -> ca.Function:
    """Function "stance_samples" (zero velocity at every stance sample) -> r[3]; see ``stance_samples_residual``."""
    M = (3, 3)
    return _function(
        "stance_samples",
        [("v_S", 3), ("q_LS", 4), ("bw", 3), ("ba", 3), ("dv", 3), ("Jv_bw", M), ("Jv_ba", M), ("bw_lin", 3),
         ("ba_lin", 3), ("tau", 1), ("g_L", 3), ("dR", M), ("dR_omega", M), ("dq_mid", 4), ("q_BS", 4), ("r_B_S", 3),
         ("heel_B", 3), ("toe_B", 3), ("s0", 1), ("use_contact", 1), ("sig", 1)],
        ["r"], stance_samples_residual, mx,
    )


def build_gnss_position(mx: bool = False) -> ca.Function:
    """Function "gnss_position" (3.4, lever arm) -> r[3]; see ``gnss_position_residual``."""
    return _function(
        "gnss_position",
        [("p_S", 3), ("v_S", 3), ("q_LS", 4), ("omega_meas", 3), ("bw", 3), ("l_S", 3),
         ("dt", 1), ("y", 3), ("sig_hor", 1), ("sig_vert", 1)],
        ["r"], gnss_position_residual, mx,
    )


def build_gnss_position_error(mx: bool = False) -> ca.Function:
    """Function "gnss_position_error" (fix with an error state) -> r[3]; see
    ``gnss_position_error_residual``."""
    return _function(
        "gnss_position_error",
        [("p_S", 3), ("v_S", 3), ("q_LS", 4), ("omega_meas", 3), ("bw", 3), ("l_S", 3), ("e", 3),
         ("dt", 1), ("y", 3), ("sig_hor", 1), ("sig_vert", 1)],
        ["r"], gnss_position_error_residual, mx,
    )


def build_gnss_error_markov(mx: bool = False) -> ca.Function:
    """Function "gnss_error_markov" -> r[3]; see ``gnss_error_markov_residual``."""
    return _function(
        "gnss_error_markov",
        [("e0", 3), ("e1", 3), ("a_hor", 1), ("a_vert", 1), ("sig_w_hor", 1), ("sig_w_vert", 1)],
        ["r"], gnss_error_markov_residual, mx,
    )


def build_gnss_error_prior(mx: bool = False) -> ca.Function:
    """Function "gnss_error_prior" -> r[3]; see ``gnss_error_prior_residual``."""
    return _function(
        "gnss_error_prior", [("e", 3), ("sig_hor", 1), ("sig_vert", 1)], ["r"], gnss_error_prior_residual, mx,
    )


def build_gnss_velocity(mx: bool = False) -> ca.Function:
    """Function "gnss_velocity" (3.4, lever arm) -> r[3]; see ``gnss_velocity_residual``."""
    return _function(
        "gnss_velocity",
        [("v_S", 3), ("q_LS", 4), ("omega_meas", 3), ("bw", 3), ("l_S", 3), ("y_v", 3),
         ("sig_speed", 1)],
        ["r"], gnss_velocity_residual, mx,
    )


def build_mag_heading(mx: bool = False) -> ca.Function:
    """Function "mag_heading" (optional, off by default) -> r[1]; see ``mag_heading_residual``."""
    return _function(
        "mag_heading", [("q_LS", 4), ("m_S", 3), ("m_ref_L", 3), ("sig", 1)], ["r"],
        mag_heading_residual, mx,
    )


def build_quat_norm(mx: bool = False) -> ca.Function:
    """Function "quat_norm": ``c = q^T q - 1`` (equality constraint keeping q on the unit sphere)."""
    return _function("quat_norm", [("q", 4)], ["c"], lambda q: ca.dot(q, q) - 1, mx)


def build_leg_length(mx: bool = False) -> ca.Function:
    """Function "leg_length" (pelvis+feet preset) -> c[1] <= 0; see ``leg_length_constraint``."""
    return _function(
        "leg_length",
        [("p_pelvis", 3), ("q_pelvis", 4), ("r_hip", 3), ("p_foot", 3), ("L", 1)],
        ["c"], leg_length_constraint, mx,
    )


#: Function name -> builder (the dynamics and priors first, then the body model and the measurements).
BUILDERS: dict[str, Callable[..., ca.Function]] = {
    "dynamics": build_dynamics,
    "gyro_bias_walk": build_gyro_bias_walk,
    "acc_bias_prior": build_acc_bias_prior,
    "position_prior": build_position_prior,
    "orientation_prior": build_orientation_prior,
    "segment_from_sensor": build_segment_from_sensor,
    "placement": build_placement,
    "joint": build_joint,
    "hinge": build_hinge,
    "hip_angles": build_hip_angles,
    "hip_range_prior": build_hip_range_prior,
    "hip_range_g": build_hip_range_g,
    "zero_velocity": build_zero_velocity,
    "stance_tilt": build_stance_tilt,
    "stance_height": build_stance_height,
    "contact_velocity": build_contact_velocity,
    "stance_samples": build_stance_samples,
    "gnss_position": build_gnss_position,
    "gnss_velocity": build_gnss_velocity,
    "gnss_position_error": build_gnss_position_error,
    "gnss_error_markov": build_gnss_error_markov,
    "gnss_error_prior": build_gnss_error_prior,
    "mag_heading": build_mag_heading,
    "quat_norm": build_quat_norm,
    "leg_length": build_leg_length,
}


def build_all(mx: bool = False) -> dict[str, ca.Function]:
    """Every term's Function, keyed by its name (``Function.name()`` equals the key)."""
    return {name: builder(mx=mx) for name, builder in BUILDERS.items()}


# --------------------------------------------------------------------------- body calibration
# Segment lengths and sensor-to-segment rotations as unknowns (``gnssmocap.estimator.calibration``).
# A calibrated mount is ``q_BS = exp(phi) ⊗ q_BS0``: the prior mount q_BS0 (the session's, or
# the N-pose calibration's) turned by the correction phi (rad, in the segment frame B), so
# phi is the error of the held N-pose; a calibrated length enters as ``r = r0 + A b`` with the
# body vector b (m) and a constant map A (joint offsets, nominal sensor places).


def mount_corrected(q_BS0, phi) -> Any:
    """``exp(phi) ⊗ q_BS0``: a prior mount corrected by the rotation vector phi (rad, in B)."""
    return qmul(qexp(phi), q_BS0)


def calibration_prior_residual(x, x_prior, sig) -> Any:
    """``(x - x_prior) ./ sig``: the prior of a calibrated quantity (lengths m, mount corrections rad)."""
    return (x - x_prior) / sig


def build_calibration_prior(dim: int, mx: bool = False) -> ca.Function:
    """Function "calibration_prior_<dim>": x[dim], x_prior[dim], sig[dim] -> r[dim]."""
    return _function(
        f"calibration_prior_{dim}", [("x", dim), ("x_prior", dim), ("sig", dim)], ["r"],
        calibration_prior_residual, mx,
    )


def build_mount_corrected(mx: bool = False) -> ca.Function:
    """Function "mount_corrected": q_BS0[4], phi[3] -> q_BS[4] (see ``mount_corrected``)."""
    return _function("mount_corrected", [("q_BS0", 4), ("phi", 3)], ["q_BS"], mount_corrected, mx)
