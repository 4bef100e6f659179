"""The Gauss-Newton backend reaches IPOPT's optimum on the same assembled NLP, treats constant
unknowns like any other variable, and reports non-convergence honestly."""

import casadi as ca
import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.assembly import AssembledNLP, Stage
from gnssmocap.estimator.config import EstimatorConfig, SolverOptions
from gnssmocap.estimator.solve import make_solver, run
from gnssmocap.sim import SimConfig, simulate

TIGHT = ["solver_options.tol=1e-9"]


@pytest.fixture(scope="module")
def walk7():
    return simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=7.0))


def _compare(a, b):
    dcost = abs(a.stats.cost - b.stats.cost) / abs(a.stats.cost)
    dp = max(float(np.max(np.abs(a.sensors[k].p_L - b.sensors[k].p_L))) for k in a.sensors)
    dq = max(float(np.max(np.abs(a.sensors[k].q_L - b.sensors[k].q_L))) for k in a.sensors)
    dba = max(float(np.max(np.abs(a.sensors[k].ba - b.sensors[k].ba))) for k in a.sensors)
    return dcost, max(dp, dq, dba)


@pytest.mark.slow
@pytest.mark.parametrize("step", ["sqp", "structured"])
@pytest.mark.parametrize("scenario", ["walking", "biking"])
def test_smoother_reaches_ipopts_optimum(scenario, step):
    s = simulate(SimConfig(scenario=scenario, seed=5, still_s=3.0, duration_s=8.0 if scenario == "walking" else 32.0))
    sets = TIGHT + (["terms.contacts=false"] if scenario == "biking" else [])
    ref = api.estimate(s, EstimatorConfig().with_overrides(sets), codegen=False)
    gn = api.estimate(s, EstimatorConfig().with_overrides(sets + ["solver_options.backend=gauss-newton",
                                                                    f"solver_options.gn_step={step}"]), codegen=False)
    assert ref.converged and gn.converged, (ref.stats.status, gn.stats.status)
    assert gn.stats.extra["backend"] == "gauss-newton" and gn.stats.extra["factorizations"] >= gn.stats.iterations
    assert gn.stats.extra["gn_step"] == step  # the structured step found the instant blocks
    dcost, dstate = _compare(ref, gn)
    assert dcost < 1e-6
    assert dstate < 1e-4
    assert gn.stats.max_violation < 1e-8


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="a recursion, not one optimum: at one window of this walk (3.5 s) the SQP "
                   "step reaches another local minimum, 0.57 lower in cost, than IPOPT, and the filters part from there "
                   "(docs/solver.md); per window the backends agree (next test)")
def test_filter_reaches_ipopts_estimates(walk7):
    s = walk7
    sets = ["solver=filter", "window=4", "filter_tol=1e-9", "filter_max_iter=30"]
    ref = api.estimate(s, EstimatorConfig().with_overrides(sets), codegen=False)
    gn = api.estimate(s, EstimatorConfig().with_overrides(sets + ["solver_options.backend=gauss-newton"]), codegen=False)
    assert ref.converged and gn.converged
    _, dstate = _compare(ref, gn)
    assert dstate < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("step", ["sqp", pytest.param("structured", marks=pytest.mark.xfail(
    strict=True, reason="the 7 s walk's second window (3 instants, H up to 6.6e10 on the diagonal, reduced "
    "eigenvalues down to 5e-3) reaches IPOPT's point (9e-12 apart) but not tol = 1e-9: its stationarity sits at "
    "the rounding floor above acceptable_tol and the iteration limit ends it (docs/solver.md)"))])
