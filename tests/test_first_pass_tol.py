"""``solver_options.first_pass_tol``: the smoother's least-squares pass solved loosely when the
robust zero-velocity pass may follow it reaches the same optimum as the default."""

from dataclasses import replace

import pytest

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.config import EstimatorConfig, SolverOptions
from gnssmocap.sim import SimConfig, simulate


def test_negative_tolerance_is_refused():
    with pytest.raises(InputError, match="first_pass_tol"):
        SolverOptions(first_pass_tol=-1.0)


@pytest.mark.slow
def test_same_optimum_as_the_default():
    s = simulate(SimConfig(scenario="walking", seed=5, still_s=3.0, duration_s=12.0))
    ref = api.estimate(s, EstimatorConfig(), codegen=False)
    loose = api.estimate(s, EstimatorConfig().with_overrides(["solver_options.first_pass_tol=1e-2"]), codegen=False)
    assert ref.converged and loose.converged, (ref.stats.status, loose.stats.status)
    # a second pass always follows the loose one (robust, or the same problem at tol)
    assert len(loose.stats.extra["passes"]) >= 2
    first_ref = ref.stats.extra.get("first_pass_iterations", ref.stats.iterations)
    assert loose.stats.extra["first_pass_iterations"] <= first_ref
    assert abs(loose.stats.cost - ref.stats.cost) <= 1e-6 * abs(ref.stats.cost)
    dp = max(float(abs(ref.sensors[k].p_L - loose.sensors[k].p_L).max()) for k in ref.sensors)
    assert dp < 1e-3


@pytest.mark.slow
def test_graduated_gnss_loss_ends_robust():
    """``robust.gnss_graduated``: a least-squares pass, then the robust GNSS loss from its
    solution; the estimate is of the robust problem (its cost differs from the least-squares one)."""
    s = simulate(SimConfig(scenario="biking", seed=5, still_s=3.0, duration_s=32.0))
    base = EstimatorConfig().with_terms(contacts=False)
    ref = api.estimate(s, base, codegen=False)
    grad = api.estimate(s, base.replace(robust=replace(base.robust, gnss_graduated=True)), codegen=False)
    assert ref.converged and grad.converged, (ref.stats.status, grad.stats.status)
    assert len(grad.stats.extra["passes"]) >= 2
    assert any("robust.gnss_graduated" in line for line in grad.log)
    # the same robust problem at the end: its optimum, within the non-convex loss' tolerance
    assert abs(grad.stats.cost - ref.stats.cost) <= 1e-4 * abs(ref.stats.cost)
