"""The lower-body model: segments, joints, anthropometric lengths, sensor sets (SPEC section 3).

Pure data (numpy). The CasADi chain in ``gnssmocap.models.chain`` and the simulator in
``gnssmocap.sim`` both build on it.

Segment frames (``frames``): origin at the proximal joint, x forward, y left, z up in the
calibration (N-)pose. The pelvis origin is the midpoint of the two hip joint centres.
Each joint k connects a parent segment m and a child segment n; ``r_parent_m`` is the joint
centre in the parent frame and the child's origin *is* the joint (``r_child_m = 0``), so
c_bio (eq. 2.6) reads ``p_Bm + R_Bm r_m - p_Bn = 0``.

Anthropometric ratios of stature H (Winter, *Biomechanics and Motor Control of Human
Movement*, 4th ed., 2009, fig. 4.1):
    thigh (greater trochanter/hip to knee)   0.245 H
    shank (knee to ankle)                    0.246 H
    ankle height (ankle to sole)             0.039 H
    foot length                              0.152 H
    foot breadth                             0.055 H
    hip width                                0.191 H
The hip-joint-centre separation is not one of Winter's ratios; we take 0.10 H (0.18 m at
1.80 m), the adult mean of Harrington et al. (J. Biomech. 40, 2007: 0.18 +- 0.02 m).
The antenna lever arm assumes a head-worn antenna 2 cm above the vertex.

The sole (``BodyDimensions.sole_points``): the heel 0.2 foot lengths behind the ankle, the toe
(the foot's distal end) 0.8 ahead, at the ankle height below it. The ball of the foot, where
the forefoot pivots while the heel rises before toe-off (the "forefoot rocker" about the
metatarsophalangeal joints, Perry & Burnfield, *Gait Analysis: Normal and Pathological
Function*, 2nd ed., 2010, ch. 3), lies at ``BALL_FRACTION`` = 0.675 of the foot length from the
heel: the middle of the metatarsal heads' line, which the shoe-last convention puts at 62.5 %
(fifth metatarsal head) to 72.5 % (first) of the foot length from the heel.

Between-subject spread of each ratio (``RATIO_SD``, relative standard deviation of the
length at a given stature): the coefficient of variation of length / stature in the public
data of ANSUR II (Gordon et al., *2012 Anthropometric Survey of U.S. Army Personnel: Methods
and Summary Statistics*, NATICK/TR-15/007, 2014; 4082 men, 1986 women), computed by
``benchmarks/anthropometry_spread.py`` from the survey's landmark heights (surface landmarks,
not joint centres), the mean of the men's and the women's value rounded to 0.5 %:

    length          ANSUR II landmarks                                      men    women  used
    thigh           trochanterion - lateral femoral epicondyle height       5.2 %  4.6 %  5 %
    shank           lateral femoral epicondyle - lateral malleolus height   3.5 %  4.3 %  4 %
    ankle height    lateral malleolus height                                6.9 %  7.3 %  7 %
    foot length     foot length                                             3.4 %  3.5 %  3.5 %
    foot breadth    foot breadth, horizontal                                4.9 %  5.0 %  5 %
    hip width       hip breadth                                             6.6 %  7.0 %  7 %

The hip-joint-centre separation has no ANSUR dimension: its 6 % is our estimate (between the
survey's bicristal breadth, 5.5 % / 7.6 %, and the other widths), not a survey value. The
simulator draws each subject's lengths from these spreads and the estimator uses them as the
prior of the lengths it calibrates (``gnssmocap.estimator.calibration``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: the ball of the foot (metatarsal heads) as a fraction of the foot length from the heel
#: (module docstring): the forefoot rocker's pivot
BALL_FRACTION = 0.675

SEGMENTS: tuple[str, ...] = (
    "pelvis",
    "upper_leg_l",
    "lower_leg_l",
    "foot_l",
    "upper_leg_r",
    "lower_leg_r",
    "foot_r",
)
FEET: tuple[str, ...] = ("foot_l", "foot_r")

#: joint name -> (parent segment, child segment)
JOINTS: dict[str, tuple[str, str]] = {
    "hip_l": ("pelvis", "upper_leg_l"),
    "knee_l": ("upper_leg_l", "lower_leg_l"),
    "ankle_l": ("lower_leg_l", "foot_l"),
    "hip_r": ("pelvis", "upper_leg_r"),
    "knee_r": ("upper_leg_r", "lower_leg_r"),
    "ankle_r": ("lower_leg_r", "foot_r"),
}
#: hinge joints and their axis in the parent frame (eq. 2.7: n2 = y, n1 = x, n3 = z)
HINGES: tuple[str, ...] = ("knee_l", "knee_r")
HINGE_N1 = np.array([1.0, 0.0, 0.0])
HINGE_N2 = np.array([0.0, 1.0, 0.0])
HINGE_N3 = np.array([0.0, 0.0, 1.0])

#: Winter (2009) fig. 4.1 ratios of stature, plus the hip separation (see module docstring)
RATIOS: dict[str, float] = {
    "thigh": 0.245,
    "shank": 0.246,
    "ankle_height": 0.039,
    "foot_length": 0.152,
    "foot_breadth": 0.055,
    "hip_width": 0.191,
    "hip_separation": 0.10,
}
#: the keys a subject may give as measured lengths (metres)
LENGTH_KEYS: tuple[str, ...] = tuple(RATIOS)
#: relative between-subject standard deviation of each length at a given stature (module docstring)
RATIO_SD: dict[str, float] = {
    "thigh": 0.05,
    "shank": 0.04,
    "ankle_height": 0.07,
    "foot_length": 0.035,
    "foot_breadth": 0.05,
    "hip_width": 0.07,
    "hip_separation": 0.06,  # no survey value: an estimate (module docstring)
}


def side_sign(name: str) -> float:
    """+1 for a left-side name (``..._l``), -1 for right, 0 otherwise (y points left)."""
    if name.endswith("_l"):
        return 1.0
    if name.endswith("_r"):
        return -1.0
    return 0.0


@dataclass(frozen=True)
class BodyDimensions:
    """Segment lengths (m) of one subject, from stature and optionally measured lengths."""

    height_m: float
    thigh_m: float
    shank_m: float
    ankle_height_m: float
    foot_length_m: float
    foot_breadth_m: float
    hip_width_m: float
    hip_separation_m: float

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"body dimension {name} must be a positive number, got {value!r}")
        if not 0.5 <= self.height_m <= 2.5:
            raise ValueError(f"subject height {self.height_m} m is outside 0.5-2.5 m")

    @classmethod
    def from_height(cls, height_m: float, measured: dict[str, float] | None = None) -> "BodyDimensions":
        """Winter's ratios of ``height_m``; entries of ``measured`` (keys ``LENGTH_KEYS``) win."""
        measured = dict(measured or {})
        unknown = set(measured) - set(LENGTH_KEYS)
        if unknown:
            raise ValueError(f"unknown segment length(s) {sorted(unknown)}; known: {list(LENGTH_KEYS)}")
        vals = {k: measured.get(k, RATIOS[k] * height_m) for k in LENGTH_KEYS}
        return cls(height_m=float(height_m), **{f"{k}_m": float(v) for k, v in vals.items()})

    @classmethod
    def sample(cls, height_m: float, rng: np.random.Generator, spread: float = 1.0) -> "BodyDimensions":
        """A random subject of stature ``height_m``: each length ``RATIOS[k] H (1 + spread
        RATIO_SD[k] z)``, z ~ N(0, 1) clipped to +-2.5 (draws in ``LENGTH_KEYS`` order)."""
        z = np.clip(rng.standard_normal(len(LENGTH_KEYS)), -2.5, 2.5)
        vals = {k: RATIOS[k] * height_m * (1.0 + spread * RATIO_SD[k] * zi) for k, zi in zip(LENGTH_KEYS, z)}
        return cls.from_height(height_m, vals)

    def lengths(self) -> dict[str, float]:
        """``{key: metres}`` for ``LENGTH_KEYS`` (the names of ``/body`` without ``_m``)."""
        return {k: float(getattr(self, f"{k}_m")) for k in LENGTH_KEYS}

    def with_lengths(self, values: dict[str, float]) -> "BodyDimensions":
        """A copy with some lengths replaced (keys of ``LENGTH_KEYS``, metres)."""
        import dataclasses

        return dataclasses.replace(self, **{f"{k}_m": float(v) for k, v in values.items()})

    @property
    def leg_length_m(self) -> float:
        """Hip joint centre to ankle joint centre with a straight knee."""
        return self.thigh_m + self.shank_m

    @property
    def hip_height_m(self) -> float:
        """Height of the hip joint centres above the floor when standing."""
        return self.thigh_m + self.shank_m + self.ankle_height_m

    def joint_offsets(self) -> dict[str, np.ndarray]:
        """Joint centre in its parent segment's frame (m), per joint (``r_parent_m``)."""
        out: dict[str, np.ndarray] = {}
        for side in ("l", "r"):
            s = 1.0 if side == "l" else -1.0
            out[f"hip_{side}"] = np.array([0.0, s * 0.5 * self.hip_separation_m, 0.0])
            out[f"knee_{side}"] = np.array([0.0, 0.0, -self.thigh_m])
            out[f"ankle_{side}"] = np.array([0.0, 0.0, -self.shank_m])
        return out

    def sole_points(self) -> dict[str, np.ndarray]:
        """Points on the sole, in the foot frame (m): the heel, the toe (the foot's distal end)
        and the ball (the metatarsal heads, ``BALL_FRACTION`` of the foot length from the heel:
        the pivot of the forefoot rocker while the heel rises)."""
        z = -self.ankle_height_m
        return {
            "heel": np.array([-0.2 * self.foot_length_m, 0.0, z]),
            "toe": np.array([0.8 * self.foot_length_m, 0.0, z]),
            "ball": np.array([(BALL_FRACTION - 0.2) * self.foot_length_m, 0.0, z]),
        }

    def antenna_lever_arm(self) -> np.ndarray:
        """Default head-worn GNSS antenna position in the pelvis frame (m)."""
        return np.array([0.0, 0.0, self.height_m - self.hip_height_m + 0.02])


