"""The smoother and the shared estimate driver: session -> Estimate.

``estimate(session, cfg)`` preprocesses the session, builds the structure of the MAP problem
(eq. 2.21) once, fills its parameters, computes an initial guess and solves it with IPOPT over
the whole recording (the smoother) or hands it to the moving-window filter.
The returned :class:`Estimate` holds numpy arrays only.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gnssmocap import __version__, code_fingerprint
from gnssmocap.errors import InputError
from gnssmocap.estimator import interrupt
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.estimator.initial_guess import segment_from_sensor
from gnssmocap.estimator.solve import SolveStats
from gnssmocap.io.session import Reference, Session
from gnssmocap.models.body import SENSOR_SETS, BodyDimensions
from gnssmocap.models.rotations import quat_to_matrix


@dataclass
class Trajectory:
    """p_L (K,3) m, q_L (K,4) (q_LS or q_LB), and for sensors v_L (K,3), bw (K,3), ba (3,)."""

    p_L: np.ndarray
    q_L: np.ndarray
    v_L: np.ndarray | None = None
    bw: np.ndarray | None = None
    ba: np.ndarray | None = None


@dataclass
class Estimate:
    """The result of one estimate (smoother or filter), on the processing instants ``t_s``."""

    solver: str
    t_s: np.ndarray
    sensors: dict[str, Trajectory]
    segments: dict[str, Trajectory]
    sensor_segments: dict[str, str]
    config: EstimatorConfig
    stats: SolveStats
    reference: Reference
    dims: BodyDimensions
    session_path: str | None = None
    session_sha256: str | None = None
    sensor_set: str = ""
    joint_gap_m: np.ndarray | None = None  # (K,) max over joints of ||c_bio||
    stance: dict[str, np.ndarray] = field(default_factory=dict)
    gnss_k: np.ndarray | None = None  # instants that had a GNSS fix applied
    gnss_rejected_k: np.ndarray | None = None  # instants whose fix was gated out / down-weighted
    gnss_rejected_chi2: np.ndarray | None = None  # their chi-square (whitened position residual)
    imu_gaps: dict[str, np.ndarray] = field(default_factory=dict)  # {sensor: (n,2) s} interpolated IMU gaps
    step_latency_ms: np.ndarray | None = None  # filter only
    antenna_sensor: str | None = None  # the sensor the GNSS fixes were applied to
    lever_arm_S: np.ndarray | None = None  # the antenna relative to it, sensor frame (m)
    consistency: object | None = None  # consistency.ConsistencyReport
    covariance: dict[str, np.ndarray] = field(default_factory=dict)  # filter only
    log: list[str] = field(default_factory=list)
    version: str = __version__
    code_fingerprint: str = field(default_factory=code_fingerprint)

    @property
    def converged(self) -> bool:
        return self.stats.converged

    @property
    def suspect(self) -> bool:
        """True when the consistency check failed (``consistency.reasons`` says why)."""
        return self.consistency is not None and self.consistency.checked and not self.consistency.passed

    @property
    def suspect_reason(self) -> str:
        return "; ".join(self.consistency.reasons) if self.suspect else ""


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def resolve_sensor_set(session: Session, name: str) -> tuple[str, dict[str, str], str]:
    """(preset name, {sensor: segment}, chain) for the session's suit sensors."""
    seg_of = {n: s.segment for n, s in session.imus.items()}
    if not seg_of:
        raise InputError("the session has no IMU streams to estimate from", file=session.source_path, field="/imu")
    segs = set(seg_of.values())
    if name == "auto":
        for cand in ("full_lower_body", "pelvis_feet", "feet", "single_pelvis", "single_foot_l", "single_foot_r"):
            if set(SENSOR_SETS[cand].sensors) == segs:
                name = cand
                break
        else:
            raise InputError(
                f"no sensor-set preset matches the session's sensors {sorted(segs)}; name one with --set sensor_set=...",
                file=session.source_path,
            )
    if name not in SENSOR_SETS:
        raise InputError(f"unknown sensor set {name!r}; known: {sorted(SENSOR_SETS)}")
    preset = SENSOR_SETS[name]
    missing = set(preset.sensors) - segs
    if missing:
        raise InputError(f"sensor set {name} needs sensors on {sorted(missing)}", file=session.source_path)
    chosen = {n: s for n, s in seg_of.items() if s in preset.sensors}
    return name, chosen, preset.chain


def lever_arm_in_sensor(mount, r_ant_B: np.ndarray) -> np.ndarray:
    """Antenna position relative to its carrier sensor, in the sensor frame (m)."""
    return quat_to_matrix(mount.q_BS).T @ (np.asarray(r_ant_B, dtype=float) - mount.r_B_m)


def build_outputs(layout, x: np.ndarray, mounts, sensor_segments, dims, spec) -> tuple[dict, dict, np.ndarray]:
    """Sensor trajectories, rigid-placement segment poses and the joint gaps from a solution."""
    st = layout.unpack(x)
    st.pop("extras", None)  # extra states (calibration unknowns: already applied to mounts and dims)
    sensors = {s: Trajectory(p_L=st[s]["p"], q_L=st[s]["q"], v_L=st[s]["v"], bw=st[s]["bw"], ba=st[s]["ba"])
               for s in layout.sensors}
    segments: dict[str, Trajectory] = {}
    for s, seg in sensor_segments.items():
        m = mounts[s]
        p_B, q_LB = segment_from_sensor(st[s]["p"], st[s]["q"] / np.linalg.norm(st[s]["q"], axis=1, keepdims=True), m.r_B_m, m.q_BS)
        segments[seg] = Trajectory(p_L=p_B, q_L=q_LB)
    gaps = np.zeros(layout.n_inst)
    offs = dims.joint_offsets()
    for j in spec.joints:
        sp, sc = sensor_segments[j.parent], sensor_segments[j.child]
        pm, qm = segments[sp].p_L, segments[sp].q_L
        pc = segments[sc].p_L
        c = pm + np.einsum("kij,j->ki", quat_to_matrix(qm), offs[j.name]) - pc
        gaps = np.maximum(gaps, np.linalg.norm(c, axis=1))
    return sensors, segments, gaps


