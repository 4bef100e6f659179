"""Figures in the style of the thesis' chapter 4 (matplotlib, Agg backend; the file suffix
chooses the format: .png or .pdf).

All positions are in the local ENU frame L of the session's reference (results about another
origin are converted exactly); orientations and biases are shown in L like the thesis does.

- ``trajectory_figure``: pelvis tracks (east, north) per configuration over the GNSS fixes and
  the truth (figures 4.1, 4.2, 4.5);
- ``error_norm_figure``: horizontal pelvis error over time against the truth, or the estimated
  antenna against the GNSS fixes (figures 4.4, 4.6);
- ``difference_norm_figure``: filter minus smoother and GNSS minus smoother (figure 4.4);
- ``filter_closeup_figure``: filter vs smoother close-up (figure 4.3);
- ``orientation_difference_figure``: per-segment orientation difference between two results,
  per axis of L (figure 4.9, with vs without GNSS);
- ``gyro_bias_figure``: gyroscope bias estimates per sensor, in L (figure 4.10);
- ``feet_relative_figure``: the feet relative to the pelvis seen from above (figure 4.11).

``result_label`` makes the legend entries: a short text of how a result's stored config
differs from the defaults (``filter L=10, no GNSS``).
"""

from __future__ import annotations

import os

import numpy as np

