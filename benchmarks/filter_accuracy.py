"""The filter's accuracy on seeded walks: pelvis RMSE, heading, iterations, steps not converged.

    nice -n 19 python benchmarks/filter_accuracy.py [--seeds 0 1 ... 9] [--duration 30]
                 [--window 10] [--set KEY=VALUE ...] [--out benchmarks/out] [--name NAME]

Simulates each walk (the default realistic subject, GNSS and contacts), runs the filter and
writes ``filter_accuracy_<name>.json`` with per seed the pelvis horizontal RMSE (m), the
heading RMSE (deg), the IPOPT iterations summed over the steps and the steps not converged.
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
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for seed in a.seeds:
            sp = Path(td) / f"walk{seed}.h5"
            api.save_session(simulate(SimConfig(scenario="walking", seed=seed, duration_s=a.duration)), sp)
            s = api.load_session(sp)
            cfg = api.EstimatorConfig(solver="filter", window=a.window).with_overrides(a.overrides)
            est = api.estimate(s, cfg)
            rp = Path(td) / f"fi{seed}.h5"
            api.save_result(est, rp, overwrite=True)
            m = api.evaluate(rp, truth=s)
            row = {"seed": seed, "pelvis_rmse_h_m": m["pelvis_rmse_h_m"], "heading_rmse_deg": m["heading_rmse_deg"],
                   "iterations": int(est.stats.iterations),
                   "steps_not_converged": int(est.stats.extra.get("steps_not_converged", -1))}
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"filter_accuracy_{a.name}.json").write_text(json.dumps({"duration_s": a.duration, "window": a.window,
                                                                     "overrides": a.overrides, "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
