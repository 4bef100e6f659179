"""``robust.contacts_gate``: the smoother's robust zero-velocity pass follows a residual the model
cannot explain at the least-squares solution, judged for all N applied updates at once (``family``,
Sidak), not the largest of N ordinary residuals (``instant``, each at ``gate_prob``)."""

import numpy as np
import pytest
import scipy.stats

from gnssmocap import api
from gnssmocap.errors import InputError
from gnssmocap.estimator.config import EstimatorConfig, Robust
from gnssmocap.estimator.estimate import contacts_gate, gnss_gate
from gnssmocap.sim import SimConfig, simulate


FAMILY = ["robust.contacts_gate=family"]


def test_family_gate_is_sidak_over_the_updates_and_instant_is_the_per_update_gate():
    assert EstimatorConfig().robust.contacts_gate == "instant"  # the default
    cfg = EstimatorConfig().with_overrides(FAMILY)
    assert contacts_gate(cfg, 1) == gnss_gate(cfg)  # one update: the per-update gate
    gates = [contacts_gate(cfg, n) for n in (1, 10, 300, 700, 5000)]
    assert all(b > a for a, b in zip(gates, gates[1:]))
    for n, g in zip((10, 300, 700, 5000), gates[1:]):
        ref = scipy.stats.chi2.isf(1.0 - cfg.robust.gate_prob ** (1.0 / n), 3)
        assert abs(g - ref) <= 1e-9 * ref, (n, g, ref)
    inst = EstimatorConfig().with_overrides(["robust.contacts_gate=instant"])
    assert contacts_gate(inst, 700) == gnss_gate(inst)
    off = EstimatorConfig().with_overrides(["robust.gate_prob=0"])
    assert contacts_gate(off, 700) == float("inf")
    with pytest.raises(InputError, match="contacts_gate"):
        Robust(contacts_gate="bonferroni")


@pytest.mark.slow
def test_false_stances_still_get_the_robust_pass(tmp_path):
    """The held-out ride whose false stances (a pedalling foot taken for stance: the gait-context
    test off) collapsed the estimate without the robust zero-velocity pass: their residuals are
    far beyond the family gate too, so the pass still follows and the ride stays near GNSS."""
    s = simulate(SimConfig(scenario="biking", seed=7717, duration_s=60.0, still_s=10.0))
    est = api.estimate(s, EstimatorConfig().with_overrides(["stance.swing_gyr_radps=0"] + FAMILY))
    assert any("zero-velocity instant(s) beyond the chi-square gate" in line for line in est.log), est.log
    path = tmp_path / "r.h5"
    api.save_result(est, path)
    m = api.evaluate(path, truth=s)
    assert est.converged
    assert m["pelvis_rmse_h_m"] < m["raw_gnss_rmse_h_m"]


@pytest.mark.slow
def test_ordinary_residuals_in_running_do_not_start_the_robust_pass():
    """The default 80 s walk of seed 1 runs from ~66 s; its least-squares solution's largest
    zero-velocity residual is chi2 ~17 at 73.5 s (a running stance whose foot is truly still),
    beyond the per-update gate (16.27) but an ordinary extreme of its ~460 updates: the family
    gate starts no robust pass there, the per-update one (the default) does (and so did every
    running window of a cut of the hour's walk, docs/solver.md)."""
    import re

    s = simulate(SimConfig(scenario="walking", seed=1, duration_s=80.0))
    new = api.estimate(s, EstimatorConfig().with_overrides(FAMILY), codegen=False)
    old = api.estimate(s, EstimatorConfig(), codegen=False)
    assert new.converged and old.converged, (new.stats.status, old.stats.status)
    line = [ln for ln in old.log if "zero-velocity instant(s) beyond the chi-square gate" in ln]
    assert line, old.log
    worst = float(re.search(r"chi2 (\d+(\.\d+)?)", line[0]).group(1))
    n = int(np.sum([np.sum(v) for v in new.stance.values()]))
    assert gnss_gate(EstimatorConfig()) < worst < contacts_gate(EstimatorConfig().with_overrides(FAMILY), n)
    assert not any("zero-velocity instant(s) beyond the chi-square gate" in ln for ln in new.log)
    # the same estimate but for the robust loss on those few updates (4 cm at most measured)
    dp = max(float(np.abs(new.sensors[k].p_L - old.sensors[k].p_L).max()) for k in new.sensors)
    assert dp < 0.1, dp
