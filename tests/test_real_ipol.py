"""Xsens MTw trials of Voisard et al. (2023): stance detector vs hand-checked gait events, and
the pelvis + feet smoother's walked distances (10 m out, U-turn, 10 m back; no GNSS).

Figures (``benchmarks/real.py``, one ``StanceConfig()`` default for all trials), samples:
stances with a zero-velocity flag / flags inside a swing: 1-1 100 % / 0 % both feet (gaitmap
2.6 default: 100 % / 1 %); 2-1 100 % and 100 % / 0.2 % and 1.9 % (93.8 % for foot_r without the
pivot test); 10-1 50 % and 26.7 % / 0 % (subject 10's feet never rest: the quietest 0.05 s of
most stances still turn at 0.5-0.85 rad/s; at the 10 Hz instants the per-stride rule gives
every stance an update, ``tests/test_every_stance.py``). Walked legs of 1-1 from the estimate: pelvis 9.91 / 10.31 m, feet
9.61-10.14 m. The bounds below leave a margin of one stance or ~1 % of the flags.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.estimator.stance import detect_stance_samples, stance_agreement
from gnssmocap.io.datasets.voisard import read_voisard_trial

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
IPOL = REAL / "imu" / "ipol_gait_voisard2023"

pytestmark = pytest.mark.skipif(not IPOL.is_dir(), reason="real data folder ../shared/data/real absent")

#: trial -> (least share of stances with a flag, largest share of flags in a swing), per foot
BOUNDS = {"1-1": (1.0, 0.01), "2-1": (0.9, 0.03), "10-1": (0.2, 0.01)}


@pytest.fixture(scope="module")
def trials():
    return {t: read_voisard_trial(IPOL, t) for t in BOUNDS if (IPOL / f"{t}.json").is_file()}


@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_detector_against_annotated_gait_events(trials, name):
    if name not in trials:
        pytest.skip(f"trial {name} absent")
    tr = trials[name]
    lo_stance, hi_swing = BOUNDS[name]
    for foot in ("foot_l", "foot_r"):
        s = tr.session.imus[foot]
        a = stance_agreement(s.t_s, detect_stance_samples(s), tr.swings_s[foot], tr.trial_s)
        assert a.stances >= 14  # ~8 strides each way per foot
        assert a.share_stances_with_zupt >= lo_stance, (name, foot, a)
        assert a.share_flagged_in_swing <= hi_swing, (name, foot, a)


def test_events_map_through_the_import(trials):
    """Row indices become times through ``sample_of_row``; in 1-1 the packets lost over the
    radio come after the trial, so rows equal samples there (100 Hz)."""
    tr = trials["1-1"]
    assert tr.trial_s == pytest.approx((4.59, 24.64)) and tr.uturn_s == pytest.approx((13.16, 14.74))
    assert tr.swings_s["foot_l"][0] == pytest.approx([5.27, 5.74])
    assert tr.height_source == "json" and tr.session.subject.height_m == pytest.approx(1.75)


@pytest.mark.slow
def test_pelvis_feet_walked_distances_without_gnss(trials):
    tr = trials["1-1"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = api.estimate(tr.session, api.EstimatorConfig(sensor_set="pelvis_feet"))
    assert est.converged and est.gnss_k is None
    t = est.t_s
    k = lambda ts: int(np.argmin(np.abs(t - ts)))  # noqa: E731
    (a, d), (b, c) = tr.trial_s, tr.uturn_s
    for seg in ("pelvis", "foot_l", "foot_r"):
        p = est.segments[seg].p_L
        out = np.linalg.norm(p[k(b), :2] - p[k(a), :2])
        back = np.linalg.norm(p[k(d), :2] - p[k(c), :2])
        # 10 m each way; a leg starts/ends mid-stride and the U-turn is ~0.5 m wide: +-1 m
        assert 9.0 < out < 11.0 and 9.0 < back < 11.0, (seg, out, back)
    # the estimator applies a zero-velocity update in every annotated stance
    for foot in ("foot_l", "foot_r"):
        ag = stance_agreement(t, est.stance[foot], tr.swings_s[foot], tr.trial_s)
        assert ag.share_stances_with_zupt == 1.0 and ag.share_flagged_in_swing <= 0.02


@pytest.mark.slow
@pytest.mark.parametrize("name", ["1-1", "2-1"])
def test_feet_mean_legs_within_the_band(trials, name):
    """Read on the mean of the two feet (the gait phase at the U-turn boundaries cancels there
    to first order; docs/real-recordings.md, "How good is the 10-m reference?"), both legs of
    the two trials whose every stance gets an update are within 10 +- 0.3 m (measured: 1-1 9.73 /
    10.14, 2-1 9.93 / 9.74; gaitmap 9.85 / 10.22, 9.96 / 9.83); read at the turning point, each
    foot's are; and each foot ends near where it started (the protocol walks back to the start;
    measured 0.06-0.28 m, gaitmap 0.80-1.80 m)."""
    from gnssmocap.estimator.metrics import walk_legs

    tr = trials[name]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = api.estimate(tr.session, api.EstimatorConfig(sensor_set="pelvis_feet"))
    assert est.converged
    legs = {f: walk_legs(est.t_s, est.segments[f].p_L, tr.trial_s, tr.uturn_s) for f in ("foot_l", "foot_r")}
    for leg in ("out_m", "back_m"):
        mean = 0.5 * (legs["foot_l"][leg] + legs["foot_r"][leg])
        assert abs(mean - 10.0) <= 0.3, (name, leg, mean)
    for f in ("foot_l", "foot_r"):
        # read at the turning point instead of the U-turn's boundaries, every foot's legs are
        # within the band (measured 10.03-10.28 m)
        assert abs(legs[f]["to_turn_m"] - 10.0) <= 0.3 and abs(legs[f]["from_turn_m"] - 10.0) <= 0.3, (name, f, legs[f])
        assert legs[f]["start_to_end_m"] < 0.5, (name, f, legs[f])
        assert abs(legs[f]["start_to_end_v_m"]) < 0.05, (name, f, legs[f])  # a level floor
