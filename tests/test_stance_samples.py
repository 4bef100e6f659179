"""Zero velocity at every stance sample through the increments (``terms.stance_samples``):
its preintegrated summary against direct integration, its residual at the simulated truth of
flat and rolling feet, its teeth, and the switch off leaving the problem as it was."""

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.estimator.estimate import antenna_lever_arm
from gnssmocap.estimator.increments import compute_increments, stance_sample_means, stream_offset_s
from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
from gnssmocap.estimator.problem import Problem, make_spec
from gnssmocap.models.body import BodyDimensions
from gnssmocap.sim import SimConfig, simulate


def _truth(session, cfg):
    """The problem at the truth of a noise-free session, stance (instants and samples) the
    simulator's contacts."""
    pre = preprocess(session, PreprocessConfig(gnss_rule="exact"))
    tr = session.truth
    idx = np.searchsorted(tr.t_s, pre.t_s - 1e-9)
    for foot in pre.stance:
        st = session.imus[foot]
        pre.stance[foot] = tr.contacts[st.segment][idx]
        off = stream_offset_s(session, st)
        j = np.clip(np.searchsorted(tr.t_s, np.asarray(st.t_s) + off - 1e-9), 0, len(tr.t_s) - 1)
        inc = pre.increments[foot]
        pre.stance_samples[foot] = stance_sample_means(st, pre.t_s, tr.contacts[st.segment][j], inc.bw_lin, inc.ba_lin, off)
    seg = {n: s.segment for n, s in session.imus.items()}
    spec = make_spec(seg, "full", len(pre.t_s), cfg, True, "pelvis", height_pairs=())
    prob = Problem(spec)
    prob.set_lever_arm(antenna_lever_arm(session, pre, spec, cfg))
    p = prob.parameters(pre, cfg, BodyDimensions.from_height(session.subject.height_m))
    states = {n: {"p": tr.sensors[n].p_L[idx], "v": tr.sensors[n].v_L[idx], "q": tr.sensors[n].q_L[idx],
                  "bw": tr.gyro_bias_S[n][idx], "ba": tr.acc_bias_S[n]} for n in spec.sensors}
    return prob, prob.layout.pack(states), p, pre


def _stance_samples(prob, x, p):
    st = next(s for s in prob.nlp.stages if s.name == "stance_samples")
    val = prob.nlp.linearize(x, p, {"stance_samples": np.arange(st.n_inst)})[0][2]
    on = p[prob.params.block("stance_samples")[:, -1]] > 0
    return np.linalg.norm(val, axis=1), on


def _cfg(*overrides):
    return api.EstimatorConfig(gnss_rule="exact").with_terms(stance_samples="penalty").with_overrides(list(overrides))


@pytest.fixture(scope="module")
def flat_walk():
    return simulate(SimConfig(seed=3, noise_free=True, still_s=4.0, duration_s=14.0, ideal_subject=True))


@pytest.fixture(scope="module")
def rolling_walk():
    return simulate(SimConfig(seed=3, noise_free=True, rolling_feet=True, still_s=4.0, duration_s=14.0, ideal_subject=True))


def test_sample_means_equal_the_increments_to_each_sample(flat_walk):
    """The summary's dv, tau, dR and J_v_ba are the means of the increments integrated from
    t_k to each flagged sample on its own (the same scheme with t_k+1 = that sample)."""
    st = flat_walk.imus["foot_l"]
    t = np.asarray(st.t_s)
    tk = np.array([t[100] + 0.3e-3, t[100] + 0.1003, t[100] + 0.2003])
    flags = np.zeros(len(t), bool)
    inside = np.flatnonzero((t > tk[0]) & (t < tk[1]))
    chosen = inside[[1, 4, 9, 15]]
    flags[chosen] = True
    flags[np.flatnonzero((t > tk[1]) & (t < tk[2]))[-1]] = True  # one sample in the second interval
    m = stance_sample_means(st, tk, flags, bw_lin=np.array([0.01, -0.02, 0.005]), ba_lin=np.array([0.1, 0.0, -0.05]))
    assert m.n.tolist() == [4, 1]
    ref = [compute_increments(st, np.array([tk[0], t[i]]), bw_lin=np.array([0.01, -0.02, 0.005]),
                              ba_lin=np.array([0.1, 0.0, -0.05])) for i in chosen]
    assert m.tau_s[0] == pytest.approx(np.mean(t[chosen] - tk[0]), abs=1e-12)
    np.testing.assert_allclose(m.dv[0], np.mean([r.dv[0] for r in ref], axis=0), atol=1e-7)
    np.testing.assert_allclose(m.J_v_ba[0], np.mean([r.J_v_ba[0] for r in ref], axis=0), atol=1e-7)
    np.testing.assert_allclose(m.J_v_bw[0], np.mean([r.J_v_bw[0] for r in ref], axis=0), atol=1e-7)
    from gnssmocap.models.rotations import quat_to_matrix

    np.testing.assert_allclose(m.dR[0], np.mean([quat_to_matrix(r.dq[0]) for r in ref], axis=0), atol=1e-7)
    # the middle (2nd of 4) stance sample's rotation
    np.testing.assert_allclose(np.abs(m.dq_mid[0] @ ref[1].dq[0]), 1.0, atol=1e-9)


