"""Estimator configuration: frozen, validated dataclasses, loadable from TOML, overridable
with ``--set section.key=value``, and written whole into every result file.

Every term of eq. 2.21 has a switch; the joint constraints c_bio have a mode
(``constraint`` — hard equality, the default — ``penalty`` with a sigma, or ``off``).
Sigmas live in :class:`gnssmocap.models.sigmas.Sigmas` (documented there).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gnssmocap.errors import InputError
from gnssmocap.estimator.consistency import ConsistencyConfig
from gnssmocap.estimator.stance import StanceConfig
from gnssmocap.models.sigmas import Sigmas

JOINT_MODES = ("constraint", "penalty", "off")
HIP_RANGE_MODES = ("prior", "bounds", "off")
ON_OFF = ("penalty", "off")


@dataclass(frozen=True)
class Terms:
    """Which terms of eq. 2.21 enter the problem, and how.

    gnss_position / gnss_velocity: the GNSS fixes (section 3.4) on the antenna's sensor.
    lever_arm: model the antenna at its lever arm (False: the thesis' antenna-at-the-pelvis).
    contacts: zero velocity of a foot in stance (section 2.2.3).
    joints: c_bio (eq. 2.6) as ``constraint`` (hard), ``penalty`` (sigma ``sigmas.joint_m``) or ``off``.
    hinge: knee hinge (eq. 2.7).
    hip_range: physiological hip ab/adduction and rotation: ``prior`` (soft Gaussian),
        ``bounds`` (inequality constraints) or ``off``.
    mag_heading: magnetometer heading at every instant (off, as in the thesis).
    init_position / init_orientation / acc_bias_prior / gyro_bias_walk: the priors of eq. 2.21.
    stance_tilt: tilt from gravity in stance (``penalty``, sigma ``sigmas.stance_tilt_deg``, or
        ``off``): on every interval between two stance instants of a foot the averaged
        specific-force direction equals gravity in the sensor frame.
    stance_height: stance-height prior under a robust loss, ``geman`` (Geman-McClure, default),
        ``cauchy``, ``huber`` or ``off``: a foot's height at foot-flat equals its height at its
        previous foot-flat (sigma ``sigmas.stance_height_m``, scale ``robust.scale``).
    contact_point: where the zero velocity of a foot in stance holds: ``rolling`` (default:
        the contact point of a foot rolling heel -> flat -> toe, ``residuals.contact_point_S``)
        or ``sensor`` (the sensor point, the thesis).
    forefoot_pivot: where the rolling law's foot pivots while its heel is up (push-off):
        ``ball`` (default: the metatarsal heads, ``body.BALL_FRACTION`` of the foot length from
        the heel, the anatomical forefoot rocker) or ``toe`` (the foot's distal end, the model
        before it). On x-io's walks with the stance-height prior off the toe's longer lever
        drifts up 0.16 / 0.46 m, the ball 0.08 / 0.17 m (docs/foot-terms.md).
    stance_samples: zero velocity at every stance *sample* between two instants, through the
        velocity increments (``residuals.stance_samples_residual``): ``penalty`` (sigma
        ``sigmas.stance_samples_sigma``), ``constraint`` (hard, where the interval has stance
        samples) or ``off`` (default). The per-sample flags keep runs down to
        ``stance.sample_min_stance_s``, so a stance that passes the detector for fewer samples
        than the instants' ``stance.min_stance_s`` still counts.
    stance_samples_where: the intervals it holds on: ``all`` with a stance sample inside, or
        ``uncovered``: only those whose two ends are not both stance instants (where the
        instants' zero velocity says nothing of the samples in between).
    """

    gnss_position: bool = True
    gnss_velocity: bool = True
    lever_arm: bool = True
    contacts: bool = True
    joints: str = "constraint"
    hinge: str = "penalty"
    hip_range: str = "prior"
    mag_heading: str = "off"
    init_position: bool = True
    init_orientation: bool = True
    acc_bias_prior: bool = True
    gyro_bias_walk: bool = True
    stance_tilt: str = "penalty"
    stance_height: str = "geman"
    contact_point: str = "rolling"
    forefoot_pivot: str = "ball"
    stance_samples: str = "off"
    stance_samples_where: str = "all"

    def __post_init__(self) -> None:
        _choice("terms.stance_samples", self.stance_samples, JOINT_MODES)
        _choice("terms.stance_samples_where", self.stance_samples_where, ("all", "uncovered"))
        _choice("terms.stance_tilt", self.stance_tilt, ON_OFF)
        _choice("terms.stance_height", self.stance_height, ("geman", "cauchy", "huber", "off"))
        _choice("terms.contact_point", self.contact_point, ("sensor", "rolling"))
        _choice("terms.forefoot_pivot", self.forefoot_pivot, ("ball", "toe"))
        _choice("terms.joints", self.joints, JOINT_MODES)
        _choice("terms.hinge", self.hinge, ON_OFF)
        _choice("terms.hip_range", self.hip_range, HIP_RANGE_MODES)
        _choice("terms.mag_heading", self.mag_heading, ON_OFF)


@dataclass(frozen=True)
class Calibrate:
    """Body calibration: quantities of the subject estimated from the data (smoother only;
    ``gnssmocap.estimator.calibration``, docs/calibration.md).

    lengths: ``on``: thigh, shank and the hip-joint separation are constant unknowns with a
        prior from the stature and the anthropometric spread (``body.RATIO_SD``), or a tight one
        (``sigmas.measured_length_m``) for lengths the session's subject measured. ``off``
        (default): the lengths are constants (measured, else Winter's ratios).
    mounts: ``on``: each sensor-to-segment rotation is a constant unknown, the mount from the
        session or the N-pose calibration as its prior (``sigmas.mount_calibration_deg``).
        ``off`` (default): the mounts are constants (eq. 2.5 with e = 0).
    The filter does not estimate them in its windows: it uses the prior's values, or with
    ``filter_calibrate_s > 0`` those of a calibrating smoother over the first seconds (with
    both switches off, that smoother calibrates both; docs/filter.md). The windowed smoother
    (``smoother_windows``) calibrates over its first window's instants and uses those values
    as constants in every window (``estimator.windowed_calibration``; docs/calibration.md).
    """

    lengths: str = "off"
    mounts: str = "off"

    def __post_init__(self) -> None:
        for name in ("lengths", "mounts"):
            v = str(getattr(self, name)).lower()  # TOML true/false arrive as "True"/"False"
            object.__setattr__(self, name, {"true": "on", "yes": "on", "false": "off", "no": "off"}.get(v, v))
            _choice(f"calibrate.{name}", getattr(self, name), ("on", "off"))

    @property
    def any(self) -> bool:
        return self.lengths == "on" or self.mounts == "on"


LOSSES = ("huber", "cauchy", "none")


@dataclass(frozen=True)
class Robust:
    """Robust GNSS: multipath and urban canyons give fixes tens of metres off.

    loss: on the whitened GNSS residual r (position and velocity), cost ``1/2 rho(|r|^2)``:
        ``huber`` (smooth "pseudo-Huber": rho(s) = 2 c^2 (sqrt(1 + s/c^2) - 1), quadratic
        near 0, linear in |r| beyond ~c), ``cauchy`` (rho(s) = c^2 log(1 + s/c^2), redescending),
        or ``none`` (plain least squares, the thesis). Smoother and filter alike.
    scale: c, in sigmas of the whitened residual (3: a Gaussian epoch is almost never touched).
    gate_prob: chi-square(3) gate of this probability. Filter: a new fix whose innovation at
        the prediction (whitened, against I + W P W with the pelvis position covariance P) is
        beyond it is rejected before the window is solved. Smoother: epochs beyond it at the
        robust solution are rejected and the problem solved again. 0 switches gating off.
    contacts: the same loss on the zero-velocity residuals, so that a stance flagged while the
        foot moves (a detector error, e.g. pedalling, or a wrong given contact) pulls with
        bounded force instead of 100 sigmas. ``on`` (default): in the filter's windows (their
        warm start always nearly satisfies the updates) and in the smoother as a second pass,
        started from the least-squares solution, whenever that solution leaves a zero-velocity
        residual beyond the chi-square gate (``gate_prob``, 3 dof, per update or for all its
        updates at once: ``contacts_gate``); ``always``: in the smoother
        from the first iteration (from an initial guess far from the updates the loss can let
        them all go: the x-io foot walk diverged to 627 m); ``filter``: the filter only; ``off``.
    max_reject_s: the filter's gate opens after this long without an accepted fix (s), and
        stays open until a fix passes it again: a filter that has drifted is pulled back by the
        fixes instead of rejecting all of them. The smoother readmits a run of consecutive
        rejected epochs longer than this and solves with them (a trajectory that has left the
        fixes is pulled back instead of cut loose).
    detrend_s: the smoother judges an epoch against its neighbours: it is rejected only when its
        whitened residual is beyond the gate both at the solution and after subtracting the
        median residual of the epochs within this many seconds of it (s). A stretch of fixes
        that all disagree with the trajectory the same way (the trajectory is wrong, or the
        receiver's slowly varying error) is not an outlier; a fix that jumps away from its
        neighbours is.
    max_reject_share: a solve that ends with more than this share of the GNSS epochs rejected is
        not converged (status says why).
    contacts_gate: how the smoother's least-squares solution is judged for the robust
        zero-velocity pass. ``instant`` (default): each update at ``gate_prob`` (16.3), which a
        120 s window of the hour's running passed with 13 of ~600 updates at chi-square <= 17 and
        then spent 41-200 iterations on a robust pass (docs/solver.md, "The running windows");
        ``family``: the gate holds for the whole recording's (or window's) N applied updates at
        once (Sidak: each at probability ``gate_prob ** (1/N)``, chi-square(3) ~30 for N = 700),
        so the pass follows a residual that the model cannot explain, not the largest of N
        ordinary ones. Not the default: on the hour's walk its running windows still took
        160-184 iterations, on a cut of them the running vertical was worse (2.5 -> 5.2 m
        RMSE), and the real recordings are not measured with it (docs/solver.md).
    """

    loss: str = "huber"
    scale: float = 3.0
    gate_prob: float = 0.999
    max_reject_s: float = 5.0
    contacts: str = "on"
    detrend_s: float = 10.0
    max_reject_share: float = 0.2
    contacts_gate: str = "instant"
    #: the smoother's GNSS loss graduated like the zero-velocity one: a least-squares pass first,
    #: the loss from its solution (docs/solver.md: the biking sessions' long Newton steps along
    #: the track's weakly held global modes; seeds 0-9: biking 492 -> 213 iterations in all, the
    #: worst 166 -> 46, walking unchanged, the same optima). Off by default until a stiff joint
    #: penalty works with it and the walks are re-measured with the inertial initial guess
    #: (docs/solver.md); an exported solver (robust GNSS stage only) skips it
    gnss_graduated: bool = False

    def __post_init__(self) -> None:
        _choice("robust.loss", self.loss, LOSSES)
        _choice("robust.contacts", self.contacts, ("on", "always", "filter", "off"))
        _choice("robust.contacts_gate", self.contacts_gate, ("family", "instant"))
        if not (self.detrend_s > 0):
            raise InputError(f"robust.detrend_s must be > 0 s, got {self.detrend_s}")
        if not (0.0 < self.max_reject_share <= 1.0):
            raise InputError(f"robust.max_reject_share must be in (0, 1], got {self.max_reject_share}")
        if not (self.scale > 0) or self.scale != self.scale or self.scale == float("inf"):
            raise InputError(f"robust.scale must be a positive number of sigmas, got {self.scale}")
        if not (self.max_reject_s >= 0):
            raise InputError(f"robust.max_reject_s must be >= 0 s, got {self.max_reject_s}")
        if not (0.0 <= self.gate_prob < 1.0):
            raise InputError(f"robust.gate_prob must be in [0, 1), got {self.gate_prob}")


#: linear solvers IPOPT may be asked for; ma97 is refused: with this casadi build it needs
#: libhsl and then crashes the process (segmentation fault), which loses the run
LINEAR_SOLVERS = ("mumps", "spral", "ma27", "ma57", "ma77", "ma86", "pardiso")
BACKENDS = ("ipopt", "gauss-newton")
GN_STEPS = ("sqp", "structured", "gauss-newton")
GNSS_ERROR_MODELS = ("white", "markov")


@dataclass(frozen=True)
class GnssError:
    """The receiver's position-error model (docs/gnss-error.md).

    error_model: ``white`` — every fix independent, whitened by the receiver's reported
        sigma (the thesis); ``markov`` — a first-order Gauss-Markov error state e (3, m, L) at
        every instant, ``e_{k+1} = exp(-T/tau) e_k + w`` with the correlation times and
        stationary sigmas ``sigmas.gnss_err_*`` (horizontal and vertical apart), a prior
        ``e_0 ~ N(0, sigma_e^2)``, and the fix residual ``fix - (p_antenna + e)`` whitened by
        the white part of the reported sigma, ``sqrt(max(reported^2 - sigma_e^2, floor^2))``
        (the reported accuracy is the total error; the floors are ``sigmas.gnss_*_floor_m``).
    estimate_params: fit tau and sigma_e (horizontal, vertical) to the session before the
        estimate (``gnssmocap.estimator.gnss_error.fit_error_model``: the autocorrelation of
        the fixes against a first track without GNSS, or with white GNSS when there are no
        contacts) and use them instead of the configured ones; ``markov`` only.
    velocity_tau_s: correlation time (s) of the receiver's velocity error, first-order
        Gauss-Markov; 0 (default): the velocities are white, as the thesis takes them. With
        tau > 0 each velocity's reported sigma is multiplied by ``sqrt((1 + rho) / (1 - rho))``,
        rho = exp(-epoch spacing / tau) (``problem.gnss_velocity_sigma_factor``): the long-run
        variance of the correlated sequence, so that M correlated velocities carry the
        information M (1 - rho) / (1 + rho) independent ones would, not M. Doppler velocities are
        smoothed by the receiver's own filter over about a second (the simulator's default
        ``GnssModel.tau_vel_s`` = 1 s: at 4 Hz the factor is 2.84). Both error models; the
        smoother and the filter. docs/gnss-error.md ("The velocities' correlation") measures it.
    """

    error_model: str = "white"
    estimate_params: bool = False
    velocity_tau_s: float = 0.0

    def __post_init__(self) -> None:
        _choice("gnss.error_model", self.error_model, GNSS_ERROR_MODELS)
        v = self.velocity_tau_s
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"gnss.velocity_tau_s must be a finite number >= 0 (s), got {v!r}", field="gnss.velocity_tau_s")


@dataclass(frozen=True)
class SolverOptions:
    """Solver settings. ``ipopt`` passes raw IPOPT options through (e.g. ``{"mu_strategy": "adaptive"}``).

    backend: ``ipopt`` (the default and the reference) or ``gauss-newton`` (the
        structure-exploiting Gauss-Newton/SQP solver of ``gnssmocap.estimator.gauss_newton``:
        same stages, same hard constraints; benchmarks/smoother.py compares them).
    hessian: ``exact`` (default: the full Hessian of the Lagrangian) or ``gauss-newton``
        (J^T J for the cost stages, the constraints' curvature exact). Measured
        (docs/solver.md): with ``neg_curv_test_tol`` the Gauss-Newton Hessian reaches the 80 s
        walk's optimum in 10 iterations instead of 13, but on the 80 s biking session (no
        contacts) it had not converged after 35 iterations (exact: 16), without
        ``neg_curv_test_tol`` not after 300, and the filter's windows did not all converge with
        it: so it is not the default.
    neg_curv_test_tol: IPOPT's ``neg_curv_test_tol``, set only with the Gauss-Newton Hessian
        (0: IPOPT's own test; with the exact Hessian it cost iterations, 18 against 13 on the
        walk). IPOPT then accepts the factorization's inertia from the curvature of the step
        instead of retrying with a larger regularisation.
    mumps_mem_percent: MUMPS' workspace over its estimate (IPOPT's default 1000 %
        allocates 5x what MUMPS uses and faults it in at every factorization; docs/solver.md).
    gn_step: the Gauss-Newton backend's step: ``sqp`` (default: exact SQP, the constraints'
        curvature in the Hessian, the KKT matrix factorised by an inertia-revealing LDL^T and
        regularised like IPOPT's), ``structured`` (the same SQP step, its KKT system solved as
        a block-tridiagonal Cholesky over the instants with the constants and the far couplings
        in a bordered block, whose failure is the inertia test; ``structured_kkt``; a problem
        without that structure falls back to ``sqp``) or ``gauss-newton`` (the constraints
        linearised, a banded LU; linear convergence where the multipliers are large,
        docs/solver.md).
    codegen: evaluate the stage functions from generated C (compiled once per stage and
        cached, ``gnssmocap.estimator.codegen``); without a C compiler the run falls back to
        in-process functions with a one-line note. ``$GNSSMOCAP_CODEGEN=off`` switches it off
        for a process (the test suite).
    """

    max_iter: int = 300
    #: IPOPT's (scaled) optimality tolerance; 1e-8 instead moves the walking estimate by < 10 um
    #: for one more iteration
    tol: float = 1e-6
    acceptable_tol: float = 1e-5
    #: largest accepted constraint violation (joint gaps in m, quaternion norms): hard means hard
    constr_viol_tol: float = 1e-8
    max_time_s: float = 0.0  # 0: no limit
    hessian: str = "exact"
    neg_curv_test_tol: float = 1e-10
    mumps_mem_percent: int = 100
    linear_solver: str = "mumps"
    backend: str = "ipopt"
    gn_step: str = "sqp"
    codegen: bool = True
    print_level: int = 0
    #: the smoother's first (least-squares) pass, when the robust zero-velocity pass may follow
    #: it, is solved to this scaled tolerance only (IPOPT; constraints to 1e-6): it serves to
    #: find the zero-velocity outliers, and the robust pass or, when there are none, a pass at
    #: ``tol`` from it finishes the solve. 0: the first pass at ``tol`` (docs/solver.md)
    first_pass_tol: float = 0.0
    #: the smoother's initial guess: ``kinematic`` (strapdown orientations, the root on the
    #: GNSS / zero-velocity track, the chain by forward kinematics, finite-difference velocities)
    #: or ``inertial`` (those tracks then made consistent with each sensor's IMU increments,
    #: ``initial_guess.inertial_track``; docs/solver.md)
    initial_guess: str = "inertial"
    #: the smoother's curvature of the stance-height prior's redescending loss: ``exact-final``
    #: (default): the first pass with the clipped curvature (its negative curvature beyond the
    #: inflection set to zero: no inertia corrections) to ``stance_height_switch_tol``, then the
    #: loss's exact Hessian from there (Newton's quadratic convergence near the minimum the
    #: clipped start leads to, without the clipped form's linear tail: ten 80 s walks 370 -> 234
    #: iterations at the same optima, a 320 s walk 208 -> 68 at a minimum 5.7e-6 higher); an
    #: exact pass that fails or exceeds its budget restarts the estimate clipped from the
    #: initial guess (``estimate.run_smoother``: then the result is ``clipped``'s exactly). Or
    #: ``clipped`` in every pass (the former default; docs/solver.md)
    stance_height_hessian: str = "exact-final"
    #: ``exact-final``: the scaled tolerance of the clipped first pass before the exact passes
    stance_height_switch_tol: float = 1e-3
    ipopt: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.max_iter < 0:
            raise InputError(f"solver.max_iter must be >= 0, got {self.max_iter}")
        if not (self.tol > 0):
            raise InputError(f"solver.tol must be > 0, got {self.tol}")
        if self.max_time_s < 0:
            raise InputError(f"solver.max_time_s must be >= 0, got {self.max_time_s}")
        _choice("solver.hessian", self.hessian, ("exact", "gauss-newton"))
        _choice("solver_options.backend", self.backend, BACKENDS)
        _choice("solver_options.gn_step", self.gn_step, GN_STEPS)
        _choice("solver_options.linear_solver", self.linear_solver, LINEAR_SOLVERS)
        if not (self.neg_curv_test_tol >= 0):
            raise InputError(f"solver_options.neg_curv_test_tol must be >= 0, got {self.neg_curv_test_tol}")
        _choice("solver_options.initial_guess", self.initial_guess, ("kinematic", "inertial"))
        if not (self.first_pass_tol >= 0):
            raise InputError(f"solver_options.first_pass_tol must be >= 0 (0: off), got {self.first_pass_tol}")
        if self.mumps_mem_percent < 1:
            raise InputError(f"solver_options.mumps_mem_percent must be >= 1, got {self.mumps_mem_percent}")
        _choice("solver_options.stance_height_hessian", self.stance_height_hessian, ("clipped", "exact-final"))
        if not (self.stance_height_switch_tol > 0):
            raise InputError(f"solver_options.stance_height_switch_tol must be > 0, got {self.stance_height_switch_tol}")


@dataclass(frozen=True)
class SmootherWindows:
    """The windowed smoother (``gnssmocap.estimator.windowed``, docs/solver.md): a recording
    longer than ``above_s`` is solved in overlapping windows of ``length_s`` that overlap by
    ``overlap_s`` (s), each with a marginal prior at its seam from the previous window.
    ``sweeps``: forward, backward, forward ... (below). ``above_s = 0`` always solves the whole horizon at once (the full solve: peak memory grows
    ~6.7 MB per second of recording); ``above_s`` shorter than a recording forces the windows."""

    above_s: float = 600.0
    length_s: float = 120.0
    overlap_s: float = 40.0
    #: sweeps over the windows, alternating forward and backward: from the second on, every
    #: window is solved again with the marginal of the instants after it too, so that each sees
    #: the whole recording; later sweeps refine the seams' linearisation points (1: one forward
    #: sweep, a fixed-lag smoother whose instants see ``overlap_s`` of future data only)
    sweeps: int = 3
    #: a later sweep solves a window again only when its seam priors moved by more than this
    #: since its last solve (``windowed.prior_step``: the change of the priors' gradient at the
    #: window's solution, in the priors' information metric, i.e. standard deviations); the
    #: sweeps end early when no window needed a solve, ``sweeps`` being their maximum.
    #: 0: solve every window of every sweep (the behaviour before). Default from measurement:
    #: docs/solver.md, "Sweeps that stop where they converged"
    resolve_tol: float = 0.01
    #: a later sweep's solve of a window resumes from its previous solve: the same robust
    #: losses, stance-height Hessian and rejected GNSS epochs (one pass instead of the
    #: least-squares pass and the passes after it) from the previous solution ("on"), or
    #: starts the passes again from that solution ("off", the behaviour before)
    resume: str = "on"
    #: ... and IPOPT warm started from that solve's multipliers too (``warm_start_init_point``,
    #: the barrier parameter from ``warm_mu_init``); off: the primal point only. The default
    #: sensor set's problem has equality constraints only (no barrier): the same iterations in
    #: every solve of a 600 s walk either way (docs/solver.md, "The later sweeps' solves")
    warm_duals: bool = False
    warm_mu_init: float = 1e-6
    #: where a later sweep's solve of a window starts: "previous" (its previous solution) or
    #: "neighbour" (over the overlap with the window solved just before it in the sweep, that
    #: window's newer solution -- where the seam prior it just gave was linearised -- and the
    #: rest of its previous solution with its positions ramped linearly to meet it at the
    #: overlap's edge: ``windowed.meet_neighbour``; measured slower: docs/solver.md, "The later sweeps' solves")
    resume_start: str = "previous"
    #: a resumed solve of a sweep before the last one stops at this scaled IPOPT tolerance
    #: (constraints to 1e-6; the last sweep's solves at ``solver_options.tol``): after its
    #: first step such a solve is at its optimum's cost to ~1e-4 and spends the rest of its
    #: iterations on a dual infeasibility of 1e-2..1e-3, while the next sweep moves the window
    #: again anyway. 0: off, every solve at ``tol`` (measured: docs/solver.md, "The later sweeps' solves")
    middle_tol: float = 0.0
    #: where a window's carried seam heights (``seam_heights = "carried"``) start: "prior" (the
    #: prior's point, the neighbour's stance heights) or "shifted" (those shifted by the foot's
    #: height step between the window's start and the prior's point at the seam instant, so that
    #: a later sweep's start costs what its previous solution did instead of ~(step / mm)^2;
    #: the same optimum, measured not fewer iterations: docs/solver.md, "The later sweeps' solves")
    seam_height_start: str = "prior"
    #: the stance-height pairs across a seam: "carried" (each foot's last stance height before
    #: the seam a state of the seam prior, the pair a factor of the next window: the windows
    #: hold the full solve's height level) or "dropped" (the behaviour before: left out of the
    #: priors, each window's level from its own GNSS heights; docs/solver.md)
    seam_heights: str = "carried"

    def __post_init__(self) -> None:
        _choice("smoother_windows.resume", self.resume, ("on", "off"))
        _choice("smoother_windows.seam_heights", self.seam_heights, ("carried", "dropped"))
        _choice("smoother_windows.resume_start", self.resume_start, ("previous", "neighbour"))
        _choice("smoother_windows.seam_height_start", self.seam_height_start, ("prior", "shifted"))
        if not (self.middle_tol >= 0):
            raise InputError(f"smoother_windows.middle_tol must be >= 0 (0: off), got {self.middle_tol}")
        if not (self.warm_mu_init > 0):
            raise InputError(f"smoother_windows.warm_mu_init must be > 0, got {self.warm_mu_init}")
        if not (self.above_s >= 0):
            raise InputError(f"smoother_windows.above_s must be >= 0 (0: never windowed), got {self.above_s}")
        if not (self.length_s > 0):
            raise InputError(f"smoother_windows.length_s must be positive, got {self.length_s}")
        if self.sweeps < 1:
            raise InputError(f"smoother_windows.sweeps must be >= 1, got {self.sweeps}")
        if not (self.resolve_tol >= 0):
            raise InputError(f"smoother_windows.resolve_tol must be >= 0 (0: solve every window of every sweep), "
                             f"got {self.resolve_tol}")
        if not (0 < self.overlap_s < self.length_s):
            raise InputError(f"smoother_windows.overlap_s must be within (0, length_s = {self.length_s:g}), "
                             f"got {self.overlap_s}")


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything that defines an estimate (apart from the session).

    solver: ``smoother`` (whole recording) or ``filter`` (moving window of ``window`` steps).
    sensor_set: a preset of ``gnssmocap.models.body.SENSOR_SETS`` or ``auto`` (from the session).
    rate_hz: processing rate (10 Hz in the thesis). gnss_rule: ``next`` (section 3.5) or ``exact``.
    calibrate: body calibration switches (``[calibrate]``, :class:`Calibrate`), e.g.
        ``--set calibrate.lengths=on``.
    gnss: the receiver's error model (``[gnss]``, :class:`GnssError`): the thesis' independent
        fixes by default, ``--set gnss.error_model=markov`` for the Gauss-Markov error states
        (why white stays the default: docs/gnss-error.md).
    stance: the SHOE stance detector's settings (``[stance]`` in a config file,
        ``gnssmocap.estimator.stance.StanceConfig``), e.g. ``--set stance.gamma=5000`` for feet
        that never rest as still as the default expects.
    consistency: the limits of the self-check of every result (``[consistency]``,
        ``gnssmocap.estimator.consistency.ConsistencyConfig``).
    smoother_windows: when the smoother solves in overlapping windows (``[smoother_windows]``,
        :class:`SmootherWindows`): ``--set smoother_windows.above_s=0`` for the full solve.
    """

    solver: str = "smoother"
    window: int = 10
    sensor_set: str = "auto"
    rate_hz: float = 10.0
    gnss_rule: str = "next"
    use_given_contacts: bool = False
    filter_max_iter: int = 10
    filter_tol: float = 1e-6
    #: the filter's iterations per step: ``converge`` (iterate each window to ``filter_tol``,
    #: at most ``filter_max_iter``) or a positive integer n, the real-time iteration (Diehl et
    #: al.'s scheme for moving-horizon estimation): at most n Newton-type steps per window from
    #: the shifted warm start, the estimate the iterate; with the Gauss-Newton backend the
    #: regularisation is carried from the previous step (raised only when the factorization
    #: fails) and a short line-search step is not refactorised. A step stopped at n is counted
    #: as not converged to tolerance (``steps_at_cap``; docs/filter.md, "Real-time iteration")
    filter_iterations: str = "converge"
    filter_covariance: bool = True
    #: the filter's marginalisations carry the arrival prior's heading direction onto the
    #: current estimate's (``filter.transport_heading``): a prior linearised at an earlier
    #: estimate then adds no information on the heading, which only the fixes (and the
    #: initial-orientation prior) observe. False: the plain linearisation, whose spurious heading
    #: information at the start of walking took the filter 15 deg off (docs/gnss-error.md).
    #: The transport itself creates horizontal-position information (the turn about the origin
    #: of L and the shift are coupled); ``filter_first_estimates`` with
    #: ``filter_observability_constraint`` removes both without it (docs/filter.md, "Heading")
    filter_heading_transport: bool = False
    #: first-estimate Jacobians (FEJ) in the filter's marginalisations: the instant eliminated
    #: with a prior (the arrival chain's first instant, the covariance recursion's previous
    #: one) is linearised at that prior's own linearisation point, its first estimate, instead
    #: of at the window's current solution (``filter.first_estimate_point``). Every factor is
    #: invariant under a turn of the whole body about the vertical and a horizontal shift at
    #: *any* point, so linearised at the point where the prior's null directions were taken they
    #: add no information along them: the arrival prior keeps the heading and horizontal
    #: information the priors and fixes gave (docs/filter.md, "Heading")
    filter_first_estimates: bool = False
    #: the observability constraint in the filter's marginalisations: the Jacobians of the
    #: factors whose cost is invariant under that turn and shift (all but the fixes and the
    #: initial priors) are projected to vanish along them
    #: (``elimination.GAUGE_INVARIANT_STAGES``): their Gauss-Newton information there,
    #: |z x r|^2 with r the (turning) residual, is spurious wherever the residuals are not zero
    filter_observability_constraint: bool = False
    #: the stance-height prior in the filter (its node form: each stance against the filter's
    #: own estimate of the previous one, held fixed). Off by default: that estimate is taken as
    #: a measurement, and the filter's pelvis covariance becomes overconfident (NEES ~9e4 against
    #: 8.5 without it on a correlated 25-s walk, markov model; white 1.2e4 against 89)
    filter_stance_height: bool = False
    #: body calibration for the filter (s; 0 = off): the calibrating smoother over the first
    #: ``filter_calibrate_s`` seconds estimates the segment lengths and mounts
    #: (``calibrate.*`` as set, both when neither is), and the filter starts from its solution
    #: at that time with them as its constants (``estimator.filter_calibration``). The output
    #: before it is the smoother's: the causal output begins at ``filter_calibrate_s``. It must
    #: include strides (the still phase alone does not observe the mounts) and be shorter than
    #: the recording (docs/filter.md, "Calibration in the filter")
    filter_calibrate_s: float = 0.0
    #: longest IMU dropout interpolated across (s); a longer one is refused (preprocessing)
    imu_max_gap_s: float = 0.1
    #: a foot sensor's gyro bias about "up" (its linearisation point and prior mean) is the mean
    #: over the foot's whole first still run instead of the 2-s still interval (the tilt
    #: components, and every sensor above the ankle, keep the interval): a foot on the ground
    #: does not sway, but may settle after it is put down (x-io short_walk: 0.5-s means about up
    #: -0.28 -> -0.03 deg/s over its 14-s run; docs/foot-terms.md). False: the interval's mean
    foot_bias_up_from_run: bool = True
    #: with ``foot_bias_up_from_run``: that run's first this many seconds are left out of the
    #: mean about up when at least ``min_still_s`` (1 s) remain: the gyro settling after the
    #: recording starts or the foot is put down (x-io short_walk: 1-s means about up -0.21,
    #: -0.11, -0.09 ... -0.02 deg/s over its 14-s run; its 0.25-s means wander by 0.3-0.8 deg/s
    #: in the first second and by 0.05 deg/s after 2 s). 2 s: the still interval's length
    #: (``max_still_s``). 0 = the whole run (docs/foot-terms.md, "Horizontal on the x-io walks")
    foot_bias_up_settle_s: float = 2.0
    #: ``"test"``: those seconds are left out only when one of their 1-s means about up differs
    #: from the rest of the run's mean by more than 3 of the rest's 1-s means' spread; otherwise
    #: (and when the rest is shorter than 3 s and cannot be judged) the whole run is kept: a gyro
    #: that does not settle keeps its full average (``preprocess.settle_differs``; x-io: both
    #: walks settle, 3.8 / 4.8 sigma; simulated feet: at most 2.6). ``"always"``: whenever 1 s remains
    foot_bias_up_settle_rule: str = "test"
    terms: Terms = field(default_factory=Terms)
    sigmas: Sigmas = field(default_factory=Sigmas)
    robust: Robust = field(default_factory=Robust)
    gnss: GnssError = field(default_factory=GnssError)
    stance: StanceConfig = field(default_factory=StanceConfig)
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)
    calibrate: Calibrate = field(default_factory=Calibrate)
    solver_options: SolverOptions = field(default_factory=SolverOptions)
    smoother_windows: SmootherWindows = field(default_factory=SmootherWindows)

    def __post_init__(self) -> None:
        _choice("solver", self.solver, ("smoother", "filter"))
        _choice("gnss_rule", self.gnss_rule, ("next", "exact"))
        if self.window < 1:
            raise InputError(f"window must be >= 1, got {self.window}")
        fi = str(self.filter_iterations).strip()
        if fi != "converge" and not (fi.isdigit() and int(fi) >= 1):
            raise InputError(f"filter_iterations must be 'converge' or a positive integer, got {self.filter_iterations!r}",
                             field="filter_iterations")
        object.__setattr__(self, "filter_iterations", fi)
        if not (0 <= self.filter_calibrate_s < float("inf")):
            raise InputError(f"filter_calibrate_s must be >= 0 s (0 = off), got {self.filter_calibrate_s}")
        _choice("foot_bias_up_settle_rule", self.foot_bias_up_settle_rule, ("test", "always"))
        if not (0 <= self.foot_bias_up_settle_s < float("inf")):
            raise InputError(f"foot_bias_up_settle_s must be >= 0 s (0 = the whole run), got {self.foot_bias_up_settle_s}")
        if not (self.imu_max_gap_s > 0):
            raise InputError(f"imu_max_gap_s must be positive, got {self.imu_max_gap_s}")
        if not (0.5 <= self.rate_hz <= 100):
            raise InputError(f"rate_hz must be within 0.5-100 Hz, got {self.rate_hz}")

    @property
    def filter_iteration_cap(self) -> int | None:
        """``filter_iterations`` as the real-time iteration's count, or None (``converge``)."""
        return None if self.filter_iterations == "converge" else int(self.filter_iterations)

    # -- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config") -> "EstimatorConfig":
        return _from_dict(cls, data, source)

    @classmethod
    def from_toml(cls, path: str | Path) -> "EstimatorConfig":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise InputError("no such file", file=str(path)) from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise InputError(f"not valid TOML: {err}", file=str(path)) from None
        return _from_dict(cls, data, str(path))

    def with_overrides(self, assignments: list[str]) -> "EstimatorConfig":
        """Apply ``section.key=value`` assignments (values parsed as TOML scalars, else strings)."""
        data = self.to_dict()
        for item in assignments:
            if "=" not in item:
                raise InputError(f"--set expects KEY=VALUE, got {item!r}")
            key, raw = item.split("=", 1)
            parts = key.strip().split(".")
            node = data
            for p in parts[:-1]:
                if not isinstance(node.get(p), dict):
                    raise InputError(f"--set {key}: unknown section {p!r}")
                node = node[p]
            if parts[-1] not in node and not (len(parts) >= 2 and parts[-2] == "ipopt"):
                raise InputError(f"--set {key}: unknown key {parts[-1]!r}; known: {sorted(node)}")
            node[parts[-1]] = _parse_scalar(raw.strip())
        return _from_dict(type(self), data, "--set")

    def replace(self, **changes: Any) -> "EstimatorConfig":
        return dataclasses.replace(self, **changes)

    def with_terms(self, **changes: Any) -> "EstimatorConfig":
        return dataclasses.replace(self, terms=dataclasses.replace(self.terms, **changes))


