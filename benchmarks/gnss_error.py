"""White fixes or Gauss-Markov error states: pelvis accuracy against raw GNSS and the bound.

    nice python benchmarks/gnss_error.py [--seeds 0 1 ... 9] [--scenario walking biking]
                                         [--duration D] [--still S] [--noise correlated]
                                         [--solvers smoother filter] [--out benchmarks/out]
                                         [--set KEY=VALUE ...] [--path zigzag] [--height 1.82]
                                         [--ideal-subject] [--no-white]

``--set`` overrides go to every estimate and join the jsonl's name (``..._<key>-<value>``), as
do a ``--path`` other than straight, a ``--height`` other than 1.80 m and ``--ideal-subject``.
``--no-white`` runs only ``markov``; ``--no-reference`` skips the contacts-only estimate.

``--duration`` / ``--still`` default to the scenario's (80 s / 20 s walking, 240 s / 15 s
biking). Each finished seed is appended to ``gnss_error_<scenario>_<duration>s_<noise>.jsonl``
and skipped when the command runs again (resumable); ``gnss_error.md`` summarises every jsonl.

Per simulated session (default correlated GNSS: first-order Gauss-Markov, tau 30 s, sigma
2.1 m; biking without contacts) the smoother and the filter run with ``gnss.error_model``
``white`` and ``markov``; walking also without GNSS (contacts only, the first fix places the
track). Metrics: pelvis horizontal RMSE, the same with its mean horizontal offset removed
("shape"), pelvis heading RMSE, wall time; the raw fixes' horizontal RMSE against the true
antenna; the bound of ``benchmarks/gnss_bound.py`` (relative track known exactly, only the
error estimated: the best filter and smoother on these fixes). Rows are written as they come
(``gnss_error_<scenario>.json``) and summarised in ``gnss_error.md``. Nothing is asserted.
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
from gnssmocap.models.rotations import heading_of, quat_to_matrix
from gnssmocap.sim import SimConfig, simulate
from gnssmocap.sim.config import GnssModel

_spec = importlib.util.spec_from_file_location("gnss_bound", Path(__file__).with_name("gnss_bound.py"))
gnss_bound = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gnss_bound)


def _metrics(est, s) -> dict:
    tr = s.truth
    idx = np.clip(np.searchsorted(tr.t_s, est.t_s - 1e-9), 0, len(tr.t_s) - 1)
    d = (est.segments["pelvis"].p_L - tr.segments["pelvis"].p_L[idx])[:, :2]
    dc = d - d.mean(axis=0)
    h = heading_of(quat_to_matrix(est.segments["pelvis"].q_L)) - heading_of(quat_to_matrix(tr.segments["pelvis"].q_L[idx]))
    h = (h + np.pi) % (2 * np.pi) - np.pi
    dz = est.segments["pelvis"].p_L[:, 2] - tr.segments["pelvis"].p_L[idx, 2]
    return {"rmse_h_m": float(np.sqrt(np.mean(np.sum(d * d, 1)))), "rmse_v_m": float(np.sqrt(np.mean(dz * dz))), "shape_h_m": float(np.sqrt(np.mean(np.sum(dc * dc, 1)))),
            "heading_deg": math.degrees(float(np.sqrt(np.mean(h * h)))),
            "heading_mean_deg": math.degrees(float(np.mean(h))), "converged": bool(est.converged),
            "wall_s": float(est.stats.wall_s)}


def run(scenario: str, seed: int, duration: float | None, still: float | None, noise: str,
        solvers: tuple = ("smoother", "filter"), overrides: tuple = (), sim_extra: dict | None = None,
        models: tuple = ("white", "markov"), reference: bool = True) -> dict:
    s = simulate(SimConfig(scenario=scenario, seed=seed, duration_s=duration, still_s=still, gnss_noise=noise,
                           **(sim_extra or {})))
    base = api.EstimatorConfig().with_overrides(list(overrides))
    if scenario == "biking":
        base = base.with_terms(contacts=False)
    row: dict = {"scenario": scenario, "seed": seed, "noise": noise, "duration_s": float(s.truth.t_s[-1]),
                 "set": list(overrides), "sim": dict(sim_extra or {})}
    t_fix, err = gnss_bound.session_error(s)
    m = GnssModel()
    b = gnss_bound.bound_rmse(err[:, :2], t_fix, m.sigma_hor_m, m.tau_pos_s if noise == "correlated" else 0.0)
    row["raw_h_m"] = b["raw_m"]
    row["bound_filter_m"], row["bound_smoother_m"] = b["filter_m"], b["smoother_m"]
    bh = gnss_bound.bound_rmse_heading(err[:, :2], t_fix, s.truth.gnss_antenna_p_L[:, :2], m.sigma_hor_m,
                                       m.tau_pos_s if noise == "correlated" else 0.0)
    row["bound_heading_filter_m"], row["bound_heading_smoother_m"] = bh["filter_m"], bh["smoother_m"]
    # the ideal estimator's heading (prior centred on the truth): positions alone, positions and
    # velocities with their true correlation, and the velocities taken as white
    row["bound_heading"] = gnss_bound.heading_bounds(s, m, noise)
    for solver in solvers:
        for model in models:
            cfg = base.replace(solver=solver).with_overrides([f"gnss.error_model={model}"])
            t0 = time.perf_counter()
            est = api.estimate(s, cfg)
            row[f"{solver}_{model}"] = {**_metrics(est, s), "time_s": time.perf_counter() - t0}
    if scenario == "walking" and "smoother" in solvers and reference:
        est = api.estimate(s, base.with_terms(gnss_position=False, gnss_velocity=False))
        row["smoother_no_gnss"] = _metrics(est, s)
        # the ideal estimator with the prior centred where the contacts-only estimate's heading is
        # (the error of the prior's sources, magnetometer and N-pose, on this session)
        prior_err = row["smoother_no_gnss"]["heading_mean_deg"]
        row["bound_heading_prior_at_contacts"] = gnss_bound.heading_bounds(s, m, noise, prior_error_deg=prior_err)
    return row


KEYS = ("filter_white", "filter_markov", "smoother_white", "smoother_markov")


def _stats(v) -> str:
    v = np.asarray(v, dtype=float)
    return f"{np.median(v):.2f} / {v.max():.2f}" if len(v) else "-"


def summary(rows: list[dict]) -> str:
    md = ["# GNSS error model: white fixes vs Gauss-Markov error states", "",
          "Pelvis horizontal RMSE (m) per session; raw = the fixes against the true antenna; bound = relative "
          "track known exactly, only the error estimated (benchmarks/gnss_bound.py). Medians / worst over the seeds.", ""]
    groups = sorted({(r["scenario"], round(r["duration_s"]), r["noise"]) for r in rows})
    for scen, dur, noise in groups:
        rs = sorted([r for r in rows if (r["scenario"], round(r["duration_s"]), r["noise"]) == (scen, dur, noise)],
                    key=lambda r: r["seed"])
        ks = [k for k in KEYS if all(k in r for r in rs)]
        md += [f"## {scen}, {dur} s, {noise} GNSS ({len(rs)} seeds: {', '.join(str(r['seed']) for r in rs)})", "",
               "| seed | raw | bound F | bound S | " + " | ".join(k.replace("_", " ") for k in ks) +
               " | heading S white / markov / no GNSS (deg) |",
               "|---" * (4 + len(ks) + 1) + "|"]
        for r in rs:
            ng = f"{r['smoother_no_gnss']['heading_deg']:.2f}" if "smoother_no_gnss" in r else "-"
            hd = " / ".join(f"{r[k]['heading_deg']:.2f}" if k in r else "-" for k in ("smoother_white", "smoother_markov")) + f" / {ng}"
            md.append(f"| {r['seed']} | {r['raw_h_m']:.2f} | {r['bound_filter_m']:.2f} | {r['bound_smoother_m']:.2f} | "
                      + " | ".join(f"{r[k]['rmse_h_m']:.2f}" for k in ks) + f" | {hd} |")
        md += ["", "| estimate | RMSE median / worst (m) | / raw median / worst | / bound median / worst | below raw | "
               "vertical RMSE median (m) | markov better than white | time markov / white (median) |",
               "|---|---|---|---|---|---|---|---|"]
        md.append(f"| raw GNSS | {_stats([r['raw_h_m'] for r in rs])} | 1 | - | - | - | - | - |")
        md.append(f"| bound filter | {_stats([r['bound_filter_m'] for r in rs])} | "
                  f"{_stats([r['bound_filter_m'] / r['raw_h_m'] for r in rs])} | 1 | - | - | - | - |")
        md.append(f"| bound smoother | {_stats([r['bound_smoother_m'] for r in rs])} | "
                  f"{_stats([r['bound_smoother_m'] / r['raw_h_m'] for r in rs])} | 1 | - | - | - | - |")
        if all("bound_heading_filter_m" in r for r in rs):
            for sv in ("filter", "smoother"):
                md.append(f"| bound {sv}, heading unknown | {_stats([r[f'bound_heading_{sv}_m'] for r in rs])} | "
                          f"{_stats([r[f'bound_heading_{sv}_m'] / r['raw_h_m'] for r in rs])} | - | - | - | - | - |")
        for k in ks:
            solver, model = k.split("_")
            other = f"{solver}_white"
            pair = model == "markov" and all(other in r for r in rs)
            better = sum(r[k]["rmse_h_m"] < r[other]["rmse_h_m"] for r in rs) if pair else None
            tr = np.median([r[k]["time_s"] / r[other]["time_s"] for r in rs]) if pair else None
            md.append(f"| {solver} {model} | {_stats([r[k]['rmse_h_m'] for r in rs])} | "
                      f"{_stats([r[k]['rmse_h_m'] / r['raw_h_m'] for r in rs])} | "
                      f"{_stats([r[k]['rmse_h_m'] / r[f'bound_{solver}_m'] for r in rs])} | "
                      f"{sum(r[k]['rmse_h_m'] < r['raw_h_m'] for r in rs)}/{len(rs)} | "
                      f"{np.median([r[k]['rmse_v_m'] for r in rs]):.2f} | "
                      f"{'-' if better is None else f'{better}/{len(rs)}'} | {'-' if tr is None else f'{tr:.2f}'} |")
        if "smoother_no_gnss" in rs[0]:
            hv = lambda k: _stats([r[k]["heading_deg"] for r in rs]) if all(k in r for r in rs) else "-"  # noqa: E731
            md.append(f"\n- smoother heading RMSE median / worst (deg): white {hv('smoother_white')}, "
                      f"markov {hv('smoother_markov')}, contacts only {hv('smoother_no_gnss')}")
            if all("bound_heading" in r for r in rs):
                md += ["", "Heading (deg) of the smoother against the ideal estimator's (``gnss_bound.heading_bounds``: "
                       "positions and velocities with their true correlation; prior centred on the truth / on the "
                       "contacts-only heading); 'worse than contacts only' counts the seeds whose heading RMSE with "
                       "GNSS exceeds the contacts-only one.", "",
                       "| seed | contacts only | white | markov | ideal, prior at truth | ideal, prior at contacts-only | ideal sigma |",
                       "|---|---|---|---|---|---|---|"]
                for r in rs:
                    b, bc = r["bound_heading"], r.get("bound_heading_prior_at_contacts", {})
                    cell = lambda k: f"{r[k]['heading_deg']:.2f}" if k in r else "-"  # noqa: E731
                    md.append(f"| {r['seed']} | {cell('smoother_no_gnss')} | {cell('smoother_white')} | {cell('smoother_markov')} | "
                              f"{b['posvel_heading_smoother_deg']:.2f} | "
                              f"{abs(bc['posvel_heading_smoother_signed_deg']) if bc else float('nan'):.2f} | "
                              f"{b['posvel_heading_sigma_deg']:.2f} |")
                for k in ("smoother_white", "smoother_markov"):
                    if all(k in r for r in rs):
                        md.append(f"\n- {k.replace('_', ' ')} heading worse than contacts only on "
                                  f"{sum(r[k]['heading_deg'] > r['smoother_no_gnss']['heading_deg'] for r in rs)}/{len(rs)}")
        md.append("")
    return "\n".join(md)


def _with_heading_bound(r: dict) -> dict:
    """A row written before the heading-unknown bound existed gets it (the session is re-simulated)."""
    if "bound_heading_filter_m" not in r:
        s = simulate(SimConfig(scenario=r["scenario"], seed=r["seed"], duration_s=r["duration_s"], gnss_noise=r["noise"]))
        t_fix, err = gnss_bound.session_error(s)
        m = GnssModel()
        bh = gnss_bound.bound_rmse_heading(err[:, :2], t_fix, s.truth.gnss_antenna_p_L[:, :2], m.sigma_hor_m,
                                           m.tau_pos_s if r["noise"] == "correlated" else 0.0)
        r["bound_heading_filter_m"], r["bound_heading_smoother_m"] = bh["filter_m"], bh["smoother_m"]
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--scenario", nargs="+", default=["walking", "biking"])
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--still", type=float, default=None)
    ap.add_argument("--noise", default="correlated")
    ap.add_argument("--solvers", nargs="+", default=["smoother", "filter"])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--path", default="straight")
    ap.add_argument("--height", type=float, default=1.80)
    ap.add_argument("--ideal-subject", action="store_true")
    ap.add_argument("--no-white", action="store_true")
    ap.add_argument("--no-reference", action="store_true", help="walking: skip the contacts-only estimate")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sim_extra = {}
    tag = "".join("_" + o.replace("=", "-") for o in args.overrides)
    if args.path != "straight":
        sim_extra["path"] = args.path
        tag += f"_{args.path}"
    if args.height != 1.80:
        sim_extra["height_m"] = args.height
        tag += f"_h{args.height:g}"
    if args.ideal_subject:
        sim_extra["ideal_subject"] = True
        tag += "_ideal"
    models = ("markov",) if args.no_white else ("white", "markov")
    for scen in args.scenario:
        dur = SimConfig(scenario=scen, duration_s=args.duration).duration
        path = out / f"gnss_error_{scen}_{dur:g}s_{args.noise}{tag}.jsonl"
        done = {json.loads(line)["seed"] for line in path.read_text().splitlines() if line.strip()} if path.exists() else set()
        for seed in args.seeds:
            if seed in done:
                continue
            r = run(scen, seed, args.duration, args.still, args.noise, tuple(args.solvers), tuple(args.overrides), sim_extra, models,
                    not args.no_reference)
            print(f"{scen} {dur:g} s seed {seed}: raw {r['raw_h_m']:.2f} bound F/S {r['bound_filter_m']:.2f}/{r['bound_smoother_m']:.2f} | "
                  + " | ".join(f"{k} {r[k]['rmse_h_m']:.2f}" for k in KEYS if k in r), flush=True)
            with path.open("a") as f:
                f.write(json.dumps(r) + "\n")
    md = []
    for p in sorted(out.glob("gnss_error_*.jsonl")):
        rows = [_with_heading_bound(json.loads(line)) for line in p.read_text().splitlines() if line.strip()]
        md += [f"<!-- {p.name} -->", f"`{p.name}`", "", summary(rows), ""]
    (out / "gnss_error.md").write_text("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
