"""The windowed smoother: a long recording solved in overlapping windows, one after another.

Why: the full-horizon smoother's peak memory grows ~6.7 MB per second of recording (MUMPS'
factor and CasADi's Jacobian/Hessian storage, docs/solver.md), so an hour needs more than the
machine has. Windows bound it by the window's length instead.

Windows (instants, ``smoother_windows`` in the configuration): window w covers [s_w, e_w) with
e_w - s_w = length; the next one starts at its seam s_{w+1} = e_w - overlap. Each window is
the smoother's problem over its instants (``estimate.run_smoother`` on the window's slice of
the preprocessing, with its robust passes), except that its first instant carries a marginal
(Gaussian) prior instead of the initialisation priors: the factors of every instant before the
seam, eliminated at the previous window's solution (the filter's arrival-cost machinery,
``elimination.StepLinearization``: the constraint null space, then the Schur complement), so
that the next window sees the past as the full solve would, to first order. The constant
accelerometer biases are part of that prior and so carried from window to window.

Output: instants [s_w, s_{w+1}) come from window w (each with at least ``overlap`` of future
data after it), the last window's to the end; the biases from the last window (which has
seen all the data through its prior). Same Estimate, same result file.

A later sweep's solve of a window resumes from that window's previous solve
(``smoother_windows.resume``): its solution as the start, its passes' decisions (robust losses,
stance-height Hessian, rejected GNSS epochs) kept, so it is one pass (``run_smoother(resume=)``).
It is solved only when its seam priors moved since its last solve by more than
``smoother_windows.resolve_tol`` (``prior_step``: the priors' gradient change at its solution in
their information metric), and the sweeps end when a sweep solved none (``sweeps`` the most).

The seam's stance heights (``smoother_windows.seam_heights = "carried"``): the stance-height
prior's pairs (a foot's sensor height at one stance against its previous stance's) reach over
more than one step, so a prior on one instant cannot hold them; they are what keeps the feet's
(and so the body's) height level from stance to stance over the recording, and without them
each window takes its level from its own GNSS heights (sigma 3 m, time-correlated): on a
240 s walk the windows were ~0.5 m off the full solve vertically, a level per window
(docs/solver.md, "Hour-long sessions"). So the pairs of every window are the whole
recording's (``_stance_reps``: the full solve's stances), and the elimination chain carries,
per foot, the height of the last stance it has passed as a further variable of the prior (a
"slot", after the biases): a stance whose pair reaches beyond the next instant opens one (the
foot sensor's height kept out of that instant's elimination, ``_keep_functionals``), the pair
is added where its other stance is eliminated, and the slot with it. The slots open at the
seam are the pairs across it: the receiving window has their far heights as constant unknowns
(``arrival_height`` / ``departure_height``, ``spec.ProblemSpec.arrival_heights``), the
prior's tail, and the pairs as its own factors. The seam jumps (``seam_jumps``: the largest
sensor position step between two windows' solutions at an output seam) are in the statistics
and checked (``consistency``). ``"dropped"`` is the form before (those pairs left out).
Constant unknowns other than the biases and those heights (body calibration) are refused:
their factors touch every instant and the seam prior does not carry them.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import time

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.estimator import interrupt
from gnssmocap.estimator.estimate import Estimate, make_estimate, run_smoother

from gnssmocap.estimator.assembly import irls_weight
from gnssmocap.estimator.problem import window_assembly
from gnssmocap.estimator.elimination import (StepLinearization, error_map, marginal_information, null_space,
                                              null_spaces, psd_pinv, quat_tangents)
from gnssmocap.estimator.solve import SolveStats


#: a later sweep skips a window only when it can hand on the priors of the window's latest
#: solve, in the sweep's direction (formed after every solve) and against it (formed only for
#: that: a seam prior costs ~4-6 s at 120 s windows). A middle sweep's solve forms the second
#: one when it moved the window by at most this (largest sensor position change, m): a solve
#: that moved its window more moves its neighbours' priors too, so they, and then this window,
#: are solved again in the next sweep anyway (measured: docs/solver.md, "Sweeps that stop where
#: they converged"); a window whose second prior is missing is solved again, never skipped
EAGER_PRIOR_MOVE_M = 0.01


#: instants of a seam prior's chain whose factors and null spaces are formed together
#: (``StepLinearization.informations``, ``elimination.null_spaces``): ~30 MB at 7 sensors
SEAM_CHUNK = 100


def use_windows(cfg, n_inst: int, T_s: float) -> bool:
    """Whether a smoother over ``n_inst`` instants of ``T_s`` is solved in windows."""
    w = cfg.smoother_windows
    return w.above_s > 0 and (n_inst - 1) * T_s > w.above_s


def window_bounds(n_inst: int, length: int, overlap: int) -> list[tuple[int, int]]:
    """[(s_w, e_w)] instants of the windows: e_w - s_w = length (the last may be shorter, and
    is merged into the one before when it would be shorter than the overlap), s_{w+1} = e_w - overlap."""
    if not 0 < overlap < length:
        raise ValueError(f"overlap {overlap} must be within (0, {length})")
    out = []
    s = 0
    while True:
        e = min(s + length, n_inst)
        if n_inst - e < max(overlap, 2) and e < n_inst:  # a sliver at the end: extend this window
            e = n_inst
        out.append((s, e))
        if e >= n_inst:
            return out
        s = e - overlap


def slice_preprocessed(pre, a: int, b: int, q0: dict | None = None):
    """The preprocessing restricted to instants [a, b), re-indexed from 0 (a window's own
    'session'). ``q0``: {sensor: q_LS at a}, the initial orientations of the window's guess."""
    K1 = len(pre.t_s)
    out = copy.copy(pre)
    out.t_s = pre.t_s[a:b]
    incs = {}
    for s, inc in pre.increments.items():
        kw = {}
        for f in dataclasses.fields(inc):
            v = getattr(inc, f.name)
            if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == K1:
                v = v[a:b]
            elif isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == K1 - 1:
                v = v[a : b - 1]
            kw[f.name] = v
        incs[s] = type(inc)(**kw)
    out.increments = incs
    out.stance = {s: v[a:b] for s, v in pre.stance.items()}
    if pre.mag_S is not None:
        out.mag_S = {s: v[a:b] for s, v in pre.mag_S.items()}
    if pre.gnss is not None:
        g = pre.gnss
        m = (g.k >= a) & (g.k < b)
        kw = {}
        for f in dataclasses.fields(g):
            v = getattr(g, f.name)
            if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == len(g.k):
                v = v[m]
            kw[f.name] = v
        kw["k"] = g.k[m] - a
        out.gnss = type(g)(**kw)
    if q0 is not None:
        out.q_LS0 = {s: np.asarray(q0[s], float) for s in pre.q_LS0}
    out.log = []
    return out


def _pair_factors(problem, x: np.ndarray, p: np.ndarray):
    """The stance-height pairs of a window's problem linearised at ``x``: ``(vi, r, J)`` with
    vi (m, 2) the x indices of each pair's (earlier, later) height, r (m,) the whitened
    residual and J (m, 2) its derivatives, both times the square root of the robust loss's
    IRLS weight (the Gauss-Newton form of every marginalisation, ``StepLinearization``)."""
    st = next((s for s in problem.nlp.stages if s.name == "stance_height"), None)
    if st is None or st.var_idx.shape[1] != 2:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0), np.zeros((0, 2))
    rows = np.arange(st.var_idx.shape[0])
    (_, vi, val, jac), = problem.nlp.linearize(x, p, {"stance_height": rows})
    if st.kind == "robust":
        sw = np.sqrt(irls_weight(st, val, p[st.par_idx[rows, -1]]))
        val, jac = val * sw[:, None], jac * sw[:, None, None]
    return vi, val[:, 0], jac[:, 0, :]


