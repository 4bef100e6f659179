"""The accuracy and solver metrics — one implementation, used by tests, benchmarks and ``evaluate``.

Each metric's definition (formula, frame, instants, unit), name and label is in
``docs/metrics.md``; this module implements them and :data:`METRIC_LABELS` holds the labels.
Against ground truth, over the processing instants of the result:
- ``pelvis_rmse_h_m`` / ``pelvis_rmse_v_m``: RMSE of the pelvis segment origin (mid-hip),
  horizontal (east-north norm) and vertical;
- ``final_error_h_m``: horizontal error at the last instant; ``distance_m``: the true pelvis'
  horizontal path length; ``drift_pct = 100 final_error_h_m / distance_m`` (the end drift);
  ``displacement_drift_pct``: the same for the error of the displacement from the first
  instant (removes the initial-position error of the first GNSS fix: the drift proper);
- ``heading_rmse_deg``: pelvis heading (forward axis on the horizontal plane);
- ``knee_flex_rmse_deg`` / ``hip_flex_rmse_deg``: flexion angles (rotation of the child
  segment about the parent's y axis; knee flexion positive with the shank backwards, hip
  flexion positive with the thigh forwards), both sides pooled;
- ``max_joint_gap_m``: the largest ||c_bio|| (eq. 2.6) over joints and instants;
- ``raw_gnss_rmse_h_m``: the raw GNSS fixes against the true antenna track (horizontal).
A metric that does not apply is ``None`` (JSON null).
"""

from __future__ import annotations

import math

import numpy as np

from gnssmocap.models.body import BodyDimensions
from gnssmocap.models.rotations import heading_of, quat_to_matrix, wrap_angle

#: each metric's one label in tables (the demo, the study's summary.md); docs/metrics.md
METRIC_LABELS: dict[str, str] = {
    "pelvis_rmse_h_m": "pelvis RMSE h (m)",
    "pelvis_rmse_v_m": "RMSE v (m)",
    "final_error_h_m": "final err h (m)",
    "distance_m": "travelled (m)",
    "drift_pct": "end drift (%)",
    "displacement_drift_pct": "displacement drift (%)",
    "heading_rmse_deg": "heading (deg)",
    "knee_flex_rmse_deg": "knee (deg)",
    "hip_flex_rmse_deg": "hip (deg)",
    "raw_gnss_rmse_h_m": "raw GNSS RMSE h (m)",
    "max_joint_gap_m": "joint gap (m)",
    "iterations": "iter",
    "solve_wall_s": "wall (s)",
    "build_s": "build (s)",
    "step_latency_median_ms": "latency median (ms)",
    "step_latency_p99_ms": "latency p99 (ms)",
    "n_instants": "instants",
    # the study's metrics (gnssmocap.study.ablation.study_metrics)
    "gnss_rms_h_m": "vs GNSS h (m)",
    "gnss_rms_v_m": "vs GNSS v (m)",
    "final_gnss_gap_h_m": "end vs last fix (m)",
    "early_rmse_h_m": "first 10 s (m)",
    "late_rmse_h_m": "after 10 s (m)",
    "run_wall_s": "run (s)",
}

_SEGMENT_KEYS = ("thigh_m", "shank_m", "ankle_height_m", "foot_length_m", "foot_breadth_m", "hip_width_m", "hip_separation_m")


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e)))) if e.size else float("nan")


def flexion_deg(q_parent: np.ndarray, q_child: np.ndarray) -> np.ndarray:
    """Rotation (deg) of the child about the parent's y axis (Cardan YXZ, flexion first)."""
    Rrel = np.einsum("kji,kjl->kil", quat_to_matrix(q_parent), quat_to_matrix(q_child))
    return np.degrees(np.arctan2(Rrel[:, 0, 2], Rrel[:, 2, 2]))


def convert_frame(p_L: np.ndarray, ref_from, ref_to) -> np.ndarray:
    """ENU positions about ``ref_from`` expressed about ``ref_to`` (exact, via geodetic)."""
    if (ref_from.lat_deg, ref_from.lon_deg, ref_from.height_m) == (ref_to.lat_deg, ref_to.lon_deg, ref_to.height_m):
        return p_L
    import pymap3d

    lat, lon, h = pymap3d.enu2geodetic(p_L[:, 0], p_L[:, 1], p_L[:, 2], ref_from.lat_deg, ref_from.lon_deg, ref_from.height_m)
    e, n, u = pymap3d.geodetic2enu(lat, lon, h, ref_to.lat_deg, ref_to.lon_deg, ref_to.height_m)
    return np.column_stack([e, n, u])


