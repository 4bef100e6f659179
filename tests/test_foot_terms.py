"""Foot terms (tilt from gravity in stance, zero velocity at the rolling contact point, the
stance-height prior) against the truth of simulated walks with rolling feet and a ramp."""

import dataclasses

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.estimator.estimate import antenna_lever_arm
from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
from gnssmocap.estimator.problem import Problem, make_spec, stance_height_pairs
from gnssmocap.io.session import Contacts
from gnssmocap.models.body import BodyDimensions
from gnssmocap.sim import SimConfig, simulate


def _truth_problem(session, cfg, pairs=True):
    """The problem at the truth of a noise-free session (stance = the simulator's contacts)."""
    pre = preprocess(session, PreprocessConfig(gnss_rule="exact"))
    tr = session.truth
    idx = np.searchsorted(tr.t_s, pre.t_s - 1e-9)
    for foot in pre.stance:
        pre.stance[foot] = tr.contacts[session.imus[foot].segment][idx]
    seg = {n: st.segment for n, st in session.imus.items()}
    feet = tuple(n for n, sg in seg.items() if sg.startswith("foot"))
    spec = make_spec(seg, "full", len(pre.t_s), cfg, True, "pelvis",
                     height_pairs=stance_height_pairs(pre, feet) if pairs else None)
    prob = Problem(spec)
    prob.set_lever_arm(antenna_lever_arm(session, pre, spec, cfg))
    dims = BodyDimensions.from_height(session.subject.height_m)
    p = prob.parameters(pre, cfg, dims)
    states = {n: {"p": tr.sensors[n].p_L[idx], "v": tr.sensors[n].v_L[idx], "q": tr.sensors[n].q_L[idx],
                  "bw": tr.gyro_bias_S[n][idx], "ba": tr.acc_bias_S[n]} for n in spec.sensors}
    return prob, prob.layout.pack(states), p, pre


def _residuals(prob, x, p):
    sel = {st.name: np.arange(st.n_inst) for st in prob.nlp.stages}
    return {st.name: val for st, vi, val, jac in prob.nlp.linearize(x, p, sel)}


@pytest.fixture(scope="module")
def rolling_walk():
    return simulate(SimConfig(seed=3, noise_free=True, rolling_feet=True, still_s=4.0, duration_s=14.0, ideal_subject=True))


def test_rolling_walk_moves_the_sensor_in_contact(rolling_walk):
    """The simulator's rolling feet: in contact the sensor moves (rockers, rocking flat foot)."""
    tr = rolling_walk.truth
    c = tr.contacts["foot_l"] & (tr.t_s > 5.0)
    speed = np.linalg.norm(tr.segments["foot_l"].v_L[c], axis=1)
    assert speed.max() > 0.2  # the rockers: ~1-3 rad/s about a pivot ~0.1-0.2 m away
    # the default simulator keeps flat, still feet in contact
    s0 = simulate(SimConfig(seed=3, noise_free=True, still_s=4.0, duration_s=14.0, ideal_subject=True))
    c0 = s0.truth.contacts["foot_l"]
    assert np.abs(s0.truth.segments["foot_l"].v_L[c0]).max() < 1e-9


