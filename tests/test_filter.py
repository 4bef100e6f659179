"""The moving-window filter: smoother equivalence, causality, the arrival cost."""

import numpy as np
import pytest
import scipy.linalg

from gnssmocap import api
from gnssmocap.estimator.filter import marginal_information, marginalize_first
from gnssmocap.sim import SimConfig, simulate


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = tmp_path_factory.mktemp("f") / "walk.h5"
    api.save_session(simulate(SimConfig(ideal_subject=True, scenario="walking", seed=7, still_s=3.0, duration_s=8.0)), path)
    return api.load_session(path)


@pytest.fixture(scope="module")
def shorter(tmp_path_factory):
    """7 s (3 s still, then walking: the simulator's shortest walk). A window as long as the
    recording makes every filter step a smoother of up to the whole recording, so the test's
    cost grows with the square of the duration."""
    path = tmp_path_factory.mktemp("f7") / "walk7.h5"
    api.save_session(simulate(SimConfig(ideal_subject=True, scenario="walking", seed=7, still_s=3.0, duration_s=7.0)), path)
    return api.load_session(path)


@pytest.mark.slow
def test_window_as_long_as_the_recording_reproduces_the_smoother(shorter):
    # both converged tightly (with the robust terms' IRLS Hessian the default tolerance leaves
    # ~1e-4 m between two solutions of the same problem)
    # the stance-height prior is the one term whose filter form differs by design (against the
    # filter's earlier estimate of the previous stance, docs/foot-terms.md): off in both
    base = api.EstimatorConfig().with_terms(stance_height="off")
    sm = api.estimate(shorter, base.replace(solver_options=api.SolverOptions(tol=1e-10, acceptable_tol=1e-10)))
    K = len(sm.t_s)
    cfg = base.replace(solver="filter", window=K - 1, filter_max_iter=200, filter_tol=1e-8)
    fi = api.estimate(shorter, cfg)
    assert fi.solver == "filter" and fi.converged
    # the last window is the whole recording: its last state is the smoother's last state
    for seg in ("pelvis", "foot_l", "lower_leg_r"):
        assert np.allclose(fi.segments[seg].p_L[-1], sm.segments[seg].p_L[-1], atol=1e-5), seg
        assert np.allclose(np.abs(fi.segments[seg].q_L[-1] @ sm.segments[seg].q_L[-1]), 1.0, atol=1e-9)
    assert len(fi.step_latency_ms) == K


@pytest.mark.slow
def test_filter_is_causal(short):
    cfg = api.EstimatorConfig(solver="filter", window=5)
    ref = api.estimate(short, cfg)
    # per-step covariance of the pelvis position and heading: symmetric positive definite,
    # shrinking from the first-fix prior as GNSS epochs arrive
    P = ref.covariance["pelvis_p_L"]
    assert P.shape == (len(ref.t_s), 3, 3) and np.allclose(P, np.transpose(P, (0, 2, 1)))
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.trace(P[-1]) < 0.5 * np.trace(P[0])
    assert np.all(ref.covariance["pelvis_heading_var_rad2"] > 0)
    k = 40
    t_cut = ref.t_s[k] + 0.2  # beyond the stance detector's half window and the interpolation stencil
    changed = api.load_session(short.source_path)
    for st in changed.imus.values():
        late = st.t_s > t_cut
        st.acc_S[late] += 3.0
        st.gyr_S[late] += 0.5
    g = changed.gnss
    late = g.t_s + changed.clock_offset(g.clock) > t_cut
    g.lat_deg[late] += 1e-4
    est = api.estimate(changed, cfg)
    # up to k the filter sees the same data: the estimates agree to the solver's tolerance
    # (each step stops at filter_tol; IPOPT's iterates are not bit-reproducible across
    # processes' histories), while the perturbation moves later estimates by metres
    for seg in ("pelvis", "foot_r"):
        d = np.abs(est.segments[seg].p_L - ref.segments[seg].p_L).max(axis=1)
        assert np.all(d[: k + 1] < 1e-4), (seg, int(np.argmax(d > 1e-4)))
        assert d[-5:].max() > 1e-2
    # the same perturbation changes a smoother's estimate at k: the check has teeth
    sm_ref = api.estimate(short, api.EstimatorConfig())
    sm = api.estimate(changed, api.EstimatorConfig())
    assert np.abs(sm.segments["pelvis"].p_L[: k + 1] - sm_ref.segments["pelvis"].p_L[: k + 1]).max() > 1e-2


