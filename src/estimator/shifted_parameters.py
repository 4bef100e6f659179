"""The filter window's parameter vector moved by one instant per step instead of refilled.

When the filter's window slides from [s - 1, k - 1] to [s, k] (the same problem, the steady
state), every stage row of the new window but those that reach the newest instant k has the
parameters of a row of the old window: the one whose variables lie one instant later (node
terms at the same absolute instant, the dynamics over the same interval). So the new vector is
a gather of the old one (``src``), the newest instant's slots are written from values filled
ahead in chunks (``tails``: one ``Problem.parameters`` call over a whole window serves its
n - 1 later instants), and the arrival prior's slots from the new arrival prior. The rows
that only touch constants (calibration priors, the GNSS error model's constants) keep their
slots. A full refill costs ~2 ms of Python per step whatever the window's length (the same
for a 2-instant window); the shift is one gather.

What the shift cannot carry, the caller refills in full (``Problem.parameters``): the first
step of a problem shape, a step whose GNSS epoch the gate rejects, and the stance-height
prior's node form (its anchors follow the filter's own estimates, which change inside the
window). ``tests/test_filter_step_cost.py`` checks the shifted vector against the full refill (equal to
0.0) over a multi-step run.
"""

from __future__ import annotations

import numpy as np

#: the stage whose parameters are the filter's arrival prior, written at every step
PRIOR_STAGE = "arrival"


class ShiftedParameters:
    """The index maps of one window problem (``Problem``): ``ok`` is False when some stage
    row has no counterpart one instant later or earlier (then the caller refills in full)."""

    def __init__(self, problem):
        self.problem = problem
        L = problem.layout
        S, n = L.per_step, L.n_inst
        ba0 = L.ba_off
        n_p = problem.params.n_p
        self.n_inst = n
        self.src = np.arange(n_p)  # new[i] = old[src[i]] outside ``fresh`` and ``prior``
        fresh_rows = []  # (par_idx rows) written from the tails
        prior = []
        self.ok = n >= 2
        lookups = []
        for st in problem.nlp.stages:
            vi, pi = st.var_idx, st.par_idx
            if not pi.shape[1]:
                continue
            if st.name == PRIOR_STAGE:
                prior.append(pi.ravel())
                continue
            if st.name == "departure":  # the windowed smoother's; never in a filter window
                self.ok = False
            per = vi < ba0  # per-instant variables (the rest: constants, unchanged by a shift)
            if not per.any():
                continue
            key = {tuple(r): i for i, r in enumerate(vi.tolist())}
            lookups.append((st, per, key))
            later = np.where(per, vi + S, vi)  # the same row one instant later
            for r in range(len(vi)):
                r2 = key.get(tuple(later[r].tolist()))
                if r2 is not None and not (per[r] & (vi[r] + S >= ba0)).any():
                    self.src[pi[r]] = pi[r2]
                else:
                    fresh_rows.append((st, r))
        self.prior = np.concatenate(prior) if prior else np.zeros(0, dtype=np.int64)
        self.fresh = (np.concatenate([st.par_idx[r] for st, r in fresh_rows]) if fresh_rows
                      else np.zeros(0, dtype=np.int64))
        # the newest rows' slots at window position j (1 .. n-1): the same rows moved back by
        # n - 1 - j instants, so that one refill at k0 gives the tails of instants k0 + j
        keys = {st.name: (per, key) for st, per, key in lookups}
        self.back = {}
        for j in range(1, n):
            d = (n - 1 - j) * S
            idx = []
            for st, r in fresh_rows:
                per, key = keys[st.name]
                r2 = key.get(tuple(np.where(per[r], st.var_idx[r] - d, st.var_idx[r]).tolist()))
                if r2 is None:
                    self.ok = False
                    break
                idx.append(st.par_idx[r2])
            if not self.ok:
                break
            self.back[j] = np.concatenate(idx) if idx else np.zeros(0, dtype=np.int64)
        self._tails: dict[int, np.ndarray] = {}

    def tails(self, full: np.ndarray, k0: int) -> None:
        """Keep the newest-instant values of instants k0 + 1 .. k0 + n - 1 from ``full``, the
        vector refilled for the window starting at k0."""
        for j, idx in self.back.items():
            self._tails[k0 + j] = full[idx]

    def has_tail(self, k: int) -> bool:
        return k in self._tails

    def shift(self, p_prev: np.ndarray, k: int, arrival) -> np.ndarray:
        """The vector of the window ending at k from the previous window's ``p_prev`` (ending at
        k - 1), the kept tail of instant k and the new arrival prior ``(z_bar, g, H)``."""
        p = p_prev[self.src]
        p[self.fresh] = self._tails.pop(k)
        if len(self.prior):
            z_bar, g, H = arrival
            p[self.prior] = np.concatenate([z_bar, g, np.asarray(H).T.ravel()])
        for kk in [kk for kk in self._tails if kk < k]:  # instants already passed
            del self._tails[kk]
        return p
