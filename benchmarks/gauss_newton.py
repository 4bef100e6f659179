"""The Gauss-Newton backend's steps against IPOPT on the same sessions, in the same run.

    python benchmarks/gauss_newton.py [--out benchmarks/out] [--walk-seeds 0,1,2,3,4]
        [--bike-seeds 0] [--duration 80] [--filter-duration 30] [--window 10] [--skip-filter]
        [--variants ipopt,sqp,structured] [--repeats 1] [--cli]

Writes ``gauss_newton.json`` and ``gauss_newton.md``: per session (80 s walks, GNSS +
contacts; 80 s bike rides, contacts off; default realistic subject, correlated GNSS) and per
variant (``ipopt``; the Gauss-Newton backend's ``sqp``, ``structured`` and ``gauss-newton``
steps; ``structured-gn``: the structured step with ``solver_options.hessian=gauss-newton``),
in-process ``api.estimate`` with the default configuration otherwise (generated code):
converged, status, iterations (and factorizations for the Gauss-Newton backend), objective, its
relative difference to IPOPT's, the largest sensor-position difference, wall and CPU seconds of
the estimate, and the Gauss-Newton backend's time split (functions, factorizations, solves, the
line search's evaluations); the variants alternate per session (``--repeats``: medians of that
many alternating rounds), so a ratio compares runs under the same load. ``--cli``: each run is
the whole ``gnssmocap estimate`` command on the session written to a file (wall time of the
child, CPU from ``wait4``), the target's measure. With the filter (L = ``--window``) on a walk
of ``--filter-duration`` s: the median and p99 step latency (steady state) and the median
iterations per step, per variant. Seeds are fixed. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate

#: the compared variants: configuration overrides of each
VARIANTS = {
    "ipopt": ["solver_options.backend=ipopt"],
    "sqp": ["solver_options.backend=gauss-newton", "solver_options.gn_step=sqp"],
    "structured": ["solver_options.backend=gauss-newton", "solver_options.gn_step=structured"],
    "structured-gn": ["solver_options.backend=gauss-newton", "solver_options.gn_step=structured",
                      "solver_options.hessian=gauss-newton"],
    "gauss-newton": ["solver_options.backend=gauss-newton", "solver_options.gn_step=gauss-newton"],
}
GN_TIMES = ("t_factor_s", "t_solve_s", "t_line_search_s", "cpu_factor_s", "cpu_solve_s")


def _run(session, sets: list[str]) -> tuple[object, float, float]:
    cfg = api.EstimatorConfig().with_overrides(sets)
    w0, c0 = time.perf_counter(), time.process_time()
    est = api.estimate(session, cfg)
    return est, time.perf_counter() - w0, time.process_time() - c0


def _run_cli(path: Path, sets: list[str], tmp: Path) -> tuple[object, float, float]:
    """The whole ``gnssmocap estimate`` command (a child process): its wall and CPU seconds."""
    import os
    import subprocess

    out = tmp / "est.h5"
    cmd = [sys.executable, "-m", "gnssmocap.cli", "estimate", str(path), "-o", str(out), "--force", "-q"]
    for kv in sets:
        cmd += ["--set", kv]
    w0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - w0
    if os.waitstatus_to_exitcode(status) not in (0, 1, 3):
        raise RuntimeError(f"{' '.join(cmd)} exited with {os.waitstatus_to_exitcode(status)}")
    return _FromFile(api.load_result(out)), wall, ru.ru_utime + ru.ru_stime


class _FromFile:
    """The fields of an Estimate this benchmark reads, from a result file."""

    def __init__(self, r) -> None:
        from types import SimpleNamespace

        st = r.stats
        extra = json.loads(st.get("extra_json", "{}"))
        self.converged = r.converged
        self.stats = SimpleNamespace(status=r.status, iterations=int(st["iterations"]), cost=float(st["cost"]),
                                     t_function_s=float(st["t_function_s"]), extra=extra)
        self.sensors = {k: SimpleNamespace(p_L=d["p_L"]) for k, d in r.sensors.items()}


def _summary(est, wall: float, cpu: float) -> dict:
    st = est.stats
    d = {"converged": bool(est.converged), "status": st.status, "iterations": st.iterations,
         "factorizations": st.extra.get("factorizations"), "cost": st.cost, "wall_s": wall, "cpu_s": cpu,
         "t_function_s": st.t_function_s, "gn_step": st.extra.get("gn_step")}
    for k in GN_TIMES:
        if k in st.extra:
            d[k] = st.extra[k]
    return d


def _median_of(runs: list[dict]) -> dict:
    out = dict(runs[-1])
    for k in ("wall_s", "cpu_s", "t_function_s") + GN_TIMES:
        vals = [r[k] for r in runs if r.get(k) is not None]
        if vals:
            out[k] = float(np.median(vals))
    out["repeats"] = len(runs)
    return out


def _smoother_row(name: str, session, sets: list[str], variants, repeats: int, cli: Path | None) -> dict:
    row: dict = {"session": name}
    ests, runs = {}, {v: [] for v in variants}
    if cli is not None:
        path = cli / "session.h5"
        _write_session(session, path)
    for _ in range(repeats):
        for v in variants:  # alternating: each round runs every variant once
            if cli is not None:
                est, wall, cpu = _run_cli(path, sets + VARIANTS[v], cli)
            else:
                est, wall, cpu = _run(session, sets + VARIANTS[v])
            ests[v] = est
            runs[v].append(_summary(est, wall, cpu))
            print(name, v, json.dumps(runs[v][-1]), flush=True)
    ref = ests[variants[0]]
    for v in variants:
        row[v] = _median_of(runs[v])
        e = ests[v]
        row[v]["cost_rel_diff"] = (e.stats.cost - ref.stats.cost) / abs(ref.stats.cost)
        row[v]["max_position_diff_m"] = max(float(np.max(np.abs(ref.sensors[k].p_L - e.sensors[k].p_L))) for k in ref.sensors)
        row[v]["wall_ratio"] = row[v]["wall_s"] / row[variants[0]]["wall_s"]
        row[v]["cpu_ratio"] = row[v]["cpu_s"] / row[variants[0]]["cpu_s"]
    return row


def _write_session(session, path: Path) -> None:
    from gnssmocap.io.session_write import write_session

    write_session(session, path, overwrite=True)


def _filter_row(session, window: int, variants) -> dict:
    row: dict = {"window": window}
    for v in variants:
        est, wall, cpu = _run(session, ["solver=filter", f"window={window}"] + VARIANTS[v])
        lat = np.asarray(est.step_latency_ms[window + 1:])
        row[v] = {"converged": bool(est.converged), "steps_not_converged": est.stats.extra.get("steps_not_converged"),
                  "median_iterations": est.stats.extra.get("median_iterations"),
                  "latency_median_ms": float(np.median(lat)), "latency_p99_ms": float(np.percentile(lat, 99)),
                  "wall_s": wall, "cpu_s": cpu}
        bd = est.stats.extra.get("step_breakdown") or {}
        if bd.get("cpu_step_ms"):  # the step's CPU (median, mean, p99 ms): what a loaded machine's wall hides
            row[v]["cpu_step_ms"] = bd["cpu_step_ms"]
            row[v]["cpu_solve_ms"] = (bd.get("cpu_ms") or {}).get("solve")
        print("filter", v, json.dumps(row[v]), flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--walk-seeds", default="0,1,2,3,4")
    ap.add_argument("--bike-seeds", default="0")
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--filter-duration", type=float, default=30.0)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--skip-filter", action="store_true")
    ap.add_argument("--variants", default="ipopt,sqp,structured", help=f"comma-separated, of {', '.join(VARIANTS)}; the first is the reference")
    ap.add_argument("--repeats", type=int, default=1, help="alternating rounds per session (medians)")
    ap.add_argument("--cli", action="store_true", help="time the whole `gnssmocap estimate` command (child process)")
    ap.add_argument("--tag", default="", help="suffix of the output files' names")
    args = ap.parse_args()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v not in VARIANTS:
            print(f"error: --variants: unknown variant {v!r} (one of {', '.join(VARIANTS)})", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"variants": variants, "cli": bool(args.cli), "repeats": args.repeats, "smoother": [], "filter": None}
    seeds = lambda s: [int(v) for v in s.split(",") if v.strip()]  # noqa: E731
    stem = "gauss_newton" + (f"_{args.tag}" if args.tag else "")
    tmp = None
    if args.cli:
        import tempfile

        tmp = Path(tempfile.mkdtemp(prefix="gn_bench_"))

    def dump() -> None:
        (out / f"{stem}.json").write_text(json.dumps(res, indent=1))
        ref = variants[0]
        lines = [f"# Gauss-Newton backend's steps vs {ref} (same run, alternating; "
                 f"{'whole `gnssmocap estimate` command' if args.cli else 'in-process api.estimate'}, "
                 f"medians of {args.repeats})", "",
                 "| session | variant | converged | iterations (fact.) | objective rel. diff | max position diff m | wall s | CPU s | CPU ratio | functions s | factor s (CPU) | solve s (CPU) | line search s |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        f3 = lambda d, k: f"{d[k]:.2f}" if d.get(k) is not None else "-"  # noqa: E731
        for r in res["smoother"]:
            for v in variants:
                d = r[v]
                fact = f" ({d['factorizations']})" if d.get("factorizations") is not None else ""
                ok = "yes" if d["converged"] else f"**{d['status']}**"
                lines.append(f"| {r['session']} | {v} | {ok} | {d['iterations']}{fact} | {d['cost_rel_diff']:.1e} | "
                             f"{d['max_position_diff_m']:.1e} | {d['wall_s']:.1f} | {d['cpu_s']:.1f} | {d['cpu_ratio']:.2f} | "
                             f"{f3(d, 't_function_s')} | {f3(d, 't_factor_s')} ({f3(d, 'cpu_factor_s')}) | {f3(d, 't_solve_s')} ({f3(d, 'cpu_solve_s')}) | "
                             f"{f3(d, 't_line_search_s')} |")
        f = res["filter"]
        if f:
            lines += ["", f"Filter, L = {f['window']}, walk {args.filter_duration:g} s:", "",
                      "| variant | median step ms (wall) | p99 ms (wall) | step CPU median / p99 ms | median iterations | steps not converged | CPU s |",
                      "|---|---|---|---|---|---|---|"]
            for v in variants:
                d = f[v]
                c = d.get("cpu_step_ms")
                cs = f"{c[0]:.1f} / {c[2]:.1f}" if c else "-"
                lines.append(f"| {v} | {d['latency_median_ms']:.1f} | {d['latency_p99_ms']:.1f} | {cs} | {d['median_iterations']} | "
                             f"{d['steps_not_converged']} | {d['cpu_s']:.1f} |")
        (out / f"{stem}.md").write_text("\n".join(lines) + "\n")

    if not args.skip_filter:
        s = simulate(SimConfig(scenario="walking", seed=11, duration_s=args.filter_duration))
        res["filter"] = _filter_row(s, args.window, variants)
        dump()
    for sd in seeds(args.walk_seeds):
        s = simulate(SimConfig(scenario="walking", seed=sd, duration_s=args.duration))
        res["smoother"].append(_smoother_row(f"walk {args.duration:g} s seed {sd}", s, [], variants, args.repeats, tmp))
        dump()
    for sd in seeds(args.bike_seeds):
        s = simulate(SimConfig(scenario="biking", seed=sd, duration_s=args.duration))
        res["smoother"].append(_smoother_row(f"bike {args.duration:g} s seed {sd}", s, ["terms.contacts=false"], variants,
                                             args.repeats, tmp))
        dump()
    return 0


if __name__ == "__main__":
    sys.exit(main())
