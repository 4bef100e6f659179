"""Figures on the real recordings and the stance detector while biking.

    python benchmarks/real.py [--out benchmarks/out] [--data ../shared/data/real/imu] [--skip-bike] [--skip-xio]
                              [--models "NAME;NAME..."]   # only these FOOT_VARIANTS besides the default

Writes ``real.json`` and ``real.md`` into the output directory:
- x-io foot-mounted walks (``xio_gait_tracking/short_walk.csv``, ``long_walk.csv``): the
  single-foot tracker with contacts (smoother, no GNSS); the loop-closure error
  (docs/metrics.md) = |p_end - p_start| of the foot (the walk is a closed loop), 3D and
  horizontal, for four clocks: the importer's (every
  stamp on its own slot of the fitted 398.3 Hz clock, duplicates dropped, gaps filled), the
  importer's slots at the nominal 400 Hz, and every row taken as a sample at the nominal
  400 Hz or at the raw rows-per-span rate (397.4 Hz), the two ways gaitmap reads the file;
  and, on the importer's clock, the foot terms switched off one at a time (``FOOT_VARIANTS``:
  stance-height prior, tilt in stance, contact-point zero velocity with the rolling-foot
  detector, the forefoot pivot at the toe tip instead of the ball) and all together (the model before them); 3-D, horizontal and vertical apart;
  gaitmap's RtsKalman (``benchmarks/peers/gaitmap_peer.py`` in its own environment,
  ``bash benchmarks/peers/setup_gaitmap.sh``) on the same four streams, with ``level_walking``
  on and off (marked unavailable when the environment is absent);
- Xsens trials (``ipol_gait_voisard2023/*.json``): pelvis + feet (smoother, no GNSS); per
  foot the share of annotated stances with a zero-velocity flag and the share of flags in an
  annotated swing, at the IMU samples (the detector), at the 10 Hz instants (what the
  estimator applies) and, with the zero velocity at every stance sample on, at the samples that
  term uses (runs down to ``stance.sample_min_stance_s``); the walked distance of each leg of the trip (horizontal displacement
  of pelvis and feet from the trial start to the U-turn start, and from the U-turn end to the
  trial end); with the default model and with none of the foot terms; and gaitmap's RtsKalman
  on each foot stream of the same trials in the same run (its own ZUPT detector, ``level_walking``
  on and off): the same legs (``metrics.walk_legs``) and stance coverage for its track, our
  legs of pelvis, feet and the feet's mean beside it, and where each foot is in its gait cycle
  at the four annotated boundaries (from the annotations alone: the reference question);
- the simulated bike ride (``gnssmocap simulate --scenario biking``, seed 0, 240 s): stance
  flagged while the bike moves faster than 0.05 m/s (outside the true stops), per foot.
One detector default (``StanceConfig()``) throughout; nothing is tuned per recording.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from gnssmocap import api
from gnssmocap.estimator.metrics import walk_legs
from gnssmocap.estimator.stance import StanceConfig, detect_stance_samples, stance_agreement
from gnssmocap.io.datasets.voisard import read_voisard_trial
from gnssmocap.io.imu_import import ImportOptions, import_imu
from gnssmocap.io.imu_presets import XIO_NOMINAL_RATE_HZ
from gnssmocap.io.session import ImuStream, Session, Subject

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "real" / "imu"
#: x-io's own method's 3-D result (as reported with the recordings; not run here)
XIO_REFERENCE_M = {"short_walk": {"x-io": 0.082}, "long_walk": {"x-io": 0.421}}
#: the gaitmap peer (``benchmarks/peers/gaitmap_peer.py``) and its own environment
#: (``bash benchmarks/peers/setup_gaitmap.sh``); without it the peer's columns say unavailable
GAITMAP_PYTHON = ROOT / "benchmarks" / "peers" / ".venv-gaitmap" / "bin" / "python"
GAITMAP_PEER = ROOT / "benchmarks" / "peers" / "gaitmap_peer.py"
XIO_HEIGHT_M = 1.80  # not given by x-io; only the (unused) body model depends on it
MOVING_MPS = 0.05  # the bike "moves" above this speed (outside its true stops)


def rows_as_samples(path: Path, rate_hz: float, segment: str = "foot_r") -> ImuStream:
    """Every data row of an x-io CSV as one sample at ``rate_hz`` (duplicates kept, gaps closed):
    ``gnssmocap import imu --rows-are-samples --rate HZ``."""
    return import_imu(path, segment, options=ImportOptions(rate_hz=rate_hz, rows_are_samples=True)).stream


#: the foot terms switched one at a time (``--set`` assignments) against the default, the
#: zero-velocity sigma without its turning part, the rolling-foot detector (off by default)
#: switched on, and the model without any of them (zero velocity at the sensor point with a
#: constant sigma: the model before them)
FOOT_VARIANTS: dict[str, list[str]] = {
    "default": [],
    "stance-height prior off": ['terms.stance_height="off"'],
    # the rolling law's forefoot pivot at the toe tip (the model before the ball of the foot)
    "forefoot pivot at the toe tip": ['terms.forefoot_pivot="toe"'],
    "forefoot pivot at the toe tip, stance-height prior off": ['terms.forefoot_pivot="toe"', 'terms.stance_height="off"'],
    "tilt in stance off": ['terms.stance_tilt="off"'],
    "sensor-point zero velocity": ['terms.contact_point="sensor"'],
    "constant zero-velocity sigma (no turning part)": ["sigmas.zero_velocity_turn_m=1e-9"],
    "rolling-foot detector on": ["stance.rolling_gyr_radps=1.0"],
    "foot's bias about up from the still interval": ["foot_bias_up_from_run=false"],
    "weight shift before the first step not restored": ["stance.swing_restores_peeled=false"],
    "both (the default before them)": ["foot_bias_up_from_run=false", "stance.swing_restores_peeled=false"],
    # the foot's still run with its first seconds (the gyro settling after the start) in its mean about up
    "foot's bias about up over its whole still run (settling kept)": ["foot_bias_up_settle_s=0"],
    # the first 2 s left out whatever they read (the rule before the settle test)
    "foot's bias about up: its still run's first 2 s always left out (no settle test)": ['foot_bias_up_settle_rule="always"'],
    "none of the foot terms": ['terms.stance_height="off"', 'terms.stance_tilt="off"', 'terms.contact_point="sensor"',
                               "sigmas.zero_velocity_turn_m=1e-9"],
    # zero velocity at every stance sample through the increments (docs/foot-terms.md), and
    # the same without the stance-height prior
    "stance samples on": ['terms.stance_samples="penalty"'],
    "stance samples on, uncovered intervals only": ['terms.stance_samples="penalty"', 'terms.stance_samples_where="uncovered"'],
    "stance samples on, stance-height prior off": ['terms.stance_samples="penalty"', 'terms.stance_height="off"'],
    # the most zero velocity on a rolling foot: both of the above (every 10-1 stance gets one)
    "rolling-foot detector and stance samples on": ["stance.rolling_gyr_radps=1.0", 'terms.stance_samples="penalty"'],
    # the per-stride rule: every stance between two swings gets an update, the weaker one of
    # ``sigmas.stride_zero_velocity_sigma`` where the detector found no still moment
    "every stance (per-stride rule) on": ["stance.every_stance=true"],
    "every stance on, stride lever 0.1 m": ["stance.every_stance=true", "sigmas.zero_velocity_stride_turn_m=0.1"],
    "every stance on, stride lever 0.4 m": ["stance.every_stance=true", "sigmas.zero_velocity_stride_turn_m=0.4"],
    # the per-stride rule's heel-strike guard on the detector's own flags (docs/real-recordings.md)
    "impact guard on": ["stance.impact_guard=true"],
    "impact guard and every stance on": ["stance.impact_guard=true", "stance.every_stance=true"],
    # a foot turning on the ground about the vertical (stance.pivot_gyr_radps, docs/real-recordings.md);
    # the pivot test and the per-stride rule are the default since issue 16's Awinda targets
    "pivot test on": ["stance.pivot_gyr_radps=1.0"],
    "pivot test and every stance on": ["stance.pivot_gyr_radps=1.0", "stance.every_stance=true"],
    "pivot test off": ["stance.pivot_gyr_radps=0"],
    "every stance off": ["stance.every_stance=false"],
    "pivot test and every stance off": ["stance.pivot_gyr_radps=0", "stance.every_stance=false"],
}


def xio_drift(stream: ImuStream, segment: str = "foot_r", overrides: list[str] = ()) -> dict:
    """Single-foot smoother with contacts, no GNSS: the drift of a closed-loop walk."""
    s = Session(imus={segment: stream}, subject=Subject(height_m=XIO_HEIGHT_M))
    t0 = time.perf_counter()
    est = api.estimate(s, api.EstimatorConfig(sensor_set=f"single_{segment}").with_overrides(list(overrides)))
    wall = time.perf_counter() - t0
    p = est.sensors[segment].p_L
    return {
        "drift_3d_m": float(np.linalg.norm(p[-1] - p[0])),
        "drift_h_m": float(np.linalg.norm(p[-1, :2] - p[0, :2])),
        "drift_v_m": float(p[-1, 2] - p[0, 2]),
        "path_h_m": float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))),
        "stance_instants_share": float(np.mean(est.stance[segment])),
        "converged": bool(est.converged),
        "iterations": int(est.stats.iterations),
        "wall_s": wall,
    }


def gaitmap_runs(streams: dict, python: Path = GAITMAP_PYTHON, tracks: bool = False, zupt_threshold_dps: float | None = None) -> dict | str:
    """gaitmap's RtsKalman with ``level_walking`` on and off on each of these streams, in its
    own environment: ``{key: {"on": run, "off": run}}``, or a one-line reason when the peer is
    unavailable (no environment, or the peer failed). With ``tracks`` each run also carries its
    track at the stream's samples: ``p`` (N, 3) m (gaitmap's world frame, z up; its state after
    each sample, the initial state dropped) and ``zupt`` (N,) bool (gaitmap's own detector).
    ``zupt_threshold_dps``: its detector's threshold (default: gaitmap's, 34 deg/s)."""
    if not Path(python).is_file():
        return f"unavailable: no {Path(python).relative_to(ROOT) if Path(python).is_relative_to(ROOT) else python} (bash benchmarks/peers/setup_gaitmap.sh)"
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for i, (key, st) in enumerate(streams.items()):
            paths[key] = str(Path(tmp) / f"stream{i}.npz")
            np.savez(paths[key], t_s=st.t_s, acc_S=st.acc_S, gyr_S=st.gyr_S)
        out = Path(tmp) / "gaitmap.json"
        proc = subprocess.run([str(python), str(GAITMAP_PEER), *paths.values(), "-o", str(out)]
                              + (["--trajectory", tmp] if tracks else [])
                              + ([] if zupt_threshold_dps is None else ["--zupt-threshold-dps", str(zupt_threshold_dps)]),
                              capture_output=True, text=True)
        if proc.returncode != 0 or not out.is_file():
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            return f"unavailable: gaitmap_peer.py exited {proc.returncode}: {last[:200]}"
        res = json.loads(out.read_text())
        by_path = {}
        for r in res["runs"]:
            lv = "on" if r["level_walking"] else "off"
            run = {**r, "peer": res["peer"]}
            if tracks:
                n = len(streams[next(k for k, v in paths.items() if v == r["stream"])].t_s)
                with np.load(Path(tmp) / f"{Path(r['stream']).stem}_{lv}.npz") as d:
                    run["p"] = d["p"][1:n + 1] if len(d["p"]) == n + 1 else d["p"][:n]
                    run["zupt"] = np.zeros(n, bool)
                    for a, b in d["zupt"]:
                        run["zupt"][int(a):int(b)] = True
            by_path.setdefault(r["stream"], {})[lv] = run
    return {key: by_path[p] for key, p in paths.items()}


def xio(data: Path, models: tuple[str, ...] | None = None) -> list[dict]:
    rows = []
    recordings = {}
    for name in ("short_walk", "long_walk"):
        path = data / "xio_gait_tracking" / f"{name}.csv"
        if not path.is_file():
            continue
        imp = import_imu(path, "foot_r")
        c = imp.report.clock
        st = imp.stream
        recordings[name] = (st, {
            f"importer: stamps on slots, fitted {c.rate_hz:.3f} Hz": st,
            f"importer slots at nominal {XIO_NOMINAL_RATE_HZ:g} Hz": replace(st, t_s=st.t_s[0] + np.arange(len(st.t_s)) / XIO_NOMINAL_RATE_HZ),
            f"rows as samples at nominal {XIO_NOMINAL_RATE_HZ:g} Hz": rows_as_samples(path, XIO_NOMINAL_RATE_HZ),
            f"rows as samples at rows/span {c.rate_rows_hz:.3f} Hz": rows_as_samples(path, c.rate_rows_hz),
        })
    # one peer process for every stream (numba compiles once)
    peer = gaitmap_runs({(name, label): v for name, (_, variants) in recordings.items() for label, v in variants.items()})
    for name, (st, variants) in recordings.items():
        runs = [(label, stream, "default", []) for label, stream in variants.items()]
        first = next(iter(variants))
        runs += [(first, st, m, ov) for m, ov in FOOT_VARIANTS.items() if m != "default" and (models is None or m in models)]
        for label, stream, model, ov in runs:
            r = {"recording": name, "clock": label, "model": model, **xio_drift(stream, overrides=ov)}
            r.update({f"ref_{k}_m": v for k, v in XIO_REFERENCE_M[name].items()})
            if model == "default":
                g = r["gaitmap"] = peer if isinstance(peer, str) else peer[(name, label)]
                if not isinstance(g, str):
                    print(f"  gaitmap level_walking on: {g['on']['drift_3d_m']:.3f} (h {g['on']['drift_h_m']:.3f}, "
                          f"v {g['on']['drift_v_m']:+.3f}); off: {g['off']['drift_3d_m']:.3f} "
                          f"(h {g['off']['drift_h_m']:.3f}, v {g['off']['drift_v_m']:+.3f})", flush=True)
            rows.append(r)
            print(f"xio {name} {label} [{model}]: loop-closure error {r['drift_3d_m']:.3f} m (h {r['drift_h_m']:.3f}, "
                  f"v {r['drift_v_m']:+.3f})", flush=True)
    return rows


#: the legs averaged over the two feet (``metrics.walk_legs`` keys)
FEET_MEAN_KEYS = ("out_m", "back_m", "to_turn_m", "from_turn_m")


def leg_distances(est, trial) -> dict:
    """Horizontal displacement (m) of each segment over the two legs of the trip
    (``metrics.walk_legs``), and the mean of the two feet's."""
    out = {seg: walk_legs(est.t_s, est.segments[seg].p_L, trial.trial_s, trial.uturn_s) for seg in ("pelvis", "foot_l", "foot_r")}
    out["feet_mean"] = {k: 0.5 * (out["foot_l"][k] + out["foot_r"][k]) for k in FEET_MEAN_KEYS}
    return out


