"""The windowed smoother: seams that carry the past exactly (on consistent data the windows
reproduce the full solve), the batched seam elimination against the per-instant reference
(tests/reference_elimination.py),
honest non-convergence, the later sweeps' skipped windows (``resolve_tol``), and the refusals."""

from dataclasses import replace

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator import estimate as E
from gnssmocap.estimator.elimination import StepLinearization, null_space
from gnssmocap.estimator.config import EstimatorConfig, SmootherWindows, SolverOptions
from gnssmocap.estimator.preprocess import preprocess
from gnssmocap.estimator.layout import Layout
from gnssmocap.estimator.windowed import (last_sweep_move, marginalize_span, meet_neighbour, prior_step,
                                         slice_preprocessed, use_windows, window_bounds)
from gnssmocap.models.body import BodyDimensions
from gnssmocap.sim import SimConfig, simulate
from reference_elimination import covariance_at as reference_covariance_at
from reference_elimination import linearize_instant, marginalize_instant

#: 3.5 s windows overlapping by 1.5 s: five windows over a 12 s session
SMALL = SmootherWindows(above_s=1.0, length_s=3.5, overlap_s=1.5)
#: ... every window solved in every sweep (``resolve_tol = 0``): for the tests that compare
#: solves one for one, or estimates to tighter than a skipped solve's effect
SMALL_EVERY = replace(SMALL, resolve_tol=0.0)


@pytest.fixture(scope="module")
def noise_free(tmp_path_factory):
    path = tmp_path_factory.mktemp("win") / "walk-nf.h5"
    api.save_session(simulate(SimConfig(ideal_subject=True, scenario="walking", seed=3, noise_free=True, still_s=4.0,
                                        duration_s=12.0)), path)
    return api.load_session(path)


def test_window_bounds_cover_the_recording_with_the_overlap():
    for n, length, ov in [(301, 35, 15), (100, 40, 10), (41, 40, 10), (1000, 120, 40)]:
        b = window_bounds(n, length, ov)
        assert b[0][0] == 0 and b[-1][1] == n
        for (s0, e0), (s1, e1) in zip(b[:-1], b[1:]):
            assert e0 - s0 == length
            assert s1 == e0 - ov  # the seam: the next window starts `overlap` before this one ends
        assert b[-1][1] - b[-1][0] >= ov  # no sliver at the end
    with pytest.raises(ValueError):
        window_bounds(100, 10, 10)


def test_windows_chosen_by_horizon():
    cfg = EstimatorConfig(smoother_windows=SmootherWindows(above_s=600.0))
    assert not use_windows(cfg, 6001, 0.1) and use_windows(cfg, 6002, 0.1)
    assert not use_windows(EstimatorConfig(smoother_windows=SmootherWindows(above_s=0.0)), 10**6, 0.1)
    with pytest.raises(InputError):
        SmootherWindows(length_s=10.0, overlap_s=10.0)


def test_windows_on_consistent_data_reproduce_the_full_solve(noise_free):
    """Noise-free data: the full solve sits at the truth and so must every window, provided its
    seam prior carries the earlier instants' information about the seam state (a prior centred
    one step off, or missing, moves or frees the windows after it by decimetres)."""
    full = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=SmootherWindows(above_s=0.0)))
    win = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=SMALL))
    assert full.converged and win.converged, (full.stats.status, win.stats.status)
    assert len(win.stats.extra["windows"]) >= 4
    assert win.t_s.shape == full.t_s.shape
    for seg in ("pelvis", "foot_l", "foot_r"):
        d = np.linalg.norm(full.segments[seg].p_L - win.segments[seg].p_L, axis=1)
        assert d.max() < 0.01, (seg, d.max())
    assert win.stats.max_violation < 1e-6
    assert any("overlapping windows" in line for line in win.log)
    # the stance-height pairs across a seam are carried by its prior, and the log says so
    assert any("stance-height pairs across the seams carried" in line for line in win.log)
    assert len(win.stats.extra["seam_jump_v_m"]) == len(win.stats.extra["windows"]) - 1
    assert max(win.stats.extra["seam_jump_v_m"]) < 0.01
    assert not win.suspect
    # a step of the windows' level at a seam beyond consistency.seam_jump_max_m: suspect, and why
    cfg = EstimatorConfig(gnss_rule="exact", smoother_windows=SMALL)
    _, seg, _ = E.resolve_sensor_set(noise_free, cfg.sensor_set)
    pre = preprocess(noise_free, E.preprocess_config(cfg, seg))
    win.stats.extra["seam_jump_v_m"] = [0.0, 1.5 * cfg.consistency.seam_jump_max_m]
    E.check_consistency(win, pre, cfg)
    assert win.suspect and "step by" in win.suspect_reason and "at a seam" in win.suspect_reason
    win.stats.extra["seam_jump_v_m"] = [0.0, 0.5 * cfg.consistency.seam_jump_max_m]
    E.check_consistency(win, pre, cfg)
    assert not win.suspect
    # sweeps that still move a window beyond consistency.sweep_move_max_m: suspect, and why
    if SMALL.sweeps > 1:
        assert 0 <= win.stats.extra["last_sweep_move_m"] < 0.01
    win.stats.extra["last_sweep_move_m"] = 1.5 * cfg.consistency.sweep_move_max_m
    E.check_consistency(win, pre, cfg)
    assert win.suspect and "had not settled" in win.suspect_reason
    win.stats.extra["last_sweep_move_m"] = 0.5 * cfg.consistency.sweep_move_max_m
    E.check_consistency(win, pre, cfg)
    assert not win.suspect