def test_filter_window_reaches_ipopts_optimum(walk7, monkeypatch, step):
    """Every window of an IPOPT filter run, solved again from the same warm start by both
    backends to a tight tolerance: the Gauss-Newton backend converges on every window and
    reaches IPOPT's optimum (objective 1e-6 relative, states 1e-4, constraints 1e-8), or a
    local minimum no higher than IPOPT's (the windows are not convex: counted, and rare)."""
    import gnssmocap.estimator.solve as solve_mod

    windows = []
    orig = solve_mod.run

    def record(solver, nlp, x0, p, **kw):
        windows.append((nlp, np.array(x0, dtype=float), np.array(p, dtype=float)))
        return orig(solver, nlp, x0, p, **kw)

    monkeypatch.setattr(solve_mod, "run", record)
    sets = ["solver=filter", "window=4", "filter_tol=1e-9", "filter_max_iter=30"]
    api.estimate(walk7, EstimatorConfig().with_overrides(sets), codegen=False)
    monkeypatch.setattr(solve_mod, "run", orig)
    assert len(windows) > 50
    solvers = {}
    other_minimum = 0
    for nlp, x0, p in windows:
        if id(nlp) not in solvers:
            solvers[id(nlp)] = (make_solver(nlp, SolverOptions(tol=1e-9)),
                                make_solver(nlp, SolverOptions(tol=1e-9, backend="gauss-newton", gn_step=step)))
        si, sg = solvers[id(nlp)]
        x_i, _, _, st_i = run(si, nlp, x0, p, cost_terms=False)
        x_g, _, _, st_g = run(sg, nlp, x0, p, cost_terms=False)
        assert st_i.converged and st_g.converged, (st_i.status, st_g.status)
        assert st_g.extra["gn_step"] == step
        assert st_g.max_violation < 1e-8
        dcost = (st_g.cost - st_i.cost) / abs(st_i.cost)
        assert dcost < 1e-6, dcost  # never a worse point than IPOPT's
        if dcost > -1e-6:
            assert np.max(np.abs(x_i - x_g)) < 1e-4
        else:
            other_minimum += 1
    assert other_minimum <= 2, other_minimum


@pytest.mark.parametrize("step", ["sqp", "structured"])
def test_non_convergence_is_reported(walk7, step):
    s = walk7
    cfg = EstimatorConfig().with_overrides(["solver_options.backend=gauss-newton", "solver_options.max_iter=1",
                                            f"solver_options.gn_step={step}"])
    est = api.estimate(s, cfg, codegen=False)
    assert not est.converged
    assert est.stats.status == "Maximum_Iterations_Exceeded" and est.stats.iterations == 1
    assert est.stats.extra["gn_step"] == step


def test_inequality_constraints_are_refused(walk7):
    s = walk7
    cfg = EstimatorConfig().with_overrides(["solver_options.backend=gauss-newton", "sensor_set=pelvis_feet"])
    with pytest.raises(InputError, match="inequality"):
        api.estimate(s, cfg, codegen=False)


def _toy(n_inst: int):
    """Points on the unit circle at every instant, observed with an unknown constant offset c
    (the last two variables, after all per-instant ones: a bordered block like the biases),
    and a smoothness term between neighbours."""
    z = ca.SX.sym("z", 4)
    th = ca.SX.sym("th", 2)
    obs = ca.Function("obs", [z, th], [(z[0:2] + z[2:4] - th) / 0.1])
    z2 = ca.SX.sym("z", 4)
    smooth = ca.Function("smooth", [z2, ca.SX.sym("t", 0)], [(z2[2:4] - z2[0:2]) / 0.5])
    zc = ca.SX.sym("z", 2)
    circ = ca.Function("circle", [zc, ca.SX.sym("t", 0)], [ca.sumsqr(zc) - 1])
    zp = ca.SX.sym("z", 2)
    prior = ca.Function("prior", [zp, ca.SX.sym("t", 0)], [zp / 10.0])
    n_x = 2 * n_inst + 2
    xi = np.arange(2 * n_inst).reshape(n_inst, 2)
    c = np.broadcast_to(np.array([2 * n_inst, 2 * n_inst + 1]), (n_inst, 2))
    stages = [
        Stage("obs", "obs", "cost", obs, np.hstack([xi, c]), np.arange(2 * n_inst).reshape(n_inst, 2)),
        Stage("smooth", "smooth", "cost", smooth, np.hstack([xi[:-1], xi[1:]]), np.zeros((n_inst - 1, 0))),
        Stage("circle", "circle", "constraint", circ, xi, np.zeros((n_inst, 0))),
        Stage("prior", "prior", "cost", prior, c[:1], np.zeros((1, 0))),
    ]
    nlp = AssembledNLP(n_x, 2 * n_inst, stages, hessian="gauss-newton")
    ang = np.linspace(0, 2.0, n_inst)
    y = np.column_stack([np.cos(ang), np.sin(ang)]) + np.array([0.3, -0.2])
    y += 0.05 * np.random.default_rng(1).standard_normal(y.shape)
    x0 = np.concatenate([np.column_stack([np.cos(ang + 0.3), np.sin(ang + 0.3)]).ravel(), np.zeros(2)])
    return nlp, y.ravel(), x0


