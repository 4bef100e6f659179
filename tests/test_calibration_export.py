"""The exported smoother with the body calibration on (``gnssmocap export-solver --horizon`` with
``calibrate.lengths`` / ``calibrate.mounts``): it carries the constant unknowns (segment
lengths, mount corrections) like the accelerometer biases, their priors as parameters and
their values in its solution (docs/export.md, docs/calibration.md)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.cli import main
from gnssmocap.estimator.config import EstimatorConfig
from gnssmocap.estimator.export import ExportedSolver
from gnssmocap.estimator.problem import Problem, make_spec

BOTH = ["calibrate.lengths=on", "calibrate.mounts=on"]
LENGTHS = ("thigh", "shank", "hip_separation")


@pytest.fixture(scope="module")
def calibrated_export(tmp_path_factory):
    d = tmp_path_factory.mktemp("calexp")
    session = api.simulate(scenario="walking", seed=3, still_s=4.0, duration_s=8.0)
    spath, out = d / "walk.h5", d / "solver"
    api.save_session(session, spath)
    args = ["export-solver", "--horizon", "12", "--session", str(spath), "-o", str(out)]
    assert main(args + [x for s in BOTH for x in ("--set", s)]) == 0
    return spath, out


def _lengths(est) -> np.ndarray:
    return np.array([est.stats.extra["calibration"]["lengths"][k]["estimate_m"] for k in LENGTHS])


def _mounts(est) -> dict:
    return {s: np.r_[v["correction_rad"], v["q_BS"]] for s, v in est.stats.extra["calibration"]["mounts"].items()}


def _same(a, b, tol=1e-8) -> None:
    assert set(a.segments) == set(b.segments)
    for seg in a.segments:
        assert np.abs(a.segments[seg].p_L - b.segments[seg].p_L).max() < tol, seg
        assert np.abs(a.segments[seg].q_L - b.segments[seg].q_L).max() < tol, seg
    assert np.abs(_lengths(a) - _lengths(b)).max() < tol
    ma, mb = _mounts(a), _mounts(b)
    assert set(ma) == set(mb) and len(ma) == 7
    for s in ma:
        assert np.abs(ma[s] - mb[s]).max() < tol, s
    for k in LENGTHS:
        assert abs(getattr(a.dims, f"{k}_m") - getattr(b.dims, f"{k}_m")) < tol, k


def test_manifest_lists_the_constant_unknowns_and_c_evaluates_them(calibrated_export, tmp_path):
    _, out = calibrated_export
    m = json.loads((out / "manifest.json").read_text())
    assert m["config"]["calibrate"] == {"lengths": "on", "mounts": "on"}
    const = {r["extra"]: r for r in m["variables"]["constant_extras"]}
    assert const["body"]["names"] == [f"{k}_m" for k in LENGTHS] and const["body"]["unit"] == "m"
    mounts = [k for k in const if k.startswith("mount.")]
    assert len(mounts) == 7 and all(const[k]["unit"] == "rad" and const[k]["size"] == 3 for k in mounts)
    assert len([k for k in const if k.startswith("mount_r.")]) == 7
    # after the accelerometer biases, contiguous up to n_x
    ends = sorted((r["offset"], r["offset"] + r["size"]) for r in const.values())
    last_ba = max(r["offset"] + r["size"] for r in m["variables"]["ba"])
    assert ends[0][0] == last_ba and ends[-1][1] == m["n_x"]
    assert all(a[1] == b[0] for a, b in zip(ends, ends[1:]))
    blocks = {b["block"] for b in m["variables"]["params"]}
    assert {"length_prior", "mount_prior", "mount_position_prior"} <= blocks
    # the plain-C assembler evaluates the calibrated problem as Python does, and the constants enter it
    if shutil.which("make"):
        subprocess.run(["make", "-s"], cwd=out, check=True, capture_output=True)
    st = m["structure"]
    prob = Problem(make_spec(st["sensors"], st["chain"], m["problem_bin"]["n_inst"], EstimatorConfig.from_dict(m["config"]),
                             st["has_gnss"], st["antenna_segment"], height_pairs=tuple(tuple(x) for x in st["spec"]["height_pairs"])))
    nlp = prob.nlp
    assert (nlp.n_x, nlp.n_p, nlp.n_g) == (m["n_x"], m["n_p"], m["n_g"])
    rng = np.random.default_rng(5)
    x, p = rng.normal(size=nlp.n_x), np.abs(rng.normal(size=nlp.n_p)) + 0.1

    def c_eval(x):
        x.astype("<f8").tofile(tmp_path / "x.bin")
        p.astype("<f8").tofile(tmp_path / "p.bin")
        run = subprocess.run([str(out / "example"), str(out / "problem.bin"), str(tmp_path / "x.bin"), str(tmp_path / "p.bin")],
                             capture_output=True, text=True, check=True)
        return json.loads(run.stdout)

    got = c_eval(x)
    f, grad = nlp.fun_options["grad_f"](x, p)
    f, grad = float(f), np.asarray(grad).ravel()
    assert abs(got["f"] - f) <= 1e-12 * abs(f)
    assert np.allclose(got["grad"], grad, rtol=1e-12, atol=1e-12 * np.max(np.abs(grad)))
    assert np.allclose(got["g"], np.asarray(nlp.g_fun(x, p)).ravel(), rtol=1e-12, atol=1e-12)
    b = np.arange(const["body"]["offset"], const["body"]["offset"] + 3)
    assert np.all(np.abs(np.asarray(got["grad"])[b]) > 0)  # the lengths enter the objective
    x[b[0]] += 0.05
    assert c_eval(x)["f"] != got["f"]


@pytest.mark.slow
def test_exported_calibrated_smoother_equals_the_in_process_one(calibrated_export):
    """Same states, lengths and mounts from the exported directory's library as from the
    in-process smoother; and a moved length prior moves both results alike (the prior is a
    parameter the exported solver reads, not a constant compiled into it)."""
    spath, out = calibrated_export
    sol = ExportedSolver.open(out)
    assert sol.config.calibrate.lengths == "on" and sol.config.calibrate.mounts == "on"
    session = api.load_session(spath)
    exp = api.estimate(session, sol.config, codegen=sol)
    ref = api.estimate(session, EstimatorConfig().with_overrides(BOTH), codegen=False)
    assert exp.converged and ref.converged
    assert exp.stats.extra.get("codegen", {}).get("solver_dir") == str(out)
    _same(exp, ref)
    # a measured thigh 3 cm longer than the estimate, held tightly: both results follow it
    tight = ["sigmas.measured_length_m=1e-4"]
    thigh = float(_lengths(ref)[0]) + 0.03
    moved = dataclasses.replace(session, subject=dataclasses.replace(session.subject, segment_lengths_m={"thigh": thigh}))
    exp2 = api.estimate(moved, sol.config.with_overrides(tight), codegen=sol)
    ref2 = api.estimate(moved, EstimatorConfig().with_overrides(BOTH + tight), codegen=False)
    assert exp2.converged and ref2.converged
    assert exp2.stats.extra["calibration"]["lengths"]["thigh"]["source"] == "measured"
    assert exp2.dims.thigh_m - exp.dims.thigh_m > 0.02
    _same(exp2, ref2)


def test_estimate_refuses_a_calibration_switch_the_export_lacks(calibrated_export, tmp_path, capsys):
    spath, out = calibrated_export
    assert main(["estimate", str(spath), "--solver-dir", str(out), "-o", str(tmp_path / "r.h5"), "-q",
                 "--set", "calibrate.mounts=off"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "calibrate.mounts" in err[0] and "export again" in err[0]
    assert not (tmp_path / "r.h5").exists()


@pytest.mark.slow
def test_exported_solver_skips_the_graduated_gnss_pass(calibrated_export):
    """The library has the robust GNSS stage only: with ``robust.gnss_graduated`` the exported
    solver solves with the robust loss from the start (and says so) instead of refusing, and
    gets what it gets without the graduation."""
    spath, out = calibrated_export
    sol = ExportedSolver.open(out)
    session = api.load_session(spath)
    grad = api.estimate(session, sol.config.with_overrides(["robust.gnss_graduated=true"]), codegen=sol)
    plain = api.estimate(session, sol.config, codegen=sol)
    assert grad.converged and plain.converged
    assert any("robust.gnss_graduated skipped" in m for m in grad.log)
    assert not any("robust.gnss_graduated" in m for m in plain.log)
    _same(grad, plain, tol=1e-12)