#: the trial's four boundaries, as ``GaitTrial`` fields and positions
BOUNDARIES = (("trial start", "trial_s", 0), ("U-turn start", "uturn_s", 0), ("U-turn end", "uturn_s", 1), ("trial end", "trial_s", 1))


def boundary_phases(trial) -> dict:
    """Where each foot is in its gait cycle at each annotated boundary, from the annotations
    alone (no estimator): ``{boundary: {foot: "stance" | "swing NN %"}}``, the share of that
    swing (toe-off -> heel strike) done at the boundary. A foot in swing at a boundary has
    walked part of a step that its leg counts and the other foot's does not."""
    out = {}
    for name, field, i in BOUNDARIES:
        t = getattr(trial, field)[i]
        out[name] = {}
        for foot in ("foot_l", "foot_r"):
            sw = trial.swings_s[foot]
            inside = np.flatnonzero((sw[:, 0] < t) & (sw[:, 1] > t))
            out[name][foot] = (f"swing {100 * (t - sw[inside[0], 0]) / (sw[inside[0], 1] - sw[inside[0], 0]):.0f} %"
                               if inside.size else "stance")
    return out


#: gaitmap's ZUPT threshold besides its default (34 deg/s): 1 rad/s, what our rolling-foot
#: detector uses (``stance.rolling_gyr_radps``); on the fast walker (10-1) it gives the peer an
#: update in nearly every stance
PEER_ROLLING_DPS = float(np.rad2deg(1.0))


