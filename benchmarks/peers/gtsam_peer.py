"""GTSAM 4.3 peer: the MAP problem of eq. 2.21 as a factor graph, solved by batch Levenberg-Marquardt.

    benchmarks/peers/.venv/bin/python benchmarks/peers/gtsam_peer.py SESSION.h5 -o OUT.h5 [--force]
        [--joint-sigma M] [--no-hinge] [--max-iterations N]

Runs in the peers' own virtual environment (``setup.sh``); GTSAM is not a dependency of gnssmocap.
Writes a gnssmocap result file (format v1, ``gnssmocap.io.results_h5``) with solver ``gtsam_lm``,
so ``gnssmocap evaluate OUT.h5 --truth SESSION.h5 --json`` and ``compare.py`` score it with the
same metrics as ours (``gnssmocap.estimator.metrics``).

Common inputs (the same as ours): ``gnssmocap.estimator.preprocess`` with the preprocessing
configuration that ``gnssmocap estimate`` derives from the default ``EstimatorConfig`` — the
processing grid (10 Hz), the sensor mounts, the initial orientations q_LS(t_0), the gyro-bias
linearisation points (still-period means), the foot stance flags and the GNSS epochs assigned
to instants with their floored sigmas. The initial values are ours too
(``gnssmocap.estimator.initial_guess``), so both solvers start from the same point.

IMU: GTSAM's own way, ``PreintegratedCombinedMeasurements`` on the raw 240 Hz samples between
consecutive processing instants (Forster et al. 2017 on-manifold preintegration; each sample
interval, split at the instants, is integrated with the mean of the linearly interpolated
signal at its ends, i.e. the midpoint value), not our increments.

Graph, per sensor s and instant k (keys X = Pose3 (R_LS, p_L of the sensor), V = velocity in
L, B = imuBias.ConstantBias (acc, gyro) in S):
- ``CombinedImuFactor(X_k, V_k, X_k+1, V_k+1, B_k, B_k+1)`` per interval (eq. 2.4 and the gyro
  bias random walk of eq. 2.21). Noise densities are chosen so that one 0.1 s step carries our
  per-step sigmas (``Sigmas.for_step``): gyro sigma_q / sqrt(T), accelerometer sigma_v / sqrt(T),
  integration noise for the remainder of sigma_p; gyro bias random walk as ours; the
  accelerometer bias, constant in ours, gets a tiny random walk (``acc_bias_rw``);
- priors at k = 0: Pose3 on every sensor (roll/pitch 1 deg, heading 8 deg about L's up axis,
  mapped to the body-frame tangent; position of the root sensor from the first GNSS fix minus
  the lever arm, 2 m / 3 m, the others free), velocity 5 m/s, bias (acc 0.05 m/s^2 about 0,
  gyro 0.1 deg/s about the still-period mean) — the initialisation terms of ours;
- zero velocity of each foot sensor at stance instants: ``PriorFactorVector(V_k, 0, 0.02 m/s)``;
- GNSS position with lever arm (thesis 3.4): GTSAM's ``GPSFactorArm`` on the antenna sensor's
  pose, with the fix moved to the processing instant by ``dt`` times the receiver's velocity
  (ours has the ``dt v_ant`` term in the residual, 3.5); GNSS velocity: ``PriorFactorVector`` on
  V with the lever-arm velocity ``R (omega x l_S)`` taken at the initial orientation;
- joints (eq. 2.6, SPEC section 3): per joint and instant a point J in L and two
  ``ReferenceFrameFactor``s mapping each adjacent sensor's body-fixed joint centre a (from the
  mounts and ``BodyDimensions.joint_offsets``) to J, sigma ``joint_sigma_m / sqrt(2)`` each, so
  the gap ``p_m + R_m a_m - p_n - R_n a_n`` has sigma ``joint_sigma_m`` (default 1e-4 m, tight:
  the factor-graph stand-in for our hard constraints); the body-fixed points are variables
  pinned by 1e-7 m priors (GTSAM has no wrapped factor with a constant body point and a
  variable world point);
- knee hinges (eq. 2.7): a second point pair ``HINGE_AXIS_M`` along the knee axis, sigma
  ``HINGE_AXIS_M sin 3 deg`` (ours' penalty sigma): its gap's transverse part is the eq. 2.7
  residual to first order.
With ``factors="custom"`` the joints, hinges and GNSS terms are Python CustomFactors with ours'
exact residuals instead (``lever_point_factor``, ``hinge_factor``, ``gnss_position_factor``,
``gnss_velocity_factor``), slow in GTSAM 4.3's optimizers (``PeerConfig``).
Not in the graph (ours has it by default): the soft hip ab/adduction and rotation prior.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import gtsam
from gtsam import symbol

from gnssmocap.errors import InputError
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.estimator.estimate import (
    Estimate,
    antenna_lever_arm,
    build_outputs,
    file_sha256,
    initial_priors,
    preprocess_config,
    resolve_sensor_set,
)
from gnssmocap.estimator.increments import stream_offset_s
from gnssmocap.estimator.initial_guess import initial_guess
from gnssmocap.estimator.layout import Layout
from gnssmocap.estimator.preprocess import preprocess
from gnssmocap.estimator.problem import make_spec
from gnssmocap.estimator.solve import SolveStats
from gnssmocap.io.session import Session
from gnssmocap.models.body import HINGE_N1, HINGE_N2, HINGE_N3, BodyDimensions
from gnssmocap.models.rotations import matrix_to_quat, quat_to_matrix, skew

SOLVER_NAME = "gtsam_lm"
#: distance (m) of the second body point on the knee axis that stands in for the hinge (eq. 2.7)
HINGE_AXIS_M = 1.0
#: prior pinning the body-fixed points of the built-in joint factors (constants, m)
CONSTANT_POINT_NOISE = gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)
FACTOR_SETS = ("builtin", "custom")


@dataclass(frozen=True)
class PeerConfig:
    """Settings of the GTSAM graph that ours has no counterpart for (the rest is ``EstimatorConfig``).

    joint_sigma_m: isotropic sigma (m) of the joint factors; small = tight (ours: hard constraint).
    hinge: add the knee hinge factors (eq. 2.7, ours' default penalty).
    acc_bias_rw: accelerometer bias random walk (m/s^2/sqrt(s)); ours keeps the bias constant.
    max_iterations, relative_error_tol, absolute_error_tol: Levenberg-Marquardt stopping rules.
    factors: ``builtin`` (default: GTSAM's C++ factors only, see the module docstring) or
        ``custom`` (the Python CustomFactors for joints, hinges and GNSS: the literal graph, but
        GTSAM 4.3's optimizers pay O(number of values) per CustomFactor call, so it is only
        affordable on short sessions).
    """

    joint_sigma_m: float = 1e-4
    hinge: bool = True
    acc_bias_rw: float = 1e-4
    max_iterations: int = 100
    relative_error_tol: float = 1e-6
    absolute_error_tol: float = 1e-6
    factors: str = "builtin"

    def __post_init__(self) -> None:
        if self.factors not in FACTOR_SETS:
            raise InputError(f"must be one of {FACTOR_SETS}, got {self.factors!r}", field="peer.factors")
        for name in ("joint_sigma_m", "acc_bias_rw", "relative_error_tol", "absolute_error_tol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"must be a positive number, got {v!r}", field=f"peer.{name}")
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise InputError(f"must be a positive integer, got {self.max_iterations!r}", field="peer.max_iterations")


# --------------------------------------------------------------------------------- keys
def _keys(sensors: tuple[str, ...]):
    """Key functions X(s, k), V(s, k), B(s, k): one symbol character per kind, index s * 10^6 + k."""
    idx = {s: i for i, s in enumerate(sensors)}
    X = lambda s, k: symbol("x", idx[s] * 1_000_000 + k)  # noqa: E731
    V = lambda s, k: symbol("v", idx[s] * 1_000_000 + k)  # noqa: E731
    B = lambda s, k: symbol("b", idx[s] * 1_000_000 + k)  # noqa: E731
    return X, V, B


def _point_keys(joint_index: int, point_index: int, k: int) -> tuple[int, int, int]:
    """Keys of the built-in joint factors' points at instant k: the common point in L (j) and the
    body-fixed points of the parent (m) and child (n) sensor. point_index 0: the joint centre,
    1: the knee-axis point."""
    i = (2 * joint_index + point_index) * 1_000_000 + k
    return symbol("j", i), symbol("m", i), symbol("n", i)


# ------------------------------------------------------------------------- custom factors
# Pose3 tangent (GTSAM): xi = [omega (body), nu (body)], retract X Exp(xi): R -> R Exp(omega),
# t -> t + R nu to first order. Hence d(R a)/d omega = -R [a]x and d t / d nu = R.


def lever_point_factor(key_m: int, key_n: int, a_m: np.ndarray, a_n: np.ndarray, sigma_m: float) -> gtsam.CustomFactor:
    """Joint c_bio (eq. 2.6) between two sensor poses: ``e = t_m + R_m a_m - t_n - R_n a_n`` (m, L).

    ``a_m``, ``a_n``: the joint centre in each sensor's frame (m). Isotropic ``sigma_m``.
    """
    a_m = np.asarray(a_m, float).copy()
    a_n = np.asarray(a_n, float).copy()

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        Xm = v.atPose3(this.keys()[0])
        Xn = v.atPose3(this.keys()[1])
        Rm, Rn = Xm.rotation().matrix(), Xn.rotation().matrix()
        e = Xm.translation() + Rm @ a_m - Xn.translation() - Rn @ a_n
        if H is not None:
            H[0] = np.hstack([-Rm @ skew(a_m), Rm])
            H[1] = np.hstack([Rn @ skew(a_n), -Rn])
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma_m), [key_m, key_n], err)


def hinge_factor(key_m: int, key_n: int, R_BS_m: np.ndarray, R_BS_n: np.ndarray, sigma: float) -> gtsam.CustomFactor:
    """Knee hinge (eq. 2.7): ``e = [n1^T; n3^T] R_Bm^T R_Bn n2`` with ``R_B = R_LS R_BS^T``.

    With ``C = R_BS^T`` and ``w = C_n n2`` (the hinge axis in sensor n's frame):
    ``u = C_m^T R_m^T R_n w``, ``de/d omega_m = P C_m^T [R_m^T R_n w]x``,
    ``de/d omega_n = -P C_m^T R_m^T R_n [w]x``, ``P = [n1^T; n3^T]``.
    """
    Cm_T = np.asarray(R_BS_m, float)  # C_m^T = R_BS,m
    w = np.asarray(R_BS_n, float).T @ np.asarray(HINGE_N2, float)
    P = np.vstack([HINGE_N1, HINGE_N3]).astype(float)
    Z = np.zeros((2, 3))

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        Rm = v.atPose3(this.keys()[0]).rotation().matrix()
        Rn = v.atPose3(this.keys()[1]).rotation().matrix()
        b = Rm.T @ (Rn @ w)
        e = P @ (Cm_T @ b)
        if H is not None:
            H[0] = np.hstack([P @ Cm_T @ skew(b), Z])
            H[1] = np.hstack([-P @ Cm_T @ Rm.T @ Rn @ skew(w), Z])
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2, sigma), [key_m, key_n], err)


def gnss_position_factor(
    key_x: int, key_v: int, y_L: np.ndarray, l_S: np.ndarray, omega_S: np.ndarray, dt_s: float,
    sigma_hor_m: float, sigma_vert_m: float,
) -> gtsam.CustomFactor:
    """GNSS fix with lever arm and timing (thesis 3.4, 3.5), as ours' ``gnss_position_residual``.

    ``e = t + R l_S + dt (v + R (omega_S x l_S)) - y_L`` (m, L); ``omega_S`` the measured rate
    minus the gyro-bias linearisation point (rad/s); sigmas (hor, hor, vert).
    """
    y_L = np.asarray(y_L, float).copy()
    l_S = np.asarray(l_S, float).copy()
    c = l_S + dt_s * np.cross(np.asarray(omega_S, float), l_S)  # R c is the antenna offset at the epoch

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        X = v.atPose3(this.keys()[0])
        vel = v.atVector(this.keys()[1])
        R = X.rotation().matrix()
        e = X.translation() + R @ c + dt_s * vel - y_L
        if H is not None:
            H[0] = np.hstack([-R @ skew(c), R])
            H[1] = dt_s * np.eye(3)
        return e

    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_hor_m, sigma_hor_m, sigma_vert_m]))
    return gtsam.CustomFactor(noise, [key_x, key_v], err)


def gnss_velocity_factor(
    key_x: int, key_v: int, y_v_L: np.ndarray, l_S: np.ndarray, omega_S: np.ndarray, sigma_speed_mps: float
) -> gtsam.CustomFactor:
    """GNSS velocity with lever arm (thesis 3.4): ``e = v + R (omega_S x l_S) - y_v`` (m/s, L).

    ``omega_S``: measured rate minus the gyro-bias linearisation point (ours uses the bias
    state; the difference is |db_w| |l_S|, mm/s).
    """
    y_v_L = np.asarray(y_v_L, float).copy()
    u = np.cross(np.asarray(omega_S, float), np.asarray(l_S, float))
    Z = np.zeros((3, 3))

    def err(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        R = v.atPose3(this.keys()[0]).rotation().matrix()
        e = v.atVector(this.keys()[1]) + R @ u - y_v_L
        if H is not None:
            H[0] = np.hstack([-R @ skew(u), Z])
            H[1] = np.eye(3)
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, sigma_speed_mps), [key_x, key_v], err)


# ------------------------------------------------------------------------- preintegration
def preintegration_params(cfg: EstimatorConfig, T_s: float, g_mps2: float, acc_bias_rw: float):
    """``PreintegrationCombinedParams`` (ENU, gravity -g z) matched to our per-step sigmas.

    Per step T: gyro density sigma_q / sqrt(T) (rad/s/sqrt(Hz)), accelerometer sigma_v / sqrt(T)
    (m/s^2/sqrt(Hz)); the accelerometer already gives sigma_v T / sqrt(3) of position per step,
    the integration covariance adds the rest of sigma_p (m^2 / s). Gyro bias random walk as
    ours (rad/s/sqrt(s)); accelerometer bias random walk ``acc_bias_rw``.
    """
    sig = cfg.sigmas.for_step(T_s)
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(g_mps2)
    I3 = np.eye(3)
    p.setGyroscopeCovariance(sig.dyn_q_rad**2 / T_s * I3)
    p.setAccelerometerCovariance(sig.dyn_v_mps**2 / T_s * I3)
    rest = max(sig.dyn_p_m**2 - (sig.dyn_v_mps * T_s) ** 2 / 3.0, 0.1 * sig.dyn_p_m**2)
    p.setIntegrationCovariance(rest / T_s * I3)
    p.setBiasOmegaCovariance((sig.gyro_bias_walk_radps**2 / T_s) * I3)
    p.setBiasAccCovariance(acc_bias_rw**2 * I3)
    return p


def midpoint_samples(t_samples: np.ndarray, y: np.ndarray, t_grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-intervals of ``[t_0, t_K]`` split at samples and instants, with midpoint values.

    Returns (interval index k (M,), dt (M,) s, y_mid (M, d)): ``y`` linearly interpolated at
    each sub-interval's midpoint (= the mean of its end values), ready for
    ``integrateMeasurement``.
    """
    inside = (t_samples > t_grid[0]) & (t_samples < t_grid[-1])
    brk = np.union1d(t_grid, t_samples[inside])
    dt = np.diff(brk)
    keep = dt > 1e-12
    mid = 0.5 * (brk[:-1] + brk[1:])[keep]
    dt = dt[keep]
    k = np.clip(np.searchsorted(t_grid, mid, side="right") - 1, 0, len(t_grid) - 2)
    y_mid = np.column_stack([np.interp(mid, t_samples, y[:, i]) for i in range(y.shape[1])])
    return k, dt, y_mid


def preintegrate(session: Session, sensor: str, t_grid: np.ndarray, params, bias_hat) -> list:
    """One ``PreintegratedCombinedMeasurements`` per interval of ``t_grid`` from the raw samples."""
    s = session.imus[sensor]
    t = np.asarray(s.t_s, float) + stream_offset_s(session, s)
    k, dt, y = midpoint_samples(t, np.hstack([np.asarray(s.acc_S, float), np.asarray(s.gyr_S, float)]), t_grid)
    pims = [gtsam.PreintegratedCombinedMeasurements(params, bias_hat) for _ in range(len(t_grid) - 1)]
    for kk, d, row in zip(k.tolist(), dt.tolist(), y):
        pims[kk].integrateMeasurement(row[:3], row[3:], d)
    return pims


# ---------------------------------------------------------------------------------- graph
def _pose_prior_noise(R_LS: np.ndarray, sig_rot_L: np.ndarray, sig_pos_L: np.ndarray):
    """Gaussian on the Pose3 tangent (body frame) for sigmas given about L's axes."""
    cov = np.zeros((6, 6))
    cov[:3, :3] = R_LS.T @ np.diag(np.square(sig_rot_L)) @ R_LS
    cov[3:, 3:] = R_LS.T @ np.diag(np.square(sig_pos_L)) @ R_LS
    return gtsam.noiseModel.Gaussian.Covariance(cov)


@dataclass
class Graph:
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    n_factors_by_kind: dict[str, int]
    layout: Layout
    spec: object
    keys: tuple


def build_graph(session: Session, pre, cfg: EstimatorConfig, peer: PeerConfig, dims: BodyDimensions,
                sensor_segments: dict[str, str], chain: str) -> Graph:
    """The factor graph of the module docstring, with ours' initial guess as initial values."""
    has_gnss = pre.gnss is not None and len(pre.gnss.k) > 0
    antenna_segment = session.gnss.antenna_segment if session.gnss is not None else None
    spec = make_spec(sensor_segments, chain, len(pre.t_s), cfg, has_gnss, antenna_segment)
    layout = Layout(spec.sensors, spec.n_inst)
    l_S = antenna_lever_arm(session, pre, spec, cfg)
    priors, p_root0 = initial_priors(pre, spec, cfg, l_S)
    use_gnss = spec.terms.gnss_position and has_gnss
    x0 = layout.unpack(initial_guess(pre, spec, layout, dims, p_root0, l_S, use_gnss))

    X, V, B = _keys(spec.sensors)
    n = spec.n_inst
    sig = cfg.sigmas.for_step(pre.T_s)
    params = preintegration_params(cfg, pre.T_s, pre.reference.gravity_mps2, peer.acc_bias_rw)
    G = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    count: dict[str, int] = {}

    def add(kind: str, f) -> None:
        G.add(f)
        count[kind] = count.get(kind, 0) + 1

    for s in spec.sensors:
        inc = pre.increments[s]
        bias_hat = gtsam.imuBias.ConstantBias(np.asarray(inc.ba_lin, float), np.asarray(inc.bw_lin, float))
        for k in range(n):
            Rk = quat_to_matrix(x0[s]["q"][k])
            vals.insert(X(s, k), gtsam.Pose3(gtsam.Rot3(Rk), x0[s]["p"][k]))
            vals.insert(V(s, k), np.asarray(x0[s]["v"][k], float))
            vals.insert(B(s, k), gtsam.imuBias.ConstantBias(np.asarray(x0[s]["ba"], float), np.asarray(x0[s]["bw"][k], float)))
        for k, pim in enumerate(preintegrate(session, s, pre.t_s, params, bias_hat)):
            add("imu", gtsam.CombinedImuFactor(X(s, k), V(s, k), X(s, k + 1), V(s, k + 1), B(s, k), B(s, k + 1), pim))
        # initialisation priors (eq. 2.21)
        R0 = quat_to_matrix(pre.q_LS0[s])
        if s in priors["p"]:
            p0, sig_p = priors["p"][s]
        else:
            p0, sig_p = x0[s]["p"][0], np.full(3, 1e3)  # position free: tied by the joints
        add("prior", gtsam.PriorFactorPose3(X(s, 0), gtsam.Pose3(gtsam.Rot3(R0), np.asarray(p0, float)),
                                            _pose_prior_noise(R0, sig.orientation_prior_rad, np.asarray(sig_p, float))))
        add("prior", gtsam.PriorFactorVector(V(s, 0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, cfg.sigmas.init_vel_mps)))
        bias_sig = np.r_[np.full(3, sig.acc_bias_prior_mps2), np.full(3, math.radians(cfg.sigmas.gyro_bias_init_dps))]
        add("prior", gtsam.PriorFactorConstantBias(B(s, 0), bias_hat, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)))
    # zero velocity in stance
    if spec.terms.contacts:
        zv = gtsam.noiseModel.Isotropic.Sigma(3, sig.zero_velocity_mps)
        for s in spec.feet:
            st = pre.stance.get(s)
            for k in np.flatnonzero(st) if st is not None else ():
                add("zero_velocity", gtsam.PriorFactorVector(V(s, int(k)), np.zeros(3), zv))
    # GNSS
    a = spec.antenna_sensor
    if a is not None and has_gnss:
        g = pre.gnss
        omega = pre.increments[a].omega_S - pre.increments[a].bw_lin
        for i, k in enumerate(np.asarray(g.k).tolist()):
            dt = float(g.dt_s[i])
            if peer.factors == "custom":
                if spec.terms.gnss_position:
                    add("gnss_position", gnss_position_factor(X(a, k), V(a, k), g.p_L[i], l_S, omega[k], dt,
                                                              float(g.sigma_hor_m[i]), float(g.sigma_vert_m[i])))
                if spec.terms.gnss_velocity and g.vel_valid[i]:
                    add("gnss_velocity", gnss_velocity_factor(X(a, k), V(a, k), g.v_L[i], l_S, omega[k],
                                                              float(g.sigma_speed_mps[i])))
                continue
            # built-in factors: the lever-arm velocity R (omega x l_S) and the timing term dt v_ant
            # are taken at the initial values (ours' initial guess) and moved into the measurements
            R0 = quat_to_matrix(x0[a]["q"][k])
            v_lever = R0 @ np.cross(omega[k], l_S)
            v_ant = g.v_L[i] if g.vel_valid[i] else x0[a]["v"][k] + v_lever
            if spec.terms.gnss_position:
                noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([g.sigma_hor_m[i], g.sigma_hor_m[i], g.sigma_vert_m[i]], float))
                add("gnss_position", gtsam.GPSFactorArm(X(a, k), np.asarray(g.p_L[i] - dt * v_ant, float), l_S, noise))
            if spec.terms.gnss_velocity and g.vel_valid[i]:
                add("gnss_velocity", gtsam.PriorFactorVector(V(a, k), np.asarray(g.v_L[i] - v_lever, float),
                                                             gtsam.noiseModel.Isotropic.Sigma(3, float(g.sigma_speed_mps[i]))))
    # joints and hinges
    if spec.terms.joints != "off":
        offs = dims.joint_offsets()
        hinge = peer.hinge and spec.terms.hinge == "penalty"
        for ji, j in enumerate(spec.joints):
            mp, mc = pre.mounts[j.parent], pre.mounts[j.child]
            C_m, C_n = quat_to_matrix(mp.q_BS).T, quat_to_matrix(mc.q_BS).T  # segment -> sensor frame
            a_m = C_m @ (offs[j.name] - mp.r_B_m)
            a_n = C_n @ (np.zeros(3) - mc.r_B_m)
            if peer.factors == "custom":
                for k in range(n):
                    add("joint", lever_point_factor(X(j.parent, k), X(j.child, k), a_m, a_n, peer.joint_sigma_m))
                    if hinge and j.hinge:
                        add("hinge", hinge_factor(X(j.parent, k), X(j.child, k), C_m.T, C_n.T, sig.hinge))
                continue
            points = [("joint", a_m, a_n, peer.joint_sigma_m)]
            if hinge and j.hinge:
                # a second pair of body points HINGE_AXIS_M along the hinge axis n2: their gap is
                # HINGE_AXIS_M (R_Bm n2 - R_Bn n2) + c_bio, whose transverse part is the eq. 2.7 residual
                n2 = np.asarray(HINGE_N2, float) * HINGE_AXIS_M
                points.append(("hinge", a_m + C_m @ n2, a_n + C_n @ n2, HINGE_AXIS_M * sig.hinge))
            for pi, (kind, b_m, b_n, sigma) in enumerate(points):
                noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma / math.sqrt(2.0))
                for k in range(n):
                    kJ, kam, kan = _point_keys(ji, pi, k)
                    Xm = vals.atPose3(X(j.parent, k))
                    vals.insert(kJ, Xm.transformFrom(b_m))
                    vals.insert(kam, b_m)
                    vals.insert(kan, b_n)
                    add(kind, gtsam.PriorFactorPoint3(kam, b_m, CONSTANT_POINT_NOISE))
                    add(kind, gtsam.PriorFactorPoint3(kan, b_n, CONSTANT_POINT_NOISE))
                    # ReferenceFrameFactor(global, trans, local): error = trans * global - local
                    add(kind, gtsam.ReferenceFrameFactorPoint3Pose3(kam, X(j.parent, k), kJ, noise))
                    add(kind, gtsam.ReferenceFrameFactorPoint3Pose3(kan, X(j.child, k), kJ, noise))
    return Graph(G, vals, count, layout, spec, (X, V, B))


