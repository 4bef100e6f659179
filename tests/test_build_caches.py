"""Per-process caches of the smoother's build: the assembled sparsity patterns shared by
problems that put their entries in the same places, the code-generation stage keys, and the
estimate command's imports. Pure overhead: each gives what it replaces, exactly."""

import subprocess
import sys

import casadi as ca
import numpy as np

from gnssmocap.estimator import assembly as A
from gnssmocap.estimator import codegen as C


def _nlp(loss=None, scale=3.0):
    z = ca.SX.sym("z", 4)
    th = ca.SX.sym("th", 3 if loss is None else 4)
    r = ca.vertcat((z[2:4] - z[0:2] - th[0:2]) / th[2], 0.3 * ca.sin(z[0]) * z[3])
    F = ca.Function("dyn", [z, th], [r])
    z1 = ca.SX.sym("z", 2)
    t1 = ca.SX.sym("t", 1)
    G = ca.Function("c", [z1, t1], [ca.vertcat(ca.sumsqr(z1) - t1, z1[0] * z1[1])])
    n = 30
    nx = 2 * n
    n_th = F.size1_in(1)
    npar = n_th * (n - 1) + n
    var_dyn = np.array([[2 * k, 2 * k + 1, 2 * k + 2, 2 * k + 3] for k in range(n - 1)])
    par_dyn = np.arange(n_th * (n - 1)).reshape(n - 1, n_th)
    var_c = np.array([[2 * k + 1, 2 * k] for k in range(n)])
    par_c = n_th * (n - 1) + np.arange(n)[:, None]
    kind = "cost" if loss is None else "robust"
    stages = [A.Stage("dyn", "dyn", kind, F, var_dyn, par_dyn, loss=loss),
              A.Stage("c", "c", "constraint", G, var_c, par_c, lbg=[0.0, -np.inf], ubg=[0.0, 1.0])]
    rng = np.random.default_rng(1)
    p = np.abs(rng.normal(size=npar)) + 0.5
    if loss is not None:
        p[par_dyn[:, -1]] = scale
    return A.AssembledNLP(nx, npar, stages), rng.normal(size=nx), p, rng.normal(size=2 * n)


def _derivatives(nlp, x, p, lam):
    f, g = nlp.fun_options["grad_f"](x, p)
    _, J = nlp.fun_options["jac_g"](x, p)
    H = nlp.fun_options["hess_lag"](x, p, 1.3, lam)
    return [np.array(f), np.array(g), J.full(), H.full()], (J.sparsity(), H.sparsity())


def test_a_cached_pattern_gives_the_uncached_problem_exactly(monkeypatch):
    A._PATTERN_CACHE.clear()
    nlp1, x, p, lam = _nlp()
    assert len(A._PATTERN_CACHE) == 4  # gradient sum, Jacobian pattern, Hessian pattern and sum
    d1, sp1 = _derivatives(nlp1, x, p, lam)
    calls = []
    monkeypatch.setattr(A, "_ccs_uncached", lambda *a: calls.append(a))
    monkeypatch.setattr(A, "_sum_matrix_uncached", lambda *a: calls.append(a))
    nlp2, *_ = _nlp()  # the same places: every pattern from the cache
    assert not calls
    d2, sp2 = _derivatives(nlp2, x, p, lam)
    for a, b in zip(d1, d2):
        np.testing.assert_array_equal(a, b)
    assert sp1[0] == sp2[0] and sp1[1] == sp2[1]
    monkeypatch.undo()
    A._PATTERN_CACHE.clear()
    nlp3, *_ = _nlp()  # built afresh: the same again
    d3, _ = _derivatives(nlp3, x, p, lam)
    for a, b in zip(d1, d3):
        np.testing.assert_array_equal(a, b)


def test_another_pattern_is_not_taken_from_the_cache():
    """A robust stage whose Hessian fills more entries (its J^T r r^T J term) than the
    least-squares one gets its own Hessian pattern; the constraints' Jacobian is shared."""
    A._PATTERN_CACHE.clear()
    ls, x, p, lam = _nlp()
    n_ls = len(A._PATTERN_CACHE)
    rob, x2, p2, lam2 = _nlp(loss="cauchy")
    assert rob.hess_sparsity.nnz() > ls.hess_sparsity.nnz()
    assert len(A._PATTERN_CACHE) == n_ls + 2  # its Hessian pattern and summation matrix
    assert rob.jac_sparsity == ls.jac_sparsity
    # and the robust problem's derivatives are its own (against CasADi's of the whole NLP)
    X = ca.MX.sym("x", rob.n_x)
    P = ca.MX.sym("p", rob.n_p)
    L = 1.3 * rob.nlp["f"] + ca.dot(ca.DM(lam2), rob.nlp["g"])
    ref = ca.Function("h", [X, P], [ca.triu(ca.hessian(ca.substitute(L, ca.vertcat(rob.nlp["x"], rob.nlp["p"]), ca.vertcat(X, P)), X)[0])])
    H = rob.fun_options["hess_lag"](x2, p2, 1.3, lam2).full()
    assert np.allclose(H, ref(x2, p2).full(), atol=1e-10)


