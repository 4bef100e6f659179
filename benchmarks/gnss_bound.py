"""The best pelvis horizontal RMSE that correlated GNSS errors allow (the GNSS-error bound).

    python benchmarks/gnss_bound.py [--seeds 0 1 2] [--scenario walking] [--duration 60]
                                    [--out benchmarks/out]

An ideal estimator knows the relative trajectory exactly (the IMU and contacts tell the shape
of the track perfectly) and only has to place it: the fix at epoch j is
``y_j = p_j + e_j`` with p_j = p_rel_j + c, c the unknown offset of the whole track (flat
prior) and e the receiver's first-order Gauss-Markov error with the simulator's true tau and
sigma (``e_0 ~ N(0, sigma^2)``). Per horizontal axis a linear Gaussian filter on (c, e) gives
the best *causal* estimate of c at every epoch, its Rauch-Tung-Striebel smoother the best
estimate from the whole session; the pelvis error is then the estimate of c (the truth is
c = 0 on ``z_j = y_j - p_rel_j = e_j``, the session's own error realisation). The RMSE over
the epochs of the horizontal distance is the bound for the filter and for the smoother: no
estimator that uses the fixes can do better on average (each is the posterior mean under the
true model); a real one knows the relative track less well, so comes above it.

``bound_rmse_heading`` is the same floor when the relative track is known up to its offset
*and* its heading (the estimator's dead reckoning gets its heading from an 8-degree prior
and the fixes). ``bound_rmse`` and ``bound_rmse_heading`` are used by
``benchmarks/gnss_error.py``. Writes ``gnss_bound.json`` and
``gnss_bound.md``. Seeded; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: variance of the offset's flat prior (m^2) and of the fixes' white part in the ideal model
#: (m^2; the simulator's errors have none: a tiny value keeps the filter well posed)
C_PRIOR_VAR = 1e8
WHITE_VAR = 1e-6


def _filter_smoother(z: np.ndarray, t: np.ndarray, sigma: float, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Filtered and smoothed offset c at the epochs from z = c + e (one axis; module doc)."""
    M = len(z)
    H = np.array([1.0, 1.0])
    m = np.zeros(2)
    P = np.diag([C_PRIOR_VAR, sigma**2])
    mf = np.zeros((M, 2))
    Pf = np.zeros((M, 2, 2))
    mp = np.zeros((M, 2))
    Pp = np.zeros((M, 2, 2))
    Fs = np.zeros((M, 2, 2))
    for j in range(M):
        if j > 0:
            a = np.exp(-(t[j] - t[j - 1]) / tau) if tau > 0 else 0.0
            F = np.diag([1.0, a])
            Q = np.diag([0.0, sigma**2 * (1 - a * a)])
            m = F @ m
            P = F @ P @ F.T + Q
            Fs[j] = F
        mp[j], Pp[j] = m, P
        S = H @ P @ H + WHITE_VAR
        K = P @ H / S
        m = m + K * (z[j] - H @ m)
        P = P - np.outer(K, K) * S
        P = 0.5 * (P + P.T)
        mf[j], Pf[j] = m, P
    ms = mf.copy()
    for j in range(M - 2, -1, -1):
        G = Pf[j] @ Fs[j + 1].T @ np.linalg.inv(Pp[j + 1])
        ms[j] = mf[j] + G @ (ms[j + 1] - mp[j + 1])
    return mf[:, 0], ms[:, 0]


def bound_rmse(err_h: np.ndarray, t_s: np.ndarray, sigma_hor_m: float, tau_s: float, t_from_s: float = -np.inf) -> dict:
    """Filter and smoother bound (module docstring) on the horizontal error realisation
    ``err_h`` (M, 2) m at epoch times ``t_s`` (M,) s; RMSE over the epochs at or after
    ``t_from_s``."""
    cf, cs = [], []
    for axis in range(2):
        f, s = _filter_smoother(err_h[:, axis], t_s, sigma_hor_m, tau_s)
        cf.append(f)
        cs.append(s)
    cf, cs = np.stack(cf, 1), np.stack(cs, 1)
    keep = t_s >= t_from_s
    rm = lambda c: float(np.sqrt(np.mean(np.sum(c[keep] ** 2, axis=1))))  # noqa: E731
    return {"filter_m": rm(cf), "smoother_m": rm(cs), "raw_m": rm(err_h)}


