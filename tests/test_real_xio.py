"""x-io foot-mounted walk (short_walk.csv, NGIMU, ~400 Hz, closed loop): single-foot tracker drift.

The foot ends where it started, so |p_end - p_start| of the smoothed foot is the drift.
Measured (``benchmarks/real.py``) before the foot terms: 0.261 m 3D, 0.138 m horizontal with the
importer's clock (x-io: 0.082 m, gaitmap RtsKalman: 0.044 m); every row as a sample at the raw
397.4 Hz rows-per-span rate: 0.407 m; today's default 0.033 m 3D, 0.033 m horizontal (0.047 / 0.047 m
with the foot's bias about up over its whole still run, the gyro's settling kept). Bounds: 0.35 m 3D / 0.25 m horizontal (~1.5 % / 1 % of the
23.5 m path, a third above what we measure), and the clock comparison by a clear margin.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.io.imu_import import import_imu
from gnssmocap.io.imu_presets import STANDARD_GRAVITY_MPS2
from gnssmocap.io.table import read_table
from gnssmocap.io.session import ImuStream, Session, Subject

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
WALK = REAL / "imu" / "xio_gait_tracking" / "short_walk.csv"

pytestmark = pytest.mark.skipif(not WALK.is_file(), reason="real data folder ../shared/data/real absent")


def _drift(stream: ImuStream, overrides=()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = api.estimate(Session(imus={"foot_r": stream}, subject=Subject(height_m=1.80)),
                           api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(list(overrides)))
    p = est.sensors["foot_r"].p_L
    return est, np.linalg.norm(p[-1] - p[0]), np.linalg.norm(p[-1, :2] - p[0, :2])


@pytest.fixture(scope="module")
def imported():
    return import_imu(WALK, "foot_r")


def test_importer_clock_is_the_stamps_own(imported):
    """Duplicates dropped, gaps filled, the fitted rate between the raw row rate and 400 Hz."""
    c = imported.report.clock
    assert c.duplicate_rows > 150 and c.samples_interpolated > 150
    assert c.rate_rows_hz < c.rate_hz < 400.0
    assert c.rate_hz == pytest.approx(398.31, abs=0.05)


def test_single_foot_drift_without_gnss(imported):
    est, d3, dh = _drift(imported.stream)
    assert est.converged and est.sensor_set == "single_foot_r"
    assert not any("GNSS:" in line for line in est.log)  # no GNSS in the session: terms off
    assert d3 < 0.35 and dh < 0.25, (d3, dh)
    p = est.sensors["foot_r"].p_L
    path = np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))
    assert 20.0 < path < 27.0  # x-io: "a ~25 m walk"
    # the foot rests at the start (15 s) and the end: zero-velocity there, and in most strides
    assert est.stance["foot_r"][: int(10 / 0.1)].all() and est.stance["foot_r"][-20:].all()


def test_rows_as_samples_at_the_raw_rate_drifts_more(imported):
    """A reader that takes every row as a sample (duplicates kept, gaps closed) at the raw
    rows-per-span rate misplaces samples by up to a few periods: measured 0.407 m vs 0.261 m."""
    tab = read_table(WALK)
    gi = [tab.names.index(f"Gyroscope {a} (deg/s)") for a in "XYZ"]
    ai = [tab.names.index(f"Accelerometer {a} (g)") for a in "XYZ"]
    rate = imported.report.clock.rate_rows_hz
    naive = ImuStream("foot_r", "foot_r", np.arange(len(tab.data)) / rate,
                      tab.data[:, ai] * STANDARD_GRAVITY_MPS2, np.deg2rad(tab.data[:, gi]))
    _, d3_imp, _ = _drift(imported.stream)
    _, d3_naive, _ = _drift(naive)
    assert d3_naive > 1.3 * d3_imp, (d3_naive, d3_imp)


def test_the_weight_shift_before_the_first_step_is_stance(imported):
    """14.07-15.52 s the foot shifts its weight (4-25 deg/s, f_W wobbling by D ~0.4-0.5 m/s^2):
    SHOE's stance, peeled by the gravity-consistency test, put back by the swing after it."""
    from gnssmocap.estimator.stance import StanceConfig, detect_stance_samples

    s = imported.stream
    t = s.t_s - s.t_s[0]
    shift = (t > 14.2) & (t < 15.4)
    assert detect_stance_samples(s)[shift].all()
    assert not detect_stance_samples(s, StanceConfig(swing_restores_peeled=False))[shift].any()


@pytest.mark.slow
def test_foot_bias_about_up_from_the_still_run_closes_the_loop(imported):
    """The foot's bias about up from its whole still run and the restored weight shift: 0.046 m
    3-D / 0.045 m horizontal against 0.114 / 0.113 m with both off (docs/foot-terms.md)."""
    _, d3, dh = _drift(imported.stream)
    _, d3_old, dh_old = _drift(imported.stream, ["foot_bias_up_from_run=false", "stance.swing_restores_peeled=false"])
    assert dh < 0.07 and d3 < 0.07, (d3, dh)
    assert dh_old > 1.5 * dh, (dh_old, dh)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["short_walk", "long_walk"])
