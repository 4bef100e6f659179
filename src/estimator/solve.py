"""Running IPOPT on an assembled problem, with progress and honest statistics."""

from __future__ import annotations

import ctypes
import os
import sys
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from gnssmocap.estimator import interrupt

# MUMPS inside IPOPT: one thread (the machine has 2 cores and OpenMP spinning costs more than
# it gains on these banded systems).
os.environ.setdefault("OMP_NUM_THREADS", "1")

_MALLOC_TUNED = False


def tune_malloc() -> None:
    """Generous glibc malloc settings: without them MUMPS' many large allocations are returned
    to the kernel and faulted back in every iteration (the prototype spent 67 s of kernel time
    at N = 800; 0.5 s with these settings). Same as exporting MALLOC_MMAP_THRESHOLD_,
    MALLOC_TRIM_THRESHOLD_ and MALLOC_TOP_PAD_ before start-up."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
        libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)
        libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
        libc.mallopt(M_TOP_PAD, 256 << 20)
    except OSError:  # pragma: no cover - not glibc
        pass
    _MALLOC_TUNED = True


@dataclass
class SolveStats:
    """What a solve did. ``converged`` is True only for IPOPT's success statuses."""

    status: str
    converged: bool
    iterations: int
    wall_s: float
    t_function_s: float
    t_linear_algebra_s: float
    cost: float
    cost_by_term: dict[str, float]
    max_violation: float
    n_x: int
    n_g: int
    build_s: float = 0.0
    extra: dict = field(default_factory=dict)


SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}


class _Progress(ca.Callback):
    """IPOPT iteration callback: a line per iteration (at most every 0.5 s) on stderr when
    ``show``; keeps the last iterate (``x``) and stops IPOPT after the current iteration when a
    stop was requested (``interrupt.request``: SIGINT / SIGTERM)."""

    def __init__(self, n_x: int, n_g: int, n_p: int, label: str, lbg: np.ndarray, ubg: np.ndarray, show: bool = True):
        ca.Callback.__init__(self)
        self.n_x, self.n_g, self.n_p = n_x, n_g, n_p
        self.label = label
        self.show = show
        self.x = None
        # IPOPT calls back once at the starting point (iteration 0) and once per iteration, so
        # a solve of n iterations makes n + 1 calls; the line shows IPOPT's iteration number,
        # counted on across passes (new_pass) as SolveStats.iterations is summed
        self.it = 0
        self._calls = 0
        self._done = 0
        self._shown = None
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.lbg, self.ubg = lbg, ubg
        self.construct("progress", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        n = ca.nlpsol_out(i)
        if n == "f":
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self.n_x)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self.n_g)
        if n == "lam_p":
            return ca.Sparsity.dense(self.n_p)
        return ca.Sparsity(0, 0)

    def new_pass(self, iterations_done: int | None = None) -> None:
        """The next solve continues the count (e.g. the re-solve after outlier rejection), from
        ``iterations_done`` when given (a new callback for a rebuilt problem), else from here."""
        self._done = self.it if iterations_done is None else int(iterations_done)
        self._calls = 0

    def _print(self, now: float) -> None:
        it, f, inf = self._shown
        print(f"\r{self.label}: iter {it:4d}  cost {f:.6e}  infeasibility {inf:.2e}  {now - self.t0:6.1f} s",
              end="", file=sys.stderr, flush=True)  # fmt: skip

    def eval(self, arg):
        self._calls += 1
        self.it = self._done + self._calls - 1
        self.x = np.asarray(arg[0]).ravel().copy()
        if interrupt.requested() is not None:
            return [1]
        if not self.show:
            return [0]
        # nlpsol outputs: x, f, g, lam_x, lam_g, lam_p
        g = np.asarray(arg[2]).ravel()
        inf = float(np.max(np.maximum(self.lbg - g, g - self.ubg), initial=0.0))
        self._shown = (self.it, float(arg[1]), inf)
        now = time.perf_counter()
        if now - self.last >= 0.5:
            self.last = now
            self._print(now)
        return [0]

    def finish(self):
        """The last iteration's line (the count the summary gives), then a newline."""
        if self._shown is not None:
            self._print(time.perf_counter())
            print(file=sys.stderr)
            self._shown = None


