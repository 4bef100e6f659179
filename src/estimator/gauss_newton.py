"""A Gauss-Newton / SQP backend beside IPOPT (``solver_options.backend = "gauss-newton"``).

The same assembled NLP (``gnssmocap.estimator.assembly``: the same stage functions, compiled
or in-process, the same hard constraints) is solved by equality-constrained Gauss-Newton steps:
at the iterate x with multipliers lambda,

    [ H + delta I   J^T ] [ dx         ]   [ -grad f(x) ]
    [ J             0   ] [ lambda_new ] = [ -g(x)      ]

with H the assembled Gauss-Newton Hessian of the cost (J_r^T J_r for the least-squares
stages, the IRLS weight for robust ones, the quadratic stages' own matrix; the constraints are
linearised, their curvature left out — see ``solve``), J the constraint Jacobian, and delta a
regularisation that is raised only when the step is not a descent direction of the merit
function. A second-order correction keeps full steps along the curved constraints. The KKT matrix is factorised by SuperLU (``scipy.sparse.linalg.splu``) in a banded ordering:
the layout orders the variables by instant, and each constraint row is placed right after the
last variable it touches, so the matrix is banded in time; the constant unknowns
(accelerometer biases and whatever constants a layout appends after them) come last in the
layout and form a bordered (arrowhead) block. Nothing here knows which variable is which: the
ordering follows from the sparsity alone. The factorised matrix is made quasi-definite by a
tiny regularisation (stable without pivoting) which one step of iterative refinement removes.

Globalisation: a backtracking line search on the exact l1 merit function
``phi(x) = f(x) + mu ||g(x)||_1`` with ``mu`` 1.1 times the largest new multiplier, updated
every iteration (Nocedal & Wright, Numerical Optimization, 2nd ed., section 18.3 / algorithm
18.3; a monotone mu kept the far-from-optimum multipliers of the first step and cut later steps
to a few per cent).

Termination (the same measures as IPOPT's): stationarity
``s_f ||grad f + J^T lambda||_inf <= tol * s_d`` with IPOPT's gradient-based objective scaling
``s_f = min(1, 100 / ||grad f(x0)||_inf)`` and multiplier scaling
``s_d = max(s_max, ||lambda||_1 / m) / s_max`` (s_max = 100), and feasibility
``||g||_inf <= constr_viol_tol``; ``Solved_To_Acceptable_Level`` when the merit function can no
longer decrease (rounding) with stationarity within ``acceptable_tol``. Anything else — the iteration limit, a line search that
cannot decrease the merit function, a singular KKT matrix — is reported as not converged with
its reason, never as success.

Inequality constraints (the pelvis-feet leg-length bound) are not handled: such a problem is
refused with an ``InputError`` naming the stage (IPOPT solves it).
"""

from __future__ import annotations

import sys
import time

import casadi as ca
import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla

from gnssmocap.errors import InputError

