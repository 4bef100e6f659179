"""The filter's real-time iteration (``filter_iterations`` an integer) and the step's cached
structures: the capped filter stays near the converged one and counts its capped steps; the
buffered function evaluations and the reused factorization storage give what fresh ones give."""

import casadi as ca
import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator import solve as SO
from gnssmocap.estimator.assembly import BufferedFunction
from gnssmocap.estimator.structured_kkt import StructuredKKT
from gnssmocap.sim import SimConfig, simulate

GN = ["solver_options.backend=gauss-newton", "solver_options.gn_step=structured"]


@pytest.fixture(scope="module")
def walk7():
    return simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=7.0))


def _rmse_h(est, session, tmp_path, name):
    path = tmp_path / f"{name}.h5"
    api.save_result(est, path, overwrite=True)
    return api.evaluate(path, truth=session)["pelvis_rmse_h_m"]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["gauss-newton", "ipopt"])
def test_real_time_iteration_is_as_accurate_as_the_converged_filter(walk7, monkeypatch, tmp_path, backend):
    """Two steps per window (L = 4, 7 s walk) against the filter iterated to tolerance: the
    pelvis' horizontal RMSE against the truth within 5 % of the converged filter's (measured:
    4.496 against 4.545 m Gauss-Newton, 4.506 against 4.499 m IPOPT). Not the two tracks
    against each other: the recursion on this walk parts by decimetres from one window's
    different iterate on (two converged filters, IPOPT's and the Gauss-Newton backend's, by
    1.5 m: docs/solver.md), here 0.29 / 0.14 m. Every step the solver stopped at the cap is
    counted in ``steps_at_cap``, none as a failure."""
    base = ["solver=filter", "window=4"] + (GN if backend == "gauss-newton" else [])
    ref = api.estimate(walk7, api.EstimatorConfig().with_overrides(base), codegen=False)
    statuses = []
    run = SO.run

    def recorded(*a, **kw):
        out = run(*a, **kw)
        statuses.append((out[3].status, out[3].iterations))
        return out

    monkeypatch.setattr(SO, "run", recorded)
    rt = api.estimate(walk7, api.EstimatorConfig().with_overrides(base + ["filter_iterations=2"]), codegen=False)
    ex = rt.stats.extra
    assert ex["filter_iterations"] == "2"
    assert rt.converged and ex["steps_not_converged"] == 0
    assert max(it for _, it in statuses) <= 2  # the cap holds
    n_cap = sum(st == "Maximum_Iterations_Exceeded" for st, _ in statuses)
    assert n_cap > 0 and ex["steps_at_cap"] == n_cap  # every capped step counted, as such
    assert ref.stats.extra["steps_at_cap"] < n_cap
    e_ref, e_rt = _rmse_h(ref, walk7, tmp_path, "ref"), _rmse_h(rt, walk7, tmp_path, "rt")
    assert abs(e_rt - e_ref) <= 0.05 * e_ref, (e_rt, e_ref)


def test_filter_iterations_is_validated():
    assert api.EstimatorConfig().filter_iteration_cap is None
    assert api.EstimatorConfig().with_overrides(["filter_iterations=3"]).filter_iteration_cap == 3
    for bad in ("0", "-1", "fast", "1.5"):
        with pytest.raises(InputError, match="filter_iterations"):
            api.EstimatorConfig().with_overrides([f"filter_iterations={bad}"])


@pytest.fixture(scope="module")
def window():
    from test_filter import walking_window

    prob, pre, cfg, dims, k0, priors, x, z_bar = walking_window(gnss=True)
    nz = len(z_bar)
    p = prob.parameters(pre, cfg, dims, k0=k0, arrival=(z_bar, np.zeros(nz), np.eye(nz)))
    return prob, x, p


def test_buffered_functions_equal_the_dm_call(window):
    """grad_f, jac_g and hess_lag of a filter window evaluated into bound arrays equal the DM
    call exactly, at two points in turn (no stale input or output), and with a DM input."""
    prob, x, p = window
    nlp = prob.nlp
    rng = np.random.default_rng(1)
    lam = rng.normal(size=nlp.n_g)
    for name, args in (("grad_f", (p,)), ("jac_g", (p,)), ("hess_lag", (p, 1.0, lam))):
        fun = nlp.fun_options[name]
        bf = BufferedFunction(fun)
        for xx in (x, x + 1e-3 * rng.normal(size=len(x)), x):
            got = bf(xx, *args)
            ref = fun(xx, *args)
            ref = ref if isinstance(ref, (list, tuple)) else [ref]
            for g, r in zip(got, ref):
                r = np.asarray(ca.densify(r)).ravel(order="F")
                assert g.shape == r.shape and np.array_equal(g, r), name
        assert np.array_equal(bf(ca.DM(x), *args)[0], np.asarray(ca.densify(fun(x, *args)[0] if name != "hess_lag"
                                                                          else fun(x, *args))).ravel(order="F"))


