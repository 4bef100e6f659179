"""Messages for people: warnings as one-line notes, summaries without "nan", progress counts that
agree with the summary, and the same flag meaning the same thing in every command."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from gnssmocap.cli import build_parser
from gnssmocap.cli.messages import estimate_summary, warnings_as_notes
from gnssmocap.estimator.gnss_prep import PreprocessWarning
from gnssmocap.estimator.solve import _Progress


def test_a_warning_is_one_note_line_without_its_source(capsys):
    with warnings_as_notes("estimate", debug=False):
        warnings.warn("GNSS: 2 epoch(s) dropped\n  (outside the span)", PreprocessWarning, stacklevel=1)
    err = capsys.readouterr().err
    assert err == "gnssmocap estimate: note: GNSS: 2 epoch(s) dropped (outside the span)\n"


def test_debug_keeps_pythons_warning_format():
    before = warnings.showwarning
    with warnings_as_notes("estimate", debug=True):
        assert warnings.showwarning is before  # GNSSMOCAP_DEBUG=1: Python's format, with the source line
    with warnings_as_notes("estimate", debug=False):
        assert warnings.showwarning is not before
    assert warnings.showwarning is before


def _stats(**kw):
    base = dict(status="Solve_Succeeded", iterations=12, wall_s=3.0, build_s=1.0, t_function_s=0.5,
                t_linear_algebra_s=1.2, cost=65.6, max_violation=1e-10, extra={})  # fmt: skip
    base.update(kw)
    return SimpleNamespace(**base)


def test_filter_summary_has_its_own_totals_and_no_nan():
    est = SimpleNamespace(solver="filter", t_s=np.zeros(81),
                          stats=_stats(iterations=219, cost=math.nan, extra={"steps": 81, "median_iterations": 3.0}))
    line = estimate_summary(est, "r.h5")
    assert "nan" not in line.lower() and "81 steps" in line and "219 solver iterations" in line
    assert "functions 0.5 s" in line and "linear algebra 1.2 s" in line and line.endswith("-> r.h5")
    # a missing timing reads n/a, never nan
    est.stats.t_function_s = math.nan
    assert "functions n/a" in estimate_summary(est, "r.h5")


def test_calibrated_filter_summary_says_the_calibrations_share_of_the_build():
    extra = {"steps": 81, "median_iterations": 2.0, "filter_calibration": {"catch_up_s": 6.25}}
    line = estimate_summary(SimpleNamespace(solver="filter", t_s=np.zeros(81), stats=_stats(build_s=7.5, extra=extra)), "r.h5")
    assert "(build 7.5 s of which calibration 6.2 s," in line


def test_smoother_summary_says_iterations_and_cost():
    line = estimate_summary(SimpleNamespace(solver="smoother", t_s=np.zeros(5), stats=_stats()), "r.h5")
    assert line.startswith("smoother: Solve_Succeeded after 12 iterations") and "cost 65.6" in line


def test_progress_counts_ipopts_iterations_across_passes(capsys):
    x = ca.SX.sym("x", 2)
    nlp = {"x": x, "f": (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2, "g": x[0] + x[1]}
    cb = _Progress(2, 1, 0, "test", np.array([-10.0]), np.array([10.0]))
    solver = ca.nlpsol("s", "ipopt", nlp, {"iteration_callback": cb, "print_time": False,
                                             "ipopt": {"print_level": 0, "sb": "yes"}})  # fmt: skip
    solver(x0=[-1.2, 1.0], lbg=-10, ubg=10)
    first = int(solver.stats()["iter_count"])
    assert first > 3 and cb.it == first
    cb.new_pass()
    solver(x0=[0.5, 0.5], lbg=-10, ubg=10)
    second = int(solver.stats()["iter_count"])
    assert cb.it == first + second
    cb.finish()
    last = capsys.readouterr().err.rstrip("\n").split("\r")[-1]
    assert f"iter {first + second:4d}" in last


def test_the_same_flag_means_the_same_thing_in_every_command():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices
    for name, parser_ in sub.items():
        flags = {s: a for a in parser_._actions for s in a.option_strings}
        if name in ("demo", "estimate", "ablate", "record"):  # the commands with progress lines
            assert "-q" in flags and flags["-q"] is flags["--quiet"], name
        if "--output-dir" in flags:  # a folder: -o is the old spelling of the same option
            assert flags["-o"] is flags["--output-dir"], name
        elif "-o" in flags:  # a file
            assert flags["-o"].metavar in (None, "SESSION", "SESSION.h5", "OUT"), name
    for argv in (["record", "--gnss", "loop://", "-o", "x.h5", "-q"],
                 ["plot", "r.h5", "--output-dir", "figs"], ["plot", "r.h5", "-o", "figs"],
                 ["export-solver", "--window", "3", "--output-dir", "d"], ["export-solver", "--window", "3", "-o", "d"],
                 ["estimate", "s.h5", "-o", "r.h5", "--max-solve-time", "5"], ["estimate", "s.h5", "-o", "r.h5", "--max-time", "5"]):  # fmt: skip
        args = parser.parse_args(argv)
        assert args.command == argv[0]
    assert parser.parse_args(["estimate", "s.h5", "-o", "r.h5", "--max-time", "5"]).max_time == 5.0


@pytest.mark.parametrize("command", ["demo", "evaluate", "ablate", "plot", "export-solver", "estimate", "record"])
def test_help_points_to_the_metrics_document_not_a_missing_spec(command, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    assert "SPEC" not in capsys.readouterr().out


def test_every_metric_has_one_name_one_label_and_a_definition():
    from gnssmocap.estimator.metrics import METRIC_LABELS
    from gnssmocap.study.ablation import SPEC_METRICS, STUDY_METRICS, SUMMARY_COLUMNS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "metrics.md").read_text()
    rows = {line.split("|")[1].strip().strip("`"): line.split("|")[2].strip()
            for line in doc.splitlines() if line.startswith("| `")}  # fmt: skip
    assert len(set(METRIC_LABELS.values())) == len(METRIC_LABELS)  # no two metrics share a label
    for key, label in METRIC_LABELS.items():
        assert rows.get(key) == label, key  # defined in docs/metrics.md under the same label
    for key in (*SPEC_METRICS, *STUDY_METRICS):
        assert key in METRIC_LABELS, key
    assert all(label == METRIC_LABELS[key] for key, label, _ in SUMMARY_COLUMNS)
    assert METRIC_LABELS["drift_pct"] != METRIC_LABELS["displacement_drift_pct"]