def default_sensor_placement(dims: BodyDimensions) -> dict[str, np.ndarray]:
    """Nominal sensor position r^B_S (m) on each segment, in the segment frame.

    Pelvis: on the sacrum (lower back); thighs and shanks: lateral, at mid-segment;
    feet: on the instep. These follow where an MVN-style suit puts its trackers.
    """
    out = {"pelvis": np.array([-0.10, 0.0, 0.05])}
    for side in ("l", "r"):
        s = 1.0 if side == "l" else -1.0
        out[f"upper_leg_{side}"] = np.array([0.0, s * 0.08, -0.5 * dims.thigh_m])
        out[f"lower_leg_{side}"] = np.array([0.02, s * 0.05, -0.45 * dims.shank_m])
        out[f"foot_{side}"] = np.array([0.05, 0.0, -0.02])
    return out


@dataclass(frozen=True)
class SensorSet:
    """A named sensor configuration: which segments carry a sensor and which model is used.

    ``chain``: ``"full"`` (all segments and joints), ``"pelvis_feet"`` (pelvis and feet,
    each foot bound to its hip by a leg-length inequality), ``"none"`` (independent
    trackers, no joints).
    """

    name: str
    sensors: tuple[str, ...]
    chain: str
    description: str = ""
    segments: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        bad = [s for s in self.sensors if s not in SEGMENTS]
        if bad:
            raise ValueError(f"sensor set {self.name}: unknown segment(s) {bad}")
        if self.chain not in ("full", "pelvis_feet", "none"):
            raise ValueError(f"sensor set {self.name}: unknown chain {self.chain!r}")
        if not self.segments:
            object.__setattr__(self, "segments", SEGMENTS if self.chain == "full" else self.sensors)


SENSOR_SETS: dict[str, SensorSet] = {
    s.name: s
    for s in (
        SensorSet("full_lower_body", SEGMENTS, "full", "7 sensors: pelvis, thighs, shanks, feet"),
        SensorSet("pelvis_feet", ("pelvis", "foot_l", "foot_r"), "pelvis_feet", "pelvis and both feet"),
        SensorSet("feet", ("foot_l", "foot_r"), "none", "both feet, no joints"),
        SensorSet("single_pelvis", ("pelvis",), "none", "one tracker on the pelvis (GNSS)"),
        SensorSet("single_foot_l", ("foot_l",), "none", "one foot-mounted tracker (zero-velocity updates)"),
        SensorSet("single_foot_r", ("foot_r",), "none", "one foot-mounted tracker (zero-velocity updates)"),
    )
}