def interp_rows(t_q, t, y):
    """Each column of ``y`` (sampled at ``t``) linearly interpolated at ``t_q``."""
    return np.column_stack([np.interp(t_q, t, y[:, i]) for i in range(y.shape[1])])


def antenna_track(result, gnss) -> np.ndarray:
    """Estimated antenna position (K,3) in the result's L: p_B + R_LB r_B on its segment (the
    pelvis, without the lever arm, when the result has no such segment)."""
    seg = gnss.antenna_segment
    if seg in result.segments:
        s = result.segments[seg]
        return s["p_L"] + np.einsum("kij,j->ki", quat_to_matrix(s["q_LB"]), np.asarray(gnss.lever_arm_B_m, dtype=float))
    name = "pelvis" if "pelvis" in result.segments else next(iter(result.segments))
    return result.segments[name]["p_L"]


def _nearest(t_q, t):
    i = np.clip(np.searchsorted(t, t_q), 1, len(t) - 1)
    return np.where(np.abs(t[i - 1] - t_q) <= np.abs(t[i] - t_q), i - 1, i)


def pelvis_error_series(t_s, p_L, q_LB, truth) -> tuple[np.ndarray, np.ndarray]:
    """Per-instant pelvis errors against a session's truth, both in the truth's frame L:
    the position error (K,3) (m; the truth interpolated at ``t_s``) and the heading error (K,)
    (rad, wrapped to (-pi, pi]; the truth's nearest sample). ``pelvis_rmse_*`` and
    ``heading_rmse_deg`` are the RMS of these (docs/metrics.md)."""
    t_s = np.asarray(t_s, dtype=float)
    p_true = interp_rows(t_s, truth.t_s, truth.segments["pelvis"].p_L)
    idx = _nearest(t_s, truth.t_s)
    h = heading_of(quat_to_matrix(q_LB)) - heading_of(quat_to_matrix(truth.segments["pelvis"].q_L[idx]))
    return np.asarray(p_L, dtype=float) - p_true, wrap_angle(h)


