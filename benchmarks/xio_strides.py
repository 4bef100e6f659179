"""Stride by stride: our foot track against gaitmap's on the same imported x-io stream.

    python benchmarks/xio_strides.py [short_walk|long_walk] [--set OVERRIDE ...] [--tag TAG]

Runs the single-foot smoother (as ``benchmarks/real.py``'s ``xio_drift``: importer clock, no
GNSS, contacts) and gaitmap's RtsKalman (``benchmarks/peers/gaitmap_peer.py`` with
``--trajectory``, level_walking off, in its own environment) on the same stream, cuts both
tracks at gaitmap's zero-velocity intervals (merged across gaps < 0.1 s, kept when >= 0.15 s;
one "stance" = one such interval, its middle sample the stance's time) and prints per stride
(stance i -> i+1):

- the horizontal stride length of each track (m) and their difference;
- each track's heading change over the stride (deg; the rotation about the vertical between
  the two stances' orientations) and their difference;
- the heading of each track's stride vector, relative to its first stride, and the difference
  (ours - gaitmap), which accumulates the two tracks' heading drift against each other.

and a decomposition of the difference of the two loop-closure vectors (ours - gaitmap rotated
onto ours by the first strides' mean heading) into the start (before the first stance), the
strides' length part, their heading part and the end (after the last stance). Writes
``benchmarks/out/xio_strides_<rec>[_TAG].json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402

from gnssmocap import api  # noqa: E402
from gnssmocap.io.session import Session, Subject  # noqa: E402
from gnssmocap.models.rotations import quat_to_matrix  # noqa: E402


def _yaw_change(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Rotation about the world's vertical from orientation Ra to Rb (sensor-to-world), rad."""
    Rr = Rb @ Ra.T
    return float(np.arctan2(Rr[1, 0] - Rr[0, 1], Rr[0, 0] + Rr[1, 1]))


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def stances_from_zupts(zupt: np.ndarray, rate: float, gap_s: float = 0.1, min_s: float = 0.15) -> np.ndarray:
    """gaitmap's ZUPT sample ranges merged across gaps < gap_s, kept when >= min_s: (n, 2)."""
    z = sorted((int(a), int(b)) for a, b in zupt)
    out: list[list[int]] = []
    for a, b in z:
        if out and a - out[-1][1] < gap_s * rate:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return np.array([s for s in out if (s[1] - s[0]) >= min_s * rate])


def run_gaitmap(stream, tmp: Path) -> dict:
    np.savez(tmp / "stream.npz", t_s=stream.t_s, acc_S=stream.acc_S, gyr_S=stream.gyr_S)
    subprocess.run([str(real.GAITMAP_PYTHON), str(real.GAITMAP_PEER), str(tmp / "stream.npz"), "-o", str(tmp / "g.json"),
                    "--level-walking", "off", "--trajectory", str(tmp)], check=True, capture_output=True)
    d = np.load(tmp / "stream_off.npz")
    return {k: d[k] for k in d.files}


