"""The foot's rate about the world vertical in stance: does it give the walking gyro bias about up?

    python benchmarks/stance_twist.py [xio|ipol|all] [--quiet-radps 0.2] [--set OVERRIDE ...]

A foot flat on the ground does not twist about the vertical, except where the walker turns on
it. So over a stance's quiet (foot-flat) samples the measured gyro rate about the world vertical,
``omega_meas . up_S`` with ``up_S`` the vertical in the sensor frame, is the gyro bias about up
plus the foot's true twist. This script measures it per stance, with three sources of ``up_S``:

- *ours*: our smoother's orientation (default model; x-io single foot, Awinda pelvis and feet) at
  the processing instant nearest each sample (the rate about up does not need the orientation
  propagated to the sample: the change over half an instant is a rotation about omega itself,
  which leaves omega . up unchanged to first order);
- *gaitmap*: gaitmap's RtsKalman orientation at each sample (``benchmarks/peers``, level_walking off);
- *acc*: the direction of the specific force averaged over the stance's quiet samples (no model).

Stances are our detector's sample runs (``detect_stance_samples``, the default configuration);
a stance's quiet samples are those whose gyro norm is below ``--quiet-radps`` (default 0.2 rad/s;
a stance with fewer than 10 quiet samples is dropped). A stance is *turning* when gaitmap's
heading (ours without gaitmap) changes by more than 30 deg between the previous and the next
stance (the walker turns across it), *straight* otherwise. Per stance: the mean rate about up over its quiet samples
(deg/s), its standard error from the samples' scatter, and the twist about up integrated over the
whole stance run (deg). Summaries over the straight stances: median, 20 % trimmed mean, and their
spread (the sigma a per-stance residual would need), against the still runs' means (the prior's
mean about up, from the preprocessing log), our estimate of the bias about up, and, on the x-io
loops, the bias that closes the loop (our estimate plus ``loop_closure_fits``' heading-drift rate).

Writes ``benchmarks/out/stance_twist.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402

from gnssmocap import api  # noqa: E402
from gnssmocap.estimator.stance import detect_stance_samples, true_runs  # noqa: E402
from gnssmocap.io.session import Session, Subject  # noqa: E402
from gnssmocap.models.rotations import quat_to_matrix  # noqa: E402

OUT = real.ROOT / "benchmarks" / "out"
TURN_DEG = 30.0
MIN_QUIET = 10
STILL_S = 2.0  # a stance run longer than this is a still run (standing), not a step's stance


def _yaw(R: np.ndarray) -> np.ndarray:
    """The rotation about the world's vertical (rad) of sensor-to-world R (n, 3, 3), as
    ``xio_strides._yaw_change`` from the identity: the heading of a near-level foot."""
    return np.arctan2(R[:, 1, 0] - R[:, 0, 1], R[:, 0, 0] + R[:, 1, 1])


def gaitmap_tracks(streams: dict) -> dict:
    """gaitmap's RtsKalman (level_walking off) on each stream, one process: ``{key: {"q": (N, 4)
    w-first sensor-to-world after each sample, "p": (N, 3)}}`` or {} when unavailable."""
    if not real.GAITMAP_PYTHON.is_file():
        print("gaitmap unavailable (bash benchmarks/peers/setup_gaitmap.sh)", file=sys.stderr)
        return {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for i, (key, st) in enumerate(streams.items()):
            paths[key] = Path(tmp) / f"s{i}.npz"
            np.savez(paths[key], t_s=st.t_s, acc_S=st.acc_S, gyr_S=st.gyr_S)
        subprocess.run([str(real.GAITMAP_PYTHON), str(real.GAITMAP_PEER), *map(str, paths.values()), "-o",
                        str(Path(tmp) / "g.json"), "--level-walking", "off", "--trajectory", tmp], check=True, capture_output=True)
        out = {}
        for key, p in paths.items():
            with np.load(Path(tmp) / f"{p.stem}_off.npz") as d:
                n = len(streams[key].t_s)
                q = d["q_xyzw"][1:n + 1][:, [3, 0, 1, 2]]
                out[key] = {"q": q, "p": d["p"][:n]}
    return out


def _prior_up(log: list[str], sensor: str) -> float | None:
    for line in log:
        m = re.search(rf"gyro bias {re.escape(sensor)}: about up ([+-][0-9.]+) deg/s", line)
        if m:
            return float(m.group(1))
    return None


def stance_rates(stream, up_ours: np.ndarray | None, R_gm: np.ndarray | None, quiet_radps: float,
                 yaw_ours: np.ndarray | None = None) -> list[dict]:
    """Per detected stance: the mean rate about up over its quiet samples with each up source
    (deg/s), its standard error, the integrated twist over the whole run (deg), and the heading
    at the stance for the straight/turning split (gaitmap's; ours, ``yaw_ours`` at the samples,
    without gaitmap)."""
    t, gyr, acc = stream.t_s, np.asarray(stream.gyr_S, float), np.asarray(stream.acc_S, float)
    flags = detect_stance_samples(stream)
    a_idx, b_idx = true_runs(flags)
    out = []
    for a, b in zip(a_idx, b_idx):
        idx = np.arange(a, b)
        q = idx[np.linalg.norm(gyr[idx], axis=1) < quiet_radps]
        if q.size < MIN_QUIET:
            continue
        ups = {"acc": np.mean(acc[q], axis=0)}
        ups["acc"] = np.broadcast_to(ups["acc"] / np.linalg.norm(ups["acc"]), (q.size, 3))
        if up_ours is not None:
            ups["ours"] = up_ours[q]
        if R_gm is not None:
            ups["gaitmap"] = R_gm[q, 2, :]  # the world's z in S: the third row of sensor-to-world
        row = {"t_s": float(t[q].mean()), "n_quiet": int(q.size), "dur_s": float(t[b - 1] - t[a])}
        for k, u in ups.items():
            w = np.einsum("ij,ij->i", gyr[q], u)
            row[f"rate_{k}_dps"] = float(np.rad2deg(w.mean()))
            row[f"se_{k}_dps"] = float(np.rad2deg(w.std(ddof=1) / np.sqrt(q.size)))
        u_run = up_ours[idx] if up_ours is not None else np.broadcast_to(ups["acc"][0], (idx.size, 3))
        dt = np.gradient(t[idx]) if idx.size > 1 else np.zeros(1)
        row["twist_run_deg"] = float(np.rad2deg(np.sum(np.einsum("ij,ij->i", gyr[idx], u_run) * dt)))
        if R_gm is not None:
            row["yaw"] = float(_yaw(R_gm[q])[q.size // 2])
        elif yaw_ours is not None:
            row["yaw"] = float(yaw_ours[q[q.size // 2]])
        out.append(row)
    yaw = np.unwrap([r.get("yaw", np.nan) for r in out])
    for i, r in enumerate(out):
        lo, hi = max(i - 1, 0), min(i + 1, len(out) - 1)
        r["turning"] = bool(np.isfinite(yaw[i]) and abs(np.rad2deg(yaw[hi] - yaw[lo])) > TURN_DEG)
        r["still"] = r["dur_s"] > STILL_S
    return out


def trimmed(x: np.ndarray, frac: float = 0.2) -> float:
    x = np.sort(x)
    k = int(frac * len(x))
    return float(np.mean(x[k:len(x) - k])) if len(x) > 2 * k else float("nan")


def summary(rows: list[dict], source: str, turning: bool) -> dict:
    x = np.array([r[f"rate_{source}_dps"] for r in rows if r["turning"] == turning and not r["still"]
                  and f"rate_{source}_dps" in r])
    if x.size == 0:
        return {"n": 0}
    q25, q75 = np.percentile(x, [25, 75])
    return {"n": int(x.size), "median": float(np.median(x)), "trimmed": trimmed(x), "mean": float(x.mean()),
            "std": float(x.std(ddof=1)) if x.size > 1 else float("nan"), "iqr_sigma": float((q75 - q25) / 1.349),
            "se_median": float(1.2533 * (q75 - q25) / 1.349 / np.sqrt(x.size)),
            "noise_se_median": float(np.median([r[f"se_{source}_dps"] for r in rows if r["turning"] == turning and not r["still"]]))}


def _up_ours(est, sensor: str, t_samples: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Our vertical in the sensor frame at the instant nearest each sample, our mean gyro bias
    about up (deg/s), and our heading at those instants (rad)."""
    tr = est.sensors[sensor]
    R = quat_to_matrix(tr.q_L)
    k = np.clip(np.searchsorted(est.t_s, t_samples), 1, len(est.t_s) - 1)
    k -= (t_samples - est.t_s[k - 1]) < (est.t_s[k] - t_samples)
    up = R[k, 2, :]
    bw = np.broadcast_to(tr.bw, tr.p_L.shape) if tr.bw is not None else np.zeros_like(tr.p_L)
    bw_up = float(np.rad2deg(np.mean(np.einsum("kij,kj->ki", R, bw)[:, 2])))
    return up, bw_up, _yaw(R)[k]


