"""``solver_options.stance_height_hessian``: the smoother's stance-height pairs with the clipped
curvature in the first pass and the loss's exact Hessian from its solution (``exact-final``)
reach the clipped smoother's optimum."""

from dataclasses import replace

import numpy as np
import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.config import EstimatorConfig, SolverOptions
from gnssmocap.sim import SimConfig, simulate


def test_unknown_choice_and_tolerance_are_refused():
    with pytest.raises(InputError, match="stance_height_hessian"):
        SolverOptions(stance_height_hessian="exact-always")
    with pytest.raises(InputError, match="stance_height_switch_tol"):
        SolverOptions(stance_height_switch_tol=0.0)


def test_the_exact_form_has_its_own_structure_key():
    """The exact form is another compiled structure; the clipped form's key is the former one
    (its compiled code stays cached)."""
    from gnssmocap.estimator.spec import ProblemSpec
    from gnssmocap.estimator.config import Terms

    base = ProblemSpec(sensors=("foot_l",), segments={"foot_l": "foot_l"}, n_inst=3, terms=Terms(), chain="none",
                       antenna_sensor=None, feet=("foot_l",), height_pairs=(("foot_l", 2, 0),))
    exact = replace(base, stance_height_hessian="exact")
    assert base.key() != exact.key()
    assert "stance_height_hessian" not in base.key()


def _stance_height_losses(est_problem) -> list[str]:
    return [s.loss for s in est_problem.nlp.stages if s.name == "stance_height"]


@pytest.mark.slow
def test_exact_final_reaches_the_clipped_optimum():
    s = simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=16.0))
    keep_ref: dict = {}
    keep_new: dict = {}
    from gnssmocap.estimator import estimate as E

    orig = E.run_smoother

    def run(*a, keep=None, **k):  # the last pass's problem, to see which Hessian it had
        return orig(*a, keep=run.keep, **k)

    E.run_smoother = run
    try:
        run.keep = keep_ref
        ref = api.estimate(s, EstimatorConfig().with_overrides(["solver_options.stance_height_hessian=clipped"]),
                           codegen=False)
        run.keep = keep_new
        new = api.estimate(s, EstimatorConfig().with_overrides(["solver_options.stance_height_hessian=exact-final"]),
                           codegen=False)
    finally:
        E.run_smoother = orig
    assert ref.converged and new.converged, (ref.stats.status, new.stats.status)
    # the clipped pass then at least one pass with the exact Hessian of the loss
    assert len(new.stats.extra["passes"]) >= 2
    assert _stance_height_losses(keep_ref["problem"]) == ["geman+clipped"]
    assert _stance_height_losses(keep_new["problem"]) == ["geman"]
    # the same minimum (or a lower one), the same states
    assert new.stats.cost <= ref.stats.cost * (1 + 1e-6)
    dp = max(float(np.abs(ref.sensors[k].p_L - new.sensors[k].p_L).max()) for k in ref.sensors)
    assert dp < 1e-3


@pytest.mark.slow
def test_a_failed_exact_pass_is_solved_again_clipped(monkeypatch):
    """Where the exact (indefinite) curvature cannot finish a pass (a stiff joint penalty ends it
    in Error_In_Step_Computation, a stiff zero-velocity sigma sends it off until its budget),
    the estimate is solved again from the initial guess with the clipped curvature: the former
    path exactly, so the result is the clipped smoother's to the bit; the abandoned passes are
    counted and the log says so. The failure is forced here on every exact pass."""
    from gnssmocap.estimator import solve as S

    s = simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=16.0))
    ref = api.estimate(s, EstimatorConfig().with_overrides(["solver_options.stance_height_hessian=clipped"]),
                       codegen=False)
    orig = S.run
    exact_passes = []

    def run(solver, nlp, *a, **k):
        out = orig(solver, nlp, *a, **k)
        if any(st.name == "stance_height" and st.loss == "geman" for st in nlp.stages):
            exact_passes.append(out[3].iterations)
            out[3].converged = False
            out[3].status = "Error_In_Step_Computation"
        return out

    monkeypatch.setattr(S, "run", run)
    cfg = EstimatorConfig().with_overrides(["solver_options.stance_height_hessian=exact-final"])
    new = api.estimate(s, cfg, codegen=False)
    assert len(exact_passes) == 1, "one exact pass, then the clipped path"
    assert new.converged, new.stats.status
    assert any("solved again from the initial guess with the clipped one" in line for line in new.log)
    assert new.config == cfg  # the configuration asked for is the one recorded
    assert new.stats.extra["stance_height_exact_failed"] == "Error_In_Step_Computation"
    # the abandoned passes (the loose clipped one, the exact one) are counted before the former path's
    n_ref = len(ref.stats.extra.get("passes", [ref.stats.iterations]))
    assert new.stats.extra["passes"][2:] == ref.stats.extra.get("passes", [ref.stats.iterations])
    assert len(new.stats.extra["passes"]) == 2 + n_ref
    assert new.stats.iterations == ref.stats.iterations + sum(new.stats.extra["passes"][:2])
    # the former path: the clipped smoother's result exactly
    assert new.stats.cost == ref.stats.cost
    for k in ref.sensors:
        np.testing.assert_array_equal(new.sensors[k].p_L, ref.sensors[k].p_L)
    # the log holds the former path's lines once, not the abandoned attempt's as well
    assert [ln for ln in new.log if "smoother:" not in ln] == [ln for ln in ref.log if "smoother:" not in ln]


