"""The pivot test (``stance.pivot_gyr_radps``: a foot turning on the ground about the vertical)
and the heel-strike guard on the detector's own flags (``stance.impact_guard``), on synthetic
signals and on the Voisard et al. trials (skipped when ../shared is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnssmocap.errors import InputError
from gnssmocap.estimator.preprocess import PreprocessConfig, preprocess
from gnssmocap.estimator.stance import (
    StanceConfig,
    detect_stance_samples,
    impact_ahead,
    pivot_still,
    shoe_statistic,
    stance_agreement,
)
from gnssmocap.io.session import ImuStream
from gnssmocap.models.rotations import quat_exp, quat_rotate

IPOL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "imu" / "ipol_gait_voisard2023"
G = 9.81
RATE = 100.0


def _spinning(axis_S: np.ndarray, rate_radps: float, n: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(acc_S, gyr_S) of a sensor at rest in translation turning at ``rate_radps`` about the fixed
    sensor axis ``axis_S`` (unit), with its z axis tilted 20 deg from up: gravity, seen in the
    sensor frame, turns about that axis unless the axis is up."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    axis = np.asarray(axis_S, float) / np.linalg.norm(axis_S)
    up0 = np.array([np.sin(0.35), 0.0, np.cos(0.35)])  # up in the sensor frame at t = 0
    # the sensor turns by +angle about axis: a fixed vector of L seen in S turns by -angle
    up_S = quat_rotate(quat_exp(-(rate_radps * t)[:, None] * axis[None, :]), np.repeat(up0[None], n, axis=0))
    acc = G * up_S + 0.01 * rng.standard_normal((n, 3))
    gyr = rate_radps * np.repeat(axis[None], n, axis=0) + 0.002 * rng.standard_normal((n, 3))
    return acc, gyr


def test_pivot_about_up_is_still_a_tilting_foot_is_not():
    cfg = StanceConfig(pivot_gyr_radps=1.0)
    W = cfg.window_samples(RATE)
    up0 = np.array([np.sin(0.35), 0.0, np.cos(0.35)])
    acc, gyr = _spinning(up0, 0.8)  # spinning on the sole at 0.8 rad/s: SHOE alone refuses
    assert not np.any(shoe_statistic(acc, gyr, W, cfg, G) < cfg.gamma)
    assert pivot_still(acc, gyr, W, cfg, G)[W:-W].all()
    # the same rate about a horizontal axis (a foot rolling or swinging): refused
    acc, gyr = _spinning(np.array([0.0, 1.0, 0.0]), 0.8)
    assert not pivot_still(acc, gyr, W, cfg, G).any()
    # a pivot faster than the limit: refused
    acc, gyr = _spinning(up0, 1.3)
    assert not pivot_still(acc, gyr, W, cfg, G).any()
    # switched off, the detector is SHOE's
    acc, gyr = _spinning(up0, 0.8, n=300)
    s = ImuStream(name="foot_r", segment="foot_r", t_s=np.arange(300) / RATE, acc_S=acc, gyr_S=gyr)
    assert not detect_stance_samples(s, StanceConfig(gravity_from_rest=False, consistency_window_s=0, swing_gyr_radps=0,
                                                     pivot_gyr_radps=0.0)).any()
    on = detect_stance_samples(s, StanceConfig(gravity_from_rest=False, consistency_window_s=0, swing_gyr_radps=0,
                                               pivot_gyr_radps=1.0))
    assert on[W:-W].all()


def test_impact_ahead_marks_the_samples_before_a_jolt():
    t = np.arange(100) / RATE
    a = np.zeros(100)
    a[50] = 9.0
    ahead = impact_ahead(t, a, 6.0, 0.15)
    assert ahead[35:50].all()  # 0.01-0.15 s before the jolt
    assert not ahead[:35].any()  # 0.16 s and more before it
    assert not ahead[50:].any()  # the jolt itself and after it
    assert not impact_ahead(t, a, 9.5, 0.15).any()


def test_config_is_checked():
    with pytest.raises(InputError, match="stance.impact_guard"):
        StanceConfig(impact_guard=1)
    with pytest.raises(InputError, match="stance.pivot_gyr_radps"):
        StanceConfig(pivot_gyr_radps=-1.0)


@pytest.fixture(scope="module")
def trials():
    from gnssmocap.io.datasets.voisard import read_voisard_trial

    return {n: read_voisard_trial(IPOL, n) for n in ("1-1", "2-1", "10-1")}


@pytest.mark.skipif(not IPOL.is_dir(), reason="real data folder ../shared/data/real absent")
def test_awinda_pivot_covers_the_uturn_stance_and_no_swing(trials):
    """2-1 foot_r's U-turn stance (16.09-16.73 s: the foot spins about up at 0.6-0.8 rad/s) gets
    an update at the 10 Hz instants with the pivot test and none without it; no trial gets a
    new flag inside an annotated swing, at the samples or at the instants."""
    off_cfg, on_cfg = StanceConfig(pivot_gyr_radps=0.0, every_stance=False), StanceConfig(every_stance=False)
    assert on_cfg.pivot_gyr_radps == 1.0  # the default
    for name, tr in trials.items():
        off = preprocess(tr.session, PreprocessConfig(stance=off_cfg))
        on = preprocess(tr.session, PreprocessConfig(stance=on_cfg))
        for foot in ("foot_l", "foot_r"):
            s = tr.session.imus[foot]
            sw = tr.swings_s[foot]
            a_s = stance_agreement(s.t_s, detect_stance_samples(s, off_cfg), sw, tr.trial_s)
            b_s = stance_agreement(s.t_s, detect_stance_samples(s, on_cfg), sw, tr.trial_s)
            a_k = stance_agreement(off.t_s, off.stance[foot], sw, tr.trial_s)
            b_k = stance_agreement(on.t_s, on.stance[foot], sw, tr.trial_s)
            assert b_s.flagged_in_swing == a_s.flagged_in_swing, (name, foot)
            assert b_k.flagged_in_swing == a_k.flagged_in_swing, (name, foot)
            assert b_k.stances_with_zupt >= a_k.stances_with_zupt
            if name == "2-1" and foot == "foot_r":
                m = (on.t_s >= 16.09) & (on.t_s <= 16.73)
                assert not off.stance[foot][m].any() and on.stance[foot][m].any()
                assert (a_k.stances_with_zupt, b_k.stances_with_zupt) == (15, 16)


@pytest.mark.skipif(not IPOL.is_dir(), reason="real data folder ../shared/data/real absent")
def test_awinda_impact_guard_drops_the_uturn_terminal_swing_flag(trials):
    """2-1 foot_r's U-turn "swing" 15.91-16.09 s: the detector flags the foot (it barely moves)
    up to 0.07 s before a 9-11 m/s^2 jolt; the guard drops those flags (11 -> 2 samples, the
    instant at 16.0 s) and takes no stance's update away on any trial."""
    for name, tr in trials.items():
        for foot in ("foot_l", "foot_r"):
            s = tr.session.imus[foot]
            sw = tr.swings_s[foot]
            off = stance_agreement(s.t_s, detect_stance_samples(s, StanceConfig()), sw, tr.trial_s)
            on = stance_agreement(s.t_s, detect_stance_samples(s, StanceConfig(impact_guard=True)), sw, tr.trial_s)
            assert on.stances_with_zupt == off.stances_with_zupt, (name, foot)
            assert on.flagged_in_swing <= off.flagged_in_swing
            if name == "2-1" and foot == "foot_r":
                assert (off.flagged_in_swing, on.flagged_in_swing) == (11, 2)
    tr = trials["2-1"]
    on = preprocess(tr.session, PreprocessConfig(stance=StanceConfig(impact_guard=True)))
    off = preprocess(tr.session, PreprocessConfig(stance=StanceConfig()))
    k = int(np.argmin(np.abs(on.t_s - 16.0)))
    assert off.stance["foot_r"][k] and not on.stance["foot_r"][k]


def test_the_still_interval_detector_has_no_pivot_test():
    """The still interval (initial orientation, gyro biases) must be still: a sensor spinning at
    0.5 rad/s about up is not, though the stance detector's pivot test accepts it."""
    from gnssmocap.estimator.alignment import STILL_CONFIG, still_mask

    assert STILL_CONFIG.pivot_gyr_radps == 0.0
    up0 = np.array([np.sin(0.35), 0.0, np.cos(0.35)])
    acc, gyr = _spinning(up0, 0.5, n=400)
    s = ImuStream(name="pelvis", segment="pelvis", t_s=np.arange(400) / RATE, acc_S=acc, gyr_S=gyr)
    assert not still_mask({"pelvis": s})[1].any()
    assert detect_stance_samples(s, StanceConfig(gravity_from_rest=False, consistency_window_s=0, swing_gyr_radps=0))[5:-5].all()