def test_marginal_prior_equals_posterior_block_linear_gaussian():
    """x0 -> x1 -> x2 linear-Gaussian chain with an equality constraint on x0."""
    rng = np.random.default_rng(0)
    n = 4
    F = rng.normal(size=(n, n))
    H0 = rng.normal(size=(3, n))
    A0 = rng.normal(size=(1, n))
    # factors touching x0: prior on x0, dynamics x0 -> x1 (weights), measurement of x0
    J_prior = np.hstack([np.eye(n), np.zeros((n, 2 * n))]) * 2.0
    J_dyn01 = np.hstack([-F, np.eye(n), np.zeros((n, n))]) * 3.0
    J_meas0 = np.hstack([H0, np.zeros((3, 2 * n))])
    # factors not touching x0
    J_dyn12 = np.hstack([np.zeros((n, n)), -F, np.eye(n)]) * 3.0
    J_meas2 = np.hstack([np.zeros((2, 2 * n)), rng.normal(size=(2, n))])
    dropped = np.vstack([J_prior, J_dyn01, J_meas0])
    kept = np.vstack([J_dyn12, J_meas2])
    # the arrival prior on (x1, x2) from the dropped factors (x2 untouched by them)
    Lm, _ = marginal_information(dropped.T @ dropped, A0, n)
    # full posterior over (x0, x1, x2) with the constraint, marginalised by covariance
    Afull = np.hstack([A0, np.zeros((1, 2 * n))])
    N = scipy.linalg.null_space(Afull)
    Lam = (np.vstack([dropped, kept])).T @ np.vstack([dropped, kept])
    cov = N @ np.linalg.inv(N.T @ Lam @ N) @ N.T
    post_info_12 = np.linalg.inv(cov[n:, n:])
    # the linear term: with residual offsets r, the window [x1, x2] with the arrival prior
    # (information Lm, gradient gm at d = 0) has the full problem's posterior mean
    r_d = rng.normal(size=dropped.shape[0])
    r_k = rng.normal(size=kept.shape[0])
    Lm2, gm = marginal_information(dropped.T @ dropped, A0, n, g=dropped.T @ r_d)
    K = kept[:, n:]
    mean_window = np.linalg.solve(Lm2 + K.T @ K, -(gm + K.T @ r_k))
    Jall = np.vstack([dropped, kept])
    xi = np.linalg.lstsq(Jall @ N, -np.concatenate([r_d, r_k]), rcond=None)[0]
    assert np.allclose(mean_window, (N @ xi)[n:], atol=1e-9)
    assert np.allclose(Lm + kept[:, n:].T @ kept[:, n:], post_info_12, rtol=1e-9, atol=1e-8)


@pytest.mark.slow
def test_arrival_prior_reproduces_the_longer_window(short):
    """Window [0..n] vs marginalising x_0 and solving [1..n] with the arrival prior."""
    from gnssmocap.estimator.estimate import antenna_lever_arm, initial_priors
    from gnssmocap.estimator.initial_guess import initial_guess
    from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
    from gnssmocap.estimator.problem import Problem, make_spec
    from gnssmocap.estimator.solve import make_solver, run
    from gnssmocap.models.body import BodyDimensions

    cfg = api.EstimatorConfig()
    pre = preprocess(short, PreprocessConfig(use_given_contacts=False))
    dims = BodyDimensions.from_height(short.subject.height_m)
    seg = {s: short.imus[s].segment for s in pre.sensors}

    def prob(n, arrival):
        spec = make_spec(seg, "full", n, cfg, True, "pelvis", arrival_prior=arrival)
        pr = Problem(spec)
        pr.set_lever_arm(antenna_lever_arm(short, pre, spec, cfg))
        return pr

    n = 25
    k0 = 30
    full = prob(n + 1, False)
    priors, p0 = initial_priors(pre, full.spec, cfg, full._lever_S)
    # a window starting at k0 with the init priors placed there (a fixed first-state prior)
    p_full = full.parameters(pre, cfg, dims, k0=k0, init_prior=priors)
    x0 = initial_guess(pre, full.spec, full.layout, dims, p0, full._lever_S, True, k0=k0)
    x_full, *_, st = run(make_solver(full.nlp, cfg.solver_options), full.nlp, x0, p_full)
    assert st.converged
    two = prob(2, False)
    p_two = two.parameters(pre, cfg, dims, k0=k0, init_prior=priors)
    x_two0 = np.concatenate([x_full[: 2 * full.layout.per_step], x_full[full.layout.ba_off :]])
    x_two, *_ = run(make_solver(two.nlp, cfg.solver_options), two.nlp, x_two0, p_two)
    arrival = marginalize_first(two, x_two, p_two, drop_ba_priors=True)
    rest = prob(n, True)
    p_rest = rest.parameters(pre, cfg, dims, k0=k0 + 1, arrival=arrival)
    guess = np.concatenate([x_full[full.layout.per_step : full.layout.ba_off], x_full[full.layout.ba_off :]])
    x_rest, *_, st2 = run(make_solver(rest.nlp, cfg.solver_options), rest.nlp, guess, p_rest)
    assert st2.converged
    a = rest.layout.unpack(x_rest)
    b = full.layout.unpack(x_full)
    # the last state (far from the marginalised one) agrees closely; the linearisation of
    # the dropped factors at the two-instant window's solution is the only approximation
    for s in ("pelvis", "foot_l"):
        assert np.abs(a[s]["p"][-1] - b[s]["p"][-1]).max() < 0.02, s