#: a flag this close to an annotated toe-off or heel strike is within the annotation's
#: resolution (one sample at 100 Hz)
EVENT_TOLERANCE_S = 0.0101


def swing_flag_kinds(t_s: np.ndarray, flags: np.ndarray, trial, foot: str) -> dict:
    """The zero-velocity flags inside annotated swings of ``foot`` (within the trial), by kind:
    ``at_event`` (within ``EVENT_TOLERANCE_S`` of the swing's toe-off or heel strike),
    ``in_uturn`` (inside the annotated U-turn, where the feet shuffle) and ``elsewhere``."""
    t = np.asarray(t_s, float)
    f = np.asarray(flags, bool)
    lo, hi = trial.trial_s
    ua, ub = trial.uturn_s
    out = {"at_event": 0, "in_uturn": 0, "elsewhere": 0}
    for a, b in trial.swings_s[foot]:
        for ti in t[f & (t > a + 1e-9) & (t < b - 1e-9) & (t >= lo - 1e-9) & (t <= hi + 1e-9)]:
            kind = "at_event" if min(ti - a, b - ti) <= EVENT_TOLERANCE_S else "in_uturn" if ua <= ti <= ub else "elsewhere"
            out[kind] += 1
    return out


def ipol_peer(data: Path, python: Path = GAITMAP_PYTHON, zupt_threshold_dps: float | None = None) -> list[dict] | str:
    """gaitmap's RtsKalman on each Awinda foot stream (one process for all: numba compiles
    once), with ``level_walking`` on and off: per trial and foot the legs of its track
    (``metrics.walk_legs``) and the stance coverage of its own ZUPT detector at the samples
    (``stance_agreement``), the figures ``ipol`` gives for ours. ``zupt_threshold_dps``: its
    detector's threshold (default gaitmap's 34 deg/s)."""
    folder = data / "ipol_gait_voisard2023"
    trials = {js.stem: read_voisard_trial(folder, js.stem)
              for js in sorted(folder.glob("*.json"), key=lambda p: [int(x) for x in p.stem.split("-")])}
    peer = gaitmap_runs({(n, f): tr.session.imus[f] for n, tr in trials.items() for f in ("foot_l", "foot_r")}, python, tracks=True,
                        zupt_threshold_dps=zupt_threshold_dps)
    if isinstance(peer, str):
        return peer
    rows = []
    for name, tr in trials.items():
        row = {"trial": name, "peer": peer[(name, "foot_l")]["on"]["peer"], "boundaries": boundary_phases(tr),
               "zupt_threshold_dps": 34.0 if zupt_threshold_dps is None else zupt_threshold_dps}
        for lv in ("on", "off"):
            legs = {}
            for foot in ("foot_l", "foot_r"):
                t = tr.session.imus[foot].t_s
                g = peer[(name, foot)][lv]
                legs[foot] = walk_legs(t, g["p"], tr.trial_s, tr.uturn_s)
                row.setdefault(foot, {})["samples"] = stance_agreement(t, g["zupt"], tr.swings_s[foot], tr.trial_s).to_dict()
                row[foot]["swing_flag_kinds"] = swing_flag_kinds(t, g["zupt"], tr, foot)
            legs["feet_mean"] = {k: 0.5 * (legs["foot_l"][k] + legs["foot_r"][k]) for k in FEET_MEAN_KEYS}
            row[f"legs_{lv}"] = legs
        rows.append(row)
        L = row["legs_off"]
        print(f"ipol {name} [gaitmap, {row['zupt_threshold_dps']:.0f} deg/s]: foot_l {L['foot_l']['out_m']:.2f} / {L['foot_l']['back_m']:.2f} m, foot_r "
              f"{L['foot_r']['out_m']:.2f} / {L['foot_r']['back_m']:.2f} m; "
              + ", ".join(f"{f} {row[f]['samples']['stances_with_zupt']}/{row[f]['samples']['stances']}" for f in ("foot_l", "foot_r")),
              flush=True)
    return rows


