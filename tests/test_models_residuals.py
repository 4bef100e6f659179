"""Residuals of eq. 2.21 (gnssmocap.models.residuals): zero at exact states, whitening,
agreement with independent numpy/scipy implementations, and derivatives."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gnssmocap.models import residuals as res
from gnssmocap.models.body import HINGE_N1, HINGE_N2, HINGE_N3
from gnssmocap.models.frames import GRAVITY_L
from gnssmocap.models.rotations import (
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_to_matrix,
    rot_x,
    rot_y,
    rot_z,
    skew,
    matrix_to_quat,
)

FUNCS = res.build_all()
QUAT_INPUTS = {"q0", "q1", "dq", "q", "q_prior", "q_LS", "q_BS", "q_LB", "q_m", "q_n", "q_pelvis", "q_thigh", "dq_mid"}
ZERO_TOL = 1e-12


# ----------------------------------------------------------------------------- helpers


def call(f: ca.Function, **kw) -> dict[str, np.ndarray]:
    """Evaluate a Function by input name; column outputs come back 1-D."""
    missing = set(f.name_in()) - set(kw)
    assert not missing, missing
    out = f.call({k: ca.DM(np.asarray(v, dtype=float)) for k, v in kw.items()})
    return {k: (np.array(v.full()).ravel() if v.shape[1] == 1 else np.array(v.full())) for k, v in out.items()}


def unit(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def Rm(q) -> np.ndarray:
    """Rotation matrix by scipy (scalar-last), independent of the package's formulas."""
    q = np.asarray(q, float)
    return Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()


def att_err(q_ref, q) -> np.ndarray:
    return 2.0 * quat_mul(quat_conj(q_ref), q)[1:]


def random_inputs(f: ca.Function, rng) -> dict[str, np.ndarray]:
    """A random, well-conditioned input set for Function ``f`` (unit quaternions, positive sigmas)."""
    kw: dict[str, np.ndarray] = {}
    for i in range(f.n_in()):
        name, shape = f.name_in(i), f.size_in(i)
        shape = shape[0] if shape[1] == 1 else shape
        if name in QUAT_INPUTS:
            kw[name] = unit(rng)
        elif name.startswith("sig"):
            kw[name] = rng.uniform(0.5, 2.0, size=shape)
        elif name == "side":
            kw[name] = np.array([rng.choice([-1.0, 1.0])])
        elif name == "T":
            kw[name] = np.array([rng.uniform(0.05, 0.5)])
        elif name == "L":
            kw[name] = np.array([rng.uniform(0.7, 1.0)])
        elif name == "dt":
            kw[name] = np.array([rng.uniform(-0.2, 0.2)])
        else:
            kw[name] = rng.normal(size=shape)
    if f.name() == "dynamics":  # bias changes small enough for the 4th-order exp series
        kw["bw_lin"] = kw["bw0"] + 1e-3 * rng.normal(size=3)
        kw["Jq_bw"] = 0.1 * kw["Jq_bw"]
    if f.name() in ("hip_angles", "hip_range_prior", "hip_range_g"):  # keep away from gimbal lock
        kw["q_thigh"] = quat_mul(kw["q_pelvis"], quat_exp(0.4 * rng.normal(size=3)))
    if f.name() == "stance_samples":
        kw["use_contact"] = np.array([rng.choice([0.0, 1.0])])
        kw["s0"] = np.array([rng.uniform(0.03, 0.5)])
    if f.name() == "mag_heading":
        kw["m_S"] = 30.0 * rng.normal(size=3)
        kw["m_ref_L"] = np.array([0.0, 18.0, -45.0]) + rng.normal(size=3)
    return kw


# ------------------------------------------------------------- independent numpy references


def ref_dynamics(p0, v0, q0, bw0, ba, p1, v1, q1, dp, dv, dq, Jq_bw, Jv_bw, Jv_ba, Jp_bw, Jp_ba,
                 bw_lin, ba_lin, T, g_L, sig_p, sig_v, sig_q):
    T = T[0]
    dbw, dba = bw0 - bw_lin, ba - ba_lin
    dq_c = quat_mul(dq, quat_exp(Jq_bw @ dbw))
    R0 = Rm(q0)
    r_p = (R0.T @ (p1 - p0 - T * v0 - 0.5 * T**2 * g_L) - (dp + Jp_bw @ dbw + Jp_ba @ dba)) / sig_p
    r_v = (R0.T @ (v1 - v0 - T * g_L) - (dv + Jv_bw @ dbw + Jv_ba @ dba)) / sig_v
    r_q = att_err(quat_mul(q0, dq_c), q1) / sig_q
    return {"r_p": r_p, "r_v": r_v, "r_q": r_q}


def ref_hip_angles(q_pelvis, q_thigh, side):
    a, b, c = Rotation.from_matrix(Rm(q_pelvis).T @ Rm(q_thigh)).as_euler("YXZ")
    s = side[0]
    return {"flex": [-a], "abd": [s * b], "rot": [-s * c]}


def ref_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S):
    R = Rm(q_LS)
    return p_S + R @ l_S, v_S + R @ np.cross(omega_meas - bw, l_S)


