"""The receiver velocities' correlation (``gnss.velocity_tau_s``) and the heading bound."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.estimate import antenna_lever_arm
from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
from gnssmocap.estimator.problem import Problem, gnss_velocity_sigma_factor, make_spec
from gnssmocap.models.body import BodyDimensions
from gnssmocap.sim import SimConfig, simulate
from gnssmocap.sim.gnss import gauss_markov

_spec = importlib.util.spec_from_file_location("gnss_bound", Path(__file__).parents[1] / "benchmarks" / "gnss_bound.py")
gnss_bound = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gnss_bound)


def _ar1_mean_var(rho: float, M: int) -> float:
    """Exact variance of the mean of M stationary unit-variance AR(1) samples."""
    k = np.arange(1, M)
    return (1.0 + 2.0 * np.sum((1.0 - k / M) * rho**k)) / M


def test_velocity_factor_gives_the_correlated_mean_its_variance():
    t = np.arange(400) / 4.0
    f = gnss_velocity_sigma_factor(1.0, t)
    rho = np.exp(-0.25)
    assert np.isclose(f, np.sqrt((1 + rho) / (1 - rho)))
    # white residuals with the inflated sigma know a constant as well as the correlated data do
    assert abs(f**2 / len(t) / _ar1_mean_var(rho, len(t)) - 1.0) < 0.02
    # the same, on the simulator's own process: the spread of the mean over many sessions
    means = [gauss_markov(np.random.default_rng(i), 400, 0.25, 1.0, 1.0, 1).mean() for i in range(400)]
    assert 0.8 < np.var(means) / (f**2 / 400) < 1.25
    assert gnss_velocity_sigma_factor(0.0, t) == 1.0 and gnss_velocity_sigma_factor(1.0, t[:1]) == 1.0


def test_velocity_residuals_are_whitened_by_the_inflated_sigma():
    s = simulate(SimConfig(scenario="walking", seed=4, still_s=3.0, duration_s=10.0, ideal_subject=True))
    pre = preprocess(s, PreprocessConfig())
    tr = s.truth
    idx = np.searchsorted(tr.t_s, pre.t_s - 1e-9)
    seg = {n: st.segment for n, st in s.imus.items()}
    r = {}
    for tau in (0.0, 1.0):
        cfg = api.EstimatorConfig().with_overrides([f"gnss.velocity_tau_s={tau}"])
        spec = make_spec(seg, "full", len(pre.t_s), cfg, True, "pelvis")
        prob = Problem(spec)
        prob.set_lever_arm(antenna_lever_arm(s, pre, spec, cfg))
        p = prob.parameters(pre, cfg, BodyDimensions.from_height(s.subject.height_m))
        x = prob.layout.pack({n: {"p": tr.sensors[n].p_L[idx], "v": tr.sensors[n].v_L[idx], "q": tr.sensors[n].q_L[idx],
                                  "bw": tr.gyro_bias_S[n][idx], "ba": tr.acc_bias_S[n]} for n in spec.sensors})
        r[tau] = {name: np.asarray(prob.nlp.linearize(x, p, {name: np.arange(len(pre.t_s))})[0][2])[pre.gnss.k]
                  for name in ("gnss_velocity", "gnss_position")}
    f = gnss_velocity_sigma_factor(1.0, pre.gnss.t_epoch_s)
    assert f > 2.5
    v0, v1 = r[0.0]["gnss_velocity"], r[1.0]["gnss_velocity"]
    assert np.abs(v0).max() > 0.5  # the velocity errors are there, not a zero residual
    assert np.allclose(v1 * f, v0, atol=1e-9)
    assert np.allclose(r[1.0]["gnss_position"], r[0.0]["gnss_position"], atol=1e-12)  # positions untouched


def test_velocity_tau_must_be_a_finite_non_negative_time():
    for bad in ("-1", "nan", "true"):
        with pytest.raises(InputError, match="velocity_tau_s"):
            api.EstimatorConfig().with_overrides([f"gnss.velocity_tau_s={bad}"])
    assert api.EstimatorConfig().gnss.velocity_tau_s == 0.0  # white velocities by default, as before


def test_heading_bound_weighs_the_prior_against_the_fixes():
    rng = np.random.default_rng(2)
    t = np.arange(240) / 4.0
    track = np.stack([1.5 * t, 0.1 * t], axis=1)
    v = np.gradient(track, t, axis=0)
    err = gauss_markov(rng, len(t), 0.25, 30.0, 2.1, 2)
    verr = gauss_markov(rng, len(t), 0.25, 1.0, 0.4, 2)
    vel = {"err": verr, "v": v, "sigma": 0.4, "tau": 1.0}
    # a prior much tighter than the fixes keeps its own error; a loose one is overruled by them
    tight = gnss_bound.bound_rmse_heading(err, t, track, 2.1, 30.0, heading_prior_deg=0.01, heading_prior_error_deg=5.0, vel=vel)
    assert abs(tight["heading_smoother_signed_deg"] - 5.0) < 0.05
    loose = [gnss_bound.bound_rmse_heading(err, t, track, 2.1, 30.0, heading_prior_deg=1e3, heading_prior_error_deg=d, vel=vel)
             for d in (0.0, 5.0)]
    assert abs(loose[0]["heading_smoother_signed_deg"] - loose[1]["heading_smoother_signed_deg"]) < 1e-3
    # the velocities add heading information; taking them as white claims more than they hold
    pos = gnss_bound.bound_rmse_heading(err, t, track, 2.1, 30.0)
    pv = gnss_bound.bound_rmse_heading(err, t, track, 2.1, 30.0, vel=vel)
    pw = gnss_bound.bound_rmse_heading(err, t, track, 2.1, 30.0, vel={**vel, "tau": 0.0})
    assert pw["heading_sigma_deg"] < pv["heading_sigma_deg"] < pos["heading_sigma_deg"]


def test_diagnosis_splits_an_error_into_offset_heading_and_scale():
    spec = importlib.util.spec_from_file_location("gnss_diag", Path(__file__).parents[1] / "benchmarks" / "gnss_diag.py")
    diag = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(diag)
    t = np.linspace(0.0, 60.0, 300)
    track = np.stack([1.5 * t, 8.0 * np.sin(t / 7.0)], axis=1)
    r = track - track.mean(axis=0)
    psi, s, c = np.radians(2.0), 0.03, np.array([1.0, -0.5])
    d = c + psi * np.stack([-r[:, 1], r[:, 0]], axis=1) + s * r
    out = diag.decompose(d, track)
    assert abs(out["heading_fit_deg"] - 2.0) < 1e-9 and abs(out["scale_pct"] - 3.0) < 1e-9
    assert abs(out["offset_m"] - np.hypot(1.0, -0.5)) < 1e-9 and out["rest_m"] < 1e-9
