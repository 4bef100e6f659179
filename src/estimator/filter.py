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
(docs/gnss-error.md). With ``filter_heading_transport`` (off by default) the prior's map from the
current tangent coordinates to its error coordinates, B = P(z_bar) T(x_s), gets the rank-one
correction that takes u(x_s) onto u(z_bar) and leaves the directions orthogonal to u(x_s)
alone (``transport_heading``), as an observability-constrained EKF keeps the propagated
unobservable direction: the prior then gives exactly its own heading information, the
initial prior's and the fixes', whatever the two linearisation points. The turn is about one
vertical axis for every step, the origin of L: about each instant's own position, the two
instants of a marginalisation would differ by a translation, which the position information
prices, and the spurious information came back. The transport, though, creates
horizontal-position information (the turn about the origin and the shift are coupled, and the
rank-one correction leaves the shift's change out: 0.25 -> 789 /m^2 in one elimination).

The principled form removes both sources of the spurious information, for the heading and the
horizontal position together (``elimination.gauge_directions``):

- ``filter_first_estimates`` (first-estimate Jacobians): an instant eliminated with a prior is
  linearised at that prior's own point (``first_estimate_point``; the residuals stay at the
  current solution), so the prior's null directions and the factors' are taken at one point;
- ``filter_observability_constraint``: the Jacobians of the invariant terms are projected to
  vanish along those directions (``elimination.GAUGE_INVARIANT_STAGES``), since their
  Gauss-Newton information there, |z x r|^2 of a residual r that turns with the body, is not
  zero where the residuals are not.

With both, an elimination gives the next instant no more information along them than its prior
had; ``stats.extra["arrival_gauge"]`` records the arrival chain's (``gauge_summary``).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from gnssmocap.estimator import interrupt

from gnssmocap.estimator.elimination import (StepLinearization, error_map, gauge_information,  # noqa: F401 (re-exported)
                                             heading_direction, marginal_information, quat_tangent, transport_heading)
from gnssmocap.estimator.estimate import (Estimate, antenna_lever_arm, gnss_gate, gnss_residuals, initial_priors,
                                          make_estimate, prepare_problem)
from gnssmocap.estimator.problem import gnss_error_params, gnss_white_sigmas
from gnssmocap.estimator.shifted_parameters import ShiftedParameters
from gnssmocap.estimator.solve import SolveStats, make_solver
from gnssmocap.models.frames import GRAVITY_L
from gnssmocap.models.rotations import quat_mul, quat_normalize, quat_to_matrix, skew


def marginalize_instant(problem, x: np.ndarray, p: np.ndarray, j: int = 0, prior=None, drop_ba_priors: bool = False,
                        heading_transport: bool = False):
    """Prior ``(z_bar, g, H)`` on (x_{j+1}, ba) after eliminating window instant j (module
    docstring): ``f(z) = 1/2 (z - z_bar)^T H (z - z_bar) + g^T (z - z_bar)`` in x-space.
    ``prior`` over (x_j, ba) replaces the window's own arrival prior (used at j = 0 without it);
    ``drop_ba_priors``: the window starts the recording (its bias priors are eliminated with
    instant 0); ``heading_transport``: the prior's heading direction is carried onto the
    current estimate's (module docstring, "Heading")."""
    lin = StepLinearization(problem, x, p, [j], first_window=drop_ba_priors, heading_transport=heading_transport)
    return lin.eliminate(j, _prior_at(lin, j, prior))


def marginalize_first(problem, x: np.ndarray, p: np.ndarray, drop_ba_priors: bool, heading_transport: bool = False):
    """The next window's arrival prior: eliminate the window's first instant (see
    ``marginalize_instant``)."""
    return marginalize_instant(problem, x, p, 0, None, drop_ba_priors, heading_transport)


def covariance_at(problem, x: np.ndarray, p: np.ndarray, j: int, prior, heading_transport: bool = False) -> np.ndarray:
    """Covariance (tangent space: per sensor dp, dv, dtheta, dbw; then dba) of window instant j
    from a prior on (x_j, ba) and the factors at j, with the hard constraints at j."""
    lin = StepLinearization(problem, x, p, [j], heading_transport=heading_transport)
    return lin.covariance(j, _prior_at(lin, j, prior))


def _prior_at(lin: StepLinearization, j: int, prior):
    """The prior on (x_j, ba): the given one, else the window's own arrival prior at j = 0."""
    return prior if prior is not None or j != 0 else lin.own_prior()


