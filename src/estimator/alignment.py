"""Initialisation: still interval, initial orientation (accelerometer + magnetometer), mounts.

Initial orientation (SPEC section 4; the thesis uses the magnetometer for this only, 2.2.1):
over a still interval the mean specific force is f_S = R_SL (0, 0, g) (frames), so
u_S = f_S / |f_S| is the local vertical in S (roll and pitch). The mean magnetic field m_S,
with its vertical part removed, is magnetic north in S (tilt compensation). TRIAD with the
vertical as the primary vector then gives

    R_LS = [h_L, u_L x h_L, u_L] [h_S, u_S x h_S, u_S]^T,
    h_S = normalise(m_S - (m_S . u_S) u_S),   u_L = (0, 0, 1),

with h_L the horizontal direction of the reference field in L: ``(sin D, cos D, 0)`` for a
declination D (deg, east positive; default 0, as the simulator's field), or the horizontal part
of a given ``m_ref_L``. The field's inclination does not matter (only its horizontal direction
is used), so a wrong inclination costs nothing; a tilt error e does: the heading error is about
e tan(inclination), ~3 e at 72 deg. Without a magnetometer the heading is undetermined and the
smallest rotation that maps u_S onto u_L is returned.

Sensor-to-segment calibration (eq. 2.5) from the N-pose: standing with straight legs, every
segment frame B equals the subject's heading frame H (x forward, y left, z up), R_LB = R_z(psi).
Then q_BS = q_LB^* ⊗ q_LS per sensor. The heading psi is, by default, that of the mean
horizontal forward direction of all sensors (the sum of each sensor's forward axis
R_LS R_BS,nom^T e_x projected on the horizontal; random misalignments of the single sensors
average out, ~1/sqrt(7) of one sensor's); ``heading="pelvis"`` takes the pelvis sensor's
forward axis alone. The nominal rotation R_BS,nom is identity unless given (sensor axes
nominally along the segment's, as ``body.default_sensor_placement`` assumes). Positions r_B_S
are the nominal ones (``default_sensor_placement``): a static pose cannot observe them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.estimator.stance import StanceConfig, samples_to_instants, shoe_statistic
from gnssmocap.io.session import ImuStream, SensorMount, Session
from gnssmocap.models.body import BodyDimensions, default_sensor_placement
from gnssmocap.models.rotations import matrix_to_quat, quat_conj, quat_mul, quat_normalize, quat_to_matrix, rot_z

#: still-interval search grid (Hz): fine against the 1 s minimum, coarse against 240 Hz
_STILL_GRID_HZ = 100.0
#: the default cap (s) on the averaging interval: long enough to average noise, short against
#: the slow posture changes that a quiet stance contains
STILL_MAX_DURATION_S = 2.0
#: the default margin (s) kept from motion on either side of a still run
STILL_MARGIN_S = 0.25
#: "still" for the initial orientation: the SHOE statistic with the stance detector's
#: accelerometer limit (1 m/s^2: real accelerometers read |f| = g +- 0.5 m/s^2 at rest, e.g.
#: 10.27 m/s^2 on one Xsens MTw of the Voisard et al. data) but a gyroscope limit of 0.2 rad/s
#: (stance: 0.5): quiet standing sways at ~0.05 rad/s (measured on the same data), while a
#: sensor still turning at 0.3 rad/s must not be averaged into the initial orientation. Nor one
#: spinning about up: the stance detector's pivot test (``stance.pivot_gyr_radps``) is off here.
STILL_CONFIG = StanceConfig(sigma_gyr_radps=0.004, min_stance_s=0.0, pivot_gyr_radps=0.0)


def _samples_in(stream: ImuStream, t0: float, t1: float, t_offset_s: float) -> np.ndarray:
    t = np.asarray(stream.t_s, float) + t_offset_s
    m = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    if np.sum(m) < 3:
        raise InputError(
            f"fewer than 3 samples in the interval [{t0:.3f}, {t1:.3f}] s", field=f"/imu/{stream.name}/t_s"
        )
    return m


def horizontal_reference(m_ref_L: np.ndarray | None = None, declination_deg: float = 0.0) -> np.ndarray:
    """Unit horizontal direction h_L (ENU) of the reference magnetic field (module docstring)."""
    if m_ref_L is None:
        d = np.deg2rad(declination_deg)
        return np.array([np.sin(d), np.cos(d), 0.0])
    m = np.asarray(m_ref_L, float).reshape(3)
    h = np.array([m[0], m[1], 0.0])
    n = np.linalg.norm(h)
    if not n > 1e-9 * max(np.linalg.norm(m), 1e-300):
        raise InputError("the reference field has no horizontal component", field="m_ref_L")
    return h / n


def orientation_from_vectors(f_S: np.ndarray, m_S: np.ndarray | None, h_L: np.ndarray) -> np.ndarray:
    """q_LS from a mean specific force f_S (m/s^2) and a mean field m_S (any unit) by TRIAD."""
    f = np.asarray(f_S, float)
    nf = np.linalg.norm(f)
    if not nf > 0:
        raise InputError("the mean specific force is zero: no vertical to align to", field="acc_S")
    u_S = f / nf
    u_L = np.array([0.0, 0.0, 1.0])
    h_S = None
    if m_S is not None:
        m = np.asarray(m_S, float)
        mh = m - (m @ u_S) * u_S
        if np.linalg.norm(mh) > 1e-6 * max(np.linalg.norm(m), 1e-300):
            h_S = mh / np.linalg.norm(mh)
    if h_S is None:
        # Shortest arc u_S -> u_L (heading left undetermined).
        c = float(u_S @ u_L)
        axis = np.cross(u_S, u_L)
        if np.linalg.norm(axis) < 1e-12:
            return np.array([1.0, 0.0, 0.0, 0.0]) if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
        q = np.concatenate([[1.0 + c], axis])
        return quat_normalize(q)
    M_S = np.column_stack([h_S, np.cross(u_S, h_S), u_S])
    M_L = np.column_stack([h_L, np.cross(u_L, h_L), u_L])
    return matrix_to_quat(M_L @ M_S.T)


def initial_orientation(
    stream: ImuStream,
    t0: float,
    t1: float,
    m_ref_L: np.ndarray | None = None,
    declination_deg: float = 0.0,
    t_offset_s: float = 0.0,
) -> np.ndarray:
    """q_LS (4,) of a sensor that is still during [t0, t1] (session clock, s), module docstring.

    Accelerometer for roll/pitch, magnetometer (if the stream has one) for a tilt-compensated
    heading against ``m_ref_L`` (ENU, any unit) or, when that is None, magnetic north at
    ``declination_deg`` east of true north.
    """
    m = _samples_in(stream, t0, t1, t_offset_s)
    f_S = np.mean(np.asarray(stream.acc_S, float)[m], axis=0)
    m_S = None if stream.mag_S is None else np.mean(np.asarray(stream.mag_S, float)[m], axis=0)
    if m_S is not None and not np.all(np.isfinite(m_S)):
        m_S = None
    return orientation_from_vectors(f_S, m_S, horizontal_reference(m_ref_L, declination_deg))


def _as_stream_dict(streams) -> dict[str, ImuStream]:
    if isinstance(streams, ImuStream):
        return {streams.name: streams}
    if isinstance(streams, Mapping):
        return dict(streams)
    return {s.name: s for s in streams}


def still_mask(
    streams,
    cfg: StanceConfig | None = None,
    t_offsets: Mapping[str, float] | None = None,
    grid_hz: float = _STILL_GRID_HZ,
) -> tuple[np.ndarray, np.ndarray]:
    """(t_grid, still) on a ``grid_hz`` grid over the common span: every sensor still (SHOE)."""
    cfg = cfg or STILL_CONFIG
    sd = _as_stream_dict(streams)
    if not sd:
        raise InputError("no IMU streams to search for a still interval", field="/imu")
    offs = {n: float((t_offsets or {}).get(n, 0.0)) for n in sd}
    t0 = max(float(s.t_s[0]) + offs[n] for n, s in sd.items())
    t1 = min(float(s.t_s[-1]) + offs[n] for n, s in sd.items())
    if not t1 > t0:
        raise InputError("the IMU streams do not overlap in time", field="/imu")
    tg = t0 + np.arange(int(np.floor((t1 - t0) * grid_hz)) + 1) / grid_hz
    still = np.ones(len(tg), bool)
    for n, s in sd.items():
        W = cfg.window_samples(s.rate_hz)
        flags = shoe_statistic(s.acc_S, s.gyr_S, W, cfg) < cfg.gamma
        still &= samples_to_instants(np.asarray(s.t_s, float) + offs[n], flags, tg)
    return tg, still


def find_still_interval(
    streams,
    min_duration_s: float = 1.0,
    cfg: StanceConfig | None = None,
    t_offsets: Mapping[str, float] | None = None,
    max_duration_s: float | None = STILL_MAX_DURATION_S,
    t_from_s: float | None = None,
    margin_s: float = STILL_MARGIN_S,
) -> tuple[float, float]:
    """The first interval of at least ``min_duration_s`` where every sensor is still.

    streams: an ``ImuStream``, a sequence of them or a {name: stream} mapping; ``t_offsets``
    maps names onto session-clock offsets. "Still" is the SHOE statistic (``stance``) with
    ``cfg`` (default ``STILL_CONFIG``) below its threshold for every sensor; each still run is
    shrunk by ``margin_s`` at the ends where motion borders it (not at the ends of the data).
    Returns (t0, t1) on the session clock: the start of the first long-enough run and its end,
    capped at ``t0 + max_duration_s`` (None: no cap).
    ``t_from_s`` ignores everything before that time. InputError when there is none.
    """
    if not (np.isfinite(min_duration_s) and min_duration_s > 0):
        raise InputError(f"must be positive, got {min_duration_s!r}", field="min_still_s")
    tg, still = still_mask(streams, cfg, t_offsets)
    if t_from_s is not None:
        still &= tg >= t_from_s
    d = np.diff(np.r_[0, still.astype(np.int8), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    # A run's edges are where motion fades below the threshold: keep away from them.
    for a, b in zip(starts, ends):
        ta = tg[a] + (margin_s if a > 0 else 0.0)
        tb = tg[b - 1] - (margin_s if b < len(tg) else 0.0)
        if tb - ta + 1e-9 >= min_duration_s:
            if max_duration_s is not None:
                tb = min(tb, ta + max_duration_s)
            return float(ta), float(tb)
    raise InputError(
        f"no interval of {min_duration_s} s where all sensors are still (needed for the initial "
        "orientation); give the calibration interval or record a still period",
        field="/imu",
    )


def calibrate_mounts(
    session: Session,
    t0: float,
    t1: float,
    placement: Mapping[str, np.ndarray] | None = None,
    sensors: tuple[str, ...] | None = None,
    heading: str = "mean",
    nominal_q_BS: Mapping[str, np.ndarray] | None = None,
    m_ref_L: np.ndarray | None = None,
    declination_deg: float = 0.0,
) -> dict[str, SensorMount]:
    """Sensor-to-segment mounts (eq. 2.5) from an N-pose held during [t0, t1] (session clock).

    q_BS = R_z(psi)^T R_LS per sensor (module docstring); r_B_S from ``placement`` (per
    segment, default ``default_sensor_placement`` of the subject's dimensions). ``heading``:
    ``"mean"`` (mean horizontal forward direction of all sensors) or ``"pelvis"``.
    Returns {sensor name: SensorMount}.
    """
    from gnssmocap.estimator.increments import stream_offset_s

    if heading not in ("mean", "pelvis"):
        raise InputError(f"heading must be 'mean' or 'pelvis', got {heading!r}", field="calibration.heading")
    names = tuple(session.imus) if sensors is None else tuple(sensors)
    if placement is None:
        dims = BodyDimensions.from_height(session.subject.height_m, session.subject.segment_lengths_m)
        placement = default_sensor_placement(dims)
    q_LS = {}
    for n in names:
        s = session.imus[n]
        q_LS[n] = initial_orientation(s, t0, t1, m_ref_L, declination_deg, stream_offset_s(session, s))
    fwd = np.zeros(3)
    for n in names:
        if heading == "pelvis" and session.imus[n].segment != "pelvis":
            continue
        q_nom = np.array([1.0, 0, 0, 0]) if nominal_q_BS is None or n not in nominal_q_BS else np.asarray(nominal_q_BS[n], float)
        # forward axis of the segment as the sensor sees it: R_LB e_x with R_LB = R_LS R_BS^T
        R_LB = quat_to_matrix(q_LS[n]) @ quat_to_matrix(q_nom).T
        fwd += np.array([R_LB[0, 0], R_LB[1, 0], 0.0])
    if np.linalg.norm(fwd) < 1e-6:
        which = "the pelvis sensor" if heading == "pelvis" else "the sensors"
        raise InputError(f"no horizontal forward direction from {which} during the calibration pose", field="/calibration")
    psi = float(np.arctan2(fwd[1], fwd[0]))
    q_LB = matrix_to_quat(rot_z(psi))
    out = {}
    for n in names:
        seg = session.imus[n].segment
        if seg not in placement:
            raise InputError(f"no nominal placement for segment {seg!r}", field=f"/imu/{n}/segment")
        out[n] = SensorMount(r_B_m=np.asarray(placement[seg], float).copy(), q_BS=quat_normalize(quat_mul(quat_conj(q_LB), q_LS[n])))
    return out

