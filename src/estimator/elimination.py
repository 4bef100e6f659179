"""Eliminating instants of a solved window: the Gaussian marginal of the factors they leave.

One implementation for the filter's arrival cost and covariance recursion
(``gnssmocap.estimator.filter``) and the windowed smoother's seam priors
(``gnssmocap.estimator.windowed``). The derivation is in the filter's module docstring and
docs/filter.md; in short: the factors that touch instant j and reach no earlier instant
(forward; no later one backward) are linearised at the window's solution x in the tangent space
d = (dx_j, dx_i, dba) — i = j + 1 forward, j - 1 backward; right perturbations
q = q_bar ⊗ Exp(dtheta) for quaternions, so their unit norm needs no constraint — giving the
Gauss-Newton information Lambda = J^T J and gradient g = J^T r, subject to the linearised hard
constraints A dx_j = 0. dx_j = N xi with N a basis of the null space of A; eliminating xi
(Schur complement) leaves the marginal of (x_i, ba):

    Lambda_m = L_rr - L_r0 N (N^T L_00 N)^+ N^T L_0r,
    g_m      = g_r  - L_r0 N (N^T L_00 N)^+ N^T g_0,

returned in x-space as a prior ``(z_bar, g, H)`` with
``f(z) = 1/2 (z - z_bar)^T H (z - z_bar) + g^T (z - z_bar)`` on z = (x_i, ba) (``error_map``).

``StepLinearization`` evaluates every selected factor of every requested instant with one
batched call per stage (``AssembledNLP.linearize``) and assembles each instant's J^T J and
J^T r from it; the elimination itself is per instant. Frames and units are those of the
layout's states (p in m in L, v in m/s, q_LS unit quaternions, biases in rad/s and m/s^2).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from gnssmocap.errors import InputError
from gnssmocap.estimator.assembly import irls_weight
from gnssmocap.models.rotations import quat_normalize, quat_to_matrix


def quat_tangent(q: np.ndarray) -> np.ndarray:
    """dq/d(dtheta) (4x3) of q ⊗ Exp(dtheta) at dtheta = 0."""
    w, x, y, z = q
    return 0.5 * np.array([[-x, -y, -z], [w, -z, y], [z, w, -x], [-y, x, w]])


#: ``quat_tangent`` as a gather: entry (a, b) is _QT_SIGN[a, b] * q[_QT_IDX[a, b]] / 2
_QT_IDX = np.array([[1, 2, 3], [0, 3, 2], [3, 0, 1], [2, 1, 0]])
_QT_SIGN = 0.5 * np.array([[-1.0, -1.0, -1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, 1.0, 1.0]])


def quat_tangents(q: np.ndarray) -> np.ndarray:
    """``quat_tangent`` of each row of q (m, 4): (m, 4, 3)."""
    return np.asarray(q, float)[:, _QT_IDX] * _QT_SIGN


def null_space(A: np.ndarray, n: int) -> np.ndarray:
    """Orthonormal basis (n x n - rank) of the null space of A (the identity without rows):
    the last columns of a complete QR of A^T when A has full row rank (the joints' rows, the
    usual case), else an SVD's (``scipy.linalg.null_space``). The rank is decided as the SVD's
    (singular values above 1e-10 of the largest), from the singular values of R, which are
    A's; the two bases span the same space."""
    if A.shape[0] == 0:
        return np.eye(n)
    r = A.shape[0]
    if r < n:
        Q, R = np.linalg.qr(A.T, mode="complete")
        sv = np.linalg.svd(R[:r], compute_uv=False)
        if sv.min() > 1e-10 * sv.max():
            return Q[:, r:]
    return scipy.linalg.null_space(A, rcond=1e-10)


def null_spaces(As, n: int) -> list:
    """``null_space(A, n)`` of each matrix in ``As``: the QR factorizations (and the rank
    decisions' singular values) of those with one shape as one stacked call each (the same
    LAPACK routine per matrix: bitwise ``null_space``'s), the others one by one."""
    out: list = [None] * len(As)
    by_shape: dict = {}
    for k, A in enumerate(As):
        if A.shape[0] == 0 or A.shape[0] >= n:
            out[k] = null_space(A, n)
        else:
            by_shape.setdefault(A.shape, []).append(k)
    for (r, _), ks in by_shape.items():
        Q, R = np.linalg.qr(np.stack([As[k].T for k in ks]), mode="complete")
        sv = np.linalg.svd(R[:, :r], compute_uv=False)
        for a, k in enumerate(ks):
            out[k] = Q[a, :, r:] if sv[a].min() > 1e-10 * sv[a].max() else scipy.linalg.null_space(As[k], rcond=1e-10)
    return out


#: reciprocal condition number (LAPACK's 1-norm estimate) above which a positive definite block
#: is inverted through its Cholesky factor: its eigenvalues are then all far above the
#: pseudo-inverse's cut (1e-12 of the largest; the estimate is within a factor n of the
#: 2-norm's), so the two agree to round-off; below it the pseudo-inverse is used
CHOLESKY_RCOND = 1e-9


def _cholesky(M: np.ndarray):
    """Lower Cholesky factor of the symmetric M when it is positive definite and well
    conditioned (``CHOLESKY_RCOND``), else None."""
    C, info = scipy.linalg.lapack.dpotrf(M, lower=1, clean=1)
    if info != 0:
        return None
    rc, info = scipy.linalg.lapack.dpocon(C, np.abs(M).sum(axis=0).max(), uplo="L")
    return C if info == 0 and rc > CHOLESKY_RCOND else None


