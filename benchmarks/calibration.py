"""Body calibration figures: segment lengths and mounts estimated from the data (docs/calibration.md).

    nice -n 10 python benchmarks/calibration.py [--seeds 0-9] [--duration 80] [--cases off,lengths,mounts,both,ideal]
                                                [--out benchmarks/out] [--real ../shared/data/real/imu]
                                                [--skip-sim] [--skip-real] [--fresh]
                                                [--gnss-noise correlated|white] [--set KEY=VALUE ...]

Per seed, one realistic simulated walk (``gnssmocap simulate --scenario walking --seed N``:
the subject's own lengths, an imperfect N-pose, no true mounts) estimated by the smoother
with the body calibration

* ``off``: Winter's lengths, the N-pose's mounts (today's default);
* ``lengths``: ``calibrate.lengths=on``;
* ``mounts``: ``calibrate.mounts=on``;
* ``both``: both on;

and the same seed with the ideal subject (``ideal``: ``--ideal-subject``, Winter's lengths, a
perfect N-pose, the true mounts given; calibration off), the reference of "pelvis RMSE within
5 % of the ideal-subject case". Reported per run: each calibrated length's error (against
``/truth/body``) and posterior sigma, knee/hip flexion, pelvis heading and position RMSE
(SPEC section 7 metrics, ``gnssmocap evaluate``; 3-D = sqrt(h^2 + v^2)), iterations, wall
time (build incl. any compile of generated code, solve, posterior covariance).

``--gnss-noise white`` simulates white GNSS errors instead of the simulator's default
Gauss-Markov ones (``gnssmocap simulate --gnss-noise``), which the estimator's default GNSS
model assumes; ``--set KEY=VALUE`` (repeatable) adds an estimator override to every case (e.g.
``gnss.error_model=markov``). Either writes its own files, ``calibration_<tag>.*`` with the tag
naming the noise and the overrides, so the default figures stay.

Resumable: every finished (seed, case) is one line of ``calibration.jsonl`` in the output
directory; a rerun skips those (``--fresh`` starts over). ``calibration.md`` / ``.json``
are rewritten from all lines after each run: medians and worst over the seeds.

Real recordings (Xsens Awinda trials of ipol_gait_voisard2023: pelvis + feet, no GNSS): the
estimated leg length (thigh + shank) with its posterior sigma beside the prior from the
stature, and any measured leg length the trial's JSON carries (none of the stored trials has
one: height, weight, age, gender only).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from gnssmocap import api

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_REAL = ROOT.parent / "shared" / "data" / "real" / "imu"
CASES = {
    "off": (False, []),
    "lengths": (False, ["calibrate.lengths=on", "calibrate.mounts=off"]),
    "mounts": (False, ["calibrate.lengths=off", "calibrate.mounts=on"]),
    "both": (False, ["calibrate.lengths=on", "calibrate.mounts=on"]),
    "ideal": (True, []),
}
METRICS = ("pelvis_rmse_h_m", "pelvis_rmse_v_m", "pelvis_rmse_3d_m", "heading_rmse_deg", "knee_flex_rmse_deg",
           "hip_flex_rmse_deg")
LENGTHS = ("thigh", "shank", "hip_separation")


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def run_case(seed: int, case: str, duration: float, tmp: Path, gnss_noise: str = "correlated",
             extra_sets: tuple[str, ...] = ()) -> dict:
    ideal, sets = CASES[case]
    sp = tmp / f"{'ideal' if ideal else 'realistic'}-{gnss_noise}-{seed}.h5"
    if not sp.exists():
        api.save_session(api.simulate(scenario="walking", seed=seed, duration_s=duration, ideal_subject=ideal,
                                      gnss_noise=gnss_noise), sp)
    s = api.load_session(sp)
    t0 = time.perf_counter()
    est = api.estimate(s, api.EstimatorConfig().with_overrides([*sets, *extra_sets]))
    wall = time.perf_counter() - t0
    rp = tmp / f"{seed}-{case}.h5"
    api.save_result(est, rp, overwrite=True)
    m = api.evaluate(rp, truth=s)
    r: dict = {"seed": seed, "case": case, **{k: m.get(k) for k in METRICS if k in m}}
    r["pelvis_rmse_3d_m"] = float(np.hypot(m["pelvis_rmse_h_m"], m["pelvis_rmse_v_m"]))
    st = est.stats
    c = st.extra.get("calibration") or {}
    r.update(converged=bool(est.converged), status=st.status, iterations=int(st.iterations), wall_s=wall,
             build_s=float(st.build_s), linear_algebra_s=float(st.t_linear_algebra_s),
             function_s=float(st.t_function_s), posterior_s=c.get("posterior_s"),
             compile_s=(st.extra.get("codegen") or {}).get("compile_s"),
             body_error_m={k: m["body_error_m"].get(f"{k}_m") for k in LENGTHS},
             truth_body_m={k: s.truth.body.get(f"{k}_m") for k in LENGTHS})
    if c:
        r["lengths"] = c.get("lengths", {})
        r["mounts_sigma_deg"] = {n: np.degrees(v["sigma_rad"]).tolist() for n, v in c.get("mounts", {}).items()}
        r["mounts_prior_sigma_deg"] = {n: np.degrees(v["prior_sigma_rad"]).tolist() for n, v in c.get("mounts", {}).items()
                                       if "prior_sigma_rad" in v}
    print(f"seed {seed} {case}: " + ", ".join(f"{k} {r[k]:.3f}" for k in METRICS)
          + " | length errors (cm) " + ", ".join(f"{k} {100 * v:+.2f}" for k, v in r["body_error_m"].items() if v is not None)
          + f" | {r['iterations']} it, {wall:.0f} s (build {r['build_s']:.0f}, posterior {r['posterior_s'] or 0:.0f})",
          flush=True)
    return r


def real_trials(data: Path) -> list[dict]:
    from gnssmocap.io.datasets.voisard import read_voisard_trial

    folder = data / "ipol_gait_voisard2023"
    rows = []
    if not folder.is_dir():
        return rows
    cal = CASES["both"][1]
    for js in sorted(folder.glob("*.json"), key=lambda p: [int(x) for x in p.stem.split("-")]):
        trial = read_voisard_trial(folder, js.stem)
        meta = json.loads(js.read_text())
        measured = {k: meta[k] for k in meta if "leg" in k.lower() or "length" in k.lower()}
        t0 = time.perf_counter()
        est = api.estimate(trial.session, api.EstimatorConfig(sensor_set="pelvis_feet").with_overrides(cal))
        c = est.stats.extra["calibration"]["lengths"]
        leg = c["thigh"]["estimate_m"] + c["shank"]["estimate_m"]
        leg0 = c["thigh"]["prior_m"] + c["shank"]["prior_m"]
        row = {"trial": js.stem, "height_m": trial.session.subject.height_m, "converged": bool(est.converged),
               "wall_s": time.perf_counter() - t0, "lengths": c, "leg_m": leg, "leg_prior_m": leg0,
               "measured": measured or None}
        rows.append(row)
        print(f"real {js.stem}: leg {leg:.3f} m (prior {leg0:.3f} m), thigh sigma {c['thigh']['sigma_m']:.4f} "
              f"(prior {c['thigh']['prior_sigma_m']:.4f}); measured in JSON: {measured or 'none'}", flush=True)
    return rows


def _stat(rows: list[dict], f) -> tuple[float, float]:
    """(median, worst = max) of f(row) over rows where it is defined."""
    vals = [v for v in (f(r) for r in rows) if v is not None and np.isfinite(v)]
    return (float(np.median(vals)), float(np.max(vals))) if vals else (float("nan"), float("nan"))


def _npose_tilt_deg(seed: int, duration: float) -> float:
    """The simulated subject's pelvis tilt while it held the N-pose (deg; ``sim.gait.NPoseError``)."""
    from gnssmocap.sim import SimConfig
    from gnssmocap.sim.simulate import subject

    return float(np.degrees(subject(SimConfig(scenario="walking", seed=seed, duration_s=duration))[1].pelvis_pitch))


