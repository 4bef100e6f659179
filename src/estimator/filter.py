"""The iterated filter: a causal moving-window MAP estimator on the same problem.

At each processing instant k the MAP problem of eq. 2.21 is solved over the window of the
last L steps, instants s = k - L .. k (all instants from 0 while k < L), warm-started from the
previous window shifted by one step and the newest state predicted by the strapdown. With
L = 1 this is the thesis' iterated EKF (section 3.3): at most ``filter_max_iter`` Newton
iterations per step. The estimate at k is the window's last state: it uses data up to k only.

Arrival cost (derivation, see also docs/filter.md)
--------------------------------------------------
The factors that leave the window when it slides from [s, k] to [s+1, k+1] are those that
touch the first state x_s: the arrival prior on x_s itself (or, for the first window, the
initialisation and accelerometer-bias priors), the dynamics and gyro-bias walk from s to s+1,
the node terms at s (GNSS, contacts, hinge, hip range, joint penalties), and the hard
constraints at s (c_bio(x_s) = 0; unit quaternions are handled by the tangent
parameterisation). Linearised at the window's solution in the tangent space
d = (dx_s, dx_{s+1}, dba) (right perturbations q = q_bar ⊗ Exp(dtheta) for quaternions), the
cost of these factors is 1/2 ||J d + r||^2, i.e. a Gaussian with Gauss-Newton information
Lambda = J^T J and gradient g = J^T r, subject to the linearised constraint A dx_s = 0. With N
a basis of the null space of A, dx_s = N xi, and eliminating xi (Schur complement) leaves the
marginal of (x_{s+1}, ba):

    Lambda_m = L_rr - L_r0 N (N^T L_00 N)^+ N^T L_0r,
    g_m      = g_r  - L_r0 N (N^T L_00 N)^+ N^T g_0.

The linear term matters: at the window's optimum the dropped factors' gradient is balanced by
the factors at x_{s+1} that stay in the next window, so dropping g_m would count those twice.
The next window's arrival cost is 1/2 e^T Lambda_m e + g_m^T e with e the error of
(x_{s+1}, ba) about the window's solution; e is linear in the variables (qerr is linear in
q), so it is written as a quadratic form in the decision variables (``problem._arrival_fun``). On a linear-Gaussian problem this is exactly the
corresponding block of the full-problem posterior information (tests/test_filter.py).

Heading
-------
Every term but the GNSS fixes, the magnetometer and the initial priors is invariant under a
turn of the whole body about the vertical (gravity is vertical): without fixes the heading is
unobservable. Linearised at one point, those terms carry no information along the turn's
direction u (``heading_direction``: dp = z x (p - p_0), dv = z x v, dtheta = R^T z). The
arrival prior, though, was linearised at the previous window's estimate z_bar, and the next
marginalisation combines it with terms linearised at the current estimate x_s; its null
direction u(z_bar) is not u(x_s) (the v in dv = z x v differs by the window's correction of
the velocity, large against |v| as walking starts), so every step adds spurious heading
information, of the size of (the correction)^2 x (the velocity's information). On a simulated
walk without GNSS the filter's reported heading sigma fell from 3.8 to 0.9 deg within 2 s of
walking, its heading ran 15 deg off, and the fixes, then taken as wrong, could not pull it back
(docs/gnss-error.md). With ``filter_heading_transport`` (default) the prior's map from the
current tangent coordinates to its error coordinates, B = P(z_bar) T(x_s), gets the rank-one
correction that takes u(x_s) onto u(z_bar) and leaves the directions orthogonal to u(x_s)
alone (``transport_heading``), as an observability-constrained EKF keeps the propagated
unobservable direction: the prior then gives exactly its own heading information, the
initial prior's and the fixes', whatever the two linearisation points. The turn is about one
vertical axis for every step, the origin of L: about each instant's own position, the two
instants of a marginalisation would differ by a translation, which the position information
prices, and the spurious information came back.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import scipy.linalg

from gnssmocap.estimator import interrupt

from gnssmocap.estimator.assembly import irls_weight
from gnssmocap.estimator.estimate import (Estimate, antenna_lever_arm, gnss_gate, gnss_residuals, initial_priors,
                                          make_estimate, prepare_problem)
from gnssmocap.estimator.problem import gnss_error_params, gnss_white_sigmas
from gnssmocap.estimator.solve import SolveStats, make_solver
from gnssmocap.models.frames import GRAVITY_L
from gnssmocap.models.rotations import quat_mul, quat_normalize, quat_to_matrix, skew


def quat_tangent(q: np.ndarray) -> np.ndarray:
    """dq/d(dtheta) (4x3) of q ⊗ Exp(dtheta) at dtheta = 0."""
    w, x, y, z = q
    return 0.5 * np.array([[-x, -y, -z], [w, -z, y], [z, w, -x], [-y, x, w]])


def tangent_map(layout, x: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Matrix T (len(cols) x n_tan) mapping tangent perturbations onto x[cols]."""
    n = len(cols)
    # walk cols in layout order: quaternion quadruples become 3 tangent columns
    T = np.zeros((n, n))
    j = 0
    i = 0
    qstarts = {int(r[0]) for s in layout.sensors for r in layout.idx(s, "q")}
    while i < n:
        c = int(cols[i])
        if c in qstarts:
            T[i : i + 4, j : j + 3] = quat_tangent(x[c : c + 4])
            i += 4
            j += 3
        else:
            T[i, j] = 1.0
            i += 1
            j += 1
    return T[:, :j]


