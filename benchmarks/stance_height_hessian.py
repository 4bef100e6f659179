"""The smoother's stance-height Hessian: clipped in every pass against ``exact-final`` (clipped
first pass to ``solver_options.stance_height_switch_tol``, then the loss's exact Hessian).

    python benchmarks/stance_height_hessian.py [--seeds 0,1,...] [--duration 80] [--scenario walking]
        [--sessions a.h5,b.h5] [--out benchmarks/out]

In-process ``api.estimate`` per session, the two settings alternating which goes first; per run
the iterations of each pass, the objective, the CPU time of this process for the estimate
(``time.process_time``: exact on a loaded machine, unlike the wall), and the accuracy against
the simulated truth. Writes ``stance_height_hessian.{json,md}``. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate

SETTINGS = {"clipped": ["solver_options.stance_height_hessian=clipped"],
            "exact-final": ["solver_options.stance_height_hessian=exact-final"]}
KEYS = ("pelvis_rmse_h_m", "heading_rmse_deg", "knee_flex_rmse_deg", "hip_flex_rmse_deg")


def _one(session, label: str, sets: list[str], tmp: Path) -> tuple[dict, dict]:
    cfg = api.EstimatorConfig().with_overrides(sets) if sets else api.EstimatorConfig()
    t0 = time.process_time()
    est = api.estimate(session, cfg)
    cpu = time.process_time() - t0
    rp = tmp / f"r-{label}.h5"
    api.save_result(est, rp, overwrite=True)
    m = api.evaluate(rp, truth=session)
    row = {"iterations": est.stats.iterations, "passes": est.stats.extra.get("passes", [est.stats.iterations]),
           "cost": est.stats.cost, "converged": est.converged, "suspect": est.suspect, "cpu_s": cpu,
           "wall_s": est.stats.wall_s, **{k: m.get(k) for k in KEYS}}
    return row, {s: est.sensors[s].p_L for s in est.sensors}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3,4,5,6,7,8,9")
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--scenario", default="walking", choices=("walking", "biking"))
    ap.add_argument("--sessions", default="", help="session files instead of simulated seeds")
    ap.add_argument("--out", default="benchmarks/out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        items = ([(Path(p).stem, lambda p=p: api.load_session(p)) for p in args.sessions.split(",") if p] or
                 [(f"{args.scenario[0]}{s}", lambda s=s: simulate(SimConfig(scenario=args.scenario, seed=int(s),
                                                                              duration_s=args.duration)))
                  for s in args.seeds.split(",")])
        for i, (name, make) in enumerate(items):
            session = make()
            order = list(SETTINGS) if i % 2 == 0 else list(SETTINGS)[::-1]
            res, pos = {}, {}
            for label in order:
                res[label], pos[label] = _one(session, label, SETTINGS[label], tmp)
            a, b = res["clipped"], res["exact-final"]
            dp = max(float(np.abs(pos["clipped"][s] - pos["exact-final"][s]).max()) for s in pos["clipped"])
            row = {"session": name, "first": order[0], "clipped": a, "exact-final": b,
                   "cost_rel": (b["cost"] - a["cost"]) / abs(a["cost"]), "max_position_diff_m": dp}
            rows.append(row)
            print(f"{name}: iterations {a['iterations']} {a['passes']} -> {b['iterations']} {b['passes']}, CPU "
                  f"{a['cpu_s']:.1f} -> {b['cpu_s']:.1f} s, cost {row['cost_rel']:+.1e} rel, dp {dp:.1e} m, pelvis "
                  f"{a['pelvis_rmse_h_m']:.4f} -> {b['pelvis_rmse_h_m']:.4f} m", flush=True)
            (out / "stance_height_hessian.json").write_text(json.dumps({"rows": rows}, indent=1, default=float))
    md = ["# Stance-height Hessian: clipped vs exact-final (in-process api.estimate)", "",
          "| session | iterations clipped | exact-final | CPU s clipped | exact-final | objective rel. diff | "
          "max position diff m | pelvis RMSE h m | heading deg | knee deg | hip deg |", "|" + "---|" * 11]
    for r in rows:
        a, b = r["clipped"], r["exact-final"]
        md.append(f"| {r['session']} | {a['iterations']} {a['passes']} | {b['iterations']} {b['passes']} | "
                  f"{a['cpu_s']:.1f} | {b['cpu_s']:.1f} | {r['cost_rel']:+.1e} | {r['max_position_diff_m']:.1e} | "
                  + " | ".join(f"{a[k]:.4f} / {b[k]:.4f}" for k in KEYS) + " |")
    if rows:
        it_a = sum(r["clipped"]["iterations"] for r in rows)
        it_b = sum(r["exact-final"]["iterations"] for r in rows)
        ratio = statistics.median(r["exact-final"]["cpu_s"] / r["clipped"]["cpu_s"] for r in rows)
        md += ["", f"All: {it_a} -> {it_b} iterations; median CPU ratio exact-final / clipped {ratio:.2f}."]
    (out / "stance_height_hessian.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out / 'stance_height_hessian.json'} and {out / 'stance_height_hessian.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
