"""The initial guess helpers: the GNSS track smoother, the yaw/shift fit of the foot track and
the inertial refinement of the tracks (positions and velocities from the IMU increments)."""

import numpy as np
import pytest

from gnssmocap.estimator.initial_guess import _fit_yaw_shift, smooth_track


def test_smooth_track_keeps_length_and_removes_noise():
    rng = np.random.default_rng(0)
    t_fix = np.arange(0.0, 60.0, 0.25)
    truth = np.column_stack([1.4 * t_fix, 0.2 * t_fix, np.zeros_like(t_fix)])
    fixes = truth + rng.normal(scale=2.0, size=truth.shape)
    for n in (3, 7, 26, 600):  # windows shorter than the kernel too
        t_out = np.linspace(0.0, 59.0, n)
        assert smooth_track(t_fix, fixes, t_out).shape == (n, 3)
    t_out = np.arange(5.0, 55.0, 0.1)
    err = smooth_track(t_fix, fixes, t_out) - np.column_stack([1.4 * t_out, 0.2 * t_out, 0 * t_out])
    assert np.sqrt(np.mean(err[:, :2] ** 2)) < 0.6  # the raw fixes are off by 2 m per axis


def test_fit_yaw_shift_recovers_a_rigid_motion():
    rng = np.random.default_rng(1)
    a = np.cumsum(rng.normal(size=(200, 3)) * [1.0, 1.0, 0.01], axis=0)
    yaw = 0.3
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    b = a @ R.T + np.array([5.0, -3.0, 1.5])
    y, shift = _fit_yaw_shift(a, b)
    assert abs(y - yaw) < 1e-9 and np.allclose(a @ R.T + shift, b, atol=1e-9)
    # a short track is only shifted, never rotated on noise
    y0, _ = _fit_yaw_shift(a[:3] * 0.01, b[:3])
    assert y0 == 0.0