def test_last_sweep_move_is_the_last_sweeps_largest_solved_change():
    resolves = [[1, 0, 5.0, 0.4], [1, 1, 3.0, 0.2], [2, 1, 0.5, 0.03], [2, 0, 0.001, None], [2, 2, 0.7, 0.05]]
    assert last_sweep_move(resolves, 3) == 0.05  # sweep index 2; the skipped window counts as no change
    assert last_sweep_move(resolves, 2) == 0.4
    assert last_sweep_move([[1, 0, 0.001, None]], 2) == 0.0  # every window skipped: settled


def test_batched_seam_elimination_equals_the_filter_chain(noise_free):
    cfg = EstimatorConfig()
    set_name, seg, chain = E.resolve_sensor_set(noise_free, cfg.sensor_set)
    pre = preprocess(noise_free, E.preprocess_config(cfg, seg))
    dims = BodyDimensions.from_height(noise_free.subject.height_m, noise_free.subject.segment_lengths_m or None)
    keep = {}
    E.run_smoother(noise_free, slice_preprocessed(pre, 0, 40), cfg, dims, set_name, seg, chain, keep=keep)
    prob, x, p = keep["problem"], keep["x"], keep["p"]
    prior, _, _ = marginalize_span(prob, x, p, 6, first_window=True)
    ref = None
    for j in range(6):
        ref = marginalize_instant(prob, x, p, j, ref, drop_ba_priors=(j == 0))
    np.testing.assert_array_equal(prior[0], ref[0])
    np.testing.assert_allclose(prior[1], ref[1], rtol=1e-7, atol=1e-9 * np.abs(ref[1]).max())
    np.testing.assert_allclose(prior[2], ref[2], rtol=1e-5, atol=1e-6 * np.abs(ref[2]).max())  # pinv round-off


def test_one_linearisation_serves_the_filters_three_eliminations(noise_free):
    """The filter's step: the first instant eliminated with the window's own prior, the
    second-to-last with an outside prior, the covariance at the last, all from one batched
    linearisation, equal the per-instant reference."""
    cfg = EstimatorConfig()
    set_name, seg, chain = E.resolve_sensor_set(noise_free, cfg.sensor_set)
    pre = preprocess(noise_free, E.preprocess_config(cfg, seg))
    dims = BodyDimensions.from_height(noise_free.subject.height_m, noise_free.subject.segment_lengths_m or None)
    keep = {}
    E.run_smoother(noise_free, slice_preprocessed(pre, 0, 12), cfg, dims, set_name, seg, chain, keep=keep)
    prob, x, p = keep["problem"], keep["x"], keep["p"]
    n = prob.layout.n_inst
    outside = marginalize_instant(prob, x, p, n - 3, marginalize_instant(prob, x, p, n - 4, None))
    lin = StepLinearization(prob, x, p, [0, n - 2, n - 1], first_window=True)
    for got, ref in [(lin.eliminate(0, lin.own_prior()), marginalize_instant(prob, x, p, 0, None, drop_ba_priors=True)),
                     (lin.eliminate(n - 2, outside), marginalize_instant(prob, x, p, n - 2, outside))]:
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-7, atol=1e-9 * np.abs(ref[1]).max())
        np.testing.assert_allclose(got[2], ref[2], rtol=1e-5, atol=1e-6 * np.abs(ref[2]).max())  # pinv round-off
    prior = lin.eliminate(n - 2, outside)
    # the information at the last instant (what the covariance inverts) to round-off; the
    # covariance itself (heading and position barely observed over 1.2 s: variances ~1e4)
    # amplifies that round-off by the block's condition number
    got, ref = lin.information(n - 1, prior, neighbour=False), linearize_instant(prob, x, p, n - 1, prior, False, last=True)
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max())
    cov, ref = lin.covariance(n - 1, prior), reference_covariance_at(prob, x, p, n - 1, prior)
    # round-off in the information moves the covariance by up to eps x its condition number
    # (here ~3e11 on the directions the pseudo-inverse keeps): two correct computations (another
    # null-space basis, another BLAS thread count) differ by ~5e-5 of the largest variance
    Lam, _, A = lin.information(n - 1, prior, neighbour=False)
    N = null_space(A, Lam.shape[0])
    w = np.linalg.eigvalsh(0.5 * (N.T @ Lam @ N + (N.T @ Lam @ N).T))
    kept = w[w > 1e-12 * w.max()]
    amplified = np.finfo(float).eps * kept.max() / kept.min()
    np.testing.assert_allclose(cov, ref, rtol=1e-3, atol=10 * amplified * np.abs(ref).max())


def _random_instant_block(seed: int, n0: int, nr: int, nc: int, extra_rows: int):
    """A random seam elimination step: the information ``Lam`` (positive definite) and gradient
    ``g`` of an instant's ``n0`` states followed by ``nr`` remaining ones, and ``nc`` constraint
    rows ``A0`` on the instant's states."""
    rng = np.random.default_rng(seed)
    n = n0 + nr
    B = rng.standard_normal((n + extra_rows, n))
    return B.T @ B, rng.standard_normal(n), rng.standard_normal((nc, n0))