def test_new_residuals_vanish_at_the_truth_of_a_rolling_walk(rolling_walk):
    # the models compared at one constant zero-velocity sigma (its turning part off)
    cfg = api.EstimatorConfig(gnss_rule="exact").with_terms(contact_point="rolling").with_overrides(
        ["sigmas.zero_velocity_turn_m=1e-9"])
    prob, x, p, pre = _truth_problem(rolling_walk, cfg)
    res = _residuals(prob, x, p)
    # contact point at rest (whitened by 0.02 m/s): what is left is the rolling law's blend of
    # heel and toe within a few degrees of foot-flat (residuals.CONTACT_SWITCH_PITCH), where the
    # simulator's rockers already turn at ~1 rad/s about the heel or the toe
    on = np.concatenate([pre.stance[f] for f in prob.spec.feet])
    r_roll = np.linalg.norm(res["contacts"], axis=1)[on]
    # tilt: the rocking flat foot accelerates its sensor a little (alpha r: < 0.5 sigma)
    assert np.abs(res["stance_tilt"]).max() < 0.5, np.abs(res["stance_tilt"]).max()
    # level ground: the quietest instant of each stance repeats the sensor height within the
    # heel rocking's few millimetres (sigma 5 mm)
    assert np.abs(res["stance_height"]).max() < 1.0, np.abs(res["stance_height"]).max()
    assert len(res["stance_height"]) >= 6
    # the sensor-point zero velocity is far off in the same contacts
    prob0, x0, p0, _ = _truth_problem(rolling_walk, cfg.with_terms(contact_point="sensor"))
    r_sens = np.linalg.norm(_residuals(prob0, x0, p0)["contacts"], axis=1)[on]
    rms = lambda r: float(np.sqrt(np.mean(r * r)))  # noqa: E731
    assert rms(r_roll) < 0.15 * rms(r_sens) and r_roll.max() < 0.15 * r_sens.max(), (rms(r_roll), rms(r_sens))
    assert r_sens.max() > 20.0  # the sensor point moves at > 0.4 m/s in the rockers
    # the default sigma's turning part (0.1 m x |omega|) covers a sensor ~0.1 m from the pivot
    # of a foot turning fast; a still foot keeps 0.02 m/s
    prob1, x1, p1, _ = _truth_problem(rolling_walk, cfg.with_terms(contact_point="sensor").with_overrides(
        ["sigmas.zero_velocity_turn_m=0.1"]))
    r_turn = np.linalg.norm(_residuals(prob1, x1, p1)["contacts"], axis=1)[on]
    assert r_turn.max() < 3.0 and rms(r_turn) < 0.5 * rms(r_sens), (r_turn.max(), rms(r_turn), rms(r_sens))
    assert np.all(r_turn <= r_sens + 1e-12)  # the sigma only grows
    # and the terms have teeth: a 1-deg tilt of the feet, a 1 cm step of the left foot
    L = prob.layout
    y = x.copy()
    for foot in ("foot_l", "foot_r"):
        q = x[L.idx(foot, "q")]
        y[L.idx(foot, "q")] = q + 0.5 * np.deg2rad(1.0) * np.column_stack([-q[:, 1], q[:, 0], -q[:, 3], q[:, 2]])
    assert np.abs(_residuals(prob, y, p)["stance_tilt"]).max() > 1.0
    z = x.copy()
    z[L.idx("foot_l", "p")[len(pre.t_s) // 2 :, 2]] += 0.01
    assert np.abs(_residuals(prob, z, p)["stance_height"]).max() > 1.0


def test_forefoot_pivot_at_the_ball_matches_a_foot_rolling_over_its_ball(rolling_walk):
    """The simulator's rolling foot pivots about the ball of the foot while its heel rises (the
    metatarsal heads, as a real foot): the rolling law with the ball as the forefoot pivot (the
    default) leaves the contact residual small at the truth; with the toe tip (the model before
    it) the residual is several times larger in the push-off instants."""
    cfg = api.EstimatorConfig(gnss_rule="exact").with_overrides(["sigmas.zero_velocity_turn_m=1e-9"])
    assert cfg.terms.forefoot_pivot == "ball"
    dims = BodyDimensions.from_height(rolling_walk.subject.height_m)
    sole = dims.sole_points()
    assert sole["heel"][0] < sole["ball"][0] < sole["toe"][0]  # on the sole, between heel and toe
    assert sole["ball"][0] - sole["heel"][0] == pytest.approx(0.675 * dims.foot_length_m)
    res = {}
    for pivot in ("ball", "toe"):
        prob, x, p, pre = _truth_problem(rolling_walk, cfg.with_terms(forefoot_pivot=pivot))
        on = np.concatenate([pre.stance[f] for f in prob.spec.feet])
        res[pivot] = np.linalg.norm(_residuals(prob, x, p)["contacts"], axis=1)[on]
    # push-off instants: where the two pivots predict different sensor velocities
    push = res["toe"] > 3.0
    assert push.sum() >= 4, push.sum()
    assert np.median(res["ball"][push]) < 0.25 * np.median(res["toe"][push]), (res["ball"][push], res["toe"][push])
    assert res["ball"].max() < 0.3 * res["toe"].max(), (res["ball"].max(), res["toe"].max())


def _foot_track_rmse(est, session, foot="foot_l"):
    tr = session.truth
    idx = np.searchsorted(tr.t_s, est.t_s - 1e-9)
    d = est.sensors[foot].p_L - tr.sensors[foot].p_L[idx]
    d -= d[0]  # the start point is not observable without GNSS: compare the tracks
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


@pytest.mark.slow
def test_rolling_contact_point_beats_the_sensor_point_on_a_rolling_walk():
    """Feet that roll in contact (given contacts, no GNSS): zero velocity at the contact point
    tracks the feet better than at the sensor, which stops a sensor that moves."""
    s = simulate(SimConfig(seed=1, rolling_feet=True, still_s=4.0, duration_s=16.0, ideal_subject=True))
    tr = s.truth  # the simulator's contacts (heel and toe rockers included) as given contacts
    s = dataclasses.replace(s, contacts=Contacts(tr.t_s, {f: tr.contacts[f].copy() for f in ("foot_l", "foot_r")}))
    # the default's settle rule keeps the feet's whole 4 s still run in their bias about up (a
    # 2-s rest is too short to test the first 2 s against; the simulated gyro does not settle).
    # Without GNSS the bias' noise is a heading drift common to both contact points; with the
    # first 2 s always left out: rolling 0.017 -> 0.021 m
    cfg = api.EstimatorConfig(sensor_set="feet", use_given_contacts=True).with_terms(gnss_position=False, gnss_velocity=False)
    err = {}
    for mode in ("sensor", "rolling"):
        for sigma, ov in (("constant", ["sigmas.zero_velocity_turn_m=1e-9"]), ("turning", [])):
            est = api.estimate(s, cfg.with_terms(contact_point=mode).with_overrides(ov))
            assert est.converged
            assert sum("about up" in x and "the whole run" in x for x in est.log) == 2, [x for x in est.log if "about up" in x]
            err[mode, sigma] = max(_foot_track_rmse(est, s, f) for f in ("foot_l", "foot_r"))
    # at one constant sigma the sensor point stops a sensor that moves in the rockers
    assert err["rolling", "constant"] < 0.2 * err["sensor", "constant"], err
    # the default sigma grows with the turn rate: the rockers' zero velocity weighs less; the
    # sensor point tracks far better, the contact point is still best, and pays a little for the
    # weight its exact rockers lose (measured: rolling 0.012 -> 0.016 m, sensor 0.079 -> 0.018 m)
    assert err["rolling", "turning"] < err["sensor", "turning"] < 0.3 * err["sensor", "constant"], err
    assert err["rolling", "turning"] < 1.5 * err["rolling", "constant"], err


@pytest.mark.slow
def test_stance_height_prior_lets_a_ramp_through():
    """A 1 m climb over a 12.5 m ramp (12 cm between two stances of a foot), one foot, no GNSS:
    the robust stance-height prior keeps the climb within 2 %; a Cauchy loss of the same scale
    pulls it down by > 10 %. Noise-free IMU, so that what is measured is the prior (the MTw's
    noise alone moves this foot's height by ~3 cm in 28 s)."""
    s = simulate(SimConfig(seed=2, climb_m=1.0, climb_start_m=3.0, still_s=4.0, duration_s=28.0, noise_free=True, ideal_subject=True))
    tr = s.truth
    cfg = api.EstimatorConfig(sensor_set="single_foot_l").with_terms(gnss_position=False, gnss_velocity=False)
    est = api.estimate(s, cfg)
    assert est.converged
    idx = np.searchsorted(tr.t_s, est.t_s - 1e-9)
    walk = (est.t_s > 4.5) & (tr.t_s[idx] < tr.t_s[-1] - 1.0)
    z_true = tr.sensors["foot_l"].p_L[idx, 2]
    z_est = est.sensors["foot_l"].p_L[:, 2]
    st = est.stance["foot_l"] & walk
    first, last = np.flatnonzero(st)[[0, -1]]
    gain_true = z_true[last] - z_true[first]
    gain_est = z_est[last] - z_est[first]
    assert gain_true > 0.95, gain_true  # the walk climbed the whole ramp
    assert abs(gain_est - gain_true) < 0.02 * gain_true, (gain_est, gain_true)
    est_c = api.estimate(s, cfg.with_terms(stance_height="cauchy"))
    z_c = est_c.sensors["foot_l"].p_L[:, 2]
    assert z_c[last] - z_c[first] < 0.9 * gain_true


def test_zero_velocity_sigma_grows_with_the_turn_rate():
    from gnssmocap.models.sigmas import Sigmas, zero_velocity_sigma

    sig = Sigmas().for_step(0.1)
    w = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.4], [0.0, 2.0, 0.0]])
    assert np.allclose(zero_velocity_sigma(sig, w), [0.02, np.hypot(0.02, 0.05), np.hypot(0.02, 0.2)])
    off = Sigmas(zero_velocity_turn_m=1e-12).for_step(0.1)
    assert np.allclose(zero_velocity_sigma(off, w), 0.02)


