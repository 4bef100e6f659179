"""Body calibration for the filter: a calibrating smoother over the first seconds, then the filter.

``filter_calibrate_s = T`` (s; 0 = off, the default; docs/filter.md, "Calibration in the
filter"). The filter buffers the first T seconds of the recording, instants [0, K_T) with
t_{K_T - 1} <= T, and at T:

1. solves the calibrating smoother over them (``estimate.run_smoother`` on the slice of the
   preprocessing, ``calibrate.lengths`` and ``calibrate.mounts`` as configured, both on when
   neither is): the segment lengths and sensor-to-segment mounts it estimates are the
   filter's constants from then on (``calibration.apply``);
2. solves the same span once more with those constants and no calibration unknowns, warm
   started from step 1 (at the joint optimum the trajectory is already optimal for the
   constants, so this pass only re-converges; it gives a problem whose factors the filter's
   elimination can carry: constant unknowns other than the accelerometer biases cannot);
3. starts the filter's recursion at K_T from that solution: the window [K_T - 1 - L, K_T - 1]
   as the warm start, the arrival prior on x_{K_T - L} and the covariance recursion's prior on
   x_{K_T - 1} from eliminating the instants before them at that solution, one after another,
   with the filter's own code (``elimination.StepLinearization``). For a linear-Gaussian
   problem this is exactly the filter's arrival cost; here it is linearised at the smoothed
   estimate rather than at the filter's running one, so the filter does not have to come through
   the start of walking on its own (the alternative, re-running the filter over [0, T] with the
   calibrated constants, carries the filter's own transients at the start of walking into T).

Output: instants before K_T are the smoother's of step 2 (the causal output begins at T: an
instant t < T is reported with up to T - t of look-ahead, the latency of the calibration);
from K_T on, the filter's, which use data up to their own instant only. Their pelvis
covariance is NaN before K_T (the filter's recursion starts there). The result's
``stats.extra["filter_calibration"]`` reports the span, what was calibrated, the smoothers'
status and iterations and the time the calibration took at T; ``stats.extra["calibration"]``
the lengths and mounts with their prior and posterior sigmas, as a calibrated smoother's
(written to the result's ``/body`` and ``/calibration/mounts``).
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from gnssmocap.errors import InputError


@dataclass
class FilterStart:
    """Where the filter's recursion starts (``filter.run_filter``'s ``start``).

    k: the first instant the filter estimates; states: {sensor: {"p", "v", "q", "bw": (k, ...)}}
    reported for the instants before it; ba: {sensor: (3,)}; window: the solution over
    [window_start, k - 1] = [k - 1 - L, k - 1] as ``Layout.unpack`` states (the filter's warm
    start); arrival: the prior
    ``(z_bar, g, H)`` on (x_{k - L}, ba); run_prior: the covariance recursion's prior on
    (x_{k - 1}, ba); rejected: {instant: chi2} GNSS epochs left out before k."""

    k: int
    states: dict
    ba: dict
    window: dict
    window_start: int
    arrival: tuple
    run_prior: tuple | None
    rejected: dict


def calibration_instants(cfg, n_inst: int, T_s: float, window: int, source: str | None = None) -> int:
    """K_T: the number of instants the calibrating smoother covers (t <= filter_calibrate_s).

    Raises an InputError (one line) when the span is not shorter than the recording (no
    causal output would remain) or holds no more than the filter's window."""
    T = float(cfg.filter_calibrate_s)
    k_T = int(np.floor(T / T_s + 1e-9)) + 1
    dur = (n_inst - 1) * T_s
    if k_T >= n_inst:
        raise InputError(f"filter_calibrate_s = {T:g} s is not shorter than the recording ({dur:.1f} s): no causal "
                         "output would remain; lower it, or use the smoother with calibrate.lengths/mounts = on",
                         file=source)
    if k_T < window + 3:
        raise InputError(f"filter_calibrate_s = {T:g} s spans fewer instants than the filter's window ({window}) "
                         f"needs to start from it: at least {(window + 2) * T_s:g} s",
                         file=source)
    return k_T


def calibrating_config(cfg):
    """The smoother's configuration of step 1 (module docstring)."""
    from gnssmocap.estimator.config import Calibrate

    cal = cfg.calibrate if cfg.calibrate.any else Calibrate(lengths="on", mounts="on")
    return dataclasses.replace(cfg, solver="smoother", calibrate=cal,
                               smoother_windows=dataclasses.replace(cfg.smoother_windows, above_s=0.0))