def markdown(runs: list[dict], real: list[dict], machine: str, gnss_noise: str = "correlated",
             extra_sets: tuple[str, ...] = ()) -> str:
    seeds = sorted({r["seed"] for r in runs})
    L = ["# Body calibration (benchmarks/calibration.py)", "",
         f"Machine: {machine}; walking, seeds {seeds}; simulated GNSS errors {gnss_noise}; smoother defaults otherwise"
         + (f" except {', '.join(extra_sets)}" if extra_sets else "") + ". Realistic subject: own lengths, "
         "imperfect N-pose, mounts calibrated from it. Each cell: median over the seeds / worst seed.", ""]
    if runs:
        L += ["| case | seeds | pelvis RMSE h (m) | 3-D (m) | heading (deg) | knee flex (deg) | hip flex (deg) | "
              "\\|thigh err\\| (cm) | \\|shank err\\| (cm) | \\|hip sep. err\\| (cm) | iterations | wall (s) | posterior (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for case in CASES:
            rows = [r for r in runs if r["case"] == case]
            if not rows:
                continue
            cells = [_stat(rows, lambda r, k=k: r.get(k)) for k in ("pelvis_rmse_h_m", "pelvis_rmse_3d_m")]
            cells += [_stat(rows, lambda r, k=k: r.get(k)) for k in ("heading_rmse_deg", "knee_flex_rmse_deg", "hip_flex_rmse_deg")]
            errs = [_stat(rows, lambda r, k=k: None if case == "ideal" or r["body_error_m"].get(k) is None
                          else 100 * abs(r["body_error_m"][k])) for k in LENGTHS]
            it = _stat(rows, lambda r: r["iterations"])
            wall = _stat(rows, lambda r: r["wall_s"])
            post = _stat(rows, lambda r: r.get("posterior_s"))
            fmt = lambda c, d: f"{c[0]:.{d}f} / {c[1]:.{d}f}"  # noqa: E731
            L.append(f"| {case} | {len(rows)} | {fmt(cells[0], 3)} | {fmt(cells[1], 3)} | {fmt(cells[2], 2)} | "
                     f"{fmt(cells[3], 2)} | {fmt(cells[4], 2)} | " + " | ".join(fmt(e, 2) for e in errs)
                     + f" | {it[0]:.0f} | {fmt(wall, 0)} | {post[0]:.1f} |")
        by = {(r["seed"], r["case"]): r for r in runs}
        for case in ("off", "lengths", "mounts", "both"):
            ratio = [by[(s, case)]["pelvis_rmse_3d_m"] / by[(s, "ideal")]["pelvis_rmse_3d_m"] for s in seeds
                     if (s, case) in by and (s, "ideal") in by]
            if ratio:
                L.append(f"\nPelvis 3-D RMSE, {case} / ideal subject: median {np.median(ratio):.3f}, worst {np.max(ratio):.3f} "
                         f"(per seed {', '.join(f'{x:.3f}' for x in ratio)}).")
            wr = [by[(s, case)]["wall_s"] / by[(s, "off")]["wall_s"] for s in seeds if (s, case) in by and (s, "off") in by]
            if wr and case != "off":
                L.append(f"Wall time {case} / off: median {np.median(wr):.2f} (per seed {', '.join(f'{x:.2f}' for x in wr)}).")
        L += ["", "Per seed (off → both; ideal):", "",
              "| seed | knee flex (deg) | hip flex (deg) | N-pose pelvis tilt (deg) | heading (deg) | pelvis 3-D (m) | "
              "thigh / shank / hip sep. prior error (cm) | wall off / both (s) |",
              "|---|---|---|---|---|---|---|---|"]
        for s in seeds:
            o, b, i = by.get((s, "off")), by.get((s, "both")), by.get((s, "ideal"))
            if not (o and b):
                continue
            f = lambda k, d: f"{o[k]:.{d}f} → {b[k]:.{d}f}" + (f"; {i[k]:.{d}f}" if i else "")  # noqa: E731
            pe = " / ".join(f"{100 * o['body_error_m'][k]:+.2f}" for k in LENGTHS)
            L.append(f"| {s} | {f('knee_flex_rmse_deg', 2)} | {f('hip_flex_rmse_deg', 2)} | {_npose_tilt_deg(s, o['duration_s']):+.2f} | "
                     f"{f('heading_rmse_deg', 2)} | "
                     f"{f('pelvis_rmse_3d_m', 3)} | {pe} | {o['wall_s']:.0f} / {b['wall_s']:.0f} |")
        both = [r for r in runs if r["case"] == "both" and r.get("lengths")]
        if both:
            L += ["", "Posterior sigma of the calibrated lengths (median over seeds, cm): "
                  + ", ".join(f"{k} {100 * np.median([r['lengths'][k]['sigma_m'] for r in both]):.2f} "
                              f"(prior {100 * np.median([r['lengths'][k]['prior_sigma_m'] for r in both]):.2f})" for k in LENGTHS)]
    if real:
        L += ["", "## Awinda trials (pelvis + feet, no GNSS)", "",
              "| trial | height (m) | leg estimate (m) | prior (m) | thigh sigma / prior sigma | measured (trial JSON) |",
              "|---|---|---|---|---|---|"]
        for r in real:
            c = r["lengths"]["thigh"]
            L.append(f"| {r['trial']} | {r['height_m']:.2f} | {r['leg_m']:.3f} | {r['leg_prior_m']:.3f} | "
                     f"{c['sigma_m'] / c['prior_sigma_m']:.2f} | {r['measured'] or 'not given'} |")
    return "\n".join(L) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out")
    ap.add_argument("--real", type=Path, default=DEFAULT_REAL)
    ap.add_argument("--skip-sim", action="store_true")
    ap.add_argument("--skip-real", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="forget the finished runs of calibration.jsonl")
    ap.add_argument("--gnss-noise", default="correlated", choices=("correlated", "white"),
                    help="simulated GNSS errors (gnssmocap simulate --gnss-noise; default correlated)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="an estimator override added to every case (repeatable)")
    args = ap.parse_args()
    cases = [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        ap.error(f"--cases: unknown {bad}; choose from {list(CASES)}")
    args.out.mkdir(parents=True, exist_ok=True)
    sets = tuple(args.sets)
    tag = "_".join(([] if args.gnss_noise == "correlated" else [args.gnss_noise])
                   + [x.replace("=", "-").replace(".", "-") for x in sets])
    stem = "calibration" + (f"_{tag}" if tag else "")
    jl = args.out / f"{stem}.jsonl"
    if args.fresh and jl.exists():
        jl.unlink()
    machine = f"{platform.machine()} {platform.python_version()}"

    def load() -> list[dict]:
        if not jl.exists():
            return []
        rows = [json.loads(x) for x in jl.read_text().splitlines() if x.strip()]
        return [r for r in rows if r.get("duration_s") == args.duration]

    real = []
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_sim:
            for seed in _seeds(args.seeds):
                for case in cases:
                    if any(r["seed"] == seed and r["case"] == case for r in load()):
                        continue
                    row = run_case(seed, case, args.duration, Path(tmp), args.gnss_noise, sets)
                    row.update(duration_s=args.duration, gnss_noise=args.gnss_noise, sets=list(sets))
                    with jl.open("a") as f:
                        f.write(json.dumps(row, default=float) + "\n")
                    (args.out / f"{stem}.md").write_text(markdown(load(), real, machine, args.gnss_noise, sets))
    if not args.skip_real:
        real = real_trials(args.real)
        (args.out / "calibration_real.json").write_text(json.dumps(real, indent=1, default=float))
    elif (args.out / "calibration_real.json").exists():
        real = json.loads((args.out / "calibration_real.json").read_text())
    runs = load()
    (args.out / f"{stem}.json").write_text(json.dumps({"machine": machine, "duration_s": args.duration,
                                                       "gnss_noise": args.gnss_noise, "sets": list(sets), "runs": runs,
                                                       "real": real}, indent=1, default=float))
    (args.out / f"{stem}.md").write_text(markdown(runs, real, machine, args.gnss_noise, sets))
    print(markdown(runs, real, machine, args.gnss_noise, sets))


if __name__ == "__main__":
    main()