#: linear solvers IPOPT may be asked for here: MUMPS ships with CasADi; the HSL ones need libhsl
#: (and ma97 has crashed the process in this build), so they are refused unless a libhsl loads
_HSL_SOLVERS = ("ma27", "ma57", "ma77", "ma86", "ma97")


def validate_solver_options(opts: "SolverOptions") -> None:
    """Check the IPOPT options before any work: the linear solver, and every raw option passed
    through ``solver_options.ipopt`` (IPOPT itself is asked, on a one-variable problem).
    Raises a one-line InputError naming the option."""
    import ctypes.util

    import casadi as ca

    if opts.linear_solver in _HSL_SOLVERS and not (ctypes.util.find_library("hsl") or ctypes.util.find_library("coinhsl")):
        raise InputError(f"{opts.linear_solver} needs the HSL library (libhsl / libcoinhsl), which this machine does not "
                         "have; use mumps", field="solver_options.linear_solver")
    import os
    import re
    import tempfile

    x = ca.MX.sym("x")
    probe = {"sb": "yes", "print_level": 0, "linear_solver": opts.linear_solver, **opts.ipopt}
    status, problem = "", ""
    # IPOPT prints what it refuses on standard output: catch it for the message
    with tempfile.TemporaryFile() as cap:
        sys_out = os.dup(1)
        try:
            os.dup2(cap.fileno(), 1)
            s = ca.nlpsol("probe", "ipopt", {"x": x, "f": x * x},
                          {"print_time": False, "error_on_fail": False, **{f"ipopt.{k}": v for k, v in probe.items()}})
            s(x0=1.0)
            status = str(s.stats().get("return_status", ""))
        except RuntimeError as err:
            lines = [re.sub(r"^\.\.\./\S+:\d+: ", "", ln.strip()) for ln in str(err).splitlines()]
            problem = "; ".join(ln for ln in lines if ln and not ln.startswith("Error calling"))
        finally:
            os.dup2(sys_out, 1)
            os.close(sys_out)
        cap.seek(0)
        said = [ln.strip() for ln in cap.read().decode(errors="replace").splitlines() if ln.strip()]
    if problem or status in ("Invalid_Option", "Invalid_Problem_Definition"):
        detail = said[0] if said else (problem or status)
        raise InputError(f"IPOPT refuses the options {sorted(opts.ipopt)}: {detail[:200]}", field="solver_options.ipopt")


