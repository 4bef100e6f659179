"""Body calibration: segment lengths and sensor-to-segment rotations estimated from the data
(``gnssmocap.estimator.calibration``, docs/calibration.md)."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.config import Calibrate, EstimatorConfig
from gnssmocap.models.body import RATIO_SD, RATIOS

BOTH = ["calibrate.lengths=on", "calibrate.mounts=on"]


def test_switches_parse_and_validate():
    assert EstimatorConfig().calibrate == Calibrate("off", "off")
    cfg = EstimatorConfig().with_overrides(["calibrate.lengths=on", "calibrate.mounts=true"])
    assert cfg.calibrate == Calibrate("on", "on") and cfg.calibrate.any
    assert EstimatorConfig.from_dict({"calibrate": {"mounts": False}}).calibrate.mounts == "off"
    with pytest.raises(InputError, match="calibrate.lengths"):
        EstimatorConfig().with_overrides(["calibrate.lengths=maybe"])
    from gnssmocap.study.ablation import assignments

    assert assignments("calibration", "lengths") == ['calibrate.lengths="on"', 'calibrate.mounts="off"']


@pytest.fixture(scope="module")
def ideal_short():
    return api.simulate(ideal_subject=True, scenario="walking", seed=3, still_s=4.0, duration_s=8.0)


@pytest.mark.slow
def test_pinned_calibration_gives_the_uncalibrated_answer(ideal_short):
    """With the lengths given as measured and every prior pinned (tiny sigmas), the calibrated
    problem is today's problem: same trajectories."""
    s = dataclasses.replace(ideal_short, calibration=dataclasses.replace(ideal_short.calibration, mounts={}))
    dims = api.estimate(s, EstimatorConfig()).dims
    s = dataclasses.replace(s, subject=dataclasses.replace(s.subject, segment_lengths_m={
        k: getattr(dims, f"{k}_m") for k in ("thigh", "shank", "hip_separation")}))
    off = api.estimate(s, EstimatorConfig())
    pinned = EstimatorConfig().with_overrides(
        BOTH + ["sigmas.measured_length_m=1e-7", "sigmas.mount_calibration_deg=1e-6", "sigmas.placement_pos_m=1e-7"])
    on = api.estimate(s, pinned)
    assert off.converged and on.converged
    cal = on.stats.extra["calibration"]
    assert set(cal["lengths"]) == {"thigh", "shank", "hip_separation"} and len(cal["mounts"]) == 7
    for k, v in cal["lengths"].items():
        assert v["source"] == "measured" and abs(v["estimate_m"] - v["prior_m"]) < 1e-6
    for seg in off.segments:
        assert np.abs(on.segments[seg].p_L - off.segments[seg].p_L).max() < 1e-4, seg
        assert np.abs(on.segments[seg].q_L - off.segments[seg].q_L).max() < 1e-4, seg


def _first_seconds(session, t_end: float):
    """The session's suit IMUs up to t_end (s), without GNSS or receiver: a standing subject."""
    imus = {}
    for n, st in session.imus.items():
        m = st.t_s <= t_end
        imus[n] = dataclasses.replace(st, t_s=st.t_s[m], acc_S=st.acc_S[m], gyr_S=st.gyr_S[m],
                                      mag_S=None if st.mag_S is None else st.mag_S[m],
                                      flags=None if st.flags is None else st.flags[m])
    return dataclasses.replace(session, imus=imus, gnss=None, receiver_imu=None, truth=None)


def test_unobservable_lengths_stay_at_their_prior():
    """Standing still, nothing measures a lever arm: every calibrated length keeps its prior
    value and its prior sigma (the posterior sigma says so)."""
    s = api.simulate(scenario="walking", seed=4, still_s=8.0, duration_s=12.0)
    est = api.estimate(_first_seconds(s, 6.0), EstimatorConfig().with_overrides(BOTH))
    assert est.converged
    for k, v in est.stats.extra["calibration"]["lengths"].items():
        assert v["source"] == "stature"
        assert v["prior_sigma_m"] == pytest.approx(RATIO_SD[k] * RATIOS[k] * 1.80)
        assert abs(v["estimate_m"] - v["prior_m"]) < 0.01 * v["prior_sigma_m"], k
        assert v["sigma_m"] == pytest.approx(v["prior_sigma_m"], rel=0.02), k


