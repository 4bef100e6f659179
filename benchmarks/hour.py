"""Hour-long sessions end to end: the windowed smoother on a simulated 1 h walk and 1 h ride.

    python benchmarks/hour.py [--dir /tmp/hour] [--scenarios walking,biking] [--duration 3600]
                              [--seed 1] [--set KEY=VALUE ...] [--parse-only]

For each scenario: the session ``DIR/<scenario><duration>.h5`` (simulated with ``gnssmocap
simulate --scenario S --duration D --seed N`` when absent; ~1.4 GB per hour, so DIR is never
the repository), then one child ``nice -n 10 /usr/bin/time -v gnssmocap estimate SESSION -o
RESULT [--set ...]`` (the default configuration unless ``--set``), its stderr in
``DIR/<scenario><duration>.log``. From that log: the wall time, CPU (user + system) and peak RSS
of ``/usr/bin/time``, the window solves (one progress line each: iterations, status, seconds,
a later sweep's prior step) and the later sweeps' skipped solves (``smoother_windows.resolve_tol``);
from the result file against the session's truth: the metrics of docs/metrics.md.
``--parse-only`` reads the logs and results of runs already made with the same command (the
runs take up to an hour each on a loaded 2-core machine) instead of running them again.

Writes ``hour.json`` and ``hour.md`` to ``--out`` (default benchmarks/out). Nothing is asserted;
the times depend on the machine's load, which the table states.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

_WINDOW = re.compile(r"^smoother: (?:(?P<label>[a-z]+(?: \d+)?) )?window (?P<w>\d+)/(?P<nw>\d+) \[(?P<a>[\d.]+), "
                     r"(?P<b>[\d.]+)\] s  (?P<it>\d+) iterations  (?P<status>\S+)  (?P<sec>[\d.]+) s")
_SKIP = re.compile(r"^smoother: (?:(?P<label>[a-z]+(?: \d+)?) )?window (?P<w>\d+)/(?P<nw>\d+) skipped: its priors "
                   r"moved by (?P<step>\S+) ")
_STEP = re.compile(r"prior step (?P<step>\S+)$")
_TIME = {"User time (seconds)": "user_s", "System time (seconds)": "sys_s",
         "Maximum resident set size (kbytes)": "max_rss_kb", "Exit status": "exit_status",
         "Elapsed (wall clock) time (h:mm:ss or m:ss)": "wall"}


def _seconds(hms: str) -> float:
    parts = [float(x) for x in hms.split(":")]
    s = 0.0
    for x in parts:
        s = 60 * s + x
    return s


def parse_log(text: str) -> dict:
    """Window solves and /usr/bin/time's figures from a run's stderr (progress lines and
    IPOPT's per-iteration lines may share a line through carriage returns)."""
    solves = []
    skipped = []
    timing: dict = {}
    for line in text.replace("\r", "\n").splitlines():
        m = _WINDOW.match(line.strip())
        if m:
            st = _STEP.search(line.strip())
            solves.append({"sweep": m["label"] or "", "window": int(m["w"]), "windows": int(m["nw"]),
                           "span_s": [float(m["a"]), float(m["b"])], "iterations": int(m["it"]),
                           "status": m["status"], "seconds": float(m["sec"]),
                           "prior_step": float(st["step"]) if st else None})
            continue
        m = _SKIP.match(line.strip())
        if m:  # a later sweep's window whose seam priors had not moved (smoother_windows.resolve_tol)
            skipped.append({"sweep": m["label"] or "", "window": int(m["w"]), "prior_step": float(m["step"])})
            continue
        key, _, val = line.strip().partition(": ")
        if key in _TIME:
            timing[_TIME[key]] = _seconds(val) if key.startswith("Elapsed") else float(val)
    out: dict = {"solves": solves, "skipped": skipped, "n_skipped": len(skipped), **timing}
    if "user_s" in timing:
        out["cpu_s"] = timing["user_s"] + timing["sys_s"]
    if "max_rss_kb" in timing:
        out["peak_rss_gb"] = timing["max_rss_kb"] / 1024**2
    if solves:
        its = [s["iterations"] for s in solves]
        out.update(n_solves=len(solves), windows=solves[0]["windows"], iterations_total=sum(its),
                   solve_wall_median_s=statistics.median(s["seconds"] for s in solves),
                   solves_wall_s=sum(s["seconds"] for s in solves), last_span_s=solves[-1]["span_s"],
                   last_sweep=solves[-1]["sweep"],
                   iterations_median=statistics.median(its), iterations_max=max(its),
                   all_solves_converged=all(s["status"].startswith(("Solve_Succeeded", "Solved_To_Acceptable"))
                                            for s in solves))
        firsts = {}
        for s in solves:  # the first sweep's solve of each window, then the later sweeps'
            firsts.setdefault(s["window"], s)
        later = [s for s in solves if firsts[s["window"]] is not s]
        out["first_sweep_iterations_median"] = statistics.median([s["iterations"] for s in firsts.values()])
        if later:
            out["later_sweeps_iterations_median"] = statistics.median([s["iterations"] for s in later])
            out["later_sweeps_iterations_max"] = max(s["iterations"] for s in later)
    return out


def run_one(scenario: str, a, d: Path) -> dict:
    session = d / f"{scenario}{a.duration:g}.h5"
    result = d / f"{scenario}{a.duration:g}-result.h5"
    log = d / f"{scenario}{a.duration:g}.log"
    if not session.exists() and not a.parse_only:
        subprocess.run(["gnssmocap", "simulate", "--scenario", scenario, "--duration", f"{a.duration:g}", "--seed",
                        str(a.seed), "-o", str(session)], check=True)
    cmd = ["nice", "-n", "10", "/usr/bin/time", "-v", "gnssmocap", "estimate", str(session), "-o", str(result),
           "--force"]
    for kv in a.set or []:
        cmd += ["--set", kv]
    if not a.parse_only:
        with open(log, "w") as fh:
            subprocess.run(cmd, stderr=fh, stdout=fh, check=False)
    row = {"scenario": scenario, "duration_s": a.duration, "seed": a.seed, "command": " ".join(cmd),
           "log": str(log), **parse_log(log.read_text() if log.exists() else "")}
    if result.exists() and session.exists():
        from gnssmocap import api

        m = api.evaluate(result, truth=session)
        row.update({k: m.get(k) for k in ("converged", "solver_status", "iterations", "pelvis_rmse_h_m",
                                          "pelvis_rmse_v_m", "final_error_h_m", "heading_rmse_deg",
                                          "knee_flex_rmse_deg", "hip_flex_rmse_deg", "raw_gnss_rmse_h_m",
                                          "distance_m")})
    return row


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dir", default="/tmp/hour", help="sessions, results and logs (not the repository)")
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--scenarios", default="walking,biking")
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--set", action="append", help="a configuration override for every estimate")
    ap.add_argument("--parse-only", action="store_true", help="read the logs and results of earlier runs")
    a = ap.parse_args()
    d = Path(a.dir)
    d.mkdir(parents=True, exist_ok=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    load_start = os.getloadavg()[0]
    rows = []
    for sc in a.scenarios.split(","):
        row = run_one(sc, a, d)
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "solves"}), flush=True)
    load = os.getloadavg()[0]
    (out / "hour.json").write_text(json.dumps({"load_at_start": load_start, "load_at_end": load, "rows": rows}, indent=1))
    lines = ["| session | windows / solves done (last) / skipped | wall | CPU (user+sys) | peak RSS | s per solve (median, wall) | "
             "iterations per solve: median / max (first sweep median, later median) | all converged | "
             "pelvis RMSE h / v | knee flex RMSE |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['scenario']} {r['duration_s']:g} s seed {r['seed']} | {r.get('windows', '-')} / {r.get('n_solves', '-')} "
            f"({r.get('last_sweep', '')} {r.get('last_span_s', '')}) / {r.get('n_skipped', 0)} | "
            f"{_f(r.get('wall'), '.0f')} s | {_f(r.get('cpu_s'), '.0f')} s | {_f(r.get('peak_rss_gb'), '.2f')} GB | "
            f"{_f(r.get('solve_wall_median_s'), '.0f')} s | "
            f"{r.get('iterations_median', '-')} / {r.get('iterations_max', '-')} ({r.get('first_sweep_iterations_median', '-')}, "
            f"{r.get('later_sweeps_iterations_median', '-')}) | {r.get('all_solves_converged', '-')} "
            f"(result: {r.get('converged', '-')}) | {_f(r.get('pelvis_rmse_h_m'), '.3f')} / "
            f"{_f(r.get('pelvis_rmse_v_m'), '.3f')} m | {_f(r.get('knee_flex_rmse_deg'), '.2f')} deg |")
    lines.append("")
    lines.append(f"load average (1 min) at the start {load_start:.1f} and when the table was written {load:.1f}; "
                 "commands in hour.json")
    (out / "hour.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
