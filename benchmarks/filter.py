"""Latency and accuracy of the moving-window filter against the smoother.

    python benchmarks/filter.py [--out benchmarks/out] [--window 10] [--skip-biking]

Writes ``filter.json`` and ``filter.md``: per-step latency (median, p99) on the 7-sensor walking
session with the given window, and where a step's time goes (wall and CPU of this thread per
part of the step: parameters, warm start, the solve, the batched linearisation, the arrival
prior, the covariance recursion; medians and means over the steady-state steps); walking GNSS + contacts pelvis horizontal RMSE of the filter and
of the smoother (and their ratio, same run); biking (GNSS, no contacts) the difference between
the filter's and the smoother's pelvis tracks. Seeded; nothing is asserted.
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--skip-biking", action="store_true")
    args = ap.parse_args()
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
