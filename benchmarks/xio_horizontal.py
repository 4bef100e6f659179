"""The x-io walks' horizontal closure error: where it comes from (one variant per call).

    python benchmarks/xio_horizontal.py LABEL [OVERRIDE ...]      # both walks, one variant
    python benchmarks/xio_horizontal.py default
    python benchmarks/xio_horizontal.py bias-rw-1e-2 sigmas.gyro_bias_rw_dps_rts=1e-2
    python benchmarks/xio_horizontal.py up+0.05 UP:0.05             # bias about up moved 0.05 deg/s
    python benchmarks/xio_horizontal.py --table

Runs the single-foot smoother (as ``benchmarks/real.py``'s ``xio_drift``: importer clock, no
GNSS, contacts) with ``--set``-style overrides on x-io short_walk and long_walk, and gaitmap's
RtsKalman (level_walking off; its track cached in ``benchmarks/out/xio_horizontal_gm_<rec>.npz``
after the first call), and decomposes each track's horizontal loop closure C = p_end - p_start
(a closed loop: C is the error) by which one-parameter error would close it:

- *heading drift*: the track's displacements rotated about the vertical by -b (t - t0), a
  constant gyro bias about up b (deg/s);
- *turn scale*: rotated by -k psi(t), psi the track's own heading change since the first stance
  (between stances' orientations, held in between): a scale error of the gyroscope about up (k in %);
- *length drift*: the displacements scaled by 1 + a (t - t0) (a in %/min);
- *lateral step*: every stride (between two of gaitmap's zero-velocity runs, as
  ``benchmarks/xio_strides.py``) gains c metres to its left.

For each: the fitted parameter and the closure left |C'| (m). A uniform scale and a constant
rotation leave a closed loop closed, so they cannot be the error. Stride by stride against
gaitmap's track (both cut at gaitmap's stances): the stride-direction difference accumulated over
the straight strides and over the turning ones (|turn| > 30 deg), the strides' length ratio, and
the mean gyro bias about up of ours. ``PP:FIELD=VALUE`` replaces a field of the preprocessing
configuration (as ``benchmarks/real_variants.py``); ``UPRUN:first|last|both|skip:S`` takes the foot's
bias prior mean about up from its whole first still run (the default before
``foot_bias_up_settle_s``), its last (after the walk), both, or the first without its first S seconds
(``skip:2`` = today's default); ``UP:X`` adds X deg/s to the foot's gyro-bias
linearisation point about up (the bias prior's mean): how far the estimate follows says how much
the data observe it. ``SPEC:S`` changes the imported stream first, S as ``benchmarks/xio_vertical.py``'s
stream specs (``shift:MS``, ``rotg:AXIS:DEG``, ``rota:AXIS:DEG``, ``scaleg:AXIS:REL``, ``scalea:AXIS:REL``).
Each line also carries the MAP cost at the optimum and the prior's mean about up (the still
run's, from the preprocessing log). One JSON line per walk appended to ``benchmarks/out/xio_horizontal.jsonl``.
"""

from __future__ import annotations

import ast
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402
import xio_strides  # noqa: E402

from gnssmocap.estimator.metrics import loop_closure_fits  # noqa: E402

OUT = real.ROOT / "benchmarks" / "out"
JSONL = OUT / "xio_horizontal.jsonl"
TURN_DEG = 30.0  # a stride turning more than this is a "turning" stride


def stance_heading(t: np.ndarray, R: np.ndarray, stance_t: np.ndarray) -> np.ndarray:
    """The track's heading change since its first stance (rad) at times t: the rotation about the
    vertical between consecutive stances' orientations (sensor-to-world R (n, 3, 3) at t; a foot
    in stance is near level, so these add up), summed, and held between stances."""
    k = np.clip(np.searchsorted(t, stance_t), 0, len(t) - 1)
    d = np.array([xio_strides._yaw_change(R[k[i]], R[k[i + 1]]) for i in range(len(k) - 1)])
    return np.interp(t, stance_t, np.concatenate([[0.0], np.cumsum(d)]))


def gaitmap_track(rec: str, stream) -> dict:
    path = OUT / f"xio_horizontal_gm_{rec}.npz"
    if not path.is_file():
        OUT.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            g = xio_strides.run_gaitmap(stream, Path(tmp))
        np.savez(path, **g)
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