def gauge_summary(gauge: list, t_s: np.ndarray) -> dict:
    """The arrival chain's information along the unobserved directions (``gauge_information``:
    heading, east, north) against the first arrival's, which holds the initial priors only
    (with ``filter_calibrate_s``: the calibration's start). ``max_ratio``: the largest
    eigenvalue of G_ref^-1/2 G_k G_ref^-1/2 over the steps (1 = no more information than the
    reference in any combination of the three; without fixes, more is spurious), at
    ``max_ratio_t_s``; ``heading_per_rad2``: the first and the largest heading entry."""
    if not gauge:
        return {}
    ref = gauge[0][1]
    w, V = np.linalg.eigh(ref)
    if w.min() <= 0:
        return {"reference": ref.tolist()}
    Wi = (V / np.sqrt(w)) @ V.T
    ratios = [float(np.linalg.eigvalsh(Wi @ G @ Wi).max()) for _, G in gauge]
    i = int(np.argmax(ratios))
    return {"reference": ref.tolist(), "max_ratio": ratios[i], "max_ratio_t_s": float(t_s[gauge[i][0]]),
            "heading_per_rad2": [float(ref[0, 0]), float(max(G[0, 0] for _, G in gauge))]}


def first_estimate_point(layout, x: np.ndarray, at: dict) -> np.ndarray:
    """The window's solution x with instant j's states (p, v, q, bw, the per-instant extras)
    replaced by ``at[j]`` (x-space, ``layout.per_step`` values): the linearisation point of
    the first-estimate Jacobians (module docstring, "Heading")."""
    x_lin = np.array(x, float, copy=True)
    for j, z in at.items():
        x_lin[layout.step_idx(j)] = np.asarray(z, float)[: layout.per_step]
    return x_lin


def first_estimate_linearizations(problem, x, p, prior_a, prior_c, slide: bool, elim_c: list, cov_c: list,
                                  first_window: bool, heading_transport: bool = False, oc: bool = False):
    """``(lin, lin_c)``: the step's linearisations with first-estimate Jacobians, ``lin`` for
    the arrival chain (eliminating instant 0 when ``slide``, at the point of its prior
    ``prior_a``; None: the first window's own priors, at x) and ``lin_c`` for the covariance
    recursion (eliminating ``elim_c`` = [j] at ``prior_c``'s point, the covariance at
    ``cov_c``). One batched linearisation serves both unless one's replaced instant is the
    other's (instants 0, 1 against j, j + 1): then two."""
    L = problem.layout
    at_a = {0: prior_a[0]} if (slide and prior_a is not None) else {}
    at_c = {elim_c[0]: prior_c[0]} if (elim_c and prior_c is not None) else {}
    touch_a = {0, 1} if slide else set()
    touch_c = set(elim_c) | {j + 1 for j in elim_c} | set(cov_c)
    clash = any(j in touch_c for j in at_a) or any(j in touch_a for j in at_c)
    if at_a and at_c and set(at_a) == set(at_c):
        clash = not np.array_equal(np.asarray(at_a[0])[: L.per_step], np.asarray(prior_c[0])[: L.per_step])
    want_a = [0] if slide else []
    want_c = sorted(set(elim_c) | set(cov_c))
    if not clash:
        want = sorted(set(want_a) | set(want_c))
        if not want:
            return None, None
        lin = StepLinearization(problem, x, p, want, jacobian_at=first_estimate_point(L, x, {**at_a, **at_c}),
                                first_window=first_window, heading_transport=heading_transport, observability_constraint=oc)
        return lin, lin
    lin = (StepLinearization(problem, x, p, want_a, jacobian_at=first_estimate_point(L, x, at_a), first_window=first_window,
                             heading_transport=heading_transport, observability_constraint=oc) if want_a else None)
    lin_c = (StepLinearization(problem, x, p, want_c, jacobian_at=first_estimate_point(L, x, at_c), first_window=first_window,
                               heading_transport=heading_transport, observability_constraint=oc) if want_c else None)
    return lin, lin_c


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