def raw_gnss_rmse_h(session) -> float | None:
    """Raw GNSS fixes vs the true antenna position at the epochs (horizontal RMSE, m)."""
    tr, g = session.truth, session.gnss
    if tr is None or g is None or tr.gnss_antenna_p_L is None or len(g) == 0:
        return None
    import pymap3d

    ref = session.reference
    e, n, _ = pymap3d.geodetic2enu(g.lat_deg, g.lon_deg, g.height_m, ref.lat_deg, ref.lon_deg, ref.height_m)
    m = min(len(e), len(tr.gnss_antenna_p_L))
    d = np.column_stack([e[:m], n[:m]]) - tr.gnss_antenna_p_L[:m, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def compute_metrics(result, session=None) -> dict:
    """Metrics of a result (``gnssmocap.io.results_h5.Result``) against a session's truth
    (definitions: docs/metrics.md)."""
    st = result.stats
    out: dict = {
        "solver": result.solver,
        "converged": bool(result.converged),
        "solver_status": result.status,
        "iterations": int(st.get("iterations", 0)),
        "solve_wall_s": float(st.get("wall_s", float("nan"))),
        "build_s": float(st.get("build_s", float("nan"))),
        "sensor_set": result.sensor_set,
        "n_instants": int(len(result.t_s)),
        "max_joint_gap_m": float(np.max(result.joint_gap_m)) if result.joint_gap_m is not None and len(result.joint_gap_m) and result.config.get("terms", {}).get("joints") != "off" else None,
        "cost_by_term": dict(result.cost_by_term),
        "pelvis_rmse_h_m": None,
        "pelvis_rmse_v_m": None,
        "final_error_h_m": None,
        "distance_m": None,
        "drift_pct": None,
        "displacement_drift_pct": None,
        "heading_rmse_deg": None,
        "knee_flex_rmse_deg": None,
        "hip_flex_rmse_deg": None,
        "raw_gnss_rmse_h_m": None,
        "step_latency_median_ms": None,
        "step_latency_p99_ms": None,
        "body_error_m": None,
    }
    if result.step_latency_ms is not None and len(result.step_latency_ms):
        lat = np.asarray(result.step_latency_ms)
        lat = lat[np.isfinite(lat)]
        out["step_latency_median_ms"] = float(np.median(lat)) if lat.size else None
        out["step_latency_p99_ms"] = float(np.percentile(lat, 99)) if lat.size else None
    if session is None or session.truth is None:
        return _clean(out)
    tr = session.truth
    t = result.t_s
    out["raw_gnss_rmse_h_m"] = raw_gnss_rmse_h(session)
    if tr.body:
        # each body dimension's error, estimate minus truth (m): the calibrated lengths', and
        # the error of the assumed ones when the lengths were not calibrated
        out["body_error_m"] = {k: float(result.body[k]) - float(v) for k, v in tr.body.items()
                               if k in result.body and k != "height_m"}
    segs = result.segments
    ref_truth = session.reference or result.reference
    if "pelvis" in segs and "pelvis" in tr.segments:
        p_est = convert_frame(segs["pelvis"]["p_L"], result.reference, ref_truth)
        p_true = interp_rows(t, tr.t_s, tr.segments["pelvis"].p_L)
        e, dh = pelvis_error_series(t, p_est, segs["pelvis"]["q_LB"], tr)
        eh = np.linalg.norm(e[:, :2], axis=1)
        out["pelvis_rmse_h_m"] = _rmse(eh)
        out["pelvis_rmse_v_m"] = _rmse(e[:, 2])
        out["final_error_h_m"] = float(eh[-1])
        dist = float(np.sum(np.linalg.norm(np.diff(p_true[:, :2], axis=0), axis=1)))
        out["distance_m"] = dist
        if dist > 1.0:
            out["drift_pct"] = 100.0 * float(eh[-1]) / dist
            disp = (p_est[-1] - p_est[0]) - (p_true[-1] - p_true[0])
            out["displacement_drift_pct"] = 100.0 * float(np.linalg.norm(disp[:2])) / dist
        out["heading_rmse_deg"] = math.degrees(_rmse(dh))
    idx = _nearest(t, tr.t_s)
    knee, hip = [], []
    for side in ("l", "r"):
        th, sh = f"upper_leg_{side}", f"lower_leg_{side}"
        if th in segs and sh in segs:
            fe = flexion_deg(segs[th]["q_LB"], segs[sh]["q_LB"])
            ft = flexion_deg(tr.segments[th].q_L[idx], tr.segments[sh].q_L[idx])
            knee.append(fe - ft)
        if "pelvis" in segs and th in segs:
            fe = -flexion_deg(segs["pelvis"]["q_LB"], segs[th]["q_LB"])
            ft = -flexion_deg(tr.segments["pelvis"].q_L[idx], tr.segments[th].q_L[idx])
            hip.append(fe - ft)
    if knee:
        out["knee_flex_rmse_deg"] = _rmse(np.concatenate(knee))
    if hip:
        out["hip_flex_rmse_deg"] = _rmse(np.concatenate(hip))
    return _clean(out)


def walk_legs(t_s: np.ndarray, p_L: np.ndarray, trial_s: tuple[float, float], uturn_s: tuple[float, float]) -> dict:
    """The legs of an out-and-back walk (the Voisard et al. protocol: 10 m, U-turn, 10 m back).

    ``p_L`` (N, 3) positions (m, z up; any level frame) at times ``t_s`` (N,) (s); ``trial_s``
    = (start, end) of the annotated trial, ``uturn_s`` = (start, end) of the U-turn, on the same
    clock. Each boundary is read at the nearest time of ``t_s``. Returns
    ``out_m`` = horizontal displacement from the trial start to the U-turn start, ``back_m`` =
    from the U-turn end to the trial end, ``start_to_end_m`` = from the trial start to its end
    (horizontal norms), and ``start_to_end_v_m`` = the vertical displacement from the trial
    start to its end (0 on a level floor). Without the U-turn's annotation: ``to_turn_m`` = the
    largest horizontal distance from the trial start over the trial (the turning point: where
    the track is farthest from the start) and ``from_turn_m`` = from that point to the trial end.
    """
    t = np.asarray(t_s, float)
    p = np.asarray(p_L, float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != t.shape[0]:
        raise ValueError(f"positions {p.shape} do not match times {t.shape}")
    k = lambda ts: int(np.argmin(np.abs(t - ts)))  # noqa: E731
    (a, d), (b, c) = trial_s, uturn_s
    span = p[k(a):k(d) + 1, :2]
    far = int(np.argmax(np.linalg.norm(span - span[0], axis=1)))
    return {
        "to_turn_m": float(np.linalg.norm(span[far] - span[0])),
        "from_turn_m": float(np.linalg.norm(span[-1] - span[far])),
        "out_m": float(np.linalg.norm(p[k(b), :2] - p[k(a), :2])),
        "back_m": float(np.linalg.norm(p[k(d), :2] - p[k(c), :2])),
        "start_to_end_m": float(np.linalg.norm(p[k(d), :2] - p[k(a), :2])),
        "start_to_end_v_m": float(p[k(d), 2] - p[k(a), 2]),
    }


def _rot2(a: np.ndarray) -> np.ndarray:
    """(n, 2, 2) rotations about the vertical by angles a (rad)."""
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def loop_closure_fits(t_s: np.ndarray, p_L: np.ndarray, heading_rad: np.ndarray, stance_t_s: np.ndarray) -> dict:
    """Which one-parameter error would close a closed-loop walk's horizontal track.

    ``p_L`` (N, 3) positions (m, z up) at times ``t_s`` (N,) (s) of a walk that ends where it
    started, so its horizontal closure ``C = sum_j dp_j`` (dp_j = p_j+1 - p_j, east-north) is
    the error; ``heading_rad`` (N,) the track's heading change since its start (rad, unwrapped;
    e.g. between stances' orientations); ``stance_t_s`` the stances' times (s), which cut the
    track into strides. A uniform scale and a constant rotation leave a closed loop closed, so
    neither can be the error; each model below can, and the fit says how much of C it explains:

    - heading drift: dp_j rotated by -b (t_j - t_0) (a constant gyro bias error b about up);
      ``heading_rate_dps`` = b (deg/s, positive: the track turns too far anticlockwise),
      ``heading_over_walk_deg`` = b (t_N - t_0), ``heading_left_m`` = |C| after it;
    - turn scale: dp_j rotated by -k psi_j (a scale error k of the gyroscope about up);
      ``turn_scale_pct`` = 100 k, ``turn_scale_left_m``;
    - length drift: dp_j scaled by 1 + a (t_j - t_0) (stride length changing through the walk);
      ``length_drift_pct_per_min`` = 6000 a, ``length_left_m``;
    - lateral step: every stride (between consecutive stances) gains c to its left;
      ``lateral_step_mm`` = 1000 c, ``lateral_left_m``.

    Rotations are fitted exactly (bounded 1-D search: |b| <= 1 deg/s, |k| <= 5 %), the scales by
    linear least squares. Also ``C`` (2,), ``C_m`` = |C|, ``duration_s``, ``turn_deg`` =
    the heading change over the walk.
    """
    from scipy.optimize import minimize_scalar

    t = np.asarray(t_s, float)
    p = np.asarray(p_L, float)
    psi = np.asarray(heading_rad, float)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] != t.shape[0] or psi.shape != t.shape:
        raise ValueError(f"positions {p.shape}, headings {psi.shape} do not match times {t.shape}")
    dp = np.diff(p[:, :2], axis=0)
    tm = 0.5 * (t[1:] + t[:-1]) - t[0]
    pm = 0.5 * (psi[1:] + psi[:-1])
    C = dp.sum(axis=0)

    def rot_fit(angle_of: np.ndarray, bound: float) -> tuple[float, float]:
        def cost(x: float) -> float:
            c = np.einsum("nij,nj->i", _rot2(-x * angle_of), dp)
            return float(c @ c)

        r = minimize_scalar(cost, bounds=(-bound, bound), method="bounded", options={"xatol": bound * 1e-8})
        return float(r.x), math.sqrt(max(r.fun, 0.0))

    b, res_b = rot_fit(tm, math.radians(1.0))
    k, res_k = rot_fit(pm, 0.05)
    D = (tm[:, None] * dp).sum(axis=0)
    a = -float(C @ D / (D @ D)) if D @ D > 0 else 0.0
    P = np.stack([np.interp(np.asarray(stance_t_s, float), t, p[:, j]) for j in range(2)], 1)
    ds = np.diff(P, axis=0)
    nrm = np.stack([-ds[:, 1], ds[:, 0]], 1) / np.maximum(np.linalg.norm(ds, axis=1, keepdims=True), 1e-12)
    N = nrm.sum(axis=0)
    c = -float(C @ N / (N @ N)) if N @ N > 1e-12 else 0.0
    T = float(t[-1] - t[0])
    return {"C": C.tolist(), "C_m": float(np.linalg.norm(C)), "duration_s": T, "turn_deg": math.degrees(psi[-1] - psi[0]),
            "heading_rate_dps": math.degrees(b), "heading_over_walk_deg": math.degrees(b) * T, "heading_left_m": res_b,
            "turn_scale_pct": 100 * k, "turn_scale_left_m": res_k,
            "length_drift_pct_per_min": 6000 * a, "length_left_m": float(np.linalg.norm(C + a * D)),
            "lateral_step_mm": 1e3 * c, "lateral_left_m": float(np.linalg.norm(C + c * N))}


def _clean(d: dict) -> dict:
    """NaN -> None so that the JSON says null."""
    for k, v in list(d.items()):
        if isinstance(v, float) and not math.isfinite(v):
            d[k] = None
    return d


def body_from_result(result) -> BodyDimensions:
    b = result.body
    return BodyDimensions(height_m=b["height_m"], **{k: b[k] for k in _SEGMENT_KEYS})