@pytest.fixture(scope="module")
def short_walk():
    return api.simulate(scenario="walking", seed=1, still_s=4.0, duration_s=10.0)


@pytest.mark.slow
def test_unobservable_mount_axes_stay_at_their_prior(short_walk):
    """Given the ordinary 3-deg prior, the pelvis frame's pitch about the hip axis and a foot
    frame's rotation about the ankle are not learnt from a walk (posterior sigma = prior
    sigma, estimate at the prior), while the pelvis roll and the thigh's flexion-axis rotation
    are; by default (``sigmas.mount_unobservable_deg``) those axes are pinned to the N-pose."""
    free = api.estimate(short_walk, EstimatorConfig().with_overrides(BOTH + ["sigmas.mount_unobservable_deg=3.0"]))
    assert free.converged
    m = free.stats.extra["calibration"]["mounts"]
    prior = np.deg2rad(3.0)
    pelvis = next(v for k, v in m.items() if free.sensor_segments[k] == "pelvis")
    foot = next(v for k, v in m.items() if free.sensor_segments[k] == "foot_l")
    thigh = next(v for k, v in m.items() if free.sensor_segments[k] == "upper_leg_l")
    assert pelvis["prior_sigma_rad"] == pytest.approx([prior] * 3)
    assert pelvis["sigma_rad"][1] == pytest.approx(prior, rel=0.1)  # pitch about the hip axis: unobserved
    assert abs(pelvis["correction_rad"][1]) < 0.25 * prior
    assert pelvis["sigma_rad"][0] < 0.5 * prior  # roll: the hip centres' heights show it
    assert thigh["sigma_rad"][1] < 0.2 * prior
    for a in range(3):
        assert foot["sigma_rad"][a] == pytest.approx(prior, rel=0.1), a
    pinned = api.estimate(short_walk, EstimatorConfig().with_overrides(BOTH))
    pm = next(v for k, v in pinned.stats.extra["calibration"]["mounts"].items() if pinned.sensor_segments[k] == "pelvis")
    tiny = np.deg2rad(EstimatorConfig().sigmas.mount_unobservable_deg)
    assert pm["prior_sigma_rad"][1] == pytest.approx(tiny) and pm["sigma_rad"][1] == pytest.approx(tiny, rel=0.05)
    assert abs(pm["correction_rad"][1]) < 0.1 * tiny