from gnssmocap.estimator.metrics import interp_rows


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _finish(plt, fig, ax, path, xlabel: str, ylabel: str, title: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _save(plt, fig, path, title: str) -> None:
    """Finish a multi-panel figure."""
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def _reference(session, results):
    if session is not None and session.reference is not None:
        return session.reference
    return next(iter(results.values())).reference


def _pelvis_en(result, ref_to):
    from gnssmocap.estimator.metrics import convert_frame

    p = convert_frame(result.segments["pelvis"]["p_L"], result.reference, ref_to)
    return p


def _gnss_fixes(session, ref):
    """(t_s on the session clock, ENU (M,3) about ``ref``) of the valid fixes, or None."""
    if session is None or session.gnss is None or not len(session.gnss):
        return None
    from gnssmocap.estimator.gnss_prep import geodetic_to_enu, valid_fix_mask

    g = session.gnss
    ok = valid_fix_mask(g)
    return np.asarray(g.t_s)[ok] + session.clock_offset(g.clock), geodetic_to_enu(g.lat_deg[ok], g.lon_deg[ok], g.height_m[ok], ref)


# -- labels --------------------------------------------------------------------------------
def result_label(result) -> str:
    """Short label of a result from its stored config: the solver (and the filter's window),
    then what differs from the defaults among GNSS, contacts and the joint mode."""
    from gnssmocap.estimator.config import EstimatorConfig

    cfg = result.config or {}
    default = EstimatorConfig().to_dict()
    terms, dterms = cfg.get("terms", {}), default["terms"]
    solver = cfg.get("solver", result.solver)
    parts = [f"filter L={cfg.get('window', default['window'])}" if solver == "filter" else "smoother"]
    gp, gv = terms.get("gnss_position", True), terms.get("gnss_velocity", True)
    if not gp and not gv:
        parts.append("no GNSS")
    elif not gp or not gv:
        parts.append("GNSS velocity only" if gv else "GNSS position only")
    if not terms.get("contacts", True):
        parts.append("no contacts")
    joints = terms.get("joints", dterms["joints"])
    if joints == "penalty":
        parts.append(f"joint penalty {cfg.get('sigmas', {}).get('joint_m', default['sigmas']['joint_m']):g} m")
    elif joints != dterms["joints"]:
        parts.append(f"joints {joints}")
    for key in ("lever_arm", "hinge", "hip_range", "mag_heading"):
        if key in terms and terms[key] != dterms[key]:
            parts.append(f"{key.replace('_', ' ')} {terms[key]}")
    return ", ".join(parts)


def labelled(results) -> dict:
    """``{label: result}`` with :func:`result_label`; equal labels get the file stem appended."""
    from pathlib import Path

    labels = [result_label(r) for r in results]
    out = {}
    for lab, r in zip(labels, results):
        if labels.count(lab) > 1:
            lab = f"{lab} ({Path(r.path).stem})"
        while lab in out:
            lab += "'"
        out[lab] = r
    return out


# -- figures 4.1, 4.2, 4.5 -----------------------------------------------------------------
def trajectory_figure(results: dict, session, path: str | os.PathLike) -> None:
    """Pelvis tracks (east, north) of each labelled result over the GNSS fixes and the truth."""
    plt = _plt()
    ref = _reference(session, results)
    fig, ax = plt.subplots(figsize=(9, 5))
    fixes = _gnss_fixes(session, ref)
    if fixes is not None:
        ax.plot(fixes[1][:, 0], fixes[1][:, 1], ".", ms=3, color="0.6", label="GNSS fixes")
    if session is not None and session.truth is not None:
        pt = session.truth.segments["pelvis"].p_L
        ax.plot(pt[:, 0], pt[:, 1], "k-", lw=1.2, label="truth")
    for label, res in results.items():
        p = _pelvis_en(res, ref)
        ax.plot(p[:, 0], p[:, 1], lw=1.2, label=label)
    ax.axis("equal")
    _finish(plt, fig, ax, path, "east (m)", "north (m)", "pelvis trajectory")


# -- figures 4.4, 4.6 ----------------------------------------------------------------------
def error_norm_figure(results: dict, session, path: str | os.PathLike, against: str = "auto") -> None:
    """Horizontal error norm over time, per labelled result.

    against="truth": the pelvis against the true pelvis (simulated sessions), with the raw GNSS
    error of the antenna for scale; "gnss": the estimated antenna (its segment pose plus the
    lever arm) against the GNSS fixes at the fix times, as in the thesis' figure 4.6;
    "auto": the truth when the session has one, else the GNSS fixes.
    """
    if against not in ("auto", "truth", "gnss"):
        raise ValueError(f"against must be auto, truth or gnss; got {against!r}")
    tr = None if session is None else session.truth
    if against == "auto":
        against = "truth" if tr is not None else "gnss"
    plt = _plt()
    ref = _reference(session, results)
    t0 = next(iter(results.values())).t_s[0]
    fig, ax = plt.subplots(figsize=(9, 4))
    if against == "truth":
        if tr is None:
            raise ValueError("error against the truth needs a session with ground truth")
        for label, res in results.items():
            p = _pelvis_en(res, ref)
            pt = interp_rows(res.t_s, tr.t_s, tr.segments["pelvis"].p_L)
            ax.plot(res.t_s - t0, np.linalg.norm((p - pt)[:, :2], axis=1), lw=1.2, label=label)
        fixes = _gnss_fixes(session, ref)
        if fixes is not None and tr.gnss_antenna_p_L is not None and tr.gnss_t_s is not None:
            # the truth holds the antenna at every epoch of the session (one to one)
            from gnssmocap.estimator.gnss_prep import valid_fix_mask

            ok = valid_fix_mask(session.gnss)  # the mask of _gnss_fixes
            if len(ok) == len(tr.gnss_antenna_p_L):
                err = np.linalg.norm(fixes[1][:, :2] - tr.gnss_antenna_p_L[ok, :2], axis=1)
                ax.plot(tr.gnss_t_s[ok] - t0, err, ".", ms=2, color="0.6", label="raw GNSS (antenna)")
        _finish(plt, fig, ax, path, "time (s)", "horizontal error (m)", "pelvis position error against the truth")
        return
    from gnssmocap.estimator.metrics import antenna_track, convert_frame

    fixes = _gnss_fixes(session, ref)
    if fixes is None:
        raise ValueError("error against GNSS needs a session with GNSS fixes")
    tg, y = fixes
    for label, res in results.items():
        a = convert_frame(antenna_track(res, session.gnss), res.reference, ref)
        m = (tg >= res.t_s[0]) & (tg <= res.t_s[-1])
        a_at = interp_rows(tg[m], res.t_s, a)
        ax.plot(tg[m] - t0, np.linalg.norm((a_at - y[m])[:, :2], axis=1), lw=1.2, label=label)
    _finish(plt, fig, ax, path, "time (s)", "horizontal difference (m)", "estimated antenna position against the GNSS fixes")


def difference_norm_figure(filter_result, smoother_result, session, path: str | os.PathLike) -> None:
    """Thesis figure 4.4: ||filter - smoother|| and ||GNSS - smoother|| (horizontal, m) over time,
    the smoother's antenna position as the reference."""
    from gnssmocap.estimator.metrics import antenna_track, convert_frame

    plt = _plt()
    ref = _reference(session, {"s": smoother_result})
    t = smoother_result.t_s
    ps = _pelvis_en(smoother_result, ref)
    pf = interp_rows(t, filter_result.t_s, _pelvis_en(filter_result, ref))
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(t - t[0], np.linalg.norm((pf - ps)[:, :2], axis=1), lw=1.2, label="filter - smoother (pelvis)")
    fixes = _gnss_fixes(session, ref)
    if fixes is not None:
        tg, y = fixes
        a = convert_frame(antenna_track(smoother_result, session.gnss), smoother_result.reference, ref)
        m = (tg >= t[0]) & (tg <= t[-1])
        a_at = interp_rows(tg[m], t, a)
        ax.plot(tg[m] - t[0], np.linalg.norm((y[m] - a_at)[:, :2], axis=1), ".", ms=3, color="0.5",
                label="GNSS - smoother (antenna)")
    _finish(plt, fig, ax, path, "time (s)", "horizontal difference (m)", "filter and GNSS against the smoother")


# -- figure 4.3 ----------------------------------------------------------------------------
def motion_start_s(result, speed_mps: float = 0.5) -> float:
    """First instant at which the pelvis moves faster than ``speed_mps`` horizontally (else t_0)."""
    p, t = result.segments["pelvis"]["p_L"], result.t_s
    if len(t) < 2:
        return float(t[0])
    v = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) / np.diff(t)
    k = np.flatnonzero(v > speed_mps)
    return float(t[k[0]]) if k.size else float(t[0])


