"""Ground truth of the simulator: stance feet, contacts, joints, hinges, N-pose, paths, smoothness."""

from __future__ import annotations

import numpy as np
import pytest

from gnssmocap.models import rotations as rot
from gnssmocap.models.body import FEET, JOINTS, SEGMENTS, BodyDimensions
from gnssmocap.sim import SimConfig, simulate
from gnssmocap.sim.jet import Jet
from gnssmocap.sim.kinematics import Kinematic, body_poses, frame_kinematics, knee_flexion_rad
from gnssmocap.sim.paths import make_path
from gnssmocap.sim.simulate import build_motion


@pytest.fixture(scope="module")
def walking():
    return simulate(SimConfig(ideal_subject=True, scenario="walking", noise_free=True))


@pytest.fixture(scope="module")
def walking_zigzag():
    return simulate(SimConfig(ideal_subject=True, scenario="walking", path="zigzag", height_m=1.65, seed=4, noise_free=True))


@pytest.fixture(scope="module")
def biking():
    return simulate(SimConfig(ideal_subject=True, scenario="biking", noise_free=True))


def _R(traj):
    return rot.quat_to_matrix(traj.q_L)


def _sole_z(session, foot):
    dims = BodyDimensions.from_height(session.subject.height_m)
    tr = session.truth.segments[foot]
    R = _R(tr)
    return {k: tr.p_L[:, 2] + np.einsum("nij,j->ni", R, pt)[:, 2] for k, pt in dims.sole_points().items()}


def _phase_mask(session, label):
    t = session.truth.t_s
    m = np.zeros(t.shape, dtype=bool)
    for a, b, lab in session.truth.phases:
        if lab == label:
            m |= (t >= a) & (t <= b)
    return m


# ----------------------------------------------------------------------------- stance and contacts
@pytest.mark.parametrize("fixture", ["walking", "walking_zigzag"])
def test_stance_feet_are_stationary_and_flags_match(fixture, request):
    s = request.getfixturevalue(fixture)
    for foot in FEET:
        c = s.truth.contacts[foot]
        tr = s.truth.segments[foot]
        speed = np.linalg.norm(tr.v_L, axis=1)
        rate = np.linalg.norm(tr.omega, axis=1)
        assert c.any() and (~c).any()
        # in contact: exactly at rest, flat on the ground (sole at z = 0, frame level)
        assert speed[c].max() < 1e-12 and rate[c].max() < 1e-12
        sole = _sole_z(s, foot)
        for z in sole.values():
            assert np.abs(z[c]).max() < 1e-9
        assert np.abs(_R(tr)[c][:, 2, 2] - 1.0).max() < 1e-12
        # out of contact: moving (flags are "stationary on the ground", nothing else)
        assert (speed[~c] + rate[~c]).min() > 0.0
        # the sole never goes below the ground
        assert min(z.min() for z in sole.values()) > -1e-9
        # the stance foot's position does not change during a stance
        edges = np.flatnonzero(np.diff(c.astype(int)) != 0)
        for a, b in zip(np.r_[0, edges + 1][::2], np.r_[edges, len(c) - 1][::2]):
            if c[a]:
                assert np.ptp(tr.p_L[a : b + 1], axis=0).max() < 1e-12


def test_contact_fractions_and_flight(walking):
    s = walking
    c = np.stack([s.truth.contacts[f] for f in FEET])
    assert c[:, s.truth.t_s < 20.0].all()  # the still start stands on both feet
    walk = _phase_mask(s, "walk") & (s.truth.t_s > 23.0)
    run = _phase_mask(s, "run") & (s.truth.t_s > 72.0)
    assert 0.25 < c[:, walk].mean() < 0.35  # foot flat ~30 % of the walking cycle
    assert 0.12 < c[:, run].mean() < 0.22
    low = np.min([np.min(list(_sole_z(s, f).values()), axis=0) for f in FEET], axis=0)  # lowest sole point of both feet
    assert low[walk].max() < 1e-9  # walking: always a foot on the ground (no flight)
    assert low[run].max() > 0.005  # running: flight phases, both feet off the ground


def test_biking_has_no_foot_contact(biking):
    s = biking
    for foot in FEET:
        assert not s.truth.contacts[foot].any()
        assert min(z.min() for z in _sole_z(s, foot).values()) > 0.02
    # feet and pelvis are static while the bicycle stands, and only then
    speed = np.linalg.norm(s.truth.segments["pelvis"].v_L, axis=1)
    stop = _phase_mask(s, "stop")
    assert speed[stop].max() < 1e-12 and 9.9 < np.ptp(s.truth.t_s[stop]) < 10.1
    for foot in FEET:
        assert np.linalg.norm(s.truth.segments[foot].v_L, axis=1)[stop].max() < 1e-12