def _keep_functionals(Lam, g, A0, n0, E, N=None):
    """Marginalise the first ``n0`` variables of ``1/2 d^T Lam d + g^T d`` subject to
    ``A0 d_0 = 0`` except the linear functionals ``k = E^T d_0`` (E: n0 x m), which are kept:
    d_0 = N zeta over the constraints' null space N, zeta = U (U^T U)^-1 k + N_2 eta with
    U = N^T E and N_2 the null space of U^T, then eta eliminated (Schur complement).
    Returns the information and gradient over (the remaining variables, k).

    The change of variables d = M (eta, rest, k) touches d_0 only (M = [[Be, 0, Bk], [0, I, 0]]),
    so its products are formed by blocks, never with M's identity part (the dense form
    ``M^T Lam M`` cost ~3x the arithmetic at the seam priors' ~200 columns; the same matrix
    to round-off, tests/test_windowed.py). ``N``: the null space of ``A0`` when the caller
    has it."""
    N = null_space(A0, n0) if N is None else N
    if E.shape[1] == 0:  # the constrained marginal itself
        return marginal_information(Lam, A0, n0, g=g, N=N)
    U = N.T @ E
    Bk = N @ U @ np.linalg.inv(U.T @ U)
    N2 = null_space(U.T, U.shape[0])
    B = np.hstack([N @ N2, Bk])  # d_0 = B (eta, k)
    ne, nk, nr = N2.shape[1], E.shape[1], Lam.shape[0] - n0
    LB = Lam[:n0, :n0] @ B
    BLB = B.T @ LB
    BLr = B.T @ Lam[:n0, n0:]
    Mt = np.empty((ne + nr + nk, ne + nr + nk))
    e, r, k = np.s_[:ne], np.s_[ne : ne + nr], np.s_[ne + nr :]
    Mt[e, e], Mt[e, k], Mt[k, e], Mt[k, k] = BLB[:ne, :ne], BLB[:ne, ne:], BLB[ne:, :ne], BLB[ne:, ne:]
    Mt[e, r], Mt[k, r] = BLr[:ne], BLr[ne:]
    Mt[r, e], Mt[r, k] = BLr[:ne].T, BLr[ne:].T
    Mt[r, r] = Lam[n0:, n0:]
    gb = B.T @ g[:n0]
    gt = np.concatenate([gb[:ne], g[n0:], gb[ne:]])
    return marginal_information(Mt, np.zeros((0, ne)), ne, g=gt)


def _quaternion_blocks(x, q_idx: np.ndarray, xj=None) -> np.ndarray:
    """(n, 3, 3): per quaternion (x indices ``q_idx``, n x 4), the error map's block at
    z_bar = x times the tangent map's at the Jacobians' point ``xj`` (``x`` unless first
    estimates): 2 vec(q_bar^* (x) .) after q (x) Exp(.), i.e. |q|^2 I_3 when the two are one
    quaternion (``elimination.error_map``, ``elimination.quat_tangents``)."""
    w, a, b, c = x[q_idx].T
    P = 2.0 * np.stack([np.stack([-a, w, c, -b], 1), np.stack([-b, -c, w, a], 1), np.stack([-c, b, -a, w], 1)], 1)
    return P @ quat_tangents((x if xj is None else xj)[q_idx])


def _congruence_blocks(Lm: np.ndarray, gm: np.ndarray, q_cols: np.ndarray, Mq: np.ndarray):
    """``M^T Lm M`` and ``M^T gm`` for M the identity except the 3 x 3 blocks ``Mq`` (nb, 3, 3)
    on the columns ``q_cols`` (3 nb, three consecutive entries per block): only those rows and
    columns change, so O(n^2) instead of two dense products."""
    nb = len(Mq)
    Lt = Lm.copy()
    Lt[:, q_cols] = (Lm[:, q_cols].reshape(-1, nb, 3).transpose(1, 0, 2) @ Mq).transpose(1, 0, 2).reshape(-1, 3 * nb)
    Mt = Mq.transpose(0, 2, 1)
    Lt[q_cols, :] = (Mt @ Lt[q_cols, :].reshape(nb, 3, -1)).reshape(3 * nb, -1)
    gt = gm.copy()
    gt[q_cols] = (Mt @ gm[q_cols].reshape(nb, 3, 1)).ravel()
    return Lt, gt


def marginalize_span(problem, x: np.ndarray, p: np.ndarray, n_elim: int, first_window: bool, reverse: bool = False,
                     heights=None):
    """``_marginalize_plain``, or with ``heights`` the stance-height pairs carried across the
    seam (``_marginalize_carrying``): ``heights = (k0, reps, (a, b))``, the window's first
    instant in the recording, the whole recording's stance instants per foot
    (``spec.stance_height_pairs``) and the receiving window's instants. Returns
    ``(prior, dropped, seam)``: ``seam`` the receiving window's pairs across this seam
    (``ProblemSpec.arrival_heights`` forward, ``departure_heights`` backward), their carried
    heights the prior's tail, in that order."""
    if heights is None:
        prior, dropped = _marginalize_plain(problem, x, p, n_elim, first_window, reverse)
        return prior, dropped, ()
    return _marginalize_carrying(problem, x, p, n_elim, first_window, reverse, *heights)