def make_solver(nlp, options, name: str = "gnssmocap", callback=None):
    """``nlpsol`` with the stage-assembled derivatives and our IPOPT settings, or the
    Gauss-Newton backend (``options.backend``) on the same NLP; ``run`` takes either."""
    tune_malloc()
    if options.backend == "gauss-newton":
        from gnssmocap.estimator.gauss_newton import GaussNewtonSolver

        return GaussNewtonSolver(nlp, options, name, callback=callback)
    opts = dict(nlp.fun_options)
    ipopt = {
        "sb": "yes",
        "print_level": int(options.print_level),
        "max_iter": int(options.max_iter),
        "tol": float(options.tol),
        "acceptable_tol": float(options.acceptable_tol),
        "linear_solver": options.linear_solver,
        "constr_viol_tol": float(options.constr_viol_tol),
        # the residuals are whitened, so the KKT matrix needs no extra scaling: MUMPS'
        # (permuting) scaling cost ~15 % of the linear algebra for nothing (benchmarks/)
        "mumps_permuting_scaling": 0,
        "mumps_scaling": 0,
    }
    if options.linear_solver == "mumps":
        ipopt["mumps_mem_percent"] = int(options.mumps_mem_percent)
    if options.neg_curv_test_tol > 0 and getattr(nlp, "hessian", "") == "gauss-newton":
        ipopt["neg_curv_test_tol"] = float(options.neg_curv_test_tol)
    if options.max_time_s:
        ipopt["max_wall_time"] = float(options.max_time_s)
    ipopt.update(options.ipopt)
    opts.update({f"ipopt.{k}": v for k, v in ipopt.items()})
    opts["print_time"] = False
    opts["error_on_fail"] = False
    # parameter sensitivities are never used; computing them would differentiate the
    # assembled graph (impossible through compiled stage functions, wasteful otherwise)
    opts["calc_lam_p"] = False
    opts["no_nlp_grad"] = True
    if callback is not None:
        opts["iteration_callback"] = callback
    return ca.nlpsol(name, "ipopt", nlp.nlp, opts)


def run(solver: ca.Function, nlp, x0, p, lbx=None, ubx=None, lam_x0=None, lam_g0=None, cost_terms: bool = True):
    """One solve; returns (x, lam_g, lam_x, stats). ``cost_terms=False`` skips the cost per
    term (the filter's steps do not report it)."""
    if not isinstance(solver, ca.Function):  # the Gauss-Newton backend
        if lbx is not None or ubx is not None:
            raise ValueError("the Gauss-Newton backend takes no variable bounds")
        x, lam_g, info = solver.solve(np.asarray(x0, dtype=float).ravel(), np.asarray(p, dtype=float).ravel(), lam_g0)
        stats = SolveStats(
            status=info["status"],
            converged=info["converged"],
            iterations=info["iterations"],
            wall_s=info["wall_s"],
            t_function_s=info["t_function_s"],
            t_linear_algebra_s=max(info["wall_s"] - info["t_function_s"], 0.0),
            cost=info["cost"],
            cost_by_term=nlp.cost_by_term(x, p) if cost_terms else {},
            max_violation=info["max_violation"],
            n_x=nlp.n_x,
            n_g=nlp.n_g,
            extra={"backend": "gauss-newton", "factorizations": info["factorizations"], "gn_step": info["step"],
                   "t_factor_s": info["t_factor_s"], "t_solve_s": info["t_solve_s"],
                   "t_line_search_s": info["t_line_search_s"], "cpu_s": info["cpu_s"],
                   "cpu_factor_s": info["cpu_factor_s"], "cpu_solve_s": info["cpu_solve_s"],
                   "ldl_fallbacks": info["ldl_fallbacks"]},
        )
        return x, lam_g, np.zeros(nlp.n_x), stats
    args = {"x0": x0, "p": p, "lbg": nlp.lbg, "ubg": nlp.ubg}
    if lbx is not None:
        args["lbx"] = lbx
    if ubx is not None:
        args["ubx"] = ubx
    if lam_x0 is not None:
        args["lam_x0"] = lam_x0
    if lam_g0 is not None:
        args["lam_g0"] = lam_g0
    t0 = time.perf_counter()
    sol = solver(**args)
    wall = time.perf_counter() - t0
    st = solver.stats()
    x = np.asarray(sol["x"]).ravel()
    g = np.asarray(sol["g"]).ravel()
    viol = float(np.max(np.maximum(nlp.lbg - g, g - nlp.ubg), initial=0.0)) if len(g) else 0.0
    t_fun = sum(float(v) for k, v in st.items() if k.startswith("t_wall_nlp_"))
    status = str(st.get("return_status", "unknown"))
    stats = SolveStats(
        status=status,
        converged=bool(st.get("success", False)) and status in SUCCESS,
        iterations=int(st.get("iter_count", 0)),
        wall_s=wall,
        t_function_s=t_fun,
        t_linear_algebra_s=max(wall - t_fun, 0.0),
        cost=float(sol["f"]),
        cost_by_term=nlp.cost_by_term(x, p) if cost_terms else {},
        max_violation=viol,
        n_x=nlp.n_x,
        n_g=nlp.n_g,
    )
    return x, np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel(), stats