def run_calibrated_filter(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None,
                          codegen=None):
    """The filter with ``filter_calibrate_s`` (module docstring); the same Estimate as
    ``filter.run_filter``."""
    from gnssmocap.estimator.elimination import StepLinearization
    from gnssmocap.estimator.estimate import run_smoother
    from gnssmocap.estimator.filter import run_filter
    from gnssmocap.estimator.windowed import slice_preprocessed

    t_start = time.perf_counter() if t_start is None else t_start
    K1 = len(pre.t_s)
    Lw = min(cfg.window, K1 - 1)
    k_T = calibration_instants(cfg, K1, pre.T_s, Lw, session.source_path)
    t_cal = time.perf_counter()
    # 1. the calibrating smoother over [0, K_T)
    cfg_cal = calibrating_config(cfg)
    pre_1 = slice_preprocessed(pre, 0, k_T)
    keep1: dict = {}
    est1 = run_smoother(session, pre_1, cfg_cal, dims, set_name, sensor_segments, chain, progress=progress,
                        codegen=codegen, keep=keep1)
    report = est1.stats.extra.get("calibration", {})
    dims_c, mounts_c = est1.dims, pre_1.mounts  # calibration.apply replaced them
    # 2. the same span with those constants, no calibration unknowns (the filter's factors)
    cfg_fix = dataclasses.replace(cfg_cal, calibrate=dataclasses.replace(cfg_cal.calibrate, lengths="off", mounts="off"))
    pre_2 = slice_preprocessed(pre, 0, k_T)
    pre_2.mounts = dict(mounts_c)
    ant = next((sn for sn, seg in sensor_segments.items() if session.gnss is not None
                and seg == session.gnss.antenna_segment), None)
    # the lever arm stays at the prior mount, as in the calibrating smoother (estimate.antenna_lever_arm)
    pre_2.antenna_mount = pre.mounts[ant] if ant in pre.mounts else None
    lay1, x1 = keep1["problem"].layout, keep1["x"]

    def warm(layout, x0):
        return layout.pack(lay1.unpack(x1))  # calibration extras dropped; the GNSS error states kept

    keep2: dict = {}
    est2 = run_smoother(session, pre_2, cfg_fix, dims_c, set_name, sensor_segments, chain, progress=progress,
                        codegen=codegen, warm_start=warm, keep=keep2)
    prob2, x2, p2 = keep2["problem"], keep2["x"], keep2["p"]
    # 3. the filter's priors at K_T from that solution
    s0 = k_T - Lw  # the first window's first instant
    # (one solution for the whole chain: every instant is linearised at its only estimate, so the
    # first-estimate Jacobians are these; the observability constraint applies as configured)
    lin = StepLinearization(prob2, x2, p2, range(k_T - 1), first_window=True,
                            heading_transport=cfg.filter_heading_transport,
                            observability_constraint=cfg.filter_observability_constraint)
    prior = lin.own_prior()
    arrival = None
    for j in range(k_T - 1):
        prior = lin.eliminate(j, prior)
        if j == s0 - 1:
            arrival = prior
    run_prior = prior if cfg.filter_covariance else None
    st2 = prob2.layout.unpack(x2)
    sensors = tuple(prob2.layout.sensors)
    states = {sn: {f: st2[sn][f] for f in ("p", "v", "q", "bw")} for sn in sensors}
    ba = {sn: st2[sn]["ba"] for sn in sensors}
    a, b = s0 - 1, k_T  # the window before the first filter step: [K_T - 1 - L, K_T - 1]
    win = {sn: {**{f: st2[sn][f][a:b] for f in ("p", "v", "q", "bw")}, "ba": st2[sn]["ba"]} for sn in sensors}
    if "extras" in st2:
        win["extras"] = {n_: v[a:b] for n_, v in st2["extras"].items()
                         if v.ndim == 2 and v.shape[0] == prob2.layout.n_inst}
    rej = {int(k): float(c) for k, c in zip(np.asarray(est2.gnss_rejected_k if est2.gnss_rejected_k is not None else []),
                                            np.asarray(est2.gnss_rejected_chi2 if est2.gnss_rejected_chi2 is not None else []))}
    start = FilterStart(k=k_T, states=states, ba=ba, window=win, window_start=a, arrival=arrival,
                        run_prior=run_prior, rejected=rej)
    catch_up = time.perf_counter() - t_cal
    # the filter from K_T on, with the calibrated constants
    pre_f = copy.copy(pre)
    pre_f.mounts = dict(mounts_c)
    pre_f.antenna_mount = pre_2.antenna_mount
    pre_f.log = list(pre.log) + [f"calibration (smoother over [0, {pre.t_s[k_T - 1]:.1f}] s): {m}" for m in pre_1.log]
    what = [k for k in ("lengths", "mounts") if getattr(cfg_cal.calibrate, k) == "on"]
    pre_f.log.append(f"filter: {' and '.join(what)} calibrated by the smoother over [0, {pre.t_s[k_T - 1]:.1f}] s; "
                     f"the output before it is that smoother's, the filter's from {pre.t_s[k_T]:.1f} s on "
                     f"(filter_calibrate_s; {lin.dropped} stance-height pair(s) not carried into the filter)")
    est = run_filter(session, pre_f, cfg, dims_c, set_name, sensor_segments, chain, progress=progress, t_start=t_start,
                     codegen=codegen, start=start)
    ok = est1.converged and est2.converged
    if report:  # written like the smoother's (/body posterior sigmas, /calibration/mounts)
        est.stats.extra["calibration"] = report
    est.stats.extra["filter_calibration"] = {
        "span_s": [float(pre.t_s[0]), float(pre.t_s[k_T - 1])],
        "instants": int(k_T),
        "calibrated": what,
        "smoother_status": [est1.stats.status, est2.stats.status],
        "smoother_iterations": [int(est1.stats.iterations), int(est2.stats.iterations)],
        "catch_up_s": float(catch_up),
        "stance_height_pairs_dropped": int(lin.dropped),
    }
    if not ok:
        est.stats.converged = False
        est.stats.status = f"{est.stats.status}; calibration smoother: {est1.stats.status} / {est2.stats.status}"
    return est
