"""Body calibration: segment lengths and sensor-to-segment rotations as constant unknowns.

What is estimated (``config.Calibrate``, smoother only; docs/calibration.md):

* lengths (``calibrate.lengths = on``): the constant extra ``body`` of the decision vector
  (``layout``), one entry per length in ``CALIBRATED_LENGTHS`` that a term of the problem
  uses: ``thigh`` (hip to knee, the knee joint's offset in the thigh), ``shank`` (knee to
  ankle) and ``hip_separation`` (the distance of the hip joint centres, the hip joints'
  offsets in the pelvis). They enter as ``r = r0 + A b`` (``residuals``, body calibration
  block): the joint offsets of eq. 2.6, the pelvis+feet leg bound, and the nominal sensor
  places that scale with their segment (thigh and shank sensors at mid-segment,
  ``body.default_sensor_placement``) when the mounts were calibrated rather than given.
  Ankle height and foot length enter no term of the problem, so they are not estimated (they
  are unobservable here and would stay at their prior).
  Prior per length: a measured value (the session's ``/subject/segment_lengths_m``) with
  ``sigmas.measured_length_m``, else Winter's ratio of the stature with the between-subject
  spread ``body.RATIO_SD`` as its sigma.
* mounts (``calibrate.mounts = on``): constant extras ``mount.<sensor>`` (3) and
  ``mount_r.<sensor>`` (3) per sensor whose mount enters a term (joints, hinge, hip range,
  leg bound): the rotation-vector correction phi of ``q_BS = exp(phi) ⊗ q_BS0`` (rad, segment
  frame) and the position correction dr of ``r_B_S = r0 + dr`` (m), q_BS0 / r0 the session's
  or the N-pose's mount; priors phi ~ N(0, sigmas.mount_calibration_deg^2) and dr ~ N(0,
  sigmas.placement_pos_m^2) per axis — eq. 2.5 as a prior instead of a constant. The axes no
  term observes (``UNOBSERVABLE_MOUNT_AXES``: the pelvis frame's pitch about the hip axis, a
  foot frame's rotation about the ankle) get the tight ``sigmas.mount_unobservable_deg``: they
  stay at the N-pose calibration. The antenna lever arm keeps the prior mount (a 3-deg pelvis
  mount error moves a 0.8 m lever arm by 4 cm, far below the GNSS noise).

Posterior sigma: the marginal covariance of these unknowns from the Gauss-Newton
approximation at the solution, the (x, x) block of the inverse of the KKT matrix
``[[J^T W J, G^T], [G, 0]]`` (J: the whitened cost residuals' Jacobian, W the robust weights,
G: the Jacobian of the equality constraints and of the inequalities active at the solution)
— the constrained Laplace approximation. Computed by an LDL^T factorisation of that
quasi-definite matrix (``kkt_marginal``).

The filter does not estimate them in its windows; with ``filter_calibrate_s = T`` a
calibrating smoother over the first T seconds does, and the filter uses its values from T on
(``filter_calibration``). Otherwise the filter uses the prior's values (a previous smoother's
result can be given as measured lengths and mounts of the session).
"""

from __future__ import annotations

import time

import numpy as np

from gnssmocap.models.body import RATIO_SD, RATIOS, BodyDimensions
from gnssmocap.models.rotations import quat_exp, quat_mul, quat_normalize

#: lengths that can be calibrated, in the order of the ``body`` vector
CALIBRATED_LENGTHS: tuple[str, ...] = ("thigh", "shank", "hip_separation")

#: joint -> (length, component of the offset, factor): the joint's offset in its parent is
#: ``factor * length`` along that axis (``BodyDimensions.joint_offsets``)
_JOINT_LENGTH = {
    "hip_l": ("hip_separation", 1, 0.5),
    "hip_r": ("hip_separation", 1, -0.5),
    "knee_l": ("thigh", 2, -1.0),
    "knee_r": ("thigh", 2, -1.0),
    "ankle_l": ("shank", 2, -1.0),
    "ankle_r": ("shank", 2, -1.0),
}
#: segment -> (length, component, factor) of its nominal sensor place (``default_sensor_placement``)
_PLACEMENT_LENGTH = {
    "upper_leg_l": ("thigh", 2, -0.5),
    "upper_leg_r": ("thigh", 2, -0.5),
    "lower_leg_l": ("shank", 2, -0.45),
    "lower_leg_r": ("shank", 2, -0.45),
}