def estimate(session: Session, cfg: EstimatorConfig | None = None, progress: bool = False, codegen=None) -> Estimate:
    """Estimate a session with the configured solver (smoother or filter).

    codegen: None (``cfg.solver_options.codegen``: compiled stage functions from the default
    cache, in-process ones with a note when no C compiler works), False (in-process CasADi
    functions), True (compiled; no compiler is an error) or a ``CodegenOptions`` or exported
    solver; the result is the same (``gnssmocap.estimator.codegen.resolve``)."""
    cfg = cfg or EstimatorConfig()
    from threadpoolctl import threadpool_limits

    from gnssmocap.estimator.codegen import resolve

    codegen = resolve(codegen, cfg, progress)
    with threadpool_limits(limits=1):
        return _estimate(session, cfg, progress, codegen)


def preprocess_config(cfg: EstimatorConfig, sensor_segments: dict[str, str]):
    """The ``PreprocessConfig`` of an estimate with ``cfg`` on these sensors."""
    from gnssmocap.estimator.preprocess import PreprocessConfig

    return PreprocessConfig(
        rate_hz=cfg.rate_hz,
        gnss_rule=cfg.gnss_rule,
        use_given_contacts=cfg.use_given_contacts,
        sensors=tuple(sensor_segments),
        sigma_hor_min_m=cfg.sigmas.gnss_hor_floor_m,
        sigma_vert_min_m=cfg.sigmas.gnss_vert_floor_m,
        sigma_speed_min_mps=cfg.sigmas.gnss_speed_floor_mps,
        max_gap_s=cfg.imu_max_gap_s,
        stance=cfg.stance,
        bias_up_from_run="feet" if cfg.foot_bias_up_from_run else "none",
        bias_up_settle_s=cfg.foot_bias_up_settle_s,
        bias_up_settle_rule=cfg.foot_bias_up_settle_rule,
        stance_samples=cfg.terms.stance_samples != "off",
    )


def _estimate(session: Session, cfg: EstimatorConfig, progress: bool, codegen=None) -> Estimate:
    from gnssmocap.estimator.preprocess import preprocess

    t_start = time.perf_counter()
    fit_log = None
    if cfg.gnss.estimate_params and cfg.gnss.error_model == "markov":
        from gnssmocap.estimator.gnss_error import fit_error_model, fit_message

        cfg, fit = fit_error_model(session, cfg)
        fit_log = fit_message(fit)
    set_name, sensor_segments, chain = resolve_sensor_set(session, cfg.sensor_set)
    pre = preprocess(session, preprocess_config(cfg, sensor_segments))
    if fit_log:
        pre.log.append(fit_log)
    dims = BodyDimensions.from_height(session.subject.height_m, session.subject.segment_lengths_m or None)
    if cfg.solver == "filter":
        from gnssmocap.estimator.filter import run_filter

        if cfg.filter_calibrate_s > 0:  # calibrated by a smoother over the first seconds
            from gnssmocap.estimator.export import ExportedSolver
            from gnssmocap.estimator.filter_calibration import run_calibrated_filter

            if isinstance(codegen, ExportedSolver):
                raise InputError("filter_calibrate_s needs the calibrating smoother's stages, which an exported filter "
                                 "solver does not carry: set filter_calibrate_s = 0 or estimate without --solver-dir")

            est = run_calibrated_filter(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=progress,
                                        t_start=t_start, codegen=codegen)
        else:
            if cfg.calibrate.any:
                pre.log.append("calibration: the filter calibrates only with filter_calibrate_s > 0; it uses the prior "
                               "lengths and mounts (docs/calibration.md)")
            est = run_filter(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=progress,
                             t_start=t_start, codegen=codegen)
    else:
        from gnssmocap.estimator.windowed import run_windowed, use_windows

        run = run_windowed if use_windows(cfg, len(pre.t_s), pre.T_s) else run_smoother
        if run is run_windowed and cfg.calibrate.any:  # the first window calibrates the body
            from gnssmocap.estimator.windowed_calibration import run_calibrated_windows

            run = run_calibrated_windows
        est = run(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=progress, t_start=t_start, codegen=codegen)
    check_consistency(est, pre, cfg)
    if session.source_path:
        est.session_path = str(Path(session.source_path).resolve())
        try:
            est.session_sha256 = file_sha256(session.source_path)
        except OSError:
            est.session_sha256 = None
    return est


def check_consistency(est: Estimate, pre, cfg: EstimatorConfig) -> None:
    """Attach the consistency report (``estimator.consistency``) to ``est``."""
    from gnssmocap.estimator.consistency import check

    t = est.config.terms
    l_S = est.lever_arm_S if est.lever_arm_S is not None else np.zeros(3)
    sig_zv = cfg.sigmas.for_step(pre.T_s).zero_velocity_mps
    est.consistency = check(est, pre, est.antenna_sensor, l_S, sig_zv, cfg.consistency,
                            gnss_used=t.gnss_position, contacts_used=t.contacts, velocity_used=t.gnss_velocity)
    if est.suspect:
        est.log.append(f"consistency: suspect: {est.suspect_reason}")


