"""An SQP / Gauss-Newton backend beside IPOPT (``solver_options.backend = "gauss-newton"``).

The same assembled NLP (``gnssmocap.estimator.assembly``: the same stage functions, compiled
or in-process, the same hard constraints) is solved by equality-constrained Newton-type steps:
at the iterate x with multipliers lambda,

    [ H + delta I   J^T ] [ dx         ]   [ -grad f(x) ]
    [ J             0   ] [ lambda_new ] = [ -g(x)      ]

with J the constraint Jacobian and, per ``solver_options.gn_step``:

- ``"sqp"`` (default): H the Hessian of the Lagrangian f + lambda^T g as IPOPT uses it (the
  cost's exact Hessian by default, ``solver_options.hessian``, and the constraints' curvature
  at the current multipliers). The KKT matrix is factorised as L D L^T by ``qdldl`` (AMD
  ordering once, a numeric refactorization per iteration) in the quasi-definite form
  ``[H + (delta + 1e-8) I, J^T; J, -1e-13 I]``; by Sylvester's law of inertia the signs of D
  count the positive and negative eigenvalues, and delta is raised (IPOPT's inertia
  correction, Waechter & Biegler 2006, section 3.1) until there are n positive and m negative
  ones, i.e. ``H + delta I`` is positive definite on the constraints' null space. Delta starts
  from a tenth of the last iteration's (zero once small) and is raised tenfold when the line
  search cuts the step below ``STEP_RETRY`` (a Levenberg-Marquardt-like damping that fades as
  the steps become full). Iterative refinement against the unregularised matrix, each block to
  its own scale, removes the static regularisation. Quadratic convergence near a regular
  optimum.
- ``"structured"``: the ``"sqp"`` step (same Hessian, inertia correction, line search and
  termination) with the KKT system solved on the problem's structure
  (``gnssmocap.estimator.structured_kkt``): the constraints eliminated per instant in the
  quasi-definite form, the primal system ``H + delta I + J^T J / eps`` factorised as a
  block-tridiagonal Cholesky over the instants with the constants and the few couplings
  between instants further apart in a bordered block; a failed Cholesky is the inertia test
  (delta raised). A problem without that structure falls back to ``"sqp"`` with a note.
- ``"gauss-newton"``: H the assembled Gauss-Newton Hessian of the cost (J_r^T J_r for the
  least-squares stages, the IRLS weight for robust ones, the quadratic stages' own matrix; the
  constraints linearised, their curvature left out), delta raised only when the step is not a
  descent direction of the merit function; the KKT matrix factorised by SuperLU
  (``scipy.sparse.linalg.splu``) in a banded ordering: the layout orders the variables by
  instant, and each constraint row is placed right after the last variable it touches, so the
  matrix is banded in time; the constant unknowns (accelerometer biases and whatever constants
  a layout appends after them) come last in the layout and form a bordered (arrowhead) block,
  made quasi-definite by a tiny regularisation (stable without pivoting) which one refinement
  step removes. Linear convergence where the multipliers are large (docs/solver.md).

Nothing here knows which variable is which: orderings follow from the sparsity alone.

Globalisation: a backtracking line search on the exact l1 merit function
``phi(x) = f(x) + mu ||g(x)||_1`` with ``mu`` 1.1 times the largest new multiplier, updated
every iteration, and for the SQP step at least what makes the step a descent direction where the
model's curvature along it is negative (Nocedal & Wright, Numerical Optimization, 2nd ed.,
section 18.3, eq. 18.36; a monotone mu kept the far-from-optimum multipliers of the first step
and cut later steps to a few per cent); up to ``MAX_SOC`` second-order corrections pull a
rejected full step back onto the curved constraints (the Maratos effect).

Termination (the same measures as IPOPT's): stationarity
``s_f ||grad f + J^T lambda||_inf <= tol * s_d`` with IPOPT's gradient-based objective scaling
``s_f = min(1, 100 / ||grad f(x0)||_inf)`` and multiplier scaling
``s_d = max(s_max, ||lambda||_1 / m) / s_max`` (s_max = 100), and feasibility
``||g||_inf <= constr_viol_tol``; ``Solved_To_Acceptable_Level`` after IPOPT's
``acceptable_iter`` (``options.ipopt``, 15 by default) consecutive iterates within
``acceptable_tol``, or when the merit function can no longer decrease or the step is at the
level of rounding with stationarity within ``acceptable_tol``. Anything else — the iteration limit, a line search that
cannot decrease the merit function, a singular KKT matrix — is reported as not converged with
its reason, never as success.

Inequality constraints (the pelvis-feet leg-length bound) are not handled: such a problem is
refused with an ``InputError`` naming the stage (IPOPT solves it).
"""