def strides_vs_gaitmap(t, p, R, tg, pg, Rg, S) -> dict:
    """Stride by stride at gaitmap's stances S (sample ranges): ours (t, p, R at instants) against
    gaitmap's (tg, pg, Rg at samples)."""
    mid = ((S[:, 0] + S[:, 1]) // 2).astype(int)
    tm = tg[mid]
    k = np.clip(np.searchsorted(t, tm), 0, len(t) - 1)
    Po = np.array([[np.interp(x, t, p[:, j]) for j in range(2)] for x in tm])
    do, dg = np.diff(Po, axis=0), np.diff(pg[mid, :2], axis=0)
    Lo, Lg = np.linalg.norm(do, axis=1), np.linalg.norm(dg, axis=1)
    turn_g = np.array([xio_strides._yaw_change(Rg[mid[i]], Rg[mid[i + 1]]) for i in range(len(mid) - 1)])
    turn_o = np.array([xio_strides._yaw_change(R[k[i]], R[k[i + 1]]) for i in range(len(k) - 1)])
    dirs = xio_strides._wrap(np.arctan2(do[:, 1], do[:, 0]) - np.arctan2(dg[:, 1], dg[:, 0]))
    ddir = np.rad2deg(np.diff(np.unwrap(dirs)))  # change of the stride-direction difference, stride i-1 -> i
    turning = np.abs(np.rad2deg(turn_g[1:])) > TURN_DEG
    return {"strides": int(len(do)), "turning_strides": int(turning.sum()),
            "dir_diff_straight_deg": float(ddir[~turning].sum()), "dir_diff_turning_deg": float(ddir[turning].sum()),
            "dir_diff_total_deg": float(np.rad2deg(np.unwrap(dirs)[-1] - dirs[0])),
            "turn_diff_total_deg": float(np.rad2deg(turn_o.sum() - turn_g.sum())),
            "length_ratio_pct": float(100 * (Lo[1:].sum() / Lg[1:].sum() - 1)),
            "first_stride_mm": float(1e3 * (Lo[0] - Lg[0])),
            "length_diff_mm_range": [float(1e3 * (Lo - Lg)[1:].min()), float(1e3 * (Lo - Lg)[1:].max())],
            "stance_t_s": tm.tolist()}


def _stream_spec(st, spec: str):
    """The stream changed as ``benchmarks/xio_vertical.py``'s stream SPECs."""
    from dataclasses import replace

    import xio_vertical as xv

    kind, *a = spec.split(":")
    if kind == "shift":
        return xv.shift_gyro(st, float(a[0]) * 1e-3)
    if kind in ("rotg", "rota"):
        R = xv._rot(a[0], float(a[1]))
        return replace(st, gyr_S=st.gyr_S @ R.T) if kind == "rotg" else replace(st, acc_S=st.acc_S @ R.T)
    if kind in ("scaleg", "scalea"):
        sc = np.ones(3)
        sc[xv.AXES[a[0]]] += float(a[1])
        return replace(st, gyr_S=st.gyr_S * sc) if kind == "scaleg" else replace(st, acc_S=st.acc_S * sc)
    raise SystemExit(f"unknown stream spec {spec!r}")


def _patch_up_from_runs(which: str) -> None:
    """The foot's bias prior mean about up from its still runs: ``first`` (the default's whole
    first run), ``last`` (the last run, after the walk: a smoother may look ahead) or ``both``
    (their samples pooled); runs as the preprocessing finds still samples (``still_mask``), at
    least ``min_still_s`` long, ``still_margin_s`` inside motion."""
    import gnssmocap.estimator.preprocess as P
    from gnssmocap.estimator.alignment import still_mask

    def patched(bw, n, s, m, t, cfg, offset_s, t_from_s, log):
        tg, still = still_mask({n: s}, cfg.still, {n: offset_s})
        d = np.diff(np.r_[0, still.astype(np.int8), 0])
        runs = []
        for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)):
            ta = tg[a] + (cfg.still_margin_s if a > 0 else 0.0)
            tb = tg[b - 1] - (cfg.still_margin_s if b < len(tg) else 0.0)
            if tb - ta >= cfg.min_still_s:
                runs.append((ta, tb))
        if which.startswith("skip"):  # the first run without its first SKIP seconds (if >= min_still_s remain)
            skip = float(which.split(":")[1])
            r0 = [r for r in runs if r[1] > t_from_s][:1]
            pick = [(r0[0][0] + skip, r0[0][1])] if r0 and r0[0][1] - r0[0][0] - skip >= cfg.min_still_s else r0
        else:
            pick = {"first": runs[:1], "last": runs[-1:], "both": [runs[0], runs[-1]] if len(runs) > 1 else runs[:1]}[which]
        sel = np.zeros(len(t), bool)
        for ta, tb in pick:
            sel |= (t >= ta) & (t <= tb)
        up = np.mean(np.asarray(s.acc_S, float)[m], axis=0)
        up /= np.linalg.norm(up)
        w_up = float(np.mean(np.asarray(s.gyr_S, float)[sel], axis=0) @ up)
        log.append(f"gyro bias {n}: about up {np.rad2deg(w_up):+.3f} deg/s, the still runs "
                   + ", ".join(f"[{a:.3f}, {b:.3f}]" for a, b in pick) + f" s ({which})")
        return bw + (w_up - bw @ up) * up

    P._bias_up_from_run = patched


