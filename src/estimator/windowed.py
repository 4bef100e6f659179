"""The windowed smoother: a long recording solved in overlapping windows, one after another.

Why: the full-horizon smoother's peak memory grows ~6.7 MB per second of recording (MUMPS'
factor and CasADi's Jacobian/Hessian storage, docs/solver.md), so an hour needs more than the
machine has. Windows bound it by the window's length instead.

Windows (instants, ``smoother_windows`` in the configuration): window w covers [s_w, e_w) with
e_w - s_w = length; the next one starts at its seam s_{w+1} = e_w - overlap. Each window is
the smoother's problem over its instants (``estimate.run_smoother`` on the window's slice of
the preprocessing, with its robust passes), except that its first instant carries a marginal
(Gaussian) prior instead of the initialisation priors: the factors of every instant before the
seam, eliminated at the previous window's solution (the filter's arrival-cost machinery,
``elimination.StepLinearization``: the constraint null space, then the Schur complement), so
that the next window sees the past as the full solve would, to first order. The constant
accelerometer biases are part of that prior and so carried from window to window.

Output: instants [s_w, s_{w+1}) come from window w (each with at least ``overlap`` of future
data after it), the last window's to the end; the biases from the last window (which has
seen all the data through its prior). Same Estimate, same result file.

A later sweep's solve of a window resumes from that window's previous solve
(``smoother_windows.resume``): its solution as the start, its passes' decisions (robust losses,
stance-height Hessian, rejected GNSS epochs) kept, so it is one pass (``run_smoother(resume=)``).

What a seam loses (stated, not hidden): factors that reach over more than one step (the
stance-height prior's stance-to-stance pairs) cannot be carried by a prior on one instant; a
pair with one end before a seam and the other after it is in the window that holds both, then
dropped. With them goes the feet's level: on a 240 s walk the windows differ from the full
solve by ~0.5 m vertically (a level per window) and ~1 cm horizontally (docs/solver.md,
"Hour-long sessions"). Constant unknowns other than the biases (body calibration) are refused: their
factors touch every instant and the seam prior does not carry them.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
import time

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.estimator import interrupt
from gnssmocap.estimator.estimate import Estimate, make_estimate, run_smoother
from gnssmocap.estimator.elimination import StepLinearization
from gnssmocap.estimator.solve import SolveStats


def use_windows(cfg, n_inst: int, T_s: float) -> bool:
    """Whether a smoother over ``n_inst`` instants of ``T_s`` is solved in windows."""
    w = cfg.smoother_windows
    return w.above_s > 0 and (n_inst - 1) * T_s > w.above_s


def window_bounds(n_inst: int, length: int, overlap: int) -> list[tuple[int, int]]:
    """[(s_w, e_w)] instants of the windows: e_w - s_w = length (the last may be shorter, and
    is merged into the one before when it would be shorter than the overlap), s_{w+1} = e_w - overlap."""
    if not 0 < overlap < length:
        raise ValueError(f"overlap {overlap} must be within (0, {length})")
    out = []
    s = 0
    while True:
        e = min(s + length, n_inst)
        if n_inst - e < max(overlap, 2) and e < n_inst:  # a sliver at the end: extend this window
            e = n_inst
        out.append((s, e))
        if e >= n_inst:
            return out
        s = e - overlap


def slice_preprocessed(pre, a: int, b: int, q0: dict | None = None):
    """The preprocessing restricted to instants [a, b), re-indexed from 0 (a window's own
    'session'). ``q0``: {sensor: q_LS at a}, the initial orientations of the window's guess."""
    K1 = len(pre.t_s)
    out = copy.copy(pre)
    out.t_s = pre.t_s[a:b]
    incs = {}
    for s, inc in pre.increments.items():
        kw = {}
        for f in dataclasses.fields(inc):
            v = getattr(inc, f.name)
            if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == K1:
                v = v[a:b]
            elif isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == K1 - 1:
                v = v[a : b - 1]
            kw[f.name] = v
        incs[s] = type(inc)(**kw)
    out.increments = incs
    out.stance = {s: v[a:b] for s, v in pre.stance.items()}
    if pre.mag_S is not None:
        out.mag_S = {s: v[a:b] for s, v in pre.mag_S.items()}
    if pre.gnss is not None:
        g = pre.gnss
        m = (g.k >= a) & (g.k < b)
        kw = {}
        for f in dataclasses.fields(g):
            v = getattr(g, f.name)
            if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == len(g.k):
                v = v[m]
            kw[f.name] = v
        kw["k"] = g.k[m] - a
        out.gnss = type(g)(**kw)
    if q0 is not None:
        out.q_LS0 = {s: np.asarray(q0[s], float) for s in pre.q_LS0}
    out.log = []
    return out


