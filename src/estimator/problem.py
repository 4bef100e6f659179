"""Problem assembly: terms of eq. 2.21 -> stages -> one parametric NLP, built once.

A :class:`ProblemSpec` is the *structure* (sensors, joints, which terms in which mode, the
number of instants): what a built solver is keyed on. Measurements, presence flags, priors
and sigmas are NLP parameters, filled per solve by :meth:`Problem.parameters` from the
preprocessed data, so one built problem serves many solves (the filter's windows, ablations
that only change data).

Placement (eq. 2.5) is rigid: each segment's pose is a function of its sensor's pose and the
sensor-to-segment mount, so segments are not separate variables (this is eq. 2.5 with
e_p = e_q = 0, and keeps 91 variables per step for 7 sensors).

The structure lives in ``estimator/spec.py`` and the stages' CasADi functions in
``estimator/stage_functions.py``; their names are re-exported here for the callers.
"""

from __future__ import annotations

import contextlib
import contextvars

import casadi as ca
import numpy as np

from gnssmocap.estimator.assembly import AssembledNLP, Stage
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.estimator.increments import StanceSampleMeans
from gnssmocap.estimator.layout import Layout, ParamLayout
from gnssmocap.models import residuals as R
from gnssmocap.models.body import BodyDimensions
from gnssmocap.models.frames import GRAVITY_L
from gnssmocap.models.sigmas import stance_samples_sigma, stride_zero_velocity_sigma, zero_velocity_sigma
from gnssmocap.estimator.spec import (  # noqa: F401 (re-exported: callers import them from here)
    JointSpec,
    ProblemSpec,
    make_spec,
    stance_representatives,
    stance_height_pairs,
    TILT_MAX_RATE_RADPS,
    stance_tilt_sigma,
)
from gnssmocap.estimator.stage_functions import (  # noqa: F401
    _split,
    _FUN_CACHE,
    _cached,
    _wrap_model,
    _wrap,
    _sensor_segment_joint_fun,
    _sensor_hinge_fun,
    _sensor_hip_prior_fun,
    _sensor_leg_length_fun,
    _cal_segment,
    _cal_q_segment,
    _cal_joint_fun,
    _cal_prior_fun,
    _cal_hinge_fun,
    _cal_hip_prior_fun,
    _cal_leg_length_fun,
    _with_scale_param,
    tangent_dim,
    _arrival_fun,
    gnss_error_params,
    gnss_velocity_sigma_factor,
    gnss_white_sigmas,
)


def _contact_sigma(sig, pre, sensor: str, ks: np.ndarray) -> np.ndarray:
    """(len(ks),) sigma (m/s) of a foot's zero velocity at instants ``ks``: ``zero_velocity_sigma``
    at its measured rate, and ``stride_zero_velocity_sigma`` at the instants the per-stride rule
    added (``Preprocessed.stance_stride``)."""
    inc = pre.increments[sensor]
    w = inc.omega_S[ks] - inc.bw_lin
    out = zero_velocity_sigma(sig, w)
    added = getattr(pre, "stance_stride", {}).get(sensor)
    if added is not None:
        m = np.asarray(added, bool)[ks]
        out[m] = stride_zero_velocity_sigma(sig, w[m])
    return out


#: the stages of a windowed smoother's window that differ between windows of one length (their
#: stance-height pairs, their seam priors and the pairs across the seams): assembled apart
#: (``AssembledNLP(late_stages=)``) inside ``window_assembly``; () assembles every window as one piece
WINDOW_LATE_STAGES = ("stance_height", "arrival", "departure")
_LATE_STAGES: contextvars.ContextVar = contextvars.ContextVar("late_stages", default=())


@contextlib.contextmanager
def window_assembly():
    """Problems built inside (``estimator.windowed``'s window solves) assemble
    ``WINDOW_LATE_STAGES`` apart from their other stages; elsewhere (the full-horizon smoother,
    the filter, exported solvers) every problem is assembled in one piece as before."""
    token = _LATE_STAGES.set(tuple(WINDOW_LATE_STAGES))
    try:
        yield
    finally:
        _LATE_STAGES.reset(token)