def _null_space(A: np.ndarray, n: int) -> np.ndarray:
    if A.shape[0] == 0:
        return np.eye(n)
    return scipy.linalg.null_space(A, rcond=1e-10)


def heading_direction(layout, z: np.ndarray, centre: np.ndarray | None = None) -> np.ndarray:
    """The global-heading direction u at the instant state z = [per sensor p, v, q, bw, then
    the per-instant extras] in its tangent space (per sensor dp, dv, dtheta, dbw, then the
    extras): the first-order change of z when the whole body is turned by one radian about the
    vertical of L through ``centre`` (m, L; default the first sensor's position p_0),
    ``dp_i = z_L x (p_i - centre)``, ``dv_i = z_L x v_i``, ``dtheta_i = R_i^T z_L`` (right
    perturbations), biases and extras (the GNSS error lives in L, not on the body) unchanged.

    Every term but the GNSS fixes, the magnetometer and the initial orientation and position
    priors is invariant under that turn (gravity is vertical), so without those the heading is
    unobservable and no linearisation of the other terms may carry information along u."""
    ns = len(layout.sensors)
    zh = np.array([0.0, 0.0, 1.0])
    u = np.zeros(12 * ns + layout.extra_step)
    c = z[0:3] if centre is None else np.asarray(centre, float)
    for i in range(ns):
        o, r = 13 * i, 12 * i
        R = quat_to_matrix(quat_normalize(z[o + 6 : o + 10]))
        u[r : r + 3] = np.cross(zh, z[o : o + 3] - c)
        u[r + 3 : r + 6] = np.cross(zh, z[o + 3 : o + 6])
        u[r + 6 : r + 9] = R.T @ zh
    return u


def transport_heading(B: np.ndarray, u_prior: np.ndarray, u_now: np.ndarray) -> np.ndarray:
    """Map B (error coordinates of a prior linearised at z_bar <- tangent coordinates at the
    current state) corrected by the rank-one term that takes the heading direction at the
    current state, ``u_now``, onto the prior's own, ``u_prior``: ``B' u_now = u_prior``, B
    unchanged on the directions orthogonal to ``u_now`` (module docstring, "Heading")."""
    nn = float(u_now @ u_now)
    if nn <= 0.0:
        return B
    return B + np.outer(u_prior - B @ u_now, u_now) / nn