@pytest.mark.slow
def test_an_exact_pass_that_runs_on_is_stopped_at_its_budget(monkeypatch):
    """An exact pass gets at most max(EXACT_PASS_MIN_ITER, 2 x the clipped pass' iterations)
    iterations; past them it has left the minimum's basin, and the estimate is solved again
    clipped. Forced here with a budget of 0 iterations (the clipped pass stopped at the switch
    tolerance, so the exact one's start is not converged)."""
    from gnssmocap.estimator import estimate as E

    s = simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=16.0))
    ref = api.estimate(s, EstimatorConfig().with_overrides(["solver_options.stance_height_hessian=clipped"]),
                       codegen=False)
    monkeypatch.setattr(E, "_exact_pass_budget", lambda min_iter, first_pass_iterations: 0)
    new = api.estimate(s, EstimatorConfig().with_overrides(["solver_options.stance_height_hessian=exact-final"]),
                       codegen=False)
    assert new.converged, new.stats.status
    assert new.stats.extra["stance_height_exact_failed"] == "Maximum_Iterations_Exceeded (budget 0)"
    assert new.stats.extra["passes"][1] == 0
    assert new.stats.cost == ref.stats.cost


def test_robust_then_exact_choice_is_checked():
    with pytest.raises(InputError, match="robust_then_exact"):
        SolverOptions(robust_then_exact="both")
    assert SolverOptions().robust_then_exact == "separate"


def _passes_losses(monkeypatch, s, mode):
    """(contacts loss, stance-height loss, iterations, converged) of every IPOPT pass of an
    estimate whose least-squares pass is made to find one zero-velocity outlier (so the robust
    loss on the zero-velocity updates is switched on together with the exact curvature)."""
    from gnssmocap.estimator import estimate as E
    from gnssmocap.estimator import solve as S

    orig_run, orig_out = S.run, E.contact_outliers
    seen = []

    def run(solver, nlp, *a, **k):
        out = orig_run(solver, nlp, *a, **k)
        loss = {st.name: st.loss for st in nlp.stages if st.name in ("contacts", "stance_height")}
        seen.append((loss.get("contacts"), loss.get("stance_height"), out[3].iterations, out[3].converged))
        return out

    def outliers(problem, x, p, cfg):
        found = orig_out(problem, x, p, cfg)
        return found or [(problem.spec.feet[0], 0, 100.0)]

    monkeypatch.setattr(S, "run", run)
    monkeypatch.setattr(E, "contact_outliers", outliers)
    cfg = EstimatorConfig().with_overrides([f"solver_options.robust_then_exact={mode}"])
    est = api.estimate(s, cfg, codegen=False)
    monkeypatch.setattr(S, "run", orig_run)
    monkeypatch.setattr(E, "contact_outliers", orig_out)
    return est, seen


@pytest.mark.slow
def test_a_robust_loss_switched_on_is_solved_clipped_before_the_exact_pass(monkeypatch):
    """``robust_then_exact = "separate"``: when the least-squares pass switches the robust loss
    on the zero-velocity updates on, the next pass has that loss with the clipped curvature, and
    only the pass after it the exact one (``"together"``: both in one pass, where the running
    windows of an hour's walk ran past the exact pass' budget); both reach the same minimum."""
    s = simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=16.0))
    sep, seen_sep = _passes_losses(monkeypatch, s, "separate")
    tog, seen_tog = _passes_losses(monkeypatch, s, "together")
    assert sep.converged and tog.converged, (sep.stats.status, tog.stats.status)
    # (contacts loss, stance-height loss) per pass: the first pass least squares and clipped
    assert [x[:2] for x in seen_sep[:3]] == [(None, "geman+clipped"), ("huber", "geman+clipped"), ("huber", "geman")]
    assert [x[:2] for x in seen_tog[:2]] == [(None, "geman+clipped"), ("huber", "geman")]
    assert all(x[3] for x in seen_sep)
    # the same minimum
    assert abs(sep.stats.cost - tog.stats.cost) <= 1e-6 * abs(tog.stats.cost)
    dp = max(float(np.abs(sep.sensors[k].p_L - tog.sensors[k].p_L).max()) for k in sep.sensors)
    assert dp < 1e-3
