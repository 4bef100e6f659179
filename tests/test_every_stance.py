"""The per-stride rule (``stance.every_stance``): one zero-velocity update in every stance between
two swings, with a sigma that grows with the foot's measured rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnssmocap.errors import InputError
from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
from gnssmocap.estimator.problem import _contact_sigma
from gnssmocap.estimator.stance import StanceConfig, stance_agreement, true_runs
from gnssmocap.models.sigmas import Sigmas, stride_zero_velocity_sigma, zero_velocity_sigma
from gnssmocap.sim import SimConfig, simulate

IPOL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "imu" / "ipol_gait_voisard2023"

#: a still limit (sqrt(gamma) sigma_w = 0.07 rad/s) below the simulated rolling stances'
#: quietest instants: the detector flags the standing start and no walking stance
STRICT = dict(sigma_gyr_radps=0.0014)


@pytest.fixture(scope="module")
def fast_rolling_walk():
    """16 s at 2.1 m/s (the simulator's fastest walk for 1.80 m: Froude 0.5), rolling feet, MTw
    noise; running in its last ~3 s."""
    return simulate(SimConfig(seed=1, rolling_feet=True, speed_mps=2.1, duration_s=16.0, still_s=4.0,
                              ideal_subject=True, sensors=("pelvis", "foot_l", "foot_r")))


def _walking_stances(session, foot):
    """(start, end) s of the true contact runs of the walk: after the standing start, at least
    0.35 s long (the walking stances last 0.47 s, the running ones <= 0.3 s)."""
    c = session.truth.contacts[foot]
    t = np.asarray(session.truth.t_s)
    a, b = true_runs(c)
    runs = [(t[x], t[y - 1]) for x, y in zip(a, b)][1:]
    return [(lo, hi) for lo, hi in runs if hi - lo >= 0.35]


def _pre(session, **stance):
    return preprocess(session, PreprocessConfig(stance=StanceConfig(**stance), use_given_contacts=False, use_gnss=False))


def test_one_update_per_stance_none_in_a_swing(fast_rolling_walk):
    s = fast_rolling_walk
    off = _pre(s, **STRICT, every_stance=False)
    on = _pre(s, **STRICT, every_stance=True)
    assert off.stance_stride == {}
    tc = np.asarray(s.truth.t_s)
    for foot in ("foot_l", "foot_r"):
        stances = _walking_stances(s, foot)
        assert len(stances) >= 9
        t = on.t_s
        inside = lambda lo, hi: (t >= lo - 1e-9) & (t <= hi + 1e-9)  # noqa: E731
        # without the rule the strict detector gives the walk (almost) nothing
        assert sum(off.stance[foot][inside(lo, hi)].any() for lo, hi in stances) <= 1
        added = on.stance_stride[foot]
        for lo, hi in stances:
            assert added[inside(lo, hi)].sum() == 1, (foot, lo, hi)
        # every added instant lies in a true contact run (no flag in a swing)
        contact = s.truth.contacts[foot][np.clip(np.searchsorted(tc, t[added] - 1e-9), 0, len(tc) - 1)]
        assert contact.all()
        # the detector's own flags are kept as they were
        assert np.array_equal(on.stance[foot] & ~added, off.stance[foot])


def test_default_detector_keeps_quiet_stances(fast_rolling_walk):
    """With the default detector the rule only fills stances it left empty: a stance the
    detector covers gets no second update."""
    on = _pre(fast_rolling_walk, every_stance=True)
    off = _pre(fast_rolling_walk, every_stance=False)
    for foot in ("foot_l", "foot_r"):
        added = on.stance_stride.get(foot, np.zeros(len(on.t_s), bool))
        assert np.array_equal(on.stance[foot] & ~added, off.stance[foot])
        for lo, hi in _walking_stances(fast_rolling_walk, foot):
            m = (on.t_s >= lo - 1e-9) & (on.t_s <= hi + 1e-9)
            assert not (added[m].any() and off.stance[foot][m].any())


def test_sigma_grows_with_the_measured_rate(fast_rolling_walk):
    pre = _pre(fast_rolling_walk, **STRICT, every_stance=True)
    sig = Sigmas().for_step(pre.T_s)
    ks = np.arange(len(pre.t_s))
    for foot in ("foot_l", "foot_r"):
        inc = pre.increments[foot]
        w = np.linalg.norm(inc.omega_S - inc.bw_lin, axis=1)
        added = pre.stance_stride[foot]
        s_k = _contact_sigma(sig, pre, foot, ks)
        expect = np.hypot(sig.zero_velocity_mps, w * sig.zero_velocity_stride_turn_m)
        np.testing.assert_allclose(s_k[added], expect[added], rtol=1e-12)
        np.testing.assert_allclose(s_k[~added], zero_velocity_sigma(sig, (inc.omega_S - inc.bw_lin)[~added]), rtol=1e-12)
        order = np.argsort(w[added])
        assert np.all(np.diff(s_k[added][order]) >= 0)
        # a rolling instant gets a weaker update than the same rate at a detected still moment
        moving = added & (w > 0.05)
        assert moving.any() and np.all(s_k[moving] > zero_velocity_sigma(sig, (inc.omega_S - inc.bw_lin)[moving]))
    # a still foot keeps the still-foot sigma
    np.testing.assert_allclose(stride_zero_velocity_sigma(sig, np.zeros((1, 3))), sig.zero_velocity_mps)


def test_config_is_checked():
    with pytest.raises(InputError, match="stance.every_stance"):
        StanceConfig(every_stance=1)
    with pytest.raises(InputError, match="stance.every_stance_max_s"):
        StanceConfig(every_stance_max_s=-1.0)
    with pytest.raises(InputError, match="sigmas.zero_velocity_stride_turn_m"):
        Sigmas(zero_velocity_stride_turn_m=0.0)


@pytest.mark.skipif(not IPOL.is_dir(), reason="real data folder ../shared/data/real absent")
@pytest.mark.parametrize("name", ["1-1", "2-1", "10-1"])
def test_awinda_every_stance_covered_none_added_in_a_swing(name):
    """Voisard et al. trials at the 10 Hz instants: the fast walker (10-1) gets an update in
    every stance (8/16 and 4/15 without the rule, with the default pivot test; 6/16 and 4/15
    without either), and no trial gets an added flag in a swing; every stance of every trial has
    an update with the defaults (the issue's >= 94 % target)."""
    from gnssmocap.io.datasets.voisard import read_voisard_trial

    trial = read_voisard_trial(IPOL, name)
    pre = preprocess(trial.session, PreprocessConfig(stance=StanceConfig(every_stance=True)))
    for foot in ("foot_l", "foot_r"):
        added = pre.stance_stride.get(foot, np.zeros(len(pre.t_s), bool))
        ag = stance_agreement(pre.t_s, pre.stance[foot], trial.swings_s[foot], trial.trial_s)
        before = stance_agreement(pre.t_s, pre.stance[foot] & ~added, trial.swings_s[foot], trial.trial_s)
        assert ag.flagged_in_swing == before.flagged_in_swing, foot
        if name == "10-1":
            assert before.share_stances_with_zupt <= 0.5
        else:
            assert ag.stances_with_zupt >= before.stances_with_zupt
        assert ag.share_stances_with_zupt >= 0.94, (foot, ag)
    # the defaults are the rule and the pivot test: the estimator gets the same flags
    dflt = preprocess(trial.session, PreprocessConfig())
    for foot in ("foot_l", "foot_r"):
        assert np.array_equal(dflt.stance[foot], pre.stance[foot]), foot