def solve(g: Graph, peer: PeerConfig) -> tuple[gtsam.Values, dict]:
    """Batch Levenberg-Marquardt (multifrontal Cholesky, COLAMD ordering)."""
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(peer.max_iterations)
    lm.setRelativeErrorTol(peer.relative_error_tol)
    lm.setAbsoluteErrorTol(peer.absolute_error_tol)
    if os.environ.get("GTSAM_PEER_VERBOSE"):
        lm.setVerbosityLM("SUMMARY")
    err0 = g.graph.error(g.values)
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(g.graph, g.values, lm)
    result = opt.optimize()
    solve_s = time.perf_counter() - t0
    err1 = g.graph.error(result)
    it = int(opt.iterations())
    info = {"iterations": it, "error_initial": float(err0), "error_final": float(err1), "solve_s": solve_s,
            "converged": bool(it < peer.max_iterations and math.isfinite(err1))}
    return result, info


def to_estimate(session: Session, pre, cfg: EstimatorConfig, dims, set_name, sensor_segments, g: Graph,
                result: gtsam.Values, info: dict, build_s: float, wall_s: float, peer: PeerConfig) -> Estimate:
    """The solution as a gnssmocap ``Estimate`` (segments and joint gaps as ours computes them)."""
    X, V, B = g.keys
    n = g.spec.n_inst
    states = {}
    for s in g.spec.sensors:
        poses = [result.atPose3(X(s, k)) for k in range(n)]
        biases = [result.atConstantBias(B(s, k)) for k in range(n)]
        states[s] = {
            "p": np.array([P.translation() for P in poses]),
            "v": np.array([result.atVector(V(s, k)) for k in range(n)]),
            "q": matrix_to_quat(np.array([P.rotation().matrix() for P in poses])),
            "bw": np.array([b.gyroscope() for b in biases]),
            # ours has one constant accelerometer bias: report the mean of the (nearly constant) states
            "ba": np.mean([b.accelerometer() for b in biases], axis=0),
        }
    x = g.layout.pack(states)
    sensors, segments, gaps = build_outputs(g.layout, x, pre.mounts, sensor_segments, dims, g.spec)
    status = "converged" if info["converged"] else "max_iterations"
    stats = SolveStats(
        status=f"LM {status}", converged=info["converged"], iterations=info["iterations"], wall_s=wall_s,
        t_function_s=float("nan"), t_linear_algebra_s=float("nan"), cost=info["error_final"], cost_by_term={},
        max_violation=float(np.max(gaps)) if len(gaps) else 0.0, n_x=int(result.dim()), n_g=0, build_s=build_s,
        extra={"peer": "gtsam", "gtsam_version": _gtsam_version(), "factors": g.n_factors_by_kind,
               "peer_config": dataclasses.asdict(peer), **info},
    )
    est = Estimate(
        solver=SOLVER_NAME, t_s=pre.t_s.copy(), sensors=sensors, segments=segments, sensor_segments=dict(sensor_segments),
        config=cfg, stats=stats, reference=pre.reference, dims=dims, sensor_set=set_name, joint_gap_m=gaps,
        stance={k: v.copy() for k, v in pre.stance.items()},
        gnss_k=None if pre.gnss is None else np.asarray(pre.gnss.k).copy(),
        log=list(pre.log) + [f"GTSAM {_gtsam_version()} LM: {info['iterations']} iterations, error "
                             f"{info['error_initial']:.4g} -> {info['error_final']:.4g}, factors {g.n_factors_by_kind}"],
    )
    if session.source_path:
        est.session_path = str(Path(session.source_path).resolve())
        est.session_sha256 = file_sha256(session.source_path)
    return est