from __future__ import annotations

import os
import sys
import time

import casadi as ca
import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla

from gnssmocap.errors import InputError
from gnssmocap.estimator.assembly import BufferedFunction as _Buffered

S_MAX = 100.0
#: ``GNSSMOCAP_GN_TRACE=1``: one line per iteration on stderr (cost, stationarity, violation,
#: step length, regularisation, penalty, factorizations) — for diagnosing convergence
_TRACE = os.environ.get("GNSSMOCAP_GN_TRACE", "") not in ("", "0", "off")
#: the quasi-definite regularisation of the factorised KKT matrix (removed by refinement):
#: the banded LU's (``step = "gauss-newton"``) and the LDL^T's (``step = "sqp"``)
REG_X, REG_C = 1e-8, 1e-10
LDL_REG_X, LDL_REG_C = 1e-8, 1e-13
#: IPOPT's inertia correction (Waechter & Biegler 2006, section 3.1): the first trial
#: regularisation, the smallest, the decrease from the last one, the increases (when the last
#: iteration needed none / later)
DELTA_W0, DELTA_W_MIN, KAPPA_MINUS, KAPPA_PLUS_FIRST, KAPPA_PLUS = 1e-4, 1e-20, 1.0 / 3.0, 100.0, 8.0
DELTA_W_MAX = 1e40
#: below this the SQP step's regularisation is dropped (tried at zero first); a line search
#: that cuts the step below STEP_RETRY refactorises with ten times the regularisation, at
#: most SQP_RETRIES times per iteration
DELTA_W_ZERO, STEP_RETRY, SQP_RETRIES = 1e-4, 0.1, 4
#: the real-time iteration starts from the least-squares multipliers of its warm start
RT_LSQ_MULTIPLIERS = True
#: the real-time iteration's carried regularisation decays by this factor per solve (zero
#: below DELTA_W_ZERO): a raise at one step does not damp all later ones
RT_DELTA_DECAY = 1.0 / 3.0
#: second-order corrections per rejected full step, at most
MAX_SOC = 4
#: refinement against the unregularised KKT matrix: at most REFINE_STEPS, to REFINE_TOL relative
REFINE_STEPS, REFINE_TOL = 10, 1e-10


def _nz_function(name: str, fun: ca.Function, out: int) -> tuple[ca.Function, ca.Sparsity]:
    """``fun`` with output ``out`` replaced by its nonzeros as a dense column (cheap to hand to
    numpy), and that output's sparsity."""
    mx_in = fun.mx_in()
    res = fun.call(mx_in)
    sp = res[out].sparsity()
    res[out] = ca.sparsity_cast(res[out], ca.Sparsity.dense(sp.nnz(), 1))
    return ca.Function(name, mx_in, res), sp