class Problem:
    """The NLP of one :class:`ProblemSpec`, built once; solved many times with new parameters."""

    def __init__(self, spec: ProblemSpec, functions=None):
        """``functions``: replacements for the stage functions (``AssembledNLP``), e.g.
        compiled ones (``CodegenOptions.functions``)."""
        self.spec = spec
        extras = ((("body", len(spec.calib_lengths)),) if spec.calib_lengths else ()) + tuple(
            (f"mount.{s}", 3) for s in spec.calib_mounts
        ) + tuple((f"mount_r.{s}", 3) for s in spec.calib_mounts)
        # a window's stance heights across its seams (``ProblemSpec.arrival_heights``)
        extras += ((("arrival_height", len(spec.arrival_heights)),) if spec.arrival_heights else ()) + (
            (("departure_height", len(spec.departure_heights)),) if spec.departure_heights else ())
        self.layout = Layout(spec.sensors, spec.n_inst, instant_extras=spec.instant_extras, constant_extras=extras)
        self.params = ParamLayout()
        self.stages: list[Stage] = []
        self._build_stages()
        # a windowed smoother's window (``window_assembly``): the stance-height pairs and the seam
        # priors summed apart, so that the other stages' index maps are shared by the windows
        # of one length (``AssembledNLP(late_stages=)``)
        late = _LATE_STAGES.get()
        self.nlp = AssembledNLP(self.layout.n_x, self.params.n_p, self.stages, hessian=spec.hessian, functions=functions,
                                late_stages=late)
        # the time blocks of the decision vector (instants x states per instant; the constants
        # after them), for the Gauss-Newton backend's structured step
        self.nlp.instant_blocks = (self.layout.n_inst, self.layout.per_step)

    # -- structure -------------------------------------------------------------------------
    def _add(self, name: str, term: str, kind: str, fun: ca.Function, var_idx, width: int, lbg=None, ubg=None, loss=None):
        var_idx = np.asarray(var_idx, dtype=np.int64)
        par_idx = self.params.add(name, var_idx.shape[0], width)
        self.stages.append(Stage(name, term, kind, fun, var_idx, par_idx, lbg, ubg, loss=loss))

    def _add_robust(self, name: str, fun: ca.Function, z, loss: str, irls: bool = False, clipped: bool = False) -> None:
        """A stage that is plain least squares (``loss`` none), or a robust stage whose theta
        carries the loss scale as one more (last) entry; ``irls``: its IRLS Hessian even
        outside the filter's windows."""
        if loss == "none":
            self._add(name, name, "cost", fun, z, fun.size1_in(1))
            return
        f = _with_scale_param(fun)
        # with the GNSS error states the fix residual is whitened by its small white part, so the
        # iterates start far out on the loss: its rho'' term (negative beyond the scale) cost
        # the smoother ~25x the iterations; the IRLS Hessian has the same solution
        irls = self.spec.robust_irls or irls or (name == "gnss_position" and self.spec.gnss_error == "markov")
        variant = "+irls" if irls else "+clipped" if clipped else ""
        self._add(name, name, "robust", f, z, f.size1_in(1), loss=loss + variant)

    def _seam_height_rows(self) -> list[np.ndarray]:
        """The stance-height pairs across a window's seams (``ProblemSpec.arrival_heights``):
        rows (h0, h1) of the pair stage, the seam's end a constant unknown of the window."""
        sp, L = self.spec, self.layout
        rows = []
        if sp.arrival_heights:  # h0 the stance before the window's first instant
            h = L.idx_extra("arrival_height")
            rows.append(np.array([[h[i], L.idx(s, "p", b)[2]] for i, (s, b) in enumerate(sp.arrival_heights)]))
        if sp.departure_heights:  # h1 the stance after its last
            h = L.idx_extra("departure_height")
            rows.append(np.array([[L.idx(s, "p", a)[2], h[i]] for i, (s, a) in enumerate(sp.departure_heights)]))
        return rows

    def _build_stages(self) -> None:
        sp, L, t = self.spec, self.layout, self.spec.terms
        n = sp.n_inst
        S = sp.sensors
        if n > 1:
            dyn = _wrap_model("dynamics", "dynamics", ("p0", "v0", "q0", "bw0", "p1", "v1", "q1", "ba",), ("dp", "dv", "dq", "Jq_bw", "Jv_bw", "Jv_ba", "Jp_bw", "Jp_ba", "bw_lin", "ba_lin", "T", "g_L", "sig_p", "sig_v", "sig_q",))
            rows = []
            for s in S:
                p, v, q, bw = (L.idx(s, f) for f in ("p", "v", "q", "bw"))
                ba = np.broadcast_to(L.idx(s, "ba"), (n - 1, 3))
                rows.append(np.hstack([p[:-1], v[:-1], q[:-1], bw[:-1], p[1:], v[1:], q[1:], ba]))
            self._add("dynamics", "dynamics", "cost", dyn, np.vstack(rows), dyn.size1_in(1))
            if t.gyro_bias_walk:
                f = _wrap_model("gyro_bias_walk", "gyro_bias_walk", ("bw0", "bw1",), ("sig",))
                rows = [np.hstack([L.idx(s, "bw")[:-1], L.idx(s, "bw")[1:]]) for s in S]
                self._add("gyro_bias_walk", "gyro_bias", "cost", f, np.vstack(rows), 1)
        if t.init_position and not sp.arrival_prior:
            f = _wrap_model("velocity_prior", "acc_bias_prior", ("ba",), ("ba_prior", "sig",))
            self._add("velocity_prior", "init", "cost", f, np.vstack([L.idx(s, "v", 0) for s in S]), 4)
        if t.gyro_bias_walk and not sp.arrival_prior:
            f = _wrap_model("gyro_bias_prior", "acc_bias_prior", ("ba",), ("ba_prior", "sig",))
            self._add("gyro_bias_prior", "gyro_bias", "cost", f, np.vstack([L.idx(s, "bw", 0) for s in S]), 4)
        if sp.arrival_prior:
            ns = len(S)
            # with the stance heights across the seam after the biases (``ProblemSpec.arrival_heights``)
            tail = L.idx_extra("arrival_height") if sp.arrival_heights else np.zeros(0, dtype=np.int64)
            z = np.concatenate([L.step_idx(0), np.concatenate([L.idx(s_, "ba") for s_ in S]), tail])[None, :]
            f = _arrival_fun(ns, L.extra_step, len(tail))
            self._add("arrival", "arrival", "quadratic", f, z, f.size1_in(1))
        if sp.departure_prior:  # the same form on the last instant (estimator.windowed)
            tail = L.idx_extra("departure_height") if sp.departure_heights else np.zeros(0, dtype=np.int64)
            z = np.concatenate([L.step_idx(n - 1), np.concatenate([L.idx(s_, "ba") for s_ in S]), tail])[None, :]
            f = _arrival_fun(len(S), L.extra_step, len(tail))
            self._add("departure", "departure", "quadratic", f, z, f.size1_in(1))
        if t.acc_bias_prior and not sp.arrival_prior:
            f = _wrap_model("acc_bias_prior", "acc_bias_prior", ("ba",), ("ba_prior", "sig",))
            self._add("acc_bias_prior", "acc_bias", "cost", f, np.vstack([L.idx(s, "ba") for s in S]), 4)
        if t.init_position and sp.position_prior_sensors and not sp.arrival_prior:
            f = _wrap_model("position_prior", "position_prior", ("p",), ("p_prior", "sig",))
            self._add(
                "position_prior", "init", "cost", f, np.vstack([L.idx(s, "p", 0) for s in sp.position_prior_sensors]), 6
            )
        if t.init_orientation and not sp.arrival_prior:
            f = _wrap_model("orientation_prior", "orientation_prior", ("q",), ("q_prior", "sig",))
            self._add("orientation_prior", "init", "cost", f, np.vstack([L.idx(s, "q", 0) for s in S]), 7)
        # unit quaternions (hard)
        f = _wrap_model("quat_norm", "quat_norm", ("q",), ())
        self._add("quat_norm", "quat_norm", "constraint", f, np.vstack([L.idx(s, "q") for s in S]), 0)
        if sp.calibrated:
            self._build_calibrated_stages()
            return
        # joints c_bio
        if sp.joints and t.joints != "off":
            f = _sensor_segment_joint_fun()
            rows = [
                np.hstack([L.idx(j.parent, "p"), L.idx(j.parent, "q"), L.idx(j.child, "p"), L.idx(j.child, "q")])
                for j in sp.joints
            ]
            kind = "constraint" if t.joints == "constraint" else "cost"
            self._add("joints", "joints", kind, f, np.vstack(rows), 21)
        hinges = [j for j in sp.joints if j.hinge]
        if hinges and t.hinge == "penalty":
            f = _sensor_hinge_fun()
            rows = [np.hstack([L.idx(j.parent, "q"), L.idx(j.child, "q")]) for j in hinges]
            self._add("hinge", "hinge", "cost", f, np.vstack(rows), 9)
        if sp.hips and t.hip_range == "prior":
            f = _sensor_hip_prior_fun()
            rows = [np.hstack([L.idx(p, "q"), L.idx(th, "q")]) for p, th, _ in sp.hips]
            self._add("hip_range", "hip_range", "cost", f, np.vstack(rows), 13)
        if sp.legs:
            f = _sensor_leg_length_fun()
            rows = [
                np.hstack([L.idx(p, "p"), L.idx(p, "q"), L.idx(ft, "p"), L.idx(ft, "q")]) for p, ft, _ in sp.legs
            ]
            self._add("leg_length", "leg_length", "constraint", f, np.vstack(rows), 18, lbg=-np.inf, ubg=0.0)
        self._build_measurement_stages()

    def _build_measurement_stages(self) -> None:
        sp, L, t = self.spec, self.layout, self.spec.terms
        n = sp.n_inst
        if sp.feet and t.contacts and t.contact_point == "sensor":
            f = _wrap_model("zero_velocity", "zero_velocity", ("v_S",), ("sig",), flag=True)
            self._add_robust("contacts", f, np.vstack([L.idx(s, "v") for s in sp.feet]), sp.contacts_loss)
        if sp.feet and t.contacts and t.contact_point == "rolling":
            f = _wrap_model("contact_velocity", "contact_velocity", ("v_S", "q_LS", "bw"),
                            ("omega_meas", "q_BS", "r_B_S", "heel_B", "toe_B", "s0", "sig"), flag=True)
            z = np.vstack([np.hstack([L.idx(s, "v"), L.idx(s, "q"), L.idx(s, "bw")]) for s in sp.feet])
            self._add_robust("contacts", f, z, sp.contacts_loss)
        if sp.feet and t.stance_samples != "off" and n > 1:
            f = _wrap_model("stance_samples", "stance_samples", ("v_S", "q_LS", "bw", "ba"),
                            ("dv", "Jv_bw", "Jv_ba", "bw_lin", "ba_lin", "tau", "g_L", "dR", "dR_omega", "dq_mid", "q_BS",
                             "r_B_S", "heel_B", "toe_B", "s0", "use_contact", "sig"), flag=True)
            z = np.vstack([np.hstack([L.idx(s, "v")[:-1], L.idx(s, "q")[:-1], L.idx(s, "bw")[:-1],
                                      np.broadcast_to(L.idx(s, "ba"), (n - 1, 3))]) for s in sp.feet])
            if t.stance_samples == "constraint":  # flag 0 (no stance sample): the row is 0 = 0
                self._add("stance_samples", "stance_samples", "constraint", f, z, f.size1_in(1), lbg=np.zeros(3), ubg=np.zeros(3))
            else:
                self._add("stance_samples", "stance_samples", "cost", f, z, f.size1_in(1))
        if sp.feet and t.stance_tilt == "penalty" and n > 1:
            f = _wrap_model("stance_tilt", "stance_tilt", ("q_LS", "ba"), ("f_S", "b1_S", "b2_S", "sig"), flag=True)
            z = np.vstack([np.hstack([L.idx(s, "q")[:-1], np.broadcast_to(L.idx(s, "ba"), (n - 1, 3))]) for s in sp.feet])
            self._add("stance_tilt", "stance_tilt", "cost", f, z, f.size1_in(1))
        if sp.feet and t.stance_height != "off":
            loss = t.stance_height
            if sp.height_pairs is None:  # node form: each instant against a given height
                f = _wrap_model("stance_height_node", "stance_height", ("h1",), ("h0", "sig"), flag=True)
                z = np.vstack([L.idx(s, "p")[:, 2:3] for s in sp.feet])
                self._add_robust("stance_height", f, z, loss)
            elif sp.height_pairs or sp.arrival_heights or sp.departure_heights:
                f = _wrap_model("stance_height", "stance_height", ("h0", "h1"), ("sig",), flag=True)
                z = np.array([[L.idx(s, "p", a)[2], L.idx(s, "p", b)[2]] for s, b, a in sp.height_pairs]).reshape(-1, 2)
                z = np.vstack([z] + self._seam_height_rows())
                # the clipped Hessian (assembly): the redescending loss's negative curvature
                # beyond its inflection (a ramp's stances) otherwise costs IPOPT inertia
                # corrections far from the minimum, the IRLS weight alone a linear tail; same
                # solution. "exact" (the smoother's passes from a clipped pass's solution): the
                # loss's own Hessian, without the clipped form's linear tail
                self._add_robust("stance_height", f, z, loss, clipped=sp.stance_height_hessian != "exact")
        a = sp.antenna_sensor
        if a is not None and t.gnss_position and sp.gnss_error == "markov":
            # the fix sees the antenna plus the receiver's correlated error e (config.GnssError)
            f = _wrap_model("gnss_position", "gnss_position_error", ("p_S", "v_S", "q_LS", "bw", "e"),
                            ("omega_meas", "l_S", "dt", "y", "sig_hor", "sig_vert"), flag=True)
            e = L.idx_extra("gnss_err")
            z = np.hstack([L.idx(a, "p"), L.idx(a, "v"), L.idx(a, "q"), L.idx(a, "bw"), e])
            self._add_robust("gnss_position", f, z, sp.gnss_loss)
            if n > 1:
                f = _wrap_model("gnss_error_markov", "gnss_error_markov", ("e0", "e1"),
                                ("a_hor", "a_vert", "sig_w_hor", "sig_w_vert"))
                self._add("gnss_error_markov", "gnss_error", "cost", f, np.hstack([e[:-1], e[1:]]), 4)
            if not sp.arrival_prior:
                f = _wrap_model("gnss_error_prior", "gnss_error_prior", ("e",), ("sig_hor", "sig_vert"))
                self._add("gnss_error_prior", "gnss_error", "cost", f, e[:1], 2)
        elif a is not None and t.gnss_position:
            f = _wrap_model("gnss_position", "gnss_position", ("p_S", "v_S", "q_LS", "bw"),
                            ("omega_meas", "l_S", "dt", "y", "sig_hor", "sig_vert"), flag=True)
            z = np.hstack([L.idx(a, "p"), L.idx(a, "v"), L.idx(a, "q"), L.idx(a, "bw")])
            self._add_robust("gnss_position", f, z, sp.gnss_loss)
        if a is not None and t.gnss_velocity:
            f = _wrap_model("gnss_velocity", "gnss_velocity", ("v_S", "q_LS", "bw"),
                            ("omega_meas", "l_S", "y_v", "sig_speed"), flag=True)
            z = np.hstack([L.idx(a, "v"), L.idx(a, "q"), L.idx(a, "bw")])
            self._add_robust("gnss_velocity", f, z, sp.gnss_loss)

    def _cal_z(self, sensor: str, what: str = "mount") -> np.ndarray:
        """(n_inst, 3) indices of a sensor's mount correction (``mount``: rotation, ``mount_r``: position)."""
        return np.broadcast_to(self.layout.idx_extra(f"{what}.{sensor}"), (self.spec.n_inst, 3))

    def _cal_b(self) -> np.ndarray:
        nb = len(self.spec.calib_lengths)
        if not nb:
            return np.zeros((self.spec.n_inst, 0), dtype=np.int64)
        return np.broadcast_to(self.layout.idx_extra("body"), (self.spec.n_inst, nb))

    def _build_calibrated_stages(self) -> None:
        """The body-chain stages with lengths / mounts as variables, then their priors."""
        sp, L, t = self.spec, self.layout, self.spec.terms
        nb = len(sp.calib_lengths)
        mounts = bool(sp.calib_mounts)
        b = self._cal_b()
        if sp.joints and t.joints != "off":
            f = _cal_joint_fun(nb, mounts)
            rows = []
            for j in sp.joints:
                cols = [L.idx(j.parent, "p"), L.idx(j.parent, "q"), L.idx(j.child, "p"), L.idx(j.child, "q"), b]
                if mounts:
                    cols += [self._cal_z(j.parent), self._cal_z(j.child),
                             self._cal_z(j.parent, "mount_r"), self._cal_z(j.child, "mount_r")]
                rows.append(np.hstack(cols))
            kind = "constraint" if t.joints == "constraint" else "cost"
            self._add("joints", "joints", kind, f, np.vstack(rows), f.size1_in(1))
        hinges = [j for j in sp.joints if j.hinge]
        if hinges and t.hinge == "penalty":
            if mounts:
                f = _cal_hinge_fun()
                rows = [np.hstack([L.idx(j.parent, "q"), L.idx(j.child, "q"), self._cal_z(j.parent), self._cal_z(j.child)])
                        for j in hinges]
            else:
                f = _sensor_hinge_fun()
                rows = [np.hstack([L.idx(j.parent, "q"), L.idx(j.child, "q")]) for j in hinges]
            self._add("hinge", "hinge", "cost", f, np.vstack(rows), 9)
        if sp.hips and t.hip_range == "prior":
            if mounts:
                f = _cal_hip_prior_fun()
                rows = [np.hstack([L.idx(p, "q"), L.idx(th, "q"), self._cal_z(p), self._cal_z(th)]) for p, th, _ in sp.hips]
            else:
                f = _sensor_hip_prior_fun()
                rows = [np.hstack([L.idx(p, "q"), L.idx(th, "q")]) for p, th, _ in sp.hips]
            self._add("hip_range", "hip_range", "cost", f, np.vstack(rows), 13)
        if sp.legs:
            f = _cal_leg_length_fun(nb, mounts)
            rows = []
            for p, ft, _ in sp.legs:
                cols = [L.idx(p, "p"), L.idx(p, "q"), L.idx(ft, "p"), L.idx(ft, "q"), b]
                if mounts:
                    cols += [self._cal_z(p), self._cal_z(ft), self._cal_z(p, "mount_r"), self._cal_z(ft, "mount_r")]
                rows.append(np.hstack(cols))
            self._add("leg_length", "leg_length", "constraint", f, np.vstack(rows), f.size1_in(1), lbg=-np.inf, ubg=0.0)
        if nb:
            f = _cal_prior_fun(nb)
            self._add("length_prior", "calibration", "cost", f, L.idx_extra("body")[None, :], 2 * nb)
        if mounts:
            f = _cal_prior_fun(3)
            self._add("mount_prior", "calibration", "cost", f,
                      np.vstack([L.idx_extra(f"mount.{s}") for s in sp.calib_mounts]), 6)
            self._add("mount_position_prior", "calibration", "cost", f,
                      np.vstack([L.idx_extra(f"mount_r.{s}") for s in sp.calib_mounts]), 6)
        self._build_measurement_stages()

    # -- parameters ------------------------------------------------------------------------
    def parameters(
        self,
        pre,
        cfg: EstimatorConfig,
        dims: BodyDimensions,
        k0: int = 0,
        init_prior: dict | None = None,
        arrival: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        gnss_rejected=None,
        height_anchor: dict | None = None,
        measured_lengths: dict | None = None,
        departure: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray:
        """Fill the parameter vector from preprocessed data for instants k0 .. k0+n_inst-1.

        ``gnss_rejected``: instants whose GNSS epoch is gated out (the filter's chi-square gate).
        ``measured_lengths``: the subject's measured lengths (tight priors of calibrated lengths).
        ``init_prior``: ``{"p": {sensor: (p (3,), sig (3,))}, "q": {sensor: (q (4,), sig (3,))}}``
        for the initialisation priors (default: from the preprocessing).
        ``height_anchor``: ``{foot sensor: (K+1,) height (m) or NaN}`` for the stance-height
        prior's node form: at instant k the foot's height is pulled to ``height_anchor[k]``
        where that is finite (the filter gives its estimate of the previous stance's height at
        each stance's representative instant); without it the node form is inert.
        """
        sp, P = self.spec, self.params
        n = sp.n_inst
        ks = np.arange(k0, k0 + n)
        T = pre.T_s
        sig = cfg.sigmas.for_step(T)
        mounts = pre.mounts
        if n > 1:
            rows = []
            for s in sp.sensors:
                inc = pre.increments[s]
                kk = ks[:-1]
                J = [inc.J_q_bw[kk], inc.J_v_bw[kk], inc.J_v_ba[kk], inc.J_p_bw[kk], inc.J_p_ba[kk]]
                Jf = [np.transpose(j, (0, 2, 1)).reshape(len(kk), 9) for j in J]  # column-major
                m = len(kk)
                rows.append(
                    np.hstack(
                        [inc.dp[kk], inc.dv[kk], inc.dq[kk], *Jf,
                         np.broadcast_to(inc.bw_lin, (m, 3)), np.broadcast_to(inc.ba_lin, (m, 3)),
                         np.full((m, 1), T), np.broadcast_to(GRAVITY_L, (m, 3)),
                         np.full((m, 1), sig.dyn_p_m), np.full((m, 1), sig.dyn_v_mps), np.full((m, 1), sig.dyn_q_rad)]
                    )
                )
            P.set("dynamics", np.vstack(rows))
            if "gyro_bias_walk" in P.names():
                P.set("gyro_bias_walk", np.full((len(sp.sensors) * (n - 1), 1), sig.gyro_bias_walk_radps))
        if "velocity_prior" in P.names():
            P.set("velocity_prior", np.tile(np.r_[0.0, 0.0, 0.0, cfg.sigmas.init_vel_mps], (len(sp.sensors), 1)))
        if "gyro_bias_prior" in P.names():
            sbw = np.deg2rad(cfg.sigmas.gyro_bias_init_dps)
            P.set("gyro_bias_prior", np.vstack([np.r_[pre.increments[s].bw_lin, sbw] for s in sp.sensors]))
        if "acc_bias_prior" in P.names():
            P.set("acc_bias_prior", np.tile(np.r_[0.0, 0.0, 0.0, sig.acc_bias_prior_mps2], (len(sp.sensors), 1)))
        if "arrival" in P.names():
            if arrival is None:
                raise ValueError("a problem with an arrival prior needs arrival=(z_bar, S)")
            z_bar, g_arr, H = arrival
            P.set("arrival", np.concatenate([z_bar, g_arr, np.asarray(H).T.ravel()])[None, :])
        if "departure" in P.names():  # ``arrival``'s form on the last instant (estimator.windowed)
            if departure is None:
                raise ValueError("a problem with a departure prior needs departure=(z_bar, g, H)")
            z_bar, g_dep, H = departure
            P.set("departure", np.concatenate([z_bar, g_dep, np.asarray(H).T.ravel()])[None, :])
        ip = init_prior or {}
        if "position_prior" in P.names():
            rows = []
            for s in sp.position_prior_sensors:
                p0, s0 = ip.get("p", {}).get(s, (np.zeros(3), sig.position_prior_m))
                rows.append(np.r_[p0, s0])
            P.set("position_prior", np.vstack(rows))
        if "orientation_prior" in P.names():
            rows = []
            for s in sp.sensors:
                q0, s0 = ip.get("q", {}).get(s, (pre.q_LS0[s], sig.orientation_prior_rad))
                rows.append(np.r_[q0, s0])
            P.set("orientation_prior", np.vstack(rows))
        if sp.calibrated:
            self._fill_calibrated(pre, cfg, dims, sig, n, measured_lengths)
        if "joints" in P.names() and not sp.calibrated:
            offs = dims.joint_offsets()
            jsig = sig.joint_m if sp.terms.joints == "penalty" else 1.0
            rows = []
            for j in sp.joints:
                mp, mc = mounts[j.parent], mounts[j.child]
                row = np.r_[mp.r_B_m, mp.q_BS, offs[j.name], mc.r_B_m, mc.q_BS, np.zeros(3), jsig]
                rows.append(np.broadcast_to(row, (n, 21)))
            P.set("joints", np.vstack(rows))
        if "hinge" in P.names():
            rows = []
            for j in sp.joints:
                if j.hinge:
                    row = np.r_[mounts[j.parent].q_BS, mounts[j.child].q_BS, sig.hinge]
                    rows.append(np.broadcast_to(row, (n, 9)))
            P.set("hinge", np.vstack(rows))
        if "hip_range" in P.names():
            rows = []
            for p, th, side in sp.hips:
                row = np.r_[mounts[p].q_BS, mounts[th].q_BS, side, 0.0, 0.0, sig.hip_abd_rad, sig.hip_rot_rad]
                rows.append(np.broadcast_to(row, (n, 13)))
            P.set("hip_range", np.vstack(rows))
        if "leg_length" in P.names() and not sp.calibrated:
            offs = dims.joint_offsets()
            rows = []
            for p, ft, hip in sp.legs:
                row = np.r_[mounts[p].r_B_m, mounts[p].q_BS, mounts[ft].r_B_m, mounts[ft].q_BS, offs[hip], dims.leg_length_m]
                rows.append(np.broadcast_to(row, (n, 18)))
            P.set("leg_length", np.vstack(rows))
        if "contacts" in P.names() and sp.terms.contact_point == "sensor":
            rows = []
            for s in sp.feet:
                st = pre.stance.get(s)
                flag = np.zeros(n) if st is None else st[ks].astype(float)
                cols = [_contact_sigma(sig, pre, s, ks), flag]
                if sp.contacts_loss != "none":
                    cols.append(np.full(n, cfg.robust.scale))
                rows.append(np.column_stack(cols))
            P.set("contacts", np.vstack(rows))
        if "contacts" in P.names() and sp.terms.contact_point == "rolling":
            soles = dims.sole_points()
            rows = []
            for s in sp.feet:
                st = pre.stance.get(s)
                flag = np.zeros(n) if st is None else st[ks].astype(float)
                m = mounts[s]
                row = np.r_[m.q_BS, m.r_B_m, soles["heel"], soles[sp.terms.forefoot_pivot], R.CONTACT_SWITCH_PITCH]
                inc = pre.increments[s]
                cols = [inc.omega_S[ks], np.broadcast_to(row, (n, len(row))),
                        _contact_sigma(sig, pre, s, ks)[:, None], flag]
                if sp.contacts_loss != "none":
                    cols.append(np.full(n, cfg.robust.scale))
                rows.append(np.column_stack(cols))
            P.set("contacts", np.vstack(rows))
        if "stance_samples" in P.names():
            soles = dims.sole_points()
            rows = []
            kk = ks[:-1]
            for s in sp.feet:
                inc = pre.increments[s]
                ssm = pre.stance_samples.get(s)
                m = len(kk)
                if ssm is None:
                    if pre.stance.get(s) is not None:
                        raise ValueError(f"terms.stance_samples is on but the preprocessing has no stance samples of "
                                         f"{s!r}: preprocess with PreprocessConfig(stance_samples=True)")
                    K = inc.K  # a foot without stance flags: the term is inert there
                    ssm = StanceSampleMeans(np.zeros(K, int), np.zeros(K), np.zeros((K, 3)), np.zeros((K, 3, 3)),
                                            np.zeros((K, 3, 3)), np.zeros(K), np.zeros((K, 3, 3)), np.zeros((K, 3, 3)),
                                            np.tile([1.0, 0.0, 0.0, 0.0], (K, 1)))
                flag = ssm.n[kk] > 0
                if sp.terms.stance_samples_where == "uncovered":
                    st = pre.stance.get(s)
                    if st is not None:
                        flag &= ~(st[kk] & st[kk + 1])
                cm = lambda a: np.transpose(a[kk], (0, 2, 1)).reshape(m, 9)  # noqa: E731 (column-major)
                mt = mounts[s]
                row = np.r_[mt.q_BS, mt.r_B_m, soles["heel"], soles[sp.terms.forefoot_pivot], R.CONTACT_SWITCH_PITCH,
                            1.0 if sp.terms.contact_point == "rolling" else 0.0]
                rows.append(np.column_stack([
                    ssm.dv[kk], cm(ssm.J_v_bw), cm(ssm.J_v_ba), np.broadcast_to(inc.bw_lin, (m, 3)),
                    np.broadcast_to(inc.ba_lin, (m, 3)), ssm.tau_s[kk], np.broadcast_to(GRAVITY_L, (m, 3)),
                    cm(ssm.dR), cm(ssm.dR_omega), ssm.dq_mid[kk], np.broadcast_to(row, (m, len(row))),
                    stance_samples_sigma(sig, ssm.omega_radps[kk], ssm.tau_s[kk]), flag.astype(float)]))
            P.set("stance_samples", np.vstack(rows))
        if "stance_tilt" in P.names():
            rows = []
            for s in sp.feet:
                st = pre.stance.get(s)
                inc = pre.increments[s]
                kk = ks[:-1]
                f_S = inc.dv[kk] / inc.dt_s[kk, None] + inc.ba_lin
                b1, b2 = R.tilt_basis(f_S)
                w = np.linalg.norm(inc.omega_S - inc.bw_lin, axis=1)
                quiet = (w[kk] < TILT_MAX_RATE_RADPS) & (w[kk + 1] < TILT_MAX_RATE_RADPS)
                flag = np.zeros(n - 1) if st is None else (st[kk] & st[kk + 1] & quiet).astype(float)
                rows.append(np.column_stack([f_S, b1, b2, stance_tilt_sigma(inc, kk, sig.stance_tilt_rad), flag]))
            P.set("stance_tilt", np.vstack(rows))
        if "stance_height" in P.names():
            if sp.height_pairs is None:
                rows = []
                for s in sp.feet:
                    h = np.full(n, np.nan) if height_anchor is None or s not in height_anchor else np.asarray(height_anchor[s], float)[ks]
                    ok = np.isfinite(h)
                    rows.append(np.column_stack([np.where(ok, h, 0.0), np.full(n, sig.stance_height_m), ok.astype(float),
                                                 np.full(n, cfg.robust.scale)]))
                P.set("stance_height", np.vstack(rows))
            else:
                n_rows = len(sp.height_pairs) + len(sp.arrival_heights) + len(sp.departure_heights)
                P.set("stance_height", np.tile(np.r_[sig.stance_height_m, 1.0, cfg.robust.scale], (n_rows, 1)))
        if "gnss_position" in P.names() or "gnss_velocity" in P.names():
            self._fill_gnss(pre, cfg, ks, sig, gnss_rejected)
        if "gnss_error_markov" in P.names() or "gnss_error_prior" in P.names():
            gm = gnss_error_params(cfg.sigmas, T)
            if "gnss_error_markov" in P.names():
                P.set("gnss_error_markov", np.array([gm["a_hor"], gm["a_vert"], gm["sig_w_hor"], gm["sig_w_vert"]]))
            if "gnss_error_prior" in P.names():
                P.set("gnss_error_prior", np.array([cfg.sigmas.gnss_err_hor_m, cfg.sigmas.gnss_err_vert_m]))
        return P.values.copy()

    def calibration_prior(self, dims: BodyDimensions, cfg: EstimatorConfig, measured_lengths: dict | None = None):
        """(b0, sigma, source) of the calibrated lengths (``calibration.length_prior``)."""
        from gnssmocap.estimator.calibration import length_prior

        return length_prior(dims, measured_lengths, self.spec.calib_lengths, cfg.sigmas.measured_length_m)

    def _fill_calibrated(self, pre, cfg, dims, sig, n, measured_lengths) -> None:
        from gnssmocap.estimator.calibration import joint_map, leg_map, placement_map

        sp, P = self.spec, self.params
        names = sp.calib_lengths
        b0, b_sig, _ = self.calibration_prior(dims, cfg, measured_lengths)
        mounts = pre.mounts

        def block(s: str) -> np.ndarray:
            C = placement_map(sp.segments[s], names, pre.mounts_source)
            return np.r_[mounts[s].r_B_m - C @ b0, C.ravel(order="F"), mounts[s].q_BS]

        if "joints" in P.names():
            offs = dims.joint_offsets()
            jsig = sig.joint_m if sp.terms.joints == "penalty" else 1.0
            rows = []
            for j in sp.joints:
                A = joint_map(j.name, names)
                row = np.r_[block(j.parent), offs[j.name] - A @ b0, A.ravel(order="F"), block(j.child), np.zeros(3), jsig]
                rows.append(np.broadcast_to(row, (n, len(row))))
            P.set("joints", np.vstack(rows))
        if "leg_length" in P.names():
            offs = dims.joint_offsets()
            a = leg_map(names)
            rows = []
            for p, ft, hip in sp.legs:
                A = joint_map(hip, names)
                row = np.r_[block(p), block(ft), offs[hip] - A @ b0, A.ravel(order="F"), dims.leg_length_m - a @ b0, a]
                rows.append(np.broadcast_to(row, (n, len(row))))
            P.set("leg_length", np.vstack(rows))
        if "length_prior" in P.names():
            P.set("length_prior", np.r_[b0, b_sig][None, :])
        if "mount_prior" in P.names():
            from gnssmocap.estimator.calibration import mount_prior_sigma

            P.set("mount_prior", np.vstack([np.r_[np.zeros(3), mount_prior_sigma(sp.segments[s], cfg.sigmas)]
                                            for s in sp.calib_mounts]))
            P.set("mount_position_prior",
                  np.tile(np.r_[np.zeros(3), np.full(3, cfg.sigmas.placement_pos_m)], (len(sp.calib_mounts), 1)))

    def _fill_gnss(self, pre, cfg, ks, sig, rejected=None) -> None:
        P, sp = self.params, self.spec
        n = len(ks)
        a = sp.antenna_sensor
        l_S = self._lever_S
        om = pre.increments[a].omega_S[ks]
        g = pre.gnss
        pos_flag = np.zeros(n)
        vel_flag = np.zeros(n)
        y = np.zeros((n, 3))
        yv = np.zeros((n, 3))
        dt = np.zeros(n)
        sh = np.ones(n)
        sv = np.ones(n)
        ss = np.ones(n)
        if g is not None and len(g.k):
            local = g.k - ks[0]
            m = (local >= 0) & (local < n)
            li = local[m]
            pos_flag[li] = 1.0
            y[li] = g.p_L[m]
            dt[li] = g.dt_s[m]
            sh[li] = g.sigma_hor_m[m]
            sv[li] = g.sigma_vert_m[m]
            vv = g.vel_valid[m]
            vel_flag[li[vv]] = 1.0
            yv[li[vv]] = g.v_L[m][vv]
            ss[li] = g.sigma_speed_mps[m]
        if rejected is not None and len(rejected):
            loc = np.fromiter(rejected, np.int64, len(rejected)) - ks[0]
            loc = loc[(loc >= 0) & (loc < n)]
            pos_flag[loc] = 0.0
            vel_flag[loc] = 0.0
        self._gnss_k_applied = np.nonzero(pos_flag)[0]  # window instants with a fix applied
        if sp.gnss_error == "markov":
            sh, sv = gnss_white_sigmas(cfg.sigmas, sh, sv)
        if cfg.gnss.velocity_tau_s > 0 and g is not None and len(g.k) > 1:
            ss = ss * gnss_velocity_sigma_factor(cfg.gnss.velocity_tau_s, g.t_epoch_s)
        ll = np.broadcast_to(l_S, (n, 3))
        extra = [] if sp.gnss_loss == "none" else [np.full(n, cfg.robust.scale)]
        if "gnss_position" in P.names():
            P.set("gnss_position", np.column_stack([om, ll, dt, y, sh, sv, pos_flag, *extra]))
        if "gnss_velocity" in P.names():
            P.set("gnss_velocity", np.column_stack([om, ll, yv, ss, vel_flag, *extra]))

    _lever_S = np.zeros(3)
    _gnss_k_applied = np.zeros(0, dtype=np.int64)

    def set_lever_arm(self, l_S: np.ndarray) -> None:
        self._lever_S = np.asarray(l_S, dtype=float)
