"""The robust zero-velocity pass' gate: ``robust.contacts_gate`` = ``instant`` (each update at
``gate_prob``, the former test) against ``family`` (all N updates at once, Sidak; the default).

    python benchmarks/contacts_gate.py [--out benchmarks/out] [--seeds 0-9] [--duration 80] [--scenario walking]

Per seed: whether the least-squares solution started the robust pass (and its worst residual, from
the log), iterations per pass, process CPU seconds of the estimate, pelvis RMSE and knee flexion
RMSE against the truth, the largest sensor position difference between the two. A seed whose
per-update test finds nothing, or whose worst residual passes the family gate too, takes the same
path with both: it is estimated once. Writes ``contacts_gate.json`` / ``contacts_gate.md``.
The CPU figures are one run each on whatever load the machine has; the iterations are exact.
Nothing here is asserted (tests/test_contacts_gate.py holds the checks).
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.sim import SimConfig, simulate

TRIGGER = "zero-velocity instant(s) beyond the chi-square gate"


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def _one(session, gate: str, tmp: Path, tag: str) -> tuple[dict, dict]:
    cfg = EstimatorConfig().with_overrides([f"robust.contacts_gate={gate}"])
    t = time.process_time()
    est = api.estimate(session, cfg)
    cpu = time.process_time() - t
    rp = tmp / f"{tag}-{gate}.h5"
    api.save_result(est, rp, overwrite=True)
    m = api.evaluate(rp, truth=session)
    line = next((ln for ln in est.log if TRIGGER in ln), None)
    worst = re.search(r"worst (\S+) at ([\d.]+) s, chi2 (\d+)", line) if line else None
    row = {"gate": gate, "robust_pass": line is not None, "worst": worst.groups() if worst else None,
           "iterations": est.stats.iterations, "passes": est.stats.extra.get("passes"), "cpu_s": round(cpu, 1),
           "converged": est.converged, "cost": est.stats.cost,
           **{k: m.get(k) for k in ("pelvis_rmse_h_m", "pelvis_rmse_v_m", "knee_flex_rmse_deg")}}
    return row, {k: v.p_L for k, v in est.sensors.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--scenario", default="walking", choices=("walking", "biking"))
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for seed in _seeds(a.seeds):
            s = simulate(SimConfig(scenario=a.scenario, seed=seed, duration_s=a.duration))
            before, p_before = _one(s, "instant", tmp, f"s{seed}")
            if before["robust_pass"]:
                now, p_now = _one(s, "family", tmp, f"s{seed}")
                dp = max(float(np.abs(p_before[k] - p_now[k]).max()) for k in p_now)
            else:  # nothing beyond the per-update gate: nothing beyond the family gate either
                now, dp = dict(before, gate="family"), 0.0
            rows.append({"seed": seed, "instant": before, "family": now, "max_position_diff_m": dp})
            print(seed, before["iterations"], "->", now["iterations"], f"{dp:.3g} m", flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "contacts_gate.json").write_text(json.dumps({"scenario": a.scenario, "duration_s": a.duration,
                                                        "rows": rows}, indent=1))
    md = [f"# robust.contacts_gate: instant -> family ({a.scenario}, {a.duration:g} s)", "",
          "| seed | robust pass | worst (foot, s, chi2) | iterations (passes) | CPU s | pelvis RMSE h / v m | knee deg | max diff m |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b, n = r["instant"], r["family"]
        md.append(f"| {r['seed']} | {b['robust_pass']} -> {n['robust_pass']} | {b['worst']} | {b['iterations']} {b['passes']} -> "
                  f"{n['iterations']} {n['passes']} | {b['cpu_s']} -> {n['cpu_s']} | {b['pelvis_rmse_h_m']:.4f} / "
                  f"{b['pelvis_rmse_v_m']:.4f} -> {n['pelvis_rmse_h_m']:.4f} / {n['pelvis_rmse_v_m']:.4f} | "
                  f"{b['knee_flex_rmse_deg']:.3f} -> {n['knee_flex_rmse_deg']:.3f} | {r['max_position_diff_m']:.3g} |")
    md.append(f"| all | | | {sum(r['instant']['iterations'] for r in rows)} -> {sum(r['family']['iterations'] for r in rows)} | | | | |")
    (out / "contacts_gate.md").write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