def _marginalize_carrying(problem, x, p, n_elim, first_window, reverse, k0, reps, receiver):
    """The seam prior with the stance heights carried (module docstring, "The seam"): the chain
    of ``_marginalize_plain``, plus per foot the height of its last stance passed (a "slot",
    one scalar of the prior after the biases): a pair from that stance to a later one is added
    at the later one, where the slot is eliminated with the instant; a stance whose pair reaches
    further than the next instant opens a slot, the foot's sensor height kept out of the
    instant's elimination (``_keep_functionals``). The slots open at the seam are the pairs
    across it: the receiving window's ``arrival_heights`` (``departure_heights`` backward).

    Between two instants the chain's prior stays in the eliminated instant's error
    coordinates (the x-space prior, ``error_map``, is formed once, after the last instant):
    the former form's x-space round trip per instant cost four dense ~115-column products;
    the same prior to round-off (tests/test_windowed.py against the former chain,
    tests/reference_elimination.py; docs/solver.md, "The seam prior's chain and the window's
    assembly")."""
    L, S, n_ba, order_j, lin, vi, r, J, inst, sensor_of, foot_of = _chain_setup(problem, x, p, n_elim, first_window,
                                                                               reverse)
    # the slots: (foot sensor, stance instant in the recording, its x index in this window)
    slots: list[tuple[str, int, int]] = []
    prior = lin.own_prior()
    if prior is not None:
        own = lin.start.var_idx[0]
        tail = own[S + n_ba :]
        slots = _prior_slots(problem, tail, reps, k0, reverse)
    n0 = lin.n0
    near, far = (1, 0) if not reverse else (0, 1)  # the pair's end at the eliminated instant, its other end
    zi_all = np.r_[0:S, 2 * S : lin.n_cols]  # (x_j, ba) among the x-space columns
    ti_all = np.r_[0:n0, 2 * n0 : lin.n_tan]  # ... among the tangent columns
    # the pairs by the instant of their near end (a slot may close there) and of their far end
    # (one that reaches further than the neighbour opens a slot there), in row order
    closes_at, opens_at = {}, {}
    for row in np.flatnonzero(inst[:, near] >= 0):
        closes_at.setdefault(int(inst[row, near]), []).append(int(row))
    reach = (inst[:, near] < 0) | (np.abs(inst[:, near] - inst[:, far]) > 1)
    for row in np.flatnonzero((inst[:, far] >= 0) & reach):
        opens_at.setdefault(int(inst[row, far]), []).append(int(row))
    # the quaternions' tangent columns among an instant's (3 per sensor)
    q_t = (12 * np.arange(lin.ns)[:, None] + 6 + np.arange(3)).ravel()
    tangent = None  # the chain's prior in the tangent coordinates of (x_j, ba, slots): (Lm, gm, z_bar)
    # the instants' factors, their constraints' null spaces and the quaternion blocks of the
    # coordinate change (``_quaternion_blocks``) formed a chunk of instants at a time
    q_idx = np.stack([L.idx(sn, "q") for sn in L.sensors], axis=1)  # (instants, sensors, 4)
    Mq_all = _quaternion_blocks(x, q_idx[order_j].reshape(-1, 4), lin.xj).reshape(len(order_j), lin.ns, 3, 3)
    chunk: dict = {}
    for a_j, j in enumerate(order_j):
        if j not in chunk:
            js = order_j[a_j : a_j + SEAM_CHUNK]
            infos = lin.informations(js)
            chunk = {jj: (info, N) for jj, info, N in zip(js, infos, null_spaces([A[:, :n0] for _, _, A in infos], n0))}
        (Lam, grad, A), N = chunk[j]
        i = j - 1 if reverse else j + 1
        nt = Lam.shape[0]
        K = len(slots)
        Le = np.zeros((nt + K, nt + K))
        Le[:nt, :nt] = Lam
        ge = np.r_[grad, np.zeros(K)]
        te = np.r_[ti_all, nt + np.arange(K)]
        if tangent is not None:
            # the previous step's marginal, left in its error coordinates e = P (z - z_bar) at
            # z_bar = (x_j, ba, slots): in instant j's tangent coordinates it is e = M d with
            # M = P T, the identity but for each quaternion's 3 x 3 block (|q|^2 I_3 at the
            # unit quaternion), so M^T Lm M and M^T gm (the x-space form's T^T (P^T Lm P) T,
            # whose gradient term H (x_j - z_bar) is zero there) cost O(n^2), not four
            # dense products (the x-space prior is formed once, after the last instant)
            Lm_p, gm_p, _ = tangent
            Lt, gt = _congruence_blocks(Lm_p, gm_p, q_t, Mq_all[a_j])
            # Le[te, te] += Lt, te = (x_j, ba, slots) = (0:n0, 2 n0:nt, nt:nt + K), by blocks
            nb = nt - 2 * n0 + K  # (ba, slots)
            Le[:n0, :n0] += Lt[:n0, :n0]
            Le[:n0, 2 * n0 :] += Lt[:n0, n0:]
            Le[2 * n0 :, :n0] += Lt[n0:, :n0]
            Le[2 * n0 :, 2 * n0 :] += Lt[n0 : n0 + nb, n0:]
            ge[:n0] += gt[:n0]
            ge[2 * n0 :] += gt[n0:]
        elif prior is not None:  # the window's own prior (x-space, at its own point)
            zb, gp, Hp = prior
            T = lin._tangent(j, i)
            zi, ti = zi_all, ti_all
            Tz = np.zeros((len(zi) + K, len(ti) + K))
            Tz[: len(zi), : len(ti)] = T[np.ix_(zi, ti)]
            Tz[len(zi) :, len(ti) :] = np.eye(K)
            xz = np.concatenate([x[L.step_idx(j)], x[lin.idx_ba], x[[v for _, _, v in slots]]])
            Le[np.ix_(te, te)] += Tz.T @ Hp @ Tz
            ge[te] += Tz.T @ (Hp @ (xz - zb) + gp)
        slot_col = {v: nt + c for c, (_, _, v) in enumerate(slots)}
        closing = []
        # pairs ending here whose other end is a slot: their factor, and the slot eliminated
        for row in closes_at.get(j, ()):
            if int(vi[row, far]) not in slot_col:
                continue
            c_here = 12 * sensor_of[int(vi[row, near] % S)] + 2  # the sensor's dp_z among instant j's
            cols = np.array([slot_col[int(vi[row, far])], c_here]) if not reverse else np.array([c_here, slot_col[int(vi[row, far])]])
            Jr = J[row]
            Le[np.ix_(cols, cols)] += np.outer(Jr, Jr)
            ge[cols] += Jr * r[row]
            closing.append(slot_col[int(vi[row, far])] - nt)
        # pairs starting here that reach further than the neighbour: a new slot
        opening = []
        for row in opens_at.get(j, ()):
            m = sensor_of[int(vi[row, far] % S)]
            if all(o[2] != int(vi[row, far]) for o in opening):
                opening.append((foot_of[m], j + k0, int(vi[row, far]), 12 * m + 2))
        keep_old = [c for c in range(K) if c not in closing]
        if closing:  # the closing slots eliminated with the instant: unconstrained
            el = np.r_[0:n0, nt + np.array(closing, dtype=np.int64)]
            rest = np.r_[n0:nt, nt + np.array(keep_old, dtype=np.int64)]
            perm = np.r_[el, rest]
            Le, ge = Le[np.ix_(perm, perm)], ge[perm]
            nc = len(closing)
            Nc = np.zeros((n0 + nc, N.shape[1] + nc))  # block_diag(N, I): the null space of [A_0, 0]
            Nc[:n0, : N.shape[1]] = N
            Nc[n0:, N.shape[1] :] = np.eye(nc)
            N = Nc
        n_el = n0 + len(closing)
        E = np.zeros((n_el, len(opening)))
        for c, o in enumerate(opening):
            E[o[3], c] = 1.0
        Lm, gm = _keep_functionals(Le, ge, None, n_el, E, N=N)
        slots = [slots[c] for c in keep_old] + [(f, k, v) for f, k, v, _ in opening]
        z_bar = np.concatenate([x[L.step_idx(i)], x[lin.idx_ba], x[[v for _, _, v in slots]]])
        tangent = (Lm, gm, z_bar)
    if tangent is not None:
        prior = _slots_prior_in_x_space(*tangent, len(slots), lin, L.extra_step, S + n_ba)
    return _open_at_seam(prior, slots, reps, receiver, reverse, S + n_ba)


