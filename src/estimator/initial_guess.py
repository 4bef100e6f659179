"""A good initial guess for the MAP problem.

Orientation: each sensor's strapdown from its initial alignment (increments already carry
the gyro-bias linearisation point from the still period). Position: the root (antenna) sensor
follows the GNSS track where GNSS is used (linear interpolation of the fixes, minus the lever
arm); otherwise a zero-velocity-aided strapdown of the feet (contacts on) or a plain strapdown.
The other sensors are placed by forward kinematics along the chain from the root, so the guess
satisfies the joint constraints up to the orientation drift. Velocities are central differences
of the positions; biases start at their linearisation points.

With ``inertial=True`` (``solver_options.initial_guess = "inertial"``) each sensor's positions
and velocities are then made consistent with its IMU increments: a linear least-squares smoother
per sensor (orientations held, biases at their linearisation points) fits the dynamics residuals
of eq. 2.4a-b at the problem's own sigmas and, for a foot with contacts on, zero velocity in
stance: the root's positions and velocities anchored to its kinematic track (``ANCHOR_ROOT_M``),
then the chain by forward kinematics from the refined root, each child's positions held there
(``ANCHOR_CHAIN_M = 0``: the joint constraints stay satisfied) and its velocities fitted. The
finite-difference velocities were what the IMU increments did not explain (80 s walk: initial
cost 1.2e8, 1.7e5 with this guess, optimum 7.4e4).
"""

from __future__ import annotations

import numpy as np

import scipy.sparse as sp
import scipy.sparse.linalg as spla

from gnssmocap.estimator.metrics import interp_rows
from gnssmocap.models.body import JOINTS, BodyDimensions
from gnssmocap.models.frames import GRAVITY_L
from gnssmocap.models.rotations import quat_conj, quat_exp, quat_mul, quat_normalize, quat_to_matrix, rot_z

#: forward-kinematics order (parents before children)
_FK_ORDER = ("hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")

#: anchor sigma (m) of the inertial refinement for the root sensor: its kinematic track is the
#: smoothed GNSS track (metres of correlated error) or the mean of the feet's zero-velocity
#: tracks (a pelvis sways ~0.1-0.3 m about it), so the IMU shapes it below a few seconds
ANCHOR_ROOT_M = 0.5
#: anchor sigma (m) for a sensor placed by forward kinematics; 0: its positions are held and
#: only its velocities fitted, so the guess keeps the joint constraints. Measured on the 80 s
#: walk (docs/solver.md): 0.01 m (joint gaps up to 3 cm at the start) took 21 first-pass
#: iterations and 0.03 m worse on a 30 s walk; holding them, 17 (kinematic guess: 27)
ANCHOR_CHAIN_M = 0.0


