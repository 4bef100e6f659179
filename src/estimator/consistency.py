"""A result that checks itself: the consistency report of an estimate.

After every estimate (smoother and filter alike) the data terms' whitened residuals are
recomputed at the estimated trajectory, in numpy, from the same models as the MAP problem
(``models.residuals``: the GNSS antenna at its lever arm, eq. 3.4; zero velocity in stance):

- GNSS position: per applied epoch j the chi-square ``c_j = |r_j|^2``, r_j = (y_j - p_ant) ./
  (sigma_hor, sigma_hor, sigma_vert); reported as the mean square per degree of freedom
  ``mean_j(c_j) / 3`` over the applied epochs, and over **all** epochs (rejected ones included)
  the worst ``window_s`` window's *median* of ``c_j / 3`` (a run of fixes that the track has
  left, which outlier rejection would otherwise hide; isolated outliers do not move a median);
- GNSS velocity: the same mean square per dof of (y_v - v_ant) / sigma_speed;
- contacts: per stance run (consecutive flagged instants of one foot) the mean square per dof
  of v_foot / sigma_zv and its cost 1/2 sum |r|^2; the worst run is reported with its time. A
  run beyond ``contact_ms_max`` is a contact the estimate did not honour (the robust loss let a
  wrongly flagged stance go, like a rejected GNSS epoch): reported, and the result fails only
  when such runs hold more than ``contact_outlier_share_max`` of the stance instants;
- the IMU dynamics (smoother only, from the solve's cost by term): the mean square per entry of
  the whitened strapdown residuals (eq. 2.4). The dynamics sigmas are generous: a walk of a
  subject the estimator knows exactly gives ~0.002, a realistic subject (own segment lengths,
  mounts from an imperfect N-pose) ~1.3, the real recordings 0.004-0.008 (pelvis + feet, single
  foot); a subject given 80 % of their height gives 34 — the body model, the mounts or the data
  cannot be reconciled;
- the share of GNSS epochs rejected and the longest run of consecutive rejected epochs (s);
- the largest constraint violation of the solve;
- the windowed smoother (``estimator.windowed``): the largest vertical jump of a sensor's
  position at an output seam between the two windows' solutions (``seam_jump_v_m``), where a
  window whose height level the seam prior did not carry steps off its neighbour; and the
  largest change the last sweep's solves made to a window (``last_sweep_move_m``): sweeps that
  still move a window by decimetres have not reached their fixed point (the full solve's).

Under the model every whitened residual has unit variance, so each mean square per dof is
expected to be about 1 (less for a smoother, which fits the data it is judged on). A result
fails the check — it is marked ``suspect`` with the reasons, and the command exits 3 — when any
figure exceeds its limit in :class:`ConsistencyConfig`. The limits are many times the values of
good estimates (``docs/robustness.md`` has the measurements): they catch a result that does not
fit its data (a trajectory that left the fixes, a foot held at rest while the body rides on, a
wrong lever arm or body), not a receiver whose sigmas are somewhat optimistic.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.estimator.stance import true_runs
from gnssmocap.models.rotations import quat_to_matrix


@dataclass(frozen=True)
class ConsistencyConfig:
    """Limits of the consistency check (``[consistency]`` in a config file).

    gnss_ms_max: mean square per dof of the applied GNSS position residuals. Default 9 (an RMS
        of 3 sigma over the whole recording).
    gnss_window_ms_max: the worst ``window_s`` window's median chi-square per dof over all
        epochs, rejected ones included. Default 25 (5 sigma: the track has left the fixes).
    velocity_ms_max: mean square per dof of the GNSS velocity residuals. Default 9.
    contact_ms_max: mean square per dof of the zero-velocity residuals beyond which a stance run
        is not honoured. Default 25 (the foot moves at 5 sigma_zv = 0.1 m/s on average over a
        stance it is said to rest in).
    contact_outlier_share_max: share of the stance instants in runs not honoured. Default 0.1.
    dynamics_ms_max: mean square per entry of the whitened dynamics residuals (smoother).
        Default 10: eight times a realistic subject's 1.3 (lengths from Winter's ratios, mounts
        from the N-pose), a third of a body 20 % too small (34).
    rejected_share_max: share of GNSS epochs rejected. Default 0.2 (``robust.max_reject_share``
        makes such a smoother solve not converged as well).
    max_violation: largest constraint violation of the solution. Default 1e-6 (the solver is
        asked for 1e-8: joint gaps in m, quaternion norms).
    window_s: the GNSS window (s). Default 10 s.
    seam_jump_max_m: the windowed smoother's largest vertical step at a seam between two
        windows (m). Default 0.1 (docs/solver.md, "Hour-long sessions": with the stance heights
        carried 1.5 mm-3.4 cm on 240 s walks; the pairs dropped, the level stepped 0.5-0.7 m).
    sweep_move_max_m: the windowed smoother's largest change of a sensor's position made by
        its last sweep's window solves (m). Default 0.1, the seam limit's size: the last step of
        the sweeps' block Gauss-Seidel bounds its distance from the fixed point from below only,
        and on a 600 s walk the third sweep still moved windows by up to 1.87 m (docs/solver.md,
        "Sweeps that stop where they converged").
    enabled: False skips the check (the report is still written, marked not checked).
    """

    gnss_ms_max: float = 9.0
    gnss_window_ms_max: float = 25.0
    velocity_ms_max: float = 9.0
    contact_ms_max: float = 25.0
    contact_outlier_share_max: float = 0.1
    dynamics_ms_max: float = 10.0
    rejected_share_max: float = 0.2
    max_violation: float = 1e-6
    window_s: float = 10.0
    seam_jump_max_m: float = 0.1
    sweep_move_max_m: float = 0.1
    enabled: bool = True

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "enabled":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v > 0):
                raise InputError(f"must be a positive number, got {v!r}", field=f"consistency.{f.name}")


@dataclass
class ConsistencyReport:
    """The figures of the module docstring (NaN where the term is absent) and the verdict."""

    passed: bool
    checked: bool
    reasons: list[str] = field(default_factory=list)
    gnss_epochs: int = 0
    gnss_ms: float = float("nan")
    gnss_window_ms: float = float("nan")
    gnss_window_t_s: float = float("nan")
    velocity_ms: float = float("nan")
    rejected_share: float = 0.0
    rejected_longest_s: float = 0.0
    stance_runs: int = 0
    contact_worst_ms: float = float("nan")
    contact_worst_t_s: float = float("nan")
    contact_worst_foot: str = ""
    contact_cost_total: float = 0.0
    contact_outlier_runs: int = 0
    contact_outlier_share: float = 0.0
    dynamics_ms: float = float("nan")
    max_violation: float = 0.0
    seam_jump_v_m: float = float("nan")  # the windowed smoother's largest vertical step at a seam (m)
    last_sweep_move_m: float = float("nan")  # the windowed smoother's largest change made by its last sweep (m)
    # per stance run: (foot index into ``feet``, t_start, t_end, mean square per dof, cost)
    feet: list[str] = field(default_factory=list)
    stance_table: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))

    def summary(self) -> str:
        """One line for the terminal."""
        parts = []
        if self.gnss_epochs:
            parts.append(f"GNSS {self.gnss_ms:.2f} (worst {self.gnss_window_ms:.2f} near {self.gnss_window_t_s:.0f} s)")
        if np.isfinite(self.velocity_ms):
            parts.append(f"velocity {self.velocity_ms:.2f}")
        if self.stance_runs:
            parts.append(f"contacts worst {self.contact_worst_ms:.3g} ({self.contact_worst_foot} at {self.contact_worst_t_s:.1f} s)"
                         + (f", {self.contact_outlier_runs} of {self.stance_runs} stances not honoured" if self.contact_outlier_runs else ""))
        if np.isfinite(self.dynamics_ms):
            parts.append(f"dynamics {self.dynamics_ms:.3g}")
        if self.gnss_epochs:
            parts.append(f"{100 * self.rejected_share:.1f} % of GNSS rejected")
        figures = "mean squares per dof: " + ", ".join(parts) if parts else "no data terms to check"
        if not self.checked:
            return f"consistency: not checked; {figures}"
        if self.passed:
            return f"consistency: ok; {figures}"
        return f"consistency: SUSPECT ({'; '.join(self.reasons)}); {figures}"

    def attrs(self) -> dict:
        """Scalar figures for HDF5 attributes."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("stance_table", "feet", "reasons"):
                continue
            out[f.name] = v
        out["reasons"] = "; ".join(self.reasons)
        out["feet"] = ",".join(self.feet)
        return out