def antenna_lever_arm(session, pre, spec, cfg) -> np.ndarray:
    """The antenna relative to its carrier sensor, in the sensor frame (zero without the lever-arm term)."""
    if spec.antenna_sensor is None or session.gnss is None or not cfg.terms.lever_arm:
        return np.zeros(3)
    seg = spec.segments[spec.antenna_sensor]
    if seg != session.gnss.antenna_segment:
        # the antenna's segment carries no sensor of this set: the fixes are applied to the
        # root sensor without a lever arm (the thesis' model), and the log says so
        pre.log.append(
            f"GNSS: the antenna is on {session.gnss.antenna_segment!r}, which has no sensor in this set; "
            f"fixes applied to {spec.antenna_sensor!r} without a lever arm"
        )
        return np.zeros(3)
    # the prior mount: body calibration leaves the lever arm at it (docs/calibration.md), and a
    # filter calibrated by a smoother keeps that smoother's lever arm (``pre.antenna_mount``)
    mount = getattr(pre, "antenna_mount", None) or pre.mounts[spec.antenna_sensor]
    return lever_arm_in_sensor(mount, session.gnss.lever_arm_B_m)


def initial_priors(pre, spec, cfg, l_S) -> tuple[dict, np.ndarray]:
    """Initialisation priors (eq. 2.21) and the root's initial position.

    Position: the first GNSS fix (minus the lever arm) whenever the session has GNSS — also when
    the GNSS term is off, as in the thesis (section 4.1) — else the origin. Under the ``markov``
    error model its sigma is ``sigmas.init_pos_markov_m`` (wide: the first fix's error is e_0).
    """
    sig = cfg.sigmas.for_step(pre.T_s)
    root = spec.antenna_sensor or spec.position_prior_sensors[0]
    q0 = pre.q_LS0[root]
    if pre.p_L0_antenna is not None:
        p_root0 = np.asarray(pre.p_L0_antenna) - quat_to_matrix(q0) @ l_S
        sig_p = sig.position_prior_m
        if spec.gnss_error == "markov":  # the first fix is already e_0's (sigmas.init_pos_markov_m)
            sig_p = np.full(3, cfg.sigmas.init_pos_markov_m)
    else:
        p_root0 = np.zeros(3)
        sig_p = sig.position_prior_m
    priors = {"p": {root: (p_root0, sig_p)}, "q": {}}
    return priors, p_root0


_PROBLEMS: dict = {}
#: assembled problems kept per process (an 80 s smoother problem holds ~30 MB of graph)
PROBLEM_CACHE_SIZE = 8
_FALLBACK_NOTED: set = set()


def prepare_problem(spec, codegen=None):
    """``Problem(spec)``, its stage functions compiled when ``codegen`` is given
    (``CodegenOptions`` or an exported solver's ``ExportedSolver``), substituted before the one
    assembly; returns (problem, report dict).

    Problems are cached per (structure, code) within a process: the ablation's and the
    benchmarks' repeated estimates of one session build it once. The parameters are filled
    per solve and the lever arm set per estimate, so a cached problem carries nothing over."""
    from gnssmocap.estimator.problem import Problem

    code_key = None if codegen is None else (codegen.cache_key() if hasattr(codegen, "cache_key") else ("obj", id(codegen)))
    key = (spec.key(), code_key)
    hit = _PROBLEMS.pop(key, None)
    if hit is not None:
        _PROBLEMS[key] = hit  # most recently used last
        return hit[0], ({**hit[1], "built": {}, "problem_cached": True} if hit[1] else {})
    report: dict = {}
    if codegen is None:
        prob = Problem(spec)
    else:
        def functions(derivs):
            externals, rep = codegen.functions(derivs)
            report.update(rep)
            return externals

        prob = Problem(spec, functions=functions)
        reason = report.get("fallback")
        if reason and reason not in _FALLBACK_NOTED:
            import sys

            _FALLBACK_NOTED.add(reason)
            print(f"note: generated code unavailable ({reason}); using in-process functions", file=sys.stderr)
    _PROBLEMS[key] = (prob, report)
    while len(_PROBLEMS) > PROBLEM_CACHE_SIZE:
        _PROBLEMS.pop(next(iter(_PROBLEMS)))
    return prob, report


class _ExactPassFailed(Exception):
    """The stance-height prior's exact-Hessian pass ended without converging (``run_smoother``
    then solves the estimate again from its initial guess with the clipped curvature)."""

    def __init__(self, status: str, passes: list, build_s: float):
        super().__init__(status)
        self.status, self.passes, self.build_s = status, passes, build_s


#: the exact stance-height pass's iteration budget: at least this many, or twice the clipped
#: pass' iterations. Newton from the clipped pass's point near a minimum needs 1-41 (ten 80 s
#: walks, a 160 s and a 320 s walk); one that runs on has left the minimum's basin (a 16 s
#: feet-only walk with a stiff zero-velocity sigma climbed from cost 2.7e3 to 7e8 in 300)
EXACT_PASS_MIN_ITER = 50


def _exact_pass_budget(min_iter: int, first_pass_iterations: int) -> int:
    """Iterations allowed to the exact stance-height pass (``EXACT_PASS_MIN_ITER``)."""
    return max(int(min_iter), 2 * int(first_pass_iterations))