@pytest.mark.parametrize("step", ["sqp", "structured"])
def test_constant_unknowns_as_a_bordered_block(step):
    nlp, p, x0 = _toy(40)
    opts = SolverOptions(tol=1e-10, acceptable_tol=1e-9)
    x_i, _, _, st_i = run(make_solver(nlp, opts), nlp, x0, p)
    x_g, lam_g, _, st_g = run(make_solver(nlp, SolverOptions(tol=1e-10, backend="gauss-newton", gn_step=step)), nlp, x0, p)
    assert st_g.extra["gn_step"] == step  # structured: the blocks (40 x 2, 2 constants) inferred from the sparsity
    assert st_i.converged and st_g.converged
    assert abs(st_i.cost - st_g.cost) <= 1e-9 * st_i.cost
    assert np.max(np.abs(x_i - x_g)) < 1e-6
    assert np.max(np.abs(x_g[-2:] - [0.3, -0.2])) < 0.1  # the offset is estimated, not left at 0
    assert st_g.max_violation < 1e-10


def test_no_progress_lines_unless_asked(capfd):
    """The backend printed its progress line on stderr even when the caller asked for none (the
    smoother passes its callback with ``show=False``): the benchmarks' and the API's quiet runs."""
    from gnssmocap.estimator.solve import _Progress

    nlp, p, x0 = _toy(40)
    opts = SolverOptions(tol=1e-10, backend="gauss-newton")
    for show in (False, True):
        cb = _Progress(nlp.n_x, nlp.n_g, nlp.n_p, "toy", nlp.lbg, nlp.ubg, show=show)
        _, _, _, st = run(make_solver(nlp, opts, callback=cb), nlp, x0, p)
        assert st.converged
        err = capfd.readouterr().err
        assert ("toy: iter" in err) == show, err


def test_sqp_step_converges_quadratically_on_curved_constraints():
    """With the constraints' curvature in the Hessian (the SQP step) the toy's circle
    constraints cost nothing near the optimum: Newton's quadratic convergence, where the
    linearised-constraint (Gauss-Newton) step converges linearly (x0.16 per iteration here)."""
    nlp, p, x0 = _toy(40)
    st = {}
    for step in ("sqp", "gauss-newton"):
        opts = SolverOptions(tol=1e-10, backend="gauss-newton", gn_step=step)
        _, _, _, st[step] = run(make_solver(nlp, opts), nlp, x0, p)
        assert st[step].converged, (step, st[step].status)
    assert st["sqp"].iterations <= 6 < st["gauss-newton"].iterations, (st["sqp"].iterations, st["gauss-newton"].iterations)
    assert abs(st["sqp"].cost - st["gauss-newton"].cost) <= 1e-9 * st["sqp"].cost
    assert st["sqp"].max_violation < 1e-10


def test_inertia_correction_on_a_saddle():
    """A cost with negative curvature at the start (the exact Hessian indefinite on the
    constraints' null space): the step is regularised until the KKT matrix's inertia is right
    (n positive, m negative pivots), so the solver walks downhill to the minimum instead of
    jumping to the saddle a pure Newton step aims at."""
    z = ca.SX.sym("z", 2)
    # f = (z0^2 - 1)^2 / 4 - z1^2 / 2 on the line z0 + z1 = 0.5: along it f' = z0^3 - 2 z0 + 0.5,
    # a local maximum at z0 = 0.259 (where Newton's step from 0.3 would go) and minima at
    # z0 = 1.26 and -1.52 (curvature along the line (3 z0^2 - 2) / 2 > 0)
    f = ca.Function("f", [z, ca.SX.sym("t", 0)], [(z[0] ** 2 - 1) ** 2 / 4 - z[1] ** 2 / 2])
    line = ca.Function("line", [z, ca.SX.sym("t", 0)], [z[0] + z[1] - 0.5])
    stages = [Stage("f", "f", "scalar", f, np.array([[0, 1]]), np.zeros((1, 0))),
              Stage("line", "line", "constraint", line, np.array([[0, 1]]), np.zeros((1, 0)))]
    nlp = AssembledNLP(2, 0, stages, hessian="exact")
    nlp.instant_blocks = (1, 2)  # one instant of two variables (the structured step)
    x0 = np.array([0.3, 0.2])  # on the line, where the reduced Hessian is negative
    for step in ("sqp", "structured"):
        x, _, _, st = run(make_solver(nlp, SolverOptions(tol=1e-10, backend="gauss-newton", gn_step=step)), nlp, x0, np.zeros(0))
        assert st.extra["gn_step"] == step
        _assert_saddle_escaped(x, st)


