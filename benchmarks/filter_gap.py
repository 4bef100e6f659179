"""How close can a causal estimator come to the smoother while biking?

    python benchmarks/filter_gap.py [--seeds 11 12 13] [--duration 70] [--window 10]
                                    [--noise white correlated:30 correlated:300] [--out benchmarks/out]
    nice -n 19 python benchmarks/filter_gap.py --seeds 0 1 ... 9 --duration 80 --noise correlated:30 \
        --error-models white markov [--ref-only]

With ``--error-models`` ours run once per ``gnss.error_model`` and every (noise, seed) is
appended to ``filter_gap_<duration>s.jsonl`` as it finishes (resumable: a done row is kept);
``--ref-only`` computes only the reference pair (seconds per seed), for the optimal pair's gap
on many seeds. Each row also holds the raw fixes' horizontal RMSE and the bound smoother of
``gnss_bound.py`` (relative track known, only the offset and the error estimated).

The thesis saw its filter and smoother "differing about 1 m at most" on a biking recording.
How far apart a causal estimate and a smoothed one must be is not a property of the estimator
alone: it is set by how much the *future* fixes tell about the present, i.e. by the GNSS error
process. This benchmark measures, per simulated biking session (GNSS, no contacts):

- ours: the horizontal distance between the filter's and the smoother's pelvis tracks (RMS and
  max over the processing instants; also after the first 10 s, where the filter has seen few
  fixes), and both estimators' pelvis RMSE;
- a linear-Gaussian reference on the *same* GNSS fixes (the session's own error realisation,
  added to the true antenna track): per horizontal axis, position, velocity and accelerometer
  bias driven by the true antenna acceleration plus white accelerometer noise at the suit's
  density (the IMU's information with perfect orientation: an optimistic IMU), a Kalman filter
  and its Rauch-Tung-Striebel smoother, at the suit's IMU rate. Two measurement models:
  ``white`` (the fixes' reported sigmas, as our estimators use them) and ``gm`` (the
  simulator's true first-order Gauss-Markov error processes as extra states: the correctly
  specified optimal filter/smoother pair). The ``gm`` gap is how far apart the best causal and
  the best non-causal estimate are on these fixes. It is not a lower bound on every pair's gap
  (a filter that ignored future-blind averaging, or a smoother that averaged less, could come
  closer), but a pair that differs by less is not the optimal pair: on these fixes a smaller
  gap is bought with a worse filter or a worse smoother.

Writes ``filter_gap.json`` and ``filter_gap.md``. Seeded; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.gnss_prep import choose_reference, geodetic_to_enu
from gnssmocap.sim import SimConfig, simulate
from gnssmocap.sim.config import GnssModel, MTW_AWINDA

G = 9.81
TRANSIENT_S = 10.0


def _noise(spec: str) -> tuple[str, GnssModel]:
    """'white' | 'correlated:TAU' -> (SimConfig.gnss_noise, GnssModel)."""
    if spec == "white":
        return "white", GnssModel()
    kind, _, tau = spec.partition(":")
    if kind != "correlated":
        raise SystemExit(f"--noise: unknown {spec!r} (white | correlated:TAU_S)")
    return "correlated", GnssModel(tau_pos_s=float(tau) if tau else GnssModel().tau_pos_s)


def _gap(a: np.ndarray, b: np.ndarray, t: np.ndarray, t0: float) -> dict:
    d = np.linalg.norm((a - b)[:, :2], axis=1)
    late = t >= t0 + TRANSIENT_S
    return {"rms_m": float(np.sqrt(np.mean(d * d))), "max_m": float(d.max()),
            "rms_after_10s_m": float(np.sqrt(np.mean(d[late] ** 2))), "max_after_10s_m": float(d[late].max())}


def _rmse_h(p: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((p - truth)[:, :2] ** 2, axis=1))))


def reference_pair(session, model: GnssModel, noise: str) -> dict:
    """Kalman filter + RTS smoother per horizontal axis on the session's fixes (module docstring).

    Returns {"t_s", "truth" (K, 2), "white": (filter, smoother), "gm": (filter, smoother)} with
    (K, 2) antenna tracks on the truth's sample grid.
    """
    tr = session.truth
    t = tr.t_s
    dt = float(np.median(np.diff(t)))
    x_true = tr.antenna_p_L[:, :2]
    # discrete truth, exactly consistent with the model below: v_k = (x_{k+1} - x_k) / dt
    v_true = np.vstack([np.diff(x_true, axis=0) / dt, np.zeros((1, 2))])
    a_true = np.vstack([np.diff(v_true, axis=0) / dt, np.zeros((1, 2))])
    rng = np.random.default_rng(0)
    q_a = MTW_AWINDA.acc_noise_ug_rthz * 1e-6 * G  # m/s^2/sqrt(Hz)
    b_acc = rng.normal(0.0, MTW_AWINDA.acc_bias_std_mps2, 2)
    a_meas = a_true + b_acc + rng.normal(0.0, q_a / np.sqrt(dt), a_true.shape)
    # the session's own GNSS error realisation, put onto the discrete truth at the epochs
    gn = session.gnss
    ref = choose_reference(session)
    fix_L = geodetic_to_enu(gn.lat_deg, gn.lon_deg, gn.height_m, ref)
    e_p = (fix_L - tr.gnss_antenna_p_L)[:, :2]
    e_v = (gn.vel_enu_mps - tr.gnss_antenna_v_L)[:, :2]
    ki = np.clip(np.searchsorted(t, tr.gnss_t_s - 1e-9), 0, len(t) - 1)
    meas = {int(k): i for i, k in enumerate(ki)}
    out = {"t_s": t, "truth": x_true}
    for kind in ("white", "gm"):
        if kind == "gm" and noise == "white":
            out[kind] = out["white"]
            continue
        gm = kind == "gm"
        n = 5 if gm else 3
        F = np.eye(n)
        F[0, 1] = dt
        F[1, 2] = -dt
        Q = np.zeros((n, n))
        Q[1, 1] = q_a**2 * dt
        Q[0, 0] = 1e-12
        Bv = np.zeros(n)
        Bv[1] = dt
        H = np.zeros((2, n))
        H[0, 0] = H[1, 1] = 1.0
        if gm:
            ap = np.exp(-dt / model.tau_pos_s)
            av = np.exp(-dt / model.tau_vel_s)
            F[3, 3], F[4, 4] = ap, av
            Q[3, 3] = model.sigma_hor_m**2 * (1 - ap * ap)
            Q[4, 4] = model.sigma_speed_mps**2 * (1 - av * av)
            H[0, 3] = H[1, 4] = 1.0
        tracks = []
        for axis in range(2):
            i0 = meas[min(meas)]
            m = np.zeros(n)
            m[0] = x_true[min(meas), axis] + e_p[i0, axis]
            m[1] = v_true[min(meas), axis] + e_v[i0, axis]
            P = np.diag([model.sigma_hor_m**2, model.sigma_speed_mps**2, 0.05**2] + ([model.sigma_hor_m**2, model.sigma_speed_mps**2] if gm else []))
            if gm:  # the first fix's error and the position are one unknown: start at the fix, correlated
                P[0, 3] = P[3, 0] = -model.sigma_hor_m**2 + 1e-4
                P[1, 4] = P[4, 1] = -model.sigma_speed_mps**2 + 1e-6
                P[0, 0] = P[3, 3] = model.sigma_hor_m**2
            K = len(t)
            mf = np.zeros((K, n))
            Pf = np.zeros((K, n, n))
            mp = np.zeros((K, n))
            Pp = np.zeros((K, n, n))
            for k in range(K):
                if k > 0:
                    m = F @ m + Bv * a_meas[k - 1, axis]
                    P = F @ P @ F.T + Q
                mp[k], Pp[k] = m, P
                if k in meas and k != min(meas):
                    i = meas[k]
                    y = np.array([x_true[k, axis] + e_p[i, axis], v_true[k, axis] + e_v[i, axis]])
                    R = np.diag([1e-4, 1e-6]) if gm else np.diag([gn.sigma_hor_m[i] ** 2, gn.sigma_speed_mps[i] ** 2])
                    S = H @ P @ H.T + R
                    Kg = np.linalg.solve(S, H @ P).T
                    m = m + Kg @ (y - H @ m)
                    P = P - Kg @ S @ Kg.T
                    P = 0.5 * (P + P.T)
                mf[k], Pf[k] = m, P
            ms = mf.copy()
            for k in range(K - 2, -1, -1):
                Gk = np.linalg.solve(Pp[k + 1], F @ Pf[k]).T
                ms[k] = mf[k] + Gk @ (ms[k + 1] - mp[k + 1])
            tracks.append((mf[:, 0], ms[:, 0]))
        out[kind] = (np.stack([tracks[0][0], tracks[1][0]], axis=1), np.stack([tracks[0][1], tracks[1][1]], axis=1))
    return out


def _bound(s, model: GnssModel, noise: str) -> dict:
    import importlib.util

    spec = importlib.util.spec_from_file_location("gnss_bound", Path(__file__).with_name("gnss_bound.py"))
    gb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gb)
    t_fix, err = gb.session_error(s)
    b = gb.bound_rmse(err[:, :2], t_fix, model.sigma_hor_m, model.tau_pos_s if noise == "correlated" else 0.0)
    return {"raw_h_m": b["raw_m"], "bound_filter_m": b["filter_m"], "bound_smoother_m": b["smoother_m"]}


def run_row(spec: str, seed: int, duration: float, window: int, error_models: tuple, ref_only: bool) -> dict:
    noise, model = _noise(spec)
    cfg = SimConfig(scenario="biking", seed=seed, duration_s=duration, gnss_noise=noise)
    s = simulate(replace(cfg, gnss=model))
    t_truth = s.truth.t_s
    ref = reference_pair(s, model, noise)
    row = {"noise": spec, "seed": seed, "duration_s": duration, **_bound(s, model, noise)}
    for kind in ("white", "gm"):
        f, sm_ = ref[kind]
        row[f"ref_{kind}"] = _gap(f, sm_, t_truth, float(t_truth[0]))
        row[f"ref_{kind}_filter_rmse_h_m"] = _rmse_h(f, ref["truth"])
        row[f"ref_{kind}_smoother_rmse_h_m"] = _rmse_h(sm_, ref["truth"])
    if ref_only:
        return row
    for em in error_models:
        ecfg = api.EstimatorConfig().with_terms(contacts=False)
        if em is not None:
            ecfg = ecfg.with_overrides([f"gnss.error_model={em}"])
        sm = api.estimate(s, ecfg)
        fi = api.estimate(s, ecfg.replace(solver="filter", window=window))
        t = sm.t_s
        idx = np.clip(np.searchsorted(t_truth, t - 1e-9), 0, len(t_truth) - 1)
        p_true = s.truth.segments["pelvis"].p_L[idx]
        key = "ours" if em is None else f"ours_{em}"
        row[key] = _gap(fi.segments["pelvis"].p_L, sm.segments["pelvis"].p_L, t, float(t[0]))
        row[f"{key}_filter_rmse_h_m"] = _rmse_h(fi.segments["pelvis"].p_L, p_true)
        row[f"{key}_smoother_rmse_h_m"] = _rmse_h(sm.segments["pelvis"].p_L, p_true)
        row[f"{key}_filter_converged"] = bool(fi.stats.converged)
    return row


def _f(r: dict, key: str) -> str:
    return f"{r[key]['rms_m']:.2f} / {r[key]['max_m']:.2f}" if key in r else "-"


def summary_many(rows: list[dict], models: tuple) -> list[str]:
    """The per-seed table of ``--error-models`` runs (the optimal pair beside ours)."""
    md = ["| noise | seed | raw | bound S | ref gm gap | ref gm filter / smoother RMSE | "
          + " | ".join(f"ours {m} gap | ours {m} filter / smoother RMSE" for m in models) + " |",
          "|---" * (6 + 2 * len(models)) + "|"]
    for r in rows:
        cells = [f"{r['raw_h_m']:.2f}", f"{r['bound_smoother_m']:.2f}", _f(r, "ref_gm"),
                 f"{r['ref_gm_filter_rmse_h_m']:.2f} / {r['ref_gm_smoother_rmse_h_m']:.2f}"]
        for m in models:
            k = f"ours_{m}"
            cells += [_f(r, k), f"{r[k + '_filter_rmse_h_m']:.2f} / {r[k + '_smoother_rmse_h_m']:.2f}" if k in r else "-"]
        md.append(f"| {r['noise']} | {r['seed']} | " + " | ".join(cells) + " |")
    md.append("")
    for spec in sorted({r["noise"] for r in rows}):
        sel = [r for r in rows if r["noise"] == spec]
        g = [r["ref_gm"]["rms_m"] for r in sel]
        md.append(f"- {spec} ({len(sel)} seeds): optimal pair's gap RMS median {np.median(g):.2f} m, min {np.min(g):.2f}, "
                  f"max {np.max(g):.2f}, above 1.0 m on {sum(x > 1.0 for x in g)}/{len(g)}; bound smoother / raw median "
                  f"{np.median([r['bound_smoother_m'] / r['raw_h_m'] for r in sel]):.2f}")
        for m in models:
            k = f"ours_{m}"
            got = [r for r in sel if k in r]
            if got:
                md.append(f"  - ours {m} ({len(got)} seeds): gap RMS median {np.median([r[k]['rms_m'] for r in got]):.2f} m, "
                          f"max {np.max([r[k]['rms_m'] for r in got]):.2f}; smoother / raw median "
                          f"{np.median([r[k + '_smoother_rmse_h_m'] / r['raw_h_m'] for r in got]):.2f}, smoother / bound median "
                          f"{np.median([r[k + '_smoother_rmse_h_m'] / r['bound_smoother_m'] for r in got]):.2f}")
    return md


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[11, 12, 13])
    ap.add_argument("--duration", type=float, default=70.0)
    ap.add_argument("--window", type=int, default=10)
    ap.add_argument("--noise", nargs="+", default=["white", "correlated:30", "correlated:300"])
    ap.add_argument("--error-models", nargs="+", default=None, help="white / markov: ours once per model, resumable jsonl")
    ap.add_argument("--ref-only", action="store_true", help="with --error-models: only the reference pair")
    ap.add_argument("--out", default="benchmarks/out")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.error_models:
        models = tuple(args.error_models)
        tag = "" if args.ref_only or models == ("white", "markov") else "_" + "-".join(models)
        path = out / f"filter_gap_{args.duration:g}s{'_ref' if args.ref_only else ''}{tag}.jsonl"
        rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.exists() else []
        done = {(r["noise"], r["seed"]) for r in rows}
        for spec in args.noise:
            for seed in args.seeds:
                if (spec, seed) in done:
                    continue
                r = run_row(spec, seed, args.duration, args.window, models, args.ref_only)
                rows.append(r)
                print(json.dumps(r), flush=True)
                with path.open("a") as f:
                    f.write(json.dumps(r) + "\n")
        md = [f"# Filter vs smoother while biking, {args.duration:g} s: ours by error model and the optimal pair", "",
              "Gap = horizontal distance between the filter's and the smoother's pelvis (ours) / antenna (reference), "
              "RMS / max (m); RMSE: pelvis horizontal against the truth (m).", ""] + summary_many(rows, models)
        (out / path.with_suffix(".md").name).write_text("\n".join(md) + "\n")
        return 0
    rows = []
    for spec in args.noise:
        noise, model = _noise(spec)
        for seed in args.seeds:
            r = run_row(spec, seed, args.duration, args.window, (None,), False)
            rows.append(r)
            ours = r["ours"]
            print(f"{spec:>15} seed {seed}: gap ours {ours['rms_m']:.2f}/{ours['max_m']:.2f} m, "
                  f"ref white {r['ref_white']['rms_m']:.2f}/{r['ref_white']['max_m']:.2f} m, "
                  f"ref gm {r['ref_gm']['rms_m']:.2f}/{r['ref_gm']['max_m']:.2f} m (RMS/max)", flush=True)
    (out / "filter_gap.json").write_text(json.dumps({"duration_s": args.duration, "window": args.window, "rows": rows}, indent=2))
    md = ["# Filter vs smoother while biking: our gap and the optimal linear-Gaussian pair's", "",
          f"biking {args.duration:g} s, GNSS, no contacts, filter window {args.window}; horizontal pelvis (ours) / "
          "antenna (reference) distance between the filter and the smoother, RMS / max (m); "
          f"'>10 s': after the first {TRANSIENT_S:g} s. Reference: Kalman + RTS on the same fixes "
          "(white: reported sigmas as white noise; gm: the true Gauss-Markov error states, the optimal pair).", "",
          "| GNSS noise | seed | ours | ours >10 s | ref white | ref gm | ref gm >10 s | RMSE filter / smoother ours | ref gm |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        o, w, g = r["ours"], r["ref_white"], r["ref_gm"]
        md.append(f"| {r['noise']} | {r['seed']} | {o['rms_m']:.2f} / {o['max_m']:.2f} | {o['rms_after_10s_m']:.2f} / {o['max_after_10s_m']:.2f} | "
                  f"{w['rms_m']:.2f} / {w['max_m']:.2f} | {g['rms_m']:.2f} / {g['max_m']:.2f} | "
                  f"{g['rms_after_10s_m']:.2f} / {g['max_after_10s_m']:.2f} | "
                  f"{r['ours_filter_rmse_h_m']:.2f} / {r['ours_smoother_rmse_h_m']:.2f} | "
                  f"{r['ref_gm_filter_rmse_h_m']:.2f} / {r['ref_gm_smoother_rmse_h_m']:.2f} |")
    md.append("")
    for spec in args.noise:
        sel = [r for r in rows if r["noise"] == spec]
        med = {k: float(np.median([r[k]["rms_m"] for r in sel])) for k in ("ours", "ref_white", "ref_gm")}
        md.append(f"- {spec}: median gap RMS ours {med['ours']:.2f} m, reference white {med['ref_white']:.2f} m, "
                  f"reference gm (the optimal pair) {med['ref_gm']:.2f} m")
    (out / "filter_gap.md").write_text("\n".join(md) + "\n")
    print(f"wrote {out / 'filter_gap.json'} and {out / 'filter_gap.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