def _linearize_instant(problem, x: np.ndarray, p: np.ndarray, j: int, prior, drop_ba_priors: bool, last: bool,
                       heading_transport: bool = False):
    """Gauss-Newton information of the factors that touch window instant j and reach no
    earlier instant, in the tangent space of (x_j[, x_{j+1}], ba), plus the hard constraints.

    ``prior``: ``(z_bar, g, H)`` in x-space over (x_j, ba) used instead of the window's own
    arrival stage (the covariance recursion), or None. ``heading_transport``: the prior's
    heading direction is carried onto the current state's (``transport_heading``), so that a
    prior linearised at another estimate adds no information on the unobservable heading.
    """
    L = problem.layout
    nlp = problem.nlp
    idx_j = L.step_idx(j)
    idx_ba = np.concatenate([L.idx(s, "ba") for s in L.sensors])
    cols = np.concatenate([idx_j] + ([] if last else [L.step_idx(j + 1)]) + [idx_ba])
    colpos = -np.ones(L.n_x, dtype=np.int64)
    colpos[cols] = np.arange(len(cols))
    inj = np.zeros(L.n_x, dtype=bool)
    inj[idx_j] = True
    select = {}
    H_arr = None
    if prior is not None:
        zb, ga, Ha = prior
        vi = np.concatenate([idx_j, idx_ba])
        H_arr = (vi, Ha, Ha @ (x[vi] - zb) + ga, zb)
    for st in nlp.stages:
        if st.name == "quat_norm":
            continue
        if st.name == "arrival":  # a quadratic form: its x-space Hessian is a parameter block
            if prior is None and j == 0:
                n_a = st.var_idx.shape[1]
                th = p[st.par_idx[0]]
                zb, ga, Ha = th[:n_a], th[n_a : 2 * n_a], th[2 * n_a :].reshape(n_a, n_a).T
                vi = st.var_idx[0]
                H_arr = (vi, Ha, Ha @ (x[vi] - zb) + ga, zb)
            continue
        if st.kind == "constraint" and not np.all(st.lbg == st.ubg):
            continue  # inequalities (leg length, hip bounds) are inactive in the normal range
        touches = inj[st.var_idx].any(axis=1) & (colpos[st.var_idx] >= 0).all(axis=1)
        if drop_ba_priors and st.name == "acc_bias_prior":
            touches[:] = True
        select[st.name] = np.nonzero(touches)[0]
    Jrows, Arows, rvals = [], [], []
    for st, vi, val, jac in nlp.linearize(x, p, select):
        m, n_out, n_z = jac.shape
        if st.kind == "robust":  # Gauss-Newton of 1/2 rho(|r|^2): the IRLS weight rho'(s)
            sw = np.sqrt(irls_weight(st, val, p[st.par_idx[select[st.name], -1]]))
            val, jac = val * sw[:, None], jac * sw[:, None, None]
        block = np.zeros((m * n_out, len(cols)))
        rows = np.repeat(np.arange(m) * n_out, n_out) + np.tile(np.arange(n_out), m)
        for c in range(n_z):
            block[rows, np.repeat(colpos[vi[:, c]], n_out)] += jac[:, :, c].ravel()
        (Jrows if st.kind in ("cost", "robust") else Arows).append(block)
        if st.kind in ("cost", "robust"):
            rvals.append(val.ravel())
    T = tangent_map(L, x, cols)
    J = np.vstack(Jrows) @ T if Jrows else np.zeros((0, T.shape[1]))
    A = np.vstack(Arows) @ T if Arows else np.zeros((0, T.shape[1]))
    r = np.concatenate(rvals) if rvals else np.zeros(0)
    Lam = J.T @ J
    grad = J.T @ r
    if H_arr is not None:
        vi, H, g_x, _ = H_arr
        Ta = T[colpos[vi]]
        if heading_transport:
            # H = P^T Lambda P and g_x = P^T (Lambda e0 + g_e) with P = error_map(z_bar): work in
            # the prior's error coordinates, where its heading direction is u(z_bar)
            ns = len(L.sensors)
            zb = H_arr[3]
            P = error_map(zb, ns, L.extra_step)
            Pp = np.linalg.pinv(P)
            Lam_e = Pp.T @ H @ Pp
            g_e = Pp.T @ g_x
            n_s = 12 * ns + L.extra_step
            u_now = np.zeros(T.shape[1])
            # one centre for every step, the origin of L (the first fix): per-instant centres
            # differ by the step's displacement, and that translation, which the position
            # information prices, made spurious heading information again
            centre = np.zeros(3)
            u_now[:n_s] = heading_direction(L, x[idx_j], centre)
            u_prior = np.zeros(P.shape[0])
            u_prior[:n_s] = heading_direction(L, zb[: 13 * ns + L.extra_step], centre)
            B = transport_heading(P @ Ta, u_prior, u_now)
            Lam += B.T @ Lam_e @ B
            grad += B.T @ g_e
        else:
            Lam += Ta.T @ H @ Ta
            grad += Ta.T @ g_x
    return Lam, grad, A


