"""The filter step's cheaper forms against their references: the shifted parameter vector
against the full refill, the elimination's per-row tangent-space assembly against the dense
form, the Cholesky / QR linear algebra against the pseudo-inverse / SVD."""

import numpy as np
import pytest
import scipy.linalg

from gnssmocap import api
from gnssmocap.estimator import elimination as E
from gnssmocap.estimator import problem as PR
from gnssmocap.estimator import shifted_parameters as SP
from gnssmocap.sim import SimConfig, simulate


@pytest.mark.parametrize("overrides", [[], ["gnss.error_model=markov"]], ids=["white", "markov"])
def test_shifted_parameters_equal_the_full_refill(overrides, monkeypatch):
    """Every shifted vector of a run equals Problem.parameters for the same window to 0.0,
    through GNSS epochs rejected by the gate (outliers) and the refills they cause."""
    s = simulate(SimConfig(scenario="walking", seed=3, still_s=3.0, duration_s=7.0, gnss_outlier_fraction=0.15))
    cfg = api.EstimatorConfig(solver="filter", window=4, filter_max_iter=3).with_overrides(overrides)
    last = {}
    refill = PR.Problem.parameters

    def parameters(self, pre, c, dims, **kw):
        last[id(self)] = (pre, c, dims, kw)
        return refill(self, pre, c, dims, **kw)

    shift = SP.ShiftedParameters.shift
    seen = {"n": 0, "diff": 0.0}

    def checked(self, p_prev, k, arrival):
        p = shift(self, p_prev, k, arrival)
        pre, c, dims, kw = last[id(self.problem)]
        ref = refill(self.problem, pre, c, dims, **dict(kw, k0=k - self.n_inst + 1, arrival=arrival))
        seen["n"] += 1
        seen["diff"] = max(seen["diff"], float(np.max(np.abs(p - ref))))
        return p

    monkeypatch.setattr(PR.Problem, "parameters", parameters)
    monkeypatch.setattr(SP.ShiftedParameters, "shift", checked)
    est = api.estimate(s, cfg)
    assert seen["n"] > 50  # the steady state is shifted (70 steps, window 4)
    assert len(est.gnss_rejected_k) > 0  # the gate's refills were exercised
    assert seen["diff"] == 0.0


@pytest.fixture(scope="module")
def window():
    """A three-instant walking window at the initial guess (residuals not zero), with GNSS,
    and a prior on its first instant at another point (velocities 0.3 m/s off)."""
    from test_filter import walking_window

    prob, pre, cfg, dims, k0, priors, x, z_bar = walking_window(gnss=True)
    rng = np.random.default_rng(6)
    nz = len(z_bar)
    A = rng.normal(size=(nz, nz))
    prior = (z_bar, rng.normal(size=nz), A @ A.T + nz * np.eye(nz))
    p = prob.parameters(pre, cfg, dims, k0=k0, arrival=prior)
    return prob, x, p, prior


@pytest.mark.parametrize("oc", [False, True], ids=["plain", "observability-constraint"])
@pytest.mark.parametrize("transport", [False, True], ids=["", "transport"])
def test_tangent_row_information_equals_the_dense_form(window, oc, transport):
    prob, x, p, prior = window
    rng = np.random.default_rng(2)
    xj = x + 1e-3 * rng.normal(size=len(x))  # first-estimate Jacobians at another point
    for jacobian_at in (None, xj):
        lin = E.StepLinearization(prob, x, p, [0, 1], heading_transport=transport, observability_constraint=oc,
                                  jacobian_at=jacobian_at)
        assert lin._tangent_rows() is not None  # the per-row form, not the fallback
        for j, pr, nb in [(0, None, True), (0, lin.own_prior(), True), (1, prior, True), (1, prior, False), (0, None, False)]:
            a, b = lin.information(j, pr, neighbour=nb), lin.information_dense(j, pr, neighbour=nb)
            for u, v in zip(a, b):
                assert u.shape == v.shape
                if v.size:
                    assert np.max(np.abs(u - v)) <= 1e-11 * np.max(np.abs(v)), (j, nb)


def _reference_marginal(Lam, A0, n0, g):
    """marginal_information with an SVD null space, the pseudo-inverse and the projection."""
    N = scipy.linalg.null_space(A0, rcond=1e-10)
    L00, L0r = N.T @ Lam[:n0, :n0] @ N, N.T @ Lam[:n0, n0:]
    Li = np.linalg.pinv(L00, rcond=1e-12, hermitian=True)
    Lm = Lam[n0:, n0:] - L0r.T @ Li @ L0r
    w, V = np.linalg.eigh(0.5 * (Lm + Lm.T))
    return (V * np.clip(w, 0, None)) @ V.T, g[n0:] - L0r.T @ Li @ (N.T @ g[:n0])


@pytest.mark.parametrize("case", ["definite", "singular-block", "semi-definite-marginal"])
def test_cholesky_marginal_equals_the_pseudo_inverse(case):
    rng = np.random.default_rng(11)
    n0, nr, m = 30, 20, 6
    n = n0 + nr
    J = rng.normal(size=(3 * n, n))
    if case == "singular-block":  # x_0 has directions nothing observes: the pseudo-inverse's case
        J[:, :4] = 0.0
    if case == "semi-definite-marginal":  # directions of the rest nothing observes
        J[:, n0 : n0 + 3] = 0.0
    Lam = J.T @ J
    A0 = rng.normal(size=(m, n0))
    g = rng.normal(size=n)
    Lm, gm = E.marginal_information(Lam, A0, n0, g=g)
    Lr, gr = _reference_marginal(Lam, A0, n0, g)
    scale = np.max(np.abs(Lr))
    assert np.max(np.abs(Lm - Lr)) <= 1e-10 * scale
    assert np.max(np.abs(gm - gr)) <= 1e-10 * np.max(np.abs(gr))
    assert np.linalg.eigvalsh(Lm).min() >= -1e-12 * scale


def test_null_space_and_psd_pinv_equal_their_references():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(18, 84))
    N = E.null_space(A, 84)
    R = scipy.linalg.null_space(A, rcond=1e-10)
    assert N.shape == R.shape
    assert np.allclose(N.T @ N, np.eye(N.shape[1]), atol=1e-12)
    assert np.allclose(N @ N.T, R @ R.T, atol=1e-12)  # the same subspace
    A[5] = A[3] + A[4]  # rank-deficient rows: the SVD's rank decision
    assert E.null_space(A, 84).shape == (84, 84 - 17)
    B = rng.normal(size=(60, 40))
    for M in (B.T @ B, B[:, :30].T @ B[:, :30], (B[:10].T @ B[:10])):  # definite, definite, rank 10 of 40
        P, Q = E.psd_pinv(M), np.linalg.pinv(M, rcond=1e-12, hermitian=True)
        assert np.max(np.abs(P - Q)) <= 1e-9 * np.max(np.abs(Q))