def marginalize_span(problem, x: np.ndarray, p: np.ndarray, n_elim: int, first_window: bool, reverse: bool = False):
    """Prior ``(z_bar, g, H)`` (x-space, the filter's arrival form) of a window solved at
    ``x``, after eliminating its first ``n_elim`` instants (a prior on x_{n_elim}), or with
    ``reverse`` its last ``n_elim`` (a prior on x_{n - n_elim - 1}, from the instants after it),
    together with the biases. Forward it is the filter's chain of eliminations (same factors,
    same code: ``elimination.StepLinearization``, one batched linearisation of every factor
    involved); backward the mirror image (each step eliminates x_j with the factors that
    touch it and nothing later, the dynamics into x_j included).

    ``first_window``: the window starts the recording, so the initialisation and bias priors
    are among the eliminated factors (forward only). The window's own prior at the eliminated
    end (``arrival`` forward, ``departure`` backward) starts the chain. Returns the prior and
    the number of factors dropped because they reach over more than one step."""
    n = problem.layout.n_inst
    order_j = list(range(n_elim)) if not reverse else list(range(n - 1, n - 1 - n_elim, -1))
    lin = StepLinearization(problem, x, p, order_j, first_window=first_window, reverse=reverse)
    prior = lin.own_prior()
    for j in order_j:
        prior = lin.eliminate(j, prior)
    return prior, lin.dropped


