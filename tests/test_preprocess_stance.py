"""SHOE stance detector: the statistic, the decision at samples and instants, real foot data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gnssmocap.errors import InputError
from gnssmocap.estimator.stance import (
    StanceConfig,
    clean_runs,
    clipped_window_deviation,
    detect_stance,
    detect_stance_samples,
    gyro_frame_specific_force,
    rest_gravity_mps2,
    samples_to_instants,
    shoe_statistic,
    stance_agreement,
)
from gnssmocap.models.rotations import quat_exp, quat_to_matrix
from gnssmocap.io.session import ImuStream

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
IPOL = REAL / "imu" / "ipol_gait_voisard2023"


def test_statistic_matches_skog_definition():
    """Moving-sum implementation vs eq. (11) of Skog et al. (2010) written out per window."""
    rng = np.random.default_rng(0)
    N, W, g = 200, 7, 9.81
    acc = np.array([0.3, -0.2, 9.7]) + rng.standard_normal((N, 3))
    gyr = 0.4 * rng.standard_normal((N, 3))
    cfg = StanceConfig(sigma_acc_mps2=0.05, sigma_gyr_radps=0.02)
    T = shoe_statistic(acc, gyr, W, cfg)
    half = W // 2
    for n in range(half, N - half):
        ya, yw = acc[n - half : n + half + 1], gyr[n - half : n + half + 1]
        u = ya.mean(axis=0) / np.linalg.norm(ya.mean(axis=0))
        ref = np.sum(np.sum((ya - g * u) ** 2, axis=1) / 0.05**2 + np.sum(yw**2, axis=1) / 0.02**2) / W
        assert T[n] == pytest.approx(ref, rel=1e-9)


def _stream(acc, gyr, rate=240.0):
    t = np.arange(len(acc)) / rate
    return ImuStream("foot_l", "foot_l", t, acc, gyr)


def test_still_and_moving_segments():
    """Still (noise and a 1 deg/s gyro bias) -> stance; 3 rad/s rotation or 1-5 m/s^2 up -> not."""
    rng = np.random.default_rng(1)
    N = 2400
    t = np.arange(N) / 240.0
    acc = np.array([0.0, 0.0, 9.81]) + 0.02 * rng.standard_normal((N, 3))
    gyr = np.deg2rad(1.0) + 0.002 * rng.standard_normal((N, 3))
    rot = (t >= 2.0) & (t < 4.0)
    gyr[rot, 1] += 3.0
    lin = (t >= 6.0) & (t < 8.0)
    # vertical, so the magnitude changes: a constant horizontal acceleration would look like a
    # tilt to any accelerometer test over a short window
    acc[lin, 2] += 3.0 + 2.0 * np.sin(2 * np.pi * 2 * t[lin])
    st = detect_stance_samples(_stream(acc, gyr))
    W = StanceConfig().window_samples(240.0)
    core_still = (np.abs(t - 1.0) < 0.9) | (np.abs(t - 5.0) < 0.9) | (t > 8.2)
    assert st[core_still].all()
    assert not st[rot].any() and not st[lin].any()
    # edges move by at most half a window
    edge = np.flatnonzero(np.diff(st.astype(int)))
    for e_true in (480, 960, 1440, 1920):
        assert np.min(np.abs(edge - e_true)) <= W // 2 + 1


def test_samples_to_instants_needs_both_brackets():
    t = np.arange(10) * 0.1
    f = np.array([1, 1, 1, 0, 1, 1, 1, 1, 0, 0], bool)
    tk = np.array([0.0, 0.15, 0.25, 0.3, 0.45, 0.5, 0.65, 0.75])
    assert samples_to_instants(t, f, tk).tolist() == [True, True, False, False, True, True, True, False]


def test_clean_runs_drops_short_and_erodes():
    t = np.arange(100) * 0.01
    m = np.zeros(100, bool)
    m[10:12] = True  # 0.01 s long
    m[30:60] = True  # 0.29 s long
    out = clean_runs(t, m, min_duration_s=0.03)
    assert not out[10:12].any() and out[30:60].all() and out.sum() == 30
    er = clean_runs(t, m, min_duration_s=0.03, erode_s=0.05)
    assert er.sum() == 20 and er[35:55].all()


def test_detect_stance_at_instants_and_offset():
    N = 2400
    t = np.arange(N) / 240.0
    acc = np.tile([0.0, 0.0, 9.81], (N, 1))
    gyr = np.zeros((N, 3))
    gyr[(t >= 3.0) & (t < 6.0), 2] = 2.0
    s = _stream(acc, gyr)
    tk = np.arange(0, 10.0, 0.1)
    st = detect_stance(s, tk)
    moving = (tk >= 3.0 - 0.03) & (tk < 6.0 + 0.03)
    assert st[~moving & (tk < 9.9)].all() and not st[moving].any()
    st_off = detect_stance(s, tk + 1.0, t_offset_s=1.0)
    assert st_off.tolist() == st.tolist()


def test_config_validation():
    with pytest.raises(InputError, match="stance.gamma"):
        StanceConfig(gamma=-1.0)
    with pytest.raises(InputError, match="stance.erode_s"):
        StanceConfig(erode_s=-0.1)
    with pytest.raises(InputError, match="stance.consistency_acc_mps2"):
        StanceConfig(consistency_acc_mps2=0.0)
    with pytest.raises(InputError, match="stance.consistency_window_s"):
        StanceConfig(consistency_window_s=-1.0)
    assert StanceConfig().window_samples(240.0) == 13 and StanceConfig().window_samples(100.0) == 5
    assert StanceConfig().acc_limit_mps2 == pytest.approx(1.0) and StanceConfig().gyr_limit_radps == pytest.approx(0.7)


def _ipol(trial: str, foot: str) -> ImuStream:
    a = np.loadtxt(IPOL / f"{trial}_{foot}.txt", skiprows=2)
    t = np.arange(len(a)) / 100.0  # "Acquisition frequency: 100 Hz"
    return ImuStream(foot, "foot_l" if foot == "lf" else "foot_r", t, a[:, 1:4], a[:, 4:7], a[:, 7:10])


@pytest.mark.parametrize("trial", ["1-1", "2-1", "10-1"])
def test_real_feet_detected_stance_lies_outside_labelled_swings(trial):
    """Xsens MTw on the feet at 100 Hz with hand-checked gait events (Voisard et al. 2023).

    Each labelled [toe_off, heel_strike] pair is a swing. A zero-velocity detection inside a
    swing would pin a moving foot: at most 3 % of the detections (at the labels' edges) may
    fall there; the standing period before the walk is detected as still. Measured with the
    defaults: 98.0-100 % of detected samples outside swings; 86.5-97.5 % of the standing period
    (the gravity-consistency test removes the last 0.3-0.6 s before the first step, where the
    foot's a_L already changes by 0.2-0.4 m/s^2: weight shift and heel rise).
    (SHOE finds only the foot-flat part of stance, 5-37 % of the non-swing samples here: the
    heel and toe rockers are not zero-velocity.)
    """
    if not IPOL.is_dir():
        pytest.skip("real data folder ../shared/data/real absent")
    meta = json.loads((IPOL / f"{trial}.json").read_text())
    lo, hi = meta["TrialBoundaries"]
    for foot, key in (("lf", "LeftFootEvents"), ("rf", "RightFootEvents")):
        s = _ipol(trial, foot)
        st = detect_stance_samples(s)
        swing = np.zeros(len(st), bool)
        for a, b in meta[key]:
            swing[a : b + 1] = True
        walk = np.zeros(len(st), bool)
        walk[lo:hi] = True
        n_det = np.sum(st & walk)
        if n_det:
            assert np.sum(st & walk & ~swing) / n_det >= 0.97
        assert st[:lo].mean() > 0.85


def test_gyro_frame_specific_force_is_constant_for_a_still_rotating_sensor():
    """A sensor at rest in L turning at a constant rate: f_S = R_LS^T (-g_L) rotates, f_W does not."""
    rate, N = 200.0, 400
    t = np.arange(N) / rate
    w = np.array([0.3, -0.5, 0.8])  # rad/s, body frame, constant
    q_LS = quat_exp(t[:, None] * w[None, :])  # R_LS(t) = Exp(w t)
    f_S = np.einsum("kji,j->ki", quat_to_matrix(q_LS), [0.0, 0.0, 9.81])  # R_LS^T (-g_L)
    f_W = gyro_frame_specific_force(t, f_S, np.tile(w, (N, 1)))
    assert np.ptp(f_S, axis=0).max() > 5.0
    np.testing.assert_allclose(f_W, np.tile(f_S[0], (N, 1)), atol=1e-9)


def test_clipped_window_deviation_stays_inside_runs():
    f = np.zeros((20, 3))
    f[10:, 0] = 1.0  # a step between two runs is invisible when the runs are apart
    m = np.ones(20, bool)
    m[10] = False
    d = clipped_window_deviation(f, m, 3)
    assert np.isnan(d[10]) and np.nanmax(d) == pytest.approx(0.0, abs=1e-12)
    d_joined = clipped_window_deviation(f, np.ones(20, bool), 3)
    assert d_joined[9] == pytest.approx(np.sqrt(3 / 7 * 4 / 7))  # 3 of 7 samples at 1


def _slow_pedal(rate=100.0, seed=2):
    """Still 5 s, then a pedal starting to turn slowly (no rotation of the sensor), 5 s."""
    rng = np.random.default_rng(seed)
    N = int(10 * rate)
    t = np.arange(N) / rate
    # crank angle alpha(t) = c (t - 5)^3 for t > 5: speed 3 c r (t-5)^2, r = 0.17 m
    tau = np.clip(t - 5.0, 0.0, None)
    c, r = 0.1, 0.17
    alpha, dalpha, ddalpha = c * tau**3, 3 * c * tau**2, 6 * c * tau
    a_L = r * np.stack([ddalpha * np.cos(alpha) - dalpha**2 * np.sin(alpha), np.zeros(N),
                        -ddalpha * np.sin(alpha) - dalpha**2 * np.cos(alpha)], axis=1)
    acc = a_L + [0.0, 0.0, 9.81] + 0.02 * rng.standard_normal((N, 3))
    gyr = 0.004 * rng.standard_normal((N, 3)) + np.deg2rad(0.5)
    speed = r * dalpha
    return ImuStream("foot_r", "foot_r", t, acc, gyr), speed


def test_gravity_consistency_trims_slow_motion_at_the_end_of_a_long_run():
    s, speed = _slow_pedal()
    plain = detect_stance_samples(s, StanceConfig(consistency_window_s=0.0))
    det = detect_stance_samples(s)
    assert det[s.t_s < 4.5].all()  # the still part stays
    end_plain = np.flatnonzero(np.diff(plain.astype(int)) == -1)[0]
    end = np.flatnonzero(np.diff(det.astype(int)) == -1)[0]
    # SHOE alone runs on to 0.46 m/s (8.0 s), the test ends the stance at 0.20 m/s (7.0 s)
    assert speed[end_plain] > 0.4 and speed[end] < 0.25, (speed[end_plain], speed[end])
    # short runs (SHOE dips while the pedal turns) are not the test's business
    assert np.array_equal(det[end_plain + 1 :], plain[end_plain + 1 :])


def test_gravity_consistency_leaves_short_runs_alone():
    """Runs shorter than consistency_min_run_s are SHOE's alone, whatever D is."""
    s, _ = _slow_pedal()
    short = StanceConfig(consistency_min_run_s=20.0)
    np.testing.assert_array_equal(detect_stance_samples(s, short), detect_stance_samples(s, StanceConfig(consistency_window_s=0.0)))


def _weight_shift_then_step(rate=100.0, seed=4):
    """Still 5 s, then 1.4 s of a foot shifting its weight (the specific force wobbling about
    gravity by 0.5 m/s^2 at 3 Hz, the foot staying put), then a 0.5 s swing (5 rad/s), then still."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(9 * rate)) / rate
    acc = np.tile([0.0, 0.0, 9.81], (len(t), 1)) + 0.02 * rng.standard_normal((len(t), 3))
    gyr = 0.004 * rng.standard_normal((len(t), 3))
    shift = (t >= 5.0) & (t < 6.4)
    acc[shift, 0] += 0.5 * np.sin(2 * np.pi * 3.0 * (t[shift] - 5.0))
    swing = (t >= 6.4) & (t < 6.9)
    gyr[swing, 1] += 5.0
    acc[swing, 0] += 15.0
    return ImuStream("foot_r", "foot_r", t, acc, gyr), shift, swing


def test_weight_shift_before_a_step_is_stance_again():
    """The gravity-consistency test peels a walking foot's weight shift before its first step
    (D ~0.35 m/s^2); the swing right after it puts it back (swing_restores_peeled)."""
    s, shift, swing = _weight_shift_then_step()
    det = detect_stance_samples(s)
    off = detect_stance_samples(s, StanceConfig(swing_restores_peeled=False))
    assert det[s.t_s < 5.0].all() and off[s.t_s < 4.5].all()
    assert off[shift].mean() < 0.5  # what the test removes
    # back, up to where SHOE itself ends the run (its window reaches into the swing)
    assert det[shift & (s.t_s < 6.35)].all()
    assert not det[swing].any()


def test_a_pedal_starting_to_turn_is_not_put_back():
    """No swing follows a pedal's slow start: the restore leaves the peeled run as it was."""
    s, _ = _slow_pedal()
    np.testing.assert_array_equal(detect_stance_samples(s), detect_stance_samples(s, StanceConfig(swing_restores_peeled=False)))


def test_rest_gravity_reads_the_scale_error():
    rng = np.random.default_rng(3)
    N = 1000
    acc = np.array([0.0, 0.0, 10.27]) + 0.01 * rng.standard_normal((N, 3))
    gyr = 0.005 * rng.standard_normal((N, 3))
    assert rest_gravity_mps2(acc, gyr, 5, 100.0, 9.81) == pytest.approx(10.27, abs=0.005)
    # no quiet second: the nominal value
    assert rest_gravity_mps2(acc, gyr + 1.0, 5, 100.0, 9.81) == 9.81
    # more than 10 % off: not believed
    assert rest_gravity_mps2(acc * 1.2, gyr, 5, 100.0, 9.81) == 9.81


def test_stance_agreement_counts():
    t = np.arange(0, 10.0, 0.1)
    swings = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])  # stances [2, 3], [4, 5]
    f = np.zeros(len(t), bool)
    f[(t > 2.2) & (t < 2.8)] = True  # in the first stance
    f[(t > 5.45) & (t < 5.65)] = True  # in a swing (2 instants)
    a = stance_agreement(t, f, swings, (0.0, 10.0))
    assert (a.stances, a.stances_with_zupt) == (2, 1) and a.share_stances_with_zupt == 0.5
    assert (a.flagged, a.flagged_in_swing) == (7, 2)
    assert a.share_flagged_in_swing == pytest.approx(2 / 7)
    assert stance_agreement(t, f, swings, (0.0, 4.5)).stances == 1


