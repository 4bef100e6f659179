"""The filter's original per-instant elimination (one Python pass over the stages per
eliminated instant), kept as an independent reference for the batched one
(``gnssmocap.estimator.elimination.StepLinearization``)."""

import numpy as np

from gnssmocap.estimator.assembly import irls_weight
from gnssmocap.estimator.elimination import error_map, marginal_information, null_space as _null_space, quat_tangent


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


def linearize_instant(problem, x: np.ndarray, p: np.ndarray, j: int, prior, drop_ba_priors: bool, last: bool):
    """Gauss-Newton information of the factors that touch window instant j and reach no
    earlier instant, in the tangent space of (x_j[, x_{j+1}], ba), plus the hard constraints.

    ``prior``: ``(z_bar, g, H)`` in x-space over (x_j, ba) used instead of the window's own
    arrival stage (the covariance recursion), or None.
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
        H_arr = (vi, Ha, Ha @ (x[vi] - zb) + ga)
    for st in nlp.stages:
        if st.name == "quat_norm":
            continue
        if st.name == "arrival":  # a quadratic form: its x-space Hessian is a parameter block
            if prior is None and j == 0:
                n_a = st.var_idx.shape[1]
                th = p[st.par_idx[0]]
                zb, ga, Ha = th[:n_a], th[n_a : 2 * n_a], th[2 * n_a :].reshape(n_a, n_a).T
                vi = st.var_idx[0]
                H_arr = (vi, Ha, Ha @ (x[vi] - zb) + ga)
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
        vi, H, g_x = H_arr
        Ta = T[colpos[vi]]
        Lam += Ta.T @ H @ Ta
        grad += Ta.T @ g_x
    return Lam, grad, A


def marginalize_instant(problem, x: np.ndarray, p: np.ndarray, j: int = 0, prior=None, drop_ba_priors: bool = False):
    """Prior ``(z_bar, g, H)`` on (x_{j+1}, ba) after eliminating window instant j (module
    docstring): ``f(z) = 1/2 (z - z_bar)^T H (z - z_bar) + g^T (z - z_bar)`` in x-space."""
    L = problem.layout
    Lam, grad, A = linearize_instant(problem, x, p, j, prior, drop_ba_priors, last=False)
    n0 = 12 * len(L.sensors) + L.extra_step
    Lm, gm = marginal_information(Lam, A[:, :n0], n0, g=grad)
    idx_ba = np.concatenate([L.idx(s, "ba") for s in L.sensors])
    z_bar = x[np.concatenate([L.step_idx(j + 1), idx_ba])]
    Pm = error_map(z_bar, len(L.sensors), L.extra_step)
    return z_bar, Pm.T @ gm, Pm.T @ Lm @ Pm


def marginalize_first(problem, x: np.ndarray, p: np.ndarray, drop_ba_priors: bool):
    """The next window's arrival prior: eliminate the window's first instant (see
    ``marginalize_instant``)."""
    return marginalize_instant(problem, x, p, 0, None, drop_ba_priors)


def covariance_at(problem, x: np.ndarray, p: np.ndarray, j: int, prior) -> np.ndarray:
    """Covariance (tangent space: per sensor dp, dv, dtheta, dbw; then dba) of window instant j
    from a prior on (x_j, ba) and the factors at j, with the hard constraints at j."""
    Lam, _, A = linearize_instant(problem, x, p, j, prior, False, last=True)
    N = _null_space(A, Lam.shape[0])
    return N @ np.linalg.pinv(N.T @ Lam @ N, rcond=1e-12, hermitian=True) @ N.T


def marginalize_carrying_xspace(problem, x, p, n_elim, first_window, reverse, k0, reps, receiver):
    """The seam prior with the stance heights carried, in its former form (main 446aa70,
    ``windowed._marginalize_carrying``): every instant's marginal taken back to x-space
    (``error_map``) and the next instant's prior mapped into its tangent space again
    (``StepLinearization._tangent``), one instant's factors at a time. The reference for the
    chain that stays in the tangent coordinates and forms the factors by chunks; returns
    ``(prior, dropped, seam)`` as ``windowed.marginalize_span``."""
    from gnssmocap.estimator.windowed import _chain_setup, _keep_functionals, _open_at_seam, _prior_slots, _slots_prior_in_x_space

    L, S, n_ba, order_j, lin, vi, r, J, inst, sensor_of, foot_of = _chain_setup(problem, x, p, n_elim, first_window,
                                                                               reverse)
    slots = []
    prior = lin.own_prior()
    if prior is not None:
        tail = lin.start.var_idx[0][S + n_ba :]
        slots = _prior_slots(problem, tail, reps, k0, reverse)
    n0 = lin.n0
    near, far = (1, 0) if not reverse else (0, 1)
    zi = np.r_[0:S, 2 * S : lin.n_cols]
    ti = np.r_[0:n0, 2 * n0 : lin.n_tan]
    for j in order_j:
        i = j - 1 if reverse else j + 1
        Lam, grad, A = lin.information(j, None)
        nt = Lam.shape[0]
        K = len(slots)
        Le = np.zeros((nt + K, nt + K))
        Le[:nt, :nt] = Lam
        ge = np.r_[grad, np.zeros(K)]
        if prior is not None:
            zb, gp, Hp = prior
            T = lin._tangent(j, i)
            Tz = np.zeros((len(zi) + K, len(ti) + K))
            Tz[: len(zi), : len(ti)] = T[np.ix_(zi, ti)]
            Tz[len(zi) :, len(ti) :] = np.eye(K)
            xz = np.concatenate([x[L.step_idx(j)], x[lin.idx_ba], x[[v for _, _, v in slots]]])
            te = np.r_[ti, nt + np.arange(K)]
            Le[np.ix_(te, te)] += Tz.T @ Hp @ Tz
            ge[te] += Tz.T @ (Hp @ (xz - zb) + gp)
        slot_col = {v: nt + c for c, (_, _, v) in enumerate(slots)}
        closing = []
        for row in np.flatnonzero((inst[:, near] == j) & np.isin(vi[:, far], list(slot_col))):
            c_here = 12 * sensor_of[int(vi[row, near] % S)] + 2
            cols = (np.array([slot_col[int(vi[row, far])], c_here]) if not reverse
                    else np.array([c_here, slot_col[int(vi[row, far])]]))
            Le[np.ix_(cols, cols)] += np.outer(J[row], J[row])
            ge[cols] += J[row] * r[row]
            closing.append(slot_col[int(vi[row, far])] - nt)
        opening = []
        for row in np.flatnonzero((inst[:, far] == j) & ((inst[:, near] < 0) | (np.abs(inst[:, near] - j) > 1))):
            m = sensor_of[int(vi[row, far] % S)]
            if all(v != int(vi[row, far]) for _, _, v in opening):
                opening.append((foot_of[m], j + k0, int(vi[row, far]), 12 * m + 2))
        keep_old = [c for c in range(K) if c not in closing]
        el = np.r_[0:n0, nt + np.array(closing, dtype=np.int64)]
        rest = np.r_[n0:nt, nt + np.array(keep_old, dtype=np.int64)]
        perm = np.r_[el, rest]
        A0 = np.hstack([A[:, :n0], np.zeros((A.shape[0], len(closing)))])
        E = np.zeros((len(el), len(opening)))
        for c, o in enumerate(opening):
            E[o[3], c] = 1.0
        Lm, gm = _keep_functionals(Le[np.ix_(perm, perm)], ge[perm], A0, len(el), E)
        slots = [slots[c] for c in keep_old] + [(f, k, v) for f, k, v, _ in opening]
        z_bar = np.concatenate([x[L.step_idx(i)], x[lin.idx_ba], x[[v for _, _, v in slots]]])
        prior = _slots_prior_in_x_space(Lm, gm, z_bar, len(slots), lin, L.extra_step, S + n_ba)
    # the seam's slots as the chain under test opens them (the part this reference does not replace)
    return _open_at_seam(prior, slots, reps, receiver, reverse, S + n_ba)
