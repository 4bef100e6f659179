"""Consistency of the filter's pelvis position covariance: seeded Monte-Carlo NEES.

    python benchmarks/filter_nees.py [--runs 20] [--duration 40] [--window 10] [--out benchmarks/out]
                                     [--noise white|correlated] [--error-model white|markov]
                                     [--set KEY=VALUE ...]

For each seed: simulate walking with *white* GNSS noise (the filter's noise model; with the
default correlated noise a white-noise filter is inconsistent by construction), run the
filter, and compute the NEES of the pelvis segment origin e^T P^-1 e at every instant from its
reported covariance. The average NEES over the runs at each instant is compared with the 95 %
chi-square interval for 3 x runs degrees of freedom divided by the runs. Writes
``filter_nees.json`` / ``filter_nees.md``. With ``--noise correlated --error-model markov`` the
filter models the correlated error (GNSS error states, docs/gnss-error.md) and must be
consistent on the default noise too: ``filter_nees_correlated_markov.json`` / ``.md``.
``--set`` passes estimator overrides (e.g. ``filter_calibrate_s=30``; they join the file names);
instants without a covariance (before the recursion starts at ``filter_calibrate_s``: NaN) are
left out of the average. Resumable: each run is appended to ``filter_nees<tag>_runs.jsonl``
and not run again; the summary covers the runs there (``--runs`` of them).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from gnssmocap import api
from gnssmocap.sim import SimConfig, simulate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/out")
    ap.add_argument("--noise", default="white", choices=("white", "correlated"))
    ap.add_argument("--error-model", default="white", choices=("white", "markov"))
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    args = ap.parse_args()
    tag = "" if (args.noise, args.error_model) == ("white", "white") else f"_{args.noise}_{args.error_model}"
    tag += "".join("_" + o.replace("=", "-").replace(".", "-") for o in args.overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # resumable: each run's NEES series is appended to a jsonl as it finishes, and a run already
    # there (same duration and window) is not run again
    runs_path = out / f"filter_nees{tag}_runs.jsonl"
    done = {}
    if runs_path.exists():
        for line in filter(str.strip, runs_path.read_text().splitlines()):
            r = json.loads(line)
            if (r["duration_s"], r["window"]) == (args.duration, args.window):
                done[r["seed"]] = np.array([np.nan if v is None else v for v in r["nees"]])
    nees = []
    with tempfile.TemporaryDirectory() as td:
        for seed in range(args.runs):
            if seed in done:
                nees.append(done[seed])
                continue
            path = Path(td) / f"w{seed}.h5"
            api.save_session(simulate(SimConfig(scenario="walking", seed=100 + seed, gnss_noise=args.noise,
                                                still_s=10.0, duration_s=args.duration)), path)
            s = api.load_session(path)
            est = api.estimate(s, api.EstimatorConfig(solver="filter", window=args.window).with_overrides(
                [f"gnss.error_model={args.error_model}", *args.overrides]))
            tr = s.truth
            idx = np.searchsorted(tr.t_s, est.t_s - 1e-9)
            e = est.segments["pelvis"].p_L - tr.segments["pelvis"].p_L[idx]
            P = est.covariance["pelvis_p_L"]
            ok = np.all(np.isfinite(P), axis=(1, 2))
            n = np.full(len(P), np.nan)
            n[ok] = np.einsum("ki,kij,kj->k", e[ok], np.linalg.inv(P[ok]), e[ok])
            nees.append(n)
            print(f"run {seed}: mean NEES {np.nanmean(n):.2f} over {int(ok.sum())} instants", flush=True)
            with runs_path.open("a") as f:
                f.write(json.dumps({"seed": seed, "duration_s": args.duration, "window": args.window,
                                    "nees": [None if not np.isfinite(v) else float(v) for v in n]}) + "\n")
    m = min(len(v) for v in nees)
    N = np.array([v[:m] for v in nees])  # runs x instants (NaN: no covariance at that instant)
    keep = np.all(np.isfinite(N), axis=0)
    N = N[:, keep]
    anees = N.mean(axis=0)
    M = N.shape[0]
    lo, hi = chi2.ppf(0.025, 3 * M) / M, chi2.ppf(0.975, 3 * M) / M
    res = {
        "runs": M,
        "instants": int(N.shape[1]),
        "anees_mean": float(anees.mean()),
        "anees_median": float(np.median(anees)),
        "interval_95": [float(lo), float(hi)],
        "share_of_instants_inside": float(np.mean((anees >= lo) & (anees <= hi))),
        "share_above": float(np.mean(anees > hi)),
        "expected": 3.0,
        "noise": args.noise,
        "error_model": args.error_model,
        "overrides": args.overrides,
    }
    (out / f"filter_nees{tag}.json").write_text(json.dumps(res, indent=2))
    (out / f"filter_nees{tag}.md").write_text(
        "# Filter NEES (pelvis position)\n\n"
        f"- {M} seeded runs x {res['instants']} instants, {args.noise} GNSS noise, error model {args.error_model}, "
        f"window {args.window}{', ' + ' '.join(args.overrides) if args.overrides else ''}\n"
        f"- average NEES over runs and instants {res['anees_mean']:.2f} (median over instants {res['anees_median']:.2f}; "
        f"expected 3); 95 % interval for the per-instant average [{lo:.2f}, {hi:.2f}]; "
        f"{100 * res['share_of_instants_inside']:.0f} % of instants inside, {100 * res['share_above']:.0f} % above\n")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