def _kept_heights(n0: int, rows: list[int]) -> np.ndarray:
    """The kept functionals' selector E (n0, len(rows)): one unit column per kept state."""
    E = np.zeros((n0, len(rows)))
    E[rows, np.arange(len(rows))] = 1.0
    return E


def test_kept_functionals_are_the_constrained_gaussians_marginal():
    """``_keep_functionals`` (a seam's stance height kept out of its instant's elimination):
    the information and gradient of (the remaining variables, k = E^T d_0) equal the inverse
    of the constrained Gaussian's covariance of (rest, k) and its mean's image, computed
    directly (covariance N (N^T Lam N)^-1 N^T over the constraints' null space N)."""
    from gnssmocap.estimator.windowed import _keep_functionals

    n0, nr, nc = 9, 5, 3
    n = n0 + nr
    Lam, g, A0 = _random_instant_block(3, n0, nr, nc, extra_rows=4)
    for m in (0, 1, 2):
        E = _kept_heights(n0, [2, 7][:m])
        Lm, gm = _keep_functionals(Lam, g, A0, n0, E)
        N = null_space(np.hstack([A0, np.zeros((nc, nr))]), n)
        Sig = N @ np.linalg.inv(N.T @ Lam @ N) @ N.T
        mu = -Sig @ g
        M = np.zeros((nr + m, n))
        M[:nr, n0:] = np.eye(nr)
        M[nr:, :n0] = E.T
        ref = np.linalg.inv(M @ Sig @ M.T)
        np.testing.assert_allclose(Lm, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
        np.testing.assert_allclose(gm, -ref @ (M @ mu), rtol=1e-7, atol=1e-9 * np.abs(gm).max())


def _keep_functionals_dense(Lam, g, A0, n0, E, N=None):
    """The former form of ``_keep_functionals``: the change of variables M as a dense matrix,
    ``marginal_information(M^T Lam M)`` (the reference for the block form)."""
    from gnssmocap.estimator.elimination import marginal_information

    N = null_space(A0, n0) if N is None else N
    n = Lam.shape[0]
    if E.shape[1] == 0:
        M = np.zeros((n, N.shape[1] + n - n0))
        M[:n0, : N.shape[1]] = N
        M[n0:, N.shape[1]:] = np.eye(n - n0)
        return marginal_information(M.T @ Lam @ M, np.zeros((0, N.shape[1])), N.shape[1], g=M.T @ g)
    U = N.T @ E
    Bk = N @ U @ np.linalg.inv(U.T @ U)
    Be = N @ null_space(U.T, U.shape[0])
    ne, nk, nr = Be.shape[1], E.shape[1], n - n0
    M = np.zeros((n, ne + nr + nk))
    M[:n0, :ne] = Be
    M[n0:, ne : ne + nr] = np.eye(nr)
    M[:n0, ne + nr :] = Bk
    return marginal_information(M.T @ Lam @ M, np.zeros((0, ne)), ne, g=M.T @ g)


def test_kept_functionals_by_blocks_equal_the_dense_change_of_variables():
    """The seam prior's per-instant marginal formed by blocks (never multiplying by the change
    of variables' identity part) is the dense form's to round-off, at a seam's sizes (an
    instant of 7 sensors, 25 joint rows, ~110 remaining columns, 0-3 kept heights)."""
    from gnssmocap.estimator.windowed import _keep_functionals

    n0, nr, nc = 91, 112, 25
    Lam, g, A0 = _random_instant_block(7, n0, nr, nc, extra_rows=10)
    for m in (0, 1, 3):
        E = _kept_heights(n0, [2, 14, 50][:m])
        Lm, gm = _keep_functionals(Lam, g, A0, n0, E)
        Ld, gd = _keep_functionals_dense(Lam, g, A0, n0, E)
        assert np.abs(Lm - Ld).max() <= 1e-9 * np.abs(Ld).max(), m
        assert np.abs(gm - gd).max() <= 1e-9 * np.abs(gd).max(), m


def test_a_window_that_does_not_converge_makes_the_estimate_not_converged(noise_free, tmp_path):
    cfg = EstimatorConfig(smoother_windows=SMALL, solver_options=SolverOptions(max_iter=2))
    est = api.estimate(noise_free, cfg)
    assert not est.converged
    ws = est.stats.extra["window_status"]
    bad = [i for i, st in enumerate(ws) if st not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")]
    # windows that need more than 2 iterations (2 of the 5 here; 3 before the feet's guess
    # started from their first stance instead of from rest at each window's start)
    assert len(bad) >= 1
    assert est.stats.status == f"{ws[bad[0]]} (window {bad[0] + 1} of {len(ws)}; {len(bad)} window(s) not converged)"
    api.save_result(est, tmp_path / "r.h5")  # still written, marked not converged
    back = api.load_result(tmp_path / "r.h5")
    assert not back.converged


@pytest.mark.slow
def test_sweeps_bring_noisy_windows_to_the_full_solve(tmp_path):
    """Noisy 30 s walk, 12 s windows: one forward sweep places the early windows by their own
    GNSS fixes only (metres off the full solve: the walk's absolute position is set by every fix);
    the backward sweep gives each window the later ones, and a third sweep the seams' final
    linearisation points."""
    path = tmp_path / "walk30.h5"
    api.save_session(simulate(SimConfig(scenario="walking", seed=5, duration_s=30.0)), path)
    s = api.load_session(path)
    full = api.estimate(s, EstimatorConfig(smoother_windows=SmootherWindows(above_s=0.0)))
    diff = {}
    for n in (1, 2, 3):
        e = api.estimate(s, EstimatorConfig(smoother_windows=SmootherWindows(above_s=1.0, length_s=12.0, overlap_s=5.0,
                                                                             sweeps=n)))
        assert e.converged, e.stats.status
        diff[n] = np.linalg.norm(full.segments["pelvis"].p_L - e.segments["pelvis"].p_L, axis=1).max()
    assert diff[1] > 0.5  # the forward-only fixed-lag smoother is not the full solve
    assert diff[2] < diff[1] / 10
    assert diff[3] < 0.02


@pytest.mark.slow
def test_carried_stance_heights_keep_the_full_solves_level():
    """Noisy 60 s walk, 20 s windows: the stance-height pairs hold the feet's (and so the
    body's) height level from stance to stance over the whole recording. Carried across the
    seams (each foot's last stance height before a seam a state of the seam prior, the pair a
    factor of the next window) the windows keep the full solve's level; dropped (the form
    before, ``seam_heights = "dropped"``) each window takes its level from its own GNSS heights,
    a step at every seam."""
    s = simulate(SimConfig(scenario="walking", seed=0, duration_s=60.0))
    full = api.estimate(s, EstimatorConfig(smoother_windows=SmootherWindows(above_s=0.0)))
    dv, jumps = {}, {}
    for mode in ("carried", "dropped"):
        e = api.estimate(s, EstimatorConfig(smoother_windows=SmootherWindows(above_s=1.0, length_s=20.0, overlap_s=8.0,
                                                                             seam_heights=mode)))
        assert e.converged, e.stats.status
        d = full.segments["pelvis"].p_L[:, 2] - e.segments["pelvis"].p_L[:, 2]
        dv[mode] = float(np.sqrt(np.mean(d * d)))
        jumps[mode] = max(e.stats.extra["seam_jump_v_m"])
    assert dv["carried"] < 0.03, dv
    assert dv["dropped"] > 4 * dv["carried"], dv
    assert jumps["dropped"] > 3 * jumps["carried"], jumps


@pytest.mark.slow
def test_later_sweeps_resume_each_windows_decisions(monkeypatch):
    """A later sweep's solve of a window starts from that window's previous solve: the same
    robust losses and stance-height Hessian, and every GNSS epoch rejected there stays
    rejected (``run_smoother(resume=)``, ``smoother_windows.resume``); off, every solve starts
    the passes again."""
    from gnssmocap.estimator import windowed as W

    s = simulate(SimConfig(ideal_subject=True, scenario="walking", seed=4, still_s=4.0, duration_s=12.0,
                           gnss_outlier_fraction=0.08))
    calls = []
    real = W.run_smoother

    def spy(*a, **k):
        keep = k["keep"]
        est = real(*a, **k)
        calls.append((k["resume"], dict(keep["resume"])))
        return est

    monkeypatch.setattr(W, "run_smoother", spy)
    est = api.estimate(s, EstimatorConfig(smoother_windows=SMALL_EVERY))
    nw = len(est.stats.extra["windows"])
    assert len(calls) == nw + 2 * (nw - 1)  # three sweeps
    assert all(r is None for r, _ in calls[:nw])  # the first sweep decides
    assert all(r is not None for r, _ in calls[nw:])
    rejected_somewhere = False
    # forward then backward then forward: the solves of window w, in order
    order = list(range(nw)) + list(range(nw - 2, -1, -1)) + list(range(1, nw))
    last: dict = {}
    for w, (resume, final) in zip(order, calls):
        if w in last:
            prev = last[w]
            assert resume["contacts_loss"] == prev["contacts_loss"] and resume["gnss_loss"] == prev["gnss_loss"]
            assert set(prev["gnss_rejected"].tolist()) <= set(final["gnss_rejected"].tolist())
            assert resume["lam"] is None  # smoother_windows.warm_duals off: the primal point only
            rejected_somewhere |= len(prev["gnss_rejected"]) > 0
        last[w] = final
    assert rejected_somewhere  # the outliers were rejected in a first solve and carried on
    calls.clear()
    api.estimate(s, EstimatorConfig(smoother_windows=replace(SMALL_EVERY, resume="off")))
    assert len(calls) == nw + 2 * (nw - 1) and all(r is None for r, _ in calls)


@pytest.mark.slow
def test_resumed_sweeps_reach_the_same_estimate(noise_free):
    """Resuming (primal and dual warm start, the decisions kept) changes where IPOPT starts,
    not where it ends: the same estimate as starting every solve afresh, to the solver's
    tolerance."""
    off = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=replace(SMALL_EVERY, resume="off")))
    assert off.converged
    for sw in (SMALL_EVERY, replace(SMALL_EVERY, warm_duals=True)):
        on = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=sw))
        assert on.converged
        d = np.linalg.norm(on.segments["pelvis"].p_L - off.segments["pelvis"].p_L, axis=1)
        assert d.max() < 1e-5