def _predict(x_last: dict, incs: list, k: int, T: float) -> dict:
    """Strapdown prediction of every sensor's state from instant k to k+1 (eq. 2.4, no noise):
    ``x_last[f]`` (n_sensors, dim) for f in p, v, q, bw; ``incs`` the sensors' increments."""
    q = quat_normalize(x_last["q"])
    R = quat_to_matrix(q)
    dp = np.stack([inc.dp[k] for inc in incs])
    dv = np.stack([inc.dv[k] for inc in incs])
    dq = np.stack([inc.dq[k] for inc in incs])
    return {
        "p": x_last["p"] + T * x_last["v"] + np.einsum("sij,sj->si", R, dp) + 0.5 * T * T * GRAVITY_L,
        "v": x_last["v"] + np.einsum("sij,sj->si", R, dv) + T * GRAVITY_L,
        "q": quat_normalize(quat_mul(q, dq)),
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


#: MUMPS settings for the filter's windows (a raw ``solver_options.ipopt`` entry overrides them):
#: the approximate minimum degree ordering instead of IPOPT's automatic choice (METIS here).
#: On a 1,022-variable window the ordering is redone at every call, and AMD's is cheaper:
#: 36 against 45 ms of CPU for the same 5 iterations, the same solution to 3e-13
#: (docs/filter.md). The smoother keeps METIS, the better ordering for long horizons.
FILTER_MUMPS = {"mumps": {"mumps_pivot_order": 0}}

#: steady-state windows move their parameter vector by one instant instead of refilling it
#: (``shifted_parameters``; the full refill, ``Problem.parameters``, is the reference)
SHIFT_PARAMETERS = True


class StepClock:
    """Wall and CPU (this thread's) time of each part of each filter step, in ms."""

    PARTS = ("setup", "parameters", "warm_start", "gate", "solve", "linearisation", "arrival", "covariance",
             "bookkeeping")

    def __init__(self, n_steps: int):
        self.wall = {n: np.zeros(n_steps) for n in self.PARTS}
        self.cpu = {n: np.zeros(n_steps) for n in self.PARTS}
        self.k = 0
        self.t = self.c = 0.0

    def start(self, k: int) -> None:
        self.k, self.t, self.c = k, time.perf_counter(), time.thread_time()

    def mark(self, part: str) -> None:
        """Charge the time since the last mark to ``part``."""
        t, c = time.perf_counter(), time.thread_time()
        self.wall[part][self.k] += 1e3 * (t - self.t)
        self.cpu[part][self.k] += 1e3 * (c - self.c)
        self.t, self.c = t, c

    def summary(self, first: int, last: int) -> dict:
        """Per part, median and mean over the steps ``first`` .. ``last - 1`` (the steady state
        after the growing windows): ``{"steps": n, "wall_ms": {part: [median, mean]}, "cpu_ms": ...}``;
        ``cpu_p99_ms``: per part the 99th percentile; ``cpu_step_ms``: the whole step's CPU
        (the sum of its parts), [median, mean, p99]."""
        ok = last > first

        def stats(d):
            return {n: [float(np.median(v[first:last])), float(np.mean(v[first:last]))] if ok else [np.nan, np.nan]
                    for n, v in d.items()}
        step = sum(v[first:last] for v in self.cpu.values()) if ok else np.zeros(0)
        return {"steps": max(last - first, 0), "wall_ms": stats(self.wall), "cpu_ms": stats(self.cpu),
                "cpu_p99_ms": {n: float(np.percentile(v[first:last], 99)) if ok else np.nan for n, v in self.cpu.items()},
                "cpu_step_ms": [float(np.median(step)), float(np.mean(step)), float(np.percentile(step, 99))] if ok
                else [np.nan] * 3}


def run_filter(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None, codegen=None,
               start=None) -> Estimate:
    """The filter over the preprocessed session (module docstring). ``start``
    (``filter_calibration.FilterStart``): the recursion begins at instant ``start.k`` from the
    given window, arrival prior and covariance prior (the instants before it are reported as
    given); None: from instant 0 with the initialisation priors."""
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
    cap = cfg.filter_iteration_cap  # the real-time iteration's steps per window (None: to tolerance)
    sopt = dataclasses.replace(
        cfg.solver_options,
        max_iter=cfg.filter_max_iter if cap is None else min(cap, cfg.filter_max_iter),
        tol=cfg.filter_tol,
        acceptable_tol=max(cfg.filter_tol, cfg.solver_options.acceptable_tol),
        ipopt={"acceptable_iter": 1, **FILTER_MUMPS.get(cfg.solver_options.linear_solver, {}), **cfg.solver_options.ipopt},
        max_time_s=0.0,
    )
    cache: dict = {}
    cg_built: dict = {}
    shifters: dict = {}  # (n, arrival) -> ShiftedParameters (None: refilled in full)

    def get(n: int, arrival: bool):
        key = (n, arrival)
        if key not in cache:
            spec = make_spec(sensor_segments, chain, n, cfg, has_gnss, antenna_segment, arrival_prior=arrival,
                             robust_irls=True)
            prob, rep = prepare_problem(spec, codegen)
            for name in rep.get("built", {}):
                cg_built[name] = rep["built"][name]
            prob.set_lever_arm(antenna_lever_arm(session, pre, spec, cfg))
            solver = make_solver(prob.nlp, sopt, f"filter_{n}_{int(arrival)}")
            if cap is not None and hasattr(solver, "real_time"):  # the Gauss-Newton backend
                solver.real_time = cap
            cache[key] = (prob, solver)
            if arrival and SHIFT_PARAMETERS:
                sh = ShiftedParameters(prob)
                shifters[key] = sh if sh.ok else None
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
    incs = [pre.increments[sn] for sn in sensors]
    est = {s: {"p": np.zeros((K1, 3)), "v": np.zeros((K1, 3)), "q": np.zeros((K1, 4)), "bw": np.zeros((K1, 3))} for s in sensors}
    ba_out = {s: np.zeros(3) for s in sensors}
    latency = np.zeros(K1)
    iters = np.zeros(K1, dtype=int)
    statuses: list[str] = []
    n_bad = 0
    n_cap = 0  # steps stopped by the iteration limit with their constraints met (not converged to tol)
    worst_status = "Solve_Succeeded"
    arrival = None
    run_prior = None
    covariance = cfg.filter_covariance and "pelvis" in sensor_segments.values()
    cov_sensor = next((n_ for n_, seg in sensor_segments.items() if seg == "pelvis"), None)
    cov_p = np.full((K1, 3, 3), np.nan)
    cov_h = np.full(K1, np.nan)
    markov = spec1.gnss_error == "markov"
    ht = cfg.filter_heading_transport
    fej = cfg.filter_first_estimates
    oc = cfg.filter_observability_constraint
    gauge: list = []  # (k, the arrival prior's information along the unobserved directions)
    cov_fix = np.full((K1, 3, 3), np.nan)  # markov: pelvis + GNSS error state (the gate's)
    if markov:
        gm = gnss_error_params(cfg.sigmas, T)
        gm_a = np.array([gm["a_hor"], gm["a_hor"], gm["a_vert"]])
    x_prev = None
    prev_layout = None
    s_prev = 0
    p_prev = prob_prev = None  # the previous step's parameter vector and problem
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
    clock = StepClock(K1)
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

    k_begin = n_first - 1
    if start is not None:  # the recursion begins at start.k (filter_calibration)
        k_begin = int(start.k)
        for sn in sensors:
            for f in ("p", "v", "q", "bw"):
                est[sn][f][:k_begin] = start.states[sn][f][:k_begin]
            ba_out[sn] = np.asarray(start.ba[sn], float)
            if sn in h_latest:
                h_latest[sn][:k_begin] = start.states[sn]["p"][:k_begin, 2]
        s_prev = int(start.window_start)
        prev_layout = get(k_begin - s_prev, s_prev > 0)[0].layout
        x_prev = prev_layout.pack(start.window)
        arrival, run_prior = start.arrival, start.run_prior
        rejected.update(start.rejected)
        before = [k_ for k_ in gnss_at if k_ < k_begin and k_ not in rejected]
        last_fix_k = max(before) if before else 0
        latency[:k_begin] = np.nan
    for k in range(k_begin, K1):
        t0 = time.perf_counter()
        clock.start(k)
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
        clock.mark("setup")
        anchors = height_anchor()
        shifter = shifters.get((n, use_arrival))
        if shifter is not None and anchors is None and p_prev is not None and prob is prob_prev and s == s_prev + 1:
            # the steady state: the previous vector moved by one instant (shifted_parameters)
            if not shifter.has_tail(k):
                k0c = min(k - 1, K1 - n)
                shifter.tails(prob.parameters(pre, cfg, dims, k0=k0c, init_prior=priors, arrival=arrival,
                                              gnss_rejected=rejected), k0c)
            p = shifter.shift(p_prev, k, arrival)
        else:
            p = prob.parameters(pre, cfg, dims, k0=s, init_prior=priors, arrival=arrival if use_arrival else None,
                                gnss_rejected=rejected, height_anchor=anchors)
        clock.mark("parameters")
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
            pred = _predict({f: np.stack([st_prev[sn][f][-1] for sn in sensors]) for f in ("p", "v", "q", "bw")},
                            incs, k - 1, T)
            for i, sn in enumerate(sensors):
                d = st_prev[sn]
                states[sn] = {f: np.vstack([d[f][shift:], pred[f][i][None, :]]) for f in ("p", "v", "q", "bw")}
                states[sn]["ba"] = d["ba"]
            x0 = prob.layout.pack(states)
        clock.mark("warm_start")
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
        clock.mark("gate")
        x, lam_g, lam_x, stats = run(solver, prob.nlp, x0, p, cost_terms=False)
        clock.mark("solve")
        # a step stopped by the iteration limit is kept when its constraints are met; under the
        # real-time iteration (``filter_iterations`` an integer) the cap is the scheme, and its
        # iterate is the estimate whatever its residual violation (reported: max_violation)
        at_cap = stats.status == "Maximum_Iterations_Exceeded"
        ok = stats.converged or (at_cap and (cap is not None or stats.max_violation < 1e-6))
        if not ok:
            n_bad += 1
            worst_status = stats.status
        elif not stats.converged:
            n_cap += 1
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
        # one batched linearisation of the factors of the instants eliminated at this step:
        # the window's first (the next window's arrival prior) and, for the covariance
        # recursion, its last two
        slide = k + 1 < K1 and max(0, k + 1 - Lw) == s + 1
        jl = n - 1
        want = ([0] if slide else []) + (([jl - 1] if k > 0 else []) + [jl] if covariance else [])
        clock.mark("bookkeeping")
        if fej:
            # first-estimate Jacobians: each instant eliminated with a prior is linearised at
            # that prior's own point (module docstring, "Heading")
            pr_c = run_prior if run_prior is not None or jl - 1 != 0 else (arrival if use_arrival else None)
            lin, lin_c = first_estimate_linearizations(
                prob, x, p, arrival if (slide and use_arrival) else None, pr_c if (covariance and k > 0) else None,
                slide, [jl - 1] if covariance and k > 0 else [], [jl] if covariance else [], not use_arrival, ht, oc)
        else:
            lin = (StepLinearization(prob, x, p, want, first_window=not use_arrival, heading_transport=ht,
                                     observability_constraint=oc) if want else None)
            lin_c = lin
        clock.mark("linearisation")
        # the next window slides: marginalise this window's first state
        if slide:
            arrival = lin.eliminate(0, lin.own_prior())
            gauge.append((k, gauge_information(prob.layout, arrival)))
        clock.mark("arrival")
        if covariance:
            # a one-step recursion on the filter's own estimates: the prior on x_k from
            # everything before k, then the factors at k (module docstring)
            if k == 1:
                cov0 = StepLinearization(prob, x, p, [0], heading_transport=ht, observability_constraint=oc).covariance(0, None)
                cov_p[0], cov_h[0] = pelvis_covariance(cov0, sensors, st[cov_sensor]["q"][0], pre.mounts[cov_sensor], cov_sensor)
            if k > 0:
                run_prior = lin_c.eliminate(jl - 1, _prior_at(lin_c, jl - 1, run_prior))
            cov = lin_c.covariance(jl, run_prior)
            cpos, hvar = pelvis_covariance(cov, sensors, st[cov_sensor]["q"][-1], pre.mounts[cov_sensor], cov_sensor)
            if markov:
                cov_fix[k] = fix_covariance(cov, sensors, st[cov_sensor]["q"][-1], pre.mounts[cov_sensor], cov_sensor)
            cov_p[k] = cpos
            cov_h[k] = hvar
        clock.mark("covariance")
        x_prev = x
        prev_layout = prob.layout
        s_prev = s
        p_prev, prob_prev = p, prob
        latency[k] = 1e3 * (time.perf_counter() - t0)
        clock.mark("bookkeeping")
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
        extra={"window": Lw, "steps": K1, "steps_not_converged": n_bad,
               # steps stopped by the iteration limit (the real-time iteration's cap, or
               # filter_max_iter) with the constraints met: their estimate is the iterate, not
               # converged to filter_tol, and not counted in steps_not_converged
               "steps_at_cap": n_cap, "filter_iterations": cfg.filter_iterations,
               "median_iterations": float(np.median(iters[k_begin:])) if K1 > k_begin else float("nan"),
               "step_breakdown": clock.summary(max(Lw + 1, k_begin), K1),
               "arrival_gauge": gauge_summary(gauge, pre.t_s)},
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