def test_stage_keys_are_memoised_by_function_identity():
    opts = C.CodegenOptions(compiler=sys.executable)  # any executable: only its --version is read
    z = ca.SX.sym("z", 2)
    f1 = ca.Function("a", [z], [ca.sumsqr(z)])
    f2 = ca.Function("a", [z], [ca.sumsqr(z) + 1])
    k1 = C.stage_key([f1], opts)
    assert k1 == C._stage_key([f1], opts)
    assert C.stage_key([f1], opts) == k1
    assert C.stage_key([f2], opts) == C._stage_key([f2], opts) != k1


def test_the_estimate_command_does_not_load_the_receiver_decoders():
    code = ("import sys; from gnssmocap.cli import main\n"
            "try:\n    main(['estimate', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('pyubx2', 'pynmeagps', 'scipy.stats') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"


def _nlp_with_pairs(pairs, late):
    """``_nlp``'s problem plus a cost stage on pairs of states (``pairs``: rows of two x
    indices; a window's stance-height pairs), assembled with it as a late stage or not."""
    base, x, p, lam = _nlp()
    z = ca.SX.sym("z", 2)
    th = ca.SX.sym("th", 1)
    F = ca.Function("pair", [z, th], [ca.vertcat((z[1] - z[0]) / th[0], 0.1 * z[0] * z[1])])
    var = np.asarray(pairs, dtype=np.int64)
    par = base.n_p + np.arange(len(var))[:, None]
    stages = base.stages + [A.Stage("pairs", "pairs", "cost", F, var, par)]
    p2 = np.r_[p, 0.5 + 0.1 * np.arange(len(var))]
    return A.AssembledNLP(base.n_x, base.n_p + len(var), stages, late_stages=("pairs",) if late else ()), x, p2, lam


def test_late_stages_are_summed_apart_and_share_the_other_stages_patterns(monkeypatch):
    """A stage assembled late (``AssembledNLP(late_stages=)``: a window's stance-height pairs)
    gives the problem assembled in one piece: the same patterns and derivatives to round-off;
    and a second problem whose late stage sits elsewhere takes every other pattern from the
    cache (none of the other stages' patterns is built again, none of the late ones is kept)."""
    A._PATTERN_CACHE.clear()
    one, x, p, lam = _nlp_with_pairs([[1, 9], [9, 21], [30, 41]], late=False)
    split, *_ = _nlp_with_pairs([[1, 9], [9, 21], [30, 41]], late=True)
    (d1, sp1), (d2, sp2) = _derivatives(one, x, p, lam), _derivatives(split, x, p, lam)
    assert sp1[0] == sp2[0] and sp1[1] == sp2[1]
    for a, b in zip(d1, d2):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.abs(b).max())
    n_cached = len(A._PATTERN_CACHE)
    built = []
    real_ccs, real_sum = A._ccs_uncached, A._sum_matrix_uncached
    monkeypatch.setattr(A, "_ccs_uncached", lambda *a: built.append(len(a[2])) or real_ccs(*a))
    monkeypatch.setattr(A, "_sum_matrix_uncached", lambda *a: built.append(len(a[1])) or real_sum(*a))
    moved, x3, p3, lam3 = _nlp_with_pairs([[3, 11], [11, 25]], late=True)
    assert len(A._PATTERN_CACHE) == n_cached
    # only the late stage's entries built: its 2 rows' gradient (2 x 2), Hessian (2 x 3 entries)
    assert sorted(built) == [4, 6, 6]
    monkeypatch.undo()
    ref, *_ = _nlp_with_pairs([[3, 11], [11, 25]], late=False)
    (d3, sp3), (d4, sp4) = _derivatives(moved, x3, p3, lam3), _derivatives(ref, x3, p3, lam3)
    assert sp3[1] == sp4[1]
    for a, b in zip(d3, d4):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.abs(b).max())