def test_resume_settings_are_checked():
    with pytest.raises(InputError, match="smoother_windows.resume"):
        SmootherWindows(resume="sometimes")
    with pytest.raises(InputError, match="warm_mu_init"):
        SmootherWindows(warm_mu_init=0.0)


@pytest.mark.slow
def test_a_resumed_window_whose_exact_pass_fails_is_solved_again_clipped(noise_free, monkeypatch):
    """A later sweep's window resumed on the exact stance-height Hessian (its previous solve
    ended on it, ``solver_options.stance_height_hessian = "exact-final"``) that cannot finish is
    solved again clipped from the same start, as a full solve's exact pass is. Forced here: every
    resumed solve gets the exact form and every exact pass fails."""
    from gnssmocap.estimator import solve as S
    from gnssmocap.estimator import windowed as W

    real_smoother, real_run = W.run_smoother, S.run
    failed = []

    def smoother(*a, **k):
        if k.get("resume") is not None:
            k["resume"] = {**k["resume"], "stance_height_hessian": "exact"}
        return real_smoother(*a, **k)

    def run(solver, nlp, *a, **k):
        out = real_run(solver, nlp, *a, **k)
        if any(st.name == "stance_height" and st.loss == "geman" for st in nlp.stages):
            failed.append(out[3].iterations)
            out[3].converged = False
            out[3].status = "Error_In_Step_Computation"
        return out

    monkeypatch.setattr(W, "run_smoother", smoother)
    monkeypatch.setattr(S, "run", run)
    # the first sweep clipped, so that only the resumed solves are on the exact form (with the
    # default, exact-final, a first-sweep window's failed exact pass restarts that window
    # clipped from its initial guess: tests/test_stance_height_hessian.py)
    cfg = EstimatorConfig(gnss_rule="exact", smoother_windows=SMALL_EVERY).with_overrides(
        ["solver_options.stance_height_hessian=clipped"])
    est = api.estimate(noise_free, cfg)
    nw = len(est.stats.extra["windows"])
    assert nw - 1 <= len(failed) <= 2 * (nw - 1)  # the resumed solves' exact passes (windows with stance pairs)
    assert est.converged, est.stats.status  # each failed pass was solved again, clipped
    monkeypatch.setattr(W, "run_smoother", real_smoother)
    monkeypatch.setattr(S, "run", real_run)
    ref = api.estimate(noise_free, cfg)
    d = np.linalg.norm(ref.segments["pelvis"].p_L - est.segments["pelvis"].p_L, axis=1)
    assert d.max() < 1e-4