def run_windowed(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None,
                 codegen=None) -> Estimate:
    """The smoother in overlapping windows (module docstring); the same Estimate as
    ``estimate.run_smoother``. A window that does not converge makes the whole estimate not
    converged (its status names the window); the windows after it are still solved."""
    t_start = time.perf_counter() if t_start is None else t_start
    if cfg.calibrate.any:
        raise InputError("body calibration (calibrate.*) needs the full-horizon smoother: set "
                         "smoother_windows.above_s = 0, or leave calibration off for a recording this long")
    T = pre.T_s
    K1 = len(pre.t_s)
    wc = cfg.smoother_windows
    length = max(int(round(wc.length_s / T)), 3)
    overlap = min(max(int(round(wc.overlap_s / T)), 1), length - 1)
    bounds = window_bounds(K1, length, overlap)
    nw = len(bounds)
    sensors = tuple(sensor_segments)
    sweeps = min(wc.sweeps, 1 if nw == 1 else wc.sweeps)
    n_solves = nw + (sweeps - 1) * (nw - 1)
    arrivals: list = [None] * nw  # the forward prior each window was solved with
    sols: list = [None] * nw  # (layout, x) of each window's latest solve
    final_stats: list = [None] * nw
    rejected: dict[int, np.ndarray] = {}
    forward_bad = []
    dropped_total = 0
    t_loop = time.perf_counter()
    done = [0]
    every: list[SolveStats] = []  # every solve's stats, both sweeps
    state = {"est": None}

    resumes: list = [None] * nw  # what a later solve of each window resumes from (``run_smoother(resume=)``)

    def solve(w, arrival, departure, warm, label):
        s, e = bounds[w]
        t0 = time.perf_counter()
        q0 = None
        if w > 0 and sols[w - 1] is not None and departure is None:
            lay_p, x_p = sols[w - 1]
            qp = lay_p.unpack(x_p)
            q0 = {sn: qp[sn]["q"][s - bounds[w - 1][0]] / np.linalg.norm(qp[sn]["q"][s - bounds[w - 1][0]])
                  for sn in sensors}
        pre_w = slice_preprocessed(pre, s, e, q0)
        keep: dict = {}
        try:
            est_w = run_smoother(session, pre_w, cfg, dims, set_name, sensor_segments, chain, progress=False,
                                 t_start=t0, codegen=codegen, arrival=arrival, departure=departure, warm_start=warm,
                                 keep=keep, resume=resume_from(w))
        except interrupt.Interrupted as stop:
            pieces = _pieces(bounds, sols, K1, upto=w)
            raise interrupt.Interrupted(stop.signum, _stitch_partial(pieces, stop, s, pre, cfg, dims, set_name,
                                                                     sensor_segments, chain, session)) from None
        if "x" not in keep:
            raise RuntimeError("the window's solve returned no solution")
        state["est"] = est_w
        every.append(est_w.stats)
        done[0] += 1
        if progress:
            el = time.perf_counter() - t_loop
            st = est_w.stats
            print(f"smoother: {label + ' ' if label else ''}window {w + 1}/{nw} [{pre.t_s[s] - pre.t_s[0]:.0f}, {pre.t_s[e - 1] - pre.t_s[0]:.0f}] s  "
                  f"{st.iterations} iterations  {st.status}  {time.perf_counter() - t0:.1f} s  "
                  f"(eta {el / done[0] * (n_solves - done[0]):.0f} s)", file=sys.stderr, flush=True)
        return est_w, keep

    def resume_from(w):
        r = resumes[w]
        if r is None or wc.resume != "on":
            return None
        return r if wc.warm_duals else {**r, "lam": None}

    def warm_forward(w):
        def warm(layout, x0):
            if w == 0:
                return x0
            # the previous window's solution over the overlap; this window's own guess after it,
            # its positions shifted to meet that solution at the overlap's end
            s = bounds[w][0]
            lay_p, x_p = sols[w - 1]
            s_p = bounds[w - 1][0]
            st_p = lay_p.unpack(x_p)
            st0 = layout.unpack(x0)
            n_ov = s_p + lay_p.n_inst - s
            for sn in sensors:
                shift = st_p[sn]["p"][-1] - st0[sn]["p"][n_ov - 1]
                for f in ("p", "v", "q", "bw"):
                    st0[sn][f][:n_ov] = st_p[sn][f][s - s_p:]
                st0[sn]["p"][n_ov:] += shift
                st0[sn]["ba"] = st_p[sn]["ba"]
            for name, v in st_p.get("extras", {}).items():
                if v.ndim == 2:
                    st0["extras"][name][:n_ov] = v[s - s_p:]
            return layout.pack(st0)
        return warm

    # sweeps alternate forward and backward (block Gauss-Seidel on the whole problem). Each solve
    # of window w uses the marginal of everything before its start (from window w-1's latest
    # solution) and, once there is one, of everything after its end (from window w+1's), so that
    # every factor is in exactly one of a window's own terms, its forward prior or its backward
    # prior; each solve then updates the priors it gives its two neighbours
    departures: list = [None] * nw
    for sweep in range(sweeps):
        fwd = sweep % 2 == 0
        order = list(range(nw)) if fwd else list(range(nw - 2, -1, -1))
        if fwd and sweep > 0:
            order = order[1:]  # window 0 was just solved by the backward sweep
        label = ("forward" if fwd else "backward") + (f" {sweep + 1}" if sweeps > 2 else "") if sweeps > 1 else ""
        for w in order:
            warm = warm_forward(w) if sols[w] is None else (lambda layout, x0, x_w=sols[w][1]: x_w.copy())
            cached = _cached_keys()
            est_w, keep = solve(w, arrivals[w], departures[w], warm, label)
            sols[w] = (keep["problem"].layout, keep["x"])
            resumes[w] = keep.get("resume")
            final_stats[w] = est_w.stats
            rejected[w] = np.asarray(keep["rejected_k"]) + bounds[w][0]
            if sweep == 0 and not est_w.stats.converged:
                forward_bad.append(w)
            _forget(cached)
            if w + 1 < nw and (fwd or w == 0):
                arrivals[w + 1], dropped = marginalize_span(keep["problem"], keep["x"], keep["p"],
                                                            bounds[w + 1][0] - bounds[w][0], first_window=w == 0)
                dropped_total += dropped if sweep == 0 else 0
            # a backward sweep hands its next window the prior at once; the forward sweep's last
            # window starts the next backward sweep
            if w > 0 and (not fwd or (w == nw - 1 and sweep + 1 < sweeps)):
                departures[w - 1], dropped = marginalize_span(keep["problem"], keep["x"], keep["p"],
                                                              bounds[w][1] - bounds[w - 1][1], first_window=False,
                                                              reverse=True)
    bad = [(w, st.status) for w, st in enumerate(final_stats) if not st.converged]
    pieces = _pieces(bounds, sols, K1)
    # an epoch rejected by the window that outputs it
    rej = [r[(r >= a) & (r < b)] for r, (a, b, *_rest) in zip(rejected.values(), pieces)]
    return _stitch(pieces, K1, pre, cfg, dims, set_name, sensor_segments, chain, final_stats, bad, rej, dropped_total,
                   bounds, t_start, session, state["est"], sweeps, forward_bad, every)