S_MAX = 100.0
#: include the constraints' curvature lambda^T grad^2 g in H (exact SQP). Off: on the 8 s walk
#: it took 27 iterations against 7 without (the unit-quaternion multipliers are ~1e4 early on
#: and cut the steps); on a toy circle-constrained problem 5 against 12
CONSTRAINT_CURVATURE = False
#: the quasi-definite regularisation of the factorised KKT matrix (removed by one refinement)
REG_X, REG_C = 1e-8, 1e-10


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
    """Solves an ``AssembledNLP`` (equality constraints only) by Gauss-Newton/SQP steps.

    Called like ``solve.run`` calls an IPOPT solver: ``solve(x0, p, lam_g0)`` returns
    ``(x, lam_g, info)`` with ``info`` holding status, iterations, factorizations and times.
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
        self.callback = callback
        fo = nlp.fun_options
        self.f_grad = fo["grad_f"]
        self.f_jac, self.sp_J = _nz_function(f"{name}_jac", fo["jac_g"], 1)
        self.f_hess, self.sp_H = _nz_function(f"{name}_hess", fo["hess_lag"], 0)
        self.f_val = nlp.f_fun
        self.g_val = nlp.g_fun
        n, m = nlp.n_x, nlp.n_g
        self.n, self.m = n, m
        # the KKT pattern (full symmetric H, J, J^T, and a diagonal for the regularisation),
        # assembled once: per iteration only its values are scattered
        cH, rH = _ccs_indices(self.sp_H)
        colH = np.repeat(np.arange(n), np.diff(cH))
        cJ, rJ = _ccs_indices(self.sp_J)
        colJ = np.repeat(np.arange(n), np.diff(cJ))
        off = rH != colH
        # ordering: each constraint row right after the last variable it touches, so that the
        # time-ordered layout keeps the KKT matrix banded (constants, last in the layout, stay
        # a border); the factorization then needs no fill-reducing ordering and no pivoting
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
        self._lam0 = np.zeros(m)

    # -- one KKT matrix (in the banded ordering) -----------------------------------------------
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

    def _merit(self, x, p, mu) -> tuple[float, float, float]:
        f = float(self.f_val(x, p))
        g = np.asarray(self.g_val(x, p)).ravel()
        viol1 = float(np.sum(np.abs(g - self.nlp.lbg)))
        return f + mu * viol1, f, viol1

    def solve(self, x0: np.ndarray, p: np.ndarray, lam_g0: np.ndarray | None = None):
        opt = self.options
        t0 = time.perf_counter()
        t_fun = 0.0
        n, m = self.n, self.m
        x = np.asarray(x0, dtype=float).copy()
        lam = np.zeros(m) if lam_g0 is None else np.asarray(lam_g0, dtype=float).copy()
        rhs_g = self.nlp.lbg  # equality: g(x) = lbg = ubg
        mu = 1.0
        delta = 0.0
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
            f, grad = self.f_grad(x, p)
            f = float(f)
            grad = np.asarray(grad).ravel()
            g, j_nz = self.f_jac(x, p)
            g = np.asarray(g).ravel() - rhs_g
            j_nz = np.asarray(j_nz).ravel()
            t_fun += time.perf_counter() - ta
            Jm = sps.csc_matrix((j_nz, self.sp_J.row(), self.sp_J.colind()), shape=(m, n))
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
            if it >= opt.max_iter:
                status = "Maximum_Iterations_Exceeded"
                break
            if deadline is not None and time.perf_counter() > deadline:
                status = "Maximum_WallTime_Exceeded"
                break
            ta = time.perf_counter()
            # the cost stages' Gauss-Newton Hessian with the constraints linearised (their
            # curvature left out unless CONSTRAINT_CURVATURE)
            h_nz = np.asarray(self.f_hess(x, p, 1.0, lam if CONSTRAINT_CURVATURE else self._lam0)).ravel()
            t_fun += time.perf_counter() - ta
            rhs = -np.concatenate([grad, g])
            # regularise only when needed: a step that is not a descent direction of the merit
            # function (negative curvature of the constraints in the null space) or a singular
            # matrix raises delta, as IPOPT's inertia correction would
            accepted = False
            for _attempt in range(8):
                n_fact += 1
                try:
                    sol, kkt = self._kkt_solve(h_nz, j_nz, delta, rhs)
                except RuntimeError:  # exactly singular
                    sol = None
                if sol is not None and np.all(np.isfinite(sol)):
                    dx, lam_new = sol[:n], sol[n:]
                    mu = 1.1 * float(np.max(np.abs(lam_new), initial=0.0)) + 1e-8
                    d_phi = float(grad @ dx) - mu * float(np.sum(np.abs(g)))
                    if d_phi < 0 or (viol <= opt.constr_viol_tol and float(grad @ dx) <= 0):
                        accepted = True
                        break
                delta = max(1e-8, 10.0 * delta) if delta else 1e-4
            if not accepted:
                status = "Error_In_Step_Computation"
                break
            delta = delta / 10.0 if delta > 1e-8 else 0.0
            # backtracking (Armijo) on the l1 merit function
            phi0 = f + mu * float(np.sum(np.abs(g)))
            alpha = 1.0
            ok = False
            ta = time.perf_counter()
            t_soc = 0.0
            for ls in range(30):
                xt = x + alpha * dx
                phi, _, _ = self._merit(xt, p, mu)
                if phi <= phi0 + 1e-4 * alpha * d_phi:
                    ok = True
                    break
                if ls == 0 and m:
                    # second-order correction (Nocedal & Wright, 2nd ed., eq. 15.36 with the
                    # KKT matrix): the full step rejected because of the constraints'
                    # curvature (unit quaternions, joints) is pulled back onto them, which
                    # avoids the Maratos effect's short steps
                    g_t = np.asarray(self.g_val(xt, p)).ravel() - rhs_g
                    tb = time.perf_counter()
                    x_soc = xt + kkt(np.concatenate([np.zeros(n), -g_t]))[:n]
                    t_soc += time.perf_counter() - tb  # linear algebra, not function time
                    phi_soc, _, _ = self._merit(x_soc, p, mu)
                    if phi_soc <= phi0 + 1e-4 * d_phi:
                        xt, ok = x_soc, True
                        break
                alpha *= 0.5
            t_fun += time.perf_counter() - ta - t_soc
            it += 1
            if not ok:
                # no decrease of the merit function along a descent direction: at the level of
                # rounding when the iterate already meets the acceptable tolerance
                if stat <= opt.acceptable_tol * s_d and viol <= opt.constr_viol_tol:
                    status = "Solved_To_Acceptable_Level"
                else:
                    status = "Line_Search_Failed"
                break
            x = xt
            lam = lam + alpha * (lam_new - lam)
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
        }
