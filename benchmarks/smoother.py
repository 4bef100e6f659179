"""Accuracy and timing of the smoother on the thesis' scenarios.

    python benchmarks/smoother.py [--out benchmarks/out] [--repeats 3] [--skip-long]
    python benchmarks/smoother.py --scaling [--horizons 40,80,160,320] [--backends ipopt,gauss-newton] [--set KEY=VALUE ...]

Writes ``smoother.json`` and ``smoother.md`` into the output directory:
- accuracy: walking (white and correlated GNSS noise) with GNSS + contacts, contacts only and
  GNSS only; biking with and without GNSS; every metric of docs/metrics.md per row;
- the joint penalty sweep (sigma 1e-1 .. 1e-4 m) against the hard constraints;
- timing: the whole ``gnssmocap estimate`` command on the 80 s walking session (median of
  ``--repeats`` runs, construction / function evaluation / linear algebra split) and on a
  5-minute walking session, with the ratio of the two measured in the same run.
- ``--scaling`` (``scaling.json``, ``scaling.md``): the whole command on simulated walking
  sessions of each horizon, per backend: wall and CPU time, peak RSS (``wait4``'s
  ``ru_maxrss`` of the child), iterations and (Gauss-Newton backend) factorizations, medians of
  ``--repeats``; ratios to the 80 s row and the peak RSS per second of recording (the slope
  between the two longest horizons) from the same run; ``--set`` overrides go to every run
  (and into the file names: ``scaling-<overrides>.{json,md}``).
Seeds are fixed; the figures are medians where runs repeat. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate

KEYS = ("pelvis_rmse_h_m", "pelvis_rmse_v_m", "final_error_h_m", "displacement_drift_pct", "drift_pct",
        "heading_rmse_deg", "knee_flex_rmse_deg", "hip_flex_rmse_deg", "max_joint_gap_m", "raw_gnss_rmse_h_m",
        "iterations", "solve_wall_s", "converged")
CONFIGS = {
    "gnss+contacts": {},
    "contacts only": {"gnss_position": False, "gnss_velocity": False},
    "gnss only": {"contacts": False},
}


def _session(tmp: Path, name: str, **kw) -> tuple[Path, api.Session]:
    path = tmp / f"{name}.h5"
    api.save_session(simulate(SimConfig(**kw)), path, overwrite=True)
    return path, api.load_session(path)


def _run(session, cfg, tmp: Path, label: str) -> dict:
    est = api.estimate(session, cfg)
    rp = tmp / f"r-{label.replace(' ', '_').replace('+', '_')}.h5"
    api.save_result(est, rp, overwrite=True)
    m = api.evaluate(rp, truth=session)
    m = {k: m.get(k) for k in KEYS}
    m["build_s"] = est.stats.build_s
    m["t_function_s"] = est.stats.t_function_s
    m["t_linear_algebra_s"] = est.stats.t_linear_algebra_s
    return m


def accuracy(tmp: Path) -> list[dict]:
    rows = []
    for noise in ("white", "correlated"):
        _, s = _session(tmp, f"walk-{noise}", scenario="walking", seed=11, gnss_noise=noise)
        for label, terms in CONFIGS.items():
            m = _run(s, api.EstimatorConfig().with_terms(**terms), tmp, f"walk-{noise}-{label}")
            rows.append({"scenario": "walking", "gnss_noise": noise, "config": label, **m})
            print(f"walking {noise:10s} {label:14s} rmse_h {m['pelvis_rmse_h_m']:.2f} m (raw {m['raw_gnss_rmse_h_m']:.2f})", flush=True)
    _, s = _session(tmp, "bike", scenario="biking", seed=11)
    bike_cfgs = {"gnss (no contacts)": {"contacts": False},
                 "no gnss, no contacts": {"contacts": False, "gnss_position": False, "gnss_velocity": False}}
    for label, terms in bike_cfgs.items():
        m = _run(s, api.EstimatorConfig().with_terms(**terms), tmp, f"bike-{label}")
        rows.append({"scenario": "biking", "gnss_noise": "correlated", "config": label, **m})
        print(f"biking {label:22s} rmse_h {m['pelvis_rmse_h_m']:.2f} m (raw {m['raw_gnss_rmse_h_m']:.2f})", flush=True)
    return rows


def penalty_sweep(tmp: Path) -> list[dict]:
    _, s = _session(tmp, "walk-sweep", scenario="walking", seed=11)
    rows = [{"joints": "constraint", **_run(s, api.EstimatorConfig(), tmp, "sweep-hard")}]
    for sigma in (1e-1, 1e-2, 1e-3, 1e-4):
        cfg = api.EstimatorConfig().with_terms(joints="penalty").with_overrides([f"sigmas.joint_m={sigma}"])
        rows.append({"joints": f"penalty {sigma:g} m", **_run(s, cfg, tmp, f"sweep-{sigma:g}")})
        print(f"penalty {sigma:g}: gap {rows[-1]['max_joint_gap_m']:.2e} m", flush=True)
    return rows


def _cli_time(session_path: Path, out: Path) -> dict:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gnssmocap.cli", "estimate", str(session_path), "-o", str(out), "--force", "-q"],
                   check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r = api.load_result(out)
    return {"wall_s": wall, "build_s": r.stats["build_s"], "t_function_s": r.stats["t_function_s"],
            "t_linear_algebra_s": r.stats["t_linear_algebra_s"], "iterations": r.stats["iterations"],
            "n_x": r.stats["n_x"], "converged": r.converged}


def timing(tmp: Path, repeats: int, skip_long: bool) -> dict:
    p80, s80 = _session(tmp, "walk80", scenario="walking", seed=11)
    runs80 = [_cli_time(p80, tmp / "t80.h5") for _ in range(repeats)]
    out = {"walk_80s": runs80, "walk_80s_median_wall_s": statistics.median(r["wall_s"] for r in runs80)}
    print(f"80 s walking: median {out['walk_80s_median_wall_s']:.1f} s over {repeats} runs", flush=True)
    if not skip_long:
        p300, _ = _session(tmp, "walk300", scenario="walking", seed=11, duration_s=300.0)
        r300 = _cli_time(p300, tmp / "t300.h5")
        r80 = _cli_time(p80, tmp / "t80b.h5")  # the same run's 80 s figure for the ratio
        out["walk_300s"] = r300
        out["ratio_300_to_80"] = r300["wall_s"] / r80["wall_s"]
        out["instants_ratio"] = r300["n_x"] / r80["n_x"]
        print(f"300 s walking: {r300['wall_s']:.1f} s, ratio {out['ratio_300_to_80']:.2f} for {out['instants_ratio']:.2f}x the variables", flush=True)
    return out


def _child_run(cmd: list[str]) -> tuple[int, float, float, float]:
    """(exit status, wall s, CPU s (user + system), peak RSS MB) of one child process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, ru = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, time.perf_counter() - t0, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0