def psd_pinv(M: np.ndarray) -> np.ndarray:
    """Pseudo-inverse of a symmetric positive semi-definite M (``np.linalg.pinv(M, rcond=1e-12,
    hermitian=True)``), through its Cholesky factor when that is well conditioned (a
    twentieth of the eigendecomposition's cost at 105 x 105)."""
    C = _cholesky(M)
    if C is None:
        return np.linalg.pinv(M, rcond=1e-12, hermitian=True)
    Ci = scipy.linalg.lapack.dtrtri(C, lower=1)[0]
    return Ci.T @ Ci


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


def marginal_information(Lam: np.ndarray, A0: np.ndarray, n0: int, g: np.ndarray | None = None,
                         N: np.ndarray | None = None):
    """Marginalise the first ``n0`` variables of the Gaussian ``1/2 d^T Lam d + g^T d`` subject
    to ``A0 d_0 = 0`` (module docstring): null-space projection, then the Schur complement.
    ``N``: the null space of ``A0`` when the caller has it (``null_space(A0, n0)``); ``A0`` is
    then not used. ``A0`` without rows: the unconstrained marginal (no projection).

    Returns ``(Lam_m, g_m)``, the information and gradient (at d = 0) of the remaining
    variables; ``Lam_m`` is symmetrised and projected onto the semi-definite cone.
    """
    if N is None and A0.shape[0] == 0:  # N = I: the products by it are exact copies, skipped
        L00, L0r = Lam[:n0, :n0], Lam[:n0, n0:]
        g0 = None if g is None else g[:n0]
    else:
        N = null_space(A0, n0) if N is None else N
        L00 = N.T @ Lam[:n0, :n0] @ N
        L0r = N.T @ Lam[:n0, n0:]
        g0 = None if g is None else N.T @ g[:n0]
    Lrr = Lam[n0:, n0:]
    C = _cholesky(0.5 * (L00 + L00.T))
    if C is not None:  # L00 = C C^T: L0r^T L00^-1 L0r = X^T X with X = C^-1 L0r
        # LAPACK's triangular solve itself (``scipy.linalg.solve_triangular``'s, without its
        # argument checks: ~0.1 ms a call at these sizes)
        X = scipy.linalg.lapack.dtrtrs(C, L0r, lower=1)[0]
        Lm = Lrr - X.T @ X
        if g is not None:
            Y = scipy.linalg.lapack.dtrtrs(C, g0, lower=1)[0]
    else:
        L00_inv = np.linalg.pinv(L00, rcond=1e-12, hermitian=True)
        Lm = Lrr - L0r.T @ L00_inv @ L0r
    Lm = 0.5 * (Lm + Lm.T)
    # the projection onto the semi-definite cone changes nothing (beyond round-off) where the
    # Cholesky factorization proves Lm positive definite: only then is the eigendecomposition
    # skipped
    if scipy.linalg.lapack.dpotrf(Lm, lower=1)[1] != 0:
        w, V = np.linalg.eigh(Lm)
        Lm = (V * np.clip(w, 0.0, None)) @ V.T
    gm = None
    if g is not None:
        gm = g[n0:] - (X.T @ Y if C is not None else L0r.T @ L00_inv @ g0)
    return Lm, gm


#: the stages whose residuals are equivariant under a turn of the whole body about the vertical
#: and a horizontal shift (gravity vertical, nothing earth-fixed but the fixes and the initial
#: priors): their cost is invariant, so at any point their exact Hessian has no curvature along
#: ``gauge_directions``; their Gauss-Newton information J^T J there is |z x r|^2 (the residual r
#: turns with the body), spurious wherever r is not zero. ``observability_constraint`` removes it.
#: The hard constraints (joints) are projected as well, against the eliminated instant's
#: directions alone: at c = 0 their Jacobian has that null space already, but a window that
#: stopped at its iteration limit leaves c ~ 1e-4 m, and A U = z x c != 0 then keeps the
#: eliminated instant from following the turn, at the constraint's stiffness (measured: a
#: contacts-only walk's arrival gained 0.1-0.7 % heading information per step from it).
#: Stages not named here (the fixes, the initial position and orientation priors, the arrival)
#: keep their information along those directions.
GAUGE_INVARIANT_STAGES = frozenset({
    "dynamics", "gyro_bias_walk", "gyro_bias_prior", "velocity_prior", "acc_bias_prior", "joints", "hinge", "hip_range",
    "contacts", "stance_tilt", "stance_height", "stance_samples", "gnss_error_markov", "gnss_error_prior",
})


