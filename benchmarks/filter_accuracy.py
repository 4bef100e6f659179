"""The filter's accuracy on seeded walks: pelvis RMSE, heading, iterations, steps not converged.

    nice -n 19 python benchmarks/filter_accuracy.py [--seeds 0 1 ... 9] [--duration 30]
                 [--window 10] [--set KEY=VALUE ...] [--out benchmarks/out] [--name NAME]
                 [--variant NAME=KEY=VALUE,KEY=VALUE ...]

Simulates each walk (the default realistic subject, GNSS and contacts), runs the filter and
writes ``filter_accuracy_<name>.json`` with per seed the pelvis horizontal RMSE (m), the
heading RMSE (deg), the iterations summed over the steps, the steps not converged and those
stopped at the iteration cap (the real-time iteration's), the largest constraint violation left
and the median step CPU. ``--variant`` (repeatable): each seed's walk is estimated once per
variant (its ``--set`` assignments on top of the common ones), one after the other, so the
variants are compared on the same sessions in one run (a ``variant`` column; table in
``filter_accuracy_<name>.md``).
Uses the public API only, so the same script measures an older checkout (run it with that
checkout on PYTHONPATH) against this one: the step-cost changes must leave these figures
unchanged to round-off (docs/filter.md, "Cost of a step"). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--name", default="run")
    ap.add_argument("--variant", action="append", default=[], help="NAME=KEY=VALUE,KEY=VALUE (repeatable)")
    a = ap.parse_args()
    variants = []
    for v in a.variant or ["run="]:
        name, _, sets = v.partition("=")
        variants.append((name, [x for x in sets.split(",") if x]))
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for seed in a.seeds:
            sp = Path(td) / f"walk{seed}.h5"
            api.save_session(simulate(SimConfig(scenario="walking", seed=seed, duration_s=a.duration)), sp)
            s = api.load_session(sp)
            for vname, sets in variants:
                cfg = api.EstimatorConfig(solver="filter", window=a.window).with_overrides(a.overrides + sets)
                est = api.estimate(s, cfg)
                rp = Path(td) / f"fi{seed}.h5"
                api.save_result(est, rp, overwrite=True)
                m = api.evaluate(rp, truth=s)
                ex = est.stats.extra
                row = {"seed": seed, "variant": vname, "pelvis_rmse_h_m": m["pelvis_rmse_h_m"],
                       "heading_rmse_deg": m["heading_rmse_deg"], "iterations": int(est.stats.iterations),
                       "steps_not_converged": int(ex.get("steps_not_converged", -1)),
                       "steps_at_cap": int(ex.get("steps_at_cap", -1)), "max_violation": float(est.stats.max_violation),
                       "step_cpu_median_ms": float(ex.get("step_breakdown", {}).get("cpu_step_ms", [float("nan")])[0])}
                rows.append(row)
                print(json.dumps(row), flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"filter_accuracy_{a.name}.json").write_text(json.dumps({"duration_s": a.duration, "window": a.window,
                                                                     "overrides": a.overrides,
                                                                     "variants": {n: v for n, v in variants}, "runs": rows},
                                                                    indent=1))
    if len(variants) > 1:
        import numpy as np

        md = [f"# Filter accuracy: {a.name}", "", f"walks of {a.duration:g} s, seeds {a.seeds}, window {a.window}, "
              f"common overrides {a.overrides or 'none'}; per variant the median over the seeds (and the range)", "",
              "| variant | settings | pelvis RMSE h (m) | heading RMSE (deg) | iterations | not conv. | at cap | max viol. | step CPU ms |",
              "|---|---|---|---|---|---|---|---|---|"]
        for vname, sets in variants:
            rs = [r for r in rows if r["variant"] == vname]

            def med(k):
                v = np.array([r[k] for r in rs], float)
                return f"{np.median(v):.4g} ({v.min():.4g}-{v.max():.4g})"
            md.append(f"| {vname} | {', '.join(sets) or 'default'} | {med('pelvis_rmse_h_m')} | {med('heading_rmse_deg')} | "
                      f"{med('iterations')} | {sum(r['steps_not_converged'] for r in rs)} | {sum(r['steps_at_cap'] for r in rs)} | "
                      f"{max(r['max_violation'] for r in rs):.1e} | {med('step_cpu_median_ms')} |")
        md += ["", "Per seed: RMSE h (m) per variant", "", "| seed | " + " | ".join(n for n, _ in variants) + " |",
               "|---|" + "---|" * len(variants)]
        for seed in a.seeds:
            md.append(f"| {seed} | " + " | ".join(f"{r['pelvis_rmse_h_m']:.4f}" for n, _ in variants for r in rows
                                                  if r["seed"] == seed and r["variant"] == n) + " |")
        (out / f"filter_accuracy_{a.name}.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
