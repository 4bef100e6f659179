"""The Xsens Awinda trials stride by stride: our smoother against gaitmap's RtsKalman.

    python benchmarks/awinda_strides.py TRIAL [--set KEY=VALUE ...] [--lengths KEY=M ...] [--label NAME]
    python benchmarks/awinda_strides.py 10-1 --set stance.rolling_gyr_radps=1.0 --label rolling

On one trial of Voisard et al. (2023) (``ipol_gait_voisard2023``), our ``pelvis_feet`` smoother
(the default with ``--set`` overrides; ``--lengths`` replaces body dimensions of the subject,
e.g. ``ankle_height=0.09`` (keys of ``body.LENGTH_KEYS``), which moves the rolling law's sole) and gaitmap's RtsKalman
(``level_walking`` off, its own environment, ``bash benchmarks/peers/setup_gaitmap.sh``) on the
same foot streams. Per foot, each annotated stance's position is read at its middle (halfway
between heel strike and the next toe-off; ours interpolated between the 10 Hz instants), and
each stride is the horizontal displacement between consecutive stances; the strides are cut at
the U-turn (only stances wholly before its start or after its end count). Prints per stride
ours, gaitmap and the difference, per leg the sums, the cadence check (``cadence_check``: inner
strides' mean length back over out against their mean time out over back), how many of the leg's stances had a
zero-velocity update (ours at the instants), and our foot's accelerometer bias. Appends one JSON
line to ``benchmarks/out/awinda_strides.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402

OUT = real.ROOT / "benchmarks" / "out" / "awinda_strides.jsonl"


def mid_stances(trial, foot: str) -> np.ndarray:
    """Middle times (s) of the foot's annotated stances inside the trial: heel strike of one
    swing pair to the toe-off of the next."""
    sw = trial.swings_s[foot]
    lo, hi = trial.trial_s
    mids = [(b + a) / 2 for b, a in zip(sw[:-1, 1], sw[1:, 0]) if b >= lo - 1e-9 and a <= hi + 1e-9]
    return np.asarray(mids)


def strides(t_s: np.ndarray, p: np.ndarray, mids: np.ndarray, uturn_s: tuple[float, float]) -> dict:
    """Horizontal stride lengths (m) between consecutive stance middles, per leg of the trip."""
    at = np.column_stack([np.interp(mids, t_s, p[:, i]) for i in range(2)])
    out = {}
    for leg, sel in (("out", mids < uturn_s[0]), ("back", mids > uturn_s[1])):
        q = at[sel]
        out[leg] = np.linalg.norm(np.diff(q, axis=0), axis=1)
    return out


def cadence_check(ours: dict, mids: np.ndarray, uturn_s: tuple[float, float]) -> dict:
    """Stride length against stride time, out against back: the inner strides of each leg (its
    first and last left out: starting, and the U-turn) give mean length L and mean time T (s,
    between the annotated stance middles). A walker's stride length grows with cadence (the walk
    ratio, step length over step rate, is constant for a person across speeds: Sekiya and
    Nagasaki 1998), so the estimate's L_back / L_out should be close to T_out / T_back."""
    out = {}
    for leg, sel in (("out", mids < uturn_s[0]), ("back", mids > uturn_s[1])):
        L, T = np.asarray(ours[leg]), np.diff(mids[sel])
        out[leg] = {"L_m": float(np.mean(L[1:-1])), "T_s": float(np.mean(T[1:-1]))}
    out["L_back_over_out"] = out["back"]["L_m"] / out["out"]["L_m"]
    out["T_out_over_back"] = out["out"]["T_s"] / out["back"]["T_s"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trial")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--lengths", action="append", default=[], metavar="KEY=M", help="body lengths to replace (body.LENGTH_KEYS, m)")
    ap.add_argument("--label", default=None)
    ap.add_argument("--no-peer", action="store_true")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    from gnssmocap import api
    from gnssmocap.io.datasets.voisard import read_voisard_trial
    from gnssmocap.models.body import BodyDimensions

    trial = read_voisard_trial(real.DEFAULT_DATA / "ipol_gait_voisard2023", args.trial)
    session = trial.session
    if args.lengths:
        over = {k: float(v) for k, v in (a.split("=", 1) for a in args.lengths)}
        BodyDimensions.from_height(session.subject.height_m, over)  # unknown keys fail here
        session = replace(session, subject=replace(session.subject, segment_lengths_m=over))
    cfg = api.EstimatorConfig(sensor_set="pelvis_feet").with_overrides(list(args.sets))
    t0 = time.perf_counter()
    est = api.estimate(session, cfg)
    wall = time.perf_counter() - t0
    peer = None if args.no_peer else real.gaitmap_runs({f: session.imus[f] for f in ("foot_l", "foot_r")}, tracks=True)
    rec = {"label": args.label or " ".join(args.sets + args.lengths) or "default", "trial": args.trial, "set": args.sets,
           "lengths": args.lengths, "converged": bool(est.converged), "wall_s": wall, "legs": real.leg_distances(est, trial)}
    for foot in ("foot_l", "foot_r"):
        mids = mid_stances(trial, foot)
        ours = strides(est.t_s, est.sensors[foot].p_L, mids, trial.uturn_s)
        st = est.stance[foot]
        sw = trial.swings_s[foot]
        lo, hi = trial.trial_s
        stances = [(b, a) for b, a in zip(sw[:-1, 1], sw[1:, 0]) if b >= lo - 1e-9 and a <= hi + 1e-9]
        upd = np.array([bool(np.any(st & (est.t_s >= b - 1e-9) & (est.t_s <= a + 1e-9))) for b, a in stances])
        r = {"ba": est.sensors[foot].ba.tolist(), "updated": upd.tolist(), "mids": mids.tolist(),
             "ours": {k: v.tolist() for k, v in ours.items()}}
        if isinstance(peer, dict):
            g = strides(session.imus[foot].t_s, peer[foot]["off"]["p"], mids, trial.uturn_s)
            r["gaitmap"] = {k: v.tolist() for k, v in g.items()}
            gz = peer[foot]["off"]["zupt"]
            tt = session.imus[foot].t_s
            r["gaitmap_updated"] = [bool(np.any(gz & (tt >= b - 1e-9) & (tt <= a + 1e-9))) for b, a in stances]
        r["cadence"] = cadence_check(ours, mids, trial.uturn_s)
        rec[foot] = r
        print(f"{args.trial} {foot}: accelerometer bias {np.round(est.sensors[foot].ba, 3)} m/s^2")
        for leg in ("out", "back"):
            o = ours[leg]
            sel = (mids < trial.uturn_s[0]) if leg == "out" else (mids > trial.uturn_s[1])
            u = "".join("U" if x else "." for x in upd[sel])
            if "gaitmap" in r:
                g = np.asarray(r["gaitmap"][leg])
                gu = "".join("U" if x else "." for x in np.asarray(r["gaitmap_updated"])[sel])
                print(f"  {leg}: ours {o.sum():.2f} m, gaitmap {g.sum():.2f} m over {len(o)} strides; updates ours {u} gaitmap {gu}")
                print("    ours - gaitmap (mm): " + " ".join(f"{1000 * (a - b):+.0f}" for a, b in zip(o, g)))
            else:
                print(f"  {leg}: ours {o.sum():.2f} m over {len(o)} strides; updates {u}")
            print("    ours (m): " + " ".join(f"{x:.3f}" for x in o))
        c = r["cadence"]
        print(f"  inner strides: L out {c['out']['L_m']:.3f} back {c['back']['L_m']:.3f} m, T out {c['out']['T_s']:.3f} back "
              f"{c['back']['T_s']:.3f} s: L_back/L_out {c['L_back_over_out']:.3f} against T_out/T_back {c['T_out_over_back']:.3f}")
    L = rec["legs"]
    print("legs: " + " ".join(f"{s} {L[s]['out_m']:.2f}/{L[s]['back_m']:.2f}" for s in ("pelvis", "foot_l", "foot_r"))
          + f" | converged {est.converged} | {wall:.0f} s")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with OUT.open("a") as f:
        f.write(json.dumps(rec) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
