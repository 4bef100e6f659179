"""The filter with and without body calibration (``filter_calibrate_s``), against raw GNSS and the smoother.

    nice -n 19 python benchmarks/filter_calibration.py [--seeds 0 1 ... 9] [--cases filter cal30 smoother]
                                                       [--scenario walking] [--duration D] [--out benchmarks/out]

Per simulated session (the realistic default subject, correlated default GNSS; 80 s walking by
default) and per case: ``filter`` (the default filter), ``calN`` (the filter with
``filter_calibrate_s = N``), ``smoother`` (the default smoother, for reference),
``smoother_cal`` (the smoother with ``calibrate.lengths/mounts = on``); suffixes add overrides
(``SUFFIXES``: ``_markov`` the Gauss-Markov error states, ``_ht`` the filter's heading
transport; joined as in ``cal30_markov_ht``). Metrics: pelvis
horizontal RMSE over the whole session and over t >= 40 s (every case's causal part for
N <= 40), pelvis heading RMSE, the raw fixes' horizontal RMSE against the true antenna, wall
and CPU (process) time of the estimate, steps not converged, the calibrated lengths' errors
against the truth, and the session's GNSS-error bound for the filter, offset only and with the
heading unknown too (``gnss_bound.py``; ``filter_calibration_bounds.json``, ``--bounds-only``
computes just those). Each (seed, case) is appended to ``filter_calibration_<scenario>_<D>s.jsonl``
as it finishes and skipped when the command runs again (resumable); ``filter_calibration.md``
summarises every jsonl. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.models.rotations import heading_of, quat_to_matrix, wrap_angle
from gnssmocap.sim import SimConfig, simulate

_spec = importlib.util.spec_from_file_location("gnss_bound", Path(__file__).with_name("gnss_bound.py"))
gnss_bound = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gnss_bound)

T_TAIL = 40.0  # s: the span every case reports causally (filter_calibrate_s <= 40)


def _metrics(est, s) -> dict:
    tr = s.truth
    idx = np.clip(np.searchsorted(tr.t_s, est.t_s - 1e-9), 0, len(tr.t_s) - 1)
    d = (est.segments["pelvis"].p_L - tr.segments["pelvis"].p_L[idx])[:, :2]
    h = heading_of(quat_to_matrix(est.segments["pelvis"].q_L)) - heading_of(quat_to_matrix(tr.segments["pelvis"].q_L[idx]))
    h = wrap_angle(h)
    tail = est.t_s >= T_TAIL - 1e-9
    out = {"rmse_h_m": float(np.sqrt(np.mean(np.sum(d * d, 1)))),
           "rmse_h_tail_m": float(np.sqrt(np.mean(np.sum(d[tail] ** 2, 1)))),
           "heading_deg": math.degrees(float(np.sqrt(np.mean(h * h)))),
           "heading_tail_deg": math.degrees(float(np.sqrt(np.mean(h[tail] ** 2)))),
           "converged": bool(est.converged), "suspect": bool(est.suspect),
           "steps_not_converged": est.stats.extra.get("steps_not_converged")}
    body = getattr(tr, "body", None) or {}
    fc = est.stats.extra.get("filter_calibration") or {}
    cal = fc.get("calibration") or est.stats.extra.get("calibration") or {}
    errs = {}
    for k, v in (cal.get("lengths") or {}).items():
        key = {"thigh": "thigh_m", "shank": "shank_m", "hip_separation": "hip_separation_m"}.get(k)
        if key in body:
            errs[k] = float(v["estimate_m"] - body[key])
    if errs:
        out["length_error_m"] = errs
    if fc:
        out["catch_up_s"] = fc.get("catch_up_s")
        out["smoother_iterations"] = fc.get("smoother_iterations")
    return out


#: case suffixes and the overrides they add (several may be joined, e.g. ``cal30_markov_ht``)
SUFFIXES = {
    "_markov": ["gnss.error_model=markov"],  # the Gauss-Markov GNSS error states (docs/gnss-error.md)
    "_white": ["gnss.error_model=white"],
    "_ht": ["filter_heading_transport=true"],  # docs/filter.md, "Heading"
    "_noht": ["filter_heading_transport=false"],
    "_fej": ["filter_first_estimates=true"],  # first-estimate Jacobians (docs/filter.md, "Heading")
    "_oc": ["filter_observability_constraint=true"],  # the observability constraint (same section)
}


def _config(case: str):
    base = api.EstimatorConfig()
    found = True
    while found:
        found = False
        for suf, ov in SUFFIXES.items():
            if case.endswith(suf):
                base, case, found = base.with_overrides(ov), case[: -len(suf)], True
    if case == "filter":
        return base.replace(solver="filter")
    if case.startswith("cal"):
        return base.replace(solver="filter", filter_calibrate_s=float(case[3:]))
    if case == "smoother":
        return base
    if case == "smoother_cal":
        return base.with_overrides(["calibrate.lengths=on", "calibrate.mounts=on"])
    raise SystemExit(f"unknown case {case!r}")


def _raw(s) -> float:
    t_fix, err = gnss_bound.session_error(s)
    return float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, 1))))


def _bounds(s) -> dict:
    """The GNSS-error bound of the session for the filter (causal): offset only and with the
    heading unknown too (``gnss_bound.bound_rmse`` / ``bound_rmse_heading``, the simulator's
    tau and sigma), m."""
    from gnssmocap.sim.config import GnssModel

    model = GnssModel()
    t, e = gnss_bound.session_error(s)
    track = np.array([np.interp(t, s.truth.t_s, s.truth.segments["pelvis"].p_L[:, i]) for i in range(2)]).T
    b = gnss_bound.bound_rmse(e[:, :2], t, model.sigma_hor_m, model.tau_pos_s)
    bh = gnss_bound.bound_rmse_heading(e[:, :2], t, track, model.sigma_hor_m, model.tau_pos_s)
    return {"offset_m": b["filter_m"], "heading_m": bh["filter_m"], "smoother_offset_m": b["smoother_m"],
            "smoother_heading_m": bh["smoother_m"]}


def _bounds_path(out: Path) -> Path:
    return out / "filter_calibration_bounds.json"


def summary(rows: list[dict], bounds: dict | None = None) -> str:
    md = ["# The filter with body calibration (filter_calibrate_s)", "",
          "Pelvis horizontal RMSE (m) over the whole session / over t >= 40 s, heading RMSE (deg); raw = the fixes "
          "against the true antenna (whole session). Written by benchmarks/filter_calibration.py.", ""]
    groups = sorted({(r["scenario"], round(r["duration_s"])) for r in rows})
    for scen, dur in groups:
        rs = [r for r in rows if (r["scenario"], round(r["duration_s"])) == (scen, dur)]
        seeds = sorted({r["seed"] for r in rs})
        cases = sorted({r["case"] for r in rs}, key=lambda c: (c != "filter", not c.startswith("cal"), c))
        by = {(r["seed"], r["case"]): r for r in rs}
        raw = {r["seed"]: r["raw_h_m"] for r in rs}
        bd = (bounds or {}).get(f"{scen} {dur}", {})
        bnd = {sd: bd.get(str(sd)) for sd in seeds}
        md += [f"## {scen}, {dur} s", "", "| seed | raw | bound filter offset / heading | " + " | ".join(cases) + " |",
               "|---" * (3 + len(cases)) + "|"]
        for sd in seeds:
            cells = []
            for c in cases:
                r = by.get((sd, c))
                cells.append("-" if r is None else f"{r['rmse_h_m']:.2f} / {r['rmse_h_tail_m']:.2f}, {r['heading_deg']:.2f}°"
                             + ("" if r["converged"] else " (nc)"))
            b = bnd[sd]
            md.append(f"| {sd} | {raw[sd]:.2f} | " + ("-" if b is None else f"{b['offset_m']:.2f} / {b['heading_m']:.2f}")
                      + " | " + " | ".join(cells) + " |")
        md += ["", "| case | seeds | RMSE median / worst | / raw median / worst | below raw | / bound offset median / worst | "
               "/ bound heading median / worst | tail median / worst | "
               "heading median / worst (deg) | not converged | wall s median | CPU s median | CPU / filter's (median) |",
               "|---" * 13 + "|"]
        for c in cases:
            cr = [by[(sd, c)] for sd in seeds if (sd, c) in by]
            if not cr:
                continue
            v = np.array([r["rmse_h_m"] for r in cr])
            q = np.array([r["rmse_h_m"] / raw[r["seed"]] for r in cr])
            tl = np.array([r["rmse_h_tail_m"] for r in cr])
            hd = np.array([r["heading_deg"] for r in cr])
            ratio = [r["cpu_s"] / by[(r["seed"], "filter")]["cpu_s"] for r in cr if (r["seed"], "filter") in by]
            def vs(key):
                x = np.array([r["rmse_h_m"] / bnd[r["seed"]][key] for r in cr if bnd.get(r["seed"])])
                return f"{np.median(x):.2f} / {x.max():.2f}" if len(x) else "-"
            md.append(f"| {c} | {len(cr)} | {np.median(v):.2f} / {v.max():.2f} | {np.median(q):.2f} / {q.max():.2f} | "
                      f"{int(np.sum(q < 1))}/{len(cr)} | {vs('offset_m')} | {vs('heading_m')} | "
                      f"{np.median(tl):.2f} / {tl.max():.2f} | "
                      f"{np.median(hd):.2f} / {hd.max():.2f} | {sum(not r['converged'] for r in cr)} | "
                      f"{np.median([r['wall_s'] for r in cr]):.0f} | {np.median([r['cpu_s'] for r in cr]):.0f} | "
                      f"{np.median(ratio) if ratio else float('nan'):.2f} |")
        le = [(r["case"], r["length_error_m"]) for r in rs if "length_error_m" in r]
        if le:
            md += ["", "Calibrated lengths' error against the truth, median |error| (cm):", ""]
            for c in sorted({c for c, _ in le}):
                e = [d for c2, d in le if c2 == c]
                md.append(f"- {c}: " + ", ".join(f"{k} {100 * np.median([abs(d[k]) for d in e if k in d]):.2f}"
                                                  for k in sorted({k for d in e for k in d})))
        md.append("")
    return "\n".join(md)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--cases", nargs="+", default=["filter", "cal30", "smoother"])
    ap.add_argument("--scenario", default="walking")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--noise", choices=("correlated", "white"), default=None,
                    help="the simulator's GNSS noise (default: its default, correlated)")
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--bounds-only", action="store_true", help="only the sessions' GNSS-error bounds (no estimates)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dur = SimConfig(scenario=args.scenario, duration_s=args.duration).duration
    noise = "" if args.noise in (None, "correlated") else f"_{args.noise}"
    path = out / f"filter_calibration_{args.scenario}_{dur:g}s{noise}.jsonl"
    done = set()
    if path.exists():
        done = {(r["seed"], r["case"]) for r in map(json.loads, filter(str.strip, path.read_text().splitlines()))}
    for seed in args.seeds:
        if path.exists() and not args.bounds_only:  # another process may have appended since (two can share a list of seeds)
            done |= {(r["seed"], r["case"]) for r in map(json.loads, filter(str.strip, path.read_text().splitlines()))}
        todo = [c for c in args.cases if (seed, c) not in done]
        if not todo and not args.bounds_only:
            continue
        s = simulate(SimConfig(scenario=args.scenario, seed=seed, duration_s=args.duration,
                               **({"gnss_noise": args.noise} if args.noise else {})))
        raw = _raw(s)
        bp = _bounds_path(out)
        allb = json.loads(bp.read_text()) if bp.exists() else {}
        allb.setdefault(f"{args.scenario + noise} {round(dur)}", {})[str(seed)] = _bounds(s)
        bp.write_text(json.dumps(allb, indent=1))
        if args.bounds_only:
            continue
        for case in todo:
            cfg = _config(case)
            if args.scenario == "biking":
                cfg = cfg.with_terms(contacts=False)
            t0, c0 = time.perf_counter(), time.process_time()
            est = api.estimate(s, cfg)
            row = {"scenario": args.scenario + noise, "seed": seed, "case": case, "duration_s": float(s.truth.t_s[-1]),
                   "raw_h_m": raw, **_metrics(est, s), "wall_s": time.perf_counter() - t0,
                   "cpu_s": time.process_time() - c0}
            print(f"{args.scenario} seed {seed} {case}: raw {raw:.2f}  rmse {row['rmse_h_m']:.2f} (t>=40 s "
                  f"{row['rmse_h_tail_m']:.2f})  heading {row['heading_deg']:.2f} deg  cpu {row['cpu_s']:.0f} s"
                  f"{'' if row['converged'] else '  NOT CONVERGED'}", flush=True)
            with path.open("a") as f:
                f.write(json.dumps(row) + "\n")
    rows = []
    for p in sorted(out.glob("filter_calibration_*.jsonl")):
        rows += [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    bp = _bounds_path(out)
    (out / "filter_calibration.md").write_text(summary(rows, json.loads(bp.read_text()) if bp.exists() else None))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