REFERENCES = {
    "dynamics": ref_dynamics,
    "gyro_bias_walk": lambda bw0, bw1, sig: {"r": (bw1 - bw0) / sig},
    "acc_bias_prior": lambda ba, ba_prior, sig: {"r": (ba - ba_prior) / sig},
    "position_prior": lambda p, p_prior, sig: {"r": (p - p_prior) / sig},
    # L-frame error: rotation vector of q q_prior^* (scipy), to first order 2 vec(q q_prior^*)
    "orientation_prior": lambda q, q_prior, sig: {"r": 2.0 * quat_mul(q, quat_conj(q_prior))[1:] / sig},
    "segment_from_sensor": lambda p_S, q_LS, r_B_S, q_BS: {
        "p_B": p_S - (Rotation.from_quat(q_LS[[1, 2, 3, 0]])
                      * Rotation.from_quat(q_BS[[1, 2, 3, 0]]).inv()).apply(r_B_S),
        "q_LB": quat_mul(q_LS, quat_conj(q_BS)),
    },
    "placement": lambda p_S, q_LS, p_B, q_LB, r_B_S, q_BS, sig_p, sig_q: {
        "e_p": (Rm(q_LB).T @ (p_S - p_B) - r_B_S) / sig_p,
        "e_q": att_err(quat_mul(q_LB, q_BS), q_LS) / sig_q,
    },
    "joint": lambda p_m, q_m, r_m, p_n, q_n, r_n, sig: {"c": (p_m + Rm(q_m) @ r_m - p_n - Rm(q_n) @ r_n) / sig},
    "hinge": lambda q_m, q_n, sig: {
        "e": np.vstack([HINGE_N1, HINGE_N3]) @ Rm(q_m).T @ Rm(q_n) @ HINGE_N2 / sig
    },
    "hip_angles": ref_hip_angles,
    "hip_range_prior": lambda q_pelvis, q_thigh, side, abd_center, rot_center, sig_abd, sig_rot: {
        "r": np.r_[
            (ref_hip_angles(q_pelvis, q_thigh, side)["abd"][0] - abd_center) / sig_abd,
            (ref_hip_angles(q_pelvis, q_thigh, side)["rot"][0] - rot_center) / sig_rot,
        ]
    },
    "hip_range_g": lambda q_pelvis, q_thigh, side: {
        "g": np.r_[ref_hip_angles(q_pelvis, q_thigh, side)["abd"], ref_hip_angles(q_pelvis, q_thigh, side)["rot"]]
    },
    "zero_velocity": lambda v_S, sig: {"r": v_S / sig},
    "gnss_position": lambda p_S, v_S, q_LS, omega_meas, bw, l_S, dt, y, sig_hor, sig_vert: {
        "r": (y - (ref_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S)[0]
                   + dt * ref_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S)[1]))
        / np.r_[sig_hor, sig_hor, sig_vert]
    },
    "gnss_position_error": lambda p_S, v_S, q_LS, omega_meas, bw, l_S, e, dt, y, sig_hor, sig_vert: {
        "r": (y - (ref_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S)[0]
                   + dt * ref_antenna(p_S, v_S, q_LS, omega_meas, bw, l_S)[1] + e))
        / np.r_[sig_hor, sig_hor, sig_vert]
    },
    "gnss_error_markov": lambda e0, e1, a_hor, a_vert, sig_w_hor, sig_w_vert: {
        "r": (e1 - np.r_[a_hor, a_hor, a_vert] * e0) / np.r_[sig_w_hor, sig_w_hor, sig_w_vert]
    },
    "gnss_error_prior": lambda e, sig_hor, sig_vert: {"r": e / np.r_[sig_hor, sig_hor, sig_vert]},
    "gnss_velocity": lambda v_S, q_LS, omega_meas, bw, l_S, y_v, sig_speed: {
        "r": (y_v - ref_antenna(np.zeros(3), v_S, q_LS, omega_meas, bw, l_S)[1]) / sig_speed
    },
    "mag_heading": lambda q_LS, m_S, m_ref_L, sig: {
        "r": [np.sin(np.arctan2(m_ref_L[1], m_ref_L[0])
                     - np.arctan2(*(Rm(q_LS) @ m_S)[[1, 0]])) / sig[0]]
    },
    "quat_norm": lambda q: {"c": [q @ q - 1.0]},
    "stance_tilt": lambda q_LS, ba, f_S, b1_S, b2_S, sig: {
        "r": [b @ np.cross(Rm(q_LS).T @ [0, 0, 1], (f_S - ba) / np.linalg.norm(f_S - ba)) / sig[0]
              for b in (b1_S, b2_S)]
    },
    "stance_height": lambda h0, h1, sig: {"r": (h1 - h0) / sig},
    "contact_velocity": lambda v_S, q_LS, omega_meas, bw, q_BS, r_B_S, heel_B, toe_B, s0, sig: {
        "r": (v_S + Rm(q_LS) @ np.cross(omega_meas - bw, ref_contact_point(q_LS, q_BS, r_B_S, heel_B, toe_B, s0))) / sig
    },
    "stance_samples": lambda v_S, q_LS, bw, ba, dv, Jv_bw, Jv_ba, bw_lin, ba_lin, tau, g_L, dR, dR_omega, dq_mid,
                             q_BS, r_B_S, heel_B, toe_B, s0, use_contact, sig: {
        "r": (v_S + g_L * tau + Rm(q_LS) @ (
            dv + Jv_bw @ (bw - bw_lin) + Jv_ba @ (ba - ba_lin)
            + dR_omega @ (rc := use_contact * ref_contact_point(quat_mul(q_LS, dq_mid), q_BS, r_B_S, heel_B, toe_B, s0))
            - dR @ np.cross(bw - bw_lin, rc))) / sig
    },
    "leg_length": lambda p_pelvis, q_pelvis, r_hip, p_foot, L: {
        "c": [(np.sum((p_pelvis + Rm(q_pelvis) @ r_hip - p_foot) ** 2) - L[0] ** 2) / L[0] ** 2]
    },
}