def propagate_orientation(q0: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """q_{k+1} = q_k ⊗ dq_k for all k (n = len(dq) + 1 quaternions)."""
    out = [quat_normalize(q0).tolist()]
    pw, px, py, pz = out[0]
    for qw, qx, qy, qz in np.asarray(dq, dtype=float).tolist():  # the Hamilton product of quat_mul, on floats
        pw, px, py, pz = (pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                          pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)
        out.append([pw, px, py, pz])
    return quat_normalize(np.array(out))


def strapdown_positions(
    q: np.ndarray, dv: np.ndarray, dp: np.ndarray, T: float, p0: np.ndarray, v0: np.ndarray, zupt: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Position/velocity by eq. 2.4 without noise; velocity reset to zero where ``zupt``."""
    n = len(q)
    p = np.empty((n, 3))
    v = np.empty((n, 3))
    p[0], v[0] = p0, v0
    R = quat_to_matrix(q)
    for k in range(n - 1):
        p[k + 1] = p[k] + T * v[k] + R[k] @ dp[k] + 0.5 * T * T * GRAVITY_L
        v[k + 1] = v[k] + R[k] @ dv[k] + T * GRAVITY_L
        if zupt is not None and zupt[k + 1]:
            v[k + 1] = 0.0
    return p, v


#: the feet's zero-velocity-aided track gives the root its track only where each foot comes to
#: rest at least this often (s); over a longer stretch the strapdown's error (~a t^2 / 2 from an
#: accelerometer bias a: 0.02 m/s^2 gives 6 m in 25 s) outgrows the smoothed GNSS track's few
#: metres. Walking and running feet rest every 0.5-1.5 s, a rider's only at a stop (tens of s to
#: an hour apart), so rides take the GNSS track where there is one
ZUPT_MAX_GAP_S = 10.0


def longest_unaided(stance: np.ndarray) -> int:
    """The longest run of instants without stance (from the first instant to the last included)."""
    st = np.asarray(stance, dtype=bool)
    edges = np.flatnonzero(np.diff(np.r_[True, st, True].astype(np.int8)))
    runs = edges[1::2] - edges[0::2]  # lengths of the False runs
    return int(runs.max()) if len(runs) else 0


def zupt_strapdown(q: np.ndarray, dv: np.ndarray, dp: np.ndarray, T: float, p0: np.ndarray,
                   stance: np.ndarray) -> np.ndarray:
    """A foot's zero-velocity-aided strapdown positions (n, 3) starting at ``p0``.

    The one velocity known without other data is zero in stance, so the integration starts at
    the first stance instant i0 (v = 0): forward from there with the velocity reset to zero in
    stance (``strapdown_positions``), and backward to instant 0 by the same equations inverted,
        v_k = v_{k+1} - R_k dv_k - T g_L,  p_k = p_{k+1} - T v_k - R_k dp_k - T^2/2 g_L,
    the track then shifted to start at ``p0``. A recording starts at rest (i0 = 0: the forward
    pass alone, as before); a window of the windowed smoother need not: started with v = 0 in
    the middle of a ride, the track would run ~5 m/s x the time to the next stance (tens to
    hundreds of metres at a bicycle's stop) off its course. ``stance`` must hold at least one
    instant (n,), dp / dv (n-1, 3) in S at t_k, T (s)."""
    i0 = int(np.flatnonzero(stance)[0])
    if i0 == 0:
        return strapdown_positions(q, dv, dp, T, np.asarray(p0, dtype=float), np.zeros(3), stance)[0]
    n = len(q)
    p = np.empty((n, 3))
    p[i0:], _ = strapdown_positions(q[i0:], dv[i0:], dp[i0:], T, np.zeros(3), np.zeros(3), stance[i0:])
    R = quat_to_matrix(q[:i0])
    v = np.zeros(3)
    for k in range(i0 - 1, -1, -1):
        v = v - R[k] @ dv[k] - T * GRAVITY_L
        p[k] = p[k + 1] - T * v - R[k] @ dp[k] - 0.5 * T * T * GRAVITY_L
    return p + (np.asarray(p0, dtype=float) - p[0])


def inertial_track(
    q: np.ndarray, dv: np.ndarray, dp: np.ndarray, T: float, anchor: np.ndarray, sig_anchor: float,
    sig_p: float, sig_v: float, zupt: np.ndarray | None = None, sig_zupt: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (n, 3) in L consistent with one sensor's IMU increments.

    Linear least squares over p_k, v_k (orientations ``q`` = q_LS held, biases at their
    linearisation points) of the dynamics residuals of eq. 2.4a-b in L,
        (p_{k+1} - p_k - T v_k - R_k dp_k - T^2/2 g_L) / sig_p,  (v_{k+1} - v_k - R_k dv_k - T g_L) / sig_v,
    plus (p_k - anchor_k) / sig_anchor at every instant and v_k / sig_zupt where ``zupt``;
    ``sig_anchor = 0`` holds p at the anchor and fits v alone.
    The sigmas are isotropic, so the three axes share one sparse normal matrix (unknowns ordered
    p_0, v_0, p_1, v_1, ...: bandwidth 2). dp, dv: (n-1, 3) in S at t_k; T (s).
    """
    n = len(anchor)
    if n < 2:
        return np.array(anchor, dtype=float), np.zeros((n, 3))
    R = quat_to_matrix(q[:-1])
    cp = np.einsum("kij,kj->ki", R, dp) + 0.5 * T * T * GRAVITY_L  # p_{k+1} - p_k - T v_k = cp_k
    cv = np.einsum("kij,kj->ki", R, dv) + T * GRAVITY_L  # v_{k+1} - v_k = cv_k
    m = n - 1
    k = np.arange(m)
    if sig_anchor == 0.0:  # positions held at the anchor: the velocities alone
        p = np.asarray(anchor, dtype=float)
        rows = [k, m + k, m + k]
        cols = [k, k + 1, k]
        vals = [np.full(m, -T / sig_p), np.full(m, 1.0 / sig_v), np.full(m, -1.0 / sig_v)]
        rhs = [(cp - (p[1:] - p[:-1])) / sig_p, cv / sig_v]
        if zupt is not None and np.any(zupt):
            kz = np.flatnonzero(zupt)
            rows.append(2 * m + np.arange(len(kz)))
            cols.append(kz)
            vals.append(np.full(len(kz), 1.0 / sig_zupt))
            rhs.append(np.zeros((len(kz), 3)))
        b = np.vstack(rhs)
        A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(len(b), n))
        return p, spla.splu((A.T @ A).tocsc()).solve(np.asarray(A.T @ b))
    ip, iv = 2 * k, 2 * k + 1
    # rows: m position steps, m velocity steps, n anchors, zero-velocity instants
    rows = [np.repeat(k, 3), np.repeat(m + k, 2)]
    cols = [np.column_stack([ip + 2, ip, iv]).ravel(), np.column_stack([iv + 2, iv]).ravel()]
    vals = [np.tile([1.0 / sig_p, -1.0 / sig_p, -T / sig_p], m), np.tile([1.0 / sig_v, -1.0 / sig_v], m)]
    rhs = [cp / sig_p, cv / sig_v]
    rows.append(2 * m + np.arange(n))
    cols.append(2 * np.arange(n))
    vals.append(np.full(n, 1.0 / sig_anchor))
    rhs.append(np.asarray(anchor, dtype=float) / sig_anchor)
    if zupt is not None and np.any(zupt):
        kz = np.flatnonzero(zupt)
        rows.append(2 * m + n + np.arange(len(kz)))
        cols.append(2 * kz + 1)
        vals.append(np.full(len(kz), 1.0 / sig_zupt))
        rhs.append(np.zeros((len(kz), 3)))
    b = np.vstack(rhs)
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(len(b), 2 * n))
    u = spla.splu((A.T @ A).tocsc()).solve(np.asarray(A.T @ b))
    return u[0::2], u[1::2]


def _fit_yaw_shift(a: np.ndarray, b: np.ndarray, min_extent_m: float = 5.0) -> tuple[float, np.ndarray]:
    """Rotation about the vertical and shift minimising sum ||Rz(yaw) a_k + shift - b_k||^2
    (horizontal Procrustes; vertical: mean offset). No rotation for tracks shorter than
    ``min_extent_m`` (the yaw would be fitted to noise)."""
    ca_, cb = a.mean(axis=0), b.mean(axis=0)
    A, B = a[:, :2] - ca_[:2], b[:, :2] - cb[:2]
    yaw = 0.0
    if np.ptp(a[:, :2], axis=0).max() >= min_extent_m:
        yaw = float(np.arctan2(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]), np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])))
    shift = cb - rot_z(yaw) @ ca_
    return yaw, shift