def test_buffered_function_scatters_a_sparse_output():
    X = ca.MX.sym("x", 3)
    f = ca.Function("f", [X], [ca.vertcat(X[0] * X[2], 0, X[1]), ca.jacobian(ca.vertcat(X[0] * X[2], X[1]), X)])
    bf = BufferedFunction(f)
    x = np.array([2.0, 3.0, 5.0])
    a, J = bf(x)
    assert np.array_equal(a, np.array([10.0, 0.0, 3.0]))
    assert np.array_equal(J, np.asarray(ca.densify(f(x)[1])).ravel(order="F"))


def test_reused_factor_storage_gives_the_same_solve(window):
    """The structured factorization reuses its band storage across calls (written through
    strided views, a diagonal block's upper triangle aliasing positions outside the band): a
    factor of window A after one of window B solves exactly as a fresh one of A, and the band
    holds nothing outside its nonzeros' positions."""
    from gnssmocap.estimator.gauss_newton import GaussNewtonSolver
    from gnssmocap.estimator.config import SolverOptions

    prob, x, p = window
    gs = GaussNewtonSolver(prob.nlp, SolverOptions(backend="gauss-newton", gn_step="structured"))
    sk = gs._skkt
    assert sk is not None and sk.N > 2
    rng = np.random.default_rng(3)
    lam = 1e-2 * rng.normal(size=prob.nlp.n_g)

    def values(xx):
        h = gs.f_hess(xx, p, 1.0, lam)[0].copy()
        return h, gs.f_jac(xx, p)[1].copy()

    hA, jA = values(x)
    hB, jB = values(x + 1e-2 * rng.normal(size=len(x)))
    b = rng.normal(size=prob.nlp.n_x)
    fresh = StructuredKKT(sk.n, sk.m, sk._rH, sk._cH, sk._Jrow, sk._Jcol, (sk.N, sk.nb))
    delta = 1e6  # positive definite for both (the smaller ones are not: H reaches 6.6e10)
    assert fresh.factor(hA, jA, delta)
    ref = fresh.solve_primal(b)
    assert sk.factor(hB, jB, delta) and sk.factor(hA, jA, delta)
    assert np.array_equal(sk.solve_primal(b), ref)
    outside = np.ones(len(sk._band), bool)
    outside[sk._band_pos] = False
    assert not np.any(sk._band[outside])


@pytest.mark.parametrize("cached", [True, False], ids=["cached", "fresh"])
def test_linearize_through_bound_arrays_equals_the_dm_call(window, monkeypatch, cached):
    """``AssembledNLP.linearize`` (bound arrays) equals the mapped function's DM call on every
    stage of a window, exactly, also when called twice at different points in a row; with the
    bound arrays kept between calls and with fresh ones (a large output's)."""
    from gnssmocap.estimator import assembly

    if not cached:
        monkeypatch.setattr(assembly, "BUFFER_CACHE_MAX", 0)
    prob, x, p = window
    nlp = prob.nlp
    sel = {d.stage.name: np.arange(d.stage.n_inst) for d in nlp.derivs if d.stage.n_inst}
    x2 = x + 1e-3 * np.random.default_rng(0).normal(size=len(x))
    first, second = nlp.linearize(x, p, sel), nlp.linearize(x2, p, sel)
    for xx, got in ((x, first), (x2, second)):
        for d, (s, vi, val, jac) in zip([d for d in nlp.derivs if d.stage.n_inst], got):
            m = s.n_inst
            TH = p[s.par_idx].T if s.par_idx.shape[1] else np.zeros((0, m))
            v0, j0 = nlp._res_jac(d, m)(xx[s.var_idx].T, TH)
            v0 = np.asarray(v0).reshape(s.n_out, m).T
            j0 = np.asarray(j0).reshape(s.n_out, m, vi.shape[1]).transpose(1, 0, 2)
            assert np.array_equal(val, v0) and np.array_equal(jac, j0), s.name
