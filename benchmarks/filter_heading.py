"""The filter's heading through the still-to-walking transition: error and reported sigma vs time.

    nice python benchmarks/filter_heading.py --seed 1 [--error-model white|markov] [--duration 80]
                                             [--still S] [--set KEY=VALUE ...] [--out benchmarks/out]

One simulated walk (correlated default GNSS, the realistic subject), the filter with the given
overrides (e.g. ``--set filter_heading_transport=true``, ``--set terms.gnss_position=false
--set terms.gnss_velocity=false`` for contacts only). Prints and writes
(``filter_heading_<seed>_<model>.json``) the pelvis heading error against the truth (deg), the
filter's reported heading sigma (deg) and the pelvis horizontal error (m) at a few instants,
with the session's pelvis horizontal RMSE, heading RMSE and the count of GNSS epochs the gate
rejected. Nothing is asserted (docs/gnss-error.md, "The filter's heading at the start of
walking").
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.metrics import pelvis_error_series
from gnssmocap.sim import SimConfig, simulate

TIMES_S = (1, 10, 19, 20, 21, 22, 23, 25, 27, 30, 35, 40, 50, 60, 70, 79)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--error-model", default="white", choices=("white", "markov"))
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--still", type=float, default=None)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--out", default="benchmarks/out")
    a = ap.parse_args()
    s = simulate(SimConfig(scenario="walking", seed=a.seed, duration_s=a.duration, still_s=a.still, gnss_noise="correlated"))
    cfg = api.EstimatorConfig(solver="filter").with_overrides([f"gnss.error_model={a.error_model}", *a.overrides])
    t0 = time.perf_counter()
    est = api.estimate(s, cfg)
    wall = time.perf_counter() - t0
    tr = s.truth
    e, h = pelvis_error_series(est.t_s, est.segments["pelvis"].p_L, est.segments["pelvis"].q_L, tr)
    d, h = e[:, :2], np.degrees(h)
    sig = np.degrees(np.sqrt(est.covariance["pelvis_heading_var_rad2"]))
    rows = []
    for t in TIMES_S:
        k = int(np.searchsorted(est.t_s, t))
        if k < len(h):
            rows.append({"t_s": float(est.t_s[k]), "heading_err_deg": float(h[k]), "heading_sigma_deg": float(sig[k]),
                         "pelvis_h_err_m": float(np.hypot(*d[k]))})
    res = {"seed": a.seed, "error_model": a.error_model, "overrides": a.overrides,
           "rmse_h_m": float(np.sqrt(np.mean(np.sum(d * d, 1)))), "heading_rmse_deg": float(np.sqrt(np.mean(h * h))),
           "gnss_rejected": int(len(est.gnss_rejected_k)) if getattr(est, "gnss_rejected_k", None) is not None else 0,
           "wall_s": wall, "rows": rows}
    print(f"seed {a.seed} {a.error_model} {a.overrides}: pelvis horizontal RMSE {res['rmse_h_m']:.2f} m, heading RMSE "
          f"{res['heading_rmse_deg']:.2f} deg, {res['gnss_rejected']} epochs rejected, {wall:.0f} s")
    for r in rows:
        print(f"  t {r['t_s']:5.1f} s  heading {r['heading_err_deg']:7.2f} deg  sigma {r['heading_sigma_deg']:5.2f} deg  "
              f"pelvis {r['pelvis_h_err_m']:5.2f} m")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "_".join([str(a.seed), a.error_model] + [o.replace("=", "-").replace(".", "-") for o in a.overrides])
    (out / f"filter_heading_{tag}.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
