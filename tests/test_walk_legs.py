"""The out-and-back legs of a walk (``metrics.walk_legs``), the gait phase at the trial's
boundaries, and the gaitmap peer's track as ``benchmarks/real.py`` reads it (with a stand-in
for the peer's interpreter, so no gaitmap environment is needed)."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gnssmocap.estimator.metrics import walk_legs
from gnssmocap.estimator.stance import stance_agreement
from gnssmocap.io.session import ImuStream

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import real  # noqa: E402


def out_and_back(t: np.ndarray, out_m: float, back_m: float, lateral_m: float = 0.8, climb_m: float = 0.0) -> np.ndarray:
    """A synthetic track: still 0-1 s, out along a 30-deg heading 1-6 s, a U-turn 6-8 s
    (half circle of diameter ``lateral_m``), back 8-13 s, still after; z ramps by ``climb_m``."""
    h = np.deg2rad(30.0)
    fwd, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    p = np.zeros((len(t), 3))
    for i, ti in enumerate(t):
        if ti <= 1:
            xy = np.zeros(2)
        elif ti <= 6:
            xy = fwd * out_m * (ti - 1) / 5
        elif ti <= 8:
            a = np.pi * (ti - 6) / 2
            xy = fwd * (out_m + 0.5 * lateral_m * np.sin(a)) + left * 0.5 * lateral_m * (1 - np.cos(a))
        elif ti <= 13:
            xy = fwd * (out_m - back_m * (ti - 8) / 5) + left * lateral_m
        else:
            xy = fwd * (out_m - back_m) + left * lateral_m
        p[i, :2] = xy
        p[i, 2] = climb_m * min(max(ti - 1, 0) / 12, 1)
    return p


def test_walk_legs_on_a_synthetic_out_and_back_track():
    t = np.arange(0, 14.0, 0.01)
    p = out_and_back(t, 10.0, 9.4, climb_m=0.12)
    legs = walk_legs(t, p, trial_s=(1.0, 13.0), uturn_s=(6.0, 8.0))
    assert legs["out_m"] == pytest.approx(10.0, abs=1e-9)
    assert legs["back_m"] == pytest.approx(9.4, abs=1e-9)
    assert legs["start_to_end_m"] == pytest.approx(np.hypot(0.6, 0.8), abs=1e-9)
    assert legs["start_to_end_v_m"] == pytest.approx(0.12, abs=1e-9)
    # the turning point: the half circle's point farthest from the start (radius 0.4 m)
    a = np.linspace(0, np.pi, 100001)
    far = np.hypot(10.0 + 0.4 * np.sin(a), 0.4 * (1 - np.cos(a)))
    i = int(np.argmax(far))
    assert legs["to_turn_m"] == pytest.approx(far[i], abs=2e-3)  # the track's 0.01-s samples
    back_xy = np.array([10.0 - 9.4, 0.8])  # the end, in (forward, left)
    turn_xy = np.array([10.0 + 0.4 * np.sin(a[i]), 0.4 * (1 - np.cos(a[i]))])
    assert legs["from_turn_m"] == pytest.approx(np.linalg.norm(turn_xy - back_xy), abs=2e-3)
    # it does not use the U-turn's annotation
    assert walk_legs(t, p, (1.0, 13.0), (5.5, 8.5))["to_turn_m"] == legs["to_turn_m"]
    # the boundaries are read at the nearest time: a coarser grid (10 Hz) gives the same legs
    k = slice(None, None, 10)
    assert walk_legs(t[k], p[k], (1.0, 13.0), (6.0, 8.0))["back_m"] == pytest.approx(9.4, abs=1e-9)
    # a U-turn start read 0.5 s early loses 1 m of the out leg: the metric follows the boundaries
    assert walk_legs(t, p, (1.0, 13.0), (5.5, 8.0))["out_m"] == pytest.approx(9.0, abs=1e-9)
    with pytest.raises(ValueError):
        walk_legs(t, p[:-1], (1.0, 13.0), (6.0, 8.0))


def test_boundary_phases_from_the_annotations():
    # left swings 0.5-0.9, 1.5-1.9; right 1.0-1.4, 2.0-2.4 (s)
    trial = SimpleNamespace(swings_s={"foot_l": np.array([[0.5, 0.9], [1.5, 1.9]]), "foot_r": np.array([[1.0, 1.4], [2.0, 2.4]])},
                            trial_s=(0.5, 2.4), uturn_s=(1.6, 2.1))
    b = real.boundary_phases(trial)
    assert b["U-turn start"] == {"foot_l": "swing 25 %", "foot_r": "stance"}
    assert b["U-turn end"] == {"foot_l": "stance", "foot_r": "swing 25 %"}
    assert b["trial start"]["foot_l"] == "stance"  # at toe-off itself: not yet in swing


FAKE_PEER = r'''#!{python}
"""Stands in for gaitmap_peer.py: a straight 1 m/s track with N+1 states (the initial one
first, as gaitmap's RtsKalman gives) and ZUPTs on samples [0, 10) and [50, 60)."""
import json, sys
from pathlib import Path
import numpy as np
args = sys.argv[2:]
out = args[args.index("-o") + 1]
tdir = args[args.index("--trajectory") + 1] if "--trajectory" in args else None
runs = []
for s in [a for a in args if a.endswith(".npz")]:
    d = np.load(s)
    n = len(d["t_s"])
    p = np.zeros((n + 1, 3)); p[1:, 0] = d["t_s"] - d["t_s"][0] + 0.01
    for level in (True, False):
        if tdir:
            np.savez(Path(tdir) / (Path(s).stem + ("_on" if level else "_off") + ".npz"), p=p,
                     q_xyzw=np.tile([0, 0, 0, 1.0], (n + 1, 1)), zupt=np.array([[0, 10], [50, 60]]), rate_hz=100.0)
        runs.append({{"stream": s, "level_walking": level, "drift_3d_m": float(p[-1, 0])}})
json.dump({{"peer": "fake", "runs": runs}}, open(out, "w"))
'''


def test_the_peer_track_is_read_at_the_streams_samples(tmp_path):
    fake = tmp_path / "python"
    fake.write_text(FAKE_PEER.format(python=sys.executable))
    fake.chmod(0o755)
    t = np.arange(100) / 100.0
    st = ImuStream(name="f", segment="foot_r", t_s=t, acc_S=np.tile([0, 0, 9.81], (100, 1)), gyr_S=np.zeros((100, 3)))
    res = real.gaitmap_runs({"a": st}, python=fake, tracks=True)
    assert isinstance(res, dict), res
    run = res["a"]["off"]
    assert run["p"].shape == (100, 3) and run["zupt"].shape == (100,)
    # the initial state is dropped: p[i] is the state after sample i
    assert run["p"][0, 0] == pytest.approx(0.01) and run["p"][-1, 0] == pytest.approx(1.0)
    assert run["zupt"].sum() == 20 and run["zupt"][:10].all() and run["zupt"][50:60].all() and not run["zupt"][10:50].any()
    legs = walk_legs(t, run["p"], (0.0, 0.99), (0.5, 0.6))
    assert legs["out_m"] == pytest.approx(0.5) and legs["back_m"] == pytest.approx(0.39)
    # coverage of the peer's flags with the same function as ours: stance 0.45-0.62 holds ZUPTs
    a = stance_agreement(t, run["zupt"], np.array([[0.1, 0.45], [0.62, 0.9]]), (0.0, 0.99))
    assert a.stances == 1 and a.stances_with_zupt == 1 and a.flagged_in_swing == 0
    late = stance_agreement(t, run["zupt"], np.array([[0.1, 0.45], [0.55, 0.9]]), (0.0, 0.99))
    assert late.flagged_in_swing == 4  # 0.56-0.59 s fall inside the second swing
    # without tracks the runs carry none (the x-io figures)
    assert "p" not in real.gaitmap_runs({"a": st}, python=fake)["a"]["on"]


def test_the_peer_is_marked_unavailable_without_its_environment(tmp_path):
    st = ImuStream(name="f", segment="foot_r", t_s=np.arange(10) / 100.0, acc_S=np.zeros((10, 3)), gyr_S=np.zeros((10, 3)))
    assert real.gaitmap_runs({"a": st}, python=tmp_path / "no-python").startswith("unavailable")
    assert real.awinda_side_by_side([], "unavailable: x")[-2] == "gaitmap: unavailable: x"


def test_swing_flags_by_kind():
    trial = SimpleNamespace(swings_s={"foot_l": np.array([[1.0, 1.4], [3.0, 3.2]])}, trial_s=(0.0, 5.0), uturn_s=(2.9, 3.5))
    t = np.round(np.arange(0, 5.0, 0.01), 2)
    flags = np.isin(t, [0.5, 1.01, 1.2, 1.39, 3.1, 4.0])  # stance, at toe-off, mid-swing, at heel strike, U-turn, stance
    assert real.swing_flag_kinds(t, flags, trial, "foot_l") == {"at_event": 2, "in_uturn": 1, "elsewhere": 1}