def xio(quiet: float, overrides: list[str]) -> list[dict]:
    import xio_horizontal as xh

    from gnssmocap.estimator.metrics import loop_closure_fits

    res = []
    streams = {rec: real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{rec}.csv", "foot_r").stream
               for rec in ("short_walk", "long_walk")}
    gm = gaitmap_tracks(streams)
    for rec, st in streams.items():
        est = api.estimate(Session(imus={"foot_r": st}, subject=Subject(height_m=real.XIO_HEIGHT_M)),
                           api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(overrides))
        up, bw_up, yaw = _up_ours(est, "foot_r", st.t_s)
        R_gm = quat_to_matrix(gm[rec]["q"]) if rec in gm else None
        rows = stance_rates(st, up, R_gm, quiet, yaw)
        tr = est.sensors["foot_r"]
        R = quat_to_matrix(tr.q_L)
        mids = np.array([r["t_s"] for r in rows])
        fit = loop_closure_fits(est.t_s, tr.p_L, xh.stance_heading(est.t_s, R, mids), mids)
        res.append({"rec": rec, "sensor": "foot_r", "rows": rows, "prior_up_dps": _prior_up(est.log, "foot_r"),
                    "est_up_dps": bw_up, "loop_up_dps": bw_up + fit["heading_rate_dps"], "loop_C_m": fit["C_m"],
                    "summ": {f"{s}_{'turn' if tu else 'straight'}": summary(rows, s, tu)
                             for s in ("ours", "gaitmap", "acc") for tu in (False, True)}})
        print(f"{rec}: done ({len(rows)} stances)", file=sys.stderr, flush=True)
    return res