def run_smoother(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None, codegen=None,
                 arrival=None, departure=None, warm_start=None, keep=None, resume=None, seam_heights=None) -> Estimate:
    """The smoother: one solve over the whole recording, then (each only when needed) a pass
    with the robust loss on the zero-velocity updates and a pass without the GNSS outliers.

    With ``solver_options.stance_height_hessian = "exact-final"`` a pass with the stance-height
    prior's exact Hessian that does not converge within its budget (``EXACT_PASS_MIN_ITER``)
    makes the whole estimate start again from its initial guess with the clipped curvature: the
    former path exactly, so its result is the clipped smoother's; the abandoned passes are
    counted in the iterations and the log says so.

    A stop request (``interrupt``) ends the current IPOPT iteration and raises
    ``interrupt.Interrupted`` carrying the last iterate as a not-converged Estimate.

    One window of the windowed smoother (``estimator.windowed``) passes ``arrival`` (the
    marginal prior ``(z_bar, g, H)`` on its first instant and the biases, in place of the
    initialisation priors), ``departure`` (the same on its last instant, from the instants
    after it), ``seam_heights`` (``{"arrival": ((foot sensor, instant), ...), "departure": ...}``:
    the stance-height pairs across its seams, whose far ends' heights the two priors carry
    after the biases: ``spec.ProblemSpec.arrival_heights``), ``warm_start(layout, x0) -> x0`` (the previous window's solution
    over the overlap) and ``keep`` (a dict that receives the problem, solution and parameters,
    and under ``"resume"`` what a later solve of the same window resumes from).

    ``resume`` (a later sweep's solve of a window, ``keep["resume"]`` of its previous solve):
    the passes' decisions already taken there are kept instead of taken again — the robust
    losses (``contacts_loss``, ``gnss_loss``), the stance-height Hessian, the rejected GNSS
    epochs (window instants) — so the window is solved in one pass from ``warm_start``'s
    point, with IPOPT warm started from the previous multipliers ``lam`` (``(lam_g, lam_x)``)
    when ``smoother_windows.warm_duals`` is on; epochs beyond the gate at that solution are
    rejected too and the window solved once more."""
    t_start = time.perf_counter() if t_start is None else t_start
    args = (session, pre, cfg, dims, set_name, sensor_segments, chain)
    kw = dict(progress=progress, t_start=t_start, codegen=codegen, arrival=arrival, departure=departure,
              warm_start=warm_start, keep=keep, resume=resume, seam_heights=seam_heights)
    n_log = len(pre.log)
    try:
        return _run_smoother(*args, **kw)
    except _ExactPassFailed as fail:
        # the lines of the abandoned attempt (outliers found, passes started) are said again by
        # the former path where they still hold
        del pre.log[n_log:]
        start = "the initial guess" if resume is None else "the window's warm start"
        pre.log.append(f"smoother: the stance-height prior's exact Hessian ended {fail.status} after "
                       f"{sum(st.iterations for st in fail.passes)} iterations: solved again from {start} "
                       "with the clipped one (solver_options.stance_height_hessian)")
        so = cfg.solver_options
        cfg_clipped = replace(cfg, solver_options=replace(so, stance_height_hessian="clipped"))
        if resume is not None:  # a resumed window keeps its other decisions (and rejected epochs)
            kw["resume"] = {**resume, "stance_height_hessian": "clipped"}
        est = _run_smoother(session, pre, cfg_clipped, dims, set_name, sensor_segments, chain,
                            abandoned=fail, **kw)
        est.config = cfg
        return est


