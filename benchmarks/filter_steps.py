"""The filter step by step on one session: errors, IPOPT status, gate, arrival information, cost by term.

    nice python benchmarks/filter_steps.py SESSION.h5 [--from T0] [--to T1] [--every N]
                                          [--set KEY=VALUE ...] [--out benchmarks/out]

Runs the filter on a simulated session (it needs the truth) and records, per step: the pelvis
horizontal error (m) and heading error (deg) against the truth, the reported heading sigma
(deg), the window's IPOPT status and iterations, the GNSS gate's chi-square (steps with a new
fix; "REJ" when rejected), the arrival prior's information along the whole-body turn about the
vertical (``elimination.heading_direction``; 1/rad^2, "conditional" = u^T Lambda u) and the
window's cost by term at its solution. It wraps internal functions of the filter (``solve.run``,
``filter._innovation_chi2``, ``StepLinearization.eliminate``) to observe them, changes nothing
in the estimate, and asserts nothing (docs/filter.md, "The start of walking"). Prints the steps
between T0 and T1 and writes ``filter_steps_<name>.json`` with every step.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator import elimination as E
from gnssmocap.estimator import filter as F
from gnssmocap.estimator import solve as SV
from gnssmocap.estimator.metrics import pelvis_error_series


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session")
    ap.add_argument("--from", dest="t0", type=float, default=18.0)
    ap.add_argument("--to", dest="t1", type=float, default=26.0)
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--out", default="benchmarks/out")
    a = ap.parse_args()
    rec: dict = {"solve": [], "chi": {}, "arrival_heading_info": []}
    run0, chi0, elim0 = SV.run, F._innovation_chi2, E.StepLinearization.eliminate

    def run(solver, nlp, x0, p, **kw):
        kw["cost_terms"] = True
        x, lg, lx, st = run0(solver, nlp, x0, p, **kw)
        rec["solve"].append({"status": st.status, "iterations": int(st.iterations),
                             "cost_by_term": {k: float(v) for k, v in st.cost_by_term.items()}})
        return x, lg, lx, st

    def chi(prob, x0, p, local, P, gnss, k, sigmas=None):
        c = chi0(prob, x0, p, local, P, gnss, k, sigmas)
        rec["chi"][int(k)] = float(c)
        return c

    def elim(self, j, prior=None):
        out = elim0(self, j, prior)
        if j == 0 and not self.reverse:  # the next window's arrival prior
            lam, grad, A = self.information(j, prior)
            lm, _ = E.marginal_information(lam, A[:, : self.n0], self.n0, g=grad)
            u = E.heading_direction(self.layout, self.x[self.layout.step_idx(1)])
            u = np.concatenate([u, np.zeros(lm.shape[0] - len(u))])
            rec["arrival_heading_info"].append(float(u @ lm @ u))
        return out

    SV.run, F._innovation_chi2, E.StepLinearization.eliminate = run, chi, elim
    try:
        s = api.load_session(a.session)
        est = api.estimate(s, api.EstimatorConfig(solver="filter").with_overrides(a.overrides))
    finally:
        SV.run, F._innovation_chi2, E.StepLinearization.eliminate = run0, chi0, elim0
    tr = s.truth
    e, h = pelvis_error_series(est.t_s, est.segments["pelvis"].p_L, est.segments["pelvis"].q_L, tr)
    d, h = e[:, :2], np.degrees(h)
    sig = np.degrees(np.sqrt(est.covariance["pelvis_heading_var_rad2"]))
    K, sol, arr = len(est.t_s), rec["solve"], rec["arrival_heading_info"]
    off = K - len(sol)  # the first reported instant comes from the first window's solve
    rej = set(int(k) for k in est.gnss_rejected_k)
    steps = []
    for k in range(K):
        sv = sol[k - off] if k >= off else None
        steps.append({"t_s": float(est.t_s[k]), "pelvis_h_err_m": float(np.hypot(*d[k])), "heading_err_deg": float(h[k]),
                      "heading_sigma_deg": float(sig[k]), "status": sv["status"] if sv else None,
                      "iterations": sv["iterations"] if sv else None, "cost_by_term": sv["cost_by_term"] if sv else {},
                      "gate_chi2": rec["chi"].get(k), "gnss_rejected": k in rej,
                      "arrival_heading_info": arr[k - off] if 0 <= k - off < len(arr) else None})
    res = {"session": a.session, "overrides": a.overrides, "rmse_h_m": float(np.sqrt(np.mean(np.sum(d * d, 1)))),
           "heading_rmse_deg": float(np.sqrt(np.mean(h * h))), "gnss_rejected": len(rej),
           "steps_not_converged": int(est.stats.extra["steps_not_converged"]), "steps": steps}
    for k, st in enumerate(steps):
        if a.t0 <= st["t_s"] <= a.t1 and k % a.every == 0:
            top = sorted(st["cost_by_term"].items(), key=lambda kv: -abs(kv[1]))[:4]
            c = st["gate_chi2"]
            print(f"{st['t_s']:6.2f}  pelvis {st['pelvis_h_err_m']:5.2f} m  heading {st['heading_err_deg']:6.2f} "
                  f"(sigma {st['heading_sigma_deg']:4.2f}) deg  {(st['status'] or '')[:18]:18s} {st['iterations'] or 0:2d} it  "
                  f"chi2 {'' if c is None else f'{c:6.1f}':6s}{' REJ' if st['gnss_rejected'] else '    '}  "
                  f"arrival {st['arrival_heading_info'] or float('nan'):8.0f}/rad2  "
                  + " ".join(f"{n}={v:.1f}" for n, v in top))
    print(f"pelvis horizontal RMSE {res['rmse_h_m']:.2f} m, heading RMSE {res['heading_rmse_deg']:.2f} deg, "
          f"{res['gnss_rejected']} fixes rejected, {res['steps_not_converged']} steps not converged")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"filter_steps_{Path(a.session).stem}.json").write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