def test_prior_step_is_the_mean_shift_in_the_priors_information_metric():
    """``prior_step``: unchanged priors 0; a prior whose mean moved by d (same information H)
    sqrt(d^T H d) whatever the window's solution; a prior that appeared, or whose carried seam
    pairs changed, infinite."""
    rng = np.random.default_rng(0)
    lay = Layout(("pelvis", "foot_l"), 5)
    x = rng.normal(size=lay.n_x)
    n_z = len(lay.step_idx(0)) + 6
    A = rng.normal(size=(n_z, n_z))
    H = A @ A.T + np.eye(n_z)
    zb = rng.normal(size=n_z)
    g = rng.normal(size=n_z)
    d = 1e-3 * rng.normal(size=n_z)
    old = ((zb, g, H), None, (), ())
    assert prior_step(old, old, (lay, x), 5) == 0.0
    moved = ((zb + d, g, H), None, (), ())
    assert np.isclose(prior_step(old, moved, (lay, x), 5), np.sqrt(d @ H @ d), rtol=1e-8)
    assert np.isclose(prior_step(old, moved, (lay, -x), 5), np.sqrt(d @ H @ d), rtol=1e-8)
    # the departure side alone
    assert np.isclose(prior_step((None, (zb, g, H), (), ()), (None, (zb + d, g, H), (), ()), (lay, x), 5),
                      np.sqrt(d @ H @ d), rtol=1e-8)
    assert prior_step((None, None, (), ()), old, (lay, x), 5) == np.inf
    assert prior_step(old, ((zb, g, H), None, (("foot_l", 3),), ()), (lay, x), 5) == np.inf