def ref_contact_point(q_LS, q_BS, r_B_S, heel_B, toe_B, s0):
    """The rolling law with scipy rotations: heel pivot toe-up, toe pivot heel-up."""
    R_LB = Rm(q_LS) @ Rm(q_BS).T
    w = 0.5 * (1 + np.tanh(-R_LB[2, 0] / s0[0]))
    return Rm(q_BS).T @ (heel_B + w * (toe_B - heel_B) - r_B_S)


def test_stance_tilt_zero_at_rest_and_two_dof():
    rng = np.random.default_rng(3)
    q, ba = unit(rng), 0.03 * rng.normal(size=3)
    f_S = Rm(q).T @ [0, 0, 9.81] + ba  # a still sensor measures -g (plus its bias)
    b1, b2 = res.tilt_basis(f_S[None])
    kw = dict(q_LS=q, ba=ba, f_S=f_S, b1_S=b1[0], b2_S=b2[0], sig=[np.deg2rad(0.7)])
    assert np.abs(call(FUNCS["stance_tilt"], **kw)["r"]).max() < ZERO_TOL
    # the heading about gravity is unobserved; a tilt of 1 deg is seen as ~1/0.7 sigma
    q_h = quat_mul(quat_exp(np.array([0, 0, 0.7])), q)
    assert np.abs(call(FUNCS["stance_tilt"], **{**kw, "q_LS": q_h})["r"]).max() < 1e-9
    q_t = quat_mul(quat_exp(np.deg2rad([1.0, 0, 0])), q)
    np.testing.assert_allclose(np.linalg.norm(call(FUNCS["stance_tilt"], **{**kw, "q_LS": q_t})["r"]),
                               np.sin(np.deg2rad(1.0)) / np.deg2rad(0.7), rtol=1e-3)
    assert np.allclose(b1 @ f_S, 0) and np.allclose(b2 @ f_S, 0) and np.isclose(b1[0] @ b2[0], 0)


def test_contact_velocity_zero_for_a_foot_rolling_about_its_heel_and_toe():
    """A foot pitching about its heel (toe up) or toe (heel up): the sensor moves at omega x r,
    the contact point does not; on a flat still foot the residual is the sensor velocity."""
    heel, toe = np.array([-0.05, 0, -0.07]), np.array([0.22, 0, -0.07])
    r_B_S, q_BS = np.array([0.05, 0.0, -0.02]), matrix_to_quat(rot_z(0.3) @ rot_x(0.2))
    for pitch, pivot in ((-0.3, heel), (0.4, toe)):  # toe-down pitch about the foot's y axis
        R_LB = rot_z(0.8) @ rot_y(pitch)
        q_LS = matrix_to_quat(R_LB @ quat_to_matrix(q_BS))
        w_L = R_LB @ [0, 1.5, 0]  # rolling at 1.5 rad/s about the foot's lateral axis
        v_L = np.cross(w_L, R_LB @ (r_B_S - pivot))  # rigid body about the fixed pivot
        omega_S = quat_to_matrix(q_LS).T @ w_L
        r = call(FUNCS["contact_velocity"], v_S=v_L, q_LS=q_LS, omega_meas=omega_S + 0.01, bw=np.full(3, 0.01),
                 q_BS=q_BS, r_B_S=r_B_S, heel_B=heel, toe_B=toe, s0=[0.05], sig=[0.02])["r"]
        assert np.abs(r).max() < 1e-3 / 0.02, (pitch, r)  # within 1 mm/s (tanh switch not fully saturated)
        r0 = call(FUNCS["zero_velocity"], v_S=v_L, sig=[0.02])["r"]
        assert np.linalg.norm(r0) > 3.0  # the sensor point is not at rest: > 6 cm/s
    q_LS = q_BS  # flat foot, not turning
    r = call(FUNCS["contact_velocity"], v_S=[0.01, 0, 0], q_LS=q_LS, omega_meas=np.zeros(3), bw=np.zeros(3), q_BS=q_BS,
             r_B_S=r_B_S, heel_B=heel, toe_B=toe, s0=[0.05], sig=[0.02])["r"]
    np.testing.assert_allclose(r, [0.5, 0, 0], atol=1e-12)


def test_build_all_names_and_interface():
    assert set(FUNCS) == set(REFERENCES)
    for name, f in FUNCS.items():
        assert f.name() == name
    d = FUNCS["dynamics"]
    assert d.name_in() == ["p0", "v0", "q0", "bw0", "ba", "p1", "v1", "q1", "dp", "dv", "dq", "Jq_bw", "Jv_bw",
                           "Jv_ba", "Jp_bw", "Jp_ba", "bw_lin", "ba_lin", "T", "g_L", "sig_p", "sig_v", "sig_q"]
    assert d.name_out() == ["r_p", "r_v", "r_q"]
    assert FUNCS["gnss_position"].name_in() == ["p_S", "v_S", "q_LS", "omega_meas", "bw", "l_S", "dt", "y",
                                                "sig_hor", "sig_vert"]
    assert FUNCS["hinge"].size_out(0) == (2, 1)
    assert FUNCS["hip_range_prior"].size_out(0) == (2, 1)
    assert FUNCS["mag_heading"].size_out(0) == (1, 1)
    assert all(isinstance(f, ca.Function) for f in res.build_all(mx=True).values())


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_matches_independent_numpy(name):
    rng = np.random.default_rng(sum(map(ord, name)))
    f, f_mx = FUNCS[name], res.BUILDERS[name](mx=True)
    for _ in range(5):
        kw = random_inputs(f, rng)
        got, got_mx = call(f, **kw), call(f_mx, **kw)
        want = REFERENCES[name](**kw)
        assert set(got) == set(want)
        for key in want:
            w = np.asarray(want[key], float).ravel()
            np.testing.assert_allclose(got[key], w, rtol=1e-12, atol=1e-12, err_msg=f"{name}.{key}")
            np.testing.assert_allclose(got_mx[key], got[key], rtol=1e-14, atol=1e-14, err_msg=f"{name}.{key} MX")


