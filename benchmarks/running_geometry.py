"""Why the running windows misfit: the joints' geometry the estimator assumes, term by term at the truth.

    python benchmarks/running_geometry.py [--out benchmarks/out] [--seed 1] [--duration 240]
                                          [--variants constraint,penalty,calibrated,ideal] [--truth-only]
                                          [--set KEY=VALUE ...]

A walking session (``gnssmocap simulate --scenario walking``: walking, then the simulator's steady
running over its last ~15 %; 240 s gives ~37 s of running) is written to a temporary file and:

1. every term's whitened residuals are evaluated **at the simulated truth** with the given
   configuration (the detector's stance, the default priors), mean square per component and
   largest over the walking and the running instants; the joints' c_bio at the truth (m: what a
   hard constraint would have to remove) and the velocity-increment misfit its change forces on
   the dynamics, ``|c(k+1) - 2 c(k) + c(k-1)| / T / sigma_v`` (whitened), walking against running;
   the detector's flags against the true contacts (missed running stances, false flags);
2. unless ``--truth-only``, the session is estimated with each variant, one after the other in
   the same process: ``constraint`` (``terms.joints=constraint``, the hard c_bio), ``penalty``
   (``terms.joints=penalty``, sigma ``sigmas.joint_m``), ``calibrated`` (``calibrate.lengths`` and
   ``calibrate.mounts`` on; in windows over the first window) and ``ideal`` (the same seed simulated
   with the estimator's own subject, ``ideal_subject``: the geometry exact; hard c_bio):
   iterations (passes), process CPU seconds, pelvis RMSE horizontal / vertical overall and over
   the walking and running parts, knee flexion and heading RMSE, the dynamics' cost and the
   accelerometer-bias estimates against the truth; for a recording solved in windows (longer
   than ``smoother_windows.above_s``, e.g. ``--duration 720``) the iterations of each window's
   final solve. ``--set`` overrides are added to every variant (e.g.
   ``--set smoother_windows.sweeps=1``, one forward sweep).

Writes ``running_geometry.json`` / ``running_geometry.md``. Iterations are exact; CPU seconds are
one run each on whatever load the machine has. Nothing is asserted here
(tests/test_running_geometry.py holds the checks).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.estimator.estimate import antenna_lever_arm, initial_priors, preprocess_config, resolve_sensor_set
from gnssmocap.estimator.metrics import pelvis_error_series
from gnssmocap.estimator.preprocess import preprocess
from gnssmocap.estimator.problem import Problem, make_spec, stance_height_pairs
from gnssmocap.models.body import BodyDimensions
from gnssmocap.sim import SimConfig, simulate

VARIANTS = {"constraint": ["terms.joints=constraint"], "penalty": ["terms.joints=penalty"],
            "calibrated": ["calibrate.lengths=on", "calibrate.mounts=on"], "ideal": ["terms.joints=constraint"]}


def truth_problem(session, cfg: EstimatorConfig):
    """(problem, x at the truth, parameters, preprocessed, truth sample index per instant): the
    problem ``estimate`` builds for ``session`` (detector stance, default priors), the decision
    vector packed from the simulated truth."""
    _, seg, chain = resolve_sensor_set(session, cfg.sensor_set)
    pre = preprocess(session, preprocess_config(cfg, seg))
    tr = session.truth
    idx = np.searchsorted(tr.t_s, pre.t_s - 1e-9)
    feet = tuple(n for n, sg in seg.items() if sg.startswith("foot"))
    spec = make_spec(seg, chain, len(pre.t_s), cfg, True, session.gnss.antenna_segment,
                     height_pairs=stance_height_pairs(pre, feet))
    prob = Problem(spec)
    l_S = antenna_lever_arm(session, pre, spec, cfg)
    prob.set_lever_arm(l_S)
    measured = session.subject.segment_lengths_m or None
    dims = BodyDimensions.from_height(session.subject.height_m, measured)
    priors, _ = initial_priors(pre, spec, cfg, l_S)
    p = prob.parameters(pre, cfg, dims, init_prior=priors, measured_lengths=measured)
    states = {n: {"p": tr.sensors[n].p_L[idx], "v": tr.sensors[n].v_L[idx], "q": tr.sensors[n].q_L[idx],
                  "bw": tr.gyro_bias_S[n][idx], "ba": tr.acc_bias_S[n]} for n in spec.sensors}
    return prob, prob.layout.pack(states), p, pre, idx


def residuals_by_instant(prob, x, p) -> dict:
    """Stage name -> (stage, first instant of each row, rows of whitened residuals / constraint values)."""
    n_inst, per_step = prob.nlp.instant_blocks
    sel = {st.name: np.arange(st.n_inst) for st in prob.nlp.stages}
    out = {}
    for st, vi, val, _ in prob.nlp.linearize(x, p, sel):
        k = np.min(np.where(vi < n_inst * per_step, vi, np.iinfo(np.int64).max), axis=1) // per_step
        out[st.name] = (st, np.minimum(k, n_inst - 1), val)
    return out


def phase_masks(session, t_s: np.ndarray) -> dict[str, np.ndarray]:
    """Walking (from 5 s after its start to 2 s before the running) and running (from 3 s in) instants."""
    ph = {label: (a, b) for a, b, label in session.truth.phases}
    (w0, _), (r0, r1) = ph["walk"], ph["run"]
    return {"walk": (t_s > w0 + 5.0) & (t_s < r0 - 2.0), "run": (t_s > r0 + 3.0) & (t_s <= r1)}


def joint_misfit(prob, pre, res, masks, cfg) -> dict:
    """Per joint: c_bio's norm at the truth (m, RMS) and the velocity-increment misfit its change
    forces on the dynamics (whitened by sigma_v, mean square per component), walking / running."""
    st, k, val = res["joints"]
    sig_v = cfg.sigmas.for_step(pre.T_s).dyn_v_mps
    out = {}
    n = len(val) // len(prob.spec.joints)  # the stage's rows: joint by joint, instant by instant
    for j, joint in enumerate(prob.spec.joints):
        c, kk = val[j * n:(j + 1) * n], k[j * n:(j + 1) * n]
        o = np.argsort(kk)
        c, kk = c[o], kk[o]
        dv = (c[2:] - 2.0 * c[1:-1] + c[:-2]) / pre.T_s / sig_v
        row = {}
        for m, mk in masks.items():
            sel = mk[kk[1:-1]]
            row[m] = {"gap_rms_mm": 1e3 * float(np.sqrt(np.mean(np.sum(c[1:-1][sel] ** 2, axis=1)))),
                      "dv_ms": float(np.mean(dv[sel] ** 2))}
        out[joint.name] = row
    return out


def truth_table(session, cfg) -> dict:
    prob, x, p, pre, idx = truth_problem(session, cfg)
    masks = phase_masks(session, pre.t_s)
    res = residuals_by_instant(prob, x, p)
    terms = {}
    for name, (st, k, val) in res.items():
        row = {"kind": st.kind}
        for m, mk in masks.items():
            v = val[mk[k]]
            row[m] = {"n": int(len(v)), "ms": float(np.mean(v * v)) if len(v) else None,
                      "max": float(np.abs(v).max()) if len(v) else None}
        terms[name] = row
    out = {"terms": terms}
    if "joints" in res:
        out["joints"] = joint_misfit(prob, pre, res, masks, cfg)
    # the detector's flags against the true contacts
    tr = session.truth
    stance = {}
    for foot, flags in pre.stance.items():
        c = tr.contacts[session.imus[foot].segment]
        d = np.diff(c.astype(int))
        on, off = np.where(d == 1)[0] + 1, np.where(d == -1)[0] + 1
        on = np.r_[0, on] if c[0] else on
        off = np.r_[off, len(c)] if c[-1] else off
        row = {}
        for m, mk in masks.items():
            inside = [(tr.t_s[a], tr.t_s[b - 1]) for a, b in zip(on, off)]
            inside = [(a, b) for a, b in inside if mk[np.searchsorted(pre.t_s, a).clip(0, len(mk) - 1)]]
            missed = sum(not flags[(pre.t_s >= a) & (pre.t_s <= b)].any() for a, b in inside)
            false = int((flags & ~c[idx] & mk).sum())
            row[m] = {"stances": len(inside), "missed": int(missed), "false_flags": false,
                      "flat_s_median": float(np.median([b - a for a, b in inside])) if inside else None}
        stance[foot] = row
    out["stance"] = stance
    return out


def estimate_row(session, over, tag) -> dict:
    cfg = EstimatorConfig().with_overrides(over)
    t0 = time.process_time()
    est = api.estimate(session, cfg)
    cpu = time.process_time() - t0
    with tempfile.TemporaryDirectory() as td:
        rp = Path(td) / "r.h5"
        api.save_result(est, rp)
        m = api.evaluate(rp, truth=session)
    pel = est.segments["pelvis"]
    e, _ = pelvis_error_series(est.t_s, pel.p_L, pel.q_L, session.truth)
    row = {"variant": tag, "overrides": over, "iterations": est.stats.iterations, "passes": est.stats.extra.get("passes"),
           "cpu_s": round(cpu, 1), "converged": est.converged, "status": est.stats.status,
           "pelvis_rmse_h_m": m["pelvis_rmse_h_m"], "pelvis_rmse_v_m": m["pelvis_rmse_v_m"],
           "knee_flex_rmse_deg": m.get("knee_flex_rmse_deg"), "heading_rmse_deg": m.get("heading_rmse_deg"),
           "cost_by_term": est.stats.cost_by_term}
    for name, mk in phase_masks(session, est.t_s).items():
        row[f"{name}_rmse_h_m"] = float(np.sqrt(np.mean(np.sum(e[mk, :2] ** 2, axis=1))))
        row[f"{name}_rmse_v_m"] = float(np.sqrt(np.mean(e[mk, 2] ** 2)))
        row[f"{name}_mean_v_m"] = float(np.mean(e[mk, 2]))
    row["acc_bias_error_max_mps2"] = float(max(np.abs(est.sensors[k].ba - session.truth.acc_bias_S[k]).max()
                                               for k in est.sensors))
    row["acc_bias_mps2"] = {k: np.round(v.ba, 3).tolist() for k, v in est.sensors.items()}
    row["window_iterations"] = est.stats.extra.get("window_iterations")
    row["windowed_calibration"] = est.stats.extra.get("windowed_calibration")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=240.0)
    ap.add_argument("--variants", default="constraint,penalty,ideal")
    ap.add_argument("--truth-only", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = ap.parse_args()
    sim = SimConfig(scenario="walking", seed=a.seed, duration_s=a.duration)
    session = simulate(sim)
    report = {"seed": a.seed, "duration_s": a.duration, "phases": session.truth.phases, "truth": {}}
    for mode in ("constraint", "penalty"):
        report["truth"][mode] = truth_table(session, EstimatorConfig().with_overrides([f"terms.joints={mode}"]))
    rows = []
    if not a.truth_only:
        ideal = None
        for v in a.variants.split(","):
            if v == "ideal":
                ideal = ideal or simulate(SimConfig(scenario="walking", seed=a.seed, duration_s=a.duration, ideal_subject=True))
            rows.append(estimate_row(ideal if v == "ideal" else session, VARIANTS[v] + a.set, v))
            r = rows[-1]
            print(v, r["iterations"], r["passes"], r["cpu_s"], f"{r['pelvis_rmse_h_m']:.3f} / {r['pelvis_rmse_v_m']:.3f}",
                  f"run v {r['run_rmse_v_m']:.3f}", flush=True)
    report["estimates"] = rows
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "running_geometry.json").write_text(json.dumps(report, indent=1, default=str))
    md = [f"# Running windows: joint geometry (walking seed {a.seed}, {a.duration:g} s)", "",
          "## At the truth (whitened mean square per component, walking / running)", "",
          "| term | kind | " + " | ".join(f"{m} (constraint)" for m in ("walk", "run")) + " | penalty walk / run |",
          "|---|---|---|---|---|"]
    tc, tp = report["truth"]["constraint"]["terms"], report["truth"]["penalty"]["terms"]
    for name, row in tc.items():
        f = lambda r, m: "-" if r[m]["ms"] is None else f"{r[m]['ms']:.3g} (max {r[m]['max']:.3g})"  # noqa: E731
        pen = tp.get(name)
        md.append(f"| {name} | {row['kind']} | {f(row, 'walk')} | {f(row, 'run')} | "
                  f"{'-' if pen is None else f(pen, 'walk') + ' / ' + f(pen, 'run')} |")
    if "joints" in tp and "joints" not in tc:
        md.append(f"| joints | penalty only | | | {f(tp['joints'], 'walk')} / {f(tp['joints'], 'run')} |")
    md += ["", "| joint | c_bio at the truth, RMS mm (walk / run) | forced dv misfit, ms (walk / run) |", "|---|---|---|"]
    for j, r in report["truth"]["constraint"].get("joints", {}).items():
        md.append(f"| {j} | {r['walk']['gap_rms_mm']:.1f} / {r['run']['gap_rms_mm']:.1f} | {r['walk']['dv_ms']:.1f} / {r['run']['dv_ms']:.1f} |")
    md += ["", "| foot | walk: stances, missed, false flags | run: stances, missed, false flags, flat s |", "|---|---|---|"]
    for foot, r in report["truth"]["constraint"]["stance"].items():
        w, u = r["walk"], r["run"]
        md.append(f"| {foot} | {w['stances']}, {w['missed']}, {w['false_flags']} | {u['stances']}, {u['missed']}, "
                  f"{u['false_flags']}, {u['flat_s_median']:.3f} |")
    if rows:
        md += ["", "## Estimates", "",
               "| variant | iterations (passes; per window) | CPU s | pelvis h / v m | walk h / v m | run h / v m (mean v) | knee deg | heading deg | dynamics cost | max bias error m/s^2 |",
               "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            md.append(f"| {r['variant']} | {r['iterations']} {r['passes'] or r['window_iterations']} | {r['cpu_s']} | {r['pelvis_rmse_h_m']:.3f} / "
                      f"{r['pelvis_rmse_v_m']:.3f} | {r['walk_rmse_h_m']:.3f} / {r['walk_rmse_v_m']:.3f} | "
                      f"{r['run_rmse_h_m']:.3f} / {r['run_rmse_v_m']:.3f} ({r['run_mean_v_m']:+.3f}) | "
                      f"{r['knee_flex_rmse_deg']:.3f} | {r['heading_rmse_deg']:.3f} | {r['cost_by_term'].get('dynamics', 0):.0f} | "
                      f"{r['acc_bias_error_max_mps2']:.3f} |")
    (out / "running_geometry.md").write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