def ipol(data: Path, models: tuple[str, ...] = ("default", "none of the foot terms")) -> list[dict]:
    folder = data / "ipol_gait_voisard2023"
    rows = []
    for js, model in ((j, m) for j in sorted(folder.glob("*.json"), key=lambda p: [int(x) for x in p.stem.split("-")])
                      for m in models):
        trial = read_voisard_trial(folder, js.stem)
        t0 = time.perf_counter()
        cfg = api.EstimatorConfig(sensor_set="pelvis_feet").with_overrides(FOOT_VARIANTS[model])
        est = api.estimate(trial.session, cfg)
        wall = time.perf_counter() - t0
        row = {"trial": js.stem, "model": model, "height_m": trial.session.subject.height_m, "height_source": trial.height_source,
               "converged": bool(est.converged), "iterations": int(est.stats.iterations), "wall_s": wall,
               "gnss_terms": any("GNSS" in line for line in est.log)}
        for foot in ("foot_l", "foot_r"):
            s = trial.session.imus[foot]
            det = detect_stance_samples(s, cfg.stance)
            row[foot] = {
                "samples": stance_agreement(s.t_s, det, trial.swings_s[foot], trial.trial_s).to_dict(),
                "instants": stance_agreement(est.t_s, est.stance[foot], trial.swings_s[foot], trial.trial_s).to_dict(),
                "swing_flag_kinds": swing_flag_kinds(s.t_s, det, trial, foot),
                "swing_flag_kinds_instants": swing_flag_kinds(est.t_s, est.stance[foot], trial, foot),
            }
            if cfg.terms.stance_samples != "off":  # the flags of the zero velocity at every stance sample
                row[foot]["term_samples"] = stance_agreement(
                    s.t_s, detect_stance_samples(s, cfg.stance, cfg.stance.sample_min_stance_s), trial.swings_s[foot],
                    trial.trial_s).to_dict()
        row["legs"] = leg_distances(est, trial)
        rows.append(row)
        L = row["legs"]["pelvis"]
        print(f"ipol {js.stem} [{model}]: pelvis out {L['out_m']:.2f} m back {L['back_m']:.2f} m; "
              + ", ".join(f"{f} {row[f]['samples']['stances_with_zupt']}/{row[f]['samples']['stances']}" for f in ("foot_l", "foot_r")),
              flush=True)
    return rows