#: segment -> the axes (of its frame) of a mount rotation that no term of the problem observes:
#: turning the pelvis frame about its y axis (the line through both hip centres) moves no joint,
#: and a foot frame turns freely about the ankle (a ball joint at its origin; the contact terms
#: use the foot sensor itself). Their corrections get the prior ``sigmas.mount_unobservable_deg``
#: (docs/calibration.md, observability).
UNOBSERVABLE_MOUNT_AXES: dict[str, tuple[int, ...]] = {"pelvis": (1,), "foot_l": (0, 1, 2), "foot_r": (0, 1, 2)}


def mount_prior_sigma(segment: str, sigmas) -> np.ndarray:
    """(3,) rad: the prior sigma of each axis of a mount correction on ``segment``."""
    sig = np.full(3, np.deg2rad(sigmas.mount_calibration_deg))
    sig[list(UNOBSERVABLE_MOUNT_AXES.get(segment, ()))] = np.deg2rad(sigmas.mount_unobservable_deg)
    return sig


def lengths_used(joints: tuple[str, ...], legs: bool) -> tuple[str, ...]:
    """The calibrated lengths that the problem's joints (names) or leg bounds use."""
    used = {_JOINT_LENGTH[j][0] for j in joints if j in _JOINT_LENGTH}
    if legs:
        used |= {"thigh", "shank", "hip_separation"}
    return tuple(k for k in CALIBRATED_LENGTHS if k in used)


def length_prior(dims: BodyDimensions, measured: dict | None, names: tuple[str, ...], sig_measured_m: float):
    """(b0 (nb,), sigma (nb,), source per name): the lengths' prior (module docstring)."""
    measured = measured or {}
    b0, sig, src = [], [], {}
    for k in names:
        b0.append(getattr(dims, f"{k}_m"))
        if k in measured:
            sig.append(sig_measured_m)
            src[k] = "measured"
        else:
            sig.append(RATIO_SD[k] * RATIOS[k] * dims.height_m)
            src[k] = "stature"
    return np.asarray(b0, float), np.asarray(sig, float), src


def _map(entry, names: tuple[str, ...]) -> np.ndarray:
    A = np.zeros((3, len(names)))
    if entry is not None and entry[0] in names:
        A[entry[1], names.index(entry[0])] = entry[2]
    return A


def joint_map(joint: str, names: tuple[str, ...]) -> np.ndarray:
    """A (3, nb): the joint's offset in its parent is ``r0 + A b``."""
    return _map(_JOINT_LENGTH.get(joint), names)


def placement_map(segment: str, names: tuple[str, ...], mounts_source: str) -> np.ndarray:
    """C (3, nb): the sensor's place on ``segment`` is ``r0 + C b`` (zero for given mounts)."""
    if mounts_source == "given":
        return np.zeros((3, len(names)))
    return _map(_PLACEMENT_LENGTH.get(segment), names)


def leg_map(names: tuple[str, ...]) -> np.ndarray:
    """a (nb,): the straight-leg hip-ankle length is ``L0 + a . b`` (thigh + shank)."""
    return np.array([1.0 if k in ("thigh", "shank") else 0.0 for k in names])