def test_residual_vanishes_at_the_truth_of_still_feet(flat_walk):
    r, on = _stance_samples(*_truth(flat_walk, _cfg())[:3])
    assert on.sum() > 100
    assert r[on].max() < 0.05, r[on].max()  # whitened: < 0.05 sigma (integration error only)


def test_residual_at_the_truth_of_rolling_feet(rolling_walk):
    """Rolling feet: the contact point is still, the sensor is not (rockers at 1-6 rad/s). At the
    default (turning) sigma the rolling-law residual stays within ~1.5 sigma; at one constant
    sigma it is far below the sensor point's, which stops a sensor that moves."""
    r, on = _stance_samples(*_truth(rolling_walk, _cfg())[:3])
    assert on.sum() > 100
    assert r[on].max() < 2.0 and np.sqrt(np.mean(r[on] ** 2)) < 0.7, (r[on].max(), np.sqrt(np.mean(r[on] ** 2)))
    rr, _ = _stance_samples(*_truth(rolling_walk, _cfg("sigmas.zero_velocity_turn_m=1e-9"))[:3])
    rs, _ = _stance_samples(*_truth(rolling_walk, _cfg("sigmas.zero_velocity_turn_m=1e-9").with_terms(contact_point="sensor"))[:3])
    rms = lambda a: float(np.sqrt(np.mean(a[on] ** 2)))  # noqa: E731
    assert rs[on].max() > 40.0  # the sensor point moves at ~1 m/s in the rockers
    assert rms(rr) < 0.2 * rms(rs) and rr[on].max() < 0.2 * rs[on].max(), (rms(rr), rms(rs), rr[on].max(), rs[on].max())