def scaling(tmp: Path, horizons: list[float], backends: list[str], repeats: int, scenario: str = "walking",
            sets: list[str] | None = None) -> dict:
    rows = []
    for T in horizons:
        path, _ = _session(tmp, f"{scenario}{T:g}", scenario=scenario, seed=11, duration_s=float(T))
        for be in backends:
            runs = []
            for _ in range(repeats):
                out = tmp / f"s{T:g}-{be}.h5"
                cmd = [sys.executable, "-m", "gnssmocap.cli", "estimate", str(path), "-o", str(out), "--force", "-q",
                       "--set", f"solver_options.backend={be}"]
                if scenario == "biking":
                    cmd.append("--no-contacts")
                for kv in sets or []:
                    cmd += ["--set", kv]
                rc, wall, cpu, rss = _child_run(cmd)
                r = api.load_result(out) if out.exists() else None
                runs.append({"exit": rc, "wall_s": wall, "cpu_s": cpu, "peak_rss_mb": rss,
                             "iterations": r.stats["iterations"] if r else None,
                             "factorizations": json.loads(r.stats.get("extra_json") or "{}").get("factorizations") if r else None,
                             "converged": bool(r.converged) if r else False})
            med = {k: statistics.median(x[k] for x in runs) for k in ("wall_s", "cpu_s", "peak_rss_mb")}
            row = {"scenario": scenario, "horizon_s": T, "backend": be, **med, "iterations": runs[-1]["iterations"],
                   "factorizations": runs[-1]["factorizations"], "converged": all(x["converged"] for x in runs), "runs": runs}
            rows.append(row)
            print(f"{scenario} {T:6g} s {be:12s} wall {med['wall_s']:7.1f} s cpu {med['cpu_s']:7.1f} s "
                  f"rss {med['peak_rss_mb']:7.0f} MB it {row['iterations']} conv {row['converged']}", flush=True)
    for be in backends:
        mine = [r for r in rows if r["backend"] == be]
        base = next((r for r in mine if r["horizon_s"] == 80), mine[0])
        for r in mine:
            r["wall_ratio_to_80s"] = r["wall_s"] / base["wall_s"]
            r["cpu_ratio_to_80s"] = r["cpu_s"] / base["cpu_s"]
        if len(mine) >= 2:
            a, b = mine[-2], mine[-1]
            r_slope = (b["peak_rss_mb"] - a["peak_rss_mb"]) / (b["horizon_s"] - a["horizon_s"])
            for r in mine:
                r["rss_mb_per_s"] = r_slope
    return {"rows": rows, "sets": list(sets or [])}


