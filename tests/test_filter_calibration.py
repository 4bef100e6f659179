"""Body calibration for the filter (``filter_calibrate_s``, ``estimator.filter_calibration``):
a calibrating smoother over the first seconds, its lengths and mounts the filter's constants."""

from __future__ import annotations

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.models.rotations import quat_conj, quat_mul, quat_normalize

T_CAL = 8.0


@pytest.fixture(scope="module")
def walk():
    """A realistic subject (own lengths, imperfect N-pose, no true mounts): 4 s still, 8 s walking."""
    return api.simulate(scenario="walking", seed=1, still_s=4.0, duration_s=12.0)


@pytest.fixture(scope="module")
def calibrated(walk):
    return api.estimate(walk, EstimatorConfig(solver="filter", filter_calibrate_s=T_CAL))


def test_config_validation(walk):
    with pytest.raises(InputError, match="filter_calibrate_s must be >= 0"):
        EstimatorConfig(solver="filter", filter_calibrate_s=-1.0)
    with pytest.raises(InputError, match="filter_calibrate_s must be >= 0"):
        EstimatorConfig().with_overrides(["filter_calibrate_s=nan"])
    with pytest.raises(InputError, match="not shorter than the recording"):
        api.estimate(walk, EstimatorConfig(solver="filter", filter_calibrate_s=12.0))
    with pytest.raises(InputError, match="fewer instants than the filter's window"):
        api.estimate(walk, EstimatorConfig(solver="filter", filter_calibrate_s=0.5))
    assert EstimatorConfig().filter_calibrate_s == 0.0  # off by default


def test_an_exported_solver_is_refused(walk):
    """An exported filter solver carries the filter's stages only, not the calibrating smoother's."""
    from gnssmocap.estimator.export import ExportedSolver

    with pytest.raises(InputError, match="exported filter solver does not carry"):
        api.estimate(walk, EstimatorConfig(solver="filter", filter_calibrate_s=T_CAL),
                     codegen=object.__new__(ExportedSolver))


def test_constants_are_the_calibrating_smoothers(walk, calibrated):
    """The filter's lengths and mounts are those of the calibrating smoother over [0, T], solved
    here on its own, and its output after T uses them."""
    from gnssmocap.estimator.estimate import preprocess_config, resolve_sensor_set, run_smoother
    from gnssmocap.estimator.filter_calibration import calibrating_config
    from gnssmocap.estimator.preprocess import preprocess
    from gnssmocap.estimator.windowed import slice_preprocessed
    from gnssmocap.models.body import BodyDimensions

    cfg = calibrating_config(EstimatorConfig(solver="filter", filter_calibrate_s=T_CAL))
    assert cfg.solver == "smoother" and cfg.calibrate.lengths == "on" and cfg.calibrate.mounts == "on"
    name, segs, chain = resolve_sensor_set(walk, cfg.sensor_set)
    pre = preprocess(walk, preprocess_config(cfg, segs))
    dims0 = BodyDimensions.from_height(walk.subject.height_m)
    k_T = int(round(T_CAL * cfg.rate_hz)) + 1
    pre_T = slice_preprocessed(pre, 0, k_T)
    smo = run_smoother(walk, pre_T, cfg, dims0, name, segs, chain)
    assert smo.converged and calibrated.converged
    fc = calibrated.stats.extra["filter_calibration"]
    assert fc["instants"] == k_T and fc["span_s"] == [0.0, pytest.approx(T_CAL)]
    assert fc["calibrated"] == ["lengths", "mounts"]
    for k in ("thigh_m", "shank_m", "hip_separation_m"):
        assert getattr(calibrated.dims, k) == pytest.approx(getattr(smo.dims, k), abs=1e-9)
        # and the calibration moved them off the stature's prior
        assert abs(getattr(calibrated.dims, k) - getattr(dims0, k)) > 1e-4
    moved = 0
    for s, m in pre_T.mounts.items():  # the smoother's calibrated mounts (calibration.apply)
        if s in calibrated.stats.extra["calibration"]["mounts"]:
            np.testing.assert_allclose(calibrated.stats.extra["calibration"]["mounts"][s]["q_BS"], m.q_BS, atol=1e-9)
        seg = segs[s]
        # after T the segment output is the filter's sensor orientation with the calibrated mount
        k = len(calibrated.t_s) - 1
        q_LS = quat_normalize(calibrated.sensors[s].q_L[k])
        q_LB = quat_mul(q_LS, quat_conj(m.q_BS))
        q_out = calibrated.segments[seg].q_L[k]
        assert min(np.abs(q_LB - q_out).max(), np.abs(q_LB + q_out).max()) < 1e-9, s
        d = quat_mul(quat_conj(m.q_BS), pre.mounts[s].q_BS)
        moved += np.degrees(2 * np.arccos(min(1.0, abs(d[0])))) > 0.05
    assert moved >= 3  # the mounts were changed, not the N-pose's passed through
    # before T the output is that smoother's (the latency of the calibration)
    pelvis = next(s for s, seg in segs.items() if seg == "pelvis")
    np.testing.assert_allclose(calibrated.sensors[pelvis].p_L[:k_T], smo.sensors[pelvis].p_L, atol=2e-3)
    assert np.all(np.isnan(calibrated.covariance["pelvis_heading_var_rad2"][:k_T]))
    assert np.all(np.isfinite(calibrated.covariance["pelvis_heading_var_rad2"][k_T:]))


def test_result_file_carries_the_calibration(calibrated, tmp_path):
    import h5py

    api.save_result(calibrated, tmp_path / "r.h5")
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert f["body"].attrs["thigh_m"] == pytest.approx(calibrated.dims.thigh_m)
        assert "posterior_sigma" in f["body"] and len(f["calibration/mounts"]) >= 3
        assert "filter_calibration" in f["solver"].attrs["extra_json"]


@pytest.mark.slow
def test_walking_dynamics_cost_per_window_drops(walk, calibrated, monkeypatch):
    """The misfit of the subject model: with the calibrated constants the filter's windows after T
    fit the IMU's walking dynamics better than with the prior's lengths and mounts."""
    from gnssmocap.estimator import solve as SV

    run0 = SV.run

    def dyn_cost(cfg):
        costs = []

        def run(solver, nlp, x0, p, **kw):
            kw["cost_terms"] = True
            out = run0(solver, nlp, x0, p, **kw)
            costs.append(out[3].cost_by_term.get("dynamics", np.nan))
            return out

        monkeypatch.setattr(SV, "run", run)
        est = api.estimate(walk, cfg)
        monkeypatch.setattr(SV, "run", run0)
        return est, np.asarray(costs)

    off, c_off = dyn_cost(EstimatorConfig(solver="filter"))
    on, c_on = dyn_cost(EstimatorConfig(solver="filter", filter_calibrate_s=T_CAL))
    n_after = len(walk_steps := off.t_s[off.t_s > T_CAL + 1e-9])
    assert n_after > 20 and walk_steps[-1] > T_CAL
    # the filter's solves are the last len(t > T) calls of each run
    m_off, m_on = np.median(c_off[-n_after:]), np.median(c_on[-n_after:])
    assert m_on < 0.5 * m_off, (m_on, m_off)