def smooth_track(t_fix: np.ndarray, p_fix: np.ndarray, t_out: np.ndarray, sigma_s: float = 1.0) -> np.ndarray:
    """A smooth position track through noisy fixes: linear interpolation at ``t_out``, then a
    Gaussian kernel of ``sigma_s`` (normalised at the ends), held constant outside the fixes.

    Interpolating raw fixes would make the initial velocities jump by sigma / 0.25 s at every
    epoch; against dynamics sigmas of millimetres that start costs IPOPT dozens of iterations.
    """
    t_fix = np.asarray(t_fix, dtype=float)
    p_fix = np.asarray(p_fix, dtype=float)
    tq = np.clip(t_out, t_fix[0], t_fix[-1])
    raw = interp_rows(tq, t_fix, p_fix)
    if len(t_out) < 3:
        return raw
    dt = float(np.median(np.diff(t_out)))
    half = min(int(np.ceil(3 * sigma_s / dt)), (len(t_out) - 1) // 2)  # "same" keeps the length
    w = np.exp(-0.5 * (np.arange(-half, half + 1) * dt / sigma_s) ** 2)
    norm = np.convolve(np.ones(len(t_out)), w, mode="same")
    return np.column_stack([np.convolve(raw[:, i], w, mode="same") / norm for i in range(3)])


def segment_from_sensor(p_S, q_LS, r_B_S, q_BS):
    q_LB = quat_normalize(quat_mul(q_LS, quat_conj(q_BS)))
    p_B = p_S - np.einsum("...ij,j->...i", quat_to_matrix(q_LB), r_B_S)
    return p_B, q_LB


def sensor_from_segment(p_B, q_LB, r_B_S, q_BS):
    q_LS = quat_normalize(quat_mul(q_LB, q_BS))
    p_S = p_B + np.einsum("...ij,j->...i", quat_to_matrix(q_LB), r_B_S)
    return p_S, q_LS


def initial_guess(
    pre,
    spec,
    layout,
    dims: BodyDimensions,
    p_root0: np.ndarray,
    l_S: np.ndarray,
    use_gnss: bool,
    k0: int = 0,
    inertial: bool = False,
    sigmas=None,
) -> np.ndarray:
    """The decision vector x0 for instants k0 .. k0 + n_inst - 1 (see module docstring).

    ``inertial``: refine the tracks with the IMU increments (module docstring); ``sigmas`` (the
    ``StepSigmas`` of the problem: ``dyn_p_m``, ``dyn_v_mps``, ``zero_velocity_mps``) then required."""
    if inertial and sigmas is None:
        raise ValueError("initial_guess(inertial=True) needs the problem's StepSigmas")
    n = spec.n_inst
    ks = np.arange(k0, k0 + n)
    T = pre.T_s
    sensors = spec.sensors
    seg_of = spec.segments
    sensor_of = {seg: s for s, seg in seg_of.items()}
    q = {}
    for s in sensors:
        inc = pre.increments[s]
        qa = propagate_orientation(pre.q_LS0[s], inc.dq[: ks[-1]] if ks[-1] > 0 else inc.dq[:0])
        q[s] = qa[ks]
    root = spec.antenna_sensor or sensor_of.get("pelvis", sensors[0])
    pos: dict[str, np.ndarray] = {}
    # --- root track -----------------------------------------------------------------------
    g = pre.gnss
    if use_gnss and g is not None and len(g.k) >= 2:
        t_fix = pre.t_s[g.k] + g.dt_s
        track = smooth_track(t_fix, g.p_L, pre.t_s[ks])
        pos[root] = track - np.einsum("kij,j->ki", quat_to_matrix(q[root]), l_S)
    feet_tracks: dict[str, np.ndarray] = {}
    # --- forward kinematics at k0 from the root's initial position -------------------------
    def fk(p_root: np.ndarray, k_local: np.ndarray) -> dict[str, np.ndarray]:
        out = {root: p_root}
        if spec.chain != "full" or seg_of.get(root) != "pelvis":
            return out
        seg_pose = {}
        m = pre.mounts[root]
        seg_pose["pelvis"] = segment_from_sensor(p_root, q[root][k_local], m.r_B_m, m.q_BS)
        offs = dims.joint_offsets()
        for j in _FK_ORDER:
            parent, child = JOINTS[j]
            if parent not in seg_pose or child not in sensor_of:
                continue
            pB, qB = seg_pose[parent]
            pc = pB + np.einsum("...ij,j->...i", quat_to_matrix(qB), offs[j])
            sc = sensor_of[child]
            mc = pre.mounts[sc]
            qc = quat_normalize(quat_mul(q[sc][k_local], quat_conj(mc.q_BS)))
            seg_pose[child] = (pc, qc)
            out[sc] = sensor_from_segment(pc, qc, mc.r_B_m, mc.q_BS)[0]
        return out

    feet = [s for s in spec.feet if s in pre.stance and pre.stance[s][ks].any()] if spec.terms.contacts else []
    if feet and root in pos and max(longest_unaided(pre.stance[s][ks]) for s in feet) * T > ZUPT_MAX_GAP_S:
        feet = []  # rests too rare (a ride's stops): the GNSS track is the better one
    if feet:
        # zero-velocity-aided strapdown of the feet: locally far more accurate than GNSS
        start = fk(np.asarray(p_root0, dtype=float), np.array([0]))
        start = {s: v.reshape(-1, 3)[0] for s, v in start.items()}
        for s in feet:
            inc = pre.increments[s]
            p0 = start.get(s, np.asarray(p_root0, dtype=float))
            feet_tracks[s] = zupt_strapdown(q[s], inc.dv[ks[:-1]], inc.dp[ks[:-1]], T, p0, pre.stance[s][ks])
        mean_feet = np.mean([feet_tracks[s] - feet_tracks[s][0] for s in feet], axis=0)
        zupt_root = np.asarray(p_root0, dtype=float) + mean_feet
        if root in pos:
            # pulled onto the GNSS track: the yaw and shift that best map the foot track onto it
            yaw, shift = _fit_yaw_shift(zupt_root, pos[root])
            Rz = rot_z(yaw)
            pos[root] = zupt_root @ Rz.T + shift
            qz = quat_exp(np.array([0.0, 0.0, yaw]))
            for s in sensors:
                q[s] = quat_normalize(quat_mul(qz, q[s]))
            for s in feet:
                feet_tracks[s] = feet_tracks[s] @ Rz.T + shift
        else:
            pos[root] = zupt_root
    if root not in pos:
        inc = pre.increments[root]
        pos[root], _ = strapdown_positions(q[root], inc.dv[ks[:-1]], inc.dp[ks[:-1]], T, p_root0, np.zeros(3))

    def refine(s: str, anchor: np.ndarray, sig_anchor: float) -> tuple[np.ndarray, np.ndarray]:
        inc = pre.increments[s]
        zupt = pre.stance[s][ks] if (spec.terms.contacts and s in spec.feet and s in pre.stance) else None
        return inertial_track(q[s], inc.dv[ks[:-1]], inc.dp[ks[:-1]], T, anchor, sig_anchor, sigmas.dyn_p_m,
                              sigmas.dyn_v_mps, zupt, sigmas.zero_velocity_mps)

    vel: dict[str, np.ndarray] = {}
    if inertial and n > 1:
        pos[root], vel[root] = refine(root, pos[root], ANCHOR_ROOT_M)
    # --- the other sensors -----------------------------------------------------------------
    chain_pos = fk(pos[root], np.arange(n))
    for s in sensors:
        if s in chain_pos:
            pos[s] = chain_pos[s]
        elif s in feet_tracks:
            pos[s] = feet_tracks[s]
        else:
            inc = pre.increments[s]
            p0 = pos[root][0]
            pos[s], _ = strapdown_positions(q[s], inc.dv[ks[:-1]], inc.dp[ks[:-1]], T, p0, np.zeros(3),
                                            pre.stance.get(s, None)[ks] if s in pre.stance else None)
    if inertial and n > 1:
        for s in sensors:
            if s != root:
                pos[s], vel[s] = refine(s, pos[s], ANCHOR_CHAIN_M if s in chain_pos else ANCHOR_ROOT_M)
    states = {}
    for s in sensors:
        p = pos[s]
        v = vel[s] if s in vel else (np.gradient(p, T, axis=0) if n > 1 else np.zeros((1, 3)))
        inc = pre.increments[s]
        states[s] = {
            "p": p,
            "v": v,
            "q": q[s],
            "bw": np.broadcast_to(inc.bw_lin, (n, 3)),
            "ba": np.asarray(inc.ba_lin, dtype=float),
        }
    return layout.pack(states)