@pytest.fixture(scope="module")
def realistic_walk(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    path = d / "walk.h5"
    api.save_session(api.simulate(scenario="walking", seed=1, still_s=5.0, duration_s=15.0), path)
    s = api.load_session(path)
    out = {}
    for name, sets in (("off", []), ("on", BOTH)):
        est = api.estimate(s, EstimatorConfig().with_overrides(sets))
        api.save_result(est, d / f"{name}.h5")
        out[name] = (est, api.evaluate(d / f"{name}.h5", truth=s), d / f"{name}.h5")
    return s, out


@pytest.mark.slow
def test_lengths_recovered_on_a_walk(realistic_walk):
    s, out = realistic_walk
    est, m, path = out["on"]
    assert est.converged
    cal = est.stats.extra["calibration"]["lengths"]
    margin = {"thigh": 0.01, "shank": 0.01, "hip_separation": 0.015}
    for k, v in cal.items():
        true = s.truth.body[f"{k}_m"]
        assert abs(v["estimate_m"] - true) < margin[k], (k, v, true)
        assert v["sigma_m"] < 0.5 * v["prior_sigma_m"], (k, v)  # the data, not the prior, decided
    for k in ("thigh", "shank"):  # ... and beat the stature prior where it was off by a centimetre
        assert abs(cal[k]["estimate_m"] - s.truth.body[f"{k}_m"]) < abs(cal[k]["prior_m"] - s.truth.body[f"{k}_m"]) - 0.005
    # the result file carries them; evaluate reports each length's error
    assert m["body_error_m"]["thigh_m"] == pytest.approx(cal["thigh"]["estimate_m"] - s.truth.body["thigh_m"])
    assert abs(out["off"][1]["body_error_m"]["thigh_m"]) > 0.01  # the assumed (Winter) thigh was wrong
    with h5py.File(path) as h5:
        assert h5["body"].attrs["thigh_m"] == pytest.approx(cal["thigh"]["estimate_m"])
        assert h5["body/posterior_sigma"].attrs["thigh_m"] == pytest.approx(cal["thigh"]["sigma_m"])
        assert h5["calibration/mounts/pelvis/q_BS"].shape == (4,)


@pytest.mark.slow
def test_mounts_improve_heading_and_knee_over_the_npose_calibration(realistic_walk):
    _, out = realistic_walk
    m_off, m_on = out["off"][1], out["on"][1]
    assert m_on["heading_rmse_deg"] < 0.7 * m_off["heading_rmse_deg"], (m_on["heading_rmse_deg"], m_off["heading_rmse_deg"])
    assert m_on["knee_flex_rmse_deg"] < 0.5 * m_off["knee_flex_rmse_deg"]


def test_layout_constant_extras_follow_the_accelerometer_biases():
    from gnssmocap.estimator.layout import Layout

    base = Layout(("a", "b"), 4)
    lay = Layout(("a", "b"), 4, constant_extras=(("body", 3), ("mount.a", 3)))
    assert base.n_x + 6 == lay.n_x and lay.per_step == base.per_step
    assert np.array_equal(lay.idx("b", "q"), base.idx("b", "q")) and np.array_equal(lay.idx("b", "ba"), base.idx("b", "ba"))
    assert list(lay.idx_extra("body")) == [base.n_x, base.n_x + 1, base.n_x + 2]
    assert list(lay.idx_extra("mount.a")) == [base.n_x + 3, base.n_x + 4, base.n_x + 5]
    x = np.arange(lay.n_x, dtype=float)
    st = lay.unpack(x)
    assert np.array_equal(st["extras"]["mount.a"], x[-3:]) and np.array_equal(lay.pack(st), x)
    assert "extras" not in base.unpack(np.zeros(base.n_x))
    with pytest.raises(KeyError):
        lay.idx_extra("gnss_err")


def test_kkt_marginal_is_the_constrained_covariance():
    """The sparse LDL^T marginal equals H^-1 - H^-1 G^T (G H^-1 G^T)^-1 G H^-1 (the covariance
    of a Gaussian restricted to G x = 0), on a random quasi-definite KKT matrix with a border."""
    import scipy.sparse as sps

    from gnssmocap.estimator.calibration import kkt_marginal

    rng = np.random.default_rng(7)
    n, m = 40, 6
    A = sps.random(120, n, density=0.08, random_state=3).toarray() + np.eye(120, n)
    A[:, -3:] = rng.standard_normal((120, 3))  # dense border columns, like the constant unknowns
    H = A.T @ A
    G = rng.standard_normal((m, n)) * (rng.random((m, n)) < 0.3)
    G[np.arange(m), np.arange(m)] = 1.0
    K = np.block([[H, G.T], [G, -1e-12 * np.eye(m)]])
    Hi = np.linalg.inv(H)
    P = Hi - Hi @ G.T @ np.linalg.solve(G @ Hi @ G.T, G @ Hi)
    idx = np.array([n - 1, 2, n - 3])
    C = kkt_marginal(sps.csc_matrix(K), idx)
    assert np.allclose(C, P[np.ix_(idx, idx)], rtol=1e-9, atol=1e-12 * np.abs(P).max())


def test_mount_bounds_and_priors_per_axis():
    """IPOPT's bounds hold each mount correction within MOUNT_BOUND_SIGMAS of its per-axis prior
    (the unobservable axes within a few hundredths of a degree); nothing else is bounded."""
    from gnssmocap.estimator import calibration
    from gnssmocap.estimator.problem import Problem, make_spec
    from gnssmocap.models.body import SEGMENTS

    cfg = EstimatorConfig().with_overrides(BOTH)
    prob = Problem(make_spec({s: s for s in SEGMENTS}, "full", 4, cfg, True, "pelvis"))
    lbx, ubx = calibration.variable_bounds(prob, cfg)
    bounded = np.isfinite(ubx)
    L = prob.layout
    idx = {s: L.idx_extra(f"mount.{s}") for s in prob.spec.calib_mounts}
    assert set(np.nonzero(bounded)[0]) == set(np.concatenate(list(idx.values())))
    k = calibration.MOUNT_BOUND_SIGMAS
    assert ubx[idx["upper_leg_l"]] == pytest.approx([k * np.deg2rad(3.0)] * 3)
    assert ubx[idx["pelvis"]] == pytest.approx(k * np.deg2rad([3.0, 0.01, 3.0]))
    assert ubx[idx["foot_r"]] == pytest.approx([k * np.deg2rad(0.01)] * 3)
    assert np.array_equal(lbx[bounded], -ubx[bounded])
    assert calibration.variable_bounds(Problem(make_spec({s: s for s in SEGMENTS}, "full", 4,
                                                         EstimatorConfig().with_overrides(["calibrate.lengths=on"]), True,
                                                         "pelvis")), cfg) is None


@pytest.mark.slow
def test_biking_determines_the_leg_lengths_and_leaves_the_same_axes_unobserved():
    """Pedalling (no contacts, legs turning about hips and knees): thigh and shank are
    determined by the data (posterior sigma a few percent of the prior's, estimate on the
    truth), the hip-joint separation only in part (the pelvis barely turns on the saddle), and
    given the ordinary 3-deg prior the pelvis pitch about the hip axis and the foot's rotation
    about the ankle stay at their prior, as in walking (docs/calibration.md, biking)."""
    s = api.simulate(scenario="biking", seed=1, still_s=10.0, duration_s=40.0)
    est = api.estimate(s, EstimatorConfig().with_overrides(BOTH + ["sigmas.mount_unobservable_deg=3.0"]))
    assert est.converged
    cal = est.stats.extra["calibration"]
    for k in ("thigh", "shank"):
        v = cal["lengths"][k]
        assert v["sigma_m"] < 0.05 * v["prior_sigma_m"], k
        assert abs(v["estimate_m"] - s.truth.body[f"{k}_m"]) < 3 * v["sigma_m"] + 1e-3, k
    hs = cal["lengths"]["hip_separation"]
    assert 0.2 * hs["prior_sigma_m"] < hs["sigma_m"] < 0.8 * hs["prior_sigma_m"]
    prior = np.deg2rad(3.0)
    seg = est.sensor_segments
    pelvis = next(v for k, v in cal["mounts"].items() if seg[k] == "pelvis")
    assert pelvis["sigma_rad"][1] == pytest.approx(prior, rel=0.1) and abs(pelvis["correction_rad"][1]) < 0.25 * prior
    assert pelvis["sigma_rad"][0] < 0.5 * prior and pelvis["sigma_rad"][2] < 0.5 * prior
    for k, v in cal["mounts"].items():
        if seg[k].startswith("foot"):
            assert np.allclose(v["sigma_rad"], prior, rtol=0.1), k
        elif seg[k] != "pelvis":
            assert max(v["sigma_rad"]) < 0.5 * prior, k