def _turn(z: np.ndarray, ns: int, psi: float) -> np.ndarray:
    """The instant state z (per sensor p, v, q, bw; then extras) turned by psi about the
    vertical through the first sensor's position."""
    from gnssmocap.models.rotations import quat_mul

    c, s = np.cos(psi), np.sin(psi)
    G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    qg = np.array([np.cos(psi / 2), 0.0, 0.0, np.sin(psi / 2)])
    out = z.copy()
    p0 = z[0:3].copy()
    for i in range(ns):
        o = 13 * i
        out[o : o + 3] = p0 + G @ (z[o : o + 3] - p0)
        out[o + 3 : o + 6] = G @ z[o + 3 : o + 6]
        out[o + 6 : o + 10] = quat_mul(qg, z[o + 6 : o + 10])
    return out


def test_heading_direction_is_the_turn_of_the_whole_body():
    """u of ``heading_direction`` is the derivative of turning every sensor about the vertical,
    in the tangent coordinates the marginalisation uses (right perturbations of q)."""
    from types import SimpleNamespace

    from gnssmocap.estimator.filter import heading_direction
    from gnssmocap.models.rotations import quat_mul, quat_normalize

    rng = np.random.default_rng(3)
    ns, ne = 3, 3
    z = np.concatenate([np.r_[rng.normal(size=3) * 5, rng.normal(size=3), quat_normalize(rng.normal(size=4)),
                              rng.normal(size=3) * 1e-3] for _ in range(ns)] + [rng.normal(size=ne)])
    lay = SimpleNamespace(sensors=("a", "b", "c"), extra_step=ne)
    u = heading_direction(lay, z)
    h = 1e-6
    zp, zm = _turn(z, ns, h), _turn(z, ns, -h)
    for i in range(ns):
        o, r = 13 * i, 12 * i
        assert np.allclose((zp[o : o + 6] - zm[o : o + 6]) / (2 * h), u[r : r + 6], atol=1e-6)
        q = z[o + 6 : o + 10]
        dq = quat_mul(np.r_[q[0], -q[1:]], zp[o + 6 : o + 10])  # q^* ⊗ q(turned): Exp(dtheta)
        assert np.allclose(2 * dq[1:] / h, u[r + 6 : r + 9], atol=1e-5)
        assert np.allclose(u[r + 9 : r + 12], 0.0)
    assert np.allclose(u[12 * ns :], 0.0)  # the GNSS error lives in L, not on the body
    # about another vertical axis: the same turn plus a translation of every position
    c = np.array([10.0, -4.0, 1.0])
    uc = heading_direction(lay, z, c)
    for i in range(ns):
        r = 12 * i
        assert np.allclose(uc[r : r + 3] - u[r : r + 3], np.cross([0.0, 0.0, 1.0], z[0:3] - c))
        assert np.allclose(uc[r + 3 : r + 12], u[r + 3 : r + 12])


def test_transport_heading_maps_the_heading_direction_and_nothing_else():
    from gnssmocap.estimator.filter import transport_heading

    rng = np.random.default_rng(4)
    B = np.eye(6) + 0.1 * rng.normal(size=(6, 6))
    u_now, u_prior = rng.normal(size=6), rng.normal(size=6)
    Bt = transport_heading(B, u_prior, u_now)
    assert np.allclose(Bt @ u_now, u_prior)
    w = rng.normal(size=6)
    w -= (w @ u_now) / (u_now @ u_now) * u_now
    assert np.allclose(Bt @ w, B @ w)
    # so a prior with no information along its own heading direction gives none along the
    # current one, however far the two linearisation points are apart
    Lam = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    Lam = Lam - np.outer(Lam @ u_prior, Lam @ u_prior) / (u_prior @ Lam @ u_prior)
    assert abs(u_now @ (Bt.T @ Lam @ Bt) @ u_now) < 1e-9
    assert abs(u_now @ (B.T @ Lam @ B) @ u_now) > 1e-3