def test_foot_term_switches_are_validated():
    from gnssmocap.errors import InputError
    from gnssmocap.estimator.stance import StanceConfig

    cfg = api.EstimatorConfig()
    assert (cfg.terms.stance_tilt, cfg.terms.stance_height, cfg.terms.contact_point) == ("penalty", "geman", "rolling")
    for key, bad in (("stance_tilt", "on"), ("stance_height", "gauss"), ("contact_point", "toe"), ("forefoot_pivot", "tip")):
        with pytest.raises(InputError):
            cfg.with_overrides([f'terms.{key}="{bad}"'])
    with pytest.raises(InputError):
        StanceConfig(rolling_gyr_radps=-1.0)
    assert cfg.with_overrides(['terms.stance_height="off"']).terms.stance_height == "off"


def test_rolling_detector_accepts_a_rolling_foot_and_not_a_swing():
    """A foot turning at 0.8 rad/s with its sensor unaccelerated is refused by SHOE alone and
    accepted by the rolling test; a swing (5 rad/s, 10 m/s^2 of deviation) by neither."""
    from gnssmocap.estimator.stance import StanceConfig, rolling_still, shoe_statistic

    n, W = 200, 5
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + 0.01 * np.random.default_rng(0).normal(size=(n, 3))
    gyr = np.tile([0.0, 0.8, 0.0], (n, 1))
    gyr[120:160] = [0.0, 5.0, 0.0]
    acc[120:160] += [10.0, 0.0, 0.0]
    cfg = StanceConfig(rolling_gyr_radps=1.0)
    shoe = shoe_statistic(acc, gyr, W, cfg, 9.81) < cfg.gamma
    roll = rolling_still(acc, gyr, W, cfg, 9.81)
    assert not shoe[:100].any() and roll[:100].all()
    assert not roll[125:155].any()


def test_geman_mcclure_loss():
    """rho ~ s near 0, rho' its derivative, bounded by c^2; the pull on |r| falls as c^4/|r|^3."""
    from gnssmocap.estimator.assembly import robust_rho

    c = 3.0
    s = np.array([1e-6, 1.0, 9.0, 100.0, 1e4])
    rho, drho = robust_rho("geman", s, c)
    np.testing.assert_allclose(rho[0], s[0], rtol=1e-6)
    h = 1e-6 * s
    num = (robust_rho("geman", s + h, c)[0] - robust_rho("geman", s - h, c)[0]) / (2 * h)
    np.testing.assert_allclose(drho, num, rtol=1e-5)
    assert np.all(rho < c * c)
    r = np.sqrt(s[-1])
    np.testing.assert_allclose(r * drho[-1], c**4 / r**3, rtol=0.02)