def marginalize_instant(problem, x: np.ndarray, p: np.ndarray, j: int = 0, prior=None, drop_ba_priors: bool = False,
                        heading_transport: bool = False):
    """Prior ``(z_bar, g, H)`` on (x_{j+1}, ba) after eliminating window instant j (module
    docstring): ``f(z) = 1/2 (z - z_bar)^T H (z - z_bar) + g^T (z - z_bar)`` in x-space.
    ``heading_transport``: see ``_linearize_instant``."""
    L = problem.layout
    Lam, grad, A = _linearize_instant(problem, x, p, j, prior, drop_ba_priors, last=False,
                                      heading_transport=heading_transport)
    n0 = 12 * len(L.sensors) + L.extra_step
    Lm, gm = marginal_information(Lam, A[:, :n0], n0, g=grad)
    idx_ba = np.concatenate([L.idx(s, "ba") for s in L.sensors])
    z_bar = x[np.concatenate([L.step_idx(j + 1), idx_ba])]
    Pm = error_map(z_bar, len(L.sensors), L.extra_step)
    return z_bar, Pm.T @ gm, Pm.T @ Lm @ Pm


def marginalize_first(problem, x: np.ndarray, p: np.ndarray, drop_ba_priors: bool, heading_transport: bool = False):
    """The next window's arrival prior: eliminate the window's first instant (see
    ``marginalize_instant``)."""
    return marginalize_instant(problem, x, p, 0, None, drop_ba_priors, heading_transport)


def covariance_at(problem, x: np.ndarray, p: np.ndarray, j: int, prior, heading_transport: bool = False) -> np.ndarray:
    """Covariance (tangent space: per sensor dp, dv, dtheta, dbw; then dba) of window instant j
    from a prior on (x_j, ba) and the factors at j, with the hard constraints at j."""
    Lam, _, A = _linearize_instant(problem, x, p, j, prior, False, last=True, heading_transport=heading_transport)
    N = _null_space(A, Lam.shape[0])
    return N @ np.linalg.pinv(N.T @ Lam @ N, rcond=1e-12, hermitian=True) @ N.T


def pelvis_covariance(cov: np.ndarray, sensors: tuple, q_LS: np.ndarray, mount, sensor: str):
    """(3x3 covariance of the pelvis segment origin in L, variance of the pelvis heading)."""
    i = sensors.index(sensor)
    sl = np.r_[12 * i : 12 * i + 3, 12 * i + 6 : 12 * i + 9]
    S = cov[np.ix_(sl, sl)]
    R = quat_to_matrix(quat_normalize(q_LS))
    u = quat_to_matrix(mount.q_BS).T @ mount.r_B_m
    Jp = np.hstack([np.eye(3), R @ skew(u)])  # p_B = p_S - R_LS u, right perturbation of q_LS
    ez = R.T @ np.array([0.0, 0.0, 1.0])
    return Jp @ S @ Jp.T, float(ez @ S[3:, 3:] @ ez)


def fix_covariance(cov: np.ndarray, sensors: tuple, q_LS: np.ndarray, mount, sensor: str) -> np.ndarray:
    """3x3 covariance of what a fix measures under the ``markov`` error model, the pelvis
    origin plus the GNSS error state e (tangent columns right after the sensors' 12 each):
    p_B and e are strongly anti-correlated (only their sum is observed), so it is far below
    the sum of their variances."""
    i = sensors.index(sensor)
    ne = 12 * len(sensors)
    sl = np.r_[12 * i : 12 * i + 3, 12 * i + 6 : 12 * i + 9, ne : ne + 3]
    S = cov[np.ix_(sl, sl)]
    R = quat_to_matrix(quat_normalize(q_LS))
    u = quat_to_matrix(mount.q_BS).T @ mount.r_B_m
    J = np.hstack([np.eye(3), R @ skew(u), np.eye(3)])
    return J @ S @ J.T


def error_map(z_bar: np.ndarray, n_sensors: int, n_extra: int = 0) -> np.ndarray:
    """P with e = P (z - z_bar): identity on p, v, bw, the per-instant extras and ba;
    2 vec(q_bar^* ⊗ .) on q. z = [13 per sensor, n_extra, 3 per sensor]."""
    n_a = 16 * n_sensors + n_extra
    P = np.zeros((15 * n_sensors + n_extra, n_a))
    for i in range(n_sensors):
        o, r = 13 * i, 12 * i
        P[r : r + 6, o : o + 6] = np.eye(6)
        w, x, y, z = z_bar[o + 6 : o + 10]
        # rows 1..3 of the left-multiplication matrix of conj(q_bar)
        P[r + 6 : r + 9, o + 6 : o + 10] = 2.0 * np.array([[-x, w, z, -y], [-y, -z, w, x], [-z, y, -x, w]])
        P[r + 9 : r + 12, o + 10 : o + 13] = np.eye(3)
    P[12 * n_sensors :, 13 * n_sensors :] = np.eye(3 * n_sensors + n_extra)
    return P