@pytest.mark.slow
def test_biking_no_stance_outside_true_stops():
    """Simulated ride (90 s: still, ride, brake, 10 s stop, ride; 85 rpm at 5 m/s, constant gear).

    Stance while the bike moves faster than 0.05 m/s: 0.28 s (left) / 0.14 s (right) with the
    defaults, 0.12 s of which is a blip per foot while braking at 2.3-2.5 m/s; without the
    gravity-consistency test 2.5-2.7 s per foot (SHOE runs on ~2 s into every start and stop,
    feet at up to 1.9 m/s). The true stops stay detected (feet resting on the pedals: zero
    velocity is right there).
    """
    sim = pytest.importorskip("gnssmocap.sim")
    b = sim.simulate(sim.SimConfig(ideal_subject=True, scenario="biking", seed=0, duration_s=90.0))
    speed = np.linalg.norm(b.truth.segments["pelvis"].v_L, axis=1)
    for foot in ("foot_l", "foot_r"):
        s = b.imus[foot]
        det = detect_stance_samples(s)
        plain = detect_stance_samples(s, StanceConfig(consistency_window_s=0.0))
        moving = speed > 0.05
        assert np.sum(det & moving) / s.rate_hz < 0.4, foot
        assert np.sum(plain & moving) / s.rate_hz > 2.0, foot  # what the test removes
        assert not det[speed > 3.0].any()
        # apart from the one short braking blip, nothing above 0.15 m/s
        blip = det & (speed > 0.15)
        assert np.sum(blip) / s.rate_hz < 0.25, foot
        assert det[speed < 1e-9].mean() > 0.99