def _run_smoother(session, pre, cfg, dims, set_name, sensor_segments, chain, progress=False, t_start=None,
                  codegen=None, arrival=None, departure=None, warm_start=None, keep=None, resume=None,
                  abandoned: _ExactPassFailed | None = None, seam_heights=None) -> Estimate:
    """``run_smoother``'s one attempt; ``abandoned``: an earlier attempt's failed exact pass,
    whose passes are counted in this one's statistics."""
    from gnssmocap.estimator.initial_guess import initial_guess
    from gnssmocap.estimator.problem import make_spec, stance_height_pairs
    from gnssmocap.estimator.solve import _Progress, make_solver, run

    t_start = time.perf_counter() if t_start is None else t_start
    t_attempt = time.perf_counter()
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    feet = tuple(s for s, seg in sensor_segments.items() if seg.startswith("foot"))
    spec = make_spec(sensor_segments, chain, len(pre.t_s), cfg, has_gnss, antenna_segment,
                     height_pairs=stance_height_pairs(pre, feet), arrival_prior=arrival is not None,
                     departure_prior=departure is not None,
                     arrival_heights=(seam_heights or {}).get("arrival", ()) if arrival is not None else (),
                     departure_heights=(seam_heights or {}).get("departure", ()) if departure is not None else ())
    # graduated robust GNSS (``robust.gnss_graduated``): least squares first, the loss from its solution
    gnss_loss_final = spec.gnss_loss
    gnss_graduated = cfg.robust.gnss_graduated and spec.gnss_loss != "none" and spec.terms.gnss_position and has_gnss
    from gnssmocap.estimator.export import ExportedSolver

    if gnss_graduated and isinstance(codegen, ExportedSolver):
        # an exported solver carries the stages of its configuration's problem only (the robust
        # GNSS stage, not the least-squares one): one pass with the robust loss, as without graduation
        gnss_graduated = False
        pre.log.append("GNSS: robust.gnss_graduated skipped: the exported solver has the robust GNSS stage only")
    if gnss_graduated:
        spec = replace(spec, gnss_loss="none")
    if resume is not None:  # the previous solve's final problem: no least-squares pass first
        spec = replace(spec, contacts_loss=resume["contacts_loss"], gnss_loss=resume["gnss_loss"],
                       stance_height_hessian=resume["stance_height_hessian"])
        gnss_graduated = False
    sh_exact_ok = not isinstance(codegen, ExportedSolver)  # an exported solver has its problem's stages only
    problem, cg_report = prepare_problem(spec, codegen)
    l_S = antenna_lever_arm(session, pre, spec, cfg)
    problem.set_lever_arm(l_S)
    priors, p_root0 = initial_priors(pre, spec, cfg, l_S)
    measured = session.subject.segment_lengths_m or None

    def parameters(problem, gnss_rejected=None):
        """The parameter vector of ``problem`` for this session (every pass's problem)."""
        return problem.parameters(pre, cfg, dims, init_prior=priors, gnss_rejected=gnss_rejected,
                                  measured_lengths=measured, arrival=arrival, departure=departure)

    rej_before = (np.zeros(0, dtype=np.int64) if resume is None
                  else np.asarray(resume["gnss_rejected"], dtype=np.int64))
    p = parameters(problem, gnss_rejected=set(rej_before.tolist()) if len(rej_before) else None)
    use_gnss = spec.terms.gnss_position and has_gnss
    x0 = initial_guess(pre, spec, problem.layout, dims, p_root0, l_S, use_gnss,
                       inertial=cfg.solver_options.initial_guess == "inertial", sigmas=cfg.sigmas.for_step(pre.T_s))
    if spec.calibrated:
        from gnssmocap.estimator import calibration

        x0 = calibration.initial_extras(problem, x0, dims, cfg, measured)
    if warm_start is not None:
        x0 = warm_start(problem.layout, x0)
    if abandoned is None:
        build_s = time.perf_counter() - t_start
        passes = []
    else:  # the abandoned attempt's build, and this one's (its problems mostly from the cache)
        build_s = abandoned.build_s + time.perf_counter() - t_attempt
        passes = list(abandoned.passes)

    def new_solver(problem, options=None):
        """IPOPT on ``problem`` with a progress / stop callback counting on from earlier passes."""
        cb = _Progress(problem.nlp.n_x, problem.nlp.n_g, problem.nlp.n_p, "smoother", problem.nlp.lbg, problem.nlp.ubg,
                       show=progress)
        cb.new_pass(sum(st.iterations for st in passes))
        return make_solver(problem.nlp, options or cfg.solver_options, "smoother", callback=cb), cb

    solver, cb = new_solver(problem)

    # body calibration: the mount corrections kept near the N-pose (``calibration.variable_bounds``)
    bounds = (calibration.variable_bounds(problem, cfg) if spec.calibrated and cfg.solver_options.backend == "ipopt"
              else None)

    def solve(x_start, lam=None, with_solver=None):
        cb.new_pass(sum(st.iterations for st in passes))
        kw = {} if lam is None else {"lam_g0": lam[0], "lam_x0": lam[1]}
        if bounds is not None:
            kw.update(lbx=bounds[0], ubx=bounds[1])
        out = run(with_solver or solver, problem.nlp, x_start, p, **kw)
        passes.append(out[3])
        if interrupt.requested() is not None:
            x_last = cb.x if cb.x is not None else out[0]
            partial = _partial_estimate(problem, x_last, p, spec, pre, cfg, dims, set_name, sensor_segments, passes,
                                        build_s, t_start)
            raise interrupt.Interrupted(interrupt.requested(), partial)
        return out

    robust_may_follow = (cfg.robust.contacts == "on" and cfg.robust.loss != "none" and spec.contacts_loss == "none"
                         and "contacts" in problem.params.names() and resume is None)
    so = cfg.solver_options
    # the stance-height pairs' exact Hessian after a clipped first pass (``stance_height_hessian``):
    # the clipped curvature keeps the first iterations free of inertia corrections and leads to
    # the minimum, the exact one then converges to it without the clipped form's linear tail
    sh_exact = (so.stance_height_hessian == "exact-final" and so.backend == "ipopt" and bool(spec.height_pairs)
                and spec.terms.stance_height != "off" and spec.stance_height_hessian != "exact" and sh_exact_ok
                and resume is None)
    loose_tol = max(so.first_pass_tol if robust_may_follow else 0.0, so.stance_height_switch_tol if sh_exact else 0.0)
    if so.backend == "ipopt" and loose_tol > so.tol:
        # the first pass only has to show the zero-velocity outliers / reach the exact Hessian's
        # region: solved loosely (IPOPT's absolute dual tolerance off), finished by the later
        # pass or at ``tol`` below
        loose = replace(so, tol=loose_tol, acceptable_tol=max(so.acceptable_tol, loose_tol),
                        constr_viol_tol=max(so.constr_viol_tol, 1e-6), ipopt={"dual_inf_tol": 1e20, **so.ipopt})
        x, lam_g, lam_x, _ = solve(x0, with_solver=make_solver(problem.nlp, loose, "smoother", callback=cb))
        loose_first = True
    elif (resume is not None and resume.get("lam") is not None and so.backend == "ipopt" and bounds is None
          and len(resume["lam"][0]) == problem.nlp.n_g and len(resume["lam"][1]) == problem.nlp.n_x):
        # IPOPT from the previous solve's primal and dual point (``smoother_windows.warm_duals``)
        lam0 = resume["lam"]
        warm = replace(so, ipopt=warm_start_ipopt(cfg.smoother_windows.warm_mu_init) | dict(so.ipopt))
        x, lam_g, lam_x, _ = solve(x0, lam0, with_solver=make_solver(problem.nlp, warm, "smoother", callback=cb))
        loose_first = False
    else:
        x, lam_g, lam_x, _ = solve(x0)
        loose_first = False
    # robust zero-velocity updates, graduated: from the least-squares solution, and only when it
    # leaves a stance it cannot honour (a foot flagged at rest while it moves). Further passes
    # only follow a converged one: judging residuals at an unfinished iterate says nothing, and a
    # limit the user set (max_iter, the time limit) is kept
    rebuild = False
    if robust_may_follow and passes[-1].converged:
        bad = contact_outliers(problem, x, p, cfg)
        if len(bad):
            worst = max(bad, key=lambda b: b[2])
            pre.log.append(
                f"contacts: {len(bad)} zero-velocity instant(s) beyond the chi-square gate at the least-squares solution "
                f"(worst {worst[0]} at {pre.t_s[worst[1]]:.1f} s, chi2 {worst[2]:.0f}): solved again with the "
                f"{cfg.robust.loss} loss on the zero-velocity updates")
            spec = replace(spec, contacts_loss=cfg.robust.loss)
            rebuild = True
    if gnss_graduated and passes[-1].converged:
        pre.log.append(f"GNSS: the {gnss_loss_final} loss from the least-squares solution (robust.gnss_graduated)")
        spec = replace(spec, gnss_loss=gnss_loss_final)
        rebuild = True
    sh_exact_now = sh_exact and passes[-1].converged
    if sh_exact_now:
        spec = replace(spec, stance_height_hessian="exact")
        rebuild = True
    def solve_rebuilt(spec_new, x_start, lam, options=None):
        """A pass on the problem of ``spec_new`` (assembled, or taken from the cache), warm started."""
        nonlocal problem, p, solver, cb
        problem, rep = prepare_problem(spec_new, codegen)
        cg_report.update(rep)
        problem.set_lever_arm(l_S)
        p = parameters(problem)
        cb.finish()
        solver, cb = new_solver(problem, options)
        return solve(x_start, lam)

    if (resume is not None and spec.stance_height_hessian == "exact" and not passes[-1].converged
            and not passes[-1].status.startswith("Maximum") and passes[-1].status != "Interrupted"):
        # a resumed window on the exact stance-height Hessian that cannot finish: solved again
        # from the same start with the clipped one (``run_smoother``), as a full solve is
        cb.finish()
        raise _ExactPassFailed(passes[-1].status, passes, build_s)
    if rebuild:
        budget = _exact_pass_budget(EXACT_PASS_MIN_ITER, passes[-1].iterations) if sh_exact_now else None
        exact_opts = replace(so, max_iter=budget) if budget is not None and budget < so.max_iter else None
        x, lam_g, lam_x, _ = solve_rebuilt(spec, x, (lam_g, lam_x), exact_opts)
        loose_first = False
        last = passes[-1]
        user_limit = (last.status.startswith("Maximum") and exact_opts is None) or "Time" in last.status
        if sh_exact_now and not last.converged and not user_limit:
            # the exact (indefinite) curvature can fail where the clipped one does not: a stiff
            # joint penalty ends it in Error_In_Step_Computation at IPOPT's rounding floor, a
            # stiff zero-velocity sigma on a model that does not fit sends it off along the
            # negative curvature (budget exceeded). Retried from this pass's start, the clipped
            # curvature failed too on the first: the estimate is solved again from the initial
            # guess, clipped (``run_smoother``). An iteration or time limit the user set is kept.
            cb.finish()
            raise _ExactPassFailed(last.status if exact_opts is None or not last.status.startswith("Maximum")
                                   else f"{last.status} (budget {budget})", passes, build_s)
    if loose_first and passes[-1].converged:  # no robust pass: the least-squares one finished at tol
        x, lam_g, lam_x, _ = solve(x, (lam_g, lam_x))
    # outliers: epochs beyond the chi-square gate at the (robust) solution, judged against
    # their neighbours (no cascade), are removed and the problem solved once more, warm-started
    rej_k, rej_chi, readmitted = (gnss_outliers(problem, x, p, cfg, pre.t_s) if passes[-1].converged
                                  else (np.zeros(0, dtype=np.int64), np.zeros(0), []))
    if len(rej_before):  # a resumed solve: the epochs rejected before stay rejected, new ones join them
        new_k, new_chi = rej_k, rej_chi
        rej_k = np.union1d(rej_before, new_k).astype(np.int64)
        rej_chi = np.full(len(rej_k), np.nan)  # the earlier epochs' chi-square is the earlier solve's
        rej_chi[np.searchsorted(rej_k, new_k)] = new_chi
        n_new = len(new_k)
    else:
        n_new = len(rej_k)
    for a, b, m in readmitted:
        pre.log.append(f"GNSS: {m} consecutive epochs [{a:.1f}, {b:.1f}] s beyond the gate, longer than "
                       f"robust.max_reject_s = {cfg.robust.max_reject_s:g} s: readmitted (the trajectory is pulled back "
                       f"to them instead of cut loose)")
    if n_new:
        pre.log.append(f"GNSS: {n_new} epoch(s) beyond the chi-square gate (p = {cfg.robust.gate_prob}) at the "
                       f"{cfg.robust.loss}-loss solution and against their neighbours: rejected, solved again without them")
        p = parameters(problem, gnss_rejected=set(rej_k.tolist()))
        x, lam_g, lam_x, _ = solve(x, (lam_g, lam_x))
    cb.finish()
    stats = _combine_passes(passes, build_s, t_start)
    if abandoned is not None:
        stats.extra["stance_height_exact_failed"] = abandoned.status
    dyn = [st for st in problem.nlp.stages if st.term == "dynamics"]
    n_dyn = sum(st.n_inst * st.n_out for st in dyn)
    if n_dyn and "dynamics" in stats.cost_by_term:
        stats.extra["dynamics_ms"] = 2.0 * stats.cost_by_term["dynamics"] / n_dyn
    if cg_report:
        stats.extra["codegen"] = cg_report
    if len(rej_k):
        stats.extra["gnss_rejected"] = int(len(rej_k))
    n_applied = len(problem._gnss_k_applied) + len(rej_k)
    if n_applied and len(rej_k) > cfg.robust.max_reject_share * n_applied:
        stats.converged = False
        stats.status = f"{stats.status}; GNSS_Rejected_Share_{len(rej_k) / n_applied:.2f}"
        pre.log.append(f"GNSS: {len(rej_k)} of {n_applied} epochs rejected, more than robust.max_reject_share = "
                       f"{cfg.robust.max_reject_share:g}: the estimate is not converged")
    if keep is not None:
        keep.update(problem=problem, x=x, p=p, rejected_k=rej_k,
                    resume={"contacts_loss": spec.contacts_loss, "gnss_loss": spec.gnss_loss,
                            "stance_height_hessian": spec.stance_height_hessian, "gnss_rejected": rej_k,
                            "lam": (np.asarray(lam_g).ravel().copy(), np.asarray(lam_x).ravel().copy())})
    if spec.calibrated:  # body calibration: the estimated lengths and mounts replace the prior ones
        dims, pre.mounts, stats.extra["calibration"] = calibration.apply(problem, x, p, pre, dims, cfg, measured, lam_g)
    return make_estimate("smoother", problem.layout, x, spec, pre, cfg, dims, set_name, sensor_segments, stats,
                         gnss_rejected_k=rej_k, gnss_rejected_chi2=rej_chi, lever_arm_S=np.asarray(l_S, float))


