"""Running against the model at the truth: every term fits the simulator's running when the
joints' geometry is the subject's own; what misfits is the geometry the estimator assumes (the
stature's segment lengths, the N-pose mounts), which c_bio as a hard constraint forces onto the
trajectories. And the windowed smoother that calibrates that geometry over its first window
(``estimator.windowed_calibration``), where before it refused calibration."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.estimator.config import Calibrate, EstimatorConfig, SmootherWindows
from gnssmocap.sim import SimConfig, simulate

#: the diagnosis' helpers (the problem at the truth, residuals per instant, the joints' misfit)
_spec = importlib.util.spec_from_file_location(
    "running_geometry", Path(__file__).resolve().parents[1] / "benchmarks" / "running_geometry.py")
rg = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rg)

#: 40 s with 4 s still: ~26 s of walking, then ~5 s of the simulator's steady running
RUN_WALK = {"scenario": "walking", "seed": 4, "still_s": 4.0, "duration_s": 40.0}


@pytest.fixture(scope="module")
def sessions():
    return {"ideal": simulate(SimConfig(ideal_subject=True, **RUN_WALK)), "realistic": simulate(SimConfig(**RUN_WALK))}


def _at_truth(session):
    cfg = EstimatorConfig()
    prob, x, p, pre, idx = rg.truth_problem(session, cfg)
    return prob, pre, idx, rg.residuals_by_instant(prob, x, p), rg.phase_masks(session, pre.t_s)


def test_every_term_fits_running_at_the_truth_of_the_subjects_own_geometry(sessions):
    """Noisy data, the estimator's own subject (its geometry exact): every term's whitened
    residual at the truth is O(1) or less in running as in walking (the dynamics' at 10 Hz of the
    240 Hz samples, the zero velocity at the detector's running flags, the stance tilt and heights)
    and c_bio holds; the detector flags no instant at which the true foot moves."""
    s = sessions["ideal"]
    prob, pre, idx, res, masks = _at_truth(s)
    assert masks["run"].sum() >= 30  # >= 3 s of steady running
    for name, (st, k, val) in res.items():
        for phase, mk in masks.items():
            v = val[mk[k]]
            if not len(v):
                continue
            if st.kind == "constraint":
                assert np.abs(v).max() < 1e-8, (name, phase, np.abs(v).max())
            elif name.startswith("gnss"):  # the receiver's own (correlated) errors: ~1
                assert np.mean(v * v) < 3.0, (name, phase, np.mean(v * v))
            else:
                assert np.mean(v * v) < 0.5 and np.abs(v).max() < 4.0, (name, phase, np.mean(v * v), np.abs(v).max())
    # the running flags: only at instants where the true foot stands still
    tr = s.truth
    for foot, flags in pre.stance.items():
        seg = s.imus[foot].segment
        on = flags & masks["run"]
        assert on.sum() >= 4, foot
        speed = np.linalg.norm(tr.segments[seg].v_L[idx[on]], axis=1)
        assert speed.max() < 1e-6, (foot, speed.max())


def test_the_assumed_geometry_is_what_misfits_and_it_grows_in_running(sessions):
    """The realistic subject (own segment lengths, sensor offsets, an imperfect N-pose): at its
    truth c_bio with the stature's lengths and the N-pose mounts is violated by 1-5 cm, and the
    velocity-increment misfit that the gap's change forces on the dynamics (whitened) is many
    sigma, larger in running than in walking; the subject's own geometry (the ideal subject,
    same seed) leaves none."""
    prob, pre, idx, res, masks = _at_truth(sessions["realistic"])
    st, k, val = res["joints"]
    assert st.kind == "constraint"  # c_bio hard: the default
    mis = rg.joint_misfit(prob, pre, res, masks, EstimatorConfig())
    gaps = [r[ph]["gap_rms_mm"] for r in mis.values() for ph in ("walk", "run")]
    assert 5.0 < np.median(gaps) < 60.0, gaps
    legs = [j for j in mis if not j.startswith("hip")]
    walk = np.median([mis[j]["walk"]["dv_ms"] for j in legs])
    run = np.median([mis[j]["run"]["dv_ms"] for j in legs])
    assert walk > 3.0 and run > 1.5 * walk, (walk, run)
    prob_i, pre_i, _, res_i, masks_i = _at_truth(sessions["ideal"])
    mis_i = rg.joint_misfit(prob_i, pre_i, res_i, masks_i, EstimatorConfig())
    assert max(r[ph]["dv_ms"] for r in mis_i.values() for ph in ("walk", "run")) < 1e-6


@pytest.mark.slow
def test_windows_calibrate_the_body_over_the_first_window(tmp_path):
    """With calibrate.* on, a recording solved in windows is calibrated over its first window
    (before: refused): the realistic subject's thigh and shank come out within 2 mm of the truth
    (the prior from the stature is centimetres off) and the knee flexion within 0.1 deg (0.5-2 deg
    without), the result reports it like a calibrated smoother's."""
    s = simulate(SimConfig(scenario="walking", seed=3, still_s=4.0, duration_s=20.0))
    W = SmootherWindows(above_s=1.0, length_s=10.0, overlap_s=3.0)
    off = api.estimate(s, EstimatorConfig(smoother_windows=W))
    on = api.estimate(s, EstimatorConfig(smoother_windows=W, calibrate=Calibrate(lengths="on", mounts="on")))
    assert on.converged and off.converged
    assert len(on.stats.extra["windows"]) >= 2
    wc = on.stats.extra["windowed_calibration"]
    assert wc["calibrated"] == ["lengths", "mounts"] and wc["span_s"][1] == pytest.approx(9.9, abs=0.11)
    assert set(on.stats.extra["calibration"]["lengths"]) >= {"thigh", "shank"}
    assert any("calibrated over the first window" in line for line in on.log)
    assert on.config.calibrate.any  # the result records the calibration asked for
    body = s.truth.body
    for k in ("thigh_m", "shank_m"):
        assert abs(getattr(on.dims, k) - body[k]) < 2e-3, (k, getattr(on.dims, k), body[k])
    assert max(abs(getattr(off.dims, k) - body[k]) for k in ("thigh_m", "shank_m")) > 5e-3
    knee = {}
    for tag, est in (("off", off), ("on", on)):
        api.save_result(est, tmp_path / f"{tag}.h5")
        knee[tag] = api.evaluate(tmp_path / f"{tag}.h5", truth=s)["knee_flex_rmse_deg"]
    assert knee["on"] < 0.1 and knee["off"] > 0.3, knee