@pytest.mark.parametrize("name", sorted(n for n, f in FUNCS.items() if any(s.startswith("sig") for s in f.name_in())))
def test_residuals_scale_as_one_over_sigma(name):
    f = FUNCS[name]
    rng = np.random.default_rng(7)
    kw = random_inputs(f, rng)
    base = call(f, **kw)
    doubled = call(f, **{k: (2.0 * v if k.startswith("sig") else v) for k, v in kw.items()})
    for key in base:
        assert np.any(np.abs(base[key]) > 1e-6), "a random point should give a non-zero residual"
        np.testing.assert_allclose(doubled[key], 0.5 * base[key], rtol=1e-13, atol=1e-15)
    if name == "gnss_position":  # per-axis: sig_hor scales east/north, sig_vert up
        r = call(f, **{**kw, "sig_vert": 3.0 * kw["sig_vert"]})["r"]
        np.testing.assert_allclose(r, base["r"] * [1, 1, 1 / 3], rtol=1e-13)


# ----------------------------------------------------------- zero residual at exact states


def exp_integrals_closed_form(omega: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """G1 = int_0^T Exp(omega u) du and G2 = int_0^T (T - u) Exp(omega u) du, closed form."""
    th = np.linalg.norm(omega)
    K = skew(omega)
    G1 = T * np.eye(3) + (1 - np.cos(th * T)) / th**2 * K + (th * T - np.sin(th * T)) / th**3 * K @ K
    G2 = (T**2 / 2 * np.eye(3) + (th * T - np.sin(th * T)) / th**3 * K
          + (th**2 * T**2 / 2 - 1 + np.cos(th * T)) / th**4 * K @ K)
    return G1, G2


def gauss(fun, T: float, n: int = 40) -> np.ndarray:
    """Gauss-Legendre quadrature of fun(u) over [0, T] (exact to machine precision for these integrands)."""
    x, w = np.polynomial.legendre.leggauss(n)
    u = 0.5 * T * (x + 1)
    return 0.5 * T * sum(wi * fun(ui) for ui, wi in zip(u, w))


def dynamics_inputs(p0, v0, q0, p1, v1, q1, dp, dv, dq, T, **over):
    kw = dict(p0=p0, v0=v0, q0=q0, bw0=np.zeros(3), ba=np.zeros(3), p1=p1, v1=v1, q1=q1, dp=dp, dv=dv, dq=dq,
              Jq_bw=np.zeros((3, 3)), Jv_bw=np.zeros((3, 3)), Jv_ba=np.zeros((3, 3)), Jp_bw=np.zeros((3, 3)),
              Jp_ba=np.zeros((3, 3)), bw_lin=np.zeros(3), ba_lin=np.zeros(3), T=[T], g_L=GRAVITY_L,
              sig_p=[1.0], sig_v=[1.0], sig_q=[1.0])
    kw.update(over)
    return kw


@pytest.mark.parametrize("T, rate", [(0.1, 2.0), (1.0, 3.0)])
def test_dynamics_zero_for_constant_rate_and_body_frame_force(T, rate):
    """Constant omega_S and constant specific force f_S: increments in closed form, truth by quadrature."""
    rng = np.random.default_rng(11)
    q0, p0, v0 = unit(rng), rng.normal(size=3) * 10, rng.normal(size=3) * 2
    omega = rate * rng.normal(size=3) / np.sqrt(3)
    f_S = np.array([1.0, -2.0, 9.0]) + rng.normal(size=3)
    R0 = quat_to_matrix(q0)
    dR = lambda u: quat_to_matrix(quat_exp(omega * u))  # noqa: E731
    q1 = quat_mul(q0, quat_exp(omega * T))
    v1 = v0 + GRAVITY_L * T + R0 @ gauss(lambda u: dR(u) @ f_S, T)
    p1 = p0 + v0 * T + 0.5 * GRAVITY_L * T**2 + R0 @ gauss(lambda u: (T - u) * dR(u) @ f_S, T)
    G1, G2 = exp_integrals_closed_form(omega, T)
    out = call(FUNCS["dynamics"], **dynamics_inputs(p0, v0, q0, p1, v1, q1, G2 @ f_S, G1 @ f_S,
                                                     quat_exp(omega * T), T))
    for key in ("r_p", "r_v", "r_q"):
        assert np.abs(out[key]).max() < ZERO_TOL, (key, out[key])
    # and a wrong increment is seen: 1 mm of dp error gives r_p of 1e-3 (sigma 1)
    out = call(FUNCS["dynamics"], **dynamics_inputs(p0, v0, q0, p1, v1, q1, G2 @ f_S + [1e-3, 0, 0], G1 @ f_S,
                                                     quat_exp(omega * T), T))
    np.testing.assert_allclose(out["r_p"], [-1e-3, 0, 0], atol=ZERO_TOL)


def test_dynamics_zero_for_constant_rate_and_constant_acceleration():
    """Constant omega_S, constant a_L: truth in closed form, increments from what the IMU measures."""
    rng = np.random.default_rng(12)
    T = 0.1
    q0, p0, v0 = unit(rng), rng.normal(size=3) * 10, rng.normal(size=3) * 2
    omega, a_L = rng.normal(size=3) * 1.5, rng.normal(size=3) * 3
    q = lambda u: quat_mul(q0, quat_exp(omega * u))  # noqa: E731
    f_S = lambda u: quat_to_matrix(q(u)).T @ (a_L - GRAVITY_L)  # noqa: E731  (f = R_SL (a - g))
    dR = lambda u: quat_to_matrix(quat_exp(omega * u))  # noqa: E731
    dv = gauss(lambda u: dR(u) @ f_S(u), T)
    dp = gauss(lambda u: (T - u) * dR(u) @ f_S(u), T)
    kw = dynamics_inputs(p0, v0, q0, p0 + v0 * T + 0.5 * a_L * T**2, v0 + a_L * T, q(T), dp, dv,
                         quat_exp(omega * T), T, sig_p=[0.5], sig_v=[0.5], sig_q=[0.5])
    out = call(FUNCS["dynamics"], **kw)
    for key in ("r_p", "r_v", "r_q"):
        assert np.abs(out[key]).max() < ZERO_TOL, (key, out[key])


def _biased_increments(omega_hat, f_hat, T):
    G1, G2 = exp_integrals_closed_form(omega_hat, T)
    return quat_exp(omega_hat * T), G1 @ f_hat, G2 @ f_hat


def test_dynamics_bias_correction_is_first_order():
    """Increments integrated at bw_lin, ba_lin; the state holds the true biases. With Forster-style
    right-perturbation Jacobians the residual is O(dbw^2); without them it is O(dbw)."""
    rng = np.random.default_rng(13)
    T = 0.1
    omega, f_S = np.array([0.8, -1.5, 2.0]), np.array([0.5, 1.0, 9.5])
    bw_true, ba_true = np.array([0.01, -0.02, 0.015]), np.array([0.05, -0.03, 0.08])
    q0, p0, v0 = unit(rng), rng.normal(size=3), rng.normal(size=3)
    omega_m, f_m = omega + bw_true, f_S + ba_true  # what the IMU reports
    dq_t, dv_t, dp_t = _biased_increments(omega, f_S, T)
    R0 = quat_to_matrix(q0)
    q1, v1 = quat_mul(q0, dq_t), v0 + GRAVITY_L * T + R0 @ dv_t
    p1 = p0 + v0 * T + 0.5 * GRAVITY_L * T**2 + R0 @ dp_t

    def residual_norms(scale: float, use_jacobians: bool) -> np.ndarray:
        bw_lin = bw_true - scale * np.array([1.0, -0.5, 0.8]) * 1e-2
        ba_lin = ba_true - scale * np.array([0.5, 1.0, -1.0]) * 1e-2
        inc = lambda bw, ba: _biased_increments(omega_m - bw, f_m - ba, T)  # noqa: E731
        dq, dv, dp = inc(bw_lin, ba_lin)
        h = 1e-6
        Jq = np.zeros((3, 3)); Jv_w = np.zeros((3, 3)); Jp_w = np.zeros((3, 3))  # noqa: E702
        for i, e in enumerate(np.eye(3)):
            (qa, va, pa), (qb, vb, pb) = inc(bw_lin + h * e, ba_lin), inc(bw_lin - h * e, ba_lin)
            Jq[:, i] = (quat_log(quat_mul(quat_conj(dq), qa)) - quat_log(quat_mul(quat_conj(dq), qb))) / (2 * h)
            Jv_w[:, i], Jp_w[:, i] = (va - vb) / (2 * h), (pa - pb) / (2 * h)
        G1, G2 = exp_integrals_closed_form(omega_m - bw_lin, T)
        J = dict(Jq_bw=Jq, Jv_bw=Jv_w, Jv_ba=-G1, Jp_bw=Jp_w, Jp_ba=-G2) if use_jacobians else {}
        out = call(FUNCS["dynamics"], **dynamics_inputs(p0, v0, q0, p1, v1, q1, dp, dv, dq, T, bw0=bw_true,
                                                         ba=ba_true, bw_lin=bw_lin, ba_lin=ba_lin, **J))
        return np.array([np.linalg.norm(out[k]) for k in ("r_p", "r_v", "r_q")])

    with_j = residual_norms(1.0, True), residual_norms(0.1, True)
    without = residual_norms(1.0, False), residual_norms(0.1, False)
    assert np.all(without[0] > 1e-5)
    assert np.all(with_j[0] < 0.05 * without[0])  # the correction removes most of the error
    ratio_with, ratio_without = with_j[0] / with_j[1], without[0] / without[1]
    assert np.all((ratio_without > 8) & (ratio_without < 12)), ratio_without  # first order
    assert np.all((ratio_with > 50) & (ratio_with < 200)), ratio_with  # second order


def test_segment_from_sensor_and_placement_zero_for_rigid_mounting():
    rng = np.random.default_rng(21)
    for _ in range(5):
        p_B, q_LB, r_B_S, q_BS = rng.normal(size=3), unit(rng), rng.normal(size=3) * 0.1, unit(rng)
        q_LS = quat_mul(q_LB, q_BS)
        p_S = p_B + quat_to_matrix(q_LB) @ r_B_S
        seg = call(FUNCS["segment_from_sensor"], p_S=p_S, q_LS=q_LS, r_B_S=r_B_S, q_BS=q_BS)
        np.testing.assert_allclose(seg["p_B"], p_B, atol=ZERO_TOL)
        sign = np.sign(seg["q_LB"] @ q_LB)
        np.testing.assert_allclose(seg["q_LB"], sign * q_LB, atol=ZERO_TOL)
        out = call(FUNCS["placement"], p_S=p_S, q_LS=q_LS, p_B=p_B, q_LB=q_LB, r_B_S=r_B_S, q_BS=q_BS,
                   sig_p=[0.02], sig_q=[0.05])
        assert np.abs(out["e_p"]).max() < ZERO_TOL / 0.02 and np.abs(out["e_q"]).max() < ZERO_TOL / 0.05
        # a 1 cm sensor slip along the segment's x axis shows up as e_p = (1 cm / sigma, 0, 0)
        out = call(FUNCS["placement"], p_S=p_S + quat_to_matrix(q_LB) @ [0.01, 0, 0], q_LS=q_LS, p_B=p_B,
                   q_LB=q_LB, r_B_S=r_B_S, q_BS=q_BS, sig_p=[0.02], sig_q=[0.05])
        np.testing.assert_allclose(out["e_p"], [0.5, 0, 0], atol=1e-10)


def test_joint_and_hinge_zero_for_a_knee_rotated_about_y():
    rng = np.random.default_rng(31)
    thigh = 0.44
    for angle in (0.0, 0.3, 1.2, 2.0):
        p_m, q_m = rng.normal(size=3), unit(rng)
        r_m, r_n = np.array([0.0, 0.0, -thigh]), np.zeros(3)
        q_n = quat_mul(q_m, matrix_to_quat(rot_y(angle)))
        p_n = p_m + quat_to_matrix(q_m) @ r_m
        c = call(FUNCS["joint"], p_m=p_m, q_m=q_m, r_m=r_m, p_n=p_n, q_n=q_n, r_n=r_n, sig=[0.01])["c"]
        assert np.abs(c).max() < ZERO_TOL / 0.01
        e = call(FUNCS["hinge"], q_m=q_m, q_n=q_n, sig=[1.0])["e"]
        assert np.abs(e).max() < ZERO_TOL
    # a 5 deg varus (about x) or axial (about z) deviation after 0.7 rad of flexion is seen by the
    # hinge term: the child's y axis in the parent is R_y(0.7) R_dev y, projected on x and z
    q_m = unit(rng)
    a, fl = np.deg2rad(5.0), 0.7
    for R_dev, expected in (
        (rot_x(a), [np.sin(a) * np.sin(fl), np.sin(a) * np.cos(fl)]),
        (rot_z(a), [-np.sin(a) * np.cos(fl), np.sin(a) * np.sin(fl)]),
    ):
        q_n = quat_mul(q_m, matrix_to_quat(rot_y(fl) @ R_dev))
        e = call(FUNCS["hinge"], q_m=q_m, q_n=q_n, sig=[0.5])["e"]
        np.testing.assert_allclose(e, np.array(expected) / 0.5, atol=1e-12)


def test_gnss_zero_at_true_antenna_point_and_lever_arm_velocity():
    rng = np.random.default_rng(41)
    q0, p0, v = unit(rng), rng.normal(size=3) * 5, rng.normal(size=3)
    omega, bw, l_S = rng.normal(size=3), 0.01 * rng.normal(size=3), np.array([0.1, -0.2, 0.7])
    # rigid motion p(t) = p0 + v t, q(t) = q0 exp(omega t): antenna track p_ant(t)
    p_ant = lambda t: p0 + v * t + quat_to_matrix(quat_mul(q0, quat_exp(omega * t))) @ l_S  # noqa: E731
    h = 1e-5
    v_ant_fd = (p_ant(h) - p_ant(-h)) / (2 * h)
    common = dict(p_S=p0, v_S=v, q_LS=q0, omega_meas=omega + bw, bw=bw, l_S=l_S)
    r = call(FUNCS["gnss_position"], **common, dt=[0.0], y=p_ant(0.0), sig_hor=[2.0], sig_vert=[3.0])["r"]
    assert np.abs(r).max() < ZERO_TOL
    rv = call(FUNCS["gnss_velocity"], v_S=v, q_LS=q0, omega_meas=omega + bw, bw=bw, l_S=l_S, y_v=v_ant_fd,
              sig_speed=[1.0])["r"]
    assert np.abs(rv).max() < 1e-8  # central differences, h = 1e-5
    # exact-time rule: dt != 0 is exact for a non-rotating carrier with constant velocity
    still = dict(common, omega_meas=bw)
    r = call(FUNCS["gnss_position"], **still, dt=[0.15], y=p0 + quat_to_matrix(q0) @ l_S + 0.15 * v,
             sig_hor=[2.0], sig_vert=[3.0])["r"]
    assert np.abs(r).max() < ZERO_TOL
    # no lever arm: the thesis' model y - p_S
    r = call(FUNCS["gnss_position"], **dict(common, l_S=np.zeros(3)), dt=[0.0], y=p0 + [2.0, -2.0, 3.0],
             sig_hor=[2.0], sig_vert=[3.0])["r"]
    np.testing.assert_allclose(r, [1.0, -1.0, 1.0], atol=ZERO_TOL)


def test_zero_velocity_priors_quat_norm_zero_at_truth():
    rng = np.random.default_rng(51)
    q = unit(rng)
    assert np.abs(call(FUNCS["zero_velocity"], v_S=np.zeros(3), sig=[0.02])["r"]).max() == 0.0
    assert np.abs(call(FUNCS["quat_norm"], q=q)["c"]).max() < ZERO_TOL
    assert call(FUNCS["quat_norm"], q=2 * q)["c"][0] == pytest.approx(3.0, abs=ZERO_TOL)
    assert np.abs(call(FUNCS["orientation_prior"], q=q, q_prior=q, sig=[0.02, 0.02, 0.1])["r"]).max() < ZERO_TOL
    assert np.abs(call(FUNCS["orientation_prior"], q=q, q_prior=-q, sig=[0.02, 0.02, 0.1])["r"]).max() < ZERO_TOL
    p = rng.normal(size=3)
    assert np.abs(call(FUNCS["position_prior"], p=p, p_prior=p, sig=[2.0, 2.0, 3.0])["r"]).max() == 0.0
    b = rng.normal(size=3)
    assert np.abs(call(FUNCS["gyro_bias_walk"], bw0=b, bw1=b, sig=[1e-4])["r"]).max() == 0.0
    assert np.abs(call(FUNCS["acc_bias_prior"], ba=b, ba_prior=b, sig=[0.05])["r"]).max() == 0.0


def test_orientation_prior_heading_error_is_about_up_for_any_mounting():
    """A pelvis sensor on the sacrum has its z axis horizontal; a heading error must still land
    only in the third (L up) component, so a loose-heading prior is loose about the vertical."""
    q_sacrum = matrix_to_quat(rot_z(0.6) @ rot_y(np.pi / 2))  # sensor z points horizontally
    q_yawed = quat_mul(quat_exp([0.0, 0.0, 0.2]), q_sacrum)  # heading error 0.2 rad about L up
    r = call(FUNCS["orientation_prior"], q=q_yawed, q_prior=q_sacrum, sig=[0.02, 0.02, 0.1])["r"]
    np.testing.assert_allclose(r, [0.0, 0.0, 2 * np.sin(0.1) / 0.1], atol=ZERO_TOL)
    # scipy: the error rotation q q_prior^* is a pure rotation about L up
    rv = (Rotation.from_matrix(Rm(q_yawed)) * Rotation.from_matrix(Rm(q_sacrum)).inv()).as_rotvec()
    np.testing.assert_allclose(rv, [0, 0, 0.2], atol=ZERO_TOL)


def test_mag_heading_zero_when_aligned_and_sine_of_heading_error():
    rng = np.random.default_rng(61)
    m_ref = np.array([0.0, 20.0, -45.0])
    q = unit(rng)
    m_S = quat_to_matrix(q).T @ m_ref
    assert abs(call(FUNCS["mag_heading"], q_LS=q, m_S=m_S, m_ref_L=m_ref, sig=[1.0])["r"][0]) < ZERO_TOL
    for psi in (0.1, -0.4, 1.0):
        q_off = quat_mul(quat_exp([0, 0, psi]), q)  # estimate yawed by psi about up
        r = call(FUNCS["mag_heading"], q_LS=q_off, m_S=3.0 * m_S, m_ref_L=m_ref, sig=[0.5])["r"][0]
        assert r == pytest.approx(-np.sin(psi) / 0.5, abs=1e-12)  # and free of the field's magnitude
    # only the horizontal parts enter: a different dip of the reference field changes nothing
    r_dip = call(FUNCS["mag_heading"], q_LS=q, m_S=m_S, m_ref_L=m_ref * [1, 1, 0.5], sig=[1.0])["r"][0]
    assert abs(r_dip) < ZERO_TOL


def test_leg_length_sign():
    q_pel = np.array([1.0, 0, 0, 0])
    r_hip = np.array([0.0, 0.09, 0.0])
    L = 0.88
    straight = dict(p_pelvis=np.zeros(3), q_pelvis=q_pel, r_hip=r_hip, L=[L])
    c = call(FUNCS["leg_length"], **straight, p_foot=[0, 0.09, -L])["c"][0]
    assert abs(c) < ZERO_TOL
    assert call(FUNCS["leg_length"], **straight, p_foot=[0.2, 0.09, -0.7])["c"][0] < 0
    assert call(FUNCS["leg_length"], **straight, p_foot=[0.0, 0.09, -L - 0.05])["c"][0] > 0
    # finite derivative with the foot on the hip centre
    f = FUNCS["leg_length"]
    x = ca.SX.sym("x", 3)
    J = ca.Function("J", [x], [ca.jacobian(f(np.zeros(3), q_pel, r_hip, x, L), x)])(ca.DM(r_hip))
    assert np.all(np.isfinite(np.array(J)))


# ----------------------------------------------------------------------------- hip angles


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_hip_angles_of_constructed_rotations(side):
    f = FUNCS["hip_angles"]
    rng = np.random.default_rng(71)
    q_pel = unit(rng)
    deg = np.deg2rad
    down = np.array([0.0, 0.0, -1.0])  # thigh long axis points from hip to knee along -z

    def angles(R_rel, scale=1.0):
        q_t = quat_mul(q_pel, matrix_to_quat(R_rel))
        out = call(f, q_pelvis=scale * q_pel, q_thigh=q_t, side=[side])
        return np.array([out["flex"][0], out["abd"][0], out["rot"][0]])

    for th in (deg(20.0), deg(100.0), deg(-15.0)):
        R = rot_y(-th)  # pure flexion
        np.testing.assert_allclose(angles(R), [th, 0, 0], atol=1e-12)
        assert np.sign((R @ down)[0]) == np.sign(th)  # positive flexion: the knee goes forward (+x)
    th = deg(25.0)
    R = rot_x(side * th)  # pure abduction: the knee moves away from the midline
    np.testing.assert_allclose(angles(R), [0, th, 0], atol=1e-12)
    assert np.sign((R @ down)[1]) == side
    R = rot_z(-side * th)  # pure internal rotation: the knee's front turns towards the midline
    np.testing.assert_allclose(angles(R), [0, 0, th], atol=1e-12)
    assert np.sign((R @ np.array([1.0, 0, 0]))[1]) == -side
    # the composition in the stated Cardan order gives all three back, also for a non-unit q
    fl, ab, ro = deg(70.0), deg(-12.0), deg(18.0)
    R = rot_y(-fl) @ rot_x(side * ab) @ rot_z(-side * ro)
    np.testing.assert_allclose(angles(R), [fl, ab, ro], atol=1e-12)
    np.testing.assert_allclose(angles(R, scale=1.3), [fl, ab, ro], atol=1e-12)
    # the range prior and the bound quantities read the same angles
    r = call(FUNCS["hip_range_prior"], q_pelvis=q_pel, q_thigh=quat_mul(q_pel, matrix_to_quat(R)), side=[side],
             abd_center=[0.0], rot_center=[deg(5.0)], sig_abd=[deg(10.0)], sig_rot=[deg(15.0)])["r"]
    np.testing.assert_allclose(r, [ab / deg(10.0), (ro - deg(5.0)) / deg(15.0)], atol=1e-12)
    g = call(FUNCS["hip_range_g"], q_pelvis=q_pel, q_thigh=quat_mul(q_pel, matrix_to_quat(R)), side=[side])["g"]
    np.testing.assert_allclose(g, [ab, ro], atol=1e-12)


def test_hip_range_bounds():
    lo, hi = res.hip_range_bounds_rad()
    rng_deg = res.HIP_RANGE_DEG
    np.testing.assert_allclose(np.rad2deg(lo), [rng_deg["abduction"][0], rng_deg["internal_rotation"][0]])
    np.testing.assert_allclose(np.rad2deg(hi), [rng_deg["abduction"][1], rng_deg["internal_rotation"][1]])
    assert np.all(lo < 0) and np.all(hi > 0)
    with pytest.raises(ValueError):
        res.hip_range_bounds_rad({"abduction": (10.0, -10.0), "internal_rotation": (-45.0, 45.0)})


# ----------------------------------------------------------------------------- derivatives


def _symbolic_derivatives(f: ca.Function, seed: int):
    """Function x -> (outputs, Jacobian, Hessian of a random combination of the outputs), x = all inputs stacked."""
    syms = [ca.SX.sym(f.name_in(i), f.size_in(i)) for i in range(f.n_in())]
    x = ca.veccat(*syms)
    out = ca.veccat(*f.call(syms))
    lam = ca.DM(np.random.default_rng(seed).normal(size=out.numel()))
    H, _ = ca.hessian(ca.dot(lam, out), x)
    return ca.Function("d", [x], [out, ca.jacobian(out, x), H]), syms


def _stack(f: ca.Function, kw: dict) -> np.ndarray:
    # column-major, like veccat/vec
    return np.concatenate([np.asarray(kw[f.name_in(i)], float).reshape(f.size_in(i), order="F").ravel(order="F")
                           for i in range(f.n_in())])


def singular_point(f: ca.Function) -> dict[str, np.ndarray]:
    """Zero rotation, zero velocity, straight knee: identity quaternions, zero vectors, unit sigmas."""
    kw = {}
    for i in range(f.n_in()):
        name, shape = f.name_in(i), f.size_in(i)
        shape = shape[0] if shape[1] == 1 else shape
        if name in QUAT_INPUTS:
            kw[name] = np.array([1.0, 0, 0, 0])
        elif name.startswith("sig") or name in ("side", "L", "s0"):
            kw[name] = np.ones(shape)
        elif name == "T":
            kw[name] = [0.1]
        elif name == "f_S":  # a still sensor, level
            kw[name] = -GRAVITY_L
        elif name == "g_L":
            kw[name] = GRAVITY_L
        else:
            kw[name] = np.zeros(shape)
    if f.name() == "mag_heading":
        kw["m_S"] = kw["m_ref_L"] = np.array([0.0, 20.0, -45.0])
    if f.name() == "leg_length":
        kw["r_hip"], kw["p_foot"] = np.array([0, 0.09, 0]), np.array([0, 0.09, -1.0])
    return kw


@pytest.mark.parametrize("name", sorted(FUNCS))
def test_derivatives_finite_at_zero_rotation_velocity_and_straight_knee(name):
    f = FUNCS[name]
    d, _ = _symbolic_derivatives(f, 3)
    out, J, H = (np.array(v) for v in d(_stack(f, singular_point(f))))
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(J)) and np.all(np.isfinite(H)), name
    # the MX build gives the same Jacobian there
    f_mx = res.BUILDERS[name](mx=True)
    syms = [ca.MX.sym(f_mx.name_in(i), f_mx.size_in(i)) for i in range(f_mx.n_in())]
    x = ca.veccat(*syms)
    J_mx = ca.Function("j", [x], [ca.jacobian(ca.veccat(*f_mx.call(syms)), x)])(_stack(f, singular_point(f)))
    np.testing.assert_allclose(np.array(J_mx), J, atol=1e-13)


@pytest.mark.parametrize("name", sorted(FUNCS))
def test_jacobian_matches_central_differences(name):
    f = FUNCS[name]
    d, _ = _symbolic_derivatives(f, 5)
    rng = np.random.default_rng(sum(map(ord, name)) + 1)
    for _ in range(3):
        x0 = _stack(f, random_inputs(f, rng))
        J = np.array(d(x0)[1])
        h = 1e-6
        J_fd = np.empty_like(J)
        for i in range(x0.size):
            e = np.zeros_like(x0)
            e[i] = h
            J_fd[:, i] = (np.array(d(x0 + e)[0]) - np.array(d(x0 - e)[0])).ravel() / (2 * h)
        scale = max(1.0, np.abs(J).max())
        np.testing.assert_allclose(J, J_fd, rtol=1e-6, atol=1e-6 * scale, err_msg=name)