def bound_rmse_heading(err_h: np.ndarray, t_s: np.ndarray, track_h: np.ndarray, sigma_hor_m: float, tau_s: float,
                       heading_prior_deg: float = 8.0, heading_prior_error_deg: float = 0.0,
                       vel: dict | None = None) -> dict:
    """The bound when the relative track is known up to its offset *and its heading*: the fix
    errors ``err_h`` (M, 2) are ``z_j = c + psi J r_j + e_j`` with r_j the true horizontal
    track ``track_h`` (M, 2) relative to its first epoch, J the 90-degree rotation, c the
    offset (flat prior), psi a small heading error (prior ``heading_prior_deg``, the
    estimator's initial-heading prior, centred ``heading_prior_error_deg`` off the truth: the
    error of the heading that the prior's sources, magnetometer and N-pose, give) and e the two
    Gauss-Markov axes. A Kalman filter on (c, psi, e) gives the causal estimate, its final state
    the non-causal one (c and psi are constant); the pelvis error at epoch j is
    ``c_hat + psi_hat J r_j``, the heading error psi_hat. Dead reckoning that does not know its
    heading is the estimator's real situation (the initial heading comes from an 8-degree
    prior), so this is the tighter, reachable floor.

    ``vel`` adds the receiver's velocities: ``{"err": (M, 2) velocity errors (m/s), "v": (M, 2)
    true horizontal antenna velocity (m/s), "sigma": per-axis sigma (m/s), "tau": their
    correlation time (s)}``; each is ``z_v = psi J v_j + ev_j`` with ev a second pair of
    Gauss-Markov states (tau 0: white). With them the heading is what an ideal estimator gets
    from every GNSS observable the estimator uses.

    Returns the RMSEs (m) and ``heading_filter_deg`` (RMS over the epochs of the causal
    heading error), ``heading_smoother_deg`` (|psi_hat| of the whole session, signed in
    ``heading_smoother_signed_deg``) and ``heading_sigma_deg`` (its posterior sigma)."""
    M = len(t_s)
    r = track_h - track_h[0]
    Jr = np.stack([-r[:, 1], r[:, 0]], axis=1)
    nv = 0 if vel is None else 2
    n = 5 + nv
    m = np.zeros(n)
    m[2] = np.radians(heading_prior_error_deg)
    P = np.diag([C_PRIOR_VAR, C_PRIOR_VAR, np.radians(heading_prior_deg) ** 2, sigma_hor_m**2, sigma_hor_m**2]
                + ([vel["sigma"] ** 2] * 2 if nv else []))
    est_f = np.zeros((M, 2))
    psi_f = np.zeros(M)
    if nv:
        Jv = np.stack([-vel["v"][:, 1], vel["v"][:, 0]], axis=1)
    for j in range(M):
        if j > 0:
            dt = t_s[j] - t_s[j - 1]
            a = np.exp(-dt / tau_s) if tau_s > 0 else 0.0
            q = sigma_hor_m**2 * (1 - a * a)
            F, Q = [1.0, 1.0, 1.0, a, a], [0.0, 0.0, 0.0, q, q]
            if nv:
                av = np.exp(-dt / vel["tau"]) if vel["tau"] > 0 else 0.0
                F += [av, av]
                Q += [vel["sigma"] ** 2 * (1 - av * av)] * 2
            F = np.diag(F)
            P = F @ P @ F.T + np.diag(Q)
            m = F @ m
        H = np.zeros((2 + nv, n))
        H[:2, :2] = np.eye(2)
        H[:2, 2] = Jr[j]
        H[:2, 3:5] = np.eye(2)
        zj = err_h[j]
        if nv:
            H[2:, 2] = Jv[j]
            H[2:, 5:] = np.eye(2)
            zj = np.r_[zj, vel["err"][j]]
        S = H @ P @ H.T + WHITE_VAR * np.eye(2 + nv)
        K = P @ H.T @ np.linalg.inv(S)
        m = m + K @ (zj - H @ m)
        P = P - K @ S @ K.T
        P = 0.5 * (P + P.T)
        est_f[j] = m[:2] + m[2] * Jr[j]
        psi_f[j] = m[2]
    est_s = m[:2][None, :] + m[2] * Jr
    rm = lambda c: float(np.sqrt(np.mean(np.sum(c**2, axis=1))))  # noqa: E731
    return {"filter_m": rm(est_f), "smoother_m": rm(est_s), "raw_m": rm(err_h),
            "heading_filter_deg": float(np.degrees(np.sqrt(np.mean(psi_f**2)))),
            "heading_smoother_deg": float(abs(np.degrees(m[2]))), "heading_smoother_signed_deg": float(np.degrees(m[2])),
            "heading_sigma_deg": float(np.degrees(np.sqrt(P[2, 2])))}