def _structure(problem, steps: tuple, first_window: bool, reverse: bool) -> dict:
    """What ``StepLinearization`` needs that depends on the problem and the eliminated
    instants alone, computed once per (problem, steps, first_window, reverse) and kept on the
    problem: the selected rows of each stage (a factor belongs to the instant it touches first,
    forward; last, ``reverse``; kept when it reaches at most one instant further), per stage
    the rows grouped by instant and their x-space columns among (x_j, x_i, ba), the quaternion
    blocks of those columns and the tangent columns of each stage row (``_tangent_rows``)."""
    cache = problem.__dict__.setdefault("_elimination_structure", {})
    key = (steps, first_window, reverse)
    if key in cache:
        return cache[key]
    nlp, L = problem.nlp, problem.layout
    S = L.per_step
    n_ba = 3 * len(L.sensors)
    n_cols = 2 * S + n_ba
    ba0, ba1 = L.ba_off, L.ba_off + n_ba
    n = L.n_inst
    wanted = np.zeros(n + 1, dtype=bool)
    wanted[list(steps)] = True
    select, step_of = {}, {}
    dropped = 0
    start = None  # the window's own prior at the eliminated end (arrival / departure)
    for st in nlp.stages:
        if st.name == "quat_norm":
            continue
        if st.name in ("arrival", "departure"):
            if st.name == ("departure" if reverse else "arrival"):
                start = st
            continue
        if st.kind == "constraint" and not np.all(st.lbg == st.ubg):
            continue
        if st.kind not in ("cost", "robust", "constraint"):
            raise InputError(f"the {st.name!r} term cannot be carried by a marginal prior; "
                             "set smoother_windows.above_s = 0 for the full solve")
        vi = st.var_idx
        if st.name == "stance_height" and np.any(vi >= ba1):
            # a window's pairs across its seams (``ProblemSpec.arrival_heights``): the seam
            # prior's carried heights take them (``windowed.marginalize_span``), not an instant
            vi = np.where((vi >= ba1).any(axis=1, keepdims=True), -1, vi)
        elif np.any(vi >= ba1):
            raise InputError(f"constant unknowns ({st.name!r}) cannot be carried by a marginal prior; "
                             "set smoother_windows.above_s = 0 for the full solve")
        inst = np.where((vi >= 0) & (vi < ba0), vi // S, -1)
        has = (inst >= 0).any(axis=1)
        lo = np.where(inst >= 0, inst, np.iinfo(np.int64).max).min(axis=1)
        hi = inst.max(axis=1)
        if reverse:
            stp = np.where(has, hi, -1)
        else:
            stp = np.where(has, lo, 0 if first_window else -1)
        inside = (stp >= 0) & wanted[np.clip(stp, 0, n)] & (vi >= 0).all(axis=1)
        ok = inside & (~has | (hi - lo <= 1))
        dropped += int(np.sum(inside & has & (hi - lo > 1)))
        rows = np.flatnonzero(ok)
        if len(rows):
            select[st.name] = rows
            step_of[st.name] = stp[rows]
    parts = {}
    for st in nlp.stages:
        if st.name not in select:
            continue
        vi, stp = st.var_idx[select[st.name]], step_of[st.name]
        rel = np.abs(vi // S - stp[:, None])  # 0: the instant itself, 1: its neighbour
        col = np.where(vi < ba0, rel * S + vi % S, 2 * S + (vi - ba0))
        nb = ((vi < ba0) & (rel == 1)).any(axis=1)  # touches the neighbour
        order = np.argsort(stp, kind="stable")
        bounds = np.searchsorted(stp[order], np.arange(n + 1))
        repeats = vi.shape[1] > 1 and bool(np.any(np.diff(np.sort(vi, axis=1), axis=1) == 0))
        parts[st.name] = (order, bounds, col, nb, repeats)
    qoff = np.array([L._field_off[(s, "q")] for s in L.sensors])
    qx = set(np.concatenate([qoff, qoff + S]).tolist())  # quaternion starts among the columns
    t_of = -np.ones(n_cols, dtype=np.int64)
    q_blocks = []  # (x column, tangent column) of each quaternion
    c = t = 0
    while c < n_cols:
        if c in qx:
            q_blocks.append((c, t))
            c += 4
            t += 3
        else:
            t_of[c] = t
            c += 1
            t += 1
    n_tan = t
    plain = np.flatnonzero(t_of >= 0)
    # per stage row: its tangent columns (a quaternion's 4 x-space columns become 3)
    q_first = -np.ones(n_cols, dtype=np.int64)  # x column -> its quaternion's first column
    q_t = np.zeros(n_cols, dtype=np.int64)
    for c, t in q_blocks:
        q_first[c : c + 4] = c
        q_t[c : c + 4] = t
    trows = {}
    for name, (order, bounds, col, nb, repeats) in parts.items():
        m, n_z = col.shape
        isq = q_first[col] >= 0
        starts = isq & (q_first[col] == col)
        pat, pat0 = isq[0], starts[0]
        q_a = np.flatnonzero(pat0)
        ok = bool(np.all(isq == pat) and np.all(starts == pat0)) and int(pat.sum()) == 4 * len(q_a)
        for a0 in q_a:
            ok = ok and a0 + 4 <= n_z and bool(np.all(col[:, a0 : a0 + 4] == col[:, a0 : a0 + 1] + np.arange(4)))
        if not ok:  # a stage whose quaternions are not contiguous 4-blocks: the dense form
            trows = None
            break
        plain_a = np.flatnonzero(~pat)
        P = len(plain_a)
        tcol = np.empty((m, P + 3 * len(q_a)), dtype=np.int64)
        tcol[:, :P] = t_of[col[:, plain_a]]
        for b, a0 in enumerate(q_a):
            tcol[:, P + 3 * b : P + 3 * b + 3] = q_t[col[:, a0]][:, None] + np.arange(3)
        trows[name] = (plain_a, q_a, tcol, tcol[:, :, None] * n_tan + tcol[:, None, :])
    out = {"select": select, "dropped": dropped, "start": start, "parts": parts, "q_blocks": q_blocks, "n_tan": n_tan,
           "plain": plain, "plain_t": t_of[plain], "trows": trows}
    cache[key] = out
    return out


class StepLinearization:
    """The factors of some instants of a window solved at ``x``, linearised once.

    ``steps``: the instants j to eliminate (or to take the covariance at). A factor belongs to
    the instant it touches first (forward: its lowest instant; ``reverse``: its highest) and
    is kept when it reaches at most one instant further (the neighbour i); the x-space columns
    of instant j are (x_j, x_i, ba). ``first_window``: the window starts the recording, so the
    factors on the constants alone (the accelerometer-bias prior) belong to instant 0
    (forward only). Quaternion norms are left out (tangent parameterisation), and so are
    inequality constraints (inactive in the normal range). ``dropped`` counts the factors of
    the instants left out because they reach over more than one step (the stance-height
    pairs). ``heading_transport``: a prior given to ``information`` enters with its heading
    direction carried onto the current estimate's (``transport_heading``; the filter's module
    docstring, "Heading"), so that a prior linearised at another estimate adds no information on
    the heading that nothing but the fixes and the initial priors observes.
    ``observability_constraint``: the Jacobians of the gauge-invariant cost stages
    (``GAUGE_INVARIANT_STAGES``) and of the hard constraints are projected so that they vanish
    along ``gauge_directions`` of both instants (the constraints: of instant j), J <- J (I - U (U^T U)^-1 U^T), the smallest
    change (Frobenius) that gives them the null space their cost has (the
    observability-constrained EKF's modification: Huang, Mourikis & Roumeliotis 2010; Hesch et
    al. 2014). ``jacobian_at`` (x-space, like x): the point of the Jacobians and tangent maps,
    the residuals staying at x (first-estimate Jacobians, the filter's
    ``filter_first_estimates``).
    """

    def __init__(self, problem, x: np.ndarray, p: np.ndarray, steps, first_window: bool = False, reverse: bool = False,
                 heading_transport: bool = False, observability_constraint: bool = False, jacobian_at=None):
        nlp, L = problem.nlp, problem.layout
        self.layout, self.x, self.p, self.reverse = L, x, p, reverse
        # first-estimate Jacobians: the Jacobians (and the tangent maps) at ``jacobian_at``,
        # the residuals at x
        self.xj = x if jacobian_at is None else np.asarray(jacobian_at, float)
        self.heading_transport = heading_transport
        self.observability_constraint = observability_constraint
        self.ns = len(L.sensors)
        self.step = S = L.per_step
        self.idx_ba = np.concatenate([L.idx(s, "ba") for s in L.sensors])
        self.n_cols = 2 * S + len(self.idx_ba)
        self.n0 = 12 * self.ns + L.extra_step  # tangent dimension of one instant
        steps = np.unique(np.asarray(list(steps), dtype=np.int64))
        sc = _structure(problem, tuple(steps.tolist()), bool(first_window), bool(reverse))
        select = sc["select"]
        self.dropped, self.start = sc["dropped"], sc["start"]
        self._q_blocks, self.n_tan, self._plain, self._plain_t = sc["q_blocks"], sc["n_tan"], sc["plain"], sc["plain_t"]
        # one batched evaluation per stage; per stage the rows grouped by instant, their
        # x-space columns among (x_j, x_i, ba)
        self._parts = []
        self._vi = []  # each part's x-space variable indices
        self._names = []
        self._trows = None  # ``_tangent_rows``, built on first use
        self._trow_static = sc["trows"]
        lins = list(nlp.linearize(self.xj, p, select))
        if jacobian_at is not None:  # the residuals at x
            lins = [(st, vi, val, jac) for (st, vi, _, jac), (_, _, val, _) in zip(lins, nlp.linearize(x, p, select))]
        for st, vi, val, jac in lins:
            if st.kind == "robust":  # Gauss-Newton of 1/2 rho(|r|^2): the IRLS weight rho'(s)
                sw = np.sqrt(irls_weight(st, val, p[st.par_idx[select[st.name], -1]]))
                val, jac = val * sw[:, None], jac * sw[:, None, None]
            order, bounds, col, nb, repeats = sc["parts"][st.name]
            inv = observability_constraint and st.name in GAUGE_INVARIANT_STAGES
            self._parts.append((st.kind, order, bounds, col, val, jac, nb, repeats, inv))
            self._vi.append(vi)
            self._names.append(st.name)

    def own_prior(self):
        """The window's own prior at its eliminated end, ``(z_bar, g, H)`` over (x, ba), or None."""
        st = self.start
        if st is None:
            return None
        n_a = st.var_idx.shape[1]
        th = self.p[st.par_idx[0]]
        return th[:n_a], th[n_a : 2 * n_a], th[2 * n_a :].reshape(n_a, n_a).T

    def _tangent(self, j: int, i: int) -> np.ndarray:
        """T (n_cols x n_tan): tangent perturbations onto the columns (x_j, x_i, ba)."""
        T = np.zeros((self.n_cols, self.n_tan))
        T[self._plain, self._plain_t] = 1.0
        S = self.step
        qb = np.asarray(self._q_blocks, dtype=np.int64).reshape(-1, 2)
        k = np.where(qb[:, 0] < S, j, i)
        ok = (k >= 0) & (k < self.layout.n_inst)
        c, t, xc = qb[ok, 0], qb[ok, 1], k[ok] * S + qb[ok, 0] % S
        Q = quat_tangents(self.xj[xc[:, None] + np.arange(4)])
        T[c[:, None, None] + np.arange(4)[None, :, None], t[:, None, None] + np.arange(3)[None, None, :]] = Q
        return T

    def informations(self, js) -> list:
        """``information(j)`` (no prior, with the neighbour) of each instant in ``js``, formed
        together: one scatter (``np.bincount``) per stage for all of them instead of one per
        instant and stage. Every entry sums the same contributions in the same order as
        ``information``'s, so the result is bitwise the same; the per-instant form where
        that one is not the scatter (the dense form, the observability constraint)."""
        js = [int(j) for j in js]
        rows = self._tangent_rows()
        if rows is None or self.observability_constraint or not js:
            return [self.information(j) for j in js]
        nt, c = self.n_tan, len(js)
        idx, wts, g_idx, g_w, cons = [], [], [], [], []
        for kind, order, bounds, nb, inv, tcol, jac_t, val, G, fi, gr in rows:
            per = [order[bounds[j] : bounds[j + 1]] for j in js]
            counts = np.array([len(r) for r in per])
            if not counts.sum():
                continue
            r = np.concatenate(per)
            loc = np.repeat(np.arange(c), counts)  # each row's place in js
            if kind == "constraint":
                cons.append((r, loc, counts, tcol, jac_t))
                continue
            idx.append((fi[r] + (loc * nt * nt)[:, None, None]).ravel()), wts.append(G[r].ravel())
            g_idx.append((tcol[r] + (loc * nt)[:, None]).ravel()), g_w.append(gr[r].ravel())

        def gather(ii, ww, n):
            if not ii:
                return np.zeros(n)
            return np.bincount(np.concatenate(ii), np.concatenate(ww), minlength=n)

        Lam = gather(idx, wts, c * nt * nt).reshape(c, nt, nt)
        grad = gather(g_idx, g_w, c * nt).reshape(c, nt)
        A_parts = []
        for r, loc, counts, tcol, jac_t in cons:
            n_out, n_zt = jac_t.shape[1:]
            if np.all(counts == counts[0]):
                m = int(counts[0])
                A = np.zeros((c, m * n_out, nt))
                rr = np.broadcast_to(np.tile(np.arange(m * n_out).reshape(m, n_out, 1), (c, 1, 1)), (c * m, n_out, n_zt))
                cc = np.broadcast_to(tcol[r][:, None, :], (c * m, n_out, n_zt))
                ll = np.broadcast_to(loc[:, None, None], (c * m, n_out, n_zt))
                np.add.at(A, (ll, rr, cc), jac_t[r])
                A_parts.append(list(A))
            else:  # instants with different numbers of rows: one by one
                out, a = [], 0
                for m in counts:
                    rj = r[a : a + m]
                    a += m
                    A = np.zeros((m * n_out, nt))
                    rr = np.broadcast_to(np.arange(m * n_out).reshape(m, n_out, 1), (m, n_out, n_zt))
                    np.add.at(A, (rr, np.broadcast_to(tcol[rj][:, None, :], (m, n_out, n_zt))), jac_t[rj])
                    out.append(A)
                A_parts.append(out)
        As = [np.vstack([parts[k] for parts in A_parts]) if A_parts else np.zeros((0, nt)) for k in range(c)]
        return [(Lam[k], grad[k], As[k]) for k in range(c)]

    def information(self, j: int, prior=None, neighbour: bool = True):
        """``(Lam, g, A)`` of instant j's factors (plus ``prior``, ``(z_bar, g, H)`` in x-space
        over (x_j, ba)) in the tangent space of (x_j, x_i, ba), or of (x_j, ba) without
        ``neighbour`` (then the factors reaching x_i are left out too).

        Assembled from each stage row's own small Gram matrix in the tangent space
        (``_tangent_rows``: J_t^T J_t over the row's few columns), scattered into Lam; the
        direct form (``information_dense``) multiplies dense blocks over all columns and maps
        the sum to the tangent space after, ~10x the arithmetic for the same Lam."""
        rows = self._tangent_rows()
        if rows is None:  # a stage whose quaternions are not contiguous 4-blocks
            return self.information_dense(j, prior, neighbour)
        nt = self.n_tan
        oc = self.observability_constraint
        idx, wts, idx_i, wts_i, g_idx, g_w, g_idx_i, g_w_i, A_rows = [], [], [], [], [], [], [], [], []
        for kind, order, bounds, nb, inv, tcol, jac_t, val, G, fi, gr in rows:
            r = order[bounds[j] : bounds[j + 1]]
            if not neighbour:
                r = r[~nb[r]]
            if not len(r):
                continue
            if kind == "constraint":
                m, n_out, n_zt = jac_t[r].shape
                A = np.zeros((m * n_out, nt))
                rr = np.broadcast_to(np.arange(m * n_out).reshape(m, n_out, 1), (m, n_out, n_zt))
                cc = np.broadcast_to(tcol[r][:, None, :], (m, n_out, n_zt))
                np.add.at(A, (rr, cc), jac_t[r])
                A_rows.append(A)
            elif oc and inv:
                idx_i.append(fi[r].ravel()), wts_i.append(G[r].ravel())
                g_idx_i.append(tcol[r].ravel()), g_w_i.append(gr[r].ravel())
            else:
                idx.append(fi[r].ravel()), wts.append(G[r].ravel())
                g_idx.append(tcol[r].ravel()), g_w.append(gr[r].ravel())

        def gather(ii, ww, n):
            if not ii:
                return np.zeros(n)
            return np.bincount(np.concatenate(ii), np.concatenate(ww), minlength=n)

        Lam = gather(idx, wts, nt * nt).reshape(nt, nt)
        grad = gather(g_idx, g_w, nt)
        A = np.vstack(A_rows) if A_rows else np.zeros((0, nt))
        zi = np.r_[0 : self.step, 2 * self.step : self.n_cols]  # (x_j, ba) among the x-space columns
        ti = np.r_[0 : self.n0, 2 * self.n0 : nt]  # (x_j, ba) among the tangent columns
        transport = prior is not None and self.heading_transport
        i = j - 1 if self.reverse else j + 1
        T = self._tangent(j, i) if prior is not None else None
        if prior is not None and not transport:
            zb, ga, Ha = prior
            xz = np.concatenate([self.x[self.layout.step_idx(j)], self.x[self.idx_ba]])
            Tz = T[np.ix_(zi, ti)]
            Lam[np.ix_(ti, ti)] += Tz.T @ Ha @ Tz
            grad[ti] += Tz.T @ (Ha @ (xz - zb) + ga)
        if oc:
            M = gather(idx_i, wts_i, nt * nt).reshape(nt, nt)
            g_inv = gather(g_idx_i, g_w_i, nt)
        if not neighbour:
            Lam, grad, A = Lam[np.ix_(ti, ti)], grad[ti], A[:, ti]
            if oc:
                M, g_inv = M[np.ix_(ti, ti)], g_inv[ti]
        if oc:
            # Pi^T (Lam + M) Pi with Pi = I - U W on the gauge-invariant part M alone, as
            # rank-3 updates (``information_dense``)
            U, W = self._gauge_basis(j, i if neighbour else None, Lam.shape[0])
            MU = M @ U
            C = MU @ W
            Lam = Lam + M - C - C.T + W.T @ (U.T @ MU) @ W
            grad = grad + g_inv - W.T @ (U.T @ g_inv)
            if len(A):
                Uj, Wj = self._gauge_basis(j, None, Lam.shape[0])
                A = A - (A @ Uj) @ Wj
        if transport:
            Ta = T[zi] if neighbour else T[np.ix_(zi, ti)]
            dL, dg = self._transported_prior(j, prior, Ta)
            Lam, grad = Lam + dL, grad + dg
        return Lam, grad, A

    def _tangent_rows(self):
        """Per stage, its selected rows in the tangent space of (x_j, x_i, ba), computed once:
        ``(kind, order, bounds, nb, inv, tcol, J_t, r, G, flat, g)`` with ``tcol`` (m, n_zt)
        each row's tangent columns (``_structure``), J_t (m, n_out, n_zt) its Jacobian there
        (a quaternion's 4 x-space columns through ``quat_tangent`` at the Jacobians' point),
        the residuals r, G = J_t^T J_t (m, n_zt, n_zt) and its flat positions ``flat`` in the
        n_tan x n_tan matrix, and g = J_t^T r; None when a stage's quaternions are not
        contiguous 4-blocks."""
        if self._trows is not None or self._trow_static is None:
            return self._trows
        out = []
        for (kind, order, bounds, col, val, jac, nb, repeats, inv), vi, st_name in zip(self._parts, self._vi, self._names):
            plain_a, q_a, tcol, flat = self._trow_static[st_name]
            m, n_out, _ = jac.shape
            P = len(plain_a)
            J_t = np.empty((m, n_out, tcol.shape[1]))
            J_t[:, :, :P] = jac[:, :, plain_a]
            for b, a0 in enumerate(q_a):
                J_t[:, :, P + 3 * b : P + 3 * b + 3] = jac[:, :, a0 : a0 + 4] @ quat_tangents(self.xj[vi[:, a0 : a0 + 4]])
            Jt_T = J_t.transpose(0, 2, 1)
            out.append((kind, order, bounds, nb, inv, tcol, J_t, val, Jt_T @ J_t, flat, (Jt_T @ val[:, :, None])[:, :, 0]))
        self._trows = out
        return out

    def information_dense(self, j: int, prior=None, neighbour: bool = True):
        """``information`` in its direct form: every stage's rows as dense x-space blocks,
        J^T J over all of (x_j, x_i, ba), then the tangent map T^T (J^T J) T. Kept as the
        reference of ``information`` (equal to round-off, tests/test_filter.py) and for the
        filter benchmark's before / after."""
        S, x = self.step, self.x
        JtJ = np.zeros((self.n_cols, self.n_cols))
        Jtr = np.zeros(self.n_cols)
        A_rows = []
        oc = self.observability_constraint
        JtJ_inv = np.zeros((self.n_cols, self.n_cols)) if oc else JtJ  # the gauge-invariant stages'
        Jtr_inv = np.zeros(self.n_cols) if oc else Jtr
        for kind, order, bounds, col, val, jac, nb, repeats, inv in self._parts:
            r = order[bounds[j] : bounds[j + 1]]
            if not neighbour:
                r = r[~nb[r]]
            if not len(r):
                continue
            m, n_out, _ = jac[r].shape
            B = np.zeros((m, n_out, self.n_cols))
            at = (np.arange(m)[:, None, None], np.arange(n_out)[None, :, None], col[r][:, None, :])
            if repeats:  # a variable listed twice by the stage: its columns accumulate
                np.add.at(B, at, jac[r])
            else:
                B[at] = jac[r]
            B = B.reshape(m * n_out, self.n_cols)
            if kind == "constraint":
                A_rows.append(B)
            elif inv:
                JtJ_inv += B.T @ B
                Jtr_inv += B.T @ val[r].ravel()
            else:
                JtJ += B.T @ B
                Jtr += B.T @ val[r].ravel()
        zi = np.r_[0:S, 2 * S : self.n_cols]  # (x_j, ba) among the columns
        transport = prior is not None and self.heading_transport
        if prior is not None and not transport:
            zb, ga, Ha = prior
            xz = np.concatenate([x[self.layout.step_idx(j)], x[self.idx_ba]])
            JtJ[np.ix_(zi, zi)] += Ha
            Jtr[zi] += Ha @ (xz - zb) + ga
        i = j - 1 if self.reverse else j + 1
        T = self._tangent(j, i)
        A = np.vstack(A_rows) if A_rows else np.zeros((0, self.n_cols))
        if not neighbour:
            ti = np.r_[0 : self.n0, self.n0 + self.n0 : self.n_tan]
            T = T[np.ix_(zi, ti)]
            JtJ, Jtr, A = JtJ[np.ix_(zi, zi)], Jtr[zi], A[:, zi]
            if oc:
                JtJ_inv, Jtr_inv = JtJ_inv[np.ix_(zi, zi)], Jtr_inv[zi]
        A = A @ T
        if oc:
            # Pi^T M Pi with Pi = I - U W, W = (U^T U)^-1 U^T, M = T^T JtJ_inv T, as rank-3
            # updates of the one product T^T (JtJ + JtJ_inv) T
            U, W = self._gauge_basis(j, i if neighbour else None, T.shape[1])
            Lam, grad = T.T @ (JtJ + JtJ_inv) @ T, T.T @ (Jtr + Jtr_inv)
            MU = T.T @ (JtJ_inv @ (T @ U))
            C = MU @ W
            Lam = Lam - C - C.T + W.T @ (U.T @ MU) @ W
            grad = grad - W.T @ (U.T @ (T.T @ Jtr_inv))
            if len(A):  # the hard constraints (on x_j alone): against instant j's directions
                Uj, Wj = self._gauge_basis(j, None, T.shape[1])
                A = A - (A @ Uj) @ Wj
        else:
            Lam, grad = T.T @ JtJ @ T, T.T @ Jtr
        if transport:
            Ta = T[zi] if neighbour else T
            dL, dg = self._transported_prior(j, prior, Ta)
            Lam, grad = Lam + dL, grad + dg
        return Lam, grad, A

    def _gauge_basis(self, j: int, i, n: int):
        """``(U, W)``: U (n x 3) the ``gauge_directions`` of instant j (and i) at the Jacobians'
        point in the tangent space of (x_j[, x_i], ba), W = (U^T U)^-1 U^T, so that
        I - U W projects them out (about the origin of L: the span of the three does not depend
        on the turn's centre)."""
        L, x = self.layout, self.xj
        U = np.zeros((n, 3))
        U[: self.n0] = gauge_directions(L, x[L.step_idx(j)], np.zeros(3))
        if i is not None:
            U[self.n0 : 2 * self.n0] = gauge_directions(L, x[L.step_idx(i)], np.zeros(3))
        return U, np.linalg.solve(U.T @ U, U.T)

    def _transported_prior(self, j: int, prior, Ta: np.ndarray):
        """The prior ``(z_bar, g, H)`` (x-space over (x_j, ba)) in the tangent coordinates of
        ``Ta`` (its rows: the prior's x-space columns), with its heading direction carried onto
        the current estimate's. H = P^T Lambda P and its gradient P^T (Lambda e0 + g_e), with
        P = error_map(z_bar): in the prior's error coordinates its heading direction is
        u(z_bar); the map B = P Ta from the current tangent coordinates gets the rank-one
        correction taking u(x_j) onto it. The turn is about the vertical through the origin of
        L for every step (per-instant centres differ by the step's displacement, which the
        position information prices, and brought the spurious information back)."""
        zb, ga, Ha = prior
        L, x = self.layout, self.x
        xz = np.concatenate([x[L.step_idx(j)], x[self.idx_ba]])
        P = error_map(zb, self.ns, L.extra_step)
        Pp = np.linalg.pinv(P)
        Lam_e = Pp.T @ Ha @ Pp
        g_e = Pp.T @ (Ha @ (xz - zb) + ga)
        centre = np.zeros(3)
        u_now = np.zeros(Ta.shape[1])
        u_now[: self.n0] = heading_direction(L, xz, centre)
        u_prior = np.zeros(P.shape[0])
        u_prior[: self.n0] = heading_direction(L, zb, centre)
        B = transport_heading(P @ Ta, u_prior, u_now)
        return B.T @ Lam_e @ B, B.T @ g_e

    def eliminate(self, j: int, prior=None):
        """The prior ``(z_bar, g, H)`` on (x_i, ba) after eliminating instant j (module
        docstring), from its factors and ``prior`` (x-space, over (x_j, ba))."""
        Lam, grad, A = self.information(j, prior)
        Lm, gm = marginal_information(Lam, A[:, : self.n0], self.n0, g=grad)
        i = j - 1 if self.reverse else j + 1
        z_bar = np.concatenate([self.x[self.layout.step_idx(i)], self.x[self.idx_ba]])
        Pm = error_map(z_bar, self.ns, self.layout.extra_step)
        return z_bar, Pm.T @ gm, Pm.T @ Lm @ Pm

    def covariance(self, j: int, prior=None) -> np.ndarray:
        """Covariance (tangent space: per sensor dp, dv, dtheta, dbw; the per-instant extras;
        then dba) of instant j from ``prior`` on (x_j, ba) and the factors of j alone, with its
        hard constraints."""
        Lam, _, A = self.information(j, prior, neighbour=False)
        N = null_space(A, Lam.shape[0])
        M = N.T @ Lam @ N
        return N @ psd_pinv(0.5 * (M + M.T)) @ N.T


def heading_direction(layout, z: np.ndarray, centre: np.ndarray | None = None) -> np.ndarray:
    """The global-heading direction u at the instant state z = [per sensor p, v, q, bw, then
    the per-instant extras] (further entries, e.g. the biases, ignored) in its tangent space
    (per sensor dp, dv, dtheta, dbw, then the extras): the first-order change of z when the
    whole body is turned by one radian about the vertical of L through ``centre`` (m, L;
    default the first sensor's position p_0), ``dp_i = z_L x (p_i - centre)``,
    ``dv_i = z_L x v_i``, ``dtheta_i = R_i^T z_L`` (right perturbations), biases and extras (the
    GNSS error lives in L, not on the body) unchanged.

    Every term but the GNSS fixes, the magnetometer and the initial orientation and position
    priors is invariant under that turn (gravity is vertical), so without those the heading is
    unobservable and no linearisation of the other terms may carry information along u."""
    ns = len(layout.sensors)
    u = np.zeros(12 * ns + layout.extra_step)
    c = z[0:3] if centre is None else np.asarray(centre, float)
    S = np.asarray(z[: 13 * ns], float).reshape(ns, 13)
    q = S[:, 6:10] / np.linalg.norm(S[:, 6:10], axis=1, keepdims=True)
    w, x, y, zq = q.T
    U = u[: 12 * ns].reshape(ns, 12)  # a view: per sensor dp, dv, dtheta, dbw
    d = S[:, 0:3] - c
    U[:, 0], U[:, 1] = -d[:, 1], d[:, 0]  # z_L x (p - centre)
    U[:, 3], U[:, 4] = -S[:, 4], S[:, 3]  # z_L x v
    # R^T z_L: the third row of R(q)
    U[:, 6], U[:, 7], U[:, 8] = 2 * (x * zq - w * y), 2 * (y * zq + w * x), 1 - 2 * (x * x + y * y)
    return u


def gauge_directions(layout, z: np.ndarray, centre: np.ndarray | None = None) -> np.ndarray:
    """The directions (tangent space of the instant state z, as ``heading_direction``; n x 3)
    that nothing but the GNSS fixes and the initial priors observe: the turn of the whole body
    about the vertical through ``centre`` (rad; ``heading_direction``), and the shift of every
    sensor's position by 1 m east and north (velocities, orientations, biases and the GNSS
    error unchanged)."""
    U = np.zeros((12 * len(layout.sensors) + layout.extra_step, 3))
    U[:, 0] = heading_direction(layout, z, centre)
    for i in range(len(layout.sensors)):
        U[12 * i, 1] = U[12 * i + 1, 2] = 1.0
    return U


def gauge_information(layout, prior, centre: np.ndarray | None = None) -> np.ndarray:
    """3x3 information of a prior ``(z_bar, g, H)`` (x-space over (x_i, ba), as ``eliminate``
    returns it) along ``gauge_directions`` at its own point z_bar, about ``centre``: rows and
    columns (heading, in 1/rad^2; east, north, in 1/m^2). Without fixes no factor observes these
    directions, so along a filter's arrival chain it must stay at what the initial priors gave
    (the first arrival's); more is spurious information from the linearisation."""
    zb, _, H = prior
    ns = len(layout.sensors)
    U = gauge_directions(layout, zb, np.zeros(3) if centre is None else centre)  # tangent of the instant
    # the directions in x-space at z_bar, T U with T the tangent map (quaternions: right
    # perturbations; p, v, bw, the extras identities; the biases carry none)
    TU = np.zeros((len(zb), 3))
    Us = U[: 12 * ns].reshape(ns, 12, 3)
    TUs = TU[: 13 * ns].reshape(ns, 13, 3)  # a view
    TUs[:, 0:6] = Us[:, 0:6]
    TUs[:, 6:10] = quat_tangents(quat_normalize(np.asarray(zb[: 13 * ns], float).reshape(ns, 13)[:, 6:10])) @ Us[:, 6:9]
    TUs[:, 10:13] = Us[:, 9:12]
    TU[13 * ns : 13 * ns + layout.extra_step] = U[12 * ns :]
    G = TU.T @ H @ TU
    return 0.5 * (G + G.T)


def transport_heading(B: np.ndarray, u_prior: np.ndarray, u_now: np.ndarray) -> np.ndarray:
    """Map B (error coordinates of a prior linearised at z_bar <- tangent coordinates at the
    current state) corrected by the rank-one term that takes the heading direction at the
    current state, ``u_now``, onto the prior's own, ``u_prior``: ``B' u_now = u_prior``, B
    unchanged on the directions orthogonal to ``u_now``."""
    nn = float(u_now @ u_now)
    if nn <= 0.0:
        return B
    return B + np.outer(u_prior - B @ u_now, u_now) / nn