def marginal_information(Lam: np.ndarray, A0: np.ndarray, n0: int, g: np.ndarray | None = None):
    """Marginalise the first ``n0`` variables of the Gaussian ``1/2 d^T Lam d + g^T d`` subject
    to ``A0 d_0 = 0`` (module docstring): null-space projection, then the Schur complement.

    Returns ``(Lam_m, g_m)``, the information and gradient (at d = 0) of the remaining
    variables; ``Lam_m`` is symmetrised and projected onto the semi-definite cone.
    """
    N = _null_space(A0, n0)
    L00 = N.T @ Lam[:n0, :n0] @ N
    L0r = N.T @ Lam[:n0, n0:]
    Lrr = Lam[n0:, n0:]
    L00_inv = np.linalg.pinv(L00, rcond=1e-12, hermitian=True)
    Lm = Lrr - L0r.T @ L00_inv @ L0r
    Lm = 0.5 * (Lm + Lm.T)
    w, V = np.linalg.eigh(Lm)
    Lm = (V * np.clip(w, 0.0, None)) @ V.T
    gm = None
    if g is not None:
        gm = g[n0:] - L0r.T @ L00_inv @ (N.T @ g[:n0])
    return Lm, gm


def _predict(x_last: dict, inc, k: int, T: float) -> dict:
    """Strapdown prediction of one sensor's state from instant k to k+1 (eq. 2.4, no noise)."""
    q = quat_normalize(x_last["q"])
    R = quat_to_matrix(q)
    return {
        "p": x_last["p"] + T * x_last["v"] + R @ inc.dp[k] + 0.5 * T * T * GRAVITY_L,
        "v": x_last["v"] + R @ inc.dv[k] + T * GRAVITY_L,
        "q": quat_normalize(quat_mul(q, inc.dq[k])),
        "bw": x_last["bw"],
    }


def _innovation_chi2(prob, x0, p, local: int, P_pos, gnss, k: int, sigmas=None) -> float:
    """chi-square of a new GNSS fix against the prediction (see the gating in ``run_filter``).

    ``sigmas``: under the ``markov`` error model the residual is whitened by the white part
    of the reported sigmas (``problem.gnss_white_sigmas``), and ``P_pos`` is the covariance
    of the pelvis plus the error state (``fix_covariance``)."""
    res = gnss_residuals(prob, x0, p, [local])
    if not len(res):
        return 0.0
    r = res[0]
    if P_pos is None:
        return float(r @ r)
    j = int(np.searchsorted(gnss.k, k))
    sh, sv = gnss.sigma_hor_m[j], gnss.sigma_vert_m[j]
    if sigmas is not None:
        sh, sv = gnss_white_sigmas(sigmas, sh, sv)
    w = 1.0 / np.array([sh, sh, sv])
    S = np.eye(3) + (w[:, None] * P_pos * w[None, :])
    return float(r @ np.linalg.solve(S, r))


