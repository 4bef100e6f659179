"""The gyro-bias linearisation point averaged over a longer still run (PreprocessConfig.bias_still_s,
off by default): its mechanics, and why it is off (a standing subject's sway)."""

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess


def test_bias_over_a_longer_still_run():
    s = api.simulate(scenario="walking", seed=2, duration_s=30.0)  # 20 s standing
    base = preprocess(s, PreprocessConfig())
    longer = preprocess(s, PreprocessConfig(bias_still_s=15.0))
    assert not any("gyro bias: still runs" in line for line in base.log)
    note = [line for line in longer.log if "gyro bias: still runs" in line]
    assert note and all(f"{n} [0.000, 15.000] s" in note[0] for n in s.imus), note
    # the orientation and the mounts still come from the (short) still interval
    assert longer.still == base.still
    for n in s.imus:
        assert np.allclose(longer.q_LS0[n], base.q_LS0[n])
    err = {name: np.rad2deg([np.linalg.norm(pre.increments[n].bw_lin - s.truth.gyro_bias_S[n][0]) for n in s.imus])
           for name, pre in (("base", base), ("longer", longer))}
    # the default 2 s: within 0.02 deg/s of the true bias; 15 s takes in the standing subject's
    # slow sway (measured: up to 0.29 deg/s), which is why the default stays short
    assert err["base"].max() < 0.02, err
    assert np.median(err["longer"]) > 2 * np.median(err["base"]), err


def _walk_with_foot_r_settling(amp_deg_s: float, tau_s: float):
    """A 30 s simulated walk (20 s standing) whose foot_r gyro turns about up by amp_deg_s
    decaying with time constant tau_s from the recording's start (a sensor settling); returns
    the session and foot_r's up direction in its frame (the first 2 s' mean specific force)."""
    from dataclasses import replace

    s = api.simulate(scenario="walking", seed=2, duration_s=30.0)
    foot = s.imus["foot_r"]
    t = foot.t_s - foot.t_s[0]
    up = np.mean(foot.acc_S[t < 2.0], axis=0)
    up /= np.linalg.norm(up)
    settle = np.deg2rad(amp_deg_s) * np.exp(-t / tau_s)
    return replace(s, imus={**s.imus, "foot_r": replace(foot, gyr_S=foot.gyr_S + settle[:, None] * up)}), up


def test_a_foot_takes_its_bias_about_up_from_its_whole_still_run():
    """A foot sensor settling after it was put down (a decaying 0.3 deg/s turn about up in its
    first seconds, like the x-io foot) contaminates the 2-s still interval's mean; the foot's
    whole still run (``bias_up_from_run="feet"``, the default) reads the bias about up, while
    the tilt components and every sensor above the ankle (whose standing sway the long run
    would take in) keep the still interval."""
    s, up = _walk_with_foot_r_settling(0.3, 1.5)
    new = preprocess(s, PreprocessConfig())
    old = preprocess(s, PreprocessConfig(bias_up_from_run="none"))
    true = s.truth.gyro_bias_S["foot_r"][0]
    err_up = {k: np.rad2deg(abs((p.increments["foot_r"].bw_lin - true) @ up)) for k, p in (("new", new), ("old", old))}
    assert err_up["old"] > 0.1, err_up  # the 2-s mean takes in the settling (0.3 * 1.5 / 2 deg/s)
    assert err_up["new"] < 0.04, err_up  # over the 20-s run it is diluted ten times
    d = new.increments["foot_r"].bw_lin - old.increments["foot_r"].bw_lin
    np.testing.assert_allclose(d - (d @ up) * up, 0.0, atol=1e-7)  # tilt components unchanged (up: this 2 s, not the interval)
    for n in s.imus:
        if not n.startswith("foot"):
            np.testing.assert_array_equal(new.increments[n].bw_lin, old.increments[n].bw_lin)
    assert any("gyro bias foot_r: about up" in line for line in new.log)


