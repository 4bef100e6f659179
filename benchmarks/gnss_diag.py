"""Why the Gauss-Markov error states do (not) help the smoother: the estimate against the truth.

    nice -n 19 python benchmarks/gnss_diag.py [--seeds 0 3 7] [--duration 80] [--still 20]
                                              [--set KEY=VALUE ...] [--ideal-subject] [--out benchmarks/out]

Per simulated walk (correlated default GNSS, the realistic subject) the smoother runs with
``gnss.error_model`` ``white`` and ``markov`` and without GNSS (contacts only). For each it
reports the pelvis horizontal error split into the parts that an offset, a heading and the rest
explain (least squares over the instants: ``d_k = c + psi J r_k + s r_k + rest_k``, r the true
track relative to its mean, J the 90-degree turn, s a scale), the signed heading error (mean and RMS over the
instants, pelvis), and under ``markov`` the estimated error states e_k against the
simulator's true error (interpolated onto the instants): their difference's RMS, its mean and
its heading-like part, and the correlation of e_hat with the truth. Each seed is appended to
``gnss_diag_<duration>s[_<set>].jsonl`` (resumable). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator import estimate as estimate_mod
from gnssmocap.models.rotations import heading_of, quat_to_matrix
from gnssmocap.sim import SimConfig, simulate

_spec = importlib.util.spec_from_file_location("gnss_bound", Path(__file__).with_name("gnss_bound.py"))
gnss_bound = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gnss_bound)


def decompose(d: np.ndarray, track: np.ndarray) -> dict:
    """Least-squares split of horizontal errors d (K, 2) into offset c, heading psi (rad) and
    scale s about the track's mean and the rest: d_k = c + psi J r_k + s r_k + rest_k with
    r_k = track_k - mean(track)."""
    r = track - track.mean(axis=0)
    Jr = np.stack([-r[:, 1], r[:, 0]], axis=1)
    A = np.zeros((2 * len(d), 4))
    A[0::2, 0] = 1.0
    A[1::2, 1] = 1.0
    A[0::2, 2], A[1::2, 2] = Jr[:, 0], Jr[:, 1]
    A[0::2, 3], A[1::2, 3] = r[:, 0], r[:, 1]
    sol, *_ = np.linalg.lstsq(A, d.reshape(-1), rcond=None)
    rest = d - (A @ sol).reshape(-1, 2)
    rms = lambda v: float(np.sqrt(np.mean(np.sum(v * v, axis=1))))  # noqa: E731
    return {"rmse_m": rms(d), "offset_m": float(np.hypot(*sol[:2])), "heading_fit_deg": math.degrees(sol[2]),
            "scale_pct": 100.0 * float(sol[3]), "rest_m": rms(rest)}


def _run(s, cfg, keep_x: bool):
    got = {}
    orig = estimate_mod.build_outputs

    def spy(layout, x, *a, **k):
        got["layout"], got["x"] = layout, np.array(x)
        return orig(layout, x, *a, **k)

    estimate_mod.build_outputs = spy
    try:
        est = api.estimate(s, cfg)
    finally:
        estimate_mod.build_outputs = orig
    return est, got


def diagnose(seed: int, duration: float, still: float, overrides: list[str], ideal: bool = False) -> dict:
    s = simulate(SimConfig(scenario="walking", seed=seed, duration_s=duration, still_s=still, ideal_subject=ideal))
    tr = s.truth
    base = api.EstimatorConfig().replace(solver="smoother").with_overrides(overrides)
    t_fix, err = gnss_bound.session_error(s)
    row = {"seed": seed, "duration_s": duration, "set": overrides, "ideal_subject": ideal,
           "raw_h_m": float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, 1))))}
    cases = {"white": base.with_overrides(["gnss.error_model=white"]),
             "markov": base.with_overrides(["gnss.error_model=markov"]),
             "no_gnss": base.with_terms(gnss_position=False, gnss_velocity=False)}
    for name, cfg in cases.items():
        est, got = _run(s, cfg, name == "markov")
        idx = np.clip(np.searchsorted(tr.t_s, est.t_s - 1e-9), 0, len(tr.t_s) - 1)
        p_true = tr.segments["pelvis"].p_L[idx]
        d = est.segments["pelvis"].p_L[:, :2] - p_true[:, :2]
        h = heading_of(quat_to_matrix(est.segments["pelvis"].q_L)) - heading_of(quat_to_matrix(tr.segments["pelvis"].q_L[idx]))
        h = np.degrees((h + np.pi) % (2 * np.pi) - np.pi)
        moving = est.t_s >= still
        res = {**decompose(d, p_true[:, :2]), "heading_mean_deg": float(np.mean(h)),
               "heading_rms_deg": float(np.sqrt(np.mean(h * h))), "heading_end_deg": float(h[-1]),
               "heading_moving_mean_deg": float(np.mean(h[moving])), "converged": bool(est.converged),
               "iterations": int(getattr(est.stats, "iterations", -1) or -1), "wall_s": float(est.stats.wall_s)}
        if name == "markov" and "layout" in got:
            e_hat = got["layout"].unpack(got["x"])["extras"]["gnss_err"]
            e_true = np.stack([np.interp(est.t_s, t_fix, err[:, i]) for i in range(3)], axis=1)
            de = e_hat[:, :2] - e_true[:, :2]
            res["e_err"] = decompose(de, p_true[:, :2])
            res["e_err_mean_m"] = de.mean(axis=0).tolist()
            res["e_true_rms_m"] = float(np.sqrt(np.mean(np.sum(e_true[:, :2] ** 2, 1))))
            res["e_hat_rms_m"] = float(np.sqrt(np.mean(np.sum(e_hat[:, :2] ** 2, 1))))
            res["e_corr"] = [float(np.corrcoef(e_hat[:, i], e_true[:, i])[0, 1]) for i in range(3)]
            res["e_vert_err_rms_m"] = float(np.sqrt(np.mean((e_hat[:, 2] - e_true[:, 2]) ** 2)))
        row[name] = res
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 3, 7])
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--still", type=float, default=20.0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--ideal-subject", action="store_true", help="the simulator's known-subject case")
    ap.add_argument("--out", default="benchmarks/out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = ("_" + "_".join(o.replace("=", "-") for o in args.overrides)) if args.overrides else ""
    tag += "_ideal" if args.ideal_subject else ""
    path = out / f"gnss_diag_{args.duration:g}s{tag}.jsonl"
    done = {json.loads(x)["seed"] for x in path.read_text().splitlines() if x.strip()} if path.exists() else set()
    for seed in args.seeds:
        if seed in done:
            continue
        r = diagnose(seed, args.duration, args.still, args.overrides, args.ideal_subject)
        print(json.dumps(r), flush=True)
        with path.open("a") as f:
            f.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
