"""The x-io walks' vertical drift without the stance-height prior: the experiments that located it.

    python benchmarks/xio_vertical.py scan SPEC[,SPEC...] [--set OVERRIDE ...] [--tag TAG]
    python benchmarks/xio_vertical.py closure            # swing velocity closure vs gyro delay
    python benchmarks/xio_vertical.py sim-skew [DELAY_MS] # MAP cost and drift vs delay, simulated
    python benchmarks/xio_vertical.py ahrs --fusion-python PATH   # x-io's AHRS attitude vs ours
    python benchmarks/xio_vertical.py pivot-path          # how the forefoot pivot moves the height

``scan``: each SPEC changes the imported stream (importer clock, ``real.import_imu``) or the
model, then the single-foot smoother runs on short_walk and long_walk (``--set`` overrides, e.g.
``'terms.stance_height="off"'``) and prints the final displacement 3-D / horizontal / vertical
(m) and the MAP cost at the optimum (total and the dynamics term). SPECs:
``none``; ``shift:MS`` (the gyroscope advanced by MS ms against the accelerometer, by
interpolation: g'(t) = g(t + MS)); ``rotg:AXIS:DEG`` / ``rota:AXIS:DEG`` (the gyroscope /
accelerometer triad turned about a sensor axis); ``scaleg:AXIS:REL`` / ``scalea:AXIS:REL``
(one axis' scale by 1 + REL); ``erode:START_S:END_S`` (every stance run shorter than 1.5 s
shrunk by START_S after its start, heel-strike side, and END_S before its end, toe-off side);
``pivot:FRACTION`` (the rolling law's forefoot pivot at FRACTION of the foot length from the
heel: 1.0 = the toe tip, ``body.BALL_FRACTION`` = the ball of the foot).

``closure``: for every swing between two detected stance runs, the velocity increment
integrated from the last stance sample to the first of the next stance, in the sensor frame at
the first, has magnitude g (t_B - t_A) whatever the tilt and the heading (zero velocity at both
ends). Its rms misfit over the swings (with a constant accelerometer bias fitted to it) against a
gyroscope delay, on both walks and on a simulated 400-Hz rolling walk with a known delay.

``sim-skew``: a simulated 400-Hz rolling walk (loop, 40 s), foot_r alone, its gyroscope delayed
by DELAY_MS (default 4); the smoother with the stance-height prior off at corrections of 0-6 ms:
which correction the MAP cost prefers, and which one closes the vertical.

``ahrs``: x-io's own AHRS (Fusion, ``imufusion`` from PyPI in its own environment: ``python3 -m
venv V && V/bin/pip install imufusion numpy``; settings of x-io's Gait-Tracking script: gain 0.5,
acceleration rejection 10 deg, 5-s timeout) on the same stream; the tilt difference of its
attitude from ours (ours propagated from each 10-Hz instant with the gyroscope minus the
estimated bias) at the stride phases, and its regression on the angular rate (a lag).

``pivot-path``: the smoother with the stance-height prior off, forefoot pivot at the ball and
at the toe tip: their tilt difference at the strides' last stance instants, mid-stances and swing
instants; the vertical velocity at the last stance instant, the first swing instant and the next
stance's first instant (medians); the height gained per stride (mid-stance to mid-stance) and
over the walk, split into the intervals between two stance instants and the others.

Appends JSON lines to ``benchmarks/out/xio_vertical.jsonl``; the table is in docs/foot-terms.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402

from gnssmocap import api  # noqa: E402
from gnssmocap.estimator import stance as stance_mod  # noqa: E402
from gnssmocap.estimator.increments import interpolate_samples  # noqa: E402
from gnssmocap.estimator.stance import StanceConfig, detect_stance_samples, true_runs  # noqa: E402
from gnssmocap.io.session import ImuStream, Session, Subject  # noqa: E402
from gnssmocap.models import body  # noqa: E402
from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize, quat_to_matrix  # noqa: E402

OUT = real.ROOT / "benchmarks" / "out" / "xio_vertical.jsonl"
WALKS = ("short_walk", "long_walk")
AXES = {"x": 0, "y": 1, "z": 2}


def shift_gyro(st: ImuStream, dt_s: float) -> ImuStream:
    """The gyroscope advanced by dt_s against the accelerometer: g'(t) = g(t + dt_s) (linear)."""
    t = st.t_s
    return replace(st, gyr_S=np.stack([np.interp(t + dt_s, t, st.gyr_S[:, i]) for i in range(3)], 1))