def test_a_resumed_start_meets_its_neighbours_newer_solution():
    """``meet_neighbour`` (``resume_start = "neighbour"``): over the overlap the neighbour's
    states exactly; outside it the window's own, each sensor's positions shifted by the step
    at the overlap's edge times a ramp that is 0 at the window's far end, and the velocities by
    the ramp's rate, so the finite differences of the positions change by exactly the added
    velocity; the biases stay the window's. Both sides (neighbour after / before)."""
    rng = np.random.default_rng(3)
    T = 0.1
    lay_w, lay_n = Layout(("pelvis", "foot_l"), 10), Layout(("pelvis", "foot_l"), 8)
    x_w, x_n = rng.normal(size=lay_w.n_x), rng.normal(size=lay_n.n_x)
    for s_w, s_n in ((20, 26), (20, 14)):  # the neighbour after (overlap 4 instants), before (overlap 2)
        out = lay_w.unpack(meet_neighbour(lay_w, x_w, s_w, lay_n, x_n, s_n, T))
        sw, sn = lay_w.unpack(x_w), lay_n.unpack(x_n)
        a, b = max(s_w, s_n), min(s_w + 10, s_n + 8)
        ov = np.arange(a, b)
        rest = np.setdiff1d(np.arange(s_w, s_w + 10), ov)
        for s in lay_w.sensors:
            for f in ("p", "v", "q", "bw"):
                assert np.array_equal(out[s][f][ov - s_w], sn[s][f][ov - s_n])
            assert np.array_equal(out[s]["ba"], sw[s]["ba"])
            shift = out[s]["p"][rest - s_w] - sw[s]["p"][rest - s_w]
            assert np.allclose(shift[0 if s_n > s_w else -1], 0.0)  # nothing moves at the window's far end
            dv = out[s]["v"][rest - s_w] - sw[s]["v"][rest - s_w]
            assert np.allclose(dv, dv[0])  # one velocity offset
            assert np.allclose(np.diff(shift, axis=0), dv[1:] * T)  # ... that the position ramp integrates
            if s_n > s_w:  # the ramp reaches the neighbour's position at the overlap's first instant
                assert np.allclose(shift[-1] + dv[-1] * T, sn[s]["p"][a - s_n] - sw[s]["p"][a - s_w])
            else:  # ... and from its last instant down to 0 at the window's last
                assert np.allclose(shift[0] - dv[0] * T, sn[s]["p"][b - 1 - s_n] - sw[s]["p"][b - 1 - s_w])
    # no overlap: the window's own solution
    assert np.array_equal(meet_neighbour(lay_w, x_w, 0, lay_n, x_n, 30, T), x_w)


def test_a_resumed_window_whose_priors_hardly_moved_converges_at_once(noise_free, monkeypatch):
    """A later sweep's solve of a window whose seam priors moved by < 1e-3 standard deviations
    (``prior_step``) resumes at its optimum: at most 2 IPOPT iterations (a solve started afresh,
    or with the passes taken again, needs more), and it moves the window by < 0.1 mm."""
    from gnssmocap.estimator import windowed as W

    its = []
    real = W.run_smoother

    def spy(*a, **k):
        est = real(*a, **k)
        its.append((k["resume"] is not None, est.stats.iterations))
        return est

    monkeypatch.setattr(W, "run_smoother", spy)
    est = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=SMALL_EVERY))
    later = [n for resumed, n in its if resumed]
    steps = est.stats.extra["resolves"]
    assert len(later) == len(steps)
    settled = [(n, r) for n, r in zip(later, steps) if r[2] < 1e-3]
    assert settled  # the third sweep's windows
    for n, (_sweep, _w, _step, move) in settled:
        assert n <= 2 and move < 1e-4, (n, move)
    assert max(n for resumed, n in its if not resumed) > 2  # the first sweep's solves are not that quick


def test_carried_heights_start_at_the_prior_shifted_by_the_foots_step():
    """``seam_height_start``: a carried seam height starts at its prior's point ("prior"), or
    that shifted by its foot sensor's height step between the start and the prior's point at the
    seam instant ("shifted"; the first instant for an arrival, the last for a departure)."""
    from gnssmocap.estimator.windowed import _with_seam_heights

    rng = np.random.default_rng(5)
    for name, side, k in (("arrival_height", "arrival", 0), ("departure_height", "departure", 5)):
        lay = Layout(("pelvis", "foot_l"), 6, constant_extras=((name, 1),))
        x0 = rng.normal(size=lay.n_x)
        zb = np.concatenate([x0[lay.step_idx(k)], x0[np.r_[lay.idx("pelvis", "ba"), lay.idx("foot_l", "ba")]], [0.3]])
        x = x0.copy()
        x[lay.idx("foot_l", "p", k)[2]] += 0.7  # the start's foot 0.7 m above the prior's point there
        seam = {"arrival": (), "departure": (), side: (("foot_l", 2),)}
        pri = (zb, np.zeros(len(zb)), np.eye(len(zb)))
        arr, dep = (pri, None) if side == "arrival" else (None, pri)
        for shifted, want in ((False, 0.3), (True, 1.0)):
            out = _with_seam_heights(lambda layout, x_, x=x: x.copy(), arr, dep, seam, shifted=shifted)(lay, x0)
            assert np.isclose(out[lay.idx_extra(name)][0], want)
            rest = np.setdiff1d(np.arange(lay.n_x), lay.idx_extra(name))
            assert np.array_equal(out[rest], x[rest])
    with pytest.raises(InputError, match="smoother_windows.seam_height_start"):
        SmootherWindows(seam_height_start="somewhere")


def test_resume_start_is_checked():
    with pytest.raises(InputError, match="smoother_windows.resume_start"):
        SmootherWindows(resume_start="elsewhere")
    with pytest.raises(InputError, match="smoother_windows.middle_tol"):
        SmootherWindows(middle_tol=-1e-3)