def test_biking_pedalling_follows_speed(biking):
    s = biking
    motion = build_motion(SimConfig(ideal_subject=True, scenario="biking"), BodyDimensions.from_height(1.8))
    ride = s.truth.t_s > 15.0
    rel = s.truth.segments["foot_l"].p_L[ride, 2] - s.truth.segments["pelvis"].p_L[ride, 2]
    crossings = np.count_nonzero(np.diff(np.sign(rel - np.median(rel))) != 0)
    revolutions = s.metadata["simulator"]["distance_m"] / motion.rev_m
    assert abs(crossings / 2.0 - revolutions) < 0.02 * revolutions
    # pelvis on the saddle: its height varies by the pedalling rock only
    z = s.truth.segments["pelvis"].p_L[:, 2]
    assert np.ptp(z) < 0.02


# ----------------------------------------------------------------------------- joints and hinges
@pytest.mark.parametrize("fixture", ["walking", "walking_zigzag", "biking"])
def test_every_joint_closes(fixture, request):
    s = request.getfixturevalue(fixture)
    dims = BodyDimensions.from_height(s.subject.height_m)
    offsets = dims.joint_offsets()
    seg = s.truth.segments
    for joint, (parent, child) in JOINTS.items():
        gap = seg[parent].p_L + np.einsum("nij,j->ni", _R(seg[parent]), offsets[joint]) - seg[child].p_L
        assert np.abs(gap).max() < 1e-9, joint


@pytest.mark.parametrize("fixture", ["walking", "walking_zigzag", "biking"])
def test_knees_are_hinges_about_y(fixture, request):
    s = request.getfixturevalue(fixture)
    seg = s.truth.segments
    for side in ("l", "r"):
        Rt, Rs = _R(seg[f"upper_leg_{side}"]), _R(seg[f"lower_leg_{side}"])
        Rrel = np.einsum("nji,njk->nik", Rt, Rs)
        for i, j in ((0, 1), (1, 0), (1, 2), (2, 1)):
            assert np.abs(Rrel[:, i, j]).max() < 1e-9
        assert np.abs(Rrel[:, 1, 1] - 1.0).max() < 1e-9
        flex = np.degrees(np.arctan2(Rrel[:, 0, 2], Rrel[:, 0, 0]))
        assert flex.min() > -1e-6 and flex.max() < 130.0  # knees bend forward only
        # the shank's angular rate relative to the thigh is about y only (an exact hinge in time)
        w_rel = seg[f"lower_leg_{side}"].omega - np.einsum("nji,nj->ni", Rrel, seg[f"upper_leg_{side}"].omega)
        assert np.abs(w_rel[:, [0, 2]]).max() < 1e-9


def test_npose_calibration_interval(walking):
    s = walking
    cal = s.calibration
    assert cal.pose == "npose" and cal.t_start_s == 0.0 and cal.t_end_s == pytest.approx(3.0)
    assert set(cal.mounts) == set(SEGMENTS)
    k = s.truth.t_s <= cal.t_end_s
    psi0 = np.radians(20.0)
    for name in SEGMENTS:
        R = _R(s.truth.segments[name])[k]
        assert np.abs(R - rot.rot_z(psi0)).max() < 1e-9, name  # all frames aligned with the pelvis heading
        assert np.abs(s.truth.segments[name].v_L[k]).max() == 0.0
    dims = BodyDimensions.from_height(1.8)
    assert np.abs(s.truth.segments["pelvis"].p_L[k, 2] - dims.hip_height_m).max() < 1e-12
    flex = knee_flexion_rad(_traj_kin(s, "upper_leg_l"), _traj_kin(s, "lower_leg_l"))
    assert np.abs(flex[k]).max() < 1e-7
    assert np.degrees(flex[(s.truth.t_s > 6.0) & (s.truth.t_s < 19.0)]).min() > 2.0  # relaxed stance afterwards


def _traj_kin(s, name):
    tr = s.truth.segments[name]
    return Kinematic(tr.p_L, tr.v_L, np.zeros_like(tr.p_L), _R(tr), tr.omega)