def bike() -> dict:
    s = api.simulate(scenario="biking", seed=0)
    speed = np.linalg.norm(s.truth.segments["pelvis"].v_L, axis=1)
    out = {"duration_s": float(s.truth.t_s[-1]), "moving_above_mps": MOVING_MPS}
    for cfg_name, cfg in (("default", StanceConfig()), ("without gravity-consistency test", StanceConfig(consistency_window_s=0.0))):
        r = {}
        for foot in ("foot_l", "foot_r"):
            st = s.imus[foot]
            det = detect_stance_samples(st, cfg)
            moving = speed > MOVING_MPS
            r[foot] = {
                "stance_moving_s": float(np.sum(det & moving) / st.rate_hz),
                "stance_moving_share_of_samples": float(np.mean(det & moving)),
                "max_speed_in_stance_mps": float(speed[det].max()) if det.any() else 0.0,
                "true_stop_detected_share": float(np.mean(det[speed < 1e-9])),
            }
        out[cfg_name] = r
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


LEG_BAND_M = (9.7, 10.3)  # the target: every leg within 10 +- 0.3 m


def _legs_outside(legs: dict, keys=("pelvis", "foot_l", "foot_r")) -> list[str]:
    return [f"{k} {d} {legs[k][f'{d}_m']:.2f}" for k in keys if k in legs for d in ("out", "back")
            if not LEG_BAND_M[0] <= legs[k][f"{d}_m"] <= LEG_BAND_M[1]]