def test_forefoot_pivot_at_the_ball_removes_most_of_the_height_gain(name):
    """Without the stance-height prior (no level-floor assumption) the foot's height gain comes
    from the push-off: a rolling law that pivots the foot about its toe tip while the heel rises
    puts the pivot too far ahead of the sensor and predicts it rising too fast at the last stance
    instant, which starts every swing too fast upwards. About the ball of the foot (the default):
    short +0.084 m, long +0.167 m; about the toe tip +0.158 / +0.463 m (docs/foot-terms.md)."""
    walk = WALK.with_name(f"{name}.csv")
    stream = import_imu(walk, "foot_r").stream
    off = ['terms.stance_height="off"']
    est, d3, _ = _drift(stream, off)
    est_toe, d3_toe, _ = _drift(stream, off + ['terms.forefoot_pivot="toe"'])
    v = est.sensors["foot_r"].p_L[-1, 2] - est.sensors["foot_r"].p_L[0, 2]
    v_toe = est_toe.sensors["foot_r"].p_L[-1, 2] - est_toe.sensors["foot_r"].p_L[0, 2]
    assert est.converged and est_toe.converged
    bound = {"short_walk": 0.11, "long_walk": 0.22}[name]  # measured 0.084 / 0.167 m
    assert abs(v) < bound and d3 < bound + 0.02, (v, d3)
    assert v_toe > 1.5 * abs(v), (v_toe, v)  # measured 1.9x (short) and 2.8x (long)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["short_walk", "long_walk"])
def test_the_gyro_settling_left_out_of_the_foot_bias_about_up_closes_both_loops_better(name):
    """The foot's bias about up from its still run without the run's first 2 s (the gyro settling
    after the recording starts: short_walk's 1-s means -0.21, -0.11, -0.09 ... -0.02 deg/s): the
    horizontal loop error falls on both walks, 0.047 -> 0.033 m (short) and 0.071 -> 0.064 m
    (long); the short walk's error is a heading drift (docs/foot-terms.md, "Horizontal on the
    x-io walks"), and the decomposition says most of it is left in the heading either way."""
    from gnssmocap.estimator.metrics import loop_closure_fits

    stream = import_imu(WALK.with_name(f"{name}.csv"), "foot_r").stream
    est, _, dh = _drift(stream)
    est_old, _, dh_old = _drift(stream, ["foot_bias_up_settle_s=0"])
    assert est.converged and est_old.converged
    assert dh < dh_old - 0.004, (dh, dh_old)  # measured 0.014 (short) / 0.007 m (long) better
    bound = {"short_walk": 0.045, "long_walk": 0.09}[name]  # measured 0.033 / 0.064 m
    assert dh < bound, dh
    if name == "short_walk":
        p = est_old.sensors["foot_r"].p_L
        # the heading model explains the old error to ~1 cm (measured: 0.011 of 0.047 m left);
        # the heading input is not used by the heading-drift fit
        f = loop_closure_fits(est_old.t_s, p, np.zeros(len(p)), est_old.t_s[[0, -1]])
        assert f["heading_left_m"] < 0.4 * f["C_m"], f
        assert f["heading_rate_dps"] > 0.02, f  # measured +0.037 deg/s: our bias about up too low


@pytest.mark.parametrize("name", ["short_walk", "long_walk"])
def test_the_settle_test_finds_the_x_io_gyro_settling(name):
    """The settle rule's test (``foot_bias_up_settle_rule = "test"``, the default) leaves the
    still run's first 2 s out on both walks: their first 1-s mean about up differs from the
    rest's by 3.8 (short) / 4.8 (long) of the rest's spread (measured), so the loops keep the
    settled bias (short_walk -0.052, long_walk -0.004 deg/s about up) and their figures."""
    import re

    from gnssmocap.estimator.preprocess import SETTLE_Z, PreprocessConfig, preprocess

    stream = import_imu(WALK.with_name(f"{name}.csv"), "foot_r").stream
    s = Session(imus={"foot_r": stream}, subject=Subject(height_m=1.80))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        test, always = preprocess(s, PreprocessConfig()), preprocess(s, PreprocessConfig(bias_up_settle_rule="always"))
    line = next(x for x in test.log if "gyro bias foot_r: about up" in x)
    m = re.search(r"left out \(they differ from the rest by ([0-9.]+) sigma\)", line)
    assert m and float(m.group(1)) > SETTLE_Z + 0.5, line
    np.testing.assert_array_equal(test.increments["foot_r"].bw_lin, always.increments["foot_r"].bw_lin)