def _fmt(x: float | None) -> str:
    return "none" if x is None else f"{x:+.3f}"


def _prior_up(log: list[str]) -> float | None:
    """The foot's gyro-bias prior mean about up (deg/s) from the preprocessing log line."""
    import re

    for line in log:
        m = re.search(r"gyro bias \S+: about up ([+-][0-9.]+) deg/s", line)
        if m:
            return float(m.group(1))
    return None


def run(label: str, overrides: list[str]) -> None:
    from gnssmocap import api
    from gnssmocap.io.session import Session, Subject
    from gnssmocap.models.rotations import quat_to_matrix

    pp = {k: ast.literal_eval(v) for k, v in (o[3:].split("=", 1) for o in overrides if o.startswith("PP:"))}
    up = sum(float(o[3:]) for o in overrides if o.startswith("UP:"))
    specs = [o[5:] for o in overrides if o.startswith("SPEC:")]
    ov = [o for o in overrides if not o.startswith(("PP:", "UP:", "SPEC:", "UPRUN:"))]
    if pp:
        import real_variants

        real_variants._patch_preprocess(pp)
    uprun = [o[6:] for o in overrides if o.startswith("UPRUN:")]
    if uprun:
        _patch_up_from_runs(uprun[-1])
    if up:
        import gnssmocap.estimator.preprocess as P

        orig = P._bias_up_from_run

        def shifted(bw, n, s, m, *a, **kw):
            out = orig(bw, n, s, m, *a, **kw)
            g = np.mean(np.asarray(s.acc_S, float)[m], axis=0)
            return out + np.deg2rad(up) * g / np.linalg.norm(g)

        P._bias_up_from_run = shifted
    OUT.mkdir(parents=True, exist_ok=True)
    for rec in ("short_walk", "long_walk"):
        st = real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{rec}.csv", "foot_r").stream
        g = gaitmap_track(rec, st)  # on the stream as imported
        for spec in specs:
            st = _stream_spec(st, spec)
        t0 = time.perf_counter()
        est = api.estimate(Session(imus={"foot_r": st}, subject=Subject(height_m=real.XIO_HEIGHT_M)),
                           api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(ov))
        wall = time.perf_counter() - t0
        tr = est.sensors["foot_r"]
        R = quat_to_matrix(tr.q_L)
        S = xio_strides.stances_from_zupts(g["zupt"], float(g["rate_hz"]))
        Rg = quat_to_matrix(g["q_xyzw"][1:][:, [3, 0, 1, 2]])
        tg = st.t_s
        mids = tg[((S[:, 0] + S[:, 1]) // 2).astype(int)]
        ours = loop_closure_fits(est.t_s, tr.p_L, stance_heading(est.t_s, R, mids), mids)
        sub = slice(None, None, 10)  # gaitmap's 400 Hz track at 40 Hz: the fits need no more
        gm = loop_closure_fits(tg[sub], g["p"][sub], stance_heading(tg[sub], Rg[sub], mids), mids)
        vs = strides_vs_gaitmap(est.t_s, tr.p_L, R, tg, g["p"], Rg, S)
        bw = np.broadcast_to(tr.bw, tr.p_L.shape) if tr.bw is not None else np.zeros_like(tr.p_L)
        bw_up = float(np.rad2deg(np.mean(np.einsum("kij,kj->ki", R, bw)[:, 2])))
        rec_out = {"label": label, "rec": rec, "ov": overrides, "ours": ours, "gaitmap": gm, "vs_gaitmap": vs,
                   "bw_up_dps": bw_up, "drift_v_m": float(tr.p_L[-1, 2] - tr.p_L[0, 2]),
                   "drift_3d_m": float(np.linalg.norm(tr.p_L[-1] - tr.p_L[0])), "converged": bool(est.converged), "wall_s": wall,
                   "cost": float(est.stats.cost), "prior_up_dps": _prior_up(est.log)}
        with JSONL.open("a") as f:
            f.write(json.dumps(rec_out) + "\n")
        print(f"{label} {rec}: {rec_out['drift_3d_m']:.3f} / {ours['C_m']:.3f} / {rec_out['drift_v_m']:+.3f} m, bias about up "
              f"{bw_up:+.4f} deg/s (prior mean {_fmt(rec_out['prior_up_dps'])}), cost {rec_out['cost']:.2f}, converged {est.converged}, {wall:.0f} s", flush=True)
        for who, d in (("ours", ours), ("gaitmap", gm)):
            print(f"  {who:8s} |C| {d['C_m']:.3f} m, turn {d['turn_deg']:+.2f} deg | heading drift {d['heading_rate_dps']:+.4f} deg/s "
                  f"({d['heading_over_walk_deg']:+.2f} deg) leaves {d['heading_left_m']:.3f} | turn scale {d['turn_scale_pct']:+.3f} % "
                  f"leaves {d['turn_scale_left_m']:.3f} | length drift {d['length_drift_pct_per_min']:+.2f} %/min leaves "
                  f"{d['length_left_m']:.3f} | lateral step {d['lateral_step_mm']:+.1f} mm leaves {d['lateral_left_m']:.3f}")
        print(f"  vs gaitmap: {vs['strides']} strides ({vs['turning_strides']} turning); stride direction ours - gaitmap "
              f"{vs['dir_diff_total_deg']:+.2f} deg (straight strides {vs['dir_diff_straight_deg']:+.2f}, turning "
              f"{vs['dir_diff_turning_deg']:+.2f}); turn {vs['turn_diff_total_deg']:+.2f} deg; lengths {vs['length_ratio_pct']:+.2f} % "
              f"(range {vs['length_diff_mm_range'][0]:+.0f} .. {vs['length_diff_mm_range'][1]:+.0f} mm), first stride "
              f"{vs['first_stride_mm']:+.0f} mm", flush=True)


def table() -> str:
    rows = [json.loads(x) for x in JSONL.read_text().splitlines()]
    L = ["| variant | walk | 3-D / h / v (m) | bias up (deg/s) | heading drift to close (deg/s; left m) | turn scale (%; left) "
         "| length drift (%/min; left) | dir. vs gaitmap straight / turning (deg) | lengths vs gaitmap |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        o, v = r["ours"], r["vs_gaitmap"]
        L.append(f"| {r['label']} | {r['rec']} | {r['drift_3d_m']:.3f} / {o['C_m']:.3f} / {r['drift_v_m']:+.3f} | "
                 f"{r['bw_up_dps']:+.3f} | {o['heading_rate_dps']:+.4f}; {o['heading_left_m']:.3f} | "
                 f"{o['turn_scale_pct']:+.3f}; {o['turn_scale_left_m']:.3f} | {o['length_drift_pct_per_min']:+.2f}; "
                 f"{o['length_left_m']:.3f} | {v['dir_diff_straight_deg']:+.2f} / {v['dir_diff_turning_deg']:+.2f} | "
                 f"{v['length_ratio_pct']:+.2f} % |")
    return "\n".join(L)


def main() -> int:
    warnings.simplefilter("ignore")
    if sys.argv[1:] == ["--table"]:
        print(table())
        return 0
    if len(sys.argv) < 2 or sys.argv[1].startswith("-"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    run(sys.argv[1], sys.argv[2:])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