def warm_start_ipopt(mu_init: float) -> dict:
    """IPOPT's options for a start from a previous solution's primal and dual point: its
    multipliers taken as given (``warm_start_init_point``), the points hardly pushed off the
    bounds, and the barrier parameter started at ``mu_init`` instead of 0.1, where a cold start
    from that point would wander off first."""
    return {"warm_start_init_point": "yes", "mu_init": float(mu_init), "warm_start_bound_push": 1e-9,
            "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9, "warm_start_slack_bound_frac": 1e-9,
            "warm_start_mult_bound_push": 1e-9}


def _combine_passes(passes, build_s: float, t_start: float) -> SolveStats:
    """One SolveStats for the smoother's passes: the last pass's status, cost and violation, the
    iterations and times summed (``extra["passes"]``: the iterations of each)."""
    last = passes[-1]
    stats = replace(last, extra=dict(last.extra))
    stats.iterations = sum(st.iterations for st in passes)
    stats.t_function_s = sum(st.t_function_s for st in passes)
    stats.t_linear_algebra_s = sum(st.t_linear_algebra_s for st in passes)
    stats.build_s = build_s
    stats.wall_s = time.perf_counter() - t_start
    for key in ("factorizations", "t_factor_s", "t_solve_s", "t_line_search_s", "cpu_s", "cpu_factor_s",
                "cpu_solve_s", "ldl_fallbacks"):  # the Gauss-Newton backend's
        if all(key in st.extra for st in passes):
            stats.extra[key] = sum(st.extra[key] for st in passes)
    if len(passes) > 1:
        stats.extra["passes"] = [st.iterations for st in passes]
        stats.extra["first_pass_iterations"] = passes[0].iterations
    return stats


