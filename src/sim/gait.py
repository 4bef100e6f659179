"""Walking and running: footstep schedule, foot trajectories and pelvis motion (as jets of t).

Timing
    A gait phase phi(t) = phi_0 + int f dt (f: stride frequency, Hz) drives both feet; the left
    foot has phase phi, the right phi + 1/2. A foot is *flat* (stationary on the ground, the
    contact flag) while its phase is in [n, n + beta] (beta: flat fraction of the cycle) and
    swings otherwise: the "swing" includes heel-off/toe-off and heel-strike/foot-flat, during
    which the foot rolls over its toe or heel but is not stationary. Before the walking start
    both feet stand in the N-pose footprints; the right foot lifts first (phi_0 = beta - 1/2).
    beta per gait: walking 0.30, running 0.20 (foot-flat intervals as zero-velocity detectors
    find them, e.g. Skog et al. 2010; rear-foot running has ~35 % contact of which ~half flat).
Footprints
    Stance n of a foot is placed under the pelvis at its mid-time: p = c(s_p(t_mid)) +- w/2 n
    (c: path, n: its left normal, w: step width), foot yaw = path heading +- toe-out; the
    initial footprints are under the hips (legs vertical) with the pelvis heading (N-pose).
Swing from footprint A to B over u in [0, 1] (u = normalised time)
    yaw(u)   = yaw_A + (yaw_B - yaw_A) S(u)
    pitch    theta(u) = theta_off B(u / u_t) - theta_on B((u - u_h)/(1 - u_h))   (toe-down > 0)
    ankle    p_xy = A + (B - A) G(u) + dx(theta) e(yaw),  z = h_a + g(theta) + c(u)
    with x_p = toe (theta >= 0) or heel (theta < 0) x-coordinate of the sole in the foot frame,
        g(theta)  = x_p sin(theta) - h_a (1 - cos(theta)),
        dx(theta) = x_p (1 - cos(theta)) + h_a sin(theta),
    which keep the sole's toe (heel) point fixed at height 0 while the foot pitches about it
    (toe and heel rockers), and the clearance c(u) = h B((u - u0)/(1 - u0 - u1)). S, B and the
    glide G (a steady forward pace between smooth ramps, so the foot does not reach the next
    footprint long before the pelvis arrives) are the C4 blends of ``blend``; the pitch bumps
    meet at u_t = u_h = 0.55 where both vanish to 5th order, so everything is C4 and the
    foot's velocity and angular rate vanish (with three more derivatives) at touch-down and
    lift-off. Running uses u0 = u1 = 0 (the feet leave the ground at once: flight phases);
    walking keeps the toe (heel) on the ground for the first 20 % (last 15 %) of the swing,
    so one foot always touches the ground (double support, no flight).
Rolling feet (option ``rolling``, default off)
    The forward glide G runs over the clearance window only, so while the toe (heel) is on the
    ground in the rockers it does not move: the foot rolls heel-strike -> foot-flat -> toe-off
    about a fixed contact point, and the rockers count as contact. The forefoot rocker pivots
    about the ball of the foot (the metatarsal heads, ``body.BALL_FRACTION``; x_p = ball
    instead of toe above), as a real foot does while its heel rises: its toes bend there and
    stay on the ground, which the rigid foot of the model cannot do (its toe point dips below
    the ground while it pitches about the ball; nothing uses that point's height). The flat
    foot rocks by STANCE_ROCK_DEG back on its heel (toe up) and returns, the residual rotation
    of a real foot in stance. Ground height (``paths.Climb``): footprints sit on the ground, the
    ankle moves from one footprint's height to the next within the clearance window.
Pelvis
    s_p = s(t) - A_fwd sin(4 pi (phi - beta/2))            (forward speed dips at mid-stance)
    p_xy = c(s_p) + A_sway cos(2 pi (phi - beta/2)) n(s_p)  (sway toward the stance foot)
    R = Rz(psi(s_p) - A_rot cos(2 pi phi)) Ry(A_tilt cos(4 pi (phi - beta/2))) Rx(A_obl cos(2 pi (phi - beta/2)))
    (pelvic rotation: the swing-side hip forward; obliquity: the swing side drops), and the
    height
        z = softmin(softmin(z_l, z_r; eps), z_T; eps_T) - d_c B(stance time),
    where z_side is the highest pelvis that leaves that leg's knee flexed by at least k_min,
        z_side = ankle_z + sqrt(Dmax(k_min)^2 - d_xy^2) - (R r_hip)_z,   d_xy: hip-ankle horizontal,
        softmin(a, b; eps) = (a + b)/2 - sqrt(((a - b)/2)^2 + eps^2)  (<= min(a, b), C-infinity),
    so no leg is ever over-stretched. Walking: z_T is 0.1 m above standing (inactive) and the
    legs' limit alone gives the natural inverted-pendulum oscillation (~5 cm, pelvis highest
    at mid-stance, ~1.4 g upward at the step-to-step transition); d_c = 1 cm of loading
    flexion. Running: the target z_T = H (1 - 0.105) - 0.021 H cos(4 pi (phi - beta/2))
    (H: standing hip height) puts the pelvis lowest at mid-stance and highest in flight (a
    spring-mass-like 4 cm oscillation, knee ~50 deg at mid-stance); it lies below the legs'
    limit almost always, so the pelvis does not follow the sharp corner that the two swinging
    legs' limits form in flight. The target leads the walk -> run transition and dips by
    another 0.04 H (a bump) while the strides lengthen. In the N-pose k_min = 0 (straight
    legs, frames aligned); then k_min grows smoothly to 3 deg (relaxed stance) and the pelvis
    height follows from it (eps = eps_T = 0 until the walking starts), so the knee flexion is
    exactly k_min while standing (passed to ``leg_ik`` as a hint) and the transition is C4.
Stride frequency (Froude scaling, leg length L = hip height, reference L0 of a 1.80 m subject):
    f = f0 (v / v0)^a (L0 / L)^((1 + a)/2);
    walking f0 = 0.97 Hz at v0 = 1.5 m/s, a = 0.5 (stride length ~ sqrt(speed): 1.55 m at
    1.5 m/s, cadence 116 steps/min, cf. Grieve & Gear 1966); running f0 = 1.40 Hz at
    v0 = 3.4 m/s, a = 0.25 (cadence ~168 steps/min rising slowly with speed, Cavanagh & Kram 1989).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gnssmocap.errors import InputError
from gnssmocap.models.body import BodyDimensions
from gnssmocap.sim import jet as J
from gnssmocap.sim.blend import Schedule, bump, glide, smoothstep
from gnssmocap.sim.jet import Jet
from gnssmocap.sim.kinematics import SIDES, Drive, Pose, hip_offsets, max_leg_reach
from gnssmocap.sim.paths import Path

#: hip height (m) of the 1.80 m reference subject of the stride-frequency laws (Winter ratios)
_L0_M = (0.245 + 0.246 + 0.039) * 1.80


@dataclass(frozen=True)
class GaitStyle:
    """Parameters of one gait (walking or running); see the module docstring for their roles."""

    name: str
    f0_hz: float  # stride frequency at v0
    v0_mps: float
    exponent: float
    flat_fraction: float  # beta
    clearance_m: float  # h of c(u)
    clearance_window: tuple[float, float]  # (u0, u1)
    toe_off_pitch_deg: float
    heel_strike_pitch_deg: float
    toe_bump_end: float  # u_t: the toe-off pitch bump spans [0, u_t] (peak at u_t / 2)
    heel_bump_start: float  # u_h: the heel-strike pitch bump spans [u_h, 1]
    step_width_m: float
    toe_out_deg: float
    sway_m: float
    fwd_osc_m: float
    pelvis_rot_deg: float
    obliquity_deg: float
    tilt_deg: float
    knee_min_deg: float
    compression_m: float
    glide_ramps: tuple[float, float]  # (r0, r1) of the swing's forward glide G
    softmin_eps_m: float  # eps of the soft-min over the legs
    target_drop: float | None  # running: mean pelvis drop below standing, fraction of hip height (None: none)
    target_amp: float  # running: half the target's vertical oscillation, fraction of hip height

    def stride_frequency_hz(self, speed_mps: float, leg_m: float) -> float:
        a = self.exponent
        return self.f0_hz * (speed_mps / self.v0_mps) ** a * (_L0_M / leg_m) ** (0.5 * (1.0 + a))


#: Typical adult values: pelvis ranges of motion from Perry & Burnfield, *Gait Analysis*
#: (2nd ed., 2010): rotation ~+-4 deg, obliquity ~+-4 deg, tilt ~+-2 deg; lateral sway
#: ~+-2.5 cm; toe-off foot pitch ~45 deg; swing ankle clearance; step width ~0.10 m.
WALK = GaitStyle(
    name="walk", f0_hz=0.97, v0_mps=1.5, exponent=0.5, flat_fraction=0.30,
    clearance_m=0.05, clearance_window=(0.20, 0.15), toe_off_pitch_deg=45.0,
    heel_strike_pitch_deg=15.0, toe_bump_end=0.55, heel_bump_start=0.55, step_width_m=0.10, toe_out_deg=5.0,
    sway_m=0.025, fwd_osc_m=0.01, pelvis_rot_deg=4.0, obliquity_deg=3.5, tilt_deg=1.5,
    knee_min_deg=5.0, compression_m=0.01, glide_ramps=(0.3, 0.3), softmin_eps_m=0.03,
    target_drop=None, target_amp=0.0,
)  # fmt: skip
#: Running: higher heel kick (knee flexion ~100 deg in swing), narrower steps, a compliant
#: stance leg (pelvis lowest at mid-stance), feet leave the ground at once (flight phases).
RUN = GaitStyle(
    name="run", f0_hz=1.40, v0_mps=3.4, exponent=0.25, flat_fraction=0.17,
    clearance_m=0.25, clearance_window=(0.0, 0.0), toe_off_pitch_deg=55.0,
    heel_strike_pitch_deg=10.0, toe_bump_end=0.55, heel_bump_start=0.55, step_width_m=0.05, toe_out_deg=5.0,
    sway_m=0.01, fwd_osc_m=0.01, pelvis_rot_deg=5.0, obliquity_deg=5.0, tilt_deg=2.0,
    knee_min_deg=8.0, compression_m=0.0, glide_ramps=(0.15, 0.15), softmin_eps_m=0.03,
    target_drop=0.105, target_amp=0.021,
)  # fmt: skip
#: pitch amplitude (deg) of a flat foot's residual rocking in stance with ``rolling`` feet: it
#: rocks back on its heel (toe up) by 1.5 deg and returns over the flat phase, turning at up
#: to ~20 deg/s, within the 6-25 deg/s of real stances (x-io short_walk)
STANCE_ROCK_DEG = 1.5
#: knee flexion while standing relaxed after the N-pose (deg)
STAND_KNEE_DEG = 3.0
#: smoothing of the soft-min between the legs' limit and the running target (m)
TARGET_EPS_M = 0.02
#: height (m) above standing of the (inactive) target while walking
_NO_TARGET_M = 0.1
#: extra dip of the running target during the walk -> run transition (fraction of hip height)
TRANSITION_DIP = 0.04


#: least knee flexion (deg) of an imperfectly held N-pose: keeps the leg triangle away from
#: the straight-knee singularity once the exact standing hint is off (``WalkingMotion.drive``)
NPOSE_MIN_KNEE_DEG = 1.0


@dataclass(frozen=True)
class NPoseError:
    """How imperfectly the subject holds the calibration N-pose (rad); all zero: the ideal pose.

    pelvis_pitch / pelvis_yaw: pelvis tilt and its yaw against the walking direction (no
    obliquity: with both feet flat and near-straight legs a pelvic roll would need legs of
    different lengths); knee_flex: flexion of both knees; leg_yaw: per side (left, right), the
    knee's forward direction turned about the vertical (thigh and shank internal rotation);
    foot_yaw: per side, the foot turned about the vertical (toe-out). Pelvis and legs relax
    into the standing pose during the N-pose -> stance transition; the feet keep their yaw
    until their first step (a foot on the ground does not turn).
    """

    pelvis_pitch: float = 0.0
    pelvis_yaw: float = 0.0
    knee_flex: float = 0.0
    leg_yaw: tuple[float, float] = (0.0, 0.0)
    foot_yaw: tuple[float, float] = (0.0, 0.0)

    @property
    def ideal(self) -> bool:
        return self == NPoseError()

    @classmethod
    def sample(cls, rng: np.random.Generator, std_rad: float) -> "NPoseError":
        """Every angle N(0, std^2), the knee flexion NPOSE_MIN_KNEE_DEG + |N(0, std^2)| (fixed draw order)."""
        z = rng.standard_normal(7) * std_rad
        return cls(z[0], z[1], np.radians(NPOSE_MIN_KNEE_DEG) + abs(z[2]), (z[3], z[4]), (z[5], z[6]))


@dataclass(frozen=True)
class WalkTiming:
    """Walking scenario timeline (s, session clock)."""

    npose_end_s: float  # end of the calibration N-pose
    relax_s: float  # duration of the N-pose -> relaxed-stance transition
    walk_start_s: float  # first toe-off (right foot)
    walk_ramp_s: float  # speed ramp 0 -> walking speed
    run_start_s: float  # start of the walk -> run transition
    run_ramp_s: float
    end_s: float


@dataclass(frozen=True)
class _FootPlan:
    """Flat stances of one foot (t_on, t_off, footprint, yaw) and per-swing parameters."""

    t_on: np.ndarray
    t_off: np.ndarray
    pos: np.ndarray  # (n, 3) ankle position (z = ankle height)
    yaw: np.ndarray
    lam: np.ndarray  # walk->run blend at each swing's start (swing k follows stance k)


def softmin(a: Jet, b: Jet, eps: Jet) -> Jet:
    """(a + b)/2 - sqrt(((a - b)/2)^2 + eps^2): smooth, <= min(a, b), = min(a, b) for eps = 0."""
    half = (a - b) * 0.5
    return (a + b) * 0.5 - J.sqrt(half * half + eps * eps)


class WalkingMotion:
    """Walking then running along a path (the thesis' walking scenario, chapter 4)."""

    def __init__(self, path: Path, dims: BodyDimensions, timing: WalkTiming, walk_speed_mps: float, run_speed_mps: float,
                 rolling: bool = False, npose: NPoseError | None = None):
        self.rolling = bool(rolling)
        self.path = path
        self.npose = npose = npose or NPoseError()
        self.dims = dims
        self.timing = tm = timing
        leg = dims.hip_height_m
        self.f_walk = WALK.stride_frequency_hz(walk_speed_mps, leg)
        self.f_run = RUN.stride_frequency_hz(run_speed_mps, leg)
        walk_on = (tm.walk_start_s, tm.walk_ramp_s)
        run_on = (tm.run_start_s, tm.run_ramp_s)
        self.speed = Schedule.levels([0.0, walk_speed_mps, run_speed_mps], [walk_on, run_on])
        self.cadence = Schedule.levels([self.f_walk, self.f_run], [run_on])
        self.beta = Schedule.levels([WALK.flat_fraction, RUN.flat_fraction], [run_on])
        self.lam = Schedule.levels([0.0, 1.0], [run_on])
        self.phi0 = WALK.flat_fraction - 0.5

        def amp(field: str, scale: float = 1.0) -> Schedule:
            return Schedule.levels([0.0, getattr(WALK, field) * scale, getattr(RUN, field) * scale], [walk_on, run_on])

        deg = np.pi / 180.0
        self.sway = amp("sway_m")
        self.fwd_osc = amp("fwd_osc_m")
        self.rot = amp("pelvis_rot_deg", deg)
        self.obl = amp("obliquity_deg", deg)
        self.tilt = amp("tilt_deg", deg)
        self.compression = amp("compression_m")
        relax = (tm.npose_end_s, tm.relax_s)
        # the N-pose as held (``NPoseError``): offsets that relax to zero with the stance
        self.npose_pelvis = tuple(Schedule.levels([a, 0.0], [relax]) for a in (npose.pelvis_pitch, npose.pelvis_yaw))
        self.npose_leg_yaw = {side: Schedule.levels([a, 0.0], [relax]) for side, a in zip(SIDES, npose.leg_yaw)}
        self.knee_min = Schedule.levels(
            [npose.knee_flex, STAND_KNEE_DEG * deg, WALK.knee_min_deg * deg, RUN.knee_min_deg * deg], [relax, walk_on, run_on]
        )
        # eps = 0 while standing: the pelvis height then follows from k_min alone (legs symmetric),
        # so the knee flexion equals k_min exactly (``knee_flexion`` hint of the drive)
        self.eps = Schedule.levels([0.0, WALK.softmin_eps_m, RUN.softmin_eps_m], [walk_on, run_on])
        self.eps_target = Schedule.levels([0.0, TARGET_EPS_M], [walk_on])
        stand = dims.hip_height_m
        # the running target leads the gait transition, so it is active before the swings become
        # running-like (their sharper lift-off would otherwise show in the legs' limit)
        target_on = (tm.run_start_s - 0.5 * tm.run_ramp_s, 0.75 * tm.run_ramp_s)
        self.target_height = Schedule.levels([stand + _NO_TARGET_M, stand * (1.0 - RUN.target_drop)], [target_on])
        self.target_amp = Schedule.levels([0.0, RUN.target_amp * stand], [target_on])
        # and dips lower while the strides lengthen (the runner crouches into the first strides)
        self.target_dip = (tm.run_start_s - 0.5 * tm.run_ramp_s, 2.0 * tm.run_ramp_s, TRANSITION_DIP * stand)
        self.plans = {side: self._plan(side) for side in SIDES}

    # ------------------------------------------------------------------ timing helpers
    def progression(self, t: Jet) -> Jet:
        """s(t): distance travelled along the path (m), without the intra-stride oscillation."""
        return self.speed.integral(t)

    def phase(self, t: Jet) -> Jet:
        return self.cadence.integral(t, self.timing.walk_start_s) + self.phi0

    def pelvis_progression(self, t: Jet) -> Jet:
        phi, beta = self.phase(t), self.beta.value(t)
        return self.progression(t) - self.fwd_osc.value(t) * J.sin((phi - beta * 0.5) * (4.0 * np.pi))

    def _time_of_phase(self, targets: np.ndarray) -> np.ndarray:
        """Invert the (increasing) gait phase: t with phi(t) = target (Newton from a grid)."""
        tm = self.timing
        t_grid = np.linspace(tm.walk_start_s, tm.end_s + 5.0, int((tm.end_s + 5.0 - tm.walk_start_s) * 50) + 2)
        phi_grid = self.phase(Jet.time(t_grid)).v
        if targets.size and targets.max() > phi_grid[-1]:
            raise ValueError("gait phase target beyond the scenario")  # pragma: no cover - guarded by caller
        t = np.interp(targets, phi_grid, t_grid)
        for _ in range(4):
            p = self.phase(Jet.time(t))
            t = t - (p.v - targets) / p.d
        return t

    def _plan(self, side: str) -> _FootPlan:
        tm, dims, path = self.timing, self.dims, self.path
        sign = SIDES[side]
        offset = 0.0 if side == "l" else 0.5
        phi_end = self.phase(Jet.time(np.array([tm.end_s + 3.0]))).v[0]
        n_max = int(np.floor(phi_end + offset))
        ns = np.arange(1, max(n_max, 1) + 1)
        t_on = self._time_of_phase(ns - offset) if ns.size else np.zeros(0)
        beta_on = self.beta.at(t_on) if ns.size else np.zeros(0)
        t_off = self._time_of_phase(ns - offset + beta_on) if ns.size else np.zeros(0)
        t_off0 = self._time_of_phase(np.array([WALK.flat_fraction - offset]))[0]
        t_on = np.concatenate([[-np.inf], t_on])
        t_off = np.concatenate([[t_off0], t_off])
        # footprints: the N-pose one under the hip, then under the pelvis at mid-stance
        s0 = Jet.time(np.zeros(1))
        pos0 = path.position(s0).v[0] + sign * 0.5 * dims.hip_separation_m * path.normal(s0).v[0]
        yaw0 = path.heading(s0).v[0] + self.npose.foot_yaw[0 if side == "l" else 1]
        t_mid = 0.5 * (t_on[1:] + t_off[1:])
        lam_mid = self.lam.at(t_mid) if t_mid.size else np.zeros(0)
        s_mid = self.pelvis_progression(Jet.time(t_mid)) if t_mid.size else Jet.const(np.zeros(0))
        width = WALK.step_width_m + lam_mid * (RUN.step_width_m - WALK.step_width_m)
        toe_out = np.radians(WALK.toe_out_deg + lam_mid * (RUN.toe_out_deg - WALK.toe_out_deg))
        if t_mid.size:
            pos = path.position(s_mid).v + (sign * 0.5 * width)[:, None] * path.normal(s_mid).v
            yaw = path.heading(s_mid).v + sign * toe_out
        else:
            pos, yaw = np.zeros((0, 3)), np.zeros(0)
        pos = np.vstack([pos0[None, :], pos])
        pos[:, 2] = dims.ankle_height_m
        if path.climb is not None and t_mid.size:  # footprints on the ground (flat feet)
            pos[1:, 2] += path.ground_np(s_mid.v)
        yaw = np.unwrap(np.concatenate([[yaw0], yaw]))
        return _FootPlan(t_on, t_off, pos, yaw, self.lam.at(t_off))

    # ------------------------------------------------------------------ poses
    def _foot(self, side: str, t: Jet) -> tuple[Pose, np.ndarray, Jet]:
        """Foot pose, contact flags and the stance-compression bump of one foot."""
        plan, dims = self.plans[side], self.dims
        k = np.searchsorted(plan.t_on, t.v, side="right") - 1
        if np.any(k >= len(plan.t_on) - 1):
            raise ValueError("time beyond the planned footsteps")  # pragma: no cover
        contact = t.v <= plan.t_off[k]
        flat = contact.copy()
        t0, t1 = plan.t_off[k], plan.t_on[k + 1]
        u = (t - t0) * (1.0 / (t1 - t0))
        lam = plan.lam[k]

        def mix(field: str) -> np.ndarray:
            return getattr(WALK, field) + lam * (getattr(RUN, field) - getattr(WALK, field))

        S = smoothstep(u)
        yaw = S * (plan.yaw[k + 1] - plan.yaw[k]) + plan.yaw[k]
        ut, uh = mix("toe_bump_end"), mix("heel_bump_start")
        theta = bump(u * (1.0 / ut)) * np.radians(mix("toe_off_pitch_deg")) - bump(
            (u - uh) * (1.0 / (1.0 - uh))
        ) * np.radians(mix("heel_strike_pitch_deg"))
        u0 = WALK.clearance_window[0] * (1.0 - lam)
        u1 = WALK.clearance_window[1] * (1.0 - lam)
        c = bump((u - u0) * (1.0 / (1.0 - u0 - u1))) * mix("clearance_m")
        u_glide = u
        if self.rolling:
            # the foot rolls on the ground: its toe (heel) stays where it is while the foot
            # pitches about it, the forward glide happens off the ground, the rockers count as
            # contact; and the flat foot rocks back on its heel by STANCE_ROCK_DEG and returns
            u_glide = (u - u0) * (1.0 / (1.0 - u0 - u1))
            contact = contact | (u.v < u0) | (u.v > 1.0 - u1)
            us = (t - np.where(k > 0, plan.t_on[k], 0.0)) * (1.0 / np.where(k > 0, plan.t_off[k] - plan.t_on[k], 1.0))
            rock = bump(us) * np.radians(-STANCE_ROCK_DEG)
            theta = theta + J.where(flat & (k > 0), rock, Jet.const(np.zeros(t.shape)))
        sole = dims.sole_points()
        x_p = np.where(theta.v >= 0.0, sole["ball" if self.rolling else "toe"][0], sole["heel"][0])
        h_a = dims.ankle_height_m
        st, ct = J.sin(theta), J.cos(theta)
        g = st * x_p - (1.0 - ct) * h_a
        dx = (1.0 - ct) * x_p + st * h_a
        heading_dir = J.stack([J.cos(yaw), J.sin(yaw), np.zeros(t.shape)])
        A, B = plan.pos[k], plan.pos[k + 1]
        r0 = WALK.glide_ramps[0] + lam * (RUN.glide_ramps[0] - WALK.glide_ramps[0])
        r1 = WALK.glide_ramps[1] + lam * (RUN.glide_ramps[1] - WALK.glide_ramps[1])
        p_xy = glide(u_glide, r0, r1).col() * (B - A) + A + heading_dir * dx.col()
        z = g + c + h_a
        if self.path.climb is not None:
            # from footprint A's height to B's while the foot is off the ground (clearance window)
            z = z + (A[:, 2] - h_a) + smoothstep((u - u0) * (1.0 / (1.0 - u0 - u1))) * (B[:, 2] - A[:, 2])
        p = J.stack([p_xy[:, 0], p_xy[:, 1], z])
        R = J.matmul(J.rot_z(yaw), J.rot_y(theta))
        # stance compression bump (stances after the first only)
        ts_on, ts_off = plan.t_on[k], plan.t_off[k]
        first = k == 0
        dur = np.where(first, 1.0, ts_off - ts_on)
        us_st = (t - np.where(first, 0.0, ts_on)) * (1.0 / dur)
        comp = J.where(first, Jet.const(np.zeros(t.shape)), bump(us_st))
        return Pose(p, R), contact, comp

    def drive(self, t_s: np.ndarray) -> Drive:
        """Pelvis, feet and knee directions at the times ``t_s`` (s)."""
        dims, path = self.dims, self.path
        t = Jet.time(np.asarray(t_s, dtype=float))
        phi, beta = self.phase(t), self.beta.value(t)
        arg = (phi - beta * 0.5) * (2.0 * np.pi)
        s_p = self.progression(t) - self.fwd_osc.value(t) * J.sin(arg * 2.0)
        base = path.position(s_p)
        n = path.normal(s_p)
        psi = path.heading(s_p)
        xy = base + n * (self.sway.value(t) * J.cos(arg)).col()
        d_tilt, d_yaw = (sch.value(t) for sch in self.npose_pelvis)
        yaw = psi - self.rot.value(t) * J.cos(phi * (2.0 * np.pi)) + d_yaw
        tilt = self.tilt.value(t) * J.cos(arg * 2.0) + d_tilt
        roll = self.obl.value(t) * J.cos(arg)
        R_P = J.matmul(J.matmul(J.rot_z(yaw), J.rot_y(tilt)), J.rot_x(roll))

        feet, contacts, comp = {}, {}, Jet.const(np.zeros(t.shape))
        for side in SIDES:
            feet[side], contacts[side], c_side = self._foot(side, t)
            comp = comp + c_side
        # pelvis height: soft-min over the legs of the highest pelvis keeping k_min of knee flexion
        Dmax = max_leg_reach(dims, self.knee_min.value(t))
        allowed = []
        for side, r_hip in hip_offsets(dims).items():
            h = J.matvec(R_P, r_hip)
            ankle = feet[side].p_L
            dxy = (xy + h - ankle)[:, :2]
            rad = Dmax * Dmax - J.dot(dxy, dxy)
            if np.any(rad.v <= (0.2 * dims.leg_length_m) ** 2):
                raise InputError(
                    "the gait is out of the legs' reach (strides too long or turns too tight for the subject: "
                    "change the speed, the duration or the path)",
                    field="SimConfig",
                )
            allowed.append(ankle[:, 2] + J.sqrt(rad) - h[:, 2])
        z_legs = softmin(allowed[0], allowed[1], self.eps.value(t))
        t0_dip, T_dip, dip = self.target_dip
        z_target = (
            self.target_height.value(t)
            - self.target_amp.value(t) * J.cos(arg * 2.0)
            - bump((t - t0_dip) * (1.0 / T_dip)) * dip
        )
        if path.climb is not None:
            z_target = z_target + path.ground(s_p)
        z = softmin(z_legs, z_target, self.eps_target.value(t)) - self.compression.value(t) * comp
        p_P = J.stack([xy[:, 0], xy[:, 1], z])
        x_P = R_P[:, :, 0]
        knee_fwd = {}
        for side in SIDES:
            x_F = feet[side].R_LB[:, :, 0]
            f = x_P + x_F
            f = J.stack([f[:, 0], f[:, 1], np.zeros(t.shape)])
            if not self.npose.ideal:
                f = J.matvec(J.rot_z(self.npose_leg_yaw[side].value(t)), f)
            knee_fwd[side] = f
        standing = t.v < self.timing.walk_start_s
        if not self.npose.ideal:
            # a held N-pose is not symmetric: the legs' flexion is not k_min exactly until relaxed
            standing &= t.v >= self.timing.npose_end_s + self.timing.relax_s
        k_min = self.knee_min.value(t)
        hint = {side: (k_min, standing) for side in SIDES}
        return Drive(np.asarray(t_s, dtype=float), Pose(p_P, R_P), {s: feet[s] for s in SIDES}, knee_fwd, contacts, hint)

    def phases(self) -> list[tuple[float, float, str]]:
        tm = self.timing
        t_run = tm.run_start_s + 0.5 * tm.run_ramp_s
        return [(0.0, tm.walk_start_s, "still"), (tm.walk_start_s, t_run, "walk"), (t_run, tm.end_s, "run")]

    def distance_m(self) -> float:
        """Distance along the path at the end of the scenario (m)."""
        return float(self.progression(Jet.time(np.array([self.timing.end_s]))).v[0])