def check(est, pre, antenna_sensor: str | None, l_S: np.ndarray, sigma_zv_mps: float, cfg: ConsistencyConfig,
          gnss_used: bool = True, contacts_used: bool = True, velocity_used: bool = True) -> ConsistencyReport:
    """The consistency report of the Estimate ``est`` against its preprocessed data ``pre``
    (``est.stats.extra["dynamics_ms"]``, when the solver put it there, for the dynamics)."""
    rep = ConsistencyReport(passed=True, checked=bool(cfg.enabled), max_violation=float(est.stats.max_violation))
    rep.dynamics_ms = float(est.stats.extra.get("dynamics_ms", float("nan")))
    jumps = est.stats.extra.get("seam_jump_v_m")
    if jumps:
        rep.seam_jump_v_m = float(max(jumps))
    rep.last_sweep_move_m = float(est.stats.extra.get("last_sweep_move_m", float("nan")))
    t = np.asarray(est.t_s, float)
    g = pre.gnss
    k = np.zeros(0, dtype=np.int64)
    if gnss_used and g is not None and len(g.k) and antenna_sensor in est.sensors:
        tr = est.sensors[antenna_sensor]
        inside = np.asarray(g.k) < len(t)  # a filter stopped early estimated fewer instants
        k = np.asarray(g.k)[inside]
        yp, yv, dt = g.p_L[inside], g.v_L[inside], g.dt_s[inside]
        sh, sv, ss = (np.asarray(a)[inside] for a in (g.sigma_hor_m, g.sigma_vert_m, g.sigma_speed_mps))
        vel_valid = np.asarray(g.vel_valid, bool)[inside]
    if gnss_used and g is not None and len(g.k) and antenna_sensor in est.sensors and len(k):
        R = quat_to_matrix(tr.q_L[k] / np.linalg.norm(tr.q_L[k], axis=1, keepdims=True))
        om = pre.increments[antenna_sensor].omega_S[k] - tr.bw[k]
        p_ant = tr.p_L[k] + np.einsum("kij,j->ki", R, l_S)
        v_ant = tr.v_L[k] + np.einsum("kij,kj->ki", R, np.cross(om, l_S))
        sig = np.column_stack([sh, sh, sv])
        r = (yp - (p_ant + dt[:, None] * v_ant)) / sig
        chi = np.sum(r * r, axis=1) / 3.0
        rejected = np.zeros(len(k), bool)
        if est.gnss_rejected_k is not None and len(est.gnss_rejected_k):
            rejected = np.isin(k, est.gnss_rejected_k)
        rep.gnss_epochs = int(len(k))
        rep.gnss_ms = float(np.mean(chi[~rejected])) if (~rejected).any() else float("nan")
        tk = t[k]
        worst, worst_t = 0.0, float(tk[0])
        lo = 0
        for hi in range(len(tk)):
            while tk[hi] - tk[lo] > cfg.window_s:
                lo += 1
            if tk[hi] - tk[lo] >= 0.5 * cfg.window_s or hi == len(tk) - 1:
                m = float(np.median(chi[lo : hi + 1]))
                if m > worst:
                    worst, worst_t = m, 0.5 * float(tk[lo] + tk[hi])
        rep.gnss_window_ms, rep.gnss_window_t_s = worst, worst_t
        vv = vel_valid & ~rejected
        if velocity_used and vv.any():
            rv = (yv[vv] - v_ant[vv]) / ss[vv, None]
            rep.velocity_ms = float(np.mean(np.sum(rv * rv, axis=1)) / 3.0)
        rep.rejected_share = float(rejected.mean())
        longest = 0.0
        for a, b in zip(*true_runs(rejected)):
            longest = max(longest, float(tk[b - 1] - tk[a]) + (tk[1] - tk[0] if len(tk) > 1 else 0.0))
        rep.rejected_longest_s = longest
    if contacts_used:
        rows = []
        feet = [f for f in est.stance if f in est.sensors]
        for i, foot in enumerate(feet):
            st = np.asarray(est.stance[foot], bool)
            v = est.sensors[foot].v_L
            for a, b in zip(*true_runs(st)):
                rr = v[a:b] / sigma_zv_mps
                ms = float(np.mean(np.sum(rr * rr, axis=1)) / 3.0)
                rows.append((i, t[a], t[b - 1], ms, 0.5 * float(np.sum(rr * rr))))
        rep.feet = feet
        rep.stance_table = np.asarray(rows, float).reshape(-1, 5)
        rep.stance_runs = len(rows)
        if rows:
            j = int(np.argmax(rep.stance_table[:, 3]))
            rep.contact_worst_ms = float(rep.stance_table[j, 3])
            rep.contact_worst_t_s = float(rep.stance_table[j, 1])
            rep.contact_worst_foot = feet[int(rep.stance_table[j, 0])]
            rep.contact_cost_total = float(rep.stance_table[:, 4].sum())
            out = rep.stance_table[:, 3] > cfg.contact_ms_max
            n_inst = np.round((rep.stance_table[:, 2] - rep.stance_table[:, 1]) / max(float(pre.T_s), 1e-9)) + 1
            rep.contact_outlier_runs = int(out.sum())
            rep.contact_outlier_share = float(n_inst[out].sum() / n_inst.sum())
    if cfg.enabled:
        reasons = rep.reasons
        if rep.gnss_epochs and rep.gnss_ms > cfg.gnss_ms_max:
            reasons.append(f"GNSS position residuals {rep.gnss_ms:.1f} sigma^2 per dof (limit {cfg.gnss_ms_max:g})")
        if rep.gnss_epochs and rep.gnss_window_ms > cfg.gnss_window_ms_max:
            reasons.append(f"the track leaves the fixes near {rep.gnss_window_t_s:.0f} s: median {rep.gnss_window_ms:.1f} "
                           f"sigma^2 per dof over {cfg.window_s:g} s (limit {cfg.gnss_window_ms_max:g})")
        if np.isfinite(rep.velocity_ms) and rep.velocity_ms > cfg.velocity_ms_max:
            reasons.append(f"GNSS velocity residuals {rep.velocity_ms:.1f} sigma^2 per dof (limit {cfg.velocity_ms_max:g})")
        if rep.stance_runs and rep.contact_outlier_share > cfg.contact_outlier_share_max:
            reasons.append(f"{100 * rep.contact_outlier_share:.0f} % of the stance instants not honoured (feet moving at more "
                           f"than {cfg.contact_ms_max:g} sigma^2 per dof; worst {rep.contact_worst_foot} at "
                           f"{rep.contact_worst_t_s:.1f} s; limit {100 * cfg.contact_outlier_share_max:g} %)")
        if np.isfinite(rep.dynamics_ms) and rep.dynamics_ms > cfg.dynamics_ms_max:
            reasons.append(f"the IMU data and the body model disagree: dynamics residuals {rep.dynamics_ms:.3g} sigma^2 per "
                           f"entry (limit {cfg.dynamics_ms_max:g}; body dimensions, mounts or sensor labels wrong?)")
        if rep.gnss_epochs and rep.rejected_share > cfg.rejected_share_max:
            reasons.append(f"{100 * rep.rejected_share:.0f} % of the GNSS epochs rejected (limit {100 * cfg.rejected_share_max:g} %)")
        if rep.max_violation > cfg.max_violation:
            reasons.append(f"constraint violation {rep.max_violation:.1e} (limit {cfg.max_violation:g})")
        if np.isfinite(rep.seam_jump_v_m) and rep.seam_jump_v_m > cfg.seam_jump_max_m:
            reasons.append(f"the windows' heights step by {rep.seam_jump_v_m:.2f} m at a seam (limit "
                           f"{cfg.seam_jump_max_m:g} m; smoother_windows.above_s = 0 for the full solve)")
        if np.isfinite(rep.last_sweep_move_m) and rep.last_sweep_move_m > cfg.sweep_move_max_m:
            reasons.append(f"the windows had not settled: the last sweep still moved a window by "
                           f"{rep.last_sweep_move_m:.2f} m (limit {cfg.sweep_move_max_m:g} m; more "
                           f"smoother_windows.sweeps, or smoother_windows.above_s = 0 for the full solve)")
        rep.passed = not reasons
    return rep
