"""One estimator variant on the real recordings: the x-io walks' loop closure and the Xsens
trials' legs and stance coverage, with ``--set``-style overrides of the default.

    python benchmarks/real_variants.py LABEL {all,xio,ipol} [OVERRIDE ...]
    python benchmarks/real_variants.py turn0.2 all sigmas.zero_velocity_turn_m=0.2
    python benchmarks/real_variants.py no-still-bias xio PP:gyro_bias_from_still=False

Appends one JSON line per recording to ``benchmarks/out/real_variants.jsonl`` and prints a
summary line: x-io final displacement 3-D / horizontal / vertical (m); per Xsens trial the six
legs (pelvis and both feet, out and back; 10 m each), how many are outside 10 +- 0.3 m, and the
stances with a zero-velocity update at the 10 Hz instants per foot. The same functions and
settings as ``benchmarks/real.py`` (smoother, the importer's clock, ``xio_drift``,
``leg_distances``, ``stance_agreement``). An override ``PP:FIELD=VALUE`` replaces a field of
the preprocessing configuration (``estimator.preprocess.PreprocessConfig``, e.g.
``gyro_bias_from_still``), which is not a user option: for experiments only.
``python benchmarks/real_variants.py --table`` prints the Markdown table of every line so far.
"""

from __future__ import annotations

import ast
import json
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402

OUT = real.ROOT / "benchmarks" / "out" / "real_variants.jsonl"


def _patch_preprocess(pp: dict) -> None:
    import gnssmocap.estimator.estimate as E

    orig = E.preprocess_config
    E.preprocess_config = lambda cfg, segs: replace(orig(cfg, segs), **pp)


def run(label: str, which: str, overrides: list[str]) -> None:
    pp = {k: ast.literal_eval(v) for k, v in (o[3:].split("=", 1) for o in overrides if o.startswith("PP:"))}
    ov = [o for o in overrides if not o.startswith("PP:")]
    if pp:
        _patch_preprocess(pp)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    out = OUT.open("a")
    data = real.DEFAULT_DATA
    if which in ("xio", "all"):
        for name in ("short_walk", "long_walk"):
            imp = real.import_imu(data / "xio_gait_tracking" / f"{name}.csv", "foot_r")
            r = real.xio_drift(imp.stream, overrides=ov)
            out.write(json.dumps({"label": label, "rec": name, "ov": overrides, **r}) + "\n")
            out.flush()
            print(f"{label} {name}: {r['drift_3d_m']:.3f} / {r['drift_h_m']:.3f} / {r['drift_v_m']:+.3f} "
                  f"converged={r['converged']}", flush=True)
    if which in ("ipol", "all"):
        from gnssmocap import api
        from gnssmocap.estimator.stance import detect_stance_samples, stance_agreement
        from gnssmocap.io.datasets.voisard import read_voisard_trial

        folder = data / "ipol_gait_voisard2023"
        for tr in ("1-1", "2-1", "10-1"):
            trial = read_voisard_trial(folder, tr)
            cfg = api.EstimatorConfig(sensor_set="pelvis_feet").with_overrides(ov)
            t0 = time.time()
            est = api.estimate(trial.session, cfg)
            legs = real.leg_distances(est, trial)
            cov = {f: {"samples": stance_agreement(trial.session.imus[f].t_s, detect_stance_samples(trial.session.imus[f], cfg.stance),
                                                   trial.swings_s[f], trial.trial_s).to_dict(),
                       "instants": stance_agreement(est.t_s, est.stance[f], trial.swings_s[f], trial.trial_s).to_dict()}
                   for f in ("foot_l", "foot_r")}
            errs = [abs(legs[s][k] - 10.0) for s in ("pelvis", "foot_l", "foot_r") for k in ("out_m", "back_m")]
            rec = {"label": label, "rec": tr, "ov": overrides, "legs": legs, "cov": cov, "converged": bool(est.converged),
                   "max_leg_err": max(errs), "n_out": int(sum(e > 0.3 for e in errs)), "mean_leg_err": float(np.mean(errs))}
            out.write(json.dumps(rec) + "\n")
            out.flush()
            c = " ".join(f"{f} {cov[f]['instants']['stances_with_zupt']}/{cov[f]['instants']['stances']} "
                         f"in-swing {cov[f]['instants']['flagged_in_swing']}" for f in cov)
            print(f"{label} {tr}: legs " + " ".join(f"{s} {legs[s]['out_m']:.2f}/{legs[s]['back_m']:.2f}" for s in legs)
                  + f" | outside 10+-0.3: {rec['n_out']}/6, max {rec['max_leg_err']:.2f} | {c} | {time.time() - t0:.0f} s",
                  flush=True)


def table() -> str:
    by: dict = {}
    for line in OUT.read_text().splitlines():
        r = json.loads(line)
        by.setdefault(r["label"], {})[r["rec"]] = r
    f = lambda d, k: f"{d[k]['drift_3d_m']:.3f} / {d[k]['drift_h_m']:.3f} / {d[k]['drift_v_m']:+.3f}" if k in d else ""  # noqa: E731
    g = lambda d, k: f"{d[k]['mean_leg_err']:.2f} / {d[k]['max_leg_err']:.2f} / {d[k]['n_out']}" if k in d else ""  # noqa: E731
    L = ["| variant | overrides | short_walk | long_walk | 1-1 | 2-1 | 10-1 |", "|---|---|---|---|---|---|---|"]
    for lab, d in by.items():
        ov = " ".join(f"`{o}`" for o in next(iter(d.values()))["ov"])
        L.append(f"| {lab} | {ov} | {f(d, 'short_walk')} | {f(d, 'long_walk')} | {g(d, '1-1')} | {g(d, '2-1')} | {g(d, '10-1')} |")
    return "\n".join(L)


def main() -> int:
    warnings.simplefilter("ignore")
    if sys.argv[1:] == ["--table"]:
        print(table())
        return 0
    if len(sys.argv) < 3 or sys.argv[2] not in ("all", "xio", "ipol"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    run(sys.argv[1], sys.argv[2], sys.argv[3:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