def test_the_settling_is_left_out_of_the_foot_run_mean_about_up():
    """A foot whose gyro settles after the recording starts (a 0.3 deg/s turn about up decaying
    over 0.5 s, then its bias): the run's mean takes in the settling, the run without its first
    2 s (``bias_up_settle_s``, the default) does not; the tilt components and the sensors above the ankle stay
    as they were; a run too short to leave ``min_still_s`` after the skip is used whole."""
    s, up = _walk_with_foot_r_settling(3.0, 0.5)
    whole = preprocess(s, PreprocessConfig(bias_up_settle_s=0.0))
    skip = preprocess(s, PreprocessConfig())  # the default: 2 s
    assert skip.increments["foot_r"].bw_lin.tolist() == preprocess(s, PreprocessConfig(bias_up_settle_s=2.0)).increments["foot_r"].bw_lin.tolist()
    true = s.truth.gyro_bias_S["foot_r"][0]
    err_up = {k: np.rad2deg(abs((p.increments["foot_r"].bw_lin - true) @ up)) for k, p in (("whole", whole), ("skip", skip))}
    assert err_up["whole"] > 0.05, err_up  # 3 deg/s * 0.5 s spread over the ~20-s run
    assert err_up["skip"] < 0.2 * err_up["whole"], err_up  # e^-4 of the settling is left after 2 s
    d = skip.increments["foot_r"].bw_lin - whole.increments["foot_r"].bw_lin
    np.testing.assert_allclose(d - (d @ up) * up, 0.0, atol=1e-7)
    for n in s.imus:
        if not n.startswith("foot"):  # the other foot, still from the start, moves by its own first 2 s only
            np.testing.assert_array_equal(skip.increments[n].bw_lin, whole.increments[n].bw_lin)
    # a skip that leaves less than min_still_s of the run: the whole run, as without it
    too_long = preprocess(s, PreprocessConfig(bias_up_settle_s=100.0))
    np.testing.assert_array_equal(too_long.increments["foot_r"].bw_lin, whole.increments["foot_r"].bw_lin)


def test_a_gyro_that_does_not_settle_keeps_its_whole_run():
    """The settle rule's test (``bias_up_settle_rule = "test"``, the default): a simulated foot
    whose gyro has white noise and a constant bias only (no settling) keeps the whole still run
    in its mean about up, as ``bias_up_settle_s = 0`` does; ``"always"`` (the rule before) leaves
    the first 2 s out whatever they read; the log says which and why."""
    s = api.simulate(scenario="walking", seed=2, duration_s=30.0)
    test = preprocess(s, PreprocessConfig())
    whole = preprocess(s, PreprocessConfig(bias_up_settle_s=0.0))
    always = preprocess(s, PreprocessConfig(bias_up_settle_rule="always"))
    for f in ("foot_l", "foot_r"):
        np.testing.assert_array_equal(test.increments[f].bw_lin, whole.increments[f].bw_lin)
        assert not np.array_equal(always.increments[f].bw_lin, whole.increments[f].bw_lin)
        line = next(x for x in test.log if f"gyro bias {f}: about up" in x)
        assert "the whole run (its first 2 s within" in line, line
        assert "left out" in next(x for x in always.log if f"gyro bias {f}: about up" in x)


def test_the_settle_test_separates_a_settling_start_from_noise():
    """``settle_differs`` on 20-s still runs of white noise (0.02 deg/s per 1-s mean), 200 seeds:
    beyond the threshold on at most 5 % (measured 2.6 % over 1000 seeds: a false "settling" costs
    only 2 of the 20 s of the average); the same noise after a start decaying from 0.3 (its first
    1-s mean 0.16 above the rest, as on the x-io short walk, -0.21 against -0.05): beyond it on
    every seed (measured at least 4.4); a rest of 2 s (two 1-s means) cannot be judged (None)."""
    from gnssmocap.estimator.preprocess import SETTLE_Z, settle_differs

    t = np.arange(0.0, 20.0, 1 / 100)
    z_noise, z_settle = [], []
    for seed in range(200):
        w = 0.2 * np.random.default_rng(seed).standard_normal(t.size)  # 0.2 / sqrt(100) = 0.02 per 1-s mean
        z_noise.append(settle_differs(t, w, 0.0, 20.0, 2.0))
        z_settle.append(settle_differs(t, w + 0.3 * np.exp(-t / 0.7), 0.0, 20.0, 2.0))
    assert np.mean(np.array(z_noise) > SETTLE_Z) <= 0.05, sorted(z_noise)[-12:]
    assert 0.6 < np.median(z_noise) < 1.6  # ~ the median of the larger of two |t|: a real statistic
    assert min(z_settle) > SETTLE_Z, min(z_settle)
    assert settle_differs(t, w, 0.0, 4.0, 2.0) is None


def test_a_negative_settling_time_is_refused():
    import pytest

    from gnssmocap.errors import InputError

    with pytest.raises(InputError, match="bias_up_settle_s"):
        PreprocessConfig(bias_up_settle_s=-1.0)
    with pytest.raises(InputError, match="foot_bias_up_settle_s"):
        api.EstimatorConfig(foot_bias_up_settle_s=-1.0)
    with pytest.raises(InputError, match="bias_up_settle_rule"):
        PreprocessConfig(bias_up_settle_rule="sometimes")
    with pytest.raises(InputError, match="foot_bias_up_settle_rule"):
        api.EstimatorConfig(foot_bias_up_settle_rule="sometimes")