def _partial_estimate(problem, x, p, spec, pre, cfg, dims, set_name, sensor_segments, passes, build_s, t_start) -> Estimate:
    """The Estimate at an interrupted solve's last iterate: not converged, with the true cost and
    constraint violation at that iterate."""
    stats = _combine_passes(passes, build_s, t_start)
    stats.status = "Interrupted"
    stats.converged = False
    stats.cost = float(problem.nlp.f_fun(x, p))
    g = np.asarray(problem.nlp.g_fun(x, p)).ravel()
    stats.max_violation = float(np.max(np.maximum(problem.nlp.lbg - g, g - problem.nlp.ubg), initial=0.0)) if len(g) else 0.0
    stats.cost_by_term = problem.nlp.cost_by_term(x, p)
    return make_estimate("smoother", problem.layout, x, spec, pre, cfg, dims, set_name, sensor_segments, stats,
                         lever_arm_S=np.asarray(problem._lever_S, float))


def contact_outliers(problem, x, p, cfg) -> list[tuple[str, int, float]]:
    """(foot, instant, chi2) of the applied zero-velocity updates whose whitened residual is
    beyond the chi-square(3) gate at the solution x."""
    stage = next((s for s in problem.nlp.stages if s.name == "contacts"), None)
    if stage is None or not problem.spec.feet:
        return []
    n = problem.spec.n_inst
    # theta = [..., sig, flag] or [..., sig, flag, scale] (robust): the flag is last or next to last
    flags = p[stage.par_idx[:, -2 if problem.spec.contacts_loss != "none" else -1]]
    inst = np.flatnonzero(flags > 0.5)
    if not len(inst):
        return []
    r = problem.nlp.linearize(x, p, {"contacts": inst})[0][2]
    chi = np.sum(r * r, axis=1)
    bad = chi > contacts_gate(cfg, len(inst))
    return [(problem.spec.feet[i // n], int(i % n), float(c)) for i, c in zip(inst[bad], chi[bad])]


def contacts_gate(cfg, n_updates: int) -> float:
    """The chi-square(3) gate on the whitened zero-velocity residuals of ``n_updates`` applied
    updates (``robust.contacts_gate``): ``family``: the probability ``gate_prob`` holds for all of
    them at once (Sidak), each at ``gate_prob ** (1 / n_updates)``; ``instant``: each at
    ``gate_prob`` (``gnss_gate``). inf: gating off."""
    if cfg.robust.gate_prob <= 0:
        return float("inf")
    if cfg.robust.contacts_gate == "instant" or n_updates <= 1:
        return chi2_quantile_3(cfg.robust.gate_prob)
    import math

    return chi2_quantile_3(-math.expm1(math.log(cfg.robust.gate_prob) / n_updates), tail=True)


def gnss_gate(cfg) -> float:
    """The chi-square(3) gate on the whitened GNSS position residual (inf: gating off)."""
    if cfg.robust.gate_prob <= 0:
        return float("inf")
    return chi2_quantile_3(cfg.robust.gate_prob)


def chi2_quantile_3(prob: float, tail: bool = False) -> float:
    """Quantile of the chi-square distribution with 3 degrees of freedom, by bisection on its
    closed-form survival function ``erfc(sqrt(x/2)) + sqrt(2x/pi) exp(-x/2)`` (relative error
    < 1e-13 against scipy.stats.chi2.ppf, which costs ~1 s to import). ``tail=True``: ``prob``
    is the survival probability 1 - p itself (kept exact where p is within 1e-10 of 1)."""
    import math

    tail = float(prob) if tail else 1.0 - float(prob)

    def sf(x: float) -> float:
        return math.erfc(math.sqrt(x / 2)) + math.sqrt(2 * x / math.pi) * math.exp(-x / 2)

    lo, hi = 0.0, 8.0
    while sf(hi) > tail:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if sf(mid) > tail:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


def gnss_residuals(problem, x, p, local) -> np.ndarray:
    """(m, 3) whitened GNSS position residuals at the given window instants ((0, 3) without
    the term)."""
    if not len(local) or not any(s.name == "gnss_position" for s in problem.nlp.stages):
        return np.zeros((0, 3))
    out = problem.nlp.linearize(x, p, {"gnss_position": np.asarray(local, dtype=np.int64)})
    return out[0][2] if out else np.zeros((0, 3))


def gnss_chi2(problem, x, p, local: np.ndarray) -> np.ndarray:
    """|r|^2 of the whitened GNSS position residual at the given window instants."""
    r = gnss_residuals(problem, x, p, local)
    return np.sum(r * r, axis=1)


def gnss_outliers(problem, x, p, cfg, t_s=None) -> tuple[np.ndarray, np.ndarray, list]:
    """GNSS outliers at the solution x: (instants, chi2, readmitted runs).

    An applied epoch is an outlier when its whitened position residual r_j is beyond the gate
    both as it is and after subtracting the componentwise median of r over the other epochs
    within ``robust.detrend_s`` of it: a fix that departs from what its neighbours and the IMU
    agree on. A trajectory that has left all the fixes alike is not judged against itself.
    Runs of consecutive outliers spanning more than ``robust.max_reject_s`` are readmitted and
    returned as (t_first, t_last, count). ``t_s``: the instants' times (s)."""
    empty = (np.zeros(0, dtype=np.int64), np.zeros(0), [])
    gnss = np.asarray(problem._gnss_k_applied)
    if not len(gnss) or cfg.robust.gate_prob <= 0:
        return empty
    r = gnss_residuals(problem, x, p, gnss)
    if not len(r):
        return empty
    chi = np.sum(r * r, axis=1)
    gate = gnss_gate(cfg)
    t = np.asarray(t_s, float)[gnss] if t_s is not None else gnss.astype(float)
    bad = chi > gate
    for j in np.flatnonzero(bad):
        near = np.flatnonzero(np.abs(t - t[j]) <= cfg.robust.detrend_s)
        near = near[near != j]
        if len(near):
            d = r[j] - np.median(r[near], axis=0)
            bad[j] = float(d @ d) > gate
    readmitted = []
    idx = np.flatnonzero(bad)
    if len(idx):
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            if t[run[-1]] - t[run[0]] > cfg.robust.max_reject_s:
                bad[run] = False
                readmitted.append((float(t[run[0]]), float(t[run[-1]]), int(len(run))))
    return gnss[bad].astype(np.int64), chi[bad], readmitted


def make_estimate(solver, layout, x, spec, pre, cfg, dims, set_name, sensor_segments, stats, **extra) -> Estimate:
    """The Estimate of a solution ``x`` of ``layout`` (smoother and filter alike)."""
    sensors, segments, gaps = build_outputs(layout, x, pre.mounts, sensor_segments, dims, spec)
    gnss_k = None if pre.gnss is None else np.asarray(pre.gnss.k).copy()
    rej = extra.get("gnss_rejected_k")
    if gnss_k is not None and rej is not None and len(rej):
        gnss_k = gnss_k[~np.isin(gnss_k, rej)]
    return Estimate(
        solver=solver,
        t_s=pre.t_s.copy(),
        sensors=sensors,
        segments=segments,
        sensor_segments=dict(sensor_segments),
        config=cfg,
        stats=stats,
        reference=pre.reference,
        dims=dims,
        sensor_set=set_name,
        joint_gap_m=gaps,
        stance={k: v.copy() for k, v in pre.stance.items()},
        gnss_k=gnss_k,
        gnss_rejected_k=extra.pop("gnss_rejected_k", None),
        gnss_rejected_chi2=extra.pop("gnss_rejected_chi2", None),
        imu_gaps={k: np.asarray(v).copy() for k, v in pre.imu_gaps.items()},
        log=list(pre.log),
        antenna_sensor=spec.antenna_sensor,
        **extra,
    )
