"""The structure of one NLP (``ProblemSpec``, what a ``Problem`` and its compiled code are keyed
on) built from the sensor set and the configuration, and the per-stance helpers the structure
needs (stance-height pairs, stance representatives, the tilt sigma)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gnssmocap.estimator.config import EstimatorConfig, Terms
from gnssmocap.estimator.stance import true_runs
from gnssmocap.models.body import HINGES, JOINTS, side_sign
from gnssmocap.models.frames import G_MAGNITUDE
from gnssmocap.models.rotations import quat_to_matrix


@dataclass(frozen=True)
class JointSpec:
    name: str
    parent: str  # sensor on the parent segment
    child: str  # sensor on the child segment
    hinge: bool


@dataclass(frozen=True)
class ProblemSpec:
    """The structure of one NLP (what a compiled solver is keyed on)."""

    sensors: tuple[str, ...]
    segments: dict  # sensor -> segment
    n_inst: int
    terms: Terms
    chain: str  # "full" | "pelvis_feet" | "none"
    antenna_sensor: str | None
    feet: tuple[str, ...]  # sensors on feet (contacts)
    joints: tuple[JointSpec, ...] = ()
    hips: tuple[tuple[str, str, float], ...] = ()  # (pelvis sensor, thigh sensor, side)
    legs: tuple[tuple[str, str, str], ...] = ()  # (pelvis sensor, foot sensor, hip joint) for pelvis_feet
    position_prior_sensors: tuple[str, ...] = ()
    hessian: str = "exact"
    arrival_prior: bool = False  # the filter's Gaussian prior on the first state
    #: the windowed smoother's Gaussian prior on the last state (from the instants after it)
    departure_prior: bool = False
    gnss_loss: str = "none"  # robust loss on the GNSS residuals (config.Robust)
    contacts_loss: str = "none"  # ... and on the zero-velocity residuals
    robust_irls: bool = False  # robust terms with the IRLS Hessian (the filter's windows)
    #: the stance-height prior's pairs (foot sensor, instant of a stance, instant of that foot's
    #: previous stance) — the smoother's form; None: the node form (every instant of a foot,
    #: against a given height: the filter's windows, ``Problem.parameters(height_anchor=...)``)
    height_pairs: tuple[tuple[str, int, int], ...] | None = None
    #: the windowed smoother's stance-height pairs across a seam (``estimator.windowed``):
    #: (foot sensor, instant) of a pair whose other end is before the window's first instant
    #: (``arrival_heights``, the pair's later stance) or after its last (``departure_heights``,
    #: its earlier stance); that end's height is a constant unknown of the window
    #: (``arrival_height`` / ``departure_height``, one entry per pair), carried by the seam prior
    arrival_heights: tuple[tuple[str, int], ...] = ()
    departure_heights: tuple[tuple[str, int], ...] = ()
    calib_lengths: tuple[str, ...] = ()  # body calibration: the lengths of the ``body`` unknown
    calib_mounts: tuple[str, ...] = ()  # body calibration: sensors with a ``mount.<sensor>`` unknown

    @property
    def calibrated(self) -> bool:
        return bool(self.calib_lengths or self.calib_mounts)
    gnss_error: str = "white"  # "markov": GNSS position-error states (config.GnssError)
    #: the stance-height pairs' Hessian: "clipped" (the loss's negative curvature set to zero)
    #: or "exact" (the smoother's passes after the first, ``solver_options.stance_height_hessian``)
    stance_height_hessian: str = "clipped"

    @property
    def instant_extras(self) -> tuple[tuple[str, int], ...]:
        """Per-instant extra states of the layout (``layout.Layout``)."""
        return (("gnss_err", 3),) if self.gnss_error == "markov" else ()

    def key(self) -> str:
        """A stable text of the structure (hashed by the code-generation cache)."""
        import json

        d = {
            "sensors": self.sensors,
            "segments": sorted(self.segments.items()),
            "n_inst": self.n_inst,
            # the every-stance-sample term's fields only when it is on: keys (and compiled-code
            # caches) of problems without it unchanged
            "terms": sorted((k, v) for k, v in self.terms.__dict__.items()
                            if self.terms.stance_samples != "off" or not k.startswith("stance_samples")),
            "chain": self.chain,
            "antenna": self.antenna_sensor,
            "feet": self.feet,
            "joints": [j.__dict__ for j in self.joints],
            "hips": self.hips,
            "legs": self.legs,
            "pp": self.position_prior_sensors,
            "hessian": self.hessian,
            "arrival": self.arrival_prior,
            "gnss_loss": self.gnss_loss,
            "contacts_loss": self.contacts_loss,
            "robust_irls": self.robust_irls,
            "height_pairs": self.height_pairs,
        }
        if self.calibrated:  # absent otherwise: keys (and compiled-code caches) of uncalibrated problems unchanged
            d["calib_lengths"] = self.calib_lengths
            d["calib_mounts"] = self.calib_mounts
        if self.departure_prior:  # absent otherwise: earlier keys unchanged
            d["departure"] = True
        if self.arrival_heights or self.departure_heights:  # absent otherwise: earlier keys unchanged
            d["seam_heights"] = [self.arrival_heights, self.departure_heights]
        if self.gnss_error != "white":  # the white model's key (and codegen cache) as before
            d["gnss_error"] = self.gnss_error
        if self.stance_height_hessian != "clipped":  # the clipped form's key as before
            d["stance_height_hessian"] = self.stance_height_hessian
        return json.dumps(d, sort_keys=True, default=str)


def make_spec(
    sensors: dict[str, str],
    chain: str,
    n_inst: int,
    cfg: EstimatorConfig,
    has_gnss: bool,
    antenna_segment: str | None,
    arrival_prior: bool = False,
    robust_irls: bool = False,
    height_pairs: tuple[tuple[str, int, int], ...] | None = None,
    departure_prior: bool = False,
    arrival_heights: tuple[tuple[str, int], ...] = (),
    departure_heights: tuple[tuple[str, int], ...] = (),
) -> ProblemSpec:
    """Structure from the sensor set (``{sensor: segment}``) and the configuration.

    ``height_pairs``: the stance-height prior's pairs (``stance_height_pairs``) for a problem
    over the whole recording; None gives its node form (see ``ProblemSpec.height_pairs``).
    ``arrival_heights`` / ``departure_heights``: a window's pairs across its seams
    (``ProblemSpec.arrival_heights``)."""
    names = tuple(sensors)
    seg_to_sensor = {seg: s for s, seg in sensors.items()}
    terms = cfg.terms
    if not has_gnss:
        terms = Terms(**{**terms.__dict__, "gnss_position": False, "gnss_velocity": False})
    joints: list[JointSpec] = []
    hips: list[tuple[str, str, float]] = []
    legs: list[tuple[str, str, str]] = []
    if chain == "full":
        for jname, (parent, child) in JOINTS.items():
            if parent in seg_to_sensor and child in seg_to_sensor:
                joints.append(JointSpec(jname, seg_to_sensor[parent], seg_to_sensor[child], jname in HINGES))
        for side in ("l", "r"):
            if "pelvis" in seg_to_sensor and f"upper_leg_{side}" in seg_to_sensor:
                hips.append((seg_to_sensor["pelvis"], seg_to_sensor[f"upper_leg_{side}"], side_sign(f"x_{side}")))
    elif chain == "pelvis_feet":
        for side in ("l", "r"):
            if "pelvis" in seg_to_sensor and f"foot_{side}" in seg_to_sensor:
                legs.append((seg_to_sensor["pelvis"], seg_to_sensor[f"foot_{side}"], f"hip_{side}"))
    feet = tuple(s for s in names if sensors[s].startswith("foot"))
    antenna_sensor = seg_to_sensor.get(antenna_segment) if (has_gnss and antenna_segment) else None
    if has_gnss and antenna_sensor is None:
        # the antenna's segment carries no sensor: attach it to the root sensor
        antenna_sensor = seg_to_sensor.get("pelvis", names[0])
    # position priors: the root of each connected component (every sensor when no equality chain)
    if chain == "full" and joints and terms.joints != "off":
        connected = {j.parent for j in joints} | {j.child for j in joints}
        root = seg_to_sensor.get("pelvis", names[0])
        pp = tuple([root] + [s for s in names if s not in connected and s != root])
    else:
        pp = names
    calib_lengths: tuple[str, ...] = ()
    calib_mounts: tuple[str, ...] = ()
    if cfg.solver == "smoother" and not arrival_prior and cfg.calibrate.any:
        from gnssmocap.estimator.calibration import lengths_used

        active_joints = tuple(j.name for j in joints) if terms.joints != "off" else ()
        if cfg.calibrate.lengths == "on":
            calib_lengths = lengths_used(active_joints, bool(legs))
        if cfg.calibrate.mounts == "on":
            users = set()
            for j in joints:
                if terms.joints != "off" or (j.hinge and terms.hinge == "penalty"):
                    users |= {j.parent, j.child}
            if terms.hip_range == "prior":
                users |= {s for h in hips for s in h[:2]}
            users |= {s for leg in legs for s in leg[:2]}
            calib_mounts = tuple(s for s in names if s in users)
    return ProblemSpec(
        sensors=names,
        segments=dict(sensors),
        n_inst=int(n_inst),
        terms=terms,
        chain=chain,
        antenna_sensor=antenna_sensor,
        feet=feet,
        joints=tuple(joints),
        hips=tuple(hips),
        legs=tuple(legs),
        position_prior_sensors=pp,
        # the Gauss-Newton backend's Gauss-Newton step steps on J^T J whatever the IPOPT setting;
        # its SQP step takes the Lagrangian's Hessian as IPOPT does (exact by default)
        hessian=("gauss-newton" if cfg.solver_options.backend == "gauss-newton" and cfg.solver_options.gn_step == "gauss-newton"
                 else cfg.solver_options.hessian),
        arrival_prior=arrival_prior,
        departure_prior=departure_prior,
        arrival_heights=tuple((str(a), int(b)) for a, b in arrival_heights),
        departure_heights=tuple((str(a), int(b)) for a, b in departure_heights),
        gnss_loss=cfg.robust.loss,
        # the smoother starts least squares and adds the robust loss in a second pass where needed
        # (estimate.run_smoother); "always" has it from the first iteration
        contacts_loss=cfg.robust.loss if cfg.robust.contacts == "always" or (cfg.robust.contacts in ("on", "filter") and robust_irls) else "none",
        robust_irls=robust_irls,
        height_pairs=None if height_pairs is None else tuple((str(a), int(b), int(c)) for a, b, c in height_pairs),
        calib_lengths=calib_lengths,
        calib_mounts=calib_mounts,
        gnss_error=cfg.gnss.error_model if (antenna_sensor is not None and terms.gnss_position) else "white",
    )


def stance_representatives(stance: np.ndarray, omega_S: np.ndarray) -> np.ndarray:
    """One instant per stance (run of True in ``stance``): the one with the smallest angular
    rate ``|omega_S|`` (K+1, 3) — foot-flat, where the sensor height repeats from stance to
    stance."""
    w = np.linalg.norm(np.asarray(omega_S, float), axis=1)
    return np.array([a + int(np.argmin(w[a:b])) for a, b in zip(*true_runs(np.asarray(stance, bool)))], dtype=np.int64)


def stance_height_pairs(pre, feet, k0: int = 0, n_inst: int | None = None) -> tuple[tuple[str, int, int], ...]:
    """(foot sensor, instant, the previous stance's instant) for consecutive stances of each
    foot within instants k0 .. k0+n_inst-1, as window-local instants. A preprocessing with
    ``stance_reps`` (a window of the windowed smoother: the whole recording's representatives,
    so that its pairs are the full solve's) takes those."""
    out = []
    n = len(pre.t_s) - k0 if n_inst is None else n_inst
    given = getattr(pre, "stance_reps", None)
    for s in feet:
        st = pre.stance.get(s)
        if st is None:
            continue
        inc = pre.increments[s]
        if given is not None and s in given:
            r = np.asarray(given[s], dtype=np.int64)
            reps = r[(r >= k0) & (r < k0 + n)] - k0
        else:
            reps = stance_representatives(st[k0 : k0 + n], inc.omega_S[k0 : k0 + n] - inc.bw_lin)
        out.extend((s, int(b), int(a)) for a, b in zip(reps[:-1], reps[1:]))
    return tuple(out)


#: the tilt term holds on a stance interval whose two ends turn slower than this (rad/s): a
#: foot rolling over its heel or toe accelerates its sensor (~omega^2 r and alpha r, r ~ 0.1 m:
#: 0.1 m/s^2 = 0.6 deg at 1 rad/s), a flat foot turns at 0.1-0.4 rad/s (x-io short_walk)
TILT_MAX_RATE_RADPS = 0.3


def stance_tilt_sigma(inc, kk: np.ndarray, sig0: float) -> np.ndarray:
    """The tilt term's sigma on intervals ``kk``: ``sig0`` and the foot's motion in the interval
    in quadrature. The motion is seen as the scatter of the measured specific force at the
    interval's two ends (``inc.f_S`` at t_k, and at t_k+1 rotated into S_k by ``inc.dq``)
    about its mean ``dv / T``, over g: a rolling or loading foot accelerates, and its mean
    specific force is then not gravity; a foot at rest has a scatter of noise only."""
    f_mean = inc.dv[kk] / inc.dt_s[kk, None] + inc.ba_lin
    f1 = np.einsum("nij,nj->ni", quat_to_matrix(inc.dq[kk]), inc.f_S[kk + 1])
    d2 = 0.5 * (np.sum((inc.f_S[kk] - f_mean) ** 2, axis=1) + np.sum((f1 - f_mean) ** 2, axis=1))
    return np.hypot(sig0, np.sqrt(d2) / G_MAGNITUDE)


# ---------------------------------------------------------------------------------------
# stage functions (z, theta) -> residual, composed from the models
# ---------------------------------------------------------------------------------------