@pytest.mark.slow
def test_without_fixes_the_heading_gains_no_information_through_walking():
    """Contacts only: nothing observes the heading beyond the initial-orientation priors, so
    the filter's reported pelvis heading sigma must stay above theirs on the whole body's turn,
    ``init_heading_deg / sqrt(sensors)`` (walking only ties the sensors' headings together),
    while with the plain linearisation it fell from 3.8 to ~0.8 deg within 3 s."""
    s = simulate(SimConfig(scenario="walking", seed=1, still_s=5.0, duration_s=14.0))
    cfg = api.EstimatorConfig(solver="filter", filter_heading_transport=True).with_terms(gnss_position=False,
                                                                                      gnss_velocity=False)
    est = api.estimate(s, cfg)
    sig = np.sqrt(est.covariance["pelvis_heading_var_rad2"])
    floor = np.radians(cfg.sigmas.init_heading_deg) / np.sqrt(len(s.imus))
    walking = sig[est.t_s > 7.0].min()
    assert walking > 0.95 * floor, (np.degrees(floor), np.degrees(walking))


@pytest.fixture(scope="module")
def gauge_window():
    """A three-instant window during walking (contacts only, no fixes) at the initial guess
    (not a solution: its residuals are not zero), a prior on its first instant linearised at
    another point (the velocities 0.3 m/s off), and what the elimination needs."""
    return walking_window(gnss=False)


def walking_window(gnss: bool):
    """``gauge_window``'s window, with the receiver's fixes and velocities (``gnss``) or
    without them: ``(prob, pre, cfg, dims, k0, priors, x, z_bar)``."""
    from gnssmocap.estimator.estimate import antenna_lever_arm, initial_priors
    from gnssmocap.estimator.initial_guess import initial_guess
    from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
    from gnssmocap.estimator.problem import Problem, make_spec
    from gnssmocap.models.body import BodyDimensions

    s = simulate(SimConfig(scenario="walking", seed=1, still_s=3.0, duration_s=7.0))
    cfg = api.EstimatorConfig(solver="filter")
    if not gnss:
        cfg = cfg.with_terms(gnss_position=False, gnss_velocity=False)
    pre = preprocess(s, PreprocessConfig(use_given_contacts=False))
    dims = BodyDimensions.from_height(s.subject.height_m)
    seg = {n: s.imus[n].segment for n in pre.sensors}
    spec = make_spec(seg, "full", 3, cfg, gnss, "pelvis" if gnss else None, arrival_prior=True)
    prob = Problem(spec)
    prob.set_lever_arm(antenna_lever_arm(s, pre, spec, cfg))
    priors, p0 = initial_priors(pre, spec, cfg, prob._lever_S)
    k0 = 45  # 4.5 s: walking
    x = initial_guess(pre, spec, prob.layout, dims, p0, prob._lever_S, True, k0=k0)
    L = prob.layout
    rng = np.random.default_rng(5)
    z_bar = np.concatenate([x[L.step_idx(0)], x[np.concatenate([L.idx(n, "ba") for n in L.sensors])]])
    for i in range(len(L.sensors)):
        z_bar[13 * i + 3 : 13 * i + 6] += 0.3 * rng.normal(size=3)
    return prob, pre, cfg, dims, k0, priors, x, z_bar


def _gauge_prior(prob, z_bar, gauge_info):
    """A prior (x-space) at z_bar with information 1e4 on every tangent direction but the
    gauge directions, and ``gauge_info`` (3x3) along them."""
    from gnssmocap.estimator.elimination import error_map, gauge_directions

    L = prob.layout
    ns = len(L.sensors)
    n0 = 12 * ns + L.extra_step
    n = n0 + 3 * ns
    U = np.zeros((n, 3))
    U[:n0] = gauge_directions(L, z_bar, np.zeros(3))
    Ui = U @ np.linalg.inv(U.T @ U)
    Lam = 1e4 * (np.eye(n) - Ui @ U.T) + Ui @ gauge_info @ Ui.T
    P = error_map(z_bar, ns, L.extra_step)
    return z_bar, np.zeros(len(z_bar)), P.T @ Lam @ P