def test_middle_sweeps_solved_loosely_reach_the_same_estimate(noise_free, monkeypatch):
    """``middle_tol``: the middle sweep's resumed solves run at the loose tolerance (and only
    they: the first and the last sweep's at ``tol``), take fewer iterations, and the last
    sweep brings the estimate to the one solving every sweep at ``tol``."""
    from gnssmocap.estimator import windowed as W

    tols = []
    real = W.run_smoother

    def spy(*a, **k):
        est = real(*a, **k)
        tols.append((k["resume"] is not None, a[2].solver_options.tol, est.stats.iterations))
        return est

    monkeypatch.setattr(W, "run_smoother", spy)
    ref = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=SMALL_EVERY))
    n_ref = [n for _r, _t, n in tols]
    tols.clear()
    loose = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact",
                                                     smoother_windows=replace(SMALL_EVERY, middle_tol=1e-3)))
    nw = len(ref.stats.extra["windows"])
    assert [t for _r, t, _n in tols] == [1e-6] * nw + [1e-3] * (nw - 1) + [1e-6] * (nw - 1)
    assert sum(n for _r, _t, n in tols[nw:2 * nw - 1]) < sum(n_ref[nw:2 * nw - 1])
    assert loose.converged
    d = np.linalg.norm(ref.segments["pelvis"].p_L - loose.segments["pelvis"].p_L, axis=1)
    assert d.max() < 1e-4


def test_resumed_starts_at_the_neighbour_reach_the_same_estimate(noise_free):
    """Where a later sweep's solve starts (``resume_start``) changes its iterations, not its
    optimum: the same estimate from either start, to the solver's tolerance."""
    out = {}
    for rs in ("previous", "neighbour"):
        out[rs] = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact",
                                                           smoother_windows=replace(SMALL_EVERY, resume_start=rs)))
        assert out[rs].converged
    d = np.linalg.norm(out["previous"].segments["pelvis"].p_L - out["neighbour"].segments["pelvis"].p_L, axis=1)
    assert d.max() < 1e-4


@pytest.mark.slow
def test_sweeps_skip_the_windows_whose_priors_did_not_move(noise_free):
    """``smoother_windows.resolve_tol``: a later sweep solves a window again only when its seam
    priors moved by more than the tolerance since its last solve, and the sweeps stop when none
    did. Every skipped window's step is within the tolerance, every solved one's beyond it;
    the estimate is the one of the run that solves every window to well within the
    tolerance's effect (on the noisy 30 s walk a step of 0.02 moved a window by ~1 mm)."""
    sw = replace(SMALL, sweeps=6)
    every = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=replace(sw, resolve_tol=0.0)))
    nw = len(every.stats.extra["windows"])
    assert every.converged and every.stats.extra["solves"] == nw + 5 * (nw - 1)
    assert every.stats.extra["skipped_solves"] == 0
    tol = 0.02
    skip = api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=replace(sw, resolve_tol=tol)))
    ex = skip.stats.extra
    assert skip.converged
    assert ex["skipped_solves"] > 0 and ex["solves"] + ex["skipped_solves"] <= nw + 5 * (nw - 1)
    assert ex["solves"] < every.stats.extra["solves"]
    for sweep, w, step, moved in ex["resolves"]:
        assert (step <= tol) == (moved is None), (sweep, w, step, moved)
    assert any("skipped" in line for line in skip.log)
    for seg in ("pelvis", "foot_l", "foot_r"):
        d = np.linalg.norm(every.segments[seg].p_L - skip.segments[seg].p_L, axis=1)
        assert d.max() < 1e-3, (seg, d.max())
    with pytest.raises(InputError, match="resolve_tol"):
        SmootherWindows(resolve_tol=-1.0)


@pytest.mark.slow
def test_seam_prior_by_blocks_equals_the_dense_chain(noise_free, monkeypatch):
    """A whole seam prior (every instant of the span eliminated, stance heights carried) with
    the kept-functionals marginal by blocks equals the one with the dense change of variables
    (the former form) to round-off: information, gradient, linearisation point, seam pairs."""
    from gnssmocap.estimator import windowed as W

    calls = []
    real = W.marginalize_span

    def spy(*a, **k):
        calls.append((a, k))
        return real(*a, **k)

    monkeypatch.setattr(W, "marginalize_span", spy)
    api.estimate(noise_free, EstimatorConfig(gnss_rule="exact", smoother_windows=replace(SMALL, sweeps=2)))
    monkeypatch.setattr(W, "marginalize_span", real)
    assert any(k.get("reverse") for _, k in calls) and any(not k.get("reverse") for _, k in calls)
    for a, k in calls:
        new = real(*a, **k)
        monkeypatch.setattr(W, "_keep_functionals", _keep_functionals_dense)
        old = real(*a, **k)
        monkeypatch.undo()
        (zn, gn, Hn), (zo, go, Ho) = new[0], old[0]
        assert new[1:] == old[1:]
        np.testing.assert_array_equal(zn, zo)
        assert np.abs(Hn - Ho).max() <= 1e-9 * np.abs(Ho).max()
        assert np.abs(gn - go).max() <= 1e-9 * max(np.abs(go).max(), 1e-300)