def _gtsam_version() -> str:
    try:
        from importlib.metadata import version

        return version("gtsam")
    except Exception:  # noqa: BLE001 - a version string is informative only
        return "?"


def run_peer(session: Session, cfg: EstimatorConfig | None = None, peer: PeerConfig | None = None) -> Estimate:
    """Session -> Estimate with GTSAM (preprocessing exactly as ``gnssmocap estimate``)."""
    cfg = cfg or EstimatorConfig()
    peer = peer or PeerConfig()
    t0 = time.perf_counter()
    set_name, sensor_segments, chain = resolve_sensor_set(session, cfg.sensor_set)
    pre = preprocess(session, preprocess_config(cfg, sensor_segments))
    dims = BodyDimensions.from_height(session.subject.height_m, session.subject.segment_lengths_m or None)
    g = build_graph(session, pre, cfg, peer, dims, sensor_segments, chain)
    build_s = time.perf_counter() - t0
    result, info = solve(g, peer)
    return to_estimate(session, pre, cfg, dims, set_name, sensor_segments, g, result, info, build_s,
                       time.perf_counter() - t0, peer)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", help="session file (HDF5)")
    ap.add_argument("-o", "--output", required=True, help="result file to write (gnssmocap result format v1)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing result file")
    ap.add_argument("--joint-sigma", type=float, default=PeerConfig.joint_sigma_m, metavar="M",
                    help="sigma of the joint factors (m), default %(default)g")
    ap.add_argument("--no-hinge", action="store_true", help="leave out the knee hinge factors")
    ap.add_argument("--max-iterations", type=int, default=PeerConfig.max_iterations)
    ap.add_argument("--factors", choices=FACTOR_SETS, default=PeerConfig.factors,
                    help="GTSAM's C++ factors (default) or the Python CustomFactors (slow, see PeerConfig)")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    from gnssmocap import api

    try:
        peer = PeerConfig(joint_sigma_m=args.joint_sigma, hinge=not args.no_hinge, max_iterations=args.max_iterations,
                          factors=args.factors)
        if Path(args.output).exists() and not args.force:
            raise InputError("exists (use --force to overwrite)", file=args.output)
        session = api.load_session(args.session)
        est = run_peer(session, peer=peer)
        api.save_result(est, args.output, overwrite=True)
    except InputError as err:
        print(f"gtsam_peer: error: {err}", file=sys.stderr)
        return 2
    st = est.stats
    if not args.quiet:
        print(f"{SOLVER_NAME}: {st.iterations} LM iterations, error {st.extra['error_initial']:.4g} -> "
              f"{st.extra['error_final']:.4g}, build {st.build_s:.1f} s, solve {st.extra['solve_s']:.1f} s, "
              f"wall {st.wall_s:.1f} s, max joint gap {np.max(est.joint_gap_m):.2e} m -> {args.output}")
    return 0 if st.converged else 1


if __name__ == "__main__":
    sys.exit(main())
