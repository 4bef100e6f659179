"""gaitmap's RtsKalman on an imported foot-sensor stream: the ZUPT Kalman smoother peer.

Runs in the gaitmap virtual environment (``bash benchmarks/peers/setup_gaitmap.sh``), not in
the project's: gaitmap is a benchmark tool, not a dependency. Input: an ``.npz`` with the
stream as ``gnssmocap import imu`` made it (``t_s`` uniform (N,), ``acc_S`` m/s^2 (N, 3),
``gyr_S`` rad/s (N, 3), sensor frame); output: a JSON with, per stream and per
``level_walking`` setting (``--level-walking on|off|both``), the trajectory's final
displacement (``p[-1] - p[0]``, m, gaitmap's world frame: z up) and the share of samples with
a ZUPT. Several streams in one process share numba's compilation (~30 s).

    benchmarks/peers/.venv-gaitmap/bin/python benchmarks/peers/gaitmap_peer.py a.npz [b.npz ...] -o out.json [--trajectory DIR]
        [--zupt-threshold-dps 34]

gaitmap 2.6 ``RtsKalman`` defaults (error state: position, velocity, orientation; no sensor
biases; ZUPT variance 1e-7, velocity error variance 1e6, orientation error variance 0.1;
``NormZuptDetector``: gyro norm, 0.05 s windows, half overlap, maximum below 34 deg/s), with
``level_walking`` on (default: the height is pulled to 0 at every ZUPT, a flat floor) or off.
The initial orientation aligns the sensor's z with gravity from the mean specific force of the
first ``--still-s`` seconds (gaitmap's ``get_gravity_rotation``); the heading starts at 0.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("streams", nargs="+", help=".npz with t_s, acc_S (m/s^2), gyr_S (rad/s)")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--level-walking", choices=("on", "off", "both"), default="both")
    ap.add_argument("--still-s", type=float, default=0.5, help="initial still period for the gravity alignment (s)")
    ap.add_argument("--zupt-threshold-dps", type=float, default=34.0,
                    help="NormZuptDetector's inactive_signal_threshold (deg/s; gaitmap's RtsKalman default 34)")
    ap.add_argument("--trajectory", metavar="DIR", help="also write each run's track to DIR/<stream>_<on|off>.npz "
                    "(p (N,3) m, q_xyzw (N+1,4) sensor-to-world, zupt (M,2) sample ranges)")
    args = ap.parse_args()

    import importlib.metadata as md

    import pandas as pd
    from gaitmap.trajectory_reconstruction import RtsKalman
    from gaitmap.utils.consts import SF_ACC, SF_GYR
    from gaitmap.utils.rotations import get_gravity_rotation
    from gaitmap.zupt_detection import NormZuptDetector

    runs = []
    for path in args.streams:
        d = np.load(path)
        t, acc, gyr = d["t_s"], d["acc_S"], d["gyr_S"]
        rate = float((len(t) - 1) / (t[-1] - t[0]))
        data = pd.DataFrame(np.column_stack([acc, np.rad2deg(gyr)]), columns=[*SF_ACC, *SF_GYR])
        n0 = max(1, int(round(args.still_s * rate)))
        q0 = get_gravity_rotation(acc[:n0].mean(axis=0))
        for level in {"on": (True,), "off": (False,), "both": (True, False)}[args.level_walking]:
            t0 = time.perf_counter()
            # the detector RtsKalman uses by default, with its threshold as given
            det = NormZuptDetector(sensor="gyr", window_length_s=0.05, window_overlap=0.5, metric="maximum",
                                   inactive_signal_threshold=args.zupt_threshold_dps)
            kf = RtsKalman(initial_orientation=q0, level_walking=level, zupt_detector=det).estimate(data, sampling_rate_hz=rate)
            wall = time.perf_counter() - t0
            p = kf.position_.to_numpy()
            zupt = np.zeros(len(t), dtype=bool)
            for s, e in kf.zupts_[["start", "end"]].to_numpy():
                zupt[int(s):int(e)] = True
            if args.trajectory:
                from pathlib import Path

                name = Path(path).stem + ("_on" if level else "_off")
                np.savez(Path(args.trajectory) / f"{name}.npz", p=p, q_xyzw=kf.orientation_.to_numpy(),
                         zupt=kf.zupts_[["start", "end"]].to_numpy().astype(np.int64), rate_hz=rate)
            runs.append({
                "stream": path,
                "level_walking": level,
                "rate_hz": rate,
                "drift_3d_m": float(np.linalg.norm(p[-1] - p[0])),
                "drift_h_m": float(np.linalg.norm(p[-1, :2] - p[0, :2])),
                "drift_v_m": float(p[-1, 2] - p[0, 2]),
                "path_h_m": float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))),
                "zupt_share": float(zupt.mean()),
                "wall_s": wall,
            })
    out = {"peer": f"gaitmap {md.version('gaitmap')} RtsKalman", "zupt_threshold_dps": args.zupt_threshold_dps, "runs": runs}
    with open(args.output, "w") as f:
        json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
