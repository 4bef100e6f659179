"""Latency and accuracy of the moving-window filter against the smoother.

    python benchmarks/filter.py [--out benchmarks/out] [--window 10] [--skip-biking]
    python benchmarks/filter.py --step-cost [--repeats 2] [--set KEY=VALUE ...]
                                [--variant NAME=KEY=VALUE,KEY=VALUE ...] [--tag TAG]

Writes ``filter.json`` and ``filter.md``: per-step latency (median, p99) on the 7-sensor walking
session with the given window, and where a step's time goes (wall and CPU of this thread per
part of the step: parameters, warm start, the solve, the batched linearisation, the arrival
prior, the covariance recursion; medians and means over the steady-state steps); walking GNSS + contacts pelvis horizontal RMSE of the filter and
of the smoother (and their ratio, same run); biking (GNSS, no contacts) the difference between
the filter's and the smoother's pelvis tracks. Seeded; nothing is asserted.

``--step-cost`` measures the step's CPU alone, before and after the step-cost changes, in one
process, alternating (``--repeats`` rounds): a 30 s walk and a 45 s bike (contacts off),
seed 11, window 10, code generation as configured. "before" restores, by patching, the full
refill of the parameter vector (``Problem.parameters``), the elimination's dense form
(``StepLinearization.information_dense``) and its SVD null spaces, pseudo-inverses and
semi-definite projection by eigendecomposition (``_before_elimination``); the batched
strapdown prediction and the layout's index cache stay (~1 ms of the warm start). Writes
``filter_step_cost.json`` / ``.md``: per part CPU median / mean / p99, the whole step's
median / p99, iterations, steps not converged, pelvis RMSE and heading RMSE.

``--variant`` (repeatable) replaces the before / after pair by named configurations (their
``--set`` assignments on top of the common ones; the name ``before`` keeps its patches), e.g.
the backends and the real-time iteration: ``--variant ipopt= --variant
structured=solver_options.backend=gauss-newton,solver_options.gn_step=structured --variant
structured-rt1=...,filter_iterations=1``; the order alternates per round. ``--tag``: the
files are ``filter_step_cost_<tag>.json`` / ``.md``. The table then also gives the median
iterations per step and the steps stopped at the iteration cap.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate


def _eval(est, session, tmp: Path, name: str) -> dict:
    p = tmp / f"{name}.h5"
    api.save_result(est, p, overwrite=True)
    return api.evaluate(p, truth=session)


def _before_marginal_information(Lam, A0, n0, g=None):
    """``elimination.marginal_information`` before the step-cost changes (SVD, pinv, eigh)."""
    import scipy.linalg

    N = scipy.linalg.null_space(A0, rcond=1e-10) if A0.shape[0] else np.eye(n0)
    L00 = N.T @ Lam[:n0, :n0] @ N
    L0r = N.T @ Lam[:n0, n0:]
    L00_inv = np.linalg.pinv(L00, rcond=1e-12, hermitian=True)
    Lm = Lam[n0:, n0:] - L0r.T @ L00_inv @ L0r
    Lm = 0.5 * (Lm + Lm.T)
    w, V = np.linalg.eigh(Lm)
    Lm = (V * np.clip(w, 0.0, None)) @ V.T
    return Lm, None if g is None else g[n0:] - L0r.T @ L00_inv @ (N.T @ g[:n0])


def _before_covariance(self, j, prior=None):
    import scipy.linalg

    Lam, _, A = self.information(j, prior, neighbour=False)
    N = scipy.linalg.null_space(A, rcond=1e-10) if A.shape[0] else np.eye(Lam.shape[0])
    return N @ np.linalg.pinv(N.T @ Lam @ N, rcond=1e-12, hermitian=True) @ N.T


class _Before:
    """The step as it was before the step-cost changes (module docstring), while active."""

    def __enter__(self):
        from gnssmocap.estimator import elimination as E
        from gnssmocap.estimator import filter as F

        SL = E.StepLinearization
        self.saved = (F.SHIFT_PARAMETERS, SL.information, E.marginal_information, SL.covariance)
        F.SHIFT_PARAMETERS = False
        SL.information, SL.covariance = SL.information_dense, _before_covariance
        E.marginal_information = _before_marginal_information
        return self

    def __exit__(self, *exc):
        from gnssmocap.estimator import elimination as E
        from gnssmocap.estimator import filter as F

        F.SHIFT_PARAMETERS, E.StepLinearization.information, E.marginal_information, E.StepLinearization.covariance = self.saved
        return False


def step_cost(args) -> int:
    """``--step-cost`` (module docstring)."""
    import contextlib
    import time

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = [("before", []), ("after", [])]
    if args.variants:
        variants = []
        for v in args.variants:
            name, _, sets = v.partition("=")
            variants.append((name, [x for x in sets.split(",") if x]))
    res: dict = {"window": args.window, "overrides": args.overrides, "variants": dict(variants), "runs": []}
    stem = f"filter_step_cost_{args.tag}" if args.tag else "filter_step_cost"
    with tempfile.TemporaryDirectory() as td:
        sessions = {}
        for name, sc, dur in (("walk30", "walking", 30.0), ("bike45", "biking", 45.0)):
            path = Path(td) / f"{name}.h5"
            api.save_session(simulate(SimConfig(scenario=sc, seed=11, duration_s=dur)), path)
            sessions[name] = api.load_session(path)
        for rep in range(args.repeats):
            for name, s in sessions.items():
                cfg = api.EstimatorConfig(solver="filter", window=args.window).with_overrides(args.overrides)
                if name.startswith("bike"):
                    cfg = cfg.with_terms(contacts=False)
                order = variants if rep % 2 == 0 else variants[::-1]
                for variant, sets in order:
                    vcfg = cfg.with_overrides(sets) if sets else cfg
                    with _Before() if variant == "before" else contextlib.nullcontext():
                        c0 = time.process_time()
                        est = api.estimate(s, vcfg)
                        cpu = time.process_time() - c0
                    m = _eval(est, s, Path(td), f"{name}_{variant}")
                    bd = est.stats.extra["step_breakdown"]
                    row = {"session": name, "variant": variant, "round": rep, "steps": bd["steps"],
                           "cpu_ms": bd["cpu_ms"], "cpu_p99_ms": bd["cpu_p99_ms"], "cpu_step_ms": bd["cpu_step_ms"],
                           "process_cpu_s": cpu, "iterations": int(est.stats.iterations),
                           "steps_not_converged": est.stats.extra["steps_not_converged"],
                           "steps_at_cap": est.stats.extra.get("steps_at_cap", 0),
                           "median_iterations": est.stats.extra.get("median_iterations"),
                           "max_violation": float(est.stats.max_violation), "settings": sets,
                           "pelvis_rmse_h_m": m["pelvis_rmse_h_m"], "heading_rmse_deg": m["heading_rmse_deg"]}
                    res["runs"].append(row)
                    print(json.dumps({k: v for k, v in row.items() if k not in ("cpu_ms", "cpu_p99_ms")}), flush=True)
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1, default=float))
    md = [f"# Filter step cost: {' / '.join(n for n, _ in variants)}", "",
          "; ".join(f"{n}: {', '.join(v) or 'default'}" for n, v in variants), "",
          f"window L = {args.window}, overrides {args.overrides or 'none'}; "
          "CPU ms of this thread per steady-state step, median / mean (p99), each run", ""]
    parts = [p_ for p_ in res["runs"][0]["cpu_ms"] if p_ not in ("setup", "gate")]
    md += ["| session | variant | round | " + " | ".join(parts) + " | step median / p99 | iterations (median per step) | "
           "not conv. | at cap | RMSE h (m) | heading (deg) |",
           "|" + "---|" * (len(parts) + 9)]
    for r in res["runs"]:
        cells = [f"{r['cpu_ms'][p_][0]:.2f} / {r['cpu_ms'][p_][1]:.2f} ({r['cpu_p99_ms'][p_]:.1f})" for p_ in parts]
        md.append(f"| {r['session']} | {r['variant']} | {r['round']} | " + " | ".join(cells)
                  + f" | {r['cpu_step_ms'][0]:.1f} / {r['cpu_step_ms'][2]:.1f} | {r['iterations']} ({r['median_iterations']:g})"
                  f" | {r['steps_not_converged']} | {r['steps_at_cap']}"
                  f" | {r['pelvis_rmse_h_m']:.5f} | {r['heading_rmse_deg']:.5f} |")
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out / (stem + '.json')} and {out / (stem + '.md')}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--skip-biking", action="store_true")
    ap.add_argument("--step-cost", action="store_true", help="the step's CPU before / after (module docstring)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--variant", action="append", default=[], dest="variants",
                    help="--step-cost: NAME=KEY=VALUE,KEY=VALUE (repeatable; module docstring)")
    ap.add_argument("--tag", default="", help="--step-cost: output file suffix")
    args = ap.parse_args()
    if args.step_cost:
        return step_cost(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"window": args.window}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        sp = tmp / "walk.h5"
        api.save_session(simulate(SimConfig(scenario="walking", seed=11)), sp)
        s = api.load_session(sp)
        sm = api.estimate(s, api.EstimatorConfig())
        fi = api.estimate(s, api.EstimatorConfig(solver="filter", window=args.window), progress=True)
        ms, mf = _eval(sm, s, tmp, "sm"), _eval(fi, s, tmp, "fi")
        lat = fi.step_latency_ms[args.window + 1 :]  # steady state: after the growing windows
        res["walking"] = {
            "smoother": {k: ms[k] for k in ("pelvis_rmse_h_m", "heading_rmse_deg", "solve_wall_s")},
            "filter": {k: mf[k] for k in ("pelvis_rmse_h_m", "heading_rmse_deg", "solve_wall_s", "converged")},
            "rmse_ratio_filter_to_smoother": mf["pelvis_rmse_h_m"] / ms["pelvis_rmse_h_m"],
            "latency_median_ms": float(np.median(lat)),
            "latency_p99_ms": float(np.percentile(lat, 99)),
            "latency_all_steps_median_ms": mf["step_latency_median_ms"],
            "latency_all_steps_p99_ms": mf["step_latency_p99_ms"],
            "steps_not_converged": fi.stats.extra.get("steps_not_converged"),
            "median_iterations": fi.stats.extra.get("median_iterations"),
            "step_breakdown": fi.stats.extra.get("step_breakdown"),
        }
        print(json.dumps(res["walking"], indent=1), flush=True)
        # the thesis' figure 4.3: the filter steps at each applied GNSS epoch, the smoother does not
        from gnssmocap.plots import filter_closeup_figure

        filter_closeup_figure(api.load_result(tmp / "fi.h5"), api.load_result(tmp / "sm.h5"), s,
                              out / "filter_closeup.png", t0_s=40.0, span_s=5.0)
        if not args.skip_biking:
            bp = tmp / "bike.h5"
            api.save_session(simulate(SimConfig(scenario="biking", seed=11)), bp)
            b = api.load_session(bp)
            cfg = api.EstimatorConfig().with_terms(contacts=False)
            bs = api.estimate(b, cfg)
            bf = api.estimate(b, cfg.replace(solver="filter", window=args.window), progress=True)
            d = np.linalg.norm((bf.segments["pelvis"].p_L - bs.segments["pelvis"].p_L)[:, :2], axis=1)
            mbs, mbf = _eval(bs, b, tmp, "bs"), _eval(bf, b, tmp, "bf")
            res["biking"] = {
                "filter_minus_smoother_h_max_m": float(d.max()),
                "filter_minus_smoother_h_rms_m": float(np.sqrt(np.mean(d * d))),
                "smoother_rmse_h_m": mbs["pelvis_rmse_h_m"],
                "filter_rmse_h_m": mbf["pelvis_rmse_h_m"],
                "raw_gnss_rmse_h_m": mbs["raw_gnss_rmse_h_m"],
                "filter_latency_median_ms": mbf["step_latency_median_ms"],
            }
            print(json.dumps(res["biking"], indent=1), flush=True)
    (out / "filter.json").write_text(json.dumps(res, indent=2, default=float))
    w = res["walking"]
    md = ["# Filter benchmark", "", f"window L = {args.window}", "",
          f"- walking, 7 sensors: per-step latency median {w['latency_median_ms']:.1f} ms, p99 {w['latency_p99_ms']:.1f} ms "
          f"(all steps: {w['latency_all_steps_median_ms']:.1f} / {w['latency_all_steps_p99_ms']:.1f} ms)",
          f"- walking GNSS + contacts pelvis RMSE h: filter {w['filter']['pelvis_rmse_h_m']:.2f} m, smoother "
          f"{w['smoother']['pelvis_rmse_h_m']:.2f} m, ratio {w['rmse_ratio_filter_to_smoother']:.2f}"]
    if "biking" in res:
        bk = res["biking"]
        md.append(f"- biking: filter - smoother pelvis horizontal difference max {bk['filter_minus_smoother_h_max_m']:.2f} m, "
                  f"RMS {bk['filter_minus_smoother_h_rms_m']:.2f} m")
    bd = w.get("step_breakdown")
    if bd:
        md += ["", f"Where a steady-state step's time goes ({bd['steps']} steps; ms, median / mean; CPU is this thread's):", "",
               "| part | wall | CPU |", "|---|---|---|"]
        md += [f"| {n} | {bd['wall_ms'][n][0]:.2f} / {bd['wall_ms'][n][1]:.2f} | {bd['cpu_ms'][n][0]:.2f} / {bd['cpu_ms'][n][1]:.2f} |"
               for n in bd["wall_ms"]]
        md.append(f"| sum of means | {sum(v[1] for v in bd['wall_ms'].values()):.1f} | {sum(v[1] for v in bd['cpu_ms'].values()):.1f} |")
    (out / "filter.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out / 'filter.json'} and {out / 'filter.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