def test_seam_chain_in_tangent_coordinates_equals_the_x_space_chain(noise_free):
    """The seam prior's chain (stance heights carried) kept in the eliminated instants' tangent
    coordinates, its factors and null spaces formed by chunks (those bitwise the per-instant
    ones: ``StepLinearization.informations``, ``elimination.null_spaces``), equals the former chain that took
    every instant's marginal back to x-space and into the next one's tangent space
    (tests/reference_elimination.py), forward and backward, with slots opened and closed on
    the way: the same linearisation point and seam pairs, the information and gradient to
    round-off (the chain's ~1e-16 per step, amplified along it)."""
    from gnssmocap.estimator import windowed as W
    from reference_elimination import marginalize_carrying_xspace

    cfg = EstimatorConfig()
    set_name, seg, chain = E.resolve_sensor_set(noise_free, cfg.sensor_set)
    pre = preprocess(noise_free, E.preprocess_config(cfg, seg))
    dims = BodyDimensions.from_height(noise_free.subject.height_m, noise_free.subject.segment_lengths_m or None)
    reps = W._stance_reps(pre, seg)
    s, e = 40, 100
    pre_w = slice_preprocessed(pre, s, e)
    pre_w.stance_reps = {f: r[(r >= s) & (r < e)] - s for f, r in reps.items()}
    keep = {}
    E.run_smoother(noise_free, pre_w, cfg, dims, set_name, seg, chain, keep=keep)
    prob, x, p = keep["problem"], keep["x"].copy(), keep["p"]
    # the quaternions off the unit sphere (as an unconverged window's can be by ~1e-4), by more:
    # the coordinate change between two instants' tangent spaces is then not the identity
    for sn in prob.layout.sensors:
        x[prob.layout.idx(sn, "q")] *= 1.001
    # the chunked factors and null spaces are the per-instant ones, bitwise
    from gnssmocap.estimator.elimination import null_spaces

    lin = StepLinearization(prob, x, p, list(range(12)), first_window=False)
    js = [5, 3, 4, 0, 11]
    chunked = lin.informations(js)
    for j, got in zip(js, chunked):
        for a, b in zip(got, lin.information(j)):
            np.testing.assert_array_equal(a, b)
    n0 = lin.n0
    for got, (_, _, A) in zip(null_spaces([A[:, :n0] for _, _, A in chunked], n0), chunked):
        np.testing.assert_array_equal(got, null_space(A[:, :n0], n0))
    old_chunk = W.SEAM_CHUNK
    try:
        W.SEAM_CHUNK = 7  # chunks that end inside the span
        for n_elim, reverse, receiver in ((40, False, (s + 40, e + 40)), (40, True, (s - 40, s + 20))):
            new = marginalize_span(prob, x, p, n_elim, first_window=False, reverse=reverse, heights=(s, reps, receiver))
            ref = marginalize_carrying_xspace(prob, x, p, n_elim, False, reverse, s, reps, receiver)
            assert new[1:] == ref[1:]
            (zn, gn, Hn), (zo, go, Ho) = new[0], ref[0]
            np.testing.assert_array_equal(zn, zo)
            assert len(zn) > prob.layout.per_step + 3 * len(prob.layout.sensors), "no stance height carried"
            assert np.abs(Hn - Ho).max() <= 1e-9 * np.abs(Ho).max()
            assert np.abs(gn - go).max() <= 1e-9 * np.abs(go).max()
    finally:
        W.SEAM_CHUNK = old_chunk


@pytest.mark.slow
def test_windows_assembled_with_late_pairs_give_the_one_piece_estimate(noise_free, monkeypatch):
    """The windows' problems assembled with their stance-height pairs and seam priors apart
    (``problem.WINDOW_LATE_STAGES``: the other stages' patterns shared by the windows of one
    length) give the estimate of the windows assembled in one piece, to IPOPT's round-off."""
    from gnssmocap.estimator import assembly as A
    from gnssmocap.estimator import problem as P

    seen = []
    build = A.AssembledNLP._build
    monkeypatch.setattr(A.AssembledNLP, "_build", lambda self: (seen.append(self.late_stages), build(self))[1])
    cfg = EstimatorConfig(gnss_rule="exact", smoother_windows=replace(SMALL_EVERY, sweeps=2))
    E._PROBLEMS.clear()
    split = api.estimate(noise_free, cfg)
    assert seen and all(late == P.WINDOW_LATE_STAGES for late in seen)
    monkeypatch.setattr(P, "WINDOW_LATE_STAGES", ())
    seen.clear()
    E._PROBLEMS.clear()
    whole = api.estimate(noise_free, cfg)
    E._PROBLEMS.clear()
    assert seen and not any(seen)
    assert split.stats.extra["solves"] == whole.stats.extra["solves"]
    for sn in split.sensors:
        d = np.abs(split.sensors[sn].p_L - whole.sensors[sn].p_L).max()
        assert d < 1e-7, (sn, d)


def test_two_stance_height_pairs_opening_at_one_eliminated_instant():
    """A 16 s noise-free walk in 8 s windows (3 s overlap): an eliminated instant of a seam where
    two stance-height pairs open at once (the carried-heights chain kept a list of 4-tuples and
    unpacked 3 of them: a ValueError before). The windows reproduce the full solve."""
    s = simulate(SimConfig(ideal_subject=True, scenario="walking", seed=3, noise_free=True, still_s=4.0,
                           duration_s=16.0))
    win = api.estimate(s, EstimatorConfig(gnss_rule="exact",
                                          smoother_windows=SmootherWindows(above_s=1.0, length_s=8.0, overlap_s=3.0)))
    full = api.estimate(s, EstimatorConfig(gnss_rule="exact", smoother_windows=SmootherWindows(above_s=0.0)))
    assert win.converged and full.converged, (win.stats.status, full.stats.status)
    assert len(win.stats.extra["windows"]) == 3
    for seg in ("pelvis", "foot_l", "foot_r"):
        assert np.linalg.norm(full.segments[seg].p_L - win.segments[seg].p_L, axis=1).max() < 1e-3, seg