def test_a_wrong_velocity_or_tilt_is_large(flat_walk):
    prob, x, p, _ = _truth(flat_walk, _cfg())
    L = prob.layout
    y = x.copy()
    y[L.idx("foot_l", "v")[:, 0]] += 0.1  # 0.1 m/s forward at every instant
    r, on = _stance_samples(prob, y, p)
    foot_l = np.zeros_like(on)
    foot_l[: len(on) // 2] = True  # stage rows: foot_l's intervals, then foot_r's
    assert prob.spec.feet[0] == "foot_l"
    assert r[on & foot_l].min() > 3.0
    z = x.copy()
    q = x[L.idx("foot_r", "q")]  # a 2-deg tilt: gravity leaks into the velocity over tau ~ 0.05 s
    z[L.idx("foot_r", "q")] = q + 0.5 * np.deg2rad(2.0) * np.column_stack([-q[:, 1], q[:, 0], -q[:, 3], q[:, 2]])
    r, on = _stance_samples(prob, z, p)
    assert np.median(r[on & ~foot_l]) > 0.5


def test_off_leaves_the_problem_as_it_was(flat_walk):
    """Off (the default): no stage, no parameter, and the structure's key (hence the compiled
    code's cache) without the new fields; constraint mode puts it into g."""
    cfg = api.EstimatorConfig(gnss_rule="exact")
    assert cfg.terms.stance_samples == "off"
    prob, _, _, _ = _truth(flat_walk, cfg)
    assert "stance_samples" not in prob.params.names()
    assert all(s.name != "stance_samples" for s in prob.nlp.stages)
    assert "stance_samples" not in prob.spec.key()
    on, _, _, _ = _truth(flat_walk, cfg.with_terms(stance_samples="constraint"))
    st = next(s for s in on.nlp.stages if s.name == "stance_samples")
    assert st.kind == "constraint" and "stance_samples" in on.spec.key()
    assert on.layout.n_x == prob.layout.n_x


@pytest.mark.slow
def test_smoother_with_the_term_converges_and_tracks_the_feet():
    """A short realistic walk (noise, GNSS): penalty and constraint converge; the feet's
    tracks are no worse than without the term (1 cm)."""
    s = simulate(SimConfig(seed=1, still_s=4.0, duration_s=12.0))
    tr = s.truth
    err = {}
    for mode in ("off", "penalty", "constraint"):
        est = api.estimate(s, api.EstimatorConfig().with_terms(stance_samples=mode))
        assert est.converged, mode
        idx = np.searchsorted(tr.t_s, est.t_s - 1e-9)
        err[mode] = max(float(np.sqrt(np.mean(np.sum((est.sensors[f].p_L - tr.sensors[f].p_L[idx]) ** 2, axis=1))))
                        for f in ("foot_l", "foot_r"))
    assert err["penalty"] < err["off"] + 0.01 and err["constraint"] < err["off"] + 0.01, err


def test_a_window_takes_its_own_intervals_and_leaves_the_covered_ones_when_asked(flat_walk):
    """The filter's and the windowed smoother's problems start at instant k0: the term's
    parameters are those of intervals k0 .. k0+n-2; ``uncovered`` drops the intervals whose two
    ends are stance instants."""
    cfg = _cfg()
    prob, _, p_full, pre = _truth(flat_walk, cfg)
    seg = {n: s.segment for n, s in flat_walk.imus.items()}
    n, k0 = 12, 57
    win = Problem(make_spec(seg, "full", n, cfg, True, "pelvis"))
    win.set_lever_arm(prob._lever_S)
    dims = BodyDimensions.from_height(flat_walk.subject.height_m)
    p_win = win.parameters(pre, cfg, dims, k0=k0)
    K = len(pre.t_s) - 1
    full = p_full[prob.params.block("stance_samples")]
    part = p_win[win.params.block("stance_samples")]
    for i, _ in enumerate(prob.spec.feet):
        np.testing.assert_array_equal(part[i * (n - 1) : (i + 1) * (n - 1)], full[i * K + k0 : i * K + k0 + n - 1])
    unc = Problem(make_spec(seg, "full", len(pre.t_s), cfg.with_terms(stance_samples_where="uncovered"), True, "pelvis"))
    unc.set_lever_arm(prob._lever_S)
    flag_u = unc.parameters(pre, cfg.with_terms(stance_samples_where="uncovered"), dims)[unc.params.block("stance_samples")][:, -1]
    flag_a = full[:, -1]
    both = np.concatenate([pre.stance[f][:-1] & pre.stance[f][1:] for f in prob.spec.feet])
    assert flag_a[both].sum() > 20  # still feet: most stance samples lie between two stance instants
    assert not flag_u[both].any() and np.array_equal(flag_u[~both], flag_a[~both])


def test_preprocessing_gives_the_sample_means_only_when_asked(flat_walk):
    """``PreprocessConfig.stance_samples`` (set by the estimator when the term is on) adds the
    means for every foot; without them a problem with the term on refuses to fill its
    parameters rather than leave the term silently inert."""
    pre0 = preprocess(flat_walk, PreprocessConfig(gnss_rule="exact"))
    assert pre0.stance_samples == {}
    pre1 = preprocess(flat_walk, PreprocessConfig(gnss_rule="exact", stance_samples=True))
    assert set(pre1.stance_samples) == set(pre1.stance) == {"foot_l", "foot_r"}
    for f, m in pre1.stance_samples.items():
        assert m.n.shape == (len(pre1.t_s) - 1,) and m.n.sum() > 100
        np.testing.assert_array_equal(pre1.increments[f].dv, pre0.increments[f].dv)  # the increments unchanged
    cfg = _cfg()
    seg = {n: s.segment for n, s in flat_walk.imus.items()}
    prob = Problem(make_spec(seg, "full", len(pre0.t_s), cfg, True, "pelvis", height_pairs=()))
    with pytest.raises(ValueError, match="stance_samples=True"):
        prob.parameters(pre0, cfg, BodyDimensions.from_height(flat_walk.subject.height_m))