# ----------------------------------------------------------------------------- gait shape
def test_walking_pelvis_motion_is_gait_like(walking):
    s = walking
    t = s.truth.t_s
    w = (t > 30.0) & (t < 60.0)
    z = s.truth.segments["pelvis"].p_L[w, 2]
    assert 0.03 < np.ptp(z) < 0.07  # vertical oscillation of walking
    speed = np.linalg.norm(s.truth.segments["pelvis"].v_L[w, :2], axis=1)
    assert 1.4 < speed.mean() < 1.6
    heading = rot.heading_of(_R(s.truth.segments["pelvis"])[w])
    yaw_osc = np.degrees(rot.wrap_angle(heading - np.radians(20.0)))
    assert 3.0 < yaw_osc.max() < 6.0 and -6.0 < yaw_osc.min() < -3.0  # pelvic rotation +-4 deg
    r = t > 72.0
    v_run = np.linalg.norm(s.truth.segments["pelvis"].v_L[r, :2], axis=1)
    assert 3.0 < v_run.mean() < 3.8
    # specific forces stay physiological and within an MTw's +-160 m/s^2 range
    f_pelvis = np.linalg.norm(s.imus["pelvis"].acc_S, axis=1)
    assert f_pelvis[w].max() < 2.5 * 9.81 and f_pelvis.max() < 3.5 * 9.81
    assert np.linalg.norm(s.imus["foot_l"].acc_S, axis=1).max() < 160.0


def test_distances_durations_and_phases(walking, biking):
    md = walking.metadata["simulator"]
    assert 100.0 < md["distance_m"] < 120.0
    assert walking.truth.t_s[-1] == pytest.approx(80.0)
    assert [p[2] for p in walking.truth.phases] == ["still", "walk", "run"]
    still = walking.truth.phases[0]
    assert still[1] == pytest.approx(20.0)
    run = walking.truth.phases[2]
    assert 5.0 < run[1] - run[0] < 15.0
    pel = walking.truth.segments["pelvis"].p_L
    assert 100.0 < np.sum(np.linalg.norm(np.diff(pel[:, :2], axis=0), axis=1)) < 120.0
    mb = biking.metadata["simulator"]
    assert mb["distance_m"] > 1000.0
    assert [p[2] for p in biking.truth.phases] == ["still", "bike", "stop", "bike"]
    pb = biking.truth.segments["pelvis"].p_L
    assert np.sum(np.linalg.norm(np.diff(pb[:, :2], axis=0), axis=1)) > 1000.0


def test_duration_scales_the_moving_part():
    short = build_motion(SimConfig(ideal_subject=True, scenario="walking", duration_s=40.0), BodyDimensions.from_height(1.8))
    assert short.timing.walk_start_s == 20.0 and short.timing.end_s == 40.0
    assert short.timing.run_start_s < 40.0 - 1.5
    b = build_motion(SimConfig(ideal_subject=True, scenario="biking", duration_s=100.0), BodyDimensions.from_height(1.8))
    assert b.timing.stop_s == 10.0 and 300.0 < b.distance_m() < 400.0


# ----------------------------------------------------------------------------- paths
def test_loop_path_ends_where_it_started():
    for length in (108.0, 1032.5):
        path = make_path("loop", length, 0.3)
        end = path.position(Jet.time(np.array([length]))).v[0]
        assert np.abs(end).max() < 1e-9
        assert path.heading_np(np.array([length]))[0] == pytest.approx(0.3 + 2 * np.pi)
        mid = path.position_np(np.array([0.5 * length]))[0]
        assert np.linalg.norm(mid) > 0.1 * length  # it is a loop, not a line back and forth


def test_loop_sessions_return_to_the_start():
    w = simulate(SimConfig(ideal_subject=True, scenario="walking", path="loop", duration_s=40.0, noise_free=True))
    pel = w.truth.segments["pelvis"].p_L
    assert np.linalg.norm(pel[-1, :2] - pel[0, :2]) < 0.1
    assert np.max(np.linalg.norm(pel[:, :2] - pel[0, :2], axis=1)) > 5.0


def test_zigzag_turns_smoothly(walking_zigzag):
    s = walking_zigzag
    heading = np.unwrap(rot.heading_of(_R(s.truth.segments["pelvis"])))
    assert np.ptp(heading[s.truth.t_s > 22.0]) > np.radians(50.0)
    path = make_path("zigzag", 100.0, 0.0)
    # curvature (and its derivative) continuous: halving the step halves the largest change
    for order in (1, 2):
        d1 = np.abs(np.diff(path.heading_np(np.linspace(0, 100, 20001), order))).max()
        d2 = np.abs(np.diff(path.heading_np(np.linspace(0, 100, 40001), order))).max()
        assert 0.4 < d2 / d1 < 0.6, order


def test_path_derivatives_are_consistent():
    for kind in ("straight", "zigzag", "loop"):
        path = make_path(kind, 200.0, -0.7)
        s = np.linspace(0.0, 200.0, 4001)
        h = 1e-3
        d_fd = (path.position_np(s + h) - path.position_np(s - h)) / (2 * h)
        psi = path.heading_np(s)
        assert np.abs(d_fd - np.stack([np.cos(psi), np.sin(psi)], -1)).max() < 1e-6