def test_first_estimate_jacobians_add_no_information_along_the_unobserved_directions(gauge_window):
    """Without fixes nothing observes a turn of the whole body about the vertical or a
    horizontal shift. Eliminating an instant whose prior was linearised elsewhere must not give
    the next instant more information along them than the prior had (Loewner order, in the
    three together): the plain linearisation does (the prior's null directions are not the
    current ones, and the Gauss-Newton information of turning residuals is |z x r|^2), the
    first-estimate Jacobians with the observability constraint do not."""
    from gnssmocap.estimator.elimination import StepLinearization, gauge_information
    from gnssmocap.estimator.filter import first_estimate_point

    prob, pre, cfg, dims, k0, priors, x, z_bar = gauge_window
    G_in = np.diag([365.0, 0.25, 0.25])  # the initial priors': 8 deg on 7 sensors, 2 m
    prior = _gauge_prior(prob, z_bar, G_in)
    assert np.allclose(gauge_information(prob.layout, prior), G_in, rtol=1e-6)
    p = prob.parameters(pre, cfg, dims, k0=k0, init_prior=priors, arrival=prior)
    W = np.diag(1.0 / np.sqrt(np.diag(G_in)))

    def ratio(**kw):
        lin = StepLinearization(prob, x, p, [0], **kw)
        G_out = gauge_information(prob.layout, lin.eliminate(0, lin.own_prior()))
        return float(np.linalg.eigvalsh(W @ G_out @ W).max())

    x_fe = first_estimate_point(prob.layout, x, {0: z_bar})
    consistent = ratio(jacobian_at=x_fe, observability_constraint=True)
    plain = ratio()
    # (1e-3: round-off of a Schur complement whose other directions are ~1e10 stiffer; 8e-5 measured)
    assert consistent < 1.0 + 1e-3, consistent
    assert plain > 2.0, plain  # what the filter did before (would fail with the fix)
    # either half alone leaves part of it: the prior's point, or the turning residuals
    halves = ratio(jacobian_at=x_fe), ratio(observability_constraint=True)
    assert min(halves) > 1.0 + 1e-2, halves


@pytest.mark.slow
def test_without_fixes_the_arrival_keeps_the_priors_information_on_heading_and_position():
    """Contacts only, through the start of walking: with first-estimate Jacobians and the
    observability constraint, the filter's arrival chain holds no more information on the
    whole body's turn and horizontal shift than the first arrival (the initial priors):
    ``stats.extra["arrival_gauge"]["max_ratio"]`` (measured 1.001; the plain linearisation
    28.6 on this walk, its heading information 365 -> 10,300 /rad^2), and the reported heading
    sigma stays at the priors'."""
    s = simulate(SimConfig(scenario="walking", seed=1, still_s=5.0, duration_s=14.0))
    cfg = api.EstimatorConfig(solver="filter", filter_first_estimates=True, filter_observability_constraint=True)
    est = api.estimate(s, cfg.with_terms(gnss_position=False, gnss_velocity=False))
    g = est.stats.extra["arrival_gauge"]
    assert g["max_ratio"] < 1.01, g
    sig = np.sqrt(est.covariance["pelvis_heading_var_rad2"])
    floor = np.radians(cfg.sigmas.init_heading_deg) / np.sqrt(len(s.imus))
    assert sig[est.t_s > 7.0].min() > 0.95 * floor


@pytest.mark.parametrize("window", [1, 2])
def test_first_estimates_on_short_windows(window):
    """Windows of one and two steps, where the arrival chain's and the covariance recursion's
    eliminated instants meet (window 1: both eliminate instant 0 at the same point, one
    linearisation; window 2: the covariance's eliminated instant is the arrival's neighbour,
    two): without fixes the arrival keeps the priors' information on heading and position
    (measured 1.012 / 1.003; the plain linearisation 81 / 75 on this walk. The ~1 % is a rise over a
    few steps of walking, not traced)."""
    s = simulate(SimConfig(scenario="walking", seed=2, still_s=3.0, duration_s=7.0))
    cfg = api.EstimatorConfig(solver="filter", window=window, filter_first_estimates=True,
                              filter_observability_constraint=True).with_terms(gnss_position=False, gnss_velocity=False)
    est = api.estimate(s, cfg)
    assert est.stats.extra["arrival_gauge"]["max_ratio"] < 1.05, est.stats.extra["arrival_gauge"]
    assert np.all(np.isfinite(est.covariance["pelvis_heading_var_rad2"][1:]))