def _ccs_indices(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    colind = np.array(sp.colind(), dtype=np.int64)
    rows = np.array(sp.row(), dtype=np.int64)
    return colind, rows


class GaussNewtonSolver:
    """Solves an ``AssembledNLP`` (equality constraints only) by SQP / Gauss-Newton steps.

    Called like ``solve.run`` calls an IPOPT solver: ``solve(x0, p, lam_g0)`` returns
    ``(x, lam_g, info)`` with ``info`` holding status, iterations, factorizations and times.
    ``options.gn_step`` chooses the step: ``"sqp"`` (the constraints' curvature in the Hessian,
    the KKT matrix factorised by an inertia-revealing LDL^T and regularised until its inertia is
    right) or ``"gauss-newton"`` (the constraints linearised, a banded LU).
    """

    def __init__(self, nlp, options, name: str = "gauss_newton", callback=None):
        for d in nlp.derivs:
            s = d.stage
            if s.kind == "constraint" and not np.all(s.lbg == s.ubg):
                raise InputError(f"solver_options.backend = gauss-newton handles equality constraints only; stage "
                                 f"{s.name!r} is an inequality (use backend = ipopt)")
        self.nlp = nlp
        self.name = name
        self.options = options
        self.step = getattr(options, "gn_step", "sqp")
        self.sqp = self.step in ("sqp", "structured")
        self.callback = callback
        fo = nlp.fun_options
        f_jac, self.sp_J = _nz_function(f"{name}_jac", fo["jac_g"], 1)
        f_hess, self.sp_H = _nz_function(f"{name}_hess", fo["hess_lag"], 0)
        # every function evaluated into bound numpy arrays (``_Buffered``); the parameter
        # vector (input 1 of each) is copied in once per solve
        self.f_grad, self.f_jac, self.f_hess = _Buffered(fo["grad_f"]), _Buffered(f_jac), _Buffered(f_hess)
        self.f_val, self.g_val = _Buffered(nlp.f_fun), _Buffered(nlp.g_fun)
        self._buffered = (self.f_grad, self.f_jac, self.f_hess, self.f_val, self.g_val)
        self._p = np.zeros(nlp.n_p)  # the parameter vector, one array bound to all five
        for fb in self._buffered:
            fb.bind(1, self._p)
        n, m = nlp.n_x, nlp.n_g
        self.n, self.m = n, m
        self._Jrow = np.asarray(self.sp_J.row(), dtype=np.int64)
        self._Jcolind = np.asarray(self.sp_J.colind(), dtype=np.int64)
        cH, rH = _ccs_indices(self.sp_H)
        colH = np.repeat(np.arange(n), np.diff(cH))
        cJ, rJ = _ccs_indices(self.sp_J)
        colJ = np.repeat(np.arange(n), np.diff(cJ))
        self._lam0 = np.zeros(m)
        self._d_w_start = 0.0
        #: the real-time iteration (the filter's ``filter_iterations`` = an integer; Diehl et
        #: al.): at most this many steps per solve, the regularisation carried from the last
        #: step of the previous solve (no trial below it: a raise only when the factorization
        #: fails), no refactorization for a short line-search step; None: iterate to tolerance
        self.real_time: int | None = None
        self._d_w_carry = 0.0
        self._skkt = None
        self.structure_note = ""
        self._t_factor = self._t_solve = self._c_factor = self._c_solve = 0.0
        self._n_fallback = 0
        if self.step == "structured":
            from gnssmocap.estimator.structured_kkt import StructureError, StructuredKKT

            try:
                self._skkt = StructuredKKT(n, m, rH, colH, rJ, colJ, getattr(nlp, "instant_blocks", None))
            except StructureError as e:
                # another structure (a constraint across instants, no time blocks): the SQP
                # step's sparse LDL^T solves the same KKT system
                self.structure_note = f"structured step unavailable ({e}); using gn_step = sqp"
                print(f"note: {name}: {self.structure_note}", file=sys.stderr)
                self.step = "sqp"
        if self.sqp:
            self._init_ldl(rH, colH, rJ, colJ)
        else:
            self._init_banded(rH, colH, rJ, colJ)

    # -- the SQP step's KKT matrix: upper triangle for the LDL^T ---------------------------------
    def _init_ldl(self, rH, colH, rJ, colJ) -> None:
        """The upper triangle of ``[H, J^T; J, 0]`` plus its whole diagonal (the slots of the
        regularisation), assembled once as a pattern: per iteration only its values are
        scattered. qdldl orders it (AMD) once and refactorises numerically afterwards."""
        n, m = self.n, self.m
        if np.any(rH > colH):
            raise AssertionError("the assembled Hessian is expected as its upper triangle")
        rows = np.concatenate([rH, colJ, np.arange(n + m)])
        cols = np.concatenate([colH, n + rJ, np.arange(n + m)])
        self._ldl_pattern(rows, cols)
        self._ldl = None

    def _ldl_pattern(self, rows, cols) -> None:
        N = self.n + self.m
        nv = len(rows)
        K = sps.csc_matrix((np.ones(nv), (rows, cols)), shape=(N, N))
        K.sum_duplicates()
        K.sort_indices()
        lin = K.indices.astype(np.int64) + N * np.repeat(np.arange(N, dtype=np.int64), np.diff(K.indptr))
        pos = np.searchsorted(lin, rows.astype(np.int64) + N * cols.astype(np.int64))
        self._scatter_u = sps.csr_matrix((np.ones(nv), (pos, np.arange(nv))), shape=(K.nnz, nv))
        self._Ku = K
        diag = np.nonzero(K.indices == np.repeat(np.arange(N), np.diff(K.indptr)))[0]
        self._diag_slots = diag  # slot of (i, i) for i = 0 .. N-1 (every diagonal is in the pattern)

    def _kkt_upper(self, h_nz, j_nz, d_w: float, d_c: float) -> sps.csc_matrix:
        n, m = self.n, self.m
        vals = np.concatenate([h_nz, j_nz, np.full(n, d_w), np.full(m, -d_c)])
        K = self._Ku.copy()
        K.data = self._scatter_u @ vals
        return K

    def _factor_ldl(self, Ku: sps.csc_matrix) -> np.ndarray | None:
        """Factorise (the first time: order and factorise; later: refactorise) and return D,
        or None when a pivot is zero or not finite."""
        import qdldl

        try:
            if self._ldl is None:
                self._ldl = qdldl.Solver(Ku, upper=True)
            else:
                self._ldl.update(Ku, upper=True)
        except RuntimeError:
            self._ldl = None
            return None
        D = self._ldl.factors()[1]
        if not np.all(np.isfinite(D)) or np.any(D == 0.0):
            return None
        return D

    def _ldl_solver(self, h_nz, j_nz, d_w: float, structured: bool = True):
        """The solve function of ``[H + d_w I, J^T; J, 0]`` from the factorised regularised
        matrix (the structured factor when there is one and ``structured``, else the LDL^T),
        refined against the unregularised one; ``solve.met``: the last solve met its target."""
        K0u = self._kkt_upper(h_nz, j_nz, d_w, 0.0)
        dg = K0u.data[self._diag_slots]
        viol_tol = float(self.options.constr_viol_tol)
        if self._skkt is not None and structured:
            skkt = self._skkt
            Jm = sps.csc_matrix((j_nz, self._Jrow, self._Jcolind), shape=(self.m, self.n))

            class _Base:  # the structured factor's regularised solve in the LDL^T's place
                @staticmethod
                def solve(r):
                    return skkt.solve_kkt(r, j_nz, Jm)

            ldl = _Base
        else:
            ldl = self._ldl

        K0l = K0u.T  # the transposed view once (scipy builds it, with its checks, at every .T)

        def apply(y):
            return K0u @ y + K0l @ y - dg * y

        n = self.n

        def solve(r: np.ndarray) -> np.ndarray:
            ts, cs = time.perf_counter(), time.process_time()
            try:
                return refined(r)
            finally:
                self._t_solve += time.perf_counter() - ts
                self._c_solve += time.process_time() - cs

        def refined(r: np.ndarray) -> np.ndarray:
            # each block refined to its own scale: the constraint rows' residual is what the
            # step leaves of the violation, so it must not hide under the gradient's magnitude
            # (relative, and for the constraint rows at most a thousandth of constr_viol_tol: a
            # relative target on a right-hand side at rounding level is out of reach)
            y = ldl.solve(r)
            tol_x = REFINE_TOL * float(np.max(np.abs(r[:n]), initial=0.0))
            tol_c = max(REFINE_TOL * float(np.max(np.abs(r[n:]), initial=0.0)), 1e-3 * viol_tol)
            last = np.inf
            for _ in range(REFINE_STEPS):
                res = r - apply(y)
                e_x = float(np.max(np.abs(res[:n]), initial=0.0))
                e_c = float(np.max(np.abs(res[n:]), initial=0.0))
                err = max(e_x / max(tol_x, 1e-300), e_c / tol_c)
                if err <= 1.0 or err > 0.5 * last:  # met, or stalled at rounding
                    solve.met, solve.err = err <= 1.0, err
                    break
                last = err
                y = y + ldl.solve(res)
            else:
                solve.met, solve.err = False, last
            return y

        def curvature(dx: np.ndarray) -> float:
            """dx^T (H + d_w I) dx."""
            y = np.concatenate([dx, np.zeros(len(dg) - n)])
            return float(y @ apply(y))

        solve.curvature = curvature
        return solve

    def _sqp_step(self, h_nz, j_nz, rhs, d_w: float, d_w_first_raise: float, kappa: float):
        """The SQP step with IPOPT's inertia correction: the regularisation ``d_w`` of the
        Hessian (from the given start) is raised until the factorised KKT matrix has n positive
        and m negative pivots (Sylvester's law of inertia: then ``H + d_w I`` is positive
        definite on the constraints' null space and the step minimises the local quadratic
        model). Returns ``(solution, solve function, d_w, factorizations)``, or Nones."""
        n = self.n
        k = 0
        while True:
            k += 1
            tf, cf = time.perf_counter(), time.process_time()
            if self._skkt is not None:
                # the Cholesky of the block-tridiagonal primal system succeeds exactly when
                # H + d_w I is positive definite on the null space (structured_kkt)
                inertia_ok = self._skkt.factor(h_nz, j_nz, d_w)
            else:
                D = self._factor_ldl(self._kkt_upper(h_nz, j_nz, d_w + LDL_REG_X, LDL_REG_C))
                inertia_ok = D is not None and int(np.count_nonzero(D > 0)) == n
            self._t_factor += time.perf_counter() - tf
            self._c_factor += time.process_time() - cf
            if inertia_ok:
                kkt = self._ldl_solver(h_nz, j_nz, d_w)
                sol = kkt(rhs)
                if self._skkt is not None and not kkt.met:
                    # the primal Schur form's conditioning (P = H + J^T J / eps) left the refined
                    # solve short of its target (a window whose prior makes H ~1e11 stiffer in
                    # some directions than in others): the step by the sparse LDL^T too, and the
                    # one whose KKT residual is closer to the target taken
                    self._n_fallback += 1
                    k += 1
                    tf, cf = time.perf_counter(), time.process_time()
                    D = self._factor_ldl(self._kkt_upper(h_nz, j_nz, d_w + LDL_REG_X, LDL_REG_C))
                    self._t_factor += time.perf_counter() - tf
                    self._c_factor += time.process_time() - cf
                    if D is not None and int(np.count_nonzero(D > 0)) == n:
                        kkt_l = self._ldl_solver(h_nz, j_nz, d_w, structured=False)
                        sol_l = kkt_l(rhs)
                        if kkt_l.err < kkt.err:  # at the rounding floor either may be the closer
                            sol, kkt = sol_l, kkt_l
                return sol, kkt, d_w, k
            d_w = d_w_first_raise if d_w == 0.0 else d_w * kappa
            if d_w > DELTA_W_MAX:
                return None, None, d_w, k

    # -- the Gauss-Newton step's KKT matrix: banded LU ------------------------------------------
    def _init_banded(self, rH, colH, rJ, colJ) -> None:
        """The KKT pattern (full symmetric H, J, J^T, and a diagonal for the regularisation),
        in the banded ordering: each constraint row right after the last variable it touches,
        so that the time-ordered layout keeps the KKT matrix banded (constants, last in the
        layout, stay a border); the factorization then needs no fill-reducing ordering and no
        pivoting."""
        n, m = self.n, self.m
        off = rH != colH
        last_var = np.full(m, -1, dtype=np.int64)
        np.maximum.at(last_var, rJ, colJ)
        key = np.concatenate([np.arange(n, dtype=float), last_var + 0.5])
        perm = np.argsort(key, kind="stable")
        iperm = np.empty(n + m, dtype=np.int64)
        iperm[perm] = np.arange(n + m)
        self._perm = perm
        rows = iperm[np.concatenate([rH, colH[off], n + rJ, colJ, np.arange(n + m)])]
        cols = iperm[np.concatenate([colH, rH[off], colJ, n + rJ, np.arange(n + m)])]
        nv = len(rows)
        self._src_H = np.concatenate([np.arange(len(rH)), np.nonzero(off)[0]])
        K = sps.csc_matrix((np.ones(nv), (rows, cols)), shape=(n + m, n + m))
        K.sum_duplicates()  # an H diagonal entry and the regularisation share a slot
        K.sort_indices()
        lin = K.indices.astype(np.int64) + (n + m) * np.repeat(np.arange(n + m, dtype=np.int64), np.diff(K.indptr))
        pos = np.searchsorted(lin, rows.astype(np.int64) + (n + m) * cols.astype(np.int64))
        # scatter-add of the triplet values into K's slots as one sparse product
        self._scatter = sps.csr_matrix((np.ones(nv), (pos, np.arange(nv))), shape=(K.nnz, nv))
        self._K = K

    def _kkt(self, h_nz: np.ndarray, j_nz: np.ndarray, reg_x: float, reg_c: float) -> sps.csc_matrix:
        n, m = self.n, self.m
        vals = np.concatenate([h_nz[self._src_H], j_nz, j_nz, np.full(n, reg_x), np.full(m, -reg_c)])
        K = self._K.copy()
        K.data = self._scatter @ vals
        return K

    def _kkt_solve(self, h_nz, j_nz, delta: float, rhs: np.ndarray):
        """Solve the KKT system with H + delta I: factorise the quasi-definite matrix
        ``[H + (delta + 1e-8) I, J^T; J, -1e-10 I]`` (stable without pivoting, Vanderbei 1995)
        and refine once against the unregularised one."""
        K0 = self._kkt(h_nz, j_nz, delta, 0.0)
        Kr = self._kkt(h_nz, j_nz, delta + REG_X, REG_C)
        lu = spla.splu(Kr, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

        def solve(r: np.ndarray) -> np.ndarray:
            b = r[self._perm]
            y = lu.solve(b)
            y += lu.solve(b - K0 @ y)
            out = np.empty_like(y)
            out[self._perm] = y
            return out

        return solve(rhs), solve

    def _line_search(self, x, p, phi0: float, dx, d_phi: float, mu: float, kkt):
        """Backtracking (Armijo) on the l1 merit function from ``x`` along ``dx``; returns
        ``(ok, x_new, alpha, trials, seconds of linear algebra)``."""
        n, m = self.n, self.m
        alpha = 1.0
        t_soc = 0.0
        xt = x
        for ls in range(30):
            xt = x + alpha * dx
            phi, _, _, g_t = self._merit(xt, p, mu)
            if phi <= phi0 + 1e-4 * alpha * d_phi:
                return True, xt, alpha, ls, t_soc
            if ls == 0 and m:
                # second-order corrections (Nocedal & Wright, 2nd ed., eq. 15.36 with the KKT
                # matrix; repeated up to MAX_SOC times while they reduce the violation, as
                # IPOPT's): the full step rejected because of the constraints' curvature (unit
                # quaternions, joints) is pulled back onto them, which avoids the Maratos
                # effect's short steps
                x_soc, v_prev = xt, np.inf
                for _ in range(MAX_SOC):
                    v_t = float(np.sum(np.abs(g_t)))
                    if v_t > 0.99 * v_prev:
                        break
                    v_prev = v_t
                    tb = time.perf_counter()
                    x_soc = x_soc + kkt(np.concatenate([np.zeros(n), -g_t]))[:n]
                    t_soc += time.perf_counter() - tb  # linear algebra, not function time
                    phi_soc, _, _, g_t = self._merit(x_soc, p, mu)
                    if phi_soc <= phi0 + 1e-4 * d_phi:
                        return True, x_soc, alpha, ls, t_soc
            alpha *= 0.5
        return False, xt, alpha, 30, t_soc

    def _merit(self, x, p, mu) -> tuple[float, float, float, np.ndarray]:
        """phi = f + mu ||g - lbg||_1 at x, f, the l1 violation and g - lbg (``p`` a DM)."""
        f = float(self.f_val(x)[0][0])
        g = self.g_val(x)[0] - self.nlp.lbg
        viol1 = float(np.sum(np.abs(g)))
        return f + mu * viol1, f, viol1, g

    def solve(self, x0: np.ndarray, p: np.ndarray, lam_g0: np.ndarray | None = None):
        opt = self.options
        t0 = time.perf_counter()
        t_fun = 0.0
        t_ls_total = 0.0
        c0 = time.process_time()
        self._t_factor = self._t_solve = self._c_factor = self._c_solve = 0.0
        self._n_fallback = 0
        n, m = self.n, self.m
        x = np.asarray(x0, dtype=float).copy()
        lam = np.zeros(m) if lam_g0 is None else np.asarray(lam_g0, dtype=float).copy()
        # the parameters copied once into the array every function reads: converting the numpy
        # vector (~600 k entries on the 80 s walk) at every call cost 0.3 s, ten times the evaluation
        self._p[:] = np.asarray(p, dtype=float).ravel()
        rhs_g = self.nlp.lbg  # equality: g(x) = lbg = ubg
        mu = 1.0
        delta = 0.0
        # the SQP step's last regularisation; a repeated solve of this problem (the filter's next
        # window, a warm-started re-solve) starts from what the last solve's first step needed
        rt = self.real_time
        d_w_last = self._d_w_start if rt is None else self._d_w_carry
        max_iter = opt.max_iter if rt is None else min(int(rt), opt.max_iter)
        retries = SQP_RETRIES if rt is None else 0
        first_iteration = True
        n_acc = 0
        acceptable_iter = int(opt.ipopt.get("acceptable_iter", 15))
        n_fact = 0
        status = "Maximum_Iterations_Exceeded"
        it = 0
        last_print = 0.0
        deadline = t0 + opt.max_time_s if opt.max_time_s else None
        f = np.nan
        obj_scale = None
        show = self.callback is not None and getattr(self.callback, "show", True)
        while True:
            ta = time.perf_counter()
            f, grad = self.f_grad(x)
            f = float(f[0])
            grad = grad.copy()
            g, j_nz = self.f_jac(x)
            g = g - rhs_g
            j_nz = j_nz.copy()
            t_fun += time.perf_counter() - ta
            Jm = sps.csc_matrix((j_nz, self._Jrow, self._Jcolind), shape=(m, n))
            if it == 0 and rt is not None and lam_g0 is None and m and RT_LSQ_MULTIPLIERS:
                # the real-time iteration's one or two steps need the constraints' curvature
                # from the first: the least-squares multipliers of the warm start,
                # argmin ||grad f + J^T lam|| (IPOPT's initial estimate), not zero
                JJ = (Jm @ Jm.T).tocsc()
                try:
                    lam = spla.spsolve(JJ + 1e-12 * sps.identity(m, format="csc"), -(Jm @ grad))
                except RuntimeError:
                    lam = np.zeros(m)
                if not np.all(np.isfinite(lam)):
                    lam = np.zeros(m)
            dual = grad + Jm.T @ lam
            s_d = max(S_MAX, float(np.sum(np.abs(lam))) / max(m, 1)) / S_MAX
            stat = float(np.max(np.abs(dual), initial=0.0))
            viol = float(np.max(np.abs(g), initial=0.0))
            if show and time.perf_counter() - last_print >= 0.5:
                last_print = time.perf_counter()
                print(f"\r{self.callback.label}: iter {it:4d}  cost {f:.6e}  infeasibility {viol:.2e}  "
                      f"{last_print - t0:6.1f} s", end="", file=sys.stderr, flush=True)
            if obj_scale is None:  # IPOPT's gradient-based objective scaling, from x0
                obj_scale = min(1.0, 100.0 / max(float(np.max(np.abs(grad), initial=0.0)), 1e-300))
            stat = obj_scale * stat
            if stat <= opt.tol * s_d and viol <= opt.constr_viol_tol:
                status = "Solve_Succeeded"
                break
            # IPOPT's acceptable termination: ``acceptable_iter`` consecutive iterates within
            # ``acceptable_tol`` (the filter asks for one: its windows stop at the level IPOPT's do)
            n_acc = n_acc + 1 if stat <= opt.acceptable_tol * s_d and viol <= opt.constr_viol_tol else 0
            if acceptable_iter and n_acc >= acceptable_iter:
                status = "Solved_To_Acceptable_Level"
                break
            if it >= max_iter:
                status = "Maximum_Iterations_Exceeded"
                break
            if deadline is not None and time.perf_counter() > deadline:
                status = "Maximum_WallTime_Exceeded"
                break
            ta = time.perf_counter()
            # the Hessian of the Lagrangian as assembled (the SQP step: exact by default, with the
            # constraints' curvature lambda^T grad^2 g at the current multipliers; the
            # Gauss-Newton step: the cost's J^T J, the constraints linearised)
            h_nz = self.f_hess(x, None, 1.0, lam if self.sqp else self._lam0)[0].copy()
            t_fun += time.perf_counter() - ta
            rhs = -np.concatenate([grad, g])
            g1 = float(np.sum(np.abs(g)))
            accepted = False
            ok = False
            t_ls = 0.0
            if self.sqp:
                # the regularisation: from a tenth of the last one (zero once it is small), raised
                # until the inertia is right; and raised tenfold when the line search had to cut
                # the step below STEP_RETRY (the model trusted too far: a Levenberg-Marquardt-like
                # damping of the Newton step, bounded by SQP_RETRIES refactorizations)
                if rt is None:
                    d_w = d_w_last / 10.0 if d_w_last / 10.0 >= DELTA_W_ZERO else 0.0
                    first_raise = DELTA_W0 if d_w_last == 0.0 else max(DELTA_W_MIN, KAPPA_MINUS * d_w_last)
                else:  # the real-time iteration: the last step's regularisation, raised only on failure
                    d_w = d_w_last * RT_DELTA_DECAY if first_iteration else d_w_last
                    d_w = d_w if d_w >= DELTA_W_ZERO else 0.0
                    first_raise = DELTA_W0 if d_w == 0.0 else max(DELTA_W_MIN, d_w)
                for retry in range(retries + 1):
                    kappa = KAPPA_PLUS_FIRST if d_w_last == 0.0 else KAPPA_PLUS
                    sol, kkt, d_w, k = self._sqp_step(h_nz, j_nz, rhs, d_w, first_raise, kappa)
                    n_fact += k
                    if sol is None or not np.all(np.isfinite(sol)):
                        accepted = False
                        break
                    dx, lam_new = sol[:n], sol[n:]
                    # the l1 merit's penalty: above the multipliers, and large enough that the
                    # step is a descent direction even where the model's curvature along it is
                    # negative (Nocedal & Wright, 2nd ed., eq. 18.36 with sigma = 1, rho = 0.5)
                    gdx = float(grad @ dx)
                    curv = kkt.curvature(dx)
                    mu = 1.1 * float(np.max(np.abs(lam_new), initial=0.0)) + 1e-8
                    if g1 > 0:
                        mu = max(mu, (gdx + 0.5 * max(curv, 0.0)) / (0.5 * g1))
                    d_phi = gdx - mu * g1
                    accepted = d_phi < 0 or (viol <= opt.constr_viol_tol and gdx <= 0)
                    if not accepted:
                        break
                    ta = time.perf_counter()
                    ok, xt, alpha, ls, t_soc = self._line_search(x, p, f + mu * g1, dx, d_phi, mu, kkt)
                    t_ls += time.perf_counter() - ta - t_soc
                    if ok and alpha >= STEP_RETRY:
                        break
                    if abs(d_phi) <= 1e-14 * max(abs(f), 1.0):
                        break  # a decrease at the level of rounding: damping cannot help
                    if retry < retries:
                        first_raise = d_w = max(DELTA_W0, 10.0 * d_w)
                d_w_last = d_w
                self._d_w_carry = d_w
                if first_iteration:
                    self._d_w_start, first_iteration = d_w, False
            else:
                # regularise only when needed: a step that is not a descent direction of the merit
                # function or a singular matrix raises delta
                for _attempt in range(8):
                    n_fact += 1
                    try:
                        sol, kkt = self._kkt_solve(h_nz, j_nz, delta, rhs)
                    except RuntimeError:  # exactly singular
                        sol = None
                    if sol is not None and np.all(np.isfinite(sol)):
                        dx, lam_new = sol[:n], sol[n:]
                        mu = 1.1 * float(np.max(np.abs(lam_new), initial=0.0)) + 1e-8
                        d_phi = float(grad @ dx) - mu * g1
                        if d_phi < 0 or (viol <= opt.constr_viol_tol and float(grad @ dx) <= 0):
                            accepted = True
                            break
                    delta = max(1e-8, 10.0 * delta) if delta else 1e-4
                if accepted:
                    delta = delta / 10.0 if delta > 1e-8 else 0.0
                    ta = time.perf_counter()
                    ok, xt, alpha, ls, t_soc = self._line_search(x, p, f + mu * g1, dx, d_phi, mu, kkt)
                    t_ls += time.perf_counter() - ta - t_soc
            if not accepted:
                status = "Error_In_Step_Computation"
                break
            t_fun += t_ls
            t_ls_total += t_ls
            it += 1
            if not ok:
                # no decrease of the merit function along a descent direction: at the level of
                # rounding when the iterate already meets the acceptable tolerance
                if stat <= opt.acceptable_tol * s_d and viol <= opt.constr_viol_tol:
                    status = "Solved_To_Acceptable_Level"
                else:
                    status = "Line_Search_Failed"
                break
            if _TRACE:
                print(f"[gn] it {it} f {f:.10e} stat {stat:.2e} (tol {opt.tol * s_d:.1e}) viol {viol:.2e} alpha {alpha:.3g} "
                      f"ls {ls} dw {d_w_last if self.sqp else delta:.1e} mu {mu:.2e} dphi {d_phi:.2e} |dx| {np.max(np.abs(dx)):.2e} "
                      f"|lam| {np.max(np.abs(lam_new), initial=0):.2e} nf {n_fact}", file=sys.stderr)
            tiny = float(np.max(np.abs(xt - x) / (1.0 + np.abs(x)), initial=0.0)) <= 10.0 * np.finfo(float).eps
            x = xt
            lam = lam + alpha * (lam_new - lam)
            if tiny and stat <= opt.acceptable_tol * s_d and viol <= opt.constr_viol_tol:
                status = "Solved_To_Acceptable_Level"  # steps at the level of rounding (IPOPT's tiny step)
                break
            if alpha < 1e-6 and stat <= opt.acceptable_tol * s_d and viol <= opt.constr_viol_tol:
                status = "Solved_To_Acceptable_Level"  # steps at the level of rounding
                break
        if show and last_print:
            print(file=sys.stderr)
        wall = time.perf_counter() - t0
        return x, lam, {
            "status": status,
            "converged": status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"),
            "iterations": it,
            "factorizations": n_fact,
            "wall_s": wall,
            "t_function_s": t_fun,
            "cost": f,
            "stationarity": stat,
            "max_violation": viol,
            "step": self.step,
            # where the time went: the KKT factorizations (with their inertia trials), the
            # refined solves (steps and second-order corrections), the line search's function
            # evaluations (part of t_function_s)
            "t_factor_s": self._t_factor,
            "t_solve_s": self._t_solve,
            "t_line_search_s": t_ls_total,
            # the same in CPU seconds of the process (a loaded machine inflates the wall times)
            "cpu_s": time.process_time() - c0,
            "cpu_factor_s": self._c_factor,
            "cpu_solve_s": self._c_solve,
            # structured step: the steps its refined solve could not meet the target for, solved
            # by the sparse LDL^T instead
            "ldl_fallbacks": self._n_fallback,
        }