def _cached_keys() -> set:
    from gnssmocap.estimator import estimate as E

    return set(E._PROBLEMS)


def _forget(before: set) -> None:
    """Drop a window's problems from the per-process problem cache (``estimate.prepare_problem``;
    every key not in ``before``): each window has its own structure (its stance pairs), none is
    solved twice within a sweep, and eight cached 120 s windows would hold ~4 GB of graph. The
    solve's ``keep`` still holds the last one until its priors are taken."""
    from gnssmocap.estimator import estimate as E

    for key in [k for k in E._PROBLEMS if k not in before]:
        del E._PROBLEMS[key]


def _pieces(bounds, sols, K1, upto=None):
    """(output start, output end, window start, layout, x) of the windows solved so far."""
    out = []
    n = len(bounds) if upto is None else upto
    for w in range(n):
        if sols[w] is None:
            break
        end = bounds[w + 1][0] if w + 1 < len(bounds) else K1
        out.append((bounds[w][0], end, bounds[w][0], sols[w][0], sols[w][1]))
    return out


def _stitched_x(pieces, n_inst, sensors, instant_extras):
    from gnssmocap.estimator.layout import Layout

    lay = Layout(sensors, n_inst, instant_extras=instant_extras)
    out = {sn: {f: np.zeros((n_inst, d)) for f, d in (("p", 3), ("v", 3), ("q", 4), ("bw", 3))} for sn in sensors}
    extras = {name: np.zeros((n_inst, d)) for name, d in instant_extras}
    for a, b, s, layout_w, x_w in pieces:
        st = layout_w.unpack(x_w)
        for sn in sensors:
            for f in ("p", "v", "q", "bw"):
                out[sn][f][a:b] = st[sn][f][a - s : b - s]
            out[sn]["ba"] = st[sn]["ba"]
        for name in extras:
            extras[name][a:b] = st["extras"][name][a - s : b - s]
    if extras:
        out["extras"] = extras
    return lay, lay.pack(out)


def _stitch(pieces, K1, pre, cfg, dims, set_name, sensor_segments, chain, stats_w, bad, rejected, dropped, bounds,
            t_start, session, est_last, sweeps, forward_bad, every) -> Estimate:
    from gnssmocap.estimator.spec import make_spec

    sensors = tuple(sensor_segments)
    layout0 = pieces[0][3]
    lay, x_all = _stitched_x(pieces, K1, sensors, layout0.instant_extras)
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    spec_all = make_spec(sensor_segments, chain, K1, cfg, has_gnss, antenna_segment)
    stats = _combine(stats_w, every, bounds, K1, t_start)
    if bad:
        stats.converged = False
        w, status = bad[0]
        stats.status = f"{status} (window {w + 1} of {len(bounds)}; {len(bad)} window(s) not converged)"
    rej = np.unique(np.concatenate(rejected)).astype(np.int64) if rejected else np.zeros(0, dtype=np.int64)
    pre.log.append(f"smoother: {len(bounds)} overlapping windows of {cfg.smoother_windows.length_s:g} s "
                   f"(overlap {cfg.smoother_windows.overlap_s:g} s, {sweeps} sweep(s) alternating forward and backward; "
                   f"the recording is longer than smoother_windows.above_s = {cfg.smoother_windows.above_s:g} s)")
    if sweeps > 1 and forward_bad:
        pre.log.append(f"smoother: {len(forward_bad)} window(s) did not converge in the first sweep "
                       f"(first: window {forward_bad[0] + 1}); later sweeps solved them again")
    stats.extra["sweeps"] = sweeps
    if dropped:
        pre.log.append(f"smoother: {dropped} factor(s) reaching over more than one step left out of the seams' priors "
                       "(stance-height pairs across a seam): each window's height level then comes from its own GNSS "
                       "heights, and the vertical can differ from a full solve by decimetres (0.53 m RMS on a simulated "
                       "240 s walk, docs/solver.md 'Hour-long sessions'; smoother_windows.above_s = 0 for the full solve)")
    if len(rej):
        pre.log.append(f"GNSS: {len(rej)} epoch(s) beyond the chi-square gate rejected in their windows")
    return make_estimate("smoother", lay, x_all, spec_all, pre, cfg, dims, set_name, sensor_segments, stats,
                         gnss_rejected_k=rej, gnss_rejected_chi2=np.full(len(rej), np.nan),
                         lever_arm_S=est_last.lever_arm_S)