# ----------------------------------------------------------------------------- derivatives and smoothness
C1 = np.array([1 / 280, -4 / 105, 1 / 5, -4 / 5, 0, 4 / 5, -1 / 5, 4 / 105, -1 / 280])
C2 = np.array([-1 / 560, 8 / 315, -1 / 5, 8 / 5, -205 / 72, 8 / 5, -1 / 5, 8 / 315, -1 / 560])


@pytest.mark.parametrize("scenario,window", [("walking", (30.0, 31.5)), ("walking", (74.0, 75.0)), ("biking", (100.0, 101.0))])
def test_jets_match_finite_differences(scenario, window):
    """Velocities, accelerations and angular rates (exact jets) against 8th-order central
    differences of the pose functions (h = 1 ms): agreement to the differences' own accuracy."""
    cfg = SimConfig(ideal_subject=True, scenario=scenario)
    dims = BodyDimensions.from_height(cfg.height_m)
    motion = build_motion(cfg, dims)
    t = np.arange(window[0], window[1], 1.0 / 240.0)
    h = 1e-3
    stencil = [body_poses(motion.drive(t + j * h), dims) for j in range(-4, 5)]
    exact = body_poses(motion.drive(t), dims)
    for name in SEGMENTS:
        p = np.stack([st[name].p_L.v for st in stencil])
        R = np.stack([st[name].R_LB.v for st in stencil])
        kin = frame_kinematics(exact[name])
        v_fd = np.tensordot(C1, p, 1) / h
        a_fd = np.tensordot(C2, p, 1) / h**2
        Rd_fd = np.tensordot(C1, R, 1) / h
        W = np.einsum("nji,njk->nik", kin.R_LB, Rd_fd)
        w_fd = 0.5 * np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], -1)
        scale = 1.0 + np.abs(kin.a_L).max()
        assert np.abs(v_fd - kin.v_L).max() < 1e-6, name
        assert np.abs(a_fd - kin.a_L).max() < 1e-3 * scale, name
        assert np.abs(w_fd - kin.omega_B).max() < 1e-6, name


def test_accelerations_are_continuous_at_gait_events():
    """C2: the acceleration of every segment has no jump at toe-off, touch-down or transitions."""
    cfg = SimConfig(ideal_subject=True, scenario="walking")
    dims = BodyDimensions.from_height(cfg.height_m)
    motion = build_motion(cfg, dims)
    events = np.concatenate([np.r_[p.t_on[1:], p.t_off] for p in motion.plans.values()])
    tm = motion.timing
    events = np.concatenate([events, [tm.npose_end_s, tm.walk_start_s, tm.walk_start_s + tm.walk_ramp_s, tm.run_start_s]])
    events = events[(events > 0.0) & (events < tm.end_s)]
    def jumps(d):
        before = body_poses(motion.drive(events - d), dims)
        after = body_poses(motion.drive(events + d), dims)
        return {
            name: (
                np.abs(after[name].p_L.dd - before[name].p_L.dd).max(axis=1),
                np.abs(after[name].R_LB.dd - before[name].R_LB.dd).max(axis=(1, 2)),
            )
            for name in SEGMENTS
        }

    # a jump would stay as the gap d shrinks; a continuous function's change shrinks with d
    coarse, fine = jumps(1e-6), jumps(1e-7)
    for name in SEGMENTS:
        for c, f in zip(coarse[name], fine[name]):
            assert np.all(f < 0.2 * c + 1e-7), name
            assert f.max() < 0.05, name


def test_antenna_truth(walking):
    s = walking
    tr = s.truth
    lever = BodyDimensions.from_height(1.8).antenna_lever_arm()
    pel = tr.segments["pelvis"]
    assert np.abs(tr.antenna_p_L - (pel.p_L + np.einsum("nij,j->ni", _R(pel), lever))).max() < 1e-12
    assert lever[2] > 0.7  # a real lever arm from the pelvis to the head
    # the epochs' truth lies on the 240 Hz antenna track
    p_i = np.stack([np.interp(tr.gnss_t_s, tr.t_s, tr.antenna_p_L[:, i]) for i in range(3)], -1)
    assert np.abs(p_i - tr.gnss_antenna_p_L).max() < 2e-3
    v_fd = np.gradient(tr.antenna_p_L, tr.t_s, axis=0)
    v_i = np.stack([np.interp(tr.gnss_t_s, tr.t_s, v_fd[:, i]) for i in range(3)], -1)
    assert np.abs(v_i - tr.gnss_antenna_v_L).max() < 0.05