def run_filter(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None, codegen=None) -> Estimate:
    import dataclasses

    from gnssmocap.estimator.initial_guess import initial_guess
    from gnssmocap.estimator.problem import make_spec, stance_representatives
    from gnssmocap.estimator.solve import run

    t_start = time.perf_counter() if t_start is None else t_start
    if cfg.terms.stance_height != "off" and not cfg.filter_stance_height:
        # the filter's form anchors each stance to the filter's own earlier estimate as if it
        # were measured: its covariance becomes overconfident (config.filter_stance_height)
        cfg = cfg.with_terms(stance_height="off")
        pre.log.append("filter: the stance-height prior is left out (filter_stance_height = false: its filter form "
                       "makes the covariance overconfident)")
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    K1 = len(pre.t_s)
    Lw = min(cfg.window, K1 - 1) if K1 > 1 else 0
    T = pre.T_s
    sopt = dataclasses.replace(
        cfg.solver_options,
        max_iter=cfg.filter_max_iter,
        tol=cfg.filter_tol,
        acceptable_tol=max(cfg.filter_tol, cfg.solver_options.acceptable_tol),
        ipopt={"acceptable_iter": 1, **cfg.solver_options.ipopt},
        max_time_s=0.0,
    )
    cache: dict = {}
    cg_built: dict = {}

    def get(n: int, arrival: bool):
        key = (n, arrival)
        if key not in cache:
            spec = make_spec(sensor_segments, chain, n, cfg, has_gnss, antenna_segment, arrival_prior=arrival,
                             robust_irls=True)
            prob, rep = prepare_problem(spec, codegen)
            for name in rep.get("built", {}):
                cg_built[name] = rep["built"][name]
            prob.set_lever_arm(antenna_lever_arm(session, pre, spec, cfg))
            cache[key] = (prob, make_solver(prob.nlp, sopt, f"filter_{n}_{int(arrival)}"))
        return cache[key]

    # The first window is [0, 1]: alone, the first instant's problem (priors and one node) has
    # directions IPOPT could not step along reliably; instant 0 is therefore reported from the
    # first two-instant window (0.1 s of look-ahead for that one instant, documented).
    n_first = 2 if K1 >= 2 else 1
    prob1, _ = get(n_first, False)
    spec1 = prob1.spec
    l_S = antenna_lever_arm(session, pre, spec1, cfg)
    priors, p_root0 = initial_priors(pre, spec1, cfg, l_S)
    x0_full = initial_guess(pre, spec1, prob1.layout, dims, p_root0, l_S, False)
    build_s = time.perf_counter() - t_start

    sensors = spec1.sensors
    est = {s: {"p": np.zeros((K1, 3)), "v": np.zeros((K1, 3)), "q": np.zeros((K1, 4)), "bw": np.zeros((K1, 3))} for s in sensors}
    ba_out = {s: np.zeros(3) for s in sensors}
    latency = np.zeros(K1)
    iters = np.zeros(K1, dtype=int)
    statuses: list[str] = []
    n_bad = 0
    worst_status = "Solve_Succeeded"
    arrival = None
    run_prior = None
    covariance = cfg.filter_covariance and "pelvis" in sensor_segments.values()
    cov_sensor = next((n_ for n_, seg in sensor_segments.items() if seg == "pelvis"), None)
    cov_p = np.full((K1, 3, 3), np.nan)
    cov_h = np.full(K1, np.nan)
    markov = spec1.gnss_error == "markov"
    ht = cfg.filter_heading_transport
    cov_fix = np.full((K1, 3, 3), np.nan)  # markov: pelvis + GNSS error state (the gate's)
    if markov:
        gm = gnss_error_params(cfg.sigmas, T)
        gm_a = np.array([gm["a_hor"], gm["a_hor"], gm["a_vert"]])
    x_prev = None
    prev_layout = None
    s_prev = 0
    # chi-square gating of GNSS epochs (robust GNSS): an epoch is tested against the prediction
    # when it arrives at the newest instant (below); a rejected epoch stays out for good
    gate = gnss_gate(cfg)
    gnss_at = set() if pre.gnss is None else {int(k_) for k_ in pre.gnss.k}
    rejected: dict[int, float] = {}
    last_fix_k = 0
    gate_forced_open = False
    deadline = t_start + cfg.solver_options.max_time_s if cfg.solver_options.max_time_s > 0 else None
    stopped_at = None
    interrupted = False
    t_loop = time.perf_counter()
    last_print = 0.0
    total_iter = 0
    t_fun = t_la = 0.0  # the steps' function-evaluation and linear-algebra times, summed
    max_viol = 0.0
    latency[0] = np.nan
    # stance-height prior, node form (problem.ProblemSpec.height_pairs): each stance's
    # representative instant is pulled to the filter's latest estimate of the foot's height at
    # its previous stance (a fixed parameter: that stance has usually left the window)
    height_on = spec1.terms.stance_height != "off" and spec1.feet
    reps = {sn: stance_representatives(pre.stance[sn], pre.increments[sn].omega_S - pre.increments[sn].bw_lin)
            for sn in spec1.feet if sn in pre.stance} if height_on else {}
    h_latest = {sn: np.full(K1, np.nan) for sn in reps}

    def height_anchor():
        out = {}
        for sn, r in reps.items():
            a = np.full(K1, np.nan)
            a[r[1:]] = h_latest[sn][r[:-1]]
            out[sn] = a
        return out if reps else None

    for k in range(n_first - 1, K1):
        t0 = time.perf_counter()
        s = max(0, k - Lw)
        n = k - s + 1
        use_arrival = s > 0
        prob, solver = get(n, use_arrival)
        if deadline is not None and time.perf_counter() > deadline:
            stopped_at = k
            break
        if interrupt.requested() is not None:  # SIGINT / SIGTERM: stop between two steps
            stopped_at = k
            interrupted = True
            break
        anchors = height_anchor()
        p = prob.parameters(pre, cfg, dims, k0=s, init_prior=priors, arrival=arrival if use_arrival else None,
                            gnss_rejected=rejected, height_anchor=anchors)
        # warm start
        if x_prev is None:
            x0 = x0_full
        else:
            st_prev = prev_layout.unpack(x_prev)
            shift = s - s_prev
            states = {}
            if markov:  # the error state's prediction: its Gauss-Markov mean
                e_prev = st_prev["extras"]["gnss_err"]
                states["extras"] = {"gnss_err": np.vstack([e_prev[shift:], (gm_a * e_prev[-1])[None, :]])}
            for sn in sensors:
                d = st_prev[sn]
                keep = {f: d[f][shift:] for f in ("p", "v", "q", "bw")}
                last = {f: d[f][-1] for f in ("p", "v", "q", "bw")}
                pred = _predict(last, pre.increments[sn], k - 1, T)
                states[sn] = {f: np.vstack([keep[f], pred[f][None, :]]) for f in ("p", "v", "q", "bw")}
                states[sn]["ba"] = d["ba"]
            x0 = prob.layout.pack(states)
        if gate < np.inf and k in gnss_at:
            # innovation test at the prediction: the whitened residual of the new fix at the
            # warm start, against its covariance I + W P W (P: the pelvis position covariance
            # of the previous step, W the fix's whitening); after robust.max_reject_s without
            # an accepted fix the gate opens, so a drifted filter is pulled back, not locked out
            P_src = cov_fix if markov else cov_p
            P = P_src[k - 1] if covariance and k >= 1 and np.all(np.isfinite(P_src[k - 1])) else None
            chi = _innovation_chi2(prob, x0, p, n - 1, P, pre.gnss, k, cfg.sigmas if markov else None)
            forced = gate_forced_open or (k - last_fix_k) * T > cfg.robust.max_reject_s
            if chi > gate and not forced:
                rejected[k] = chi
                p = prob.parameters(pre, cfg, dims, k0=s, init_prior=priors, arrival=arrival if use_arrival else None,
                                    gnss_rejected=rejected, height_anchor=anchors)
            else:
                last_fix_k = k
                # once forced open, the gate stays open until a fix passes it again
                gate_forced_open = chi > gate
        x, lam_g, lam_x, stats = run(solver, prob.nlp, x0, p, cost_terms=False)
        ok = stats.converged or (stats.status == "Maximum_Iterations_Exceeded" and stats.max_violation < 1e-6)
        if not ok:
            n_bad += 1
            worst_status = stats.status
        total_iter += stats.iterations
        t_fun += stats.t_function_s
        t_la += stats.t_linear_algebra_s
        iters[k] = stats.iterations
        max_viol = max(max_viol, stats.max_violation)
        statuses.append(stats.status)
        st = prob.layout.unpack(x)
        for sn in sensors:
            for f in ("p", "v", "q", "bw"):
                est[sn][f][k] = st[sn][f][-1]
                if k == 1:
                    est[sn][f][0] = st[sn][f][0]
            ba_out[sn] = st[sn]["ba"]
            if sn in h_latest:
                h_latest[sn][s : k + 1] = st[sn]["p"][:, 2]
        # the next window slides: marginalise this window's first state
        if k + 1 < K1 and max(0, k + 1 - Lw) == s + 1:
            arrival = marginalize_first(prob, x, p, drop_ba_priors=not use_arrival, heading_transport=ht)
        if covariance:
            # a one-step recursion on the filter's own estimates: the prior on x_k from
            # everything before k, then the factors at k (module docstring)
            jl = n - 1
            if k == 1:
                cov0 = covariance_at(prob, x, p, 0, None, ht)
                cov_p[0], cov_h[0] = pelvis_covariance(cov0, sensors, st[cov_sensor]["q"][0], pre.mounts[cov_sensor], cov_sensor)
            if k > 0:
                run_prior = marginalize_instant(prob, x, p, jl - 1, run_prior, drop_ba_priors=(k == 1),
                                                heading_transport=ht)
            cov = covariance_at(prob, x, p, jl, run_prior, ht)
            cpos, hvar = pelvis_covariance(cov, sensors, st[cov_sensor]["q"][-1], pre.mounts[cov_sensor], cov_sensor)
            if markov:
                cov_fix[k] = fix_covariance(cov, sensors, st[cov_sensor]["q"][-1], pre.mounts[cov_sensor], cov_sensor)
            cov_p[k] = cpos
            cov_h[k] = hvar
        x_prev = x
        prev_layout = prob.layout
        s_prev = s
        latency[k] = 1e3 * (time.perf_counter() - t0)
        if progress and time.perf_counter() - last_print > 0.5:
            last_print = time.perf_counter()
            rate = (k + 1) / (last_print - t_loop)
            print(f"\rfilter: step {k + 1}/{K1}  {rate:6.1f} steps/s  median {np.nanmedian(latency[: k + 1]):.1f} ms",
                  end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    # outputs
    import copy

    from gnssmocap.estimator.layout import Layout

    if stopped_at is not None:  # --max-solve-time: the instants estimated so far, marked not converged
        K1 = max(int(stopped_at), 1)
        pre = copy.copy(pre)
        pre.t_s = pre.t_s[:K1]
        pre.stance = {k_: v[:K1] for k_, v in pre.stance.items()}
        why = "a stop request (signal)" if interrupted else f"the time limit ({cfg.solver_options.max_time_s:g} s)"
        pre.log = list(pre.log) + [f"filter: stopped by {why} after {K1} of {len(latency)} instants"]
        est = {sn: {f: v[:K1] for f, v in d.items()} for sn, d in est.items()}
        latency, iters = latency[:K1], iters[:K1]
        cov_p, cov_h = cov_p[:K1], cov_h[:K1]
        n_bad += 1
        worst_status = "Interrupted" if interrupted else "Maximum_WallTime_Exceeded"
    lay = Layout(sensors, K1)
    states = {sn: {**est[sn], "ba": ba_out[sn]} for sn in sensors}
    x_all = lay.pack(states)
    spec_all = make_spec(sensor_segments, chain, K1, cfg, has_gnss, antenna_segment)
    wall = time.perf_counter() - t_start
    stats = SolveStats(
        status="Solve_Succeeded" if n_bad == 0 else worst_status,
        converged=n_bad == 0,
        iterations=int(total_iter),
        wall_s=wall,
        t_function_s=float(t_fun),
        t_linear_algebra_s=float(t_la),
        cost=float("nan"),  # a moving-window filter has no single cost (the summary says n/a)
        cost_by_term={},
        max_violation=float(max_viol),
        n_x=int(cache[next(iter(cache))][0].nlp.n_x),
        n_g=int(cache[next(iter(cache))][0].nlp.n_g),
        build_s=build_s,
        extra={"window": Lw, "steps": K1, "steps_not_converged": n_bad, "median_iterations": float(np.median(iters))},
    )
    if codegen is not None:
        stats.extra["codegen"] = {"built": cg_built, "problems": len(cache)}
    if rejected:
        pre.log.append(f"GNSS: {len(rejected)} epoch(s) rejected by the chi-square gate (p = {cfg.robust.gate_prob})")
    rk = np.array(sorted(rejected), dtype=np.int64)
    out = make_estimate(
        "filter", lay, x_all, spec_all, pre, cfg, dims, set_name, sensor_segments, stats,
        step_latency_ms=latency,
        covariance={"pelvis_p_L": cov_p, "pelvis_heading_var_rad2": cov_h} if covariance else {},
        gnss_rejected_k=rk, gnss_rejected_chi2=np.array([rejected[k_] for k_ in rk]), lever_arm_S=np.asarray(l_S, float),
    )
    if out.gnss_k is not None:
        out.gnss_k = out.gnss_k[out.gnss_k < K1]
    if interrupted:
        raise interrupt.Interrupted(interrupt.requested(), out)
    return out