def session_velocity_error(session) -> np.ndarray:
    """(M, 3) ENU error of a simulated session's receiver velocities (m/s), L frame."""
    gn, tr = session.gnss, session.truth
    return np.asarray(gn.vel_enu_mps, float) - np.asarray(tr.gnss_antenna_v_L, float)


def heading_bounds(session, gnss_model, noise: str, prior_error_deg: float = 0.0) -> dict:
    """``bound_rmse_heading`` of a simulated session with its fixes alone (``pos_*``) and with
    the velocities too (``posvel_*``), the heading prior centred ``prior_error_deg`` off the
    truth; the receiver's true tau and sigma (white when ``noise`` is not ``correlated``)."""
    t, e = session_error(session)
    ev = session_velocity_error(session)
    tr = session.truth
    corr = noise == "correlated"
    tau, tau_v = (gnss_model.tau_pos_s, gnss_model.tau_vel_s) if corr else (0.0, 0.0)
    vel = {"err": ev[:, :2], "v": np.asarray(tr.gnss_antenna_v_L)[:, :2], "sigma": gnss_model.sigma_speed_mps, "tau": tau_v}
    # the velocities as the estimator takes them: white with the reported sigma (``white``), or
    # white with the sigma inflated to the long-run variance of their correlation (``inflated``,
    # ``problem.gnss_velocity_sigma_factor``)
    rho = float(np.exp(-1.0 / (gnss_model.rate_hz * tau_v))) if tau_v > 0 else 0.0
    vel_white = {**vel, "tau": 0.0}
    vel_infl = {**vel, "tau": 0.0, "sigma": gnss_model.sigma_speed_mps * float(np.sqrt((1 + rho) / (1 - rho)))}
    out = {}
    for tag, v in (("pos", None), ("posvel", vel), ("posvel_white", vel_white), ("posvel_inflated", vel_infl)):
        b = bound_rmse_heading(e[:, :2], t, tr.gnss_antenna_p_L[:, :2], gnss_model.sigma_hor_m, tau,
                               heading_prior_error_deg=prior_error_deg, vel=v)
        out.update({f"{tag}_{k}": val for k, val in b.items() if k != "raw_m"})
    return out


def session_error(session) -> tuple[np.ndarray, np.ndarray]:
    """(epoch times on the session clock, (M, 3) ENU error of the fixes) of a simulated session."""
    from gnssmocap.estimator.gnss_prep import choose_reference, geodetic_to_enu

    gn, tr = session.gnss, session.truth
    fix = geodetic_to_enu(gn.lat_deg, gn.lon_deg, gn.height_m, choose_reference(session))
    return np.asarray(tr.gnss_t_s), fix - tr.gnss_antenna_p_L


def main() -> int:
    from gnssmocap.sim import SimConfig, simulate
    from gnssmocap.sim.config import GnssModel

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--scenario", default="walking")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--out", default="benchmarks/out")
    args = ap.parse_args()
    model = GnssModel()
    rows = []
    for seed in args.seeds:
        s = simulate(SimConfig(scenario=args.scenario, seed=seed, duration_s=args.duration))
        t, e = session_error(s)
        b = bound_rmse(e[:, :2], t, model.sigma_hor_m, model.tau_pos_s)
        rows.append({"seed": seed, **b})
        print(f"seed {seed}: raw {b['raw_m']:.2f} m, bound filter {b['filter_m']:.2f} m, smoother {b['smoother_m']:.2f} m", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    med = {k: float(np.median([r[k] for r in rows])) for k in ("raw_m", "filter_m", "smoother_m")}
    (out / "gnss_bound.json").write_text(json.dumps({"scenario": args.scenario, "duration_s": args.duration,
                                                     "tau_s": model.tau_pos_s, "sigma_hor_m": model.sigma_hor_m,
                                                     "rows": rows, "median": med}, indent=2))
    md = [f"# GNSS-error bound ({args.scenario}, {args.duration:g} s, tau {model.tau_pos_s:g} s, sigma {model.sigma_hor_m:g} m)",
          "", "| seed | raw GNSS (m) | bound filter (m) | bound smoother (m) |", "|---|---|---|---|"]
    md += [f"| {r['seed']} | {r['raw_m']:.2f} | {r['filter_m']:.2f} | {r['smoother_m']:.2f} |" for r in rows]
    md += [f"| median | {med['raw_m']:.2f} | {med['filter_m']:.2f} | {med['smoother_m']:.2f} |", ""]
    (out / "gnss_bound.md").write_text("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