def filter_closeup_figure(filter_result, smoother_result, session, path, t0_s: float, span_s: float = 8.0) -> None:
    """Filter vs smoother close-up (thesis figure 4.3): the pelvis' along-track position minus a
    constant-speed line, with the GNSS fixes; the filter jumps at each applied epoch (the
    sawtooth of section 3.7), the smoother passes smoothly between them."""
    plt = _plt()
    ref = _reference(session, {"s": smoother_result})
    ps = _pelvis_en(smoother_result, ref)
    pf = _pelvis_en(filter_result, ref)
    t = smoother_result.t_s
    m = (t >= t0_s) & (t <= t0_s + span_s)
    if m.sum() < 2:
        raise ValueError(f"the close-up window {t0_s:g} s + {span_s:g} s holds fewer than two instants")
    d = ps[m][-1, :2] - ps[m][0, :2]
    u = d / max(np.linalg.norm(d), 1e-9)
    speed = np.linalg.norm(d) / max(t[m][-1] - t[m][0], 1e-9)

    def along(p, tt):
        return (p[:, :2] - ps[m][0, :2]) @ u - speed * (tt - t[m][0])

    fig, ax = plt.subplots(figsize=(9, 4))
    fixes = _gnss_fixes(session, ref)
    if fixes is not None:
        tg, y = fixes
        mg = (tg >= t0_s) & (tg <= t0_s + span_s)
        ax.plot(tg[mg], along(y[mg], tg[mg]), "o", ms=3, color="0.6", label="GNSS fixes (antenna)")
    tf = filter_result.t_s
    mf = (tf >= t0_s) & (tf <= t0_s + span_s)
    ax.plot(tf[mf], along(pf[mf], tf[mf]), "-", lw=1.2, drawstyle="steps-post", label="filter")
    ax.plot(t[m], along(ps[m], t[m]), "-", lw=1.5, label="smoother")
    if session is not None and session.truth is not None:
        tr = session.truth
        pt = interp_rows(t[m], tr.t_s, tr.segments["pelvis"].p_L)
        ax.plot(t[m], along(pt, t[m]), "k--", lw=1, label="truth")
    _finish(plt, fig, ax, path, "time (s)", "along-track position minus constant speed (m)", "filter vs smoother, pelvis (close-up)")