def _scaling_md(res: dict) -> str:
    lines = ["# Smoother scaling (whole `gnssmocap estimate` command, medians)", "",
             "| scenario | horizon s | backend | wall s | CPU s | peak RSS MB | iterations | factorizations | "
             "wall / 80 s | CPU / 80 s | RSS MB per s | converged |", "|" + "---|" * 12]
    for r in res["rows"]:
        lines.append(f"| {r['scenario']} | {r['horizon_s']:g} | {r['backend']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
                     f"{r['peak_rss_mb']:.0f} | {r['iterations']} | {r['factorizations'] or '-'} | "
                     f"{r.get('wall_ratio_to_80s', float('nan')):.2f} | {r.get('cpu_ratio_to_80s', float('nan')):.2f} | "
                     f"{r.get('rss_mb_per_s', float('nan')):.2f} | {r['converged']} |")
    return "\n".join(lines) + "\n"


def _md_table(rows: list[dict], first: list[str]) -> str:
    cols = first + [k for k in KEYS if k != "converged"] + ["converged"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append("-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-long", action="store_true", help="skip the 5-minute session")
    ap.add_argument("--only", choices=("accuracy", "sweep", "timing"), action="append")
    ap.add_argument("--scaling", action="store_true", help="only the scaling study (scaling.json / scaling.md)")
    ap.add_argument("--horizons", default="40,80,160,320", help="--scaling: session lengths in s")
    ap.add_argument("--backends", default="ipopt,gauss-newton", help="--scaling: solver backends")
    ap.add_argument("--scenario", default="walking", choices=("walking", "biking"), help="--scaling: scenario")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="--scaling: a configuration override")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.scaling:
        with tempfile.TemporaryDirectory() as td:
            res = scaling(Path(td), [float(h) for h in args.horizons.split(",")], args.backends.split(","),
                          args.repeats, args.scenario, args.set)
        stem = "scaling" if args.scenario == "walking" else f"scaling-{args.scenario}"
        if args.set:
            stem += "-" + "-".join(kv.split(".")[-1].replace("=", "_") for kv in args.set)
        (out / f"{stem}.json").write_text(json.dumps(res, indent=2, default=float))
        (out / f"{stem}.md").write_text(_scaling_md(res))
        print(f"wrote {out / (stem + '.json')} and {out / (stem + '.md')}")
        return 0
    res: dict = {}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if not args.only or "accuracy" in args.only:
            res["accuracy"] = accuracy(tmp)
        if not args.only or "sweep" in args.only:
            res["penalty_sweep"] = penalty_sweep(tmp)
        if not args.only or "timing" in args.only:
            res["timing"] = timing(tmp, args.repeats, args.skip_long)
    (out / "smoother.json").write_text(json.dumps(res, indent=2, default=float))
    md = ["# Smoother benchmark", ""]
    if "accuracy" in res:
        md += ["## Accuracy", "", _md_table(res["accuracy"], ["scenario", "gnss_noise", "config"]), ""]
    if "penalty_sweep" in res:
        md += ["## Joint penalty sweep", "", _md_table(res["penalty_sweep"], ["joints"]), ""]
    if "timing" in res:
        t = res["timing"]
        md += ["## Timing (whole `gnssmocap estimate` command)", ""]
        for r in t["walk_80s"]:
            md.append(f"- 80 s walking: {r['wall_s']:.1f} s (build {r['build_s']:.1f}, functions {r['t_function_s']:.1f}, "
                      f"linear algebra {r['t_linear_algebra_s']:.1f}), {r['iterations']} iterations, n_x {r['n_x']}")
        md.append(f"- median: {t['walk_80s_median_wall_s']:.1f} s")
        if "walk_300s" in t:
            r = t["walk_300s"]
            md.append(f"- 300 s walking: {r['wall_s']:.1f} s (build {r['build_s']:.1f}, functions {r['t_function_s']:.1f}, "
                      f"linear algebra {r['t_linear_algebra_s']:.1f}), {r['iterations']} iterations; ratio to 80 s "
                      f"{t['ratio_300_to_80']:.2f} for {t['instants_ratio']:.2f}x the variables")
    (out / "smoother.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out / 'smoother.json'} and {out / 'smoother.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