def _choice(name: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise InputError(f"{name} must be one of {', '.join(map(str, allowed))}; got {value!r}")


def _parse_scalar(raw: str) -> Any:
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _from_dict(cls: type, data: dict[str, Any], source: str, prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise InputError(f"{prefix or 'config'}: expected a table", file=source)
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise InputError(f"unknown key(s) {unknown} in [{prefix or 'top level'}]; known: {sorted(known)}", file=source)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        key = f"{prefix}.{name}" if prefix else name
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, source, key)
            continue
        kwargs[name] = _coerce(hint, value, key, source)
    try:
        return cls(**kwargs)
    except InputError as err:
        raise InputError(err.detail, file=source, field=err.field) from None
    except (TypeError, ValueError) as err:
        raise InputError(str(err), file=source) from None


def _coerce(hint: Any, value: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("on", "true", "yes", "off", "false", "no"):
            return value.lower() in ("on", "true", "yes")
        raise InputError(f"{key} must be true/false, got {value!r}", file=source)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise InputError(f"{key} must be an integer, got {value!r}", file=source)
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{key} must be a number, got {value!r}", file=source)
        return float(value)
    if hint is str:
        return str(value)
    if hint is dict or origin is dict:
        if not isinstance(value, dict):
            raise InputError(f"{key} must be a table, got {value!r}", file=source)
        return dict(value)
    if origin is tuple:
        return tuple(value)
    return value