def _strapdown_case(n=300, T=0.1, seed=2):
    """A random smooth motion and its exact (noise-free) increments in a rotating sensor frame."""
    from gnssmocap.estimator.initial_guess import strapdown_positions
    from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize

    rng = np.random.default_rng(seed)
    q = np.empty((n, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    for k in range(n - 1):
        q[k + 1] = quat_normalize(quat_mul(q[k], quat_exp(rng.normal(scale=0.05, size=3))))
    dv = np.cumsum(rng.normal(scale=0.02, size=(n - 1, 3)), axis=0) * 0.1
    dp = rng.normal(scale=0.002, size=(n - 1, 3))
    p, v = strapdown_positions(q, dv, dp, T, np.array([1.0, 2.0, 0.5]), np.array([0.3, -0.1, 0.0]))
    return q, dv, dp, T, p, v


def test_inertial_track_recovers_the_motion_its_increments_describe():
    from gnssmocap.estimator.initial_guess import inertial_track

    q, dv, dp, T, p, v = _strapdown_case()
    rng = np.random.default_rng(3)
    # anchored to a track off by 0.3 m (white): the increments pull positions and velocities back
    anchor = p + rng.normal(scale=0.3, size=p.shape)
    pe, ve = inertial_track(q, dv, dp, T, anchor, 0.5, 5e-4, 5e-3)
    assert np.sqrt(np.mean((pe - p) ** 2)) < 0.05
    assert np.sqrt(np.mean((ve - v) ** 2)) < 0.01
    # finite differences of the noisy anchor are off by metres per second
    assert np.sqrt(np.mean((np.gradient(anchor, T, axis=0) - v) ** 2)) > 1.0
    # positions held (anchor sigma 0): exactly the anchor, and the velocities those positions imply
    ph, vh = inertial_track(q, dv, dp, T, p, 0.0, 5e-4, 5e-3)
    assert np.array_equal(ph, p) and np.allclose(vh, v, atol=1e-9)


def test_inertial_track_honours_zero_velocity():
    from gnssmocap.estimator.initial_guess import inertial_track

    q, dv, dp, T, p, v = _strapdown_case(n=100)
    zupt = np.zeros(len(p), dtype=bool)
    zupt[40:60] = True
    _, ve = inertial_track(q, dv, dp, T, p, 0.5, 5e-4, 5e-3, zupt=zupt, sig_zupt=1e-4)
    _, vf = inertial_track(q, dv, dp, T, p, 0.5, 5e-4, 5e-3)
    assert np.abs(ve[zupt]).max() < 0.5 * np.abs(vf[zupt]).max()


@pytest.mark.slow
def test_inertial_guess_is_feasible_and_explains_the_increments():
    """On a simulated walk (realistic subject): the inertial guess keeps the joint constraints
    (its chain is placed by forward kinematics) and its dynamics cost is a small fraction of
    the kinematic guess' (finite-difference velocities)."""
    from gnssmocap import api
    from gnssmocap.estimator.estimate import antenna_lever_arm, initial_priors, preprocess_config, resolve_sensor_set
    from gnssmocap.estimator.initial_guess import initial_guess
    from gnssmocap.estimator.preprocess import preprocess
    from gnssmocap.estimator.problem import Problem, make_spec, stance_height_pairs
    from gnssmocap.models.body import BodyDimensions
    from gnssmocap.sim import SimConfig, simulate

    s = simulate(SimConfig(scenario="walking", seed=4, still_s=3.0, duration_s=8.0))
    cfg = api.EstimatorConfig()
    set_name, seg, chain = resolve_sensor_set(s, cfg.sensor_set)
    pre = preprocess(s, preprocess_config(cfg, seg))
    feet = tuple(n for n, g in seg.items() if g.startswith("foot"))
    spec = make_spec(seg, chain, len(pre.t_s), cfg, True, s.gnss.antenna_segment, height_pairs=stance_height_pairs(pre, feet))
    prob = Problem(spec)
    l_S = antenna_lever_arm(s, pre, spec, cfg)
    prob.set_lever_arm(l_S)
    dims = BodyDimensions.from_height(s.subject.height_m, s.subject.segment_lengths_m or None)
    priors, p0 = initial_priors(pre, spec, cfg, l_S)
    p = prob.parameters(pre, cfg, dims, init_prior=priors)
    cost, viol = {}, {}
    for inertial in (False, True):
        x0 = initial_guess(pre, spec, prob.layout, dims, p0, l_S, True, inertial=inertial, sigmas=cfg.sigmas.for_step(pre.T_s))
        cost[inertial] = prob.nlp.cost_by_term(x0, p)["dynamics"]
        g = np.asarray(prob.nlp.g_fun(x0, p)).ravel()
        viol[inertial] = float(np.max(np.maximum(prob.nlp.lbg - g, g - prob.nlp.ubg), initial=0.0))
    assert viol[True] < 1e-9 and viol[False] < 1e-9
    assert cost[True] < 0.05 * cost[False], cost


def test_propagate_orientation_is_the_chain_of_hamilton_products():
    from gnssmocap.estimator.initial_guess import propagate_orientation
    from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize

    rng = np.random.default_rng(4)
    dq = quat_exp(rng.normal(scale=0.1, size=(50, 3)))
    q0 = quat_normalize(rng.normal(size=4))
    q = [quat_normalize(q0)]
    for d in dq:
        q.append(quat_mul(q[-1], d))
    assert np.allclose(propagate_orientation(q0, dq), quat_normalize(np.array(q)), atol=1e-14)
    assert propagate_orientation(q0, dq[:0]).shape == (1, 4)


def test_initial_guess_option_is_validated():
    from gnssmocap.errors import InputError
    from gnssmocap.estimator.config import EstimatorConfig, SolverOptions

    assert SolverOptions().initial_guess == "inertial"
    assert EstimatorConfig().with_overrides(["solver_options.initial_guess=kinematic"]).solver_options.initial_guess == "kinematic"
    with pytest.raises(InputError, match="initial_guess"):
        SolverOptions(initial_guess="fk")


def _moving_then_still(n=200, n_move=120, T=0.1, seed=4):
    """A foot moving at ~5 m/s (a pedalling rider) that brakes and stands still for its last
    ``n - n_move`` instants, with its exact increments in a rotating sensor frame; stance flags
    where it is still."""
    from gnssmocap.estimator.initial_guess import strapdown_positions
    from gnssmocap.models.frames import GRAVITY_L
    from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize, quat_to_matrix

    rng = np.random.default_rng(seed)
    q = np.empty((n, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    for k in range(n - 1):
        turn = rng.normal(scale=0.05, size=3) if k < n_move else np.zeros(3)
        q[k + 1] = quat_normalize(quat_mul(q[k], quat_exp(turn)))
    t = np.arange(n) * T
    speed = np.where(t < (n_move - 40) * T, 5.0, np.clip(5.0 * (n_move * T - t) / (40 * T), 0.0, 5.0))
    v = np.column_stack([speed, 0.3 * np.sin(t) * (speed > 0), np.zeros(n)])
    p = np.vstack([[2.0, -1.0, 0.3], 2.0 + np.zeros((n - 1, 3))])
    p[1:] = p[0] + np.cumsum(T * 0.5 * (v[:-1] + v[1:]), axis=0)
    R = quat_to_matrix(q[:-1])
    dv = np.einsum("kji,kj->ki", R, v[1:] - v[:-1] - T * GRAVITY_L)
    dp = np.einsum("kji,kj->ki", R, p[1:] - p[:-1] - T * v[:-1] - 0.5 * T * T * GRAVITY_L)
    stance = speed == 0.0
    assert strapdown_positions(q, dv, dp, T, p[0], v[0])[0] == pytest.approx(p, abs=1e-9)  # the increments are exact
    return q, dv, dp, T, p, stance


def test_zupt_strapdown_starts_from_the_first_stance_not_from_rest_at_instant_0():
    """A window that starts while the feet move (a ride's window before its stop): the
    zero-velocity-aided track integrates from the stance (v = 0 known) backward, so it follows
    the motion; started at rest at instant 0 it runs off by the speed times the time to the stop."""
    from gnssmocap.estimator.initial_guess import strapdown_positions, zupt_strapdown

    q, dv, dp, T, p, stance = _moving_then_still()
    track = zupt_strapdown(q, dv, dp, T, p[0], stance)
    assert np.abs(track - p).max() < 1e-6
    from_rest, _ = strapdown_positions(q, dv, dp, T, p[0], np.zeros(3), stance)
    assert np.abs(from_rest - p).max() > 10.0  # what the guess did before: ~5 m/s x 10 s
    # a track that starts in stance (a recording's still start) is the forward strapdown, bit for bit
    k1 = int(np.flatnonzero(stance)[0])
    qs, dvs, dps, st = q[k1:], dv[k1:], dp[k1:], stance[k1:]
    fwd, _ = strapdown_positions(qs, dvs, dps, T, p[k1], np.zeros(3), st)
    assert np.array_equal(zupt_strapdown(qs, dvs, dps, T, p[k1], st), fwd)


def test_longest_unaided_counts_the_runs_without_stance():
    from gnssmocap.estimator.initial_guess import longest_unaided

    st = np.array([1, 1, 0, 0, 0, 1, 0, 0], dtype=bool)
    assert longest_unaided(st) == 3
    assert longest_unaided(st[2:]) == 3 and longest_unaided(st[5:]) == 2  # from the first / to the last instant
    assert longest_unaided(np.ones(4, dtype=bool)) == 0 and longest_unaided(np.zeros(4, dtype=bool)) == 4


def _root_guess(s, contacts: bool):
    from dataclasses import replace

    from gnssmocap import api
    from gnssmocap.estimator.estimate import antenna_lever_arm, initial_priors, preprocess_config, resolve_sensor_set
    from gnssmocap.estimator.initial_guess import initial_guess
    from gnssmocap.estimator.preprocess import preprocess
    from gnssmocap.estimator.problem import Problem, make_spec
    from gnssmocap.models.body import BodyDimensions

    cfg = api.EstimatorConfig()
    cfg = replace(cfg, terms=replace(cfg.terms, contacts=contacts))
    set_name, seg, chain = resolve_sensor_set(s, cfg.sensor_set)
    pre = preprocess(s, preprocess_config(cfg, seg))
    spec = make_spec(seg, chain, len(pre.t_s), cfg, True, s.gnss.antenna_segment)
    prob = Problem(spec)
    l_S = antenna_lever_arm(s, pre, spec, cfg)
    dims = BodyDimensions.from_height(s.subject.height_m, s.subject.segment_lengths_m or None)
    _, p0 = initial_priors(pre, spec, cfg, l_S)
    x0 = initial_guess(pre, spec, prob.layout, dims, p0, l_S, True, inertial=True, sigmas=cfg.sigmas.for_step(pre.T_s))
    return prob.layout.unpack(x0)[spec.antenna_sensor]["p"], pre


@pytest.mark.slow
def test_the_root_follows_the_feet_only_where_they_rest_often():
    """The feet's zero-velocity track gives the root its track on a walk (rests every step);
    on a ride (rests > ``ZUPT_MAX_GAP_S`` apart: the still start, one stop) the root takes the
    GNSS track, the same as with contacts off."""
    from gnssmocap.estimator.initial_guess import ZUPT_MAX_GAP_S, longest_unaided
    from gnssmocap.sim import SimConfig, simulate

    ride = simulate(SimConfig(scenario="biking", seed=2, duration_s=50.0))  # stop at 30-40 s
    on, pre = _root_guess(ride, True)
    assert max(longest_unaided(pre.stance[f]) for f in ("foot_l", "foot_r")) * pre.T_s > ZUPT_MAX_GAP_S
    assert any(pre.stance[f].any() for f in ("foot_l", "foot_r"))
    off, _ = _root_guess(ride, False)
    assert np.array_equal(on, off)
    walk = simulate(SimConfig(scenario="walking", seed=4, still_s=3.0, duration_s=8.0))
    on, pre = _root_guess(walk, True)
    assert max(longest_unaided(pre.stance[f]) for f in ("foot_l", "foot_r")) * pre.T_s < ZUPT_MAX_GAP_S
    off, _ = _root_guess(walk, False)
    assert np.abs(on - off).max() > 0.1