def _assert_saddle_escaped(x, st):
    assert st.converged and st.extra["factorizations"] > st.iterations  # at least one inertia correction
    z0 = x[0]
    assert abs(z0 ** 3 - 2 * z0 + 0.5) < 1e-8 and 3 * z0 ** 2 > 2  # stationary, and a minimum
    assert st.max_violation < 1e-12


def test_step_option():
    """``solver_options.gn_step``: ``sqp`` by default, the Gauss-Newton step one value away; the
    SQP step takes IPOPT's Hessian setting, the Gauss-Newton step J^T J."""
    from gnssmocap.estimator.spec import make_spec

    assert SolverOptions().gn_step == "sqp"
    with pytest.raises(InputError, match="gn_step"):
        SolverOptions(gn_step="newton")
    for sets, want in ((["solver_options.backend=gauss-newton"], "exact"),
                       (["solver_options.backend=gauss-newton", "solver_options.gn_step=gauss-newton"], "gauss-newton"),
                       (["solver_options.backend=gauss-newton", "solver_options.hessian=gauss-newton"], "gauss-newton"),
                       (["solver_options.backend=gauss-newton", "solver_options.gn_step=structured"], "exact")):
        cfg = EstimatorConfig().with_overrides(sets)
        spec = make_spec({"pelvis": "pelvis"}, "single", 3, cfg, False, None)
        assert spec.hessian == want, sets


def _random_structured_nlp(N=12, nb=5, nc=3, seed=0):
    """A random NLP with the smoother's structure: N instants of nb variables, nc constants
    last; per instant a dense quadratic over the instant and the constants, a quadratic coupling
    each instant with the next, two constraints (one also on a constant), and three couplings
    between instants several apart (the stance-height pairs' kind)."""
    rng = np.random.default_rng(seed)
    n = N * nb + nc
    const = np.arange(N * nb, n)
    blocks = np.arange(N * nb).reshape(N, nb)
    stages, pvals = [], []

    def quad(name, var_idx, Hs):
        nz = var_idx.shape[1]
        z = ca.SX.sym("z", nz)
        th = ca.SX.sym("th", 2 * nz + nz * nz)
        f = ca.Function(name, [z, th], [0.0 * ca.sum1(z)])  # value unused by the quadratic kind
        theta = np.array([np.concatenate([rng.standard_normal(nz), rng.standard_normal(nz), H.ravel(order="F")]) for H in Hs])
        return f, theta

    specs = []
    A = [rng.standard_normal((nb + nc, nb + nc)) for _ in range(N)]
    specs.append(("own", np.hstack([blocks, np.broadcast_to(const, (N, nc))]), [a @ a.T / N + 0.5 * np.eye(nb + nc) for a in A]))
    C = [0.3 * rng.standard_normal((2 * nb, 2 * nb)) for _ in range(N - 1)]
    specs.append(("next", np.hstack([blocks[:-1], blocks[1:]]), [(c + c.T) / 2 for c in C]))
    far = np.array([[blocks[1, 2], blocks[5, 0]], [blocks[3, 4], blocks[9, 1]], [blocks[4, 1], blocks[11, 3]]])
    specs.append(("far", far, [np.array([[0.2, -0.15], [-0.15, 0.2]])] * len(far)))
    p_off = 0
    for name, vi, Hs in specs:
        f, theta = quad(name, vi, Hs)
        nth = theta.shape[1]
        stages.append(Stage(name, name, "quadratic", f, vi, p_off + np.arange(len(vi) * nth).reshape(len(vi), nth)))
        pvals.append(theta.ravel())
        p_off += len(vi) * nth
    z = ca.SX.sym("z", nb + 1)
    th = ca.SX.sym("th", 2 * (nb + 1))
    g = ca.vertcat(ca.dot(th[: nb + 1], z) + 0.1 * ca.sumsqr(z[:2]), ca.dot(th[nb + 1 :], z) - 0.05 * z[3] * z[4])
    cons = ca.Function("cons", [z, th], [g])
    vi = np.hstack([blocks, np.full((N, 1), const[0])])
    theta = rng.standard_normal((N, 2 * (nb + 1)))
    stages.append(Stage("cons", "cons", "constraint", cons, vi, p_off + np.arange(theta.size).reshape(N, -1)))
    pvals.append(theta.ravel())
    nlp = AssembledNLP(n, p_off + theta.size, stages, hessian="exact")
    nlp.instant_blocks = (N, nb)
    return nlp, np.concatenate(pvals), rng.standard_normal(n), rng.standard_normal(nlp.n_g)


