"""Body calibration for the windowed smoother: the first window calibrates, every window uses it.

With ``calibrate.lengths`` / ``calibrate.mounts`` on and a recording long enough for windows
(``smoother_windows.above_s``), the estimate

1. solves the calibrating smoother over the first window's instants, [0, K_1) with K_1 =
   ``smoother_windows.length_s`` / T (``estimate.run_smoother`` on that slice of the
   preprocessing, the calibration as configured): the segment lengths and sensor-to-segment
   mounts it estimates are the body's constants from then on (``calibration.apply``);
2. solves the whole recording in windows (``windowed.run_windowed``) with those constants and no
   calibration unknowns, the windows' seam priors and sweeps as without calibration.

Why: the joints' c_bio is a hard constraint on the geometry the estimator assumes (segment
lengths from the stature, mounts from the N-pose); a subject whose own geometry differs by 1-3 cm
violates it at the truth, and the trajectories must absorb that gap's second derivative, which
grows with the segments' angular accelerations: in running 3-4x what it is in walking, the
accelerometer biases absorbing the rest (docs/solver.md, "The running windows: the joints'
geometry"). The body does not change over a recording, so one window of walking determines it
(docs/calibration.md: lengths to 0.2 mm, knee flexion 0.01 deg over an 80 s walk).

The lever arm stays at the prior mount, as in the calibrating smoother
(``estimate.antenna_lever_arm``). The result reports the calibration like a calibrated
smoother's (``stats.extra["calibration"]``: /body and /calibration/mounts) and the span and the
calibrating solve's status in ``stats.extra["windowed_calibration"]``; a calibrating solve that
did not converge makes the estimate not converged.
"""

from __future__ import annotations

import copy
import dataclasses
import time


def run_calibrated_windows(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None,
                           codegen=None):
    """The windowed smoother with the body calibrated over the first window (module docstring);
    the same Estimate as ``windowed.run_windowed``."""
    from gnssmocap.estimator.estimate import run_smoother
    from gnssmocap.estimator.windowed import run_windowed, slice_preprocessed

    t_start = time.perf_counter() if t_start is None else t_start
    t_cal = time.perf_counter()
    K1 = len(pre.t_s)
    k_T = min(max(int(round(cfg.smoother_windows.length_s / pre.T_s)), 3), K1)
    # 1. the calibrating smoother over the first window
    cfg_cal = dataclasses.replace(cfg, smoother_windows=dataclasses.replace(cfg.smoother_windows, above_s=0.0))
    n_log = len(pre.log)
    pre_1 = slice_preprocessed(pre, 0, k_T)
    pre_1.log = list(pre.log)
    est1 = run_smoother(session, pre_1, cfg_cal, dims, set_name, sensor_segments, chain, progress=progress,
                        codegen=codegen)
    report = est1.stats.extra.get("calibration", {})
    dims_c, mounts_c = est1.dims, pre_1.mounts  # calibration.apply replaced them
    # 2. the windows with those constants
    cfg_w = dataclasses.replace(cfg, calibrate=dataclasses.replace(cfg.calibrate, lengths="off", mounts="off"))
    pre_w = copy.copy(pre)
    pre_w.mounts = dict(mounts_c)
    ant = next((sn for sn, seg in sensor_segments.items() if session.gnss is not None
                and seg == session.gnss.antenna_segment), None)
    pre_w.antenna_mount = pre.mounts[ant] if ant in pre.mounts else None
    what = [k for k in ("lengths", "mounts") if getattr(cfg.calibrate, k) == "on"]
    span = (float(pre.t_s[0]), float(pre.t_s[k_T - 1]))
    pre_w.log = list(pre.log) + [f"calibration (smoother over [{span[0]:.1f}, {span[1]:.1f}] s): {m}"
                                 for m in pre_1.log[n_log:]]
    pre_w.log.append(f"windowed smoother: {' and '.join(what)} calibrated over the first window "
                     f"[{span[0]:.1f}, {span[1]:.1f}] s ({est1.stats.iterations} iterations), "
                     "constants in every window")
    cal_s = time.perf_counter() - t_cal
    est = run_windowed(session, pre_w, cfg_w, dims_c, set_name, sensor_segments, chain, progress=progress,
                       t_start=t_start, codegen=codegen)
    est.config = cfg  # what was asked: the calibration is this estimate's
    if report:
        est.stats.extra["calibration"] = report
    est.stats.extra["windowed_calibration"] = {
        "span_s": list(span), "instants": int(k_T), "calibrated": what, "status": est1.stats.status,
        "iterations": int(est1.stats.iterations), "wall_s": float(cal_s)}
    est.stats.iterations = int(est.stats.iterations) + int(est1.stats.iterations)
    if not est1.converged:
        est.stats.converged = False
        est.stats.status = f"{est.stats.status}; calibrating smoother: {est1.stats.status}"
    return est