# -- figure 4.9 ----------------------------------------------------------------------------
def orientation_difference(q_LB_a: np.ndarray, q_LB_b: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, in L) of q_a ⊗ q_b^* — the rotation, expressed in L, that takes
    orientation b onto orientation a; its z component is the heading difference."""
    from gnssmocap.models.rotations import quat_conj, quat_log, quat_mul

    return quat_log(quat_mul(q_LB_a, quat_conj(q_LB_b)))


def orientation_difference_figure(result_a, result_b, path: str | os.PathLike, labels: tuple[str, str] | None = None) -> None:
    """Per-segment orientation difference a vs b about each axis of L (deg) over time, all
    segments layered (thesis figure 4.9: with minus without GNSS; only z, the heading, moves)."""
    plt = _plt()
    la, lb = labels or (result_label(result_a), result_label(result_b))
    t = result_a.t_s
    segs = [s for s in result_a.segments if s in result_b.segments]
    if not segs:
        raise ValueError("the two results have no segment in common")
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for seg in segs:
        qb = result_b.segments[seg]["q_LB"]
        if len(result_b.t_s) != len(t) or not np.allclose(result_b.t_s, t):
            qb = qb[np.clip(np.searchsorted(result_b.t_s, t), 0, len(result_b.t_s) - 1)]
        d = np.degrees(orientation_difference(result_a.segments[seg]["q_LB"], qb))
        for i, ax in enumerate(axes):
            ax.plot(t - t[0], d[:, i], lw=1.0, label=seg if i == 0 else None)
    for ax, name in zip(axes, ("x (east)", "y (north)", "z (up): heading")):
        ax.set_ylabel(f"{name} (deg)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=7, ncol=4)
    axes[-1].set_xlabel("time (s)")
    _save(plt, fig, path, f"orientation difference per segment, in L: [{la}] - [{lb}]")


# -- figure 4.10 ---------------------------------------------------------------------------
def gyro_bias_figure(results: dict, path: str | os.PathLike) -> None:
    """Gyroscope bias estimates per sensor, rotated into L (b_L = R_LS b_S, deg/s), one panel
    per sensor; the first result solid, the next dashed, dotted, ... (thesis figure 4.10)."""
    from gnssmocap.models.rotations import quat_to_matrix

    plt = _plt()
    first = next(iter(results.values()))
    sensors = list(first.sensors)
    ncol = 2 if len(sensors) > 1 else 1
    nrow = (len(sensors) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(10, 2.2 * nrow + 1), sharex=True, squeeze=False)
    styles = ("-", "--", ":", "-.")
    colors = ("tab:red", "tab:green", "tab:blue")
    for j, (label, res) in enumerate(results.items()):
        for i, s in enumerate(sensors):
            if s not in res.sensors:
                continue
            d = res.sensors[s]
            b_L = np.degrees(np.einsum("kij,kj->ki", quat_to_matrix(d["q_LS"]), d["gyro_bias_S"]))
            ax = axes[i // ncol][i % ncol]
            for c in range(3):
                ax.plot(res.t_s - first.t_s[0], b_L[:, c], styles[j % len(styles)], color=colors[c], lw=1.0,
                        label=f"{'xyz'[c]}: {label}" if i == 0 else None)
            ax.set_title(s, fontsize=9)
            ax.grid(True, alpha=0.3)
    for k in range(len(sensors), nrow * ncol):
        axes[k // ncol][k % ncol].axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    for row in axes:
        row[0].set_ylabel("bias in L (deg/s)")
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="lower right", fontsize=7)
    _save(plt, fig, path, "gyroscope bias estimates (L frame)")


# -- figure 4.11 ---------------------------------------------------------------------------
def feet_relative_figure(results: dict, path: str | os.PathLike) -> None:
    """The feet relative to the pelvis (p_foot - p_pelvis, east/north in L, m), seen from above,
    one panel per result; the pelvis is the cross at the origin (thesis figure 4.11)."""
    plt = _plt()
    usable = {k: r for k, r in results.items() if "pelvis" in r.segments and any(f in r.segments for f in ("foot_l", "foot_r"))}
    if not usable:
        raise ValueError("no result has the pelvis and a foot")
    n = len(usable)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n + 0.5, 4.8), squeeze=False)
    for ax, (label, res) in zip(axes[0], usable.items()):
        pp = res.segments["pelvis"]["p_L"]
        for foot, color, name in (("foot_l", "tab:orange", "left foot"), ("foot_r", "tab:red", "right foot")):
            if foot in res.segments:
                d = res.segments[foot]["p_L"] - pp
                ax.plot(d[:, 0], d[:, 1], "-", color=color, lw=0.8, label=name)
        ax.plot([0], [0], "x", color="tab:blue", ms=10, mew=2, label="pelvis")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    _save(plt, fig, path, "feet relative to the pelvis, seen from above")