def _dense_hessian_and_jacobian(gs, nlp, p, x, lam):
    """The solver's Lagrangian Hessian and constraint Jacobian at (x, lam): their nonzeros
    (h, j) as the structured factorization takes them, and as dense matrices (H, J)."""
    import scipy.sparse as sps

    xd, pd = ca.DM(x), ca.DM(p)
    h = np.asarray(gs.f_hess(xd, pd, 1.0, ca.DM(lam))).ravel()
    _, j = gs.f_jac(xd, pd)
    j = np.asarray(j).ravel()
    n, m = nlp.n_x, nlp.n_g
    Hu = sps.csc_matrix((h, np.asarray(gs.sp_H.row()), np.asarray(gs.sp_H.colind())), shape=(n, n))
    H = (Hu + Hu.T - sps.diags(Hu.diagonal())).toarray()
    Jm = sps.csc_matrix((j, gs._Jrow, gs._Jcolind), shape=(m, n)).toarray()
    return h, j, H, Jm


def test_structured_solve_equals_the_sparse_kkt_solve():
    """The structured step's refined solve (block-tridiagonal Cholesky, constants and far
    couplings in the border, constraints eliminated per instant) equals a sparse LU solve of the
    KKT matrix ``[H + delta I, J^T; J, 0]`` assembled from the same nonzeros, to 1e-9."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spla

    nlp, p, x, lam = _random_structured_nlp()
    gs = make_solver(nlp, SolverOptions(backend="gauss-newton", gn_step="structured"))
    assert gs._skkt is not None and gs._skkt.n_far == 3 and gs._skkt.nc == 3
    h, j, H, Jm = _dense_hessian_and_jacobian(gs, nlp, p, x, lam)
    n, m = nlp.n_x, nlp.n_g
    # the smallest delta that makes H + delta I positive definite on the null space, and more
    Z = np.linalg.svd(Jm)[2][m:].T
    delta = max(0.0, -float(np.linalg.eigvalsh(Z.T @ H @ Z).min())) + 0.5
    assert gs._skkt.factor(h, j, delta)
    rhs = np.random.default_rng(3).standard_normal(n + m)
    y = gs._ldl_solver(h, j, delta)(rhs)
    K = sps.csc_matrix(np.block([[H + delta * np.eye(n), Jm.T], [Jm, np.zeros((m, m))]]))
    y_ref = spla.spsolve(K, rhs)
    assert np.max(np.abs(y - y_ref)) <= 1e-9 * np.max(np.abs(y_ref))


def test_structured_factor_is_the_inertia_test():
    """The factorization fails exactly when H + delta I is not positive definite on the
    constraints' null space (its Cholesky is the inertia test; no copy of a factor)."""
    nlp, p, x, lam = _random_structured_nlp(seed=1)
    gs = make_solver(nlp, SolverOptions(backend="gauss-newton", gn_step="structured"))
    h, j, H, Jm = _dense_hessian_and_jacobian(gs, nlp, p, x, lam)
    m = nlp.n_g
    Z = np.linalg.svd(Jm)[2][m:].T
    lo = float(np.linalg.eigvalsh(Z.T @ H @ Z).min())
    for shift in (-1.0, -0.3, 0.3, 1.0):
        # shift the reduced Hessian's smallest eigenvalue to `shift` (the static 1e-8 aside)
        assert gs._skkt.factor(h, j, shift - lo) == (shift > 0), shift


def test_structured_step_falls_back_without_the_structure(capfd):
    """A constraint row across two instants breaks the per-instant elimination: the structured
    step says so in one line and solves with the SQP step's sparse LDL^T instead (same result)."""
    nlp, p, x0 = _toy(20)
    z = ca.SX.sym("z", 2)
    link = ca.Function("link", [z, ca.SX.sym("t", 0)], [z[0] - z[1] - 0.01])
    stages = list(nlp.stages) + [Stage("link", "link", "constraint", link, np.array([[0, 2]]), np.zeros((1, 0)))]
    nlp2 = AssembledNLP(nlp.n_x, nlp.n_p, stages, hessian="gauss-newton")
    nlp2.instant_blocks = (20, 2)
    sol = {}
    for step in ("sqp", "structured"):
        x, _, _, st = run(make_solver(nlp2, SolverOptions(tol=1e-10, backend="gauss-newton", gn_step=step)), nlp2, x0, p)
        assert st.converged and st.extra["gn_step"] == "sqp"
        sol[step] = x
    err = capfd.readouterr().err
    assert err.count("structured step unavailable") == 1 and "more than one instant" in err, err
    assert np.max(np.abs(sol["sqp"] - sol["structured"])) < 1e-12