def ipol(quiet: float, overrides: list[str]) -> list[dict]:
    from gnssmocap.io.datasets.voisard import read_voisard_trial

    folder = real.DEFAULT_DATA / "ipol_gait_voisard2023"
    trials = {n: read_voisard_trial(folder, n) for n in ("1-1", "2-1", "10-1")}
    gm = gaitmap_tracks({(n, f): tr.session.imus[f] for n, tr in trials.items() for f in ("foot_l", "foot_r")})
    res = []
    for n, trial in trials.items():
        est = api.estimate(trial.session, api.EstimatorConfig(sensor_set="pelvis_feet").with_overrides(overrides))
        for f in ("foot_l", "foot_r"):
            st = trial.session.imus[f]
            up, bw_up, yaw = _up_ours(est, f, st.t_s)
            R_gm = quat_to_matrix(gm[(n, f)]["q"]) if (n, f) in gm else None
            rows = stance_rates(st, up, R_gm, quiet, yaw)
            res.append({"rec": n, "sensor": f, "rows": rows, "prior_up_dps": _prior_up(est.log, f), "est_up_dps": bw_up,
                        "loop_up_dps": None, "summ": {f"{s}_{'turn' if tu else 'straight'}": summary(rows, s, tu)
                                                      for s in ("ours", "gaitmap", "acc") for tu in (False, True)}})
        print(f"{n}: done", file=sys.stderr, flush=True)
    return res


def markdown(res: list[dict]) -> str:
    def f(x, fmt="+.3f"):
        return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)

    L = ["| recording | foot | still run (prior) | our estimate | loop needs | up from | straight: n, median, trimmed mean, "
         "sigma (IQR), s.e. of median (noise s.e.) | turning: n, median, sigma |", "|---|---|---|---|---|---|---|---|"]
    for r in res:
        for s in ("ours", "gaitmap", "acc"):
            a, b = r["summ"][f"{s}_straight"], r["summ"][f"{s}_turn"]
            if not a.get("n"):
                continue
            L.append(f"| {r['rec']} | {r['sensor']} | {f(r['prior_up_dps'])} | {f(r['est_up_dps'])} | {f(r['loop_up_dps'])} | {s} | "
                     f"{a['n']}, {f(a['median'])}, {f(a['trimmed'])}, {f(a['iqr_sigma'], '.3f')}, {f(a['se_median'], '.3f')} "
                     f"({f(a['noise_se_median'], '.4f')}) | {b.get('n', 0)}, {f(b.get('median'))}, {f(b.get('iqr_sigma'), '.3f')} |")
    return "\n".join(L)


def main() -> int:
    warnings.simplefilter("ignore")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("which", nargs="?", default="all", choices=("xio", "ipol", "all"))
    ap.add_argument("--quiet-radps", type=float, default=0.2)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--tag", default="")
    args = ap.parse_args()
    res = []
    if args.which in ("xio", "all"):
        res += xio(args.quiet_radps, args.overrides)
    if args.which in ("ipol", "all"):
        res += ipol(args.quiet_radps, args.overrides)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"stance_twist{('_' + args.tag) if args.tag else ''}.json").write_text(json.dumps(res, indent=1))
    print(f"quiet samples: gyro norm < {args.quiet_radps} rad/s; rates about up in deg/s\n")
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
