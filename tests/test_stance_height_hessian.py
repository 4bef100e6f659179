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
