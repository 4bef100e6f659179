"""The loop-closure decomposition (``metrics.loop_closure_fits``): on a synthetic closed walk
with one known error put in, the matching one-parameter model recovers it and closes the loop,
the others do not; a closed loop needs none."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gnssmocap.estimator.metrics import loop_closure_fits

RATE_HZ = 10.0


def rounded_loop(n_laps: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A closed walk at 1.4 m/s around a 6 x 3 m rectangle with 1-m-radius corners (anticlockwise),
    strides of 1.4 m: times (s), positions (N, 3) m, heading change since the start (rad), stance
    times (s). Stances are instants of zero velocity every 1 s, as a foot's."""
    straight = [6.0, 3.0, 6.0, 3.0]
    r = 1.0
    pieces = []  # (length, curvature)
    for L in straight:
        pieces += [(L, 0.0), (0.5 * math.pi * r, 1.0 / r)]
    total = sum(L for L, _ in pieces) * n_laps
    v = 1.4
    t = np.arange(0.0, math.ceil(total / v) + 1e-9, 1.0 / RATE_HZ)
    # a foot: the arc length advances in 1-s strides (still at each whole second) by a smooth step
    s = v * (np.floor(t) + 0.5 * (1 - np.cos(math.pi * (t - np.floor(t)))))
    s = np.minimum(s, total)
    lap = sum(L for L, _ in pieces)
    ds = 1e-3
    grid = np.arange(0.0, total + ds, ds)
    kappa = np.zeros_like(grid)
    acc = 0.0
    for i, g in enumerate(grid):
        x = g % lap
        acc = 0.0
        for L, kap in pieces:
            if x < acc + L:
                kappa[i] = kap
                break
            acc += L
    psi_g = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    x_g = np.concatenate([[0.0], np.cumsum(np.cos(psi_g[:-1]) * ds)])
    y_g = np.concatenate([[0.0], np.cumsum(np.sin(psi_g[:-1]) * ds)])
    p = np.stack([np.interp(s, grid, x_g), np.interp(s, grid, y_g), np.zeros_like(s)], 1)
    p[:, :2] -= (p[-1, :2] - p[0, :2]) * (s / total)[:, None]  # close it exactly (integration error ~mm)
    psi = np.interp(s, grid, psi_g)
    stance_t = np.arange(0.0, t[-1] + 1e-9, 1.0)
    return t, p, psi, stance_t


def _redisplace(p: np.ndarray, dp: np.ndarray) -> np.ndarray:
    out = np.zeros_like(p)
    out[1:, :2] = np.cumsum(dp, axis=0)
    return out + p[0]


def test_a_closed_loop_needs_no_correction():
    t, p, psi, st = rounded_loop()
    f = loop_closure_fits(t, p, psi, st)
    assert f["C_m"] < 1e-9
    assert abs(f["turn_deg"] - 360.0) < 0.5
    assert abs(f["heading_rate_dps"]) < 0.01 and abs(f["turn_scale_pct"]) < 0.05


def test_a_heading_drift_is_recovered_and_closes_the_loop():
    t, p, psi, st = rounded_loop()
    b = math.radians(0.05)  # deg/s: a gyro bias error about up
    dp = np.diff(p[:, :2], axis=0)
    tm = 0.5 * (t[1:] + t[:-1]) - t[0]
    c, s = np.cos(b * tm), np.sin(b * tm)
    dpb = np.stack([c * dp[:, 0] - s * dp[:, 1], s * dp[:, 0] + c * dp[:, 1]], 1)
    pb = _redisplace(p, dpb)
    f = loop_closure_fits(t, pb, psi + b * (t - t[0]), st)
    assert f["C_m"] > 0.05  # the error is there ...
    assert f["heading_rate_dps"] == pytest.approx(0.05, rel=0.02)  # ... the heading model finds it
    assert f["heading_left_m"] < 0.1 * f["C_m"]
    assert f["length_left_m"] > 0.5 * f["C_m"]  # and a length drift cannot close it


def test_a_length_drift_is_recovered_and_closes_the_loop():
    t, p, psi, st = rounded_loop()
    a = 0.02 / 60.0  # +2 % per minute
    dp = np.diff(p[:, :2], axis=0)
    tm = 0.5 * (t[1:] + t[:-1]) - t[0]
    pa = _redisplace(p, dp * (1 + a * tm)[:, None])
    f = loop_closure_fits(t, pa, psi, st)
    assert f["C_m"] > 0.02
    assert f["length_drift_pct_per_min"] == pytest.approx(-2.0, rel=0.05)  # the correction undoes it
    assert f["length_left_m"] < 0.1 * f["C_m"]
    assert f["heading_left_m"] > 0.5 * f["C_m"]


def test_a_turn_scale_error_is_told_from_a_heading_drift_over_two_laps():
    # over two laps the turn is not proportional to the time at the corners, so the two differ
    t, p, psi, st = rounded_loop(2.0)
    k = 0.005  # +0.5 % gyro scale about up
    dp = np.diff(p[:, :2], axis=0)
    pm = 0.5 * (psi[1:] + psi[:-1])
    c, s = np.cos(k * pm), np.sin(k * pm)
    pk = _redisplace(p, np.stack([c * dp[:, 0] - s * dp[:, 1], s * dp[:, 0] + c * dp[:, 1]], 1))
    f = loop_closure_fits(t, pk, psi * (1 + k), st)
    assert f["turn_scale_pct"] == pytest.approx(0.5, rel=0.05)
    assert f["turn_scale_left_m"] < 0.1 * f["C_m"]


def test_mismatched_shapes_are_refused():
    t, p, psi, st = rounded_loop()
    with pytest.raises(ValueError):
        loop_closure_fits(t[:-1], p, psi, st)