def _chain_setup(problem, x, p, n_elim: int, first_window: bool, reverse: bool):
    """What the carried-heights chain starts from: the layout ``L``, its instant size ``S``,
    the biases' count, the eliminated instants in order and their linearisation ``lin``, the
    stance-height pairs' factors ``(vi, r, J)`` at ``x``, each pair end's instant ``inst`` (-1:
    a carried height, a constant unknown), and the foot sensors by their dp_z column."""
    L = problem.layout
    n = L.n_inst
    S = L.per_step
    order_j = list(range(n_elim)) if not reverse else list(range(n - 1, n - 1 - n_elim, -1))
    lin = StepLinearization(problem, x, p, order_j, first_window=first_window, reverse=reverse)
    vi, r, J = _pair_factors(problem, x, p)
    inst = np.where(vi < L.ba_off, vi // S, -1)
    sensor_of = {int(L.idx(sn, "p", 0)[2] % S): m for m, sn in enumerate(L.sensors)}
    foot_of = {m: sn for m, sn in enumerate(L.sensors)}
    return L, S, len(lin.idx_ba), order_j, lin, vi, r, J, inst, sensor_of, foot_of


def _prior_slots(problem, tail, reps, k0: int, reverse: bool) -> list[tuple[str, int, int]]:
    """The slots the window's own seam prior opens: per carried height (``tail``, its x indices)
    its foot, that foot's stance instant in the recording on the far side of the height's own
    (-1: none), and its x index."""
    heights_spec = problem.spec.departure_heights if reverse else problem.spec.arrival_heights
    slots = []
    for (foot, k), v in zip(heights_spec, tail):
        rk = np.asarray(reps[foot])
        kg = k + k0
        far = rk[rk > kg][:1] if reverse else rk[rk < kg][-1:]
        slots.append((foot, int(far[0]) if len(far) else -1, int(v)))
    return slots


def _slots_prior_in_x_space(Lm, gm, z_bar, n_slots: int, lin, extra_step, head: int):
    """The chain's prior ``(Lm, gm)`` on the tangent of ``z_bar`` (the instant's states, the
    biases, then ``n_slots`` heights) in x-space: ``error_map`` for the first ``head`` entries,
    the identity for the heights (block_diag(P0, I))."""
    P0 = error_map(z_bar[:head], lin.ns, extra_step)
    Pm = np.zeros((P0.shape[0] + n_slots, P0.shape[1] + n_slots))
    Pm[: P0.shape[0], : P0.shape[1]] = P0
    Pm[P0.shape[0] :, P0.shape[1] :] = np.eye(n_slots)
    return z_bar, Pm.T @ gm, Pm.T @ Lm @ Pm


def _open_at_seam(prior, slots, reps, receiver, reverse: bool, head: int):
    """``(prior, dropped, seam)`` of ``marginalize_span``: the slots open at the seam are the
    receiving window's pairs across it; a pair that does not reach into that window, or a foot
    without a further stance, is marginalised out of the prior's tail (``dropped`` counts the
    former)."""
    a_r, b_r = receiver
    seam, keep, dropped = [], [], 0
    for c, (foot, k, _) in enumerate(slots):
        rk = np.asarray(reps[foot])
        other = rk[rk < k][-1:] if reverse else rk[rk > k][:1]
        if len(other) and a_r <= other[0] < b_r:
            seam.append((foot, int(other[0]) - a_r))
            keep.append(c)
        elif len(other):
            dropped += 1
    if len(keep) < len(slots):
        prior = _marginal_tail(prior, head, keep)
    return prior, dropped, tuple(seam)


def _marginal_tail(prior, head: int, keep: list[int]):
    """``prior`` (x-space ``(z_bar, g, H)``) with the tail entries (after the first ``head``)
    not in ``keep`` marginalised out: the tail is linear (heights), so the Schur complement in
    x-space is the marginal."""
    zb, g, H = prior
    n_tail = len(zb) - head
    kk = np.r_[0:head, head + np.asarray(keep, dtype=np.int64)]
    dd = head + np.array([c for c in range(n_tail) if c not in keep], dtype=np.int64)
    Hdd = H[np.ix_(dd, dd)]
    Hkd = H[np.ix_(kk, dd)]
    Hi = psd_pinv(0.5 * (Hdd + Hdd.T))
    Hm = H[np.ix_(kk, kk)] - Hkd @ Hi @ Hkd.T
    return zb[kk], g[kk] - Hkd @ Hi @ g[dd], 0.5 * (Hm + Hm.T)


def _marginalize_plain(problem, x: np.ndarray, p: np.ndarray, n_elim: int, first_window: bool, reverse: bool = False):
    """Prior ``(z_bar, g, H)`` (x-space, the filter's arrival form) of a window solved at
    ``x``, after eliminating its first ``n_elim`` instants (a prior on x_{n_elim}), or with
    ``reverse`` its last ``n_elim`` (a prior on x_{n - n_elim - 1}, from the instants after it),
    together with the biases. Forward it is the filter's chain of eliminations (same factors,
    same code: ``elimination.StepLinearization``, one batched linearisation of every factor
    involved); backward the mirror image (each step eliminates x_j with the factors that
    touch it and nothing later, the dynamics into x_j included).

    ``first_window``: the window starts the recording, so the initialisation and bias priors
    are among the eliminated factors (forward only). The window's own prior at the eliminated
    end (``arrival`` forward, ``departure`` backward) starts the chain. Returns the prior and
    the number of factors dropped because they reach over more than one step."""
    n = problem.layout.n_inst
    order_j = list(range(n_elim)) if not reverse else list(range(n - 1, n - 1 - n_elim, -1))
    lin = StepLinearization(problem, x, p, order_j, first_window=first_window, reverse=reverse)
    prior = lin.own_prior()
    for j in order_j:
        prior = lin.eliminate(j, prior)
    return prior, lin.dropped


def run_windowed(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None,
                 codegen=None) -> Estimate:
    """The smoother in overlapping windows (module docstring); the same Estimate as
    ``estimate.run_smoother``. A window that does not converge makes the whole estimate not
    converged (its status names the window); the windows after it are still solved."""
    t_start = time.perf_counter() if t_start is None else t_start
    if cfg.calibrate.any:
        raise InputError("body calibration (calibrate.*) needs the full-horizon smoother: set "
                         "smoother_windows.above_s = 0, or leave calibration off for a recording this long")
    T = pre.T_s
    K1 = len(pre.t_s)
    wc = cfg.smoother_windows
    length = max(int(round(wc.length_s / T)), 3)
    overlap = min(max(int(round(wc.overlap_s / T)), 1), length - 1)
    bounds = window_bounds(K1, length, overlap)
    nw = len(bounds)
    sensors = tuple(sensor_segments)
    sweeps = min(wc.sweeps, 1 if nw == 1 else wc.sweeps)
    n_solves = nw + (sweeps - 1) * (nw - 1)
    arrivals: list = [None] * nw  # the forward prior each window was solved with
    sols: list = [None] * nw  # (layout, x) of each window's latest solve
    final_stats: list = [None] * nw
    rejected: dict[int, np.ndarray] = {}
    forward_bad = []
    dropped_total = 0
    t_loop = time.perf_counter()
    done = [0]
    every: list[SolveStats] = []  # every solve's stats, both sweeps
    state = {"est": None}

    resumes: list = [None] * nw  # what a later solve of each window resumes from (``run_smoother(resume=)``)
    # the stance-height pairs of the whole recording (``stance_height_pairs``: the full solve's),
    # so that every window has the full solve's pairs, and those across a seam are carried
    # through its priors (``smoother_windows.seam_heights``)
    carry = wc.seam_heights == "carried"
    reps = _stance_reps(pre, sensor_segments)
    arrival_heights: list = [()] * nw  # each window's pairs across its first instant
    departure_heights: list = [()] * nw  # ... and across its last

    so = cfg.solver_options
    # a middle sweep's resumed solves to ``middle_tol`` only (``smoother_windows.middle_tol``):
    # the sweep after them solves their windows again
    cfg_middle = None
    if wc.middle_tol > so.tol and so.backend == "ipopt":
        cfg_middle = dataclasses.replace(cfg, solver_options=dataclasses.replace(
            so, tol=wc.middle_tol, acceptable_tol=max(so.acceptable_tol, wc.middle_tol),
            constr_viol_tol=max(so.constr_viol_tol, 1e-6), ipopt={"dual_inf_tol": 1e20, **so.ipopt}))

    def solve(w, arrival, departure, warm, label, step=None, middle=False):
        s, e = bounds[w]
        t0 = time.perf_counter()
        q0 = None
        if w > 0 and sols[w - 1] is not None and departure is None:
            lay_p, x_p = sols[w - 1]
            qp = lay_p.unpack(x_p)
            q0 = {sn: qp[sn]["q"][s - bounds[w - 1][0]] / np.linalg.norm(qp[sn]["q"][s - bounds[w - 1][0]])
                  for sn in sensors}
        pre_w = slice_preprocessed(pre, s, e, q0)
        if carry:
            pre_w.stance_reps = {f: r[(r >= s) & (r < e)] - s for f, r in reps.items()}
        seam = {"arrival": arrival_heights[w] if arrival is not None else (),
                "departure": departure_heights[w] if departure is not None else ()}
        keep: dict = {}
        try:
            cfg_w = cfg_middle if middle and cfg_middle is not None and resume_from(w) is not None else cfg
            # the window's varying stages assembled apart: the others' patterns shared by the
            # windows of one length (``problem.window_assembly``)
            with window_assembly():
                est_w = run_smoother(session, pre_w, cfg_w, dims, set_name, sensor_segments, chain, progress=False,
                                     t_start=t0, codegen=codegen, arrival=arrival, departure=departure,
                                     warm_start=_with_seam_heights(warm, arrival, departure, seam,
                                                                    shifted=wc.seam_height_start == "shifted"),
                                     keep=keep, resume=resume_from(w), seam_heights=seam)
        except interrupt.Interrupted as stop:
            pieces = _pieces(bounds, sols, K1, upto=w)
            raise interrupt.Interrupted(stop.signum, _stitch_partial(pieces, stop, s, pre, cfg, dims, set_name,
                                                                     sensor_segments, chain, session)) from None
        if "x" not in keep:
            raise RuntimeError("the window's solve returned no solution")
        state["est"] = est_w
        every.append(est_w.stats)
        done[0] += 1
        if progress:
            el = time.perf_counter() - t_loop
            st = est_w.stats
            print(f"smoother: {label + ' ' if label else ''}window {w + 1}/{nw} [{pre.t_s[s] - pre.t_s[0]:.0f}, {pre.t_s[e - 1] - pre.t_s[0]:.0f}] s  "
                  f"{st.iterations} iterations  {st.status}  {time.perf_counter() - t0:.1f} s  "
                  f"(eta {el / done[0] * (n_solves - done[0]):.0f} s)"
                  + (f"  prior step {step:.2g}" if step is not None else ""), file=sys.stderr, flush=True)
        return est_w, keep

    def resume_from(w):
        r = resumes[w]
        if r is None or wc.resume != "on":
            return None
        return r if wc.warm_duals else {**r, "lam": None}

    def warm_forward(w):
        def warm(layout, x0):
            if w == 0:
                return x0
            # the previous window's solution over the overlap; this window's own guess after it,
            # its positions shifted to meet that solution at the overlap's end
            s = bounds[w][0]
            lay_p, x_p = sols[w - 1]
            s_p = bounds[w - 1][0]
            st_p = lay_p.unpack(x_p)
            st0 = layout.unpack(x0)
            n_ov = s_p + lay_p.n_inst - s
            for sn in sensors:
                shift = st_p[sn]["p"][-1] - st0[sn]["p"][n_ov - 1]
                for f in ("p", "v", "q", "bw"):
                    st0[sn][f][:n_ov] = st_p[sn][f][s - s_p:]
                st0[sn]["p"][n_ov:] += shift
                st0[sn]["ba"] = st_p[sn]["ba"]
            for name, v in st_p.get("extras", {}).items():
                if v.ndim == 2:
                    st0["extras"][name][:n_ov] = v[s - s_p:]
            return layout.pack(st0)
        return warm

    # sweeps alternate forward and backward (block Gauss-Seidel on the whole problem). Each solve
    # of window w uses the marginal of everything before its start (from window w-1's latest
    # solution) and, once there is one, of everything after its end (from window w+1's), so that
    # every factor is in exactly one of a window's own terms, its forward prior or its backward
    # prior; each solve then updates the priors it gives its two neighbours
    departures: list = [None] * nw
    # what each window was last solved with (its two priors and their seam pairs), to tell
    # whether a later sweep needs to solve it again (``smoother_windows.resolve_tol``)
    solved_with: list = [None] * nw
    tol = wc.resolve_tol
    skipped = 0
    steps: list[float] = []  # the prior step of every later sweep's window, solved or skipped
    resolves: list = []  # [sweep, window, prior step, largest sensor position change of its solve (None: skipped)]
    sweeps_run = 0
    n_solves_w = [0] * nw  # solves of each window so far
    # {forward: [the solve of window w - 1 that window w's arrival prior is from], backward: [... w + 1 ... departure]}
    given = {True: [-1] * nw, False: [-1] * nw}
    for sweep in range(sweeps):
        fwd = sweep % 2 == 0
        order = list(range(nw)) if fwd else list(range(nw - 2, -1, -1))
        if fwd and sweep > 0:
            order = order[1:]  # window 0 was just solved by the backward sweep
        label = ("forward" if fwd else "backward") + (f" {sweep + 1}" if sweeps > 2 else "") if sweeps > 1 else ""
        n_solved = 0
        for w in order:
            stepped = sweep > 0 and solved_with[w] is not None
            if stepped:
                step = prior_step(solved_with[w], (arrivals[w], departures[w], arrival_heights[w],
                                                   departure_heights[w]), sols[w], bounds[w][1] - bounds[w][0])
                steps.append(step)
                # a skipped window hands on the prior of its latest solve: only when that one is
                # there (``EAGER_PRIOR_MOVE_M``), else it is solved again
                nb = w + 1 if fwd else w - 1
                current = not 0 <= nb < nw or given[fwd][nb] == n_solves_w[w]
                if step <= tol and current:
                    resolves.append([sweep, w, step, None])
                    skipped += 1
                    if progress:
                        print(f"smoother: {label + ' ' if label else ''}window {w + 1}/{nw} skipped: its priors "
                              f"moved by {step:.2g} (<= smoother_windows.resolve_tol {tol:g}) since its last solve",
                              file=sys.stderr, flush=True)
                    continue
            nb_prev = w - 1 if fwd else w + 1  # the window solved just before this one in the sweep
            if sols[w] is None:
                warm = warm_forward(w)
            elif wc.resume_start == "neighbour" and 0 <= nb_prev < nw and sols[nb_prev] is not None:
                x_meet = meet_neighbour(sols[w][0], sols[w][1], bounds[w][0], sols[nb_prev][0], sols[nb_prev][1],
                                        bounds[nb_prev][0], T)
                warm = lambda layout, x0, lw=(sols[w][0], x_meet): _same_states(lw[0], lw[1], layout, x0)
            else:
                warm = lambda layout, x0, lw=sols[w]: _same_states(lw[0], lw[1], layout, x0)
            cached = _cached_keys()
            solved_with[w] = (arrivals[w], departures[w], arrival_heights[w], departure_heights[w])
            est_w, keep = solve(w, arrivals[w], departures[w], warm, label, steps[-1] if stepped else None,
                                middle=0 < sweep < sweeps - 1)
            n_solved += 1
            n_solves_w[w] += 1
            moved = _position_change(sols[w], (keep["problem"].layout, keep["x"])) if sols[w] is not None else np.inf
            if stepped:
                resolves.append([sweep, w, steps[-1], moved])
            sols[w] = (keep["problem"].layout, keep["x"])
            # a later sweep may skip this window only if it can hand on this solve's priors in
            # both directions: the one against the sweep is formed now too when the solve moved
            # the window so little that its neighbours may not move either (``EAGER_PRIOR_MOVE_M``)
            both = tol > 0 and sweep + 1 < sweeps and moved <= EAGER_PRIOR_MOVE_M
            resumes[w] = keep.get("resume")
            final_stats[w] = est_w.stats
            rejected[w] = np.asarray(keep["rejected_k"]) + bounds[w][0]
            if sweep == 0 and not est_w.stats.converged:
                forward_bad.append(w)
            _forget(cached)
            if w + 1 < nw and (fwd or w == 0 or both):
                arrivals[w + 1], dropped, arrival_heights[w + 1] = marginalize_span(
                    keep["problem"], keep["x"], keep["p"], bounds[w + 1][0] - bounds[w][0], first_window=w == 0,
                    heights=(bounds[w][0], reps, bounds[w + 1]) if carry else None)
                given[True][w + 1] = n_solves_w[w]
                dropped_total += dropped if sweep == 0 else 0
            # a backward sweep hands its next window the prior at once; the forward sweep's last
            # window starts the next backward sweep
            if w > 0 and (not fwd or (w == nw - 1 and sweep + 1 < sweeps) or both):
                departures[w - 1], dropped, departure_heights[w - 1] = marginalize_span(
                    keep["problem"], keep["x"], keep["p"], bounds[w][1] - bounds[w - 1][1], first_window=False,
                    reverse=True, heights=(bounds[w][0], reps, bounds[w - 1]) if carry else None)
                given[False][w - 1] = n_solves_w[w]
        sweeps_run += 1
        if n_solved == 0:
            break  # no window's priors moved: the sweeps have converged
    bad = [(w, st.status) for w, st in enumerate(final_stats) if not st.converged]
    pieces = _pieces(bounds, sols, K1)
    # an epoch rejected by the window that outputs it
    rej = [r[(r >= a) & (r < b)] for r, (a, b, *_rest) in zip(rejected.values(), pieces)]
    return _stitch(pieces, K1, pre, cfg, dims, set_name, sensor_segments, chain, final_stats, bad, rej, dropped_total,
                   bounds, t_start, session, state["est"], sweeps_run, forward_bad, every,
                   {"skipped_solves": skipped, "prior_steps": [float(v) for v in steps], "resolve_tol": tol,
                    "sweeps_max": sweeps, "resolves": resolves})


def _position_change(a, b) -> float:
    """The largest change of a sensor's position (m) between two solutions (layout, x) of one window."""
    sa, sb = a[0].unpack(a[1]), b[0].unpack(b[1])
    return float(max(np.linalg.norm(sa[sn]["p"] - sb[sn]["p"], axis=1).max() for sn in a[0].sensors))


def prior_step(old, new, sol, n_inst: int) -> float:
    """How far a window's seam priors moved since it was solved: ``old`` and ``new`` are
    ``(arrival, departure, arrival seam pairs, departure seam pairs)``, ``sol`` its (layout, x)
    from that solve. Per prior, the change of its gradient at the window's solution, Delta =
    grad_new(z) - grad_old(z) (z the prior's variables there: the end instant's states, the
    biases, the carried seam heights), measured in the new prior's information metric:
    sqrt(Delta^T H^+ Delta), the Mahalanobis length of the step the change asks of those
    variables, dimensionless (standard deviations). The window's optimum moves by no more than
    that in its own information metric (its information on z is at least the prior's). The
    larger of the two priors; infinite when a prior appeared or its seam pairs changed."""
    layout, x = sol
    out = 0.0
    for side, (po, pn, ho, hn) in enumerate(((old[0], new[0], old[2], new[2]), (old[1], new[1], old[3], new[3]))):
        if pn is po:
            continue
        if pn is None or po is None or tuple(ho) != tuple(hn) or len(pn[0]) != len(po[0]):
            return float("inf")
        k = 0 if side == 0 else n_inst - 1
        name = "arrival_height" if side == 0 else "departure_height"
        tail = layout.idx_extra(name) if hn and layout.has_extra(name) else np.zeros(0, dtype=np.int64)
        iz = np.concatenate([layout.step_idx(k), np.concatenate([layout.idx(sn, "ba") for sn in layout.sensors]), tail])
        if len(iz) != len(pn[0]):
            return float("inf")
        z = x[iz]
        (zo, go, Ho), (zn, gn, Hn) = po, pn
        d = (Hn @ (z - zn) + gn) - (Ho @ (z - zo) + go)
        out = max(out, float(np.sqrt(max(d @ psd_pinv(0.5 * (Hn + Hn.T)) @ d, 0.0))))
    return out


def _stance_reps(pre, sensor_segments) -> dict[str, np.ndarray]:
    """{foot sensor: instants}: the stances of the whole recording's stance-height pairs
    (``spec.stance_representatives``, as ``spec.stance_height_pairs`` takes them)."""
    from gnssmocap.estimator.spec import stance_representatives

    out = {}
    for sn, seg in sensor_segments.items():
        if seg.startswith("foot") and pre.stance.get(sn) is not None:
            inc = pre.increments[sn]
            out[sn] = stance_representatives(pre.stance[sn], inc.omega_S - inc.bw_lin)
    return out


def _same_states(lay_p, x_p, layout, x0) -> np.ndarray:
    """A window's previous solution ``x_p`` (layout ``lay_p``) as a start in ``layout`` (the
    same instants; its carried seam heights may differ: those come from the priors,
    ``_with_seam_heights``)."""
    if lay_p.n_x == layout.n_x and lay_p.constant_extras == layout.constant_extras:
        return x_p.copy()
    st_p, st0 = lay_p.unpack(x_p), layout.unpack(x0)
    for sn in layout.sensors:
        st0[sn] = st_p[sn]
    for name, v in st_p.get("extras", {}).items():
        if name in st0.get("extras", {}) and np.shape(st0["extras"][name]) == np.shape(v):
            st0["extras"][name] = v
    return layout.pack(st0)


def meet_neighbour(lay_w, x_w, s_w: int, lay_n, x_n, s_n: int, T_s: float) -> np.ndarray:
    """A later sweep's start for a window (``smoother_windows.resume_start = "neighbour"``):
    its previous solution ``x_w`` (layout ``lay_w``, first instant ``s_w`` in the recording)
    with the instants it shares with the neighbour window (``x_n``, ``lay_n``, from ``s_n``)
    taken from the neighbour's newer solution, where the seam prior the neighbour just gave was
    linearised, and the instants outside the overlap moved to meet it: each sensor's positions
    shifted by its step at the overlap's edge, D = p_n - p_w there, times a ramp from 0 at the
    window's far end to 1 at that edge (and D / the ramp's duration added to the velocities,
    so that the dynamics see a constant velocity offset instead of a step). Orientations,
    gyroscope biases and per-instant extras over the overlap from the neighbour too; the
    accelerometer biases and constant extras stay the window's (the priors carry them)."""
    n_w, n_n = lay_w.n_inst, lay_n.n_inst
    a, b = max(s_w, s_n), min(s_w + n_w, s_n + n_n)  # the overlap, recording instants
    if b - a < 1 or b - a >= n_w:
        return x_w.copy()
    st, sn_ = lay_w.unpack(x_w), lay_n.unpack(x_n)
    after = s_n > s_w  # the neighbour follows this window (a backward sweep)
    ow, on = np.s_[a - s_w : b - s_w], np.s_[a - s_n : b - s_n]
    edge_w, edge_n = (a - s_w, 0) if after else (b - s_w - 1, b - s_n - 1)  # the overlap's inner edge
    if after:
        k = np.arange(a - s_w)
        ramp, dramp = k / max(a - s_w, 1), 1.0 / (max(a - s_w, 1) * T_s)
        rest = np.s_[: a - s_w]
    else:
        m = n_w - (b - s_w)  # instants after the overlap
        k = np.arange(m)
        ramp, dramp = 1.0 - (k + 1) / m, -1.0 / (m * T_s)
        rest = np.s_[b - s_w :]
    for sn in lay_w.sensors:
        D = sn_[sn]["p"][edge_n] - st[sn]["p"][edge_w]
        st[sn]["p"][rest] += ramp[:, None] * D
        st[sn]["v"][rest] += dramp * D
        for f in ("p", "v", "q", "bw"):
            st[sn][f][ow] = sn_[sn][f][on]
    inst_n = {name for name, _ in lay_n.instant_extras}
    for name, _ in lay_w.instant_extras:
        if name in inst_n:
            st["extras"][name][ow] = sn_["extras"][name][on]
    return lay_w.pack(st)


def _with_seam_heights(warm, arrival, departure, seam, shifted: bool = False):
    """``warm`` followed by the carried seam heights set to their priors' points (the
    neighbour window's stance heights: the tail of ``z_bar``), with ``shifted``
    (``smoother_windows.seam_height_start = "shifted"``) each shifted by its foot
    sensor's height step at the prior's instant between the start and ``z_bar``: the prior ties
    a carried height to that instant's foot height through the stance-to-seam dead reckoning
    (millimetres), so a start whose level differs from the neighbour's there by d (a later
    sweep's window, metres in the first backward sweep) needs its heights d off ``z_bar``'s too,
    or its prior's cost starts at ~(d / mm)^2 (1.05e6 against 575 at the same solution on a
    240 s walk: docs/solver.md, "The later sweeps' solves"). Where the start meets
    the neighbour there (the first sweep's overlap copy) the shift is 0. Measured: the start's
    cost right, the iterations not fewer (the same docs section), so not the default."""
    def start(layout, x0):
        x = warm(layout, x0) if warm is not None else x0
        for name, prior, hs, k in (("arrival_height", arrival, seam["arrival"], 0),
                                   ("departure_height", departure, seam["departure"], layout.n_inst - 1)):
            if hs and layout.has_extra(name):
                x = np.array(x, float)
                zb = prior[0]
                dz = [x[layout.idx(foot, "p", k)[2]] - zb[layout.idx(foot, "p", 0)[2]] if shifted else 0.0
                      for foot, _ in hs]
                x[layout.idx_extra(name)] = zb[-len(hs):] + np.asarray(dz)
        return x
    return start


def _cached_keys() -> set:
    from gnssmocap.estimator import estimate as E

    return set(E._PROBLEMS)


def _forget(before: set) -> None:
    """Drop a window's problems from the per-process problem cache (``estimate.prepare_problem``;
    every key not in ``before``): each window has its own structure (its stance pairs), none is
    solved twice within a sweep, and eight cached 120 s windows would hold ~4 GB of graph. The
    solve's ``keep`` still holds the last one until its priors are taken."""
    from gnssmocap.estimator import estimate as E

    for key in [k for k in E._PROBLEMS if k not in before]:
        del E._PROBLEMS[key]


def _pieces(bounds, sols, K1, upto=None):
    """(output start, output end, window start, layout, x) of the windows solved so far."""
    out = []
    n = len(bounds) if upto is None else upto
    for w in range(n):
        if sols[w] is None:
            break
        end = bounds[w + 1][0] if w + 1 < len(bounds) else K1
        out.append((bounds[w][0], end, bounds[w][0], sols[w][0], sols[w][1]))
    return out


def _stitched_x(pieces, n_inst, sensors, instant_extras):
    from gnssmocap.estimator.layout import Layout

    lay = Layout(sensors, n_inst, instant_extras=instant_extras)
    out = {sn: {f: np.zeros((n_inst, d)) for f, d in (("p", 3), ("v", 3), ("q", 4), ("bw", 3))} for sn in sensors}
    extras = {name: np.zeros((n_inst, d)) for name, d in instant_extras}
    for a, b, s, layout_w, x_w in pieces:
        st = layout_w.unpack(x_w)
        for sn in sensors:
            for f in ("p", "v", "q", "bw"):
                out[sn][f][a:b] = st[sn][f][a - s : b - s]
            out[sn]["ba"] = st[sn]["ba"]
        for name in extras:
            extras[name][a:b] = st["extras"][name][a - s : b - s]
    if extras:
        out["extras"] = extras
    return lay, lay.pack(out)


def _stitch(pieces, K1, pre, cfg, dims, set_name, sensor_segments, chain, stats_w, bad, rejected, dropped, bounds,
            t_start, session, est_last, sweeps, forward_bad, every, skip=None) -> Estimate:
    from gnssmocap.estimator.spec import make_spec

    sensors = tuple(sensor_segments)
    layout0 = pieces[0][3]
    lay, x_all = _stitched_x(pieces, K1, sensors, layout0.instant_extras)
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    spec_all = make_spec(sensor_segments, chain, K1, cfg, has_gnss, antenna_segment)
    stats = _combine(stats_w, every, bounds, K1, t_start)
    if bad:
        stats.converged = False
        w, status = bad[0]
        stats.status = f"{status} (window {w + 1} of {len(bounds)}; {len(bad)} window(s) not converged)"
    rej = np.unique(np.concatenate(rejected)).astype(np.int64) if rejected else np.zeros(0, dtype=np.int64)
    pre.log.append(f"smoother: {len(bounds)} overlapping windows of {cfg.smoother_windows.length_s:g} s "
                   f"(overlap {cfg.smoother_windows.overlap_s:g} s, {sweeps} sweep(s) alternating forward and backward; "
                   f"the recording is longer than smoother_windows.above_s = {cfg.smoother_windows.above_s:g} s)")
    if sweeps > 1 and forward_bad:
        pre.log.append(f"smoother: {len(forward_bad)} window(s) did not converge in the first sweep "
                       f"(first: window {forward_bad[0] + 1}); later sweeps solved them again")
    stats.extra["sweeps"] = sweeps
    if skip is not None:
        stats.extra.update(skip)
        if skip["skipped_solves"] or sweeps < skip["sweeps_max"]:
            pre.log.append(f"smoother: {skip['skipped_solves']} window solve(s) of the later sweeps skipped (their seam "
                           f"priors moved by <= smoother_windows.resolve_tol = {skip['resolve_tol']:g} since their last "
                           f"solve); {sweeps} of at most {skip['sweeps_max']} sweep(s)")
    if skip is not None and sweeps > 1:
        stats.extra["last_sweep_move_m"] = last_sweep_move(skip["resolves"], sweeps)
    jv, jh = seam_jumps(pieces, sensors)
    stats.extra["seam_jump_v_m"] = [float(v) for v in jv]
    stats.extra["seam_jump_h_m"] = [float(v) for v in jh]
    if cfg.smoother_windows.seam_heights == "carried":
        pre.log.append("smoother: the stance-height pairs across the seams carried by the seams' priors (each foot's "
                       "last stance height before a seam a state of the prior, the pair a factor of the next window)"
                       + (f"; {dropped} pair(s) reaching past the next window left out" if dropped else ""))
    elif dropped:
        pre.log.append(f"smoother: {dropped} factor(s) reaching over more than one step left out of the seams' priors "
                       "(stance-height pairs, smoother_windows.seam_heights = \"dropped\"): each window's height level "
                       "then comes from its own GNSS heights, and the vertical can differ from a full solve by decimetres "
                       "(0.53 m RMS on a simulated 240 s walk, docs/solver.md 'Hour-long sessions'; "
                       "smoother_windows.seam_heights = \"carried\" carries them, above_s = 0 solves the whole horizon)")
    if len(rej):
        pre.log.append(f"GNSS: {len(rej)} epoch(s) beyond the chi-square gate rejected in their windows")
    return make_estimate("smoother", lay, x_all, spec_all, pre, cfg, dims, set_name, sensor_segments, stats,
                         gnss_rejected_k=rej, gnss_rejected_chi2=np.full(len(rej), np.nan),
                         lever_arm_S=est_last.lever_arm_S)


def last_sweep_move(resolves, sweeps_run: int) -> float:
    """The largest sensor position change (m) that the last sweep's solves made to their windows
    (``resolves``: [sweep, window, prior step, change or None when skipped]); 0 when that sweep
    skipped every window. A block Gauss-Seidel's last step bounds how far it still is from its
    fixed point from below only: a sweep that still moves a window by decimetres has not settled
    (``consistency.sweep_move_max_m``; docs/solver.md, "Sweeps that stop where they converged")."""
    moves = [m for sw, _w, _step, m in resolves if sw == sweeps_run - 1 and m is not None]
    return float(max(moves)) if moves else 0.0


def seam_jumps(pieces, sensors) -> tuple[np.ndarray, np.ndarray]:
    """Per output seam (window w's output ending where window w+1's begins, at w+1's first
    instant), the largest jump of a sensor's position there between the two windows'
    solutions (m): vertical, and horizontal. What the stitched trajectory steps by at the seam."""
    jv, jh = [], []
    for (a0, b0, s0, lay0, x0), (a1, _, s1, lay1, x1) in zip(pieces[:-1], pieces[1:]):
        st0, st1 = lay0.unpack(x0), lay1.unpack(x1)
        d = np.array([st1[sn]["p"][a1 - s1] - st0[sn]["p"][a1 - s0] for sn in sensors])
        jv.append(np.abs(d[:, 2]).max())
        jh.append(np.linalg.norm(d[:, :2], axis=1).max())
    return np.asarray(jv), np.asarray(jh)


def _combine(stats_w, every, bounds, K1, t_start) -> SolveStats:
    """Final windows' statuses and violations; iterations and times of every solve summed."""
    last = stats_w[-1]
    st = dataclasses.replace(last, extra={})
    st.iterations = sum(s.iterations for s in every)
    st.t_function_s = sum(s.t_function_s for s in every)
    st.t_linear_algebra_s = sum(s.t_linear_algebra_s for s in every)
    st.build_s = sum(s.build_s for s in every)
    st.wall_s = time.perf_counter() - t_start
    st.max_violation = max(s.max_violation for s in stats_w)
    st.cost = float("nan")  # overlapping windows have no single cost
    st.cost_by_term = {}
    st.n_x = max(s.n_x for s in stats_w)
    st.n_g = max(s.n_g for s in stats_w)
    # the dynamics' residual scale: each window's, weighted by the instants it outputs
    outs = [(bounds[i + 1][0] if i + 1 < len(bounds) else K1) - bounds[i][0] for i in range(len(stats_w))]
    dyn = [(s.extra.get("dynamics_ms"), n) for s, n in zip(stats_w, outs) if s.extra.get("dynamics_ms") is not None]
    if dyn:
        st.extra["dynamics_ms"] = float(sum(d * n for d, n in dyn) / sum(n for _, n in dyn))
    st.extra["windows"] = [[int(a), int(b)] for a, b in bounds[: len(stats_w)]]
    st.extra["window_iterations"] = [int(s.iterations) for s in stats_w]  # the final solve of each
    st.extra["solves"] = len(every)
    st.extra["window_status"] = [s.status for s in stats_w]
    return st


def _stitch_partial(pieces, stop, s_w, pre, cfg, dims, set_name, sensor_segments, chain, session):
    """A stop request inside window w: the instants output so far plus the interrupted window's
    last iterate up to its end, marked not converged (the filter's truncated form)."""
    part = stop.partial
    if part is None:
        return None
    sensors = tuple(sensor_segments)
    # the partial window as a piece, from its Estimate's sensor trajectories
    n_w = len(part.t_s)
    from gnssmocap.estimator.layout import Layout

    lay_w = Layout(sensors, n_w)
    x_w = lay_w.pack({sn: {"p": part.sensors[sn].p_L, "v": part.sensors[sn].v_L, "q": part.sensors[sn].q_L,
                           "bw": part.sensors[sn].bw, "ba": part.sensors[sn].ba} for sn in sensors})
    kept = [(a, b, s, lay, x) for a, b, s, lay, x in pieces if not lay.instant_extras]
    if len(kept) != len(pieces):
        return None
    kept.append((s_w, s_w + n_w, s_w, lay_w, x_w))
    K1 = s_w + n_w
    pre_t = copy.copy(pre)
    pre_t.t_s = pre.t_s[:K1]
    pre_t.stance = {k: v[:K1] for k, v in pre.stance.items()}
    pre_t.log = list(pre.log) + [f"smoother: stopped in window {len(pieces) + 1} after {K1} of {len(pre.t_s)} instants"]
    lay, x_all = _stitched_x(kept, K1, sensors, ())
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    from gnssmocap.estimator.spec import make_spec

    spec_all = make_spec(sensor_segments, chain, K1, cfg, has_gnss, antenna_segment)
    stats = dataclasses.replace(part.stats, status="Interrupted", converged=False, cost=float("nan"), cost_by_term={})
    est = make_estimate("smoother", lay, x_all, spec_all, pre_t, cfg, dims, set_name, sensor_segments, stats,
                        lever_arm_S=part.lever_arm_S)
    if est.gnss_k is not None:
        est.gnss_k = est.gnss_k[est.gnss_k < K1]
    return est
