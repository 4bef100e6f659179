"""The zero-velocity variants on simulated walks (full suit with GNSS, smoother).

    python benchmarks/foot_terms_sim.py SEEDS DURATION {rolling,flat} [VARIANT|VARIANT...]
    python benchmarks/foot_terms_sim.py 0,1,2,3,4,5,6,7,8,9 40 rolling

Per seed: ``SimConfig(scenario="walking", seed, duration_s, rolling_feet)`` (realistic default
subject), then each variant (``VARIANTS``: ``--set`` overrides of the default) estimated and
scored by ``api.evaluate``, plus the foot track: the RMSE of each foot's segment position
relative to the pelvis against the truth's, mean of both feet. Appends JSON lines to
``benchmarks/out/foot_terms_sim.jsonl`` and prints one line per run; the medians over seeds
are in docs/foot-terms.md.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "out" / "foot_terms_sim.jsonl"
VARIANTS = {
    "constant sigma": ["sigmas.zero_velocity_turn_m=1e-9"],
    "turning sigma 0.1 (default)": [],
    "sensor point, constant sigma": ["sigmas.zero_velocity_turn_m=1e-9", 'terms.contact_point="sensor"'],
    "sensor point, turning sigma": ['terms.contact_point="sensor"'],
    "default": [],
    "before the foot's still-run bias and the restored weight shift": ["foot_bias_up_from_run=false",
                                                                        "stance.swing_restores_peeled=false"],
    "stance samples on": ['terms.stance_samples="penalty"'],
    "every stance on": ["stance.every_stance=true"],
    "impact guard on": ["stance.impact_guard=true"],
    "impact guard and every stance on": ["stance.impact_guard=true", "stance.every_stance=true"],
    "pivot test on": ["stance.pivot_gyr_radps=1.0"],
    "pivot test and every stance on": ["stance.pivot_gyr_radps=1.0", "stance.every_stance=true"],
    "pivot test and every stance off": ["stance.pivot_gyr_radps=0", "stance.every_stance=false"],
    "forefoot pivot at the toe tip": ['terms.forefoot_pivot="toe"'],
    "foot's bias about up without its still run's first 2 s": ["foot_bias_up_settle_s=2.0"],
    "foot's bias about up: its still run's first 2 s always left out (no settle test)": ['foot_bias_up_settle_rule="always"'],
    "stance samples on, uncovered intervals only": ['terms.stance_samples="penalty"', 'terms.stance_samples_where="uncovered"'],
}
KEYS = ("foot_track_rmse_m", "pelvis_rmse_h_m", "heading_rmse_deg", "knee_flex_rmse_deg", "hip_flex_rmse_deg")


def foot_track_rmse(est, session) -> float:
    tr = session.truth
    out = []
    for f in ("foot_l", "foot_r"):
        rel_t = tr.segments[f].p_L - tr.segments["pelvis"].p_L
        ref = np.column_stack([np.interp(est.t_s, tr.t_s, rel_t[:, i]) for i in range(3)])
        d = est.segments[f].p_L - est.segments["pelvis"].p_L - ref
        out.append(float(np.sqrt(np.mean(np.sum(d * d, axis=1)))))
    return float(np.mean(out))


def main() -> int:
    warnings.simplefilter("ignore")
    if len(sys.argv) < 4 or sys.argv[3] not in ("rolling", "flat"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    seeds = [int(x) for x in sys.argv[1].split(",")]
    dur, rolling = float(sys.argv[2]), sys.argv[3] == "rolling"
    variants = VARIANTS if len(sys.argv) < 5 else {k: VARIANTS[k] for k in sys.argv[4].split("|")}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp())
    with OUT.open("a") as out:
        for seed in seeds:
            sp = tmp / "s.h5"
            api.save_session(simulate(SimConfig(scenario="walking", seed=seed, duration_s=dur, rolling_feet=rolling)), sp,
                             overwrite=True)
            s = api.load_session(sp)
            for label, ov in variants.items():
                t0 = time.time()
                est = api.estimate(s, api.EstimatorConfig().with_overrides(ov))
                rp = tmp / "r.h5"
                api.save_result(est, rp, overwrite=True)
                m = api.evaluate(rp, truth=s)
                m["foot_track_rmse_m"] = foot_track_rmse(est, s)
                rec = {"seed": seed, "duration_s": dur, "rolling": rolling, "variant": label, "converged": bool(est.converged),
                       **{k: m[k] for k in KEYS}}
                out.write(json.dumps(rec) + "\n")
                out.flush()
                print(seed, "rolling" if rolling else "flat", label, " ".join(f"{k}={m[k]:.4f}" for k in KEYS),
                      f"converged={est.converged} {time.time() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