def main() -> int:
    warnings.simplefilter("ignore")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rec", nargs="?", default="short_walk")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--tag", default="")
    ap.add_argument("--pp", action="append", default=[], help="FIELD=VALUE of the preprocessing configuration "
                    "(as benchmarks/real_variants.py's PP:, for experiments)")
    args = ap.parse_args()
    if args.pp:
        import ast

        import real_variants

        real_variants._patch_preprocess({k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in args.pp)})

    imp = real.import_imu(real.DEFAULT_DATA / "xio_gait_tracking" / f"{args.rec}.csv", "foot_r")
    st = imp.stream
    est = api.estimate(Session(imus={"foot_r": st}, subject=Subject(height_m=real.XIO_HEIGHT_M)),
                       api.EstimatorConfig(sensor_set="single_foot_r").with_overrides(args.overrides))
    tr = est.sensors["foot_r"]
    with tempfile.TemporaryDirectory() as tmp:
        g = run_gaitmap(st, Path(tmp))
    rate = float(g["rate_hz"])
    t = st.t_s
    Rg = quat_to_matrix(g["q_xyzw"][1:][:, [3, 0, 1, 2]])  # gaitmap's orientation after each sample, (w, x, y, z)
    pg = g["p"]
    Ro = quat_to_matrix(tr.q_L)
    po = tr.p_L

    S = stances_from_zupts(g["zupt"], rate)
    mid = ((S[:, 0] + S[:, 1]) // 2).astype(int)
    tm = t[mid]
    ko = np.clip(np.searchsorted(est.t_s, tm), 0, len(est.t_s) - 1)  # our instant at each stance's middle
    Po = np.array([[np.interp(x, est.t_s, po[:, j]) for j in range(3)] for x in tm])
    Pg = pg[mid]
    do, dg = np.diff(Po[:, :2], axis=0), np.diff(Pg[:, :2], axis=0)
    Lo, Lg = np.linalg.norm(do, axis=1), np.linalg.norm(dg, axis=1)
    ang_o, ang_g = np.arctan2(do[:, 1], do[:, 0]), np.arctan2(dg[:, 1], dg[:, 0])
    yo = np.array([_yaw_change(Ro[ko[i]], Ro[ko[i + 1]]) for i in range(len(ko) - 1)])
    yg = np.array([_yaw_change(Rg[mid[i]], Rg[mid[i + 1]]) for i in range(len(mid) - 1)])
    rel_o, rel_g = _wrap(ang_o - ang_o[0]), _wrap(ang_g - ang_g[0])
    dpsi = _wrap(rel_o - rel_g)

    # rotate gaitmap's track onto ours by the first 3 strides' mean heading offset
    off = float(np.angle(np.mean(np.exp(1j * _wrap(ang_o[:3] - ang_g[:3])))))
    Rz = np.array([[np.cos(off), -np.sin(off)], [np.sin(off), np.cos(off)]])
    dgr = dg @ Rz.T
    C_o = po[-1, :2] - po[0, :2]
    C_g = Rz @ (pg[-1, :2] - pg[0, :2])
    start = (Po[0, :2] - po[0, :2]) - Rz @ (Pg[0, :2] - pg[0, :2])
    end = (po[-1, :2] - Po[-1, :2]) - Rz @ (pg[-1, :2] - Pg[-1, :2])
    u = dgr / np.maximum(Lg[:, None], 1e-9)
    length_part = ((Lo - Lg)[:, None] * u).sum(axis=0)
    heading_part = (do - dgr - (Lo - Lg)[:, None] * u).sum(axis=0)

    print(f"{args.rec} {args.overrides} {args.pp}: ours {np.linalg.norm(po[-1] - po[0]):.3f} / {np.linalg.norm(C_o):.3f} / "
          f"{po[-1, 2] - po[0, 2]:+.3f}; gaitmap off {np.linalg.norm(pg[-1] - pg[0]):.3f} / {np.linalg.norm(C_g):.3f} / "
          f"{pg[-1, 2] - pg[0, 2]:+.3f}; {len(S)} stances, {len(do)} strides")
    print(" i   t(s)   L_ours  L_gm   dL(mm)  turn_ours turn_gm dturn(deg)  dir_ours-gm(deg)  bw_z(deg/s)")
    bwz = np.rad2deg(np.einsum("kij,kj->ki", Ro[ko], np.broadcast_to(tr.bw, po.shape)[ko])[:, 2])  # bias about "up"
    for i in range(len(do)):
        print(f"{i:2d} {tm[i] - t[0]:6.2f}  {Lo[i]:.3f}  {Lg[i]:.3f}  {1e3 * (Lo[i] - Lg[i]):+6.1f}   {np.rad2deg(yo[i]):+7.2f}  "
              f"{np.rad2deg(yg[i]):+7.2f}  {np.rad2deg(yo[i] - yg[i]):+6.2f}     {np.rad2deg(dpsi[i]):+6.2f}        {bwz[i]:+.3f}")
    diff = C_o - C_g
    print(f"closure ours - gaitmap (h, after aligning the first strides): {np.linalg.norm(diff):.3f} m = "
          f"start {np.linalg.norm(start):.3f} + strides' length {np.linalg.norm(length_part):.3f} + heading "
          f"{np.linalg.norm(heading_part):.3f} + end {np.linalg.norm(end):.3f} (vectors: {np.round(start, 3)} "
          f"{np.round(length_part, 3)} {np.round(heading_part, 3)} {np.round(end, 3)}; sum {np.round(start + length_part + heading_part + end, 3)} "
          f"vs {np.round(diff, 3)})")
    print(f"sum of stride lengths: ours {Lo.sum():.3f}, gaitmap {Lg.sum():.3f} m ({1e2 * (Lo.sum() / Lg.sum() - 1):+.2f} %); "
          f"total turn ours {np.rad2deg(yo.sum()):+.2f}, gaitmap {np.rad2deg(yg.sum()):+.2f} deg; "
          f"stride-direction difference at the last stride {np.rad2deg(dpsi[-1]):+.2f} deg, "
          f"its slope {np.rad2deg(np.polyfit(tm[:-1] - t[0], np.unwrap(dpsi), 1)[0]):+.4f} deg/s")
    out = real.ROOT / "benchmarks" / "out"
    out.mkdir(parents=True, exist_ok=True)
    rec = {"rec": args.rec, "overrides": args.overrides, "t_mid_s": (tm - t[0]).tolist(), "L_ours": Lo.tolist(), "L_gm": Lg.tolist(),
           "turn_ours_deg": np.rad2deg(yo).tolist(), "turn_gm_deg": np.rad2deg(yg).tolist(), "dir_diff_deg": np.rad2deg(dpsi).tolist(),
           "closure_ours_h": C_o.tolist(), "closure_gm_h": C_g.tolist(), "start": start.tolist(), "length_part": length_part.tolist(),
           "heading_part": heading_part.tolist(), "end": end.tolist(),
           "bw_ours_dps": np.rad2deg(tr.bw).tolist() if tr.bw is not None else None, "t_est_s": (est.t_s - t[0]).tolist()}
    stem = f"xio_strides_{args.rec}{'_' + args.tag if args.tag else ''}"
    (out / f"{stem}.json").write_text(json.dumps(rec))
    np.savez(out / f"{stem}.npz", t_s=t - t[0], t_est_s=est.t_s - t[0], p_ours=po, q_ours=tr.q_L, stance_ours=est.stance["foot_r"],
             p_gm=pg, q_gm_xyzw=g["q_xyzw"], zupt_gm=g["zupt"], stances_gm=S)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
