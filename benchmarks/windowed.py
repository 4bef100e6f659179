"""The windowed smoother against the full-horizon solve, and the full solve's memory by stage.

    python benchmarks/windowed.py [--duration 30] [--seed 5] [--length 12] [--overlap 5] [--sweeps 1,2,3]
        [--scenario walking] [--seam-heights carried,dropped] [--resolve-tol 0,0.01]
    python benchmarks/windowed.py --memory [--horizons 40,80,160]
    python benchmarks/windowed.py --profile SESSION.h5 [--set smoother_windows.above_s=300 ...] [--keep-result R.h5]

Compare (``windowed.json`` / ``windowed.md``): one simulated walking session estimated in-process
with ``smoother_windows.above_s = 0`` (the full solve) and with windows of ``--length`` /
``--overlap`` s for each sweep count (the maximum: ``smoother_windows.sweeps``), each
``--seam-heights`` form (``smoother_windows.seam_heights``) and each ``--resolve-tol``
(``smoother_windows.resolve_tol``: the solves done and skipped are in the table); the pelvis segment origin's difference from the full solve
(RMS and max over all instants, horizontal and vertical), the feet's, the largest seam jumps
(``solver.extra``), each run's error against the truth (docs/metrics.md), wall and CPU time and
iterations, all from the same run.

``--memory`` (``memory.json`` / ``memory.md``): for each horizon a child process estimates the
full solve and reports VmRSS / VmHWM (``/proc/self/status``) after each stage: session loaded,
preprocessed, problem assembled, solved, result written.

``--profile`` (``windowed_profile.json`` / ``.md``): one estimate of a session in-process, the
CPU and wall seconds of each window solve's phases (assembly, initial guess, IPOPT passes with
their iterations, seam priors, stitching); per window solve (resumed or not) its passes'
iterations, IPOPT's iteration history (start and end cost, dual infeasibility, inertia
corrections, short steps), the start's cost by term against the end's, the later sweeps' prior
steps and moves, and each sweep's stitched pelvis track against the last sweep's; ``--keep-result``
writes the estimate. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.config import EstimatorConfig, SmootherWindows
from gnssmocap.sim import SimConfig, simulate

_CHILD = r'''
import json, sys
def rss():
    d = {}
    for line in open("/proc/self/status"):
        if line.startswith(("VmRSS", "VmHWM")):
            k, v = line.split(":"); d[k] = int(v.split()[0]) / 1024
    return d
marks = []
def mark(name): marks.append([name, rss()])
from gnssmocap import api
from gnssmocap.estimator import estimate as E, solve as S
import gnssmocap.estimator.preprocess as PP
def wrap(mod, name, label):
    f = getattr(mod, name)
    def g(*a, **k):
        r = f(*a, **k); mark(label); return r
    setattr(mod, name, g)
mark("imports")
s = api.load_session(sys.argv[1]); mark("session loaded")
wrap(PP, "preprocess", "preprocessed"); wrap(E, "prepare_problem", "problem assembled"); wrap(S, "run", "solved")
from gnssmocap.estimator.config import EstimatorConfig, SmootherWindows
est = api.estimate(s, EstimatorConfig(smoother_windows=SmootherWindows(above_s=0.0)))
api.save_result(est, sys.argv[2], overwrite=True); mark("result written")
print(json.dumps({"marks": marks, "iterations": est.stats.iterations, "n_x": est.stats.n_x}))
'''


def memory(horizons, out: Path, tmp: Path) -> None:
    rows = []
    for h in horizons:
        path = tmp / f"walk{h}.h5"
        api.save_session(simulate(SimConfig(scenario="walking", seed=1, duration_s=float(h))), path, overwrite=True)
        r = subprocess.run([sys.executable, "-c", _CHILD, str(path), str(tmp / f"r{h}.h5")], capture_output=True,
                           text=True, check=True)
        d = json.loads(r.stdout.strip().splitlines()[-1])
        d["horizon_s"] = h
        rows.append(d)
        print(h, d, flush=True)
    (out / "memory.json").write_text(json.dumps(rows, indent=1))
    stages = [m[0] for m in rows[0]["marks"]]
    lines = ["| stage (VmHWM MB) | " + " | ".join(f"{r['horizon_s']} s" for r in rows) + " |",
             "|---|" + "---|" * len(rows)]
    for i, st in enumerate(stages):
        lines.append(f"| {st} | " + " | ".join(f"{r['marks'][i][1]['VmHWM']:.0f}" for r in rows) + " |")
    (out / "memory.md").write_text("\n".join(lines) + "\n")


def _wrap_run(S, log):
    """``solve.run`` recording, per IPOPT pass, its iterations and status and IPOPT's own
    iteration history (``solver.stats()["iterations"]``): the start's and the end's objective,
    primal and dual infeasibility, the inertia regularisation per iteration and the primal step
    sizes, whether the pass was warm started from multipliers -- what a resumed solve spends its
    iterations on."""
    f = S.run

    def g(solver, nlp, x0, p, *args, **kw):
        try:  # the start's cost by term (one evaluation of the cost stages)
            start_terms = {k: float(v) for k, v in nlp.cost_by_term(np.asarray(x0, float).ravel(), p).items()}
        except Exception:
            start_terms = {}
        t0, c0 = time.perf_counter(), time.process_time()
        r = f(solver, nlp, x0, p, *args, **kw)
        d = {"what": "ipopt", "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
             "iterations": r[3].iterations, "status": r[3].status, "duals_given": kw.get("lam_g0") is not None,
             "cost": r[3].cost, "start_terms": start_terms, "end_terms": dict(r[3].cost_by_term)}
        try:
            it = solver.stats().get("iterations", {})
        except Exception:  # the Gauss-Newton backend
            it = {}
        if it:
            d.update(obj0=float(it["obj"][0]), inf_pr0=float(it["inf_pr"][0]), inf_du0=float(it["inf_du"][0]),
                     inf_du_end=float(it["inf_du"][-1]), reg=[float(v) for v in it["regularization_size"]],
                     alpha_pr=[float(v) for v in it["alpha_pr"]], obj=[float(v) for v in it["obj"]],
                     inf_du=[float(v) for v in it["inf_du"]], mu0=float(it["mu"][0]))
        log.append(d)
        return r

    S.run = g
    return f


def _wrap_window(W, log):
    """``windowed.run_smoother`` (one window solve) marked in the log: whether it resumed, which
    seam priors it had; the passes logged after it are its."""
    f = W.run_smoother

    def g(*args, **kw):
        d = {"what": "window solve", "wall_s": 0.0, "cpu_s": 0.0, "resume": kw.get("resume") is not None,
             "duals": (kw.get("resume") or {}).get("lam") is not None,
             "arrival": kw.get("arrival") is not None, "departure": kw.get("departure") is not None}
        log.append(d)
        est = f(*args, **kw)
        if "pelvis" in est.segments:  # the window's pelvis track, to stitch each sweep's estimate afterwards
            d["t0_s"] = float(args[1].t_s[0])
            d["pelvis"] = est.segments["pelvis"].p_L.copy()
        return est

    W.run_smoother = g
    return f


def sweep_differences(log, windows, t_s, sweeps) -> list[str]:
    """Each sweep's stitched pelvis track (every window's latest solve by the end of that sweep,
    window w giving [s_w, s_{w+1})) against the last sweep's: what stopping after that sweep
    would change (horizontal and vertical RMS / max, m)."""
    solves = [d for d in log if d["what"] == "window solve" and "pelvis" in d]
    starts = [int(a) for a, _ in windows]
    nw = len(starts)
    ends = [nw + k * (nw - 1) for k in range(sweeps)]  # solves done by the end of each sweep (none skipped)
    k0 = {round(float(t_s[a]), 6): w for w, a in enumerate(starts)}
    latest, tracks = [None] * nw, []
    i = 0
    for d in solves:
        latest[k0[round(d["t0_s"], 6)]] = d["pelvis"]
        i += 1
        if i in ends:
            tr = np.zeros((len(t_s), 3))
            for w in range(nw):
                b = starts[w + 1] if w + 1 < nw else len(t_s)
                tr[starts[w]:b] = latest[w][: b - starts[w]]
            tracks.append(tr)
    lines = ["| after sweep | horizontal diff from the last sweep's RMS / max m | vertical RMS / max m |", "|---|---|---|"]
    for k, tr in enumerate(tracks):
        dd = tr - tracks[-1]
        dh, dv = np.linalg.norm(dd[:, :2], axis=1), np.abs(dd[:, 2])
        lines.append(f"| {k + 1} | {np.sqrt(np.mean(dh ** 2)):.4f} / {dh.max():.4f} | {np.sqrt(np.mean(dv ** 2)):.4f} / "
                     f"{dv.max():.4f} |")
    return lines


def _largest_terms(d, n: int = 3) -> str:
    st, en = d.get("start_terms") or {}, d.get("end_terms") or {}
    top = sorted(st, key=lambda k: -st[k])[:n]
    return ", ".join(f"{k} {st[k]:.3g} ({en.get(k, float('nan')):.3g})" for k in top)


def solve_table(log, resolves) -> list[str]:
    """Per window solve: resumed or not, its passes' iterations, the start's cost against the
    end's, the start's dual infeasibility, inertia corrections; with the windowed smoother's
    ``resolves`` ([sweep, window, prior step, move]) for the later sweeps' solves."""
    solves, cur = [], None
    for d in log:
        if d["what"] == "window solve":
            cur = {"head": d, "passes": []}
            solves.append(cur)
        elif d["what"] == "ipopt" and cur is not None:
            cur["passes"].append(d)
    later = iter(r for r in (resolves or []) if r[3] is not None)
    lines = ["| solve | resumed (duals) | prior step | move m | passes' iterations | start cost | end cost | "
             "start inf_du | inertia corrections | primal steps < 1 | start's largest terms (end) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for i, sv in enumerate(solves):
        h = sv["head"]
        r = next(later) if h["resume"] else None
        ps = sv["passes"]
        its = "+".join(str(p["iterations"]) for p in ps)
        p0 = ps[0] if ps else {}
        reg = sum(sum(1 for v in p.get("reg", [])[1:] if v > 0) for p in ps)
        short = sum(sum(1 for v in p.get("alpha_pr", [])[1:] if v < 1) for p in ps)
        lines.append(f"| {i + 1} | {'yes' if h['resume'] else 'no'} ({'yes' if h['duals'] else 'no'}) | "
                     f"{'-' if r is None else f'{r[2]:.3g}'} | {'-' if r is None else f'{r[3]:.3f}'} | {its} | "
                     f"{p0.get('obj0', float('nan')):.4g} | {ps[-1]['cost'] if ps else float('nan'):.6g} | "
                     f"{p0.get('inf_du0', float('nan')):.3g} | {reg} | {short} | {_largest_terms(p0)} |")
    return lines


def profile(a, out: Path) -> None:
    """Where a windowed estimate's time goes: CPU (process) and wall seconds of each window
    solve's phases -- the NLP's assembly (``prepare_problem``: loading or compiling the stage
    libraries included), the initial guess, each IPOPT pass (iterations), the seam priors
    (``marginalize_span``), the stitching -- in-process on the session ``--profile``."""
    from gnssmocap.estimator import estimate as E, initial_guess as IG, solve as S, windowed as W

    log: list = []

    def wrap(mod, name, label, info=None):
        f = getattr(mod, name)

        def g(*args, **kw):
            t0, c0 = time.perf_counter(), time.process_time()
            r = f(*args, **kw)
            d = {"what": label, "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
            if info:
                d.update(info(r))
            log.append(d)
            return r
        setattr(mod, name, g)
        return f

    saved = [(E, "prepare_problem", wrap(E, "prepare_problem", "assembly",
                                         lambda r: {"compile_s": r[1].get("compile_s", 0.0),
                                                    "compiled": r[1].get("compiled", [])})),
             (S, "run", _wrap_run(S, log)),
             (W, "run_smoother", _wrap_window(W, log)),
             (W, "marginalize_span", wrap(W, "marginalize_span", "seam prior")),
             (W, "_stitch", wrap(W, "_stitch", "stitch")),
             (IG, "initial_guess", wrap(IG, "initial_guess", "initial guess"))]
    try:
        s = api.load_session(a.profile)
        cfg = EstimatorConfig().with_overrides(a.set or [])
        t0, c0 = time.perf_counter(), time.process_time()
        est = api.estimate(s, cfg, progress=True)
        total = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                 "iterations": est.stats.iterations, "status": est.stats.status,
                 "window_iterations": est.stats.extra.get("window_iterations"),
                 "resolves": est.stats.extra.get("resolves"), "last_sweep_move_m": est.stats.extra.get("last_sweep_move_m"),
                 "seam_jump_v_m": est.stats.extra.get("seam_jump_v_m"), "windows": est.stats.extra.get("windows"),
                 "sweeps": est.stats.extra.get("sweeps"), "skipped": est.stats.extra.get("skipped_solves")}
        if a.keep_result:
            api.save_result(est, a.keep_result, overwrite=True)
    finally:
        for mod, name, f in saved:
            setattr(mod, name, f)
    by = {}
    for d in log:
        b = by.setdefault(d["what"], {"calls": 0, "cpu_s": 0.0, "wall_s": 0.0})
        b["calls"] += 1
        b["cpu_s"] += d["cpu_s"]
        b["wall_s"] += d["wall_s"]
    (out / "windowed_profile.json").write_text(json.dumps({"session": a.profile, "overrides": a.set or [],
                                                           "log": [{k: v for k, v in d.items() if k != "pelvis"} for d in log],
                                                           "by_phase": by, "total": total}, indent=1, default=str))
    lines = [f"{a.profile} {' '.join(a.set or [])}: {total['cpu_s']:.0f} s CPU, {total['wall_s']:.0f} s wall, "
             f"{total['iterations']} iterations ({total['status']})", "",
             "| phase | calls | CPU s | share of CPU | wall s |", "|---|---|---|---|---|"]
    for k, b in by.items():
        lines.append(f"| {k} | {b['calls']} | {b['cpu_s']:.1f} | {100 * b['cpu_s'] / total['cpu_s']:.0f} % | {b['wall_s']:.1f} |")
    lines += ["", f"last sweep's largest move {total['last_sweep_move_m']} m; seam jumps v {total['seam_jump_v_m']} m", ""]
    lines += solve_table(log, total["resolves"])
    if total["window_iterations"] and not total["skipped"]:
        lines += [""] + sweep_differences(log, total["windows"], est.t_s, total["sweeps"])
    (out / "windowed_profile.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def compare(a, out: Path, tmp: Path) -> None:
    path = tmp / "session.h5"
    truth = simulate(SimConfig(scenario=a.scenario, seed=a.seed, duration_s=a.duration))
    api.save_session(truth, path, overwrite=True)
    s = api.load_session(path)

    def run(label, sw):
        t, c = time.perf_counter(), time.process_time()
        e = api.estimate(s, EstimatorConfig(smoother_windows=sw), progress=True)
        dt, dc = time.perf_counter() - t, time.process_time() - c
        rp = tmp / f"r-{label}.h5"
        api.save_result(e, rp, overwrite=True)
        m = api.evaluate(rp, truth=s)
        return e, {"label": label, "status": e.stats.status, "suspect": bool(e.suspect), "iterations": e.stats.iterations,
                   "wall_s": dt, "cpu_s": dc, "pelvis_rmse_h_m": m["pelvis_rmse_h_m"],
                   "pelvis_rmse_v_m": m["pelvis_rmse_v_m"], "knee_flex_rmse_deg": m.get("knee_flex_rmse_deg")}

    def rms(v):
        return float(np.sqrt(np.mean(v * v)))

    full, row = run("full", SmootherWindows(above_s=0.0))
    rows = [row]
    for form, n, tol in [(f, n, t) for f in a.seam_heights for n in a.sweeps for t in a.resolve_tol]:
        sw = SmootherWindows(above_s=1.0, length_s=a.length, overlap_s=a.overlap, sweeps=n, seam_heights=form)
        if tol is not None:
            sw = dataclasses.replace(sw, resolve_tol=tol)
        e, row = run(f"windows-{n}-{form}-tol{sw.resolve_tol:g}", sw)
        dd = full.segments["pelvis"].p_L - e.segments["pelvis"].p_L
        d = np.linalg.norm(dd, axis=1)
        dh, dv = np.linalg.norm(dd[:, :2], axis=1), np.abs(dd[:, 2])
        row.update(sweeps=n, seam_heights=form, windows=len(e.stats.extra["windows"]), diff_rms_m=rms(d),
                   resolve_tol=sw.resolve_tol, solves=e.stats.extra.get("solves"),
                   skipped=e.stats.extra.get("skipped_solves"), sweeps_run=e.stats.extra.get("sweeps"),
                   diff_max_m=float(d.max()), diff_h_rms_m=rms(dh), diff_h_max_m=float(dh.max()),
                   diff_v_rms_m=rms(dv), diff_v_max_m=float(dv.max()),
                   seam_jump_v_m=max(e.stats.extra.get("seam_jump_v_m") or [float("nan")]),
                   seam_jump_h_m=max(e.stats.extra.get("seam_jump_h_m") or [float("nan")]))
        for foot in ("foot_l", "foot_r"):
            if foot in e.segments:
                row[f"diff_{foot}_rms_m"] = rms(np.linalg.norm(full.segments[foot].p_L - e.segments[foot].p_L, axis=1))
        rows.append(row)
        print(row, flush=True)
    meta = {"scenario": a.scenario, "duration_s": a.duration, "seed": a.seed, "length_s": a.length,
            "overlap_s": a.overlap}
    (out / "windowed.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    nan = float("nan")
    lines = [f"{a.scenario} {a.duration:g} s, seed {a.seed}, windows {a.length:g} s / overlap {a.overlap:g} s", "",
             "| run | sweeps (run) | windows | solves / skipped | pelvis diff horizontal RMS / max m | vertical RMS / max m | feet RMS m | "
             "seam jump v / h m | pelvis RMSE h / v m | iterations | CPU s | wall s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r.get('sweeps', '-')} ({r.get('sweeps_run', '-')}) | {r.get('windows', '-')} | "
                     f"{r.get('solves', 1)} / {r.get('skipped', '-')} | "
                     f"{r.get('diff_h_rms_m', nan):.4f} / {r.get('diff_h_max_m', nan):.4f} | "
                     f"{r.get('diff_v_rms_m', nan):.4f} / {r.get('diff_v_max_m', nan):.4f} | "
                     f"{r.get('diff_foot_l_rms_m', nan):.4f}, {r.get('diff_foot_r_rms_m', nan):.4f} | "
                     f"{r.get('seam_jump_v_m', nan):.4f} / {r.get('seam_jump_h_m', nan):.4f} | "
                     f"{r['pelvis_rmse_h_m']:.3f} / {r['pelvis_rmse_v_m']:.3f} | {r['iterations']} | "
                     f"{r['cpu_s']:.0f} | {r['wall_s']:.0f} |")
    (out / "windowed.md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--memory", action="store_true")
    ap.add_argument("--horizons", default="40,80,160")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--length", type=float, default=12.0)
    ap.add_argument("--overlap", type=float, default=5.0)
    ap.add_argument("--sweeps", default="1,2,3")
    ap.add_argument("--scenario", default="walking", choices=("walking", "biking"))
    ap.add_argument("--seam-heights", default="carried", help="smoother_windows.seam_heights forms, e.g. carried,dropped")
    ap.add_argument("--resolve-tol", default="", help="smoother_windows.resolve_tol values, e.g. 0,0.01 "
                    "(default: the configuration's)")
    ap.add_argument("--profile", metavar="SESSION", help="where a windowed estimate's time goes, on this session")
    ap.add_argument("--keep-result", metavar="RESULT.h5", help="with --profile: write the estimate there")
    ap.add_argument("--set", action="append", help="a configuration override (with --profile), e.g. "
                    "smoother_windows.above_s=300")
    a = ap.parse_args()
    a.sweeps = [int(x) for x in a.sweeps.split(",")]
    a.seam_heights = a.seam_heights.split(",")
    a.resolve_tol = [float(x) for x in a.resolve_tol.split(",")] if a.resolve_tol else [None]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as td:
        if a.profile:
            profile(a, out)
        elif a.memory:
            memory([int(h) for h in a.horizons.split(",")], out, Path(td))
        else:
            compare(a, out, Path(td))


if __name__ == "__main__":
    main()