def awinda_side_by_side(ours_rows: list[dict], peer, peer_rolling=None) -> list[str]:
    """Markdown: ours (default model) and gaitmap on the same Awinda trials, same run; then
    every model of ours that ran and gaitmap at both detector thresholds (``peer_rolling``:
    the runs of ``ipol_peer(zupt_threshold_dps=PEER_ROLLING_DPS)``), feet only."""
    L = ["## Xsens trials side by side with gaitmap's RtsKalman (same streams, same run)", ""]
    if isinstance(peer, str):
        return L + [f"gaitmap: {peer}", ""]
    ours = {r["trial"]: r for r in ours_rows if r.get("model", "default") == "default"}
    L += ["Stances with a zero-velocity update / flags inside an annotated swing, per foot: ours at the 10 Hz instants "
          "(what the estimator applies) and at the IMU samples (our detector), gaitmap at the samples (its own "
          "detector: gyro norm below 34 deg/s over 0.05 s windows).", "",
          "| trial | foot | ours, instants | ours, samples | gaitmap, samples | ratio of stances ours (instants) / gaitmap |",
          "|---|---|---|---|---|---|"]
    cov = lambda a: (f"{a['stances_with_zupt']}/{a['stances']} ({_pct(a['share_stances_with_zupt'])}) / "  # noqa: E731
                     f"{a['flagged_in_swing']}/{a['flagged']} ({_pct(a['share_flagged_in_swing'])})")
    for g in peer:
        o = ours.get(g["trial"])
        for f in ("foot_l", "foot_r"):
            gs = g[f]["samples"]
            if o:
                oi = o[f]["instants"]
                ratio = f"{oi['stances_with_zupt'] / gs['stances_with_zupt']:.2f}" if gs["stances_with_zupt"] else "-"
                L.append(f"| {g['trial']} | {f} | {cov(oi)} | {cov(o[f]['samples'])} | {cov(gs)} | {ratio} |")
            else:
                L.append(f"| {g['trial']} | {f} | - | - | {cov(gs)} | - |")
    L += ["", "Legs (horizontal displacement, m; out = trial start -> U-turn start, back = U-turn end -> trial end; "
          "nominal 10 m each); feet mean = the mean of the two feet's legs. gaitmap's legs are horizontal, so "
          "`level_walking` moves them only through the coupled states; its vertical is the foot's height change "
          "over the trial (0 by construction with level_walking on).", "",
          "| trial | leg | ours pelvis | ours foot_l | ours foot_r | ours feet mean | ours foot_l - foot_r | gaitmap (off) foot_l | foot_r | feet mean | foot_l - foot_r | gaitmap (on) foot_l / foot_r |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in peer:
        o = ours.get(g["trial"], {}).get("legs")
        for d in ("out", "back"):
            k = f"{d}_m"
            gf, gn = g["legs_off"], g["legs_on"]
            oc = (f"{o['pelvis'][k]:.2f} | {o['foot_l'][k]:.2f} | {o['foot_r'][k]:.2f} | {o['feet_mean'][k]:.2f} | "
                  f"{o['foot_l'][k] - o['foot_r'][k]:+.2f}") if o else "- | - | - | - | -"
            L.append(f"| {g['trial']} | {d} | {oc} | {gf['foot_l'][k]:.2f} | {gf['foot_r'][k]:.2f} | {gf['feet_mean'][k]:.2f} | "
                     f"{gf['foot_l'][k] - gf['foot_r'][k]:+.2f} | {gn['foot_l'][k]:.2f} / {gn['foot_r'][k]:.2f} |")
    L += ["", "Vertical: each foot's height change from the trial start to its end (m; a level floor gives 0).", "",
          "| trial | ours foot_l | ours foot_r | gaitmap (off) foot_l | foot_r |", "|---|---|---|---|---|"]
    for g in peer:
        o = ours.get(g["trial"], {}).get("legs")
        oc = f"{o['foot_l']['start_to_end_v_m']:+.3f} | {o['foot_r']['start_to_end_v_m']:+.3f}" if o and "start_to_end_v_m" in o["foot_l"] else "- | -"
        L.append(f"| {g['trial']} | {oc} | {g['legs_off']['foot_l']['start_to_end_v_m']:+.3f} | {g['legs_off']['foot_r']['start_to_end_v_m']:+.3f} |")
    L += ["", f"Legs outside {LEG_BAND_M[0]:g}-{LEG_BAND_M[1]:g} m:", "",
          "| trial | ours (pelvis, feet) | ours, feet mean | gaitmap off (feet) | gaitmap off, feet mean |", "|---|---|---|---|---|"]
    for g in peer:
        o = ours.get(g["trial"], {}).get("legs")
        L.append(f"| {g['trial']} | {', '.join(_legs_outside(o)) or 'none' if o else '-'} | "
                 f"{', '.join(_legs_outside(o, ('feet_mean',))) or 'none' if o else '-'} | "
                 f"{', '.join(_legs_outside(g['legs_off'])) or 'none'} | {', '.join(_legs_outside(g['legs_off'], ('feet_mean',))) or 'none'} |")
    L += ["", "Where each foot is at the annotated boundaries (from the annotations alone): in stance, or the share "
          "of its swing done.", "", "| trial | " + " | ".join(n for n, _, _ in BOUNDARIES) + " |", "|---|---|---|---|---|"]
    for g in peer:
        b = g["boundaries"]
        L.append(f"| {g['trial']} | " + " | ".join(f"l {b[n]['foot_l']}, r {b[n]['foot_r']}" for n, _, _ in BOUNDARIES) + " |")
    L.append("")
    L += ["Every model of ours in this run and gaitmap (level_walking off) at its default detector threshold and at "
          f"{PEER_ROLLING_DPS:.0f} deg/s (1 rad/s): stances with an update (ours at the instants, gaitmap at the samples) "
          "and flags in swings, per foot; the feet's legs out / back (m) and their mean; legs outside "
          f"{LEG_BAND_M[0]:g}-{LEG_BAND_M[1]:g} m among the four feet's legs.", "",
          "| trial | estimator | foot_l stances / in swing | foot_r stances / in swing | foot_l out / back | foot_r out / back | feet mean out / back | feet legs outside |",
          "|---|---|---|---|---|---|---|---|"]
    c2 = lambda a: f"{a['stances_with_zupt']}/{a['stances']} / {a['flagged_in_swing']}"  # noqa: E731
    lg = lambda d: f"{d['out_m']:.2f} / {d['back_m']:.2f}"  # noqa: E731
    peers = [(f"gaitmap {g0.get('zupt_threshold_dps', 34.0):.0f} deg/s", {g["trial"]: g for g in gs})
             for gs in (peer, peer_rolling) if gs and not isinstance(gs, str) for g0 in gs[:1]]
    for g in peer:
        name = g["trial"]
        for r in ours_rows:
            if r["trial"] == name:
                o = r["legs"]
                L.append(f"| {name} | ours [{r.get('model', 'default')}] | {c2(r['foot_l']['instants'])} | {c2(r['foot_r']['instants'])} | "
                         f"{lg(o['foot_l'])} | {lg(o['foot_r'])} | {lg(o['feet_mean'])} | {len(_legs_outside(o, ('foot_l', 'foot_r')))} |")
        for label, by in peers:
            if name in by:
                q = by[name]
                o = q["legs_off"]
                L.append(f"| {name} | {label} | {c2(q['foot_l']['samples'])} | {c2(q['foot_r']['samples'])} | "
                         f"{lg(o['foot_l'])} | {lg(o['foot_r'])} | {lg(o['feet_mean'])} | {len(_legs_outside(o, ('foot_l', 'foot_r')))} |")
    L += ["", "Flags inside annotated swings by kind (at the samples; ours: our detector, at the instants in brackets): "
          f"within {1000 * EVENT_TOLERANCE_S:.0f} ms of the swing's toe-off or heel strike (the annotation's resolution) / "
          "inside the annotated U-turn / elsewhere.", "",
          "| trial | estimator | foot_l | foot_r |", "|---|---|---|---|"]
    kd = lambda k: f"{k['at_event']} / {k['in_uturn']} / {k['elsewhere']}"  # noqa: E731
    for g in peer:
        name = g["trial"]
        for r in ours_rows:
            if r["trial"] == name and "swing_flag_kinds" in r["foot_l"]:
                L.append(f"| {name} | ours [{r.get('model', 'default')}] | "
                         + " | ".join(f"{kd(r[f]['swing_flag_kinds'])} ({kd(r[f]['swing_flag_kinds_instants'])})" for f in ("foot_l", "foot_r")) + " |")
        for label, by in peers:
            if name in by and "swing_flag_kinds" in by[name]["foot_l"]:
                L.append(f"| {name} | {label} | " + " | ".join(kd(by[name][f]["swing_flag_kinds"]) for f in ("foot_l", "foot_r")) + " |")
    L += ["", "Without the U-turn's annotation: the trial start to the turning point (where the foot is farthest "
          "from the start) / the turning point to the trial end (m), per foot and their mean, and each foot's "
          "horizontal distance from its start at the trial end (the protocol walks back to the start).", "",
          "| trial | estimator | foot_l | foot_r | feet mean | start to end foot_l / foot_r |", "|---|---|---|---|---|---|"]
    tt = lambda d: f"{d['to_turn_m']:.2f} / {d['from_turn_m']:.2f}"  # noqa: E731
    se = lambda o: f"{o['foot_l']['start_to_end_m']:.2f} / {o['foot_r']['start_to_end_m']:.2f}"  # noqa: E731
    for g in peer:
        name = g["trial"]
        for r in ours_rows:
            if r["trial"] == name and "to_turn_m" in r["legs"]["foot_l"]:
                o = r["legs"]
                L.append(f"| {name} | ours [{r.get('model', 'default')}] | {tt(o['foot_l'])} | {tt(o['foot_r'])} | {tt(o['feet_mean'])} | {se(o)} |")
        for label, by in peers:
            if name in by and "to_turn_m" in by[name]["legs_off"]["foot_l"]:
                o = by[name]["legs_off"]
                L.append(f"| {name} | {label} | {tt(o['foot_l'])} | {tt(o['foot_r'])} | {tt(o['feet_mean'])} | {se(o)} |")
    L.append("")
    return L


def markdown(res: dict) -> str:
    L = ["# Real recordings and the stance detector while biking", "", "`python benchmarks/real.py` (figures below).", ""]
    if res.get("xio"):
        L += ["## x-io foot-mounted walks: single-foot tracker, contacts, smoother, no GNSS", "",
              "| recording | clock | model | loop-closure error 3D (m) | horizontal (m) | vertical (m) | path (m) | reference 3D (m) |",
              "|---|---|---|---|---|---|---|---|"]
        for r in res["xio"]:
            ref = ", ".join(f"{k[4:-2]} {v:.3f}" for k, v in r.items() if k.startswith("ref_"))
            L.append(f"| {r['recording']} | {r['clock']} | {r.get('model', 'default')} | {r['drift_3d_m']:.3f} | {r['drift_h_m']:.3f} | "
                     f"{r['drift_v_m']:+.3f} | {r['path_h_m']:.1f} | {ref} |")
        L.append("")
        peer_rows = [r for r in res["xio"] if r.get("model") == "default" and "gaitmap" in r]
        if peer_rows:
            L += ["### Side by side with gaitmap's RtsKalman (same imported streams, same run)", "",
                  "3-D / horizontal / vertical (m). gaitmap's `level_walking` (its default) pulls the height to 0 at "
                  "every ZUPT: a flat floor only; its vertical is then 0 by construction.", "",
                  "| recording | clock | gnssmocap (default) | gaitmap, level_walking on | gaitmap, level_walking off | ratio ours / gaitmap off: 3-D, h |",
                  "|---|---|---|---|---|---|"]
            for r in peer_rows:
                g = r["gaitmap"]
                ours = f"{r['drift_3d_m']:.3f} / {r['drift_h_m']:.3f} / {r['drift_v_m']:+.3f}"
                if isinstance(g, str):
                    L.append(f"| {r['recording']} | {r['clock']} | {ours} | {g} | {g} | - |")
                    continue
                f = lambda x: f"{x['drift_3d_m']:.3f} / {x['drift_h_m']:.3f} / {x['drift_v_m']:+.3f}"  # noqa: E731
                L.append(f"| {r['recording']} | {r['clock']} | {ours} | {f(g['on'])} | {f(g['off'])} | "
                         f"{r['drift_3d_m'] / g['off']['drift_3d_m']:.2f}, {r['drift_h_m'] / g['off']['drift_h_m']:.2f} |")
            L.append("")
    if res.get("ipol"):
        L += ["## Xsens trials (Voisard et al. 2023): pelvis + feet, smoother, no GNSS", "",
              "Stances with a zero-velocity flag / flags inside an annotated swing, per foot, at the IMU samples "
              "(detector) and at the 10 Hz instants (estimator); walked distance of each leg (horizontal displacement).", "",
              "| trial | model | foot | stances with ZUPT (samples) | flags in swing (samples) | stances with ZUPT (instants) | flags in swing (instants) | stance-sample term: stances / flags in swing |",
              "|---|---|---|---|---|---|---|---|"]
        for r in res["ipol"]:
            for f in ("foot_l", "foot_r"):
                a, b = r[f]["samples"], r[f]["instants"]
                L.append(f"| {r['trial']} | {r.get('model', 'default')} | {f} | {a['stances_with_zupt']}/{a['stances']} ({_pct(a['share_stances_with_zupt'])}) | "
                         f"{a['flagged_in_swing']}/{a['flagged']} ({_pct(a['share_flagged_in_swing'])}) | "
                         f"{b['stances_with_zupt']}/{b['stances']} ({_pct(b['share_stances_with_zupt'])}) | "
                         f"{b['flagged_in_swing']}/{b['flagged']} ({_pct(b['share_flagged_in_swing'])}) | "
                         + (f"{c['stances_with_zupt']}/{c['stances']} ({_pct(c['share_stances_with_zupt'])}) / "
                            f"{c['flagged_in_swing']}/{c['flagged']} ({_pct(c['share_flagged_in_swing'])}) |"
                            if (c := r[f].get("term_samples")) else "- |"))
        L += ["", "| trial | model | height (m) | pelvis out / back (m) | foot_l out / back (m) | foot_r out / back (m) | pelvis start-to-end (m) | converged | wall (s) |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in res["ipol"]:
            g = r["legs"]
            L.append(f"| {r['trial']} | {r.get('model', 'default')} | {r['height_m']:.2f} ({r['height_source']}) | "
                     + " | ".join(f"{g[s]['out_m']:.2f} / {g[s]['back_m']:.2f}" for s in ("pelvis", "foot_l", "foot_r"))
                     + f" | {g['pelvis']['start_to_end_m']:.2f} | {r['converged']} | {r['wall_s']:.1f} |")
        L.append("")
    if res.get("ipol_gaitmap") is not None:
        L += awinda_side_by_side(res.get("ipol") or [], res["ipol_gaitmap"], res.get("ipol_gaitmap_rolling"))
    if res.get("bike"):
        b = res["bike"]
        L += [f"## Stance while biking (simulated, {b['duration_s']:.0f} s, seed 0): flags while the bike moves faster than {b['moving_above_mps']} m/s", "",
              "| detector | foot | stance while moving (s) | share of all samples | fastest bike speed with stance (m/s) | true stop detected |", "|---|---|---|---|---|---|"]
        for name in ("default", "without gravity-consistency test"):
            for f in ("foot_l", "foot_r"):
                r = b[name][f]
                L.append(f"| {name} | {f} | {r['stance_moving_s']:.2f} | {100 * r['stance_moving_share_of_samples']:.2f} % | "
                         f"{r['max_speed_in_stance_mps']:.2f} | {_pct(r['true_stop_detected_share'])} |")
        L.append("")
    return "\n".join(L)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--skip-bike", action="store_true")
    ap.add_argument("--skip-xio", action="store_true", help="only the Xsens trials (and the bike unless --skip-bike)")
    ap.add_argument("--models", default=None,
                    help="semicolon-separated FOOT_VARIANTS to run besides the default (x-io) and on the Xsens trials "
                         "(default: all on x-io; default, the default before them and none of the foot terms on the trials)")
    args = ap.parse_args()
    models = None if args.models is None else tuple(m.strip() for m in args.models.split(";") if m.strip())
    unknown = [m for m in models or () if m not in FOOT_VARIANTS]
    if unknown:
        ap.error(f"--models: unknown {unknown}; known: {list(FOOT_VARIANTS)}")
    warnings.simplefilter("ignore")
    res: dict = {"stance_config": StanceConfig().__dict__}
    if args.data.is_dir():
        if not args.skip_xio:
            res["xio"] = xio(args.data, models)
        res["ipol_gaitmap"] = ipol_peer(args.data)
        res["ipol_gaitmap_rolling"] = ipol_peer(args.data, zupt_threshold_dps=PEER_ROLLING_DPS)
        res["ipol"] = ipol(args.data, models=("default", "both (the default before them)", "none of the foot terms")
                           if models is None else ("default",) + tuple(m for m in models if m != "default"))
    else:
        print(f"no real data at {args.data}: skipped")
    if not args.skip_bike:
        res["bike"] = bike()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real.json").write_text(json.dumps(res, indent=1, default=float))
    (args.out / "real.md").write_text(markdown(res))
    print(f"wrote {args.out / 'real.json'} and {args.out / 'real.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