def _combine(stats_w, every, bounds, K1, t_start) -> SolveStats:
    """Final windows' statuses and violations; iterations and times of every solve summed."""
    last = stats_w[-1]
    st = dataclasses.replace(last, extra={})
    st.iterations = sum(s.iterations for s in every)
    st.t_function_s = sum(s.t_function_s for s in every)
    st.t_linear_algebra_s = sum(s.t_linear_algebra_s for s in every)
    st.build_s = sum(s.build_s for s in every)
    st.wall_s = time.perf_counter() - t_start
    st.max_violation = max(s.max_violation for s in stats_w)
    st.cost = float("nan")  # overlapping windows have no single cost
    st.cost_by_term = {}
    st.n_x = max(s.n_x for s in stats_w)
    st.n_g = max(s.n_g for s in stats_w)
    # the dynamics' residual scale: each window's, weighted by the instants it outputs
    outs = [(bounds[i + 1][0] if i + 1 < len(bounds) else K1) - bounds[i][0] for i in range(len(stats_w))]
    dyn = [(s.extra.get("dynamics_ms"), n) for s, n in zip(stats_w, outs) if s.extra.get("dynamics_ms") is not None]
    if dyn:
        st.extra["dynamics_ms"] = float(sum(d * n for d, n in dyn) / sum(n for _, n in dyn))
    st.extra["windows"] = [[int(a), int(b)] for a, b in bounds[: len(stats_w)]]
    st.extra["window_iterations"] = [int(s.iterations) for s in stats_w]  # the final solve of each
    st.extra["solves"] = len(every)
    st.extra["window_status"] = [s.status for s in stats_w]
    return st


def _stitch_partial(pieces, stop, s_w, pre, cfg, dims, set_name, sensor_segments, chain, session):
    """A stop request inside window w: the instants output so far plus the interrupted window's
    last iterate up to its end, marked not converged (the filter's truncated form)."""
    part = stop.partial
    if part is None:
        return None
    sensors = tuple(sensor_segments)
    # the partial window as a piece, from its Estimate's sensor trajectories
    n_w = len(part.t_s)
    from gnssmocap.estimator.layout import Layout

    lay_w = Layout(sensors, n_w)
    x_w = lay_w.pack({sn: {"p": part.sensors[sn].p_L, "v": part.sensors[sn].v_L, "q": part.sensors[sn].q_L,
                           "bw": part.sensors[sn].bw, "ba": part.sensors[sn].ba} for sn in sensors})
    kept = [(a, b, s, lay, x) for a, b, s, lay, x in pieces if not lay.instant_extras]
    if len(kept) != len(pieces):
        return None
    kept.append((s_w, s_w + n_w, s_w, lay_w, x_w))
    K1 = s_w + n_w
    pre_t = copy.copy(pre)
    pre_t.t_s = pre.t_s[:K1]
    pre_t.stance = {k: v[:K1] for k, v in pre.stance.items()}
    pre_t.log = list(pre.log) + [f"smoother: stopped in window {len(pieces) + 1} after {K1} of {len(pre.t_s)} instants"]
    lay, x_all = _stitched_x(kept, K1, sensors, ())
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    from gnssmocap.estimator.spec import make_spec

    spec_all = make_spec(sensor_segments, chain, K1, cfg, has_gnss, antenna_segment)
    stats = dataclasses.replace(part.stats, status="Interrupted", converged=False, cost=float("nan"), cost_by_term={})
    est = make_estimate("smoother", lay, x_all, spec_all, pre_t, cfg, dims, set_name, sensor_segments, stats,
                        lever_arm_S=part.lever_arm_S)
    if est.gnss_k is not None:
        est.gnss_k = est.gnss_k[est.gnss_k < K1]
    return est
