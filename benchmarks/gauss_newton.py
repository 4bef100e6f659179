"""The Gauss-Newton (SQP) backend against IPOPT on the same sessions, in the same run.

    python benchmarks/gauss_newton.py [--out benchmarks/out] [--walk-seeds 0,1,2,3,4]
        [--bike-seeds 0] [--duration 80] [--filter-duration 30] [--window 10] [--skip-filter]

Writes ``gauss_newton.json`` and ``gauss_newton.md``: per session (80 s walks, GNSS +
contacts; 80 s bike rides, contacts off; default realistic subject, correlated GNSS) and per
backend, in-process ``api.estimate`` with the default configuration otherwise (generated code):
converged, status, iterations (and factorizations for the Gauss-Newton backend), objective,
its relative difference to IPOPT's, the largest sensor-position difference, wall and CPU
seconds of the estimate; the backends alternate per session, so a ratio compares runs under
the same load. With the filter (L = ``--window``) on a walk of ``--filter-duration`` s: the
median and p99 step latency (steady state) and the median iterations per step, per backend.
Seeds are fixed. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate

BACKENDS = ("ipopt", "gauss-newton")


def _run(session, sets: list[str]) -> tuple[object, float, float]:
    cfg = api.EstimatorConfig().with_overrides(sets)
    w0, c0 = time.perf_counter(), time.process_time()
    est = api.estimate(session, cfg)
    return est, time.perf_counter() - w0, time.process_time() - c0


def _smoother_row(name: str, session, sets: list[str]) -> dict:
    row: dict = {"session": name}
    ests = {}
    for b in BACKENDS:
        est, wall, cpu = _run(session, sets + [f"solver_options.backend={b}"])
        ests[b] = est
        row[b] = {"converged": bool(est.converged), "status": est.stats.status, "iterations": est.stats.iterations,
                  "factorizations": est.stats.extra.get("factorizations"), "cost": est.stats.cost,
                  "wall_s": wall, "cpu_s": cpu}
        print(name, b, json.dumps(row[b]), flush=True)
    a, g = ests["ipopt"], ests["gauss-newton"]
    row["cost_rel_diff"] = (g.stats.cost - a.stats.cost) / abs(a.stats.cost)
    row["max_position_diff_m"] = max(float(np.max(np.abs(a.sensors[k].p_L - g.sensors[k].p_L))) for k in a.sensors)
    row["wall_ratio_gn_to_ipopt"] = row["gauss-newton"]["wall_s"] / row["ipopt"]["wall_s"]
    return row


def _filter_row(session, window: int) -> dict:
    row: dict = {"window": window}
    for b in BACKENDS:
        est, wall, cpu = _run(session, ["solver=filter", f"window={window}", f"solver_options.backend={b}"])
        lat = np.asarray(est.step_latency_ms[window + 1:])
        row[b] = {"converged": bool(est.converged), "steps_not_converged": est.stats.extra.get("steps_not_converged"),
                  "median_iterations": est.stats.extra.get("median_iterations"),
                  "latency_median_ms": float(np.median(lat)), "latency_p99_ms": float(np.percentile(lat, 99)),
                  "wall_s": wall, "cpu_s": cpu}
        print("filter", b, json.dumps(row[b]), flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--walk-seeds", default="0,1,2,3,4")
    ap.add_argument("--bike-seeds", default="0")
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--filter-duration", type=float, default=30.0)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--skip-filter", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"smoother": [], "filter": None}
    seeds = lambda s: [int(v) for v in s.split(",") if v.strip()]  # noqa: E731

    def dump() -> None:
        (out / "gauss_newton.json").write_text(json.dumps(res, indent=1))
        lines = ["# Gauss-Newton (SQP) backend vs IPOPT (same run, alternating)", "",
                 "| session | IPOPT it | GN it (fact.) | objective rel. diff | max position diff m | IPOPT wall s | GN wall s | GN / IPOPT |",
                 "|---|---|---|---|---|---|---|---|"]
        for r in res["smoother"]:
            i, g = r["ipopt"], r["gauss-newton"]
            ok = lambda d: "" if d["converged"] else f" **{d['status']}**"  # noqa: E731
            lines.append(f"| {r['session']} | {i['iterations']}{ok(i)} | {g['iterations']} ({g['factorizations']}){ok(g)} | "
                         f"{r['cost_rel_diff']:.1e} | {r['max_position_diff_m']:.1e} | {i['wall_s']:.1f} | {g['wall_s']:.1f} | "
                         f"{r['wall_ratio_gn_to_ipopt']:.2f} |")
        f = res["filter"]
        if f:
            lines += ["", f"Filter, L = {f['window']}, walk {args.filter_duration:g} s:", "",
                      "| backend | median step ms | p99 ms | median iterations | steps not converged |", "|---|---|---|---|---|"]
            for b in BACKENDS:
                d = f[b]
                lines.append(f"| {b} | {d['latency_median_ms']:.1f} | {d['latency_p99_ms']:.1f} | {d['median_iterations']} | "
                             f"{d['steps_not_converged']} |")
        (out / "gauss_newton.md").write_text("\n".join(lines) + "\n")

    if not args.skip_filter:
        s = simulate(SimConfig(scenario="walking", seed=11, duration_s=args.filter_duration))
        res["filter"] = _filter_row(s, args.window)
        dump()
    for sd in seeds(args.walk_seeds):
        s = simulate(SimConfig(scenario="walking", seed=sd, duration_s=args.duration))
        res["smoother"].append(_smoother_row(f"walk {args.duration:g} s seed {sd}", s, []))
        dump()
    for sd in seeds(args.bike_seeds):
        s = simulate(SimConfig(scenario="biking", seed=sd, duration_s=args.duration))
        res["smoother"].append(_smoother_row(f"bike {args.duration:g} s seed {sd}", s, ["terms.contacts=false"]))
        dump()
    return 0


if __name__ == "__main__":
    sys.exit(main())