def _rot(axis: str, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rv = np.zeros(3)
    rv[AXES[axis]] = np.radians(deg)
    return Rotation.from_rotvec(rv).as_matrix()


def _erode(e0: float, e1: float):
    orig = stance_mod.detect_stance_samples

    def patched(stream, cfg=None, min_stance_s=None):
        m = orig(stream, cfg, min_stance_s)
        t = np.asarray(stream.t_s)
        out = np.zeros_like(m)
        for a, b in zip(*true_runs(m)):
            out[a:b] = True if t[b - 1] - t[a] > 1.5 else (t[a:b] >= t[a] + e0) & (t[a:b] <= t[b - 1] - e1)
        return out

    return orig, patched


def _pivot(fraction: float):
    orig = body.BodyDimensions.sole_points

    def patched(self):
        d = dict(orig(self))
        d["ball"] = np.array([(fraction - 0.2) * self.foot_length_m, 0.0, -self.ankle_height_m])
        return d

    return orig, patched


def run_spec(st: ImuStream, spec: str, overrides: list[str]) -> dict:
    kind, *a = spec.split(":")
    undo = None
    if kind == "shift":
        st = shift_gyro(st, float(a[0]) * 1e-3)
    elif kind in ("rotg", "rota"):
        R = _rot(a[0], float(a[1]))
        st = replace(st, gyr_S=st.gyr_S @ R.T) if kind == "rotg" else replace(st, acc_S=st.acc_S @ R.T)
    elif kind in ("scaleg", "scalea"):
        s = np.ones(3)
        s[AXES[a[0]]] += float(a[1])
        st = replace(st, gyr_S=st.gyr_S * s) if kind == "scaleg" else replace(st, acc_S=st.acc_S * s)
    elif kind == "erode":
        orig, patched = _erode(float(a[0]), float(a[1]))
        stance_mod.detect_stance_samples = patched
        undo = lambda: setattr(stance_mod, "detect_stance_samples", orig)  # noqa: E731
    elif kind == "pivot":
        orig, patched = _pivot(float(a[0]))
        body.BodyDimensions.sole_points = patched
        undo = lambda: setattr(body.BodyDimensions, "sole_points", orig)  # noqa: E731
    elif kind != "none":
        raise SystemExit(f"unknown spec {spec!r}")
    try:
        est = api.estimate(Session(imus={"foot_r": st}, subject=Subject(height_m=real.XIO_HEIGHT_M)),
                           api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(overrides))
    finally:
        if undo:
            undo()
    p = est.sensors["foot_r"].p_L
    return {"drift_3d_m": float(np.linalg.norm(p[-1] - p[0])), "drift_h_m": float(np.linalg.norm(p[-1, :2] - p[0, :2])),
            "drift_v_m": float(p[-1, 2] - p[0, 2]), "cost": float(est.stats.cost),
            "cost_dynamics": float(est.stats.cost_by_term.get("dynamics", np.nan)), "converged": bool(est.converged)}


def scan(specs: list[str], overrides: list[str], tag: str) -> None:
    streams = {w: real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{w}.csv", "foot_r").stream for w in WALKS}
    with OUT.open("a") as out:
        for spec in specs:
            for w in WALKS:
                r = run_spec(streams[w], spec, overrides)
                out.write(json.dumps({"mode": "scan", "tag": tag, "spec": spec, "set": overrides, "rec": w, **r}) + "\n")
                print(f"{w:10s} {spec:16s} {r['drift_3d_m']:.3f} / {r['drift_h_m']:.3f} / {r['drift_v_m']:+.3f}  "
                      f"cost {r['cost']:.2f} (dynamics {r['cost_dynamics']:.2f}) converged={r['converged']}", flush=True)


def _sim_stream(delay_ms: float, seed: int = 0) -> ImuStream:
    from gnssmocap.sim import SimConfig, simulate
    from gnssmocap.sim.config import MTW_AWINDA

    s = simulate(SimConfig(scenario="walking", path="loop", seed=seed, duration_s=40, still_s=5, rolling_feet=True,
                           imu=replace(MTW_AWINDA, rate_hz=400.0)))
    st = s.imus["foot_r"]
    return (shift_gyro(st, -delay_ms * 1e-3) if delay_ms else st), s


def swing_closure(st: ImuStream, taus_ms: np.ndarray) -> list[dict]:
    """rms of |dv_AB| - g (t_B - t_A) over the swings, raw and with a fitted constant acc bias."""
    t, w, f = st.t_s, st.gyr_S, st.acc_S
    s0, s1 = true_runs(detect_stance_samples(st, StanceConfig()))
    bw = w[: int(1.5 * st.rate_hz)].mean(0)  # the first 1.5 s are still in every walk used here
    pairs = [(a, b) for a, b in zip(s1[:-1] - 1, s0[1:]) if 0.25 < t[b] - t[a] < 1.5]
    out = []
    for tau in taus_ms:
        res, J = [], []
        for a, b in pairs:
            tt = t[a:b + 1]
            ww = interpolate_samples(tt + tau * 1e-3, t, w) - bw
            q, R, dv, Ib = np.array([1.0, 0, 0, 0]), np.eye(3), np.zeros(3), np.zeros((3, 3))
            for i in range(len(tt) - 1):
                h, R0 = tt[i + 1] - tt[i], R
                q = quat_normalize(quat_mul(q, quat_exp(0.5 * (ww[i] + ww[i + 1]) * h)))
                R = quat_to_matrix(q[None])[0]
                dv += 0.5 * h * (R0 @ f[a + i] + R @ f[a + i + 1])
                Ib += 0.5 * h * (R0 + R)
            res.append(np.linalg.norm(dv) - 9.81 * (tt[-1] - tt[0]))
            J.append(-(dv / np.linalg.norm(dv)) @ Ib)
        res, J = np.array(res), np.array(J)
        b = np.linalg.lstsq(J, -res, rcond=None)[0]
        out.append({"tau_ms": float(tau), "rms_mps": float(np.sqrt(np.mean(res ** 2))),
                    "rms_bias_fitted_mps": float(np.sqrt(np.mean((res + J @ b) ** 2))), "acc_bias_mps2": b.tolist(),
                    "swings": len(pairs)})
    return out


def closure() -> None:
    taus = np.arange(-2.0, 7.01, 1.0)
    streams = {w: real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{w}.csv", "foot_r").stream for w in WALKS}
    streams["simulated, gyro 0 ms late"] = _sim_stream(0.0)[0]
    streams["simulated, gyro 4 ms late"] = _sim_stream(4.0)[0]
    with OUT.open("a") as out:
        for name, st in streams.items():
            rows = swing_closure(st, taus)
            best = min(rows, key=lambda r: r["rms_bias_fitted_mps"])
            out.write(json.dumps({"mode": "closure", "rec": name, "rows": rows}) + "\n")
            print(f"{name}: {rows[0]['swings']} swings; rms closure (mm/s, acc bias fitted) by delay "
                  + " ".join(f"{r['tau_ms']:+.0f}:{1e3 * r['rms_bias_fitted_mps']:.1f}" for r in rows)
                  + f"; minimum at {best['tau_ms']:+.0f} ms", flush=True)


def sim_skew(delay_ms: float) -> None:
    st, s = _sim_stream(delay_ms)
    tr = s.truth.sensors["foot_r"]
    with OUT.open("a") as out:
        for corr in (0.0, 2.0, 3.0, 4.0, 5.0, 6.0):
            x = shift_gyro(st, corr * 1e-3) if corr else st
            est = api.estimate(Session(imus={"foot_r": x}, subject=s.subject),
                               api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(['terms.stance_height="off"']))
            p = est.sensors["foot_r"].p_L
            truth = np.array([np.interp(est.t_s[[0, -1]], s.truth.t_s, tr.p_L[:, i]) for i in range(3)]).T
            e = (p[-1] - p[0]) - (truth[1] - truth[0])
            r = {"mode": "sim-skew", "delay_ms": delay_ms, "correction_ms": corr, "err_v_m": float(e[2]),
                 "err_h_m": float(np.linalg.norm(e[:2])), "cost": float(est.stats.cost),
                 "cost_dynamics": float(est.stats.cost_by_term["dynamics"])}
            out.write(json.dumps(r) + "\n")
            print(f"gyro {delay_ms:g} ms late, corrected by {corr:g} ms: vertical error {e[2]:+.3f} m, horizontal "
                  f"{r['err_h_m']:.3f} m, cost {r['cost']:.2f} (dynamics {r['cost_dynamics']:.2f})", flush=True)


def ahrs(fusion_python: str, overrides: list[str]) -> None:
    script = (
        "import sys, numpy as np, imufusion\n"
        "d = np.load(sys.argv[1]); t, g, a = d['t'], np.degrees(d['gyr']), d['acc'] / 9.81\n"
        "rate = int(round((len(t) - 1) / (t[-1] - t[0]))); ahrs = imufusion.Ahrs(); s = imufusion.AhrsSettings()\n"
        "s.convention = imufusion.CONVENTION_NWU; s.gain = 0.5; s.gyroscope_range = 2000\n"
        "s.acceleration_rejection = 10; s.magnetic_rejection = 0; s.rejection_timeout = 5 * rate; s.sample_rate = rate\n"
        "ahrs.set_settings(s); dt = np.diff(t, prepend=t[0] - 1.0 / rate); q = np.zeros((len(t), 4))\n"
        "for i in range(len(t)):\n"
        "    ahrs.set_sample_period(float(dt[i])); ahrs.update_no_magnetometer(g[i], a[i]); q[i] = ahrs.get_quaternion()\n"
        "np.save(sys.argv[2], q)\n")
    tmp = Path(tempfile.mkdtemp())
    for w in WALKS:
        st = real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{w}.csv", "foot_r").stream
        np.savez(tmp / "s.npz", t=st.t_s, gyr=st.gyr_S, acc=st.acc_S)
        (tmp / "f.py").write_text(script)
        subprocess.run([fusion_python, str(tmp / "f.py"), str(tmp / "s.npz"), str(tmp / "q.npy")], check=True)
        qx = np.load(tmp / "q.npy")
        est = api.estimate(Session(imus={"foot_r": st}, subject=Subject(height_m=real.XIO_HEIGHT_M)),
                           api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(overrides))
        trk, tk, t = est.sensors["foot_r"], est.t_s, st.t_s
        qo = np.full((len(t), 4), np.nan)
        k = np.searchsorted(tk, t, side="right") - 1
        for kk in range(len(tk) - 1):
            q, tp = trk.q_L[kk].copy(), tk[kk]
            for i in np.flatnonzero(k == kk):
                wm = interpolate_samples(np.array([0.5 * (tp + t[i])]), t, st.gyr_S, "linear")[0] - trk.bw[kk]
                q, tp = quat_normalize(quat_mul(q, quat_exp(wm * (t[i] - tp)))), t[i]
                qo[i] = q
        ok = ~np.isnan(qo[:, 0])
        up_o, up_x = quat_to_matrix(qo[ok])[:, 2, :], quat_to_matrix(qx[ok])[:, 2, :]  # "up" in S
        d = np.cross(up_o, up_x)  # small rotation (rad, S) from our tilt to x-io's
        still = detect_stance_samples(st)[ok]
        runs = list(zip(*true_runs(still)))
        phases = {"toe-off": 0.0, "swing 25 %": 0.25, "mid-swing": 0.5, "swing 75 %": 0.75, "heel strike": 1.0}
        per = {p: [] for p in phases}
        for (a0, a1), (b0, _) in zip(runs[:-1], runs[1:]):
            if 0.25 < (b0 - a1) / st.rate_hz < 1.5:
                for p, u in phases.items():
                    per[p].append(np.degrees(d[min(a1 + int(u * (b0 - a1)), len(d) - 1)]))
        sw = ~still
        wS = st.gyr_S[ok][sw]
        lag = [float(np.sum(d[sw, i] * wS[:, i]) / np.sum(wS[:, i] ** 2)) for i in range(3)]
        rms = [float(np.degrees(np.std(d[sw, i]))) for i in range(3)]
        rms_left = [float(np.degrees(np.std(d[sw, i] - lag[i] * wS[:, i]))) for i in range(3)]
        rec = {"mode": "ahrs", "rec": w, "set": overrides, "strides": len(per["toe-off"]),
               "median_deg": {p: np.median(v, axis=0).tolist() for p, v in per.items()},
               "lag_ms": [-1e3 * x for x in lag], "swing_rms_deg": rms, "swing_rms_without_lag_deg": rms_left}
        with OUT.open("a") as out:
            out.write(json.dumps(rec) + "\n")
        print(f"{w}: {rec['strides']} strides; x-io's tilt minus ours (deg, sensor x / y / z), median:")
        for p, v in rec["median_deg"].items():
            print(f"  {p:12s} " + " ".join(f"{c:+.2f}" for c in v))
        print("  x-io's attitude leads ours by (ms, per axis, regression on the swing's angular rate): "
              + " ".join(f"{x:+.2f}" for x in rec["lag_ms"]) + "; swing rms (deg) "
              + " ".join(f"{a:.2f} -> {b:.2f}" for a, b in zip(rms, rms_left)), flush=True)


def pivot_path() -> None:
    for w in WALKS:
        st = real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{w}.csv", "foot_r").stream
        E = {pv: api.estimate(Session(imus={"foot_r": st}, subject=Subject(height_m=real.XIO_HEIGHT_M)),
                              api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(
                                  ['terms.stance_height="off"', f'terms.forefoot_pivot="{pv}"'])) for pv in ("ball", "toe")}
        n = len(E["ball"].t_s)
        a, b = true_runs(E["ball"].stance["foot_r"])
        runs = [(i, j) for i, j in zip(a, b) if j - i < 20 and j < n - 5]  # walking stances (< 2 s)
        ends, mids, firsts = [j - 1 for _, j in runs], [(i + j) // 2 for i, j in runs], [i for i, _ in runs][1:]
        up = {pv: quat_to_matrix(e.sensors["foot_r"].q_L)[:, 2, :] for pv, e in E.items()}
        d = np.degrees(np.cross(up["toe"], up["ball"]))
        rec = {"mode": "pivot-path", "rec": w, "strides": len(runs),
               "tilt_ball_minus_toe_deg": {"last stance": np.median(d[ends], 0).tolist(),
                                           "mid-stance": np.median(d[mids], 0).tolist(),
                                           "swing": np.median(d[~E["ball"].stance["foot_r"]], 0).tolist()}}
        for pv, e in E.items():
            z, vz, stn = e.sensors["foot_r"].p_L[:, 2], e.sensors["foot_r"].v_L[:, 2], e.stance["foot_r"]
            dz, both = np.diff(z), stn[:-1] & stn[1:]
            sl = slice(runs[0][0], ends[-1])
            rec[pv] = {"v_last_stance_mps": float(np.median(vz[ends])), "v_first_swing_mps": float(np.median(vz[[k + 1 for k in ends]])),
                       "v_next_first_stance_mps": float(np.median(vz[firsts])), "gain_per_stride_m": float(np.median(np.diff(z[mids]))),
                       "walk_m": float(z[ends[-1]] - z[runs[0][0]]), "in_stance_intervals_m": float(dz[sl][both[sl]].sum()),
                       "elsewhere_m": float(dz[sl][~both[sl]].sum())}
        with OUT.open("a") as out:
            out.write(json.dumps(rec) + "\n")
        print(f"{w}: {rec['strides']} strides; tilt ball - toe (deg, S x/y/z): "
              + "; ".join(f"{k} " + " ".join(f"{c:+.2f}" for c in v) for k, v in rec["tilt_ball_minus_toe_deg"].items()))
        for pv in E:
            r = rec[pv]
            print(f"  {pv}: v_z last stance {r['v_last_stance_mps']:+.3f}, first swing {r['v_first_swing_mps']:+.3f}, next "
                  f"first stance {r['v_next_first_stance_mps']:+.3f} m/s; gain per stride {1e3 * r['gain_per_stride_m']:.1f} mm; "
                  f"walk {r['walk_m']:+.3f} m = stance intervals {r['in_stance_intervals_m']:+.3f} + others {r['elsewhere_m']:+.3f}",
                  flush=True)


def main() -> int:
    warnings.simplefilter("ignore")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("scan", "closure", "sim-skew", "ahrs", "pivot-path"))
    ap.add_argument("arg", nargs="?", default=None)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--tag", default="")
    ap.add_argument("--fusion-python", default=None)
    a = ap.parse_args()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    if a.mode == "scan":
        scan((a.arg or "none").split(","), a.sets, a.tag)
    elif a.mode == "closure":
        closure()
    elif a.mode == "sim-skew":
        sim_skew(float(a.arg or 4.0))
    elif a.mode == "pivot-path":
        pivot_path()
    elif not a.fusion_python:
        ap.error("ahrs needs --fusion-python (an interpreter with imufusion)")
    else:
        ahrs(a.fusion_python, a.sets)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