def corrected_q_BS(q_BS0: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """``exp(phi) ⊗ q_BS0`` (numpy; ``residuals.mount_corrected``)."""
    return quat_normalize(quat_mul(quat_exp(np.asarray(phi, float)), np.asarray(q_BS0, float)))


def posterior_covariance(nlp, x: np.ndarray, p: np.ndarray, idx: np.ndarray, lam_g: np.ndarray | None = None) -> np.ndarray:
    """Marginal covariance of the variables ``idx`` (module docstring), (len(idx), len(idx)).

    Builds J^T W J and G from every stage's residual Jacobian at x (``AssembledNLP.linearize``)
    and solves the sparse KKT system for the columns of ``idx``. An inequality row is active
    when it sits on its bound or (given the solver's multipliers ``lam_g``) its multiplier is
    nonzero.
    """
    import scipy.sparse as sps

    from gnssmocap.estimator.assembly import irls_weight

    n_x = nlp.n_x
    select = {s.name: np.arange(s.n_inst) for s in nlp.stages if s.kind in ("cost", "robust", "constraint")}
    h_r, h_c, h_v = [], [], []
    g_r, g_c, g_v = [], [], []
    g_off = 0
    for stage, vi, val, jac in nlp.linearize(x, p, select):
        m, n_out, n_z = jac.shape
        if stage.kind == "constraint":
            # equalities, and the inequalities active at x (an inactive bound constrains nothing)
            lb = np.broadcast_to(np.asarray(stage.lbg if stage.lbg is not None else 0.0, float), (n_out,))
            ub = np.broadcast_to(np.asarray(stage.ubg if stage.ubg is not None else 0.0, float), (n_out,))
            tol = 1e-6 * np.maximum(1.0, np.abs(val))
            active = (lb[None, :] == ub[None, :]) | (np.abs(val - lb[None, :]) <= tol) | (np.abs(val - ub[None, :]) <= tol)
            if lam_g is not None:  # or with a nonzero multiplier (an interior point stays just inside)
                r0, r1 = nlp.g_ranges[stage.name]
                lam = np.asarray(lam_g, float)[r0:r1].reshape(m, n_out)
                active |= np.abs(lam) > 1e-6
            mi, oi = np.nonzero(active)
            if len(mi):
                rows = g_off + np.arange(len(mi))
                g_r.append(np.repeat(rows, n_z))
                g_c.append(vi[mi].ravel())
                g_v.append(jac[mi, oi, :].ravel())
                g_off += len(mi)
            continue
        w = np.ones(m)
        if stage.kind == "robust":
            w = irls_weight(stage, val, p[stage.par_idx[:, -1]])
        JtJ = np.einsum("m,moi,moj->mij", w, jac, jac)
        h_r.append(np.broadcast_to(vi[:, :, None], JtJ.shape).ravel())
        h_c.append(np.broadcast_to(vi[:, None, :], JtJ.shape).ravel())
        h_v.append(JtJ.ravel())
    H = sps.coo_matrix((np.concatenate(h_v), (np.concatenate(h_r), np.concatenate(h_c))), shape=(n_x, n_x)).tocsc()
    H = H + _DELTA_H * sps.identity(n_x, format="csc")
    if g_v:
        G = sps.coo_matrix((np.concatenate(g_v), (np.concatenate(g_r), np.concatenate(g_c))), shape=(g_off, n_x)).tocsc()
        K = sps.bmat([[H, G.T], [G, -_DELTA_G * sps.identity(g_off)]], format="csc")
    else:
        K = H
    return kkt_marginal(K, np.asarray(idx))


#: regularisation of the KKT matrix (quasi-definite: H + d_H I, -d_G I on the constraints'
#: block); far below the whitened cost's curvature (>= 1 / prior sigma^2 on each unknown)
_DELTA_H = 1e-9
_DELTA_G = 1e-12
_REFINE = 2


def kkt_marginal(K, idx: np.ndarray) -> np.ndarray:
    """The (idx, idx) block of K^-1 for a symmetric quasi-definite K (sparse, CSC).

    An LDL^T factorisation with an approximate-minimum-degree ordering (``qdldl``: the KKT
    matrix is quasi-definite, so any symmetric ordering is stable). The constant unknowns
    couple to every instant; a fill-reducing symmetric ordering keeps them a bordered block
    (eliminated last), so the factor stays as sparse as the per-instant band. A general LU
    (SuperLU with a column ordering) filled that border in: minutes and gigabytes for an
    80-s walk instead of seconds.
    """
    import qdldl
    import scipy.sparse as sps

    idx = np.asarray(idx, dtype=np.int64)
    solver = qdldl.Solver(sps.triu(K, format="csc"), upper=True)
    C = np.empty((len(idx), len(idx)))
    e = np.zeros(K.shape[0])
    for j, i in enumerate(idx):
        e[i] = 1.0
        x = np.asarray(solver.solve(e))
        for _ in range(_REFINE):  # iterative refinement against K itself (the tiny -d_G pivots)
            x += np.asarray(solver.solve(e - K @ x))
        C[:, j] = x[idx]
        e[i] = 0.0
    return 0.5 * (C + C.T)


#: bound on each mount correction, in prior sigmas: the N-pose is trusted to within 5 sigma
#: (15 deg with the 3-deg prior). Without it an 80-s walk (seed 4) converged to a thigh and
#: shank both turned by 200 deg about their long axes: the knee hinge is the same line after a
#: half turn, so the far basin fits the data, with the knee flexion's sign reversed.
MOUNT_BOUND_SIGMAS = 5.0


def variable_bounds(problem, cfg) -> tuple[np.ndarray, np.ndarray] | None:
    """(lbx, ubx) for IPOPT: the mount corrections within ``MOUNT_BOUND_SIGMAS`` prior sigmas
    of the N-pose, every other variable free; None without calibrated mounts."""
    sp, L = problem.spec, problem.layout
    if not sp.calib_mounts:
        return None
    lbx = np.full(L.n_x, -np.inf)
    ubx = np.full(L.n_x, np.inf)
    for s in sp.calib_mounts:
        i = L.idx_extra(f"mount.{s}")
        b = MOUNT_BOUND_SIGMAS * mount_prior_sigma(sp.segments[s], cfg.sigmas)
        lbx[i], ubx[i] = -b, b
    return lbx, ubx


def initial_extras(problem, x0: np.ndarray, dims: BodyDimensions, cfg, measured: dict | None) -> np.ndarray:
    """x0 with the calibration unknowns at their prior (lengths b0, mount corrections 0)."""
    x0 = np.array(x0, dtype=float)
    if problem.spec.calib_lengths:
        b0, _, _ = problem.calibration_prior(dims, cfg, measured)
        x0[problem.layout.idx_extra("body")] = b0
    for s in problem.spec.calib_mounts:
        x0[problem.layout.idx_extra(f"mount.{s}")] = 0.0
    return x0


def apply(problem, x: np.ndarray, p: np.ndarray, pre, dims: BodyDimensions, cfg, measured: dict | None, lam_g=None):
    """The calibrated body and mounts at the solution x, and a report with their posterior sigmas.

    Returns (dims, mounts {sensor: SensorMount}, report). The report (JSON-able) has
    ``lengths``: {name: {"prior_m", "prior_sigma_m", "source", "estimate_m", "sigma_m"}} and
    ``mounts``: {sensor: {"correction_rad" (3,), "sigma_rad" (3,), "q_BS" (4,)}}.
    """
    from gnssmocap.io.session import SensorMount

    sp, L = problem.spec, problem.layout
    names = sp.calib_lengths
    idx = []
    if names:
        idx.append(L.idx_extra("body"))
    for s in sp.calib_mounts:
        idx.append(L.idx_extra(f"mount.{s}"))
    for s in sp.calib_mounts:
        idx.append(L.idx_extra(f"mount_r.{s}"))
    idx = np.concatenate(idx)
    t0 = time.perf_counter()
    try:
        cov = posterior_covariance(problem.nlp, x, p, idx, lam_g)
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except (RuntimeError, ValueError):  # a singular KKT matrix: report no sigma rather than fail the estimate
        sd = np.full(len(idx), np.nan)
    report: dict = {"lengths": {}, "mounts": {}, "posterior_s": time.perf_counter() - t0}
    nb = len(names)
    b = x[L.idx_extra("body")] if nb else np.zeros(0)
    if nb:
        b0, b_sig, src = problem.calibration_prior(dims, cfg, measured)
        for i, k in enumerate(names):
            report["lengths"][k] = {"prior_m": float(b0[i]), "prior_sigma_m": float(b_sig[i]), "source": src[k],
                                    "estimate_m": float(b[i]), "sigma_m": float(sd[i])}
        new_dims = dims.with_lengths(dict(zip(names, b)))
    else:
        b0 = np.zeros(0)
        new_dims = dims
    mounts = dict(pre.mounts)
    for s in sp.segments:
        C = placement_map(sp.segments[s], names, pre.mounts_source)
        m = pre.mounts[s]
        r = m.r_B_m + C @ (b - b0) if nb else m.r_B_m
        q = m.q_BS
        if s in sp.calib_mounts:
            j = nb + 3 * sp.calib_mounts.index(s)
            jr = j + 3 * len(sp.calib_mounts)
            phi = x[L.idx_extra(f"mount.{s}")]
            dr = x[L.idx_extra(f"mount_r.{s}")]
            q = corrected_q_BS(m.q_BS, phi)
            r = r + dr
            report["mounts"][s] = {"correction_rad": phi.tolist(), "sigma_rad": sd[j : j + 3].tolist(), "q_BS": q.tolist(),
                                   "prior_sigma_rad": mount_prior_sigma(sp.segments[s], cfg.sigmas).tolist(),
                                   "position_correction_m": dr.tolist(), "position_sigma_m": sd[jr : jr + 3].tolist(),
                                   "r_B_m": np.asarray(r, float).tolist()}
        mounts[s] = SensorMount(r_B_m=np.asarray(r, float), q_BS=np.asarray(q, float))
    return new_dims, mounts, report
