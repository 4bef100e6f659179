"""Stage-wise assembly of a large sparse NLP from small CasADi stage functions.

Why (what the prototypes showed): letting CasADi derive the whole horizon (sparsity
detection and colouring of a 70,000-variable SX graph) grows superlinearly with the horizon
(59 s at N = 800, 524 s at N = 3000). Here every *stage* — one residual block of one term at
one time step, e.g. the dynamics of one sensor from k to k+1 — is a small SX function of its
own variables ``z`` and parameters ``theta``. Its value, gradient, Jacobian and Hessian
nonzeros are derived once in SX (a few dozen variables), mapped over all its instances, and
scattered into the global vectors and matrices by index maps computed once with numpy.
The result is handed to ``nlpsol`` as ``grad_f``, ``jac_g`` and ``hess_lag``, so CasADi never
differentiates the horizon.

Cost stages contribute ``1/2 ||r(z, theta)||^2`` (r already whitened by its sigma); scalar
stages contribute ``f(z, theta)`` itself; quadratic stages contribute
``1/2 d^T H d + g^T d`` with ``d = z - z_bar`` and ``theta = [z_bar, g, H (column-major)]`` (the
filter's arrival prior: its value, gradient ``H d + g`` and Hessian ``H`` are written directly
in the assembled graph — as one SX expression the dense 113 x 113 form was 64,000
instructions, which neither the SX virtual machine nor gcc handle gracefully); constraint
stages contribute rows ``lbg <= g(z, theta) <= ubg``. The Hessian of the Lagrangian is exact
by default (``J^T J + sum_i r_i grad^2 r_i`` for cost stages) or Gauss-Newton for the cost
stages (``hessian="gauss-newton"``, constraint curvature always exact).
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass, field

import casadi as ca
import numpy as np


KINDS = ("cost", "robust", "scalar", "quadratic", "constraint")
LOSSES = ("huber", "cauchy", "geman")


def irls_weight(stage: "Stage", val: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The IRLS weight rho'(|r|^2) of a robust stage's linearised rows ``val`` (m, n_out) at
    scales ``c`` (m,): the Gauss-Newton weight of 1/2 rho(|r|^2) in the marginalisations."""
    return robust_rho(stage.loss.partition("+")[0], np.sum(val * val, axis=1), c)[1]


def robust_rho2(loss: str, s, c):
    """rho''(s) of ``robust_rho``'s losses (negative: each is concave in s). CasADi or numpy."""
    c2 = c * c
    if loss == "huber":
        return -0.5 / c2 * (1 + s / c2) ** -1.5
    if loss == "cauchy":
        return -1 / c2 / (1 + s / c2) ** 2
    if loss == "geman":
        return -2 / c2 / (1 + s / c2) ** 3
    raise ValueError(f"unknown loss {loss!r}")


def robust_rho(loss: str, s, c):
    """rho(s) and rho'(s) of a robust loss on s = |r|^2 with scale c (config.Robust):
    pseudo-Huber ``2 c^2 (sqrt(1 + s/c^2) - 1)``, Cauchy ``c^2 log(1 + s/c^2)``, Geman-McClure
    ``s / (1 + s/c^2)``; rho(s) ~ s
    and rho' ~ 1 near zero. Works on numpy arrays and CasADi expressions."""
    c2 = c * c
    if loss == "huber":
        root = (1 + s / c2) ** 0.5
        return 2 * c2 * (root - 1), 1 / root
    if loss == "cauchy":
        return c2 * (np.log(1 + s / c2) if isinstance(s, np.ndarray) else ca.log(1 + s / c2)), 1 / (1 + s / c2)
    if loss == "geman":  # Geman-McClure: bounded by c^2, its pull on |r| >> c falls as c^4 / |r|^3
        return s / (1 + s / c2), 1 / (1 + s / c2) ** 2
    raise ValueError(f"unknown loss {loss!r}")


@dataclass
class Stage:
    """One block of the NLP repeated over ``n_inst`` instances.

    fun: casadi.Function ``(z, theta) -> out`` with dense column inputs/outputs.
    var_idx: (n_inst, n_z) indices into the decision vector (no repeats within a row).
    par_idx: (n_inst, n_theta) indices into the parameter vector.
    kind: ``"cost"`` (out is a whitened residual), ``"robust"`` (out is a whitened residual r,
        the cost ``1/2 rho(|r|^2)`` with ``loss`` and the scale c as theta's last entry),
        ``"scalar"`` (out is the cost),
        ``"quadratic"`` (a quadratic form, see the module docstring; ``fun`` gives its value) or
        ``"constraint"`` (out is g).
    term: the name under which its cost is reported (several stages may share one term).
    lbg, ubg: (n_g,) bounds per instance for a constraint stage (broadcast over instances).
    """

    name: str
    term: str
    kind: str
    fun: ca.Function
    var_idx: np.ndarray
    par_idx: np.ndarray
    lbg: np.ndarray | None = None
    ubg: np.ndarray | None = None
    loss: str | None = None  # robust stages: "huber" | "cauchy" | "geman", "+irls" for the IRLS Hessian, "+clipped" for the clipped one (scale = last theta entry)

    def __post_init__(self) -> None:
        self.var_idx = np.asarray(self.var_idx, dtype=np.int64).reshape(len(self.var_idx), -1)
        self.par_idx = np.asarray(self.par_idx, dtype=np.int64).reshape(len(self.var_idx), -1)
        if self.kind not in KINDS:
            raise ValueError(f"stage {self.name}: kind must be one of {', '.join(KINDS)}")
        base, _, variant = (self.loss or "").partition("+")
        if (self.kind == "robust") != (self.loss is not None) or (
            self.loss is not None and (base not in LOSSES or variant not in ("", "irls", "clipped"))
        ):
            raise ValueError(f"stage {self.name}: a robust stage needs a loss in {LOSSES} [+irls|+clipped] (and only a robust stage)")
        n_z = self.fun.size1_in(0)
        n_t = self.fun.size1_in(1)
        if self.var_idx.shape[1] != n_z or self.par_idx.shape[1] != n_t:
            raise ValueError(
                f"stage {self.name}: index shapes {self.var_idx.shape}, {self.par_idx.shape} "
                f"do not match function inputs ({n_z}, {n_t})"
            )
        if self.n_inst and n_z > 1:
            s = np.sort(self.var_idx, axis=1)
            if np.any(s[:, 1:] == s[:, :-1]):
                raise ValueError(f"stage {self.name}: a variable appears twice in one instance")
        if self.kind == "quadratic" and n_t != 2 * n_z + n_z * n_z:
            raise ValueError(f"stage {self.name}: a quadratic stage needs theta = [z_bar, g, H] ({2 * n_z + n_z * n_z}), got {n_t}")
        if self.kind == "constraint":
            n_g = self.fun.size1_out(0)
            self.lbg = np.zeros(n_g) if self.lbg is None else np.broadcast_to(self.lbg, (n_g,)).astype(float)
            self.ubg = np.zeros(n_g) if self.ubg is None else np.broadcast_to(self.ubg, (n_g,)).astype(float)

    @property
    def n_inst(self) -> int:
        return int(self.var_idx.shape[0])

    @property
    def n_out(self) -> int:
        return int(self.fun.size1_out(0))


def _triu_pattern(H: ca.SX) -> tuple[np.ndarray, np.ndarray, list]:
    """Local (i, j), i <= j, nonzeros of a symmetric SX matrix and their expressions."""
    sp = H.sparsity()
    rows = np.array(sp.row(), dtype=np.int64)
    colind = np.array(sp.colind(), dtype=np.int64)
    cols = np.repeat(np.arange(sp.size2()), np.diff(colind))
    keep = rows <= cols
    nz = H.nonzeros()
    exprs = [nz[i] for i in np.nonzero(keep)[0]]
    return rows[keep], cols[keep], exprs


#: sparsity patterns and summation matrices of recent assemblies, keyed by a digest of their
#: index arrays: a smoother's passes rebuild problems that differ in a stage's loss, not in where
#: its entries go (the least-squares and the robust pass: the same Jacobian and Hessian
#: patterns), and their construction (casadi's Sparsity from Python lists) is ~40 % of a build
_PATTERN_CACHE: dict = {}
_PATTERN_CACHE_SIZE = 6


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=np.int64)
        h.update(str(a.shape).encode())
        h.update(a.data)
    return h.hexdigest()


def _pattern_cached(key: tuple, make):
    hit = _PATTERN_CACHE.pop(key, None)
    if hit is None:
        hit = make()
    _PATTERN_CACHE[key] = hit  # most recently used last
    while len(_PATTERN_CACHE) > _PATTERN_CACHE_SIZE:
        _PATTERN_CACHE.pop(next(iter(_PATTERN_CACHE)))
    return hit


def _ccs(nrow: int, ncol: int, rows: np.ndarray, cols: np.ndarray) -> tuple[ca.Sparsity, np.ndarray]:
    """Sparsity of the (row, col) triplets and, per triplet, its nonzero index (duplicates share
    one); cached per content (``_PATTERN_CACHE``)."""
    key = ("ccs", int(nrow), int(ncol), _digest(rows, cols))
    return _pattern_cached(key, lambda: _ccs_uncached(nrow, ncol, rows, cols))


def _ccs_uncached(nrow: int, ncol: int, rows: np.ndarray, cols: np.ndarray) -> tuple[ca.Sparsity, np.ndarray]:
    key = cols.astype(np.int64) * nrow + rows.astype(np.int64)
    uniq, inverse = np.unique(key, return_inverse=True)
    u_cols = uniq // nrow
    u_rows = uniq % nrow
    colind = np.zeros(ncol + 1, dtype=np.int64)
    np.add.at(colind, u_cols + 1, 1)
    colind = np.cumsum(colind)
    sp = ca.Sparsity(int(nrow), int(ncol), colind.tolist(), u_rows.tolist())
    return sp, inverse.astype(np.int64)


def _sum_matrix(n_rows: int, target: np.ndarray) -> ca.DM:
    """Sparse 0/1 matrix S with (S v)[target[j]] += v[j] (one nonzero per column); cached per
    content (``_PATTERN_CACHE``)."""
    key = ("sum", int(n_rows), _digest(target))
    return _pattern_cached(key, lambda: _sum_matrix_uncached(n_rows, target))


def _sum_matrix_uncached(n_rows: int, target: np.ndarray) -> ca.DM:
    n_cols = len(target)
    sp = ca.Sparsity(int(n_rows), int(n_cols), np.arange(n_cols + 1).tolist(), np.asarray(target, dtype=np.int64).tolist())
    return ca.DM(sp, 1.0)


@dataclass
class _StageDerivs:
    stage: Stage
    f_val: ca.Function  # (z, th) -> scalar cost or g
    f_grad: ca.Function  # cost: (z, th) -> (f, grad_nz) ; constraint: (z, th) -> (g, jac_nz)
    f_hess: ca.Function  # cost: (z, th, lam_f) -> hess_nz ; constraint: (z, th, lam) -> hess_nz
    jac_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    jac_cols: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    hess_i: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    hess_j: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    f_rj: ca.Function | None = None  # (z, th) -> (out, dense d out / dz); None: built in-process


#: SX functions with common-subexpression elimination (the Hessian blocks repeat a lot)
_FOPTS = {"cse": True}


_DERIV_CACHE: dict = {}
_RJ_CACHE: dict = {}
_RJ_MAP: dict = {}


def buffered(fun: ca.Function) -> "BufferedFunction":
    """This thread's ``BufferedFunction`` of ``fun``, cached with the function when its outputs
    are small (at most ``BUFFER_CACHE_MAX`` values: the filter's and the seams' few instants);
    a larger one (a whole horizon's linearisation) gets a fresh one, freed after the call."""
    if sum(fun.nnz_out(i) for i in range(fun.n_out())) > BUFFER_CACHE_MAX:
        return BufferedFunction(fun)
    key = (id(fun), threading.get_ident())
    hit = _BUFFERS.get(key)
    if hit is None or hit.fun is not fun:
        hit = _BUFFERS[key] = BufferedFunction(fun)
    return hit


#: the largest output (values) whose bound arrays ``buffered`` keeps between calls (2 MB)
BUFFER_CACHE_MAX = 1 << 18


_BUFFERS: dict = {}


class BufferedFunction:
    """A casadi Function evaluated into preallocated numpy arrays (``Function.buffer``): no
    DM is built for the inputs nor the outputs. On a filter window (n = 1,022) a DM call with
    its conversions cost ~0.2 ms against ~0.02 ms for the evaluation itself, and a window's
    solve makes ~7-35 of them. One per thread where functions are shared (``buffered``).
    ``__call__(*inputs)`` copies each input into its bound array, evaluates and returns the
    outputs as dense arrays (column-major, flattened; an output whose sparsity is not dense is
    scattered into its dense shape). The returned arrays are this object's own and are
    overwritten by the next call: copy what must outlive it."""

    def __init__(self, fun: ca.Function):
        self.fun = fun
        self._buf, self._eval = fun.buffer()
        self._in = []
        for i in range(fun.n_in()):
            sp = fun.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"{fun.name()}: input {i} is not dense")
            a = np.zeros(sp.nnz())
            self._buf.set_arg(i, memoryview(a))
            self._in.append(a)
        self._out, self._dense = [], []
        for i in range(fun.n_out()):
            sp = fun.sparsity_out(i)
            a = np.zeros(sp.nnz())
            self._buf.set_res(i, memoryview(a))
            self._out.append(a)
            self._dense.append(None if sp.is_dense() else (sp.numel(), np.asarray(sp.find(), dtype=np.int64)))

    def bind(self, i: int, array: np.ndarray) -> None:
        """Make ``array`` (float64, contiguous, input i's size) input i's storage: several
        functions can then share one parameter vector, written once."""
        if array.dtype != np.float64 or not array.flags.c_contiguous or array.size != self._in[i].size:
            raise ValueError(f"{self.fun.name()}: input {i} needs a contiguous float64 array of {self._in[i].size}")
        self._buf.set_arg(i, memoryview(array))
        self._in[i] = array

    def set(self, i: int, value) -> None:
        """Copy ``value`` into input i (e.g. the parameter vector, once per solve)."""
        self._in[i][:] = np.ravel(value.full() if isinstance(value, ca.DM) else value)

    def __call__(self, *inputs) -> list[np.ndarray]:
        """Evaluate with the leading inputs replaced by ``inputs`` (the others, and a None, as
        last set)."""
        for a, v in zip(self._in, inputs):
            if v is not None:
                a[:] = np.ravel(v.full() if isinstance(v, ca.DM) else v)
        self._eval()
        out = []
        for a, d in zip(self._out, self._dense):
            if d is None:
                out.append(a)
            else:
                full = np.zeros(d[0])
                full[d[1]] = a
                out.append(full)
        return out


def residual_jacobian_function(stage: Stage) -> ca.Function:
    """``(z, th) -> (out, d out/dz dense)`` of a cost or constraint stage (cached per function)."""
    key = id(stage.fun)
    hit = _RJ_CACHE.get(key)
    if hit is not None and hit[0] is stage.fun:
        return hit[1]
    fun = stage.fun
    z = ca.SX.sym("z", fun.size1_in(0))
    th = ca.SX.sym("th", fun.size1_in(1))
    out = fun(z, th)
    F = ca.Function(f"{stage.name}_rj", [z, th], [out, ca.densify(ca.jacobian(out, z))], _FOPTS)
    _RJ_CACHE[key] = (stage.fun, F)
    return F


def _derive(stage: Stage, hessian: str) -> _StageDerivs:
    """Derivative functions of a stage, cached per (stage function, kind, loss, Hessian mode):
    problems of several sizes (the filter's windows) share them."""
    key = (id(stage.fun), stage.kind, stage.loss, hessian)
    hit = _DERIV_CACHE.get(key)
    if hit is not None and hit[0] is stage.fun:
        d = hit[1]
        return _StageDerivs(stage, d.f_val, d.f_grad, d.f_hess, d.jac_rows, d.jac_cols, d.hess_i, d.hess_j)
    d = _derive_uncached(stage, hessian)
    _DERIV_CACHE[key] = (stage.fun, d)
    return d


def _derive_uncached(stage: Stage, hessian: str) -> _StageDerivs:
    fun = stage.fun
    if stage.kind == "quadratic":  # assembled directly (module docstring): only the pattern
        n_z = fun.size1_in(0)
        hi, hj = np.triu_indices(n_z)
        return _StageDerivs(stage, None, None, None, hess_i=hi.astype(np.int64), hess_j=hj.astype(np.int64))
    z = ca.SX.sym("z", fun.size1_in(0))
    th = ca.SX.sym("th", fun.size1_in(1))
    out = fun(z, th)
    if stage.kind in ("cost", "scalar", "robust"):
        lam = ca.SX.sym("lam_f")
        if stage.kind == "scalar":  # out is the cost itself (e.g. a quadratic form)
            f = out
            grad = ca.gradient(f, z)
            H = ca.hessian(f, z)[0]
        elif stage.kind == "robust":
            loss, _, variant = stage.loss.partition("+")
            rho, drho = robust_rho(loss, ca.sumsqr(out), th[th.numel() - 1])
            f = 0.5 * rho
            J = ca.jacobian(out, z)
            grad = drho * ca.mtimes(J.T, out)
            if variant == "irls":
                # the IRLS weight rho'(s) times the least-squares Hessian, without the rho''
                # term (negative beyond the scale): the filter's 10-iteration windows failed to
                # converge with it after a false zero-velocity update. The gradient is exact, so
                # the solution is the same; only the Newton steps differ.
                H_ls = ca.hessian(0.5 * ca.sumsqr(out), z)[0] if hessian == "exact" else ca.mtimes(J.T, J)
                H = drho * H_ls
            elif variant == "clipped":
                # the exact curvature of the loss, clipped at zero: along r the weight of
                # J^T r r^T J / s is rho' + 2 s rho'' (exact Hessian of 1/2 rho(|r|^2) in r),
                # replaced by 0 where negative (beyond the loss's inflection); across r it is
                # rho'. Near the solution the inliers get their exact Hessian (the IRLS weight
                # alone left IPOPT a linear tail: 53 iterations for 13 on an 80 s walk), the
                # far outliers none of the negative curvature that costs inertia corrections.
                s_r = ca.sumsqr(out)
                d2 = robust_rho2(loss, s_r, th[th.numel() - 1])
                along = drho + 2 * s_r * d2
                coef = ca.if_else(along > 0, 2 * d2, -drho / (s_r + 1e-300))
                Jr = ca.mtimes(J.T, out)
                H_ls = ca.hessian(0.5 * ca.sumsqr(out), z)[0] if hessian == "exact" else ca.mtimes(J.T, J)
                H = drho * H_ls + coef * ca.mtimes(Jr, Jr.T)
            else:
                H = ca.hessian(f, z)[0] if hessian == "exact" else drho * ca.mtimes(J.T, J)
        else:
            f = 0.5 * ca.sumsqr(out)
            J = ca.jacobian(out, z)
            grad = ca.mtimes(J.T, out)
            H = ca.hessian(f, z)[0] if hessian == "exact" else ca.mtimes(J.T, J)
        hi, hj, hexpr = _triu_pattern(H)
        d = _StageDerivs(
            stage,
            ca.Function(f"{stage.name}_f", [z, th], [f], _FOPTS),
            ca.Function(f"{stage.name}_g", [z, th], [f, ca.densify(grad)], _FOPTS),
            ca.Function(f"{stage.name}_h", [z, th, lam], [lam * ca.vertcat(*hexpr) if hexpr else ca.SX(0, 1)], _FOPTS),
            hess_i=hi,
            hess_j=hj,
        )
        return d
    g = out
    J = ca.jacobian(g, z)
    spJ = J.sparsity()
    jr = np.array(spJ.row(), dtype=np.int64)
    jc = np.repeat(np.arange(spJ.size2()), np.diff(np.array(spJ.colind(), dtype=np.int64)))
    lam = ca.SX.sym("lam", g.numel())
    H = ca.hessian(ca.dot(lam, g), z)[0]
    hi, hj, hexpr = _triu_pattern(H)
    return _StageDerivs(
        stage,
        ca.Function(f"{stage.name}_f", [z, th], [g], _FOPTS),
        ca.Function(f"{stage.name}_g", [z, th], [g, ca.vertcat(*J.nonzeros()) if J.nnz() else ca.SX(0, 1)], _FOPTS),
        ca.Function(f"{stage.name}_h", [z, th, lam], [ca.vertcat(*hexpr) if hexpr else ca.SX(0, 1)], _FOPTS),
        jac_rows=jr,
        jac_cols=jc,
        hess_i=hi,
        hess_j=hj,
    )


class AssembledNLP:
    """The global NLP functions assembled from stages (see the module docstring).

    Attributes after construction: ``n_x``, ``n_p``, ``n_g``, ``lbg``, ``ubg``, ``nlp`` (the
    dict for ``nlpsol``), ``fun_options`` (``grad_f``, ``jac_g``, ``hess_lag`` for nlpsol),
    ``term_cost`` (a Function ``(x, p) -> cost per term``), ``g_fun``.
    """

    def __init__(self, n_x: int, n_p: int, stages: list[Stage], hessian: str = "exact", functions=None,
                 late_stages: tuple = ()):
        """``functions``: optional ``derivs -> {i: [value, gradient, Hessian(, residual
        Jacobian)]}`` giving drop-in replacements (compiled ones) before the one assembly.

        ``late_stages``: names of cost stages whose gradient and Hessian entries are summed
        apart from the others' and added after (``_build``): the others' index maps (sparsity
        patterns, summation matrices: ~40 % of a build) are then those of every problem with
        the same other stages, and come from the pattern cache (``_PATTERN_CACHE``) — a
        windowed smoother's windows of one length differ in their stance-height pairs and
        seam priors only. The same NLP (the same patterns; an entry that both groups write
        is summed in another order, i.e. equal to round-off)."""
        if hessian not in ("exact", "gauss-newton"):
            raise ValueError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
        self.n_x = int(n_x)
        self.n_p = int(n_p)
        self.late_stages = tuple(late_stages)
        self.stages = [s for s in stages if s.n_inst > 0]
        self.hessian = hessian
        for s in self.stages:
            if s.var_idx.max(initial=-1) >= n_x or s.par_idx.max(initial=-1) >= n_p:
                raise ValueError(f"stage {s.name}: index out of range")
        self.derivs = [_derive(s, hessian) for s in self.stages]
        if functions is not None:
            self._swap(functions(self.derivs))
        self._build()

    def _build(self) -> None:
        X = ca.MX.sym("x", self.n_x)
        P = ca.MX.sym("p", self.n_p)
        LF = ca.MX.sym("lam_f")
        cons = [d for d in self.derivs if d.stage.kind == "constraint"]
        self.n_g = int(sum(d.stage.n_inst * d.stage.n_out for d in cons))
        LG = ca.MX.sym("lam_g", self.n_g)

        terms = sorted({d.stage.term for d in self.derivs if d.stage.kind != "constraint"})
        self.terms = terms
        term_vals: dict[str, list] = {t: [] for t in terms}
        f_parts, grad_parts, grad_targets = [], [], []
        g_parts, jnz_parts, j_rows, j_cols = [], [], [], []
        h_parts, h_rows, h_cols = [], [], []
        grad_late, h_late = [], []  # per part: from a ``late_stages`` stage
        lbg, ubg = [], []
        g_off = 0
        n_base = 0  # the x entries the other stages touch: [0, n_base)
        for d in self.derivs:
            s = d.stage
            n = s.n_inst
            late = s.name in self.late_stages and s.kind != "constraint"
            if not late:
                n_base = max(n_base, int(s.var_idx.max(initial=-1)) + 1)
            n_grad, n_h = len(grad_parts), len(h_parts)
            Z = ca.reshape(X[s.var_idx.ravel().tolist()], s.var_idx.shape[1], n)
            TH = ca.reshape(P[s.par_idx.ravel().tolist()], s.par_idx.shape[1], n) if s.par_idx.shape[1] else ca.MX(0, n)
            if s.kind == "quadratic":
                n_z = s.var_idx.shape[1]
                tri = (2 * n_z + d.hess_j * n_z + d.hess_i).tolist()  # H[i, j], column-major
                vals, grads, hs = [], [], []
                for k in range(n):
                    z, th = Z[:, k], TH[:, k]
                    dz = z - th[:n_z]
                    Hd = ca.mtimes(ca.reshape(th[2 * n_z :], n_z, n_z), dz)
                    vals.append(0.5 * ca.dot(dz, Hd) + ca.dot(th[n_z : 2 * n_z], dz))
                    grads.append(Hd + th[n_z : 2 * n_z])
                    hs.append(LF * th[tri])
                total = ca.sum1(ca.vertcat(*vals))
                f_parts.append(total)
                term_vals[s.term].append(total)
                grad_parts.append(ca.vertcat(*grads))
                grad_targets.append(s.var_idx.ravel())
                h_parts.append(ca.vertcat(*hs))
                gi = s.var_idx[:, d.hess_i].ravel()
                gj = s.var_idx[:, d.hess_j].ravel()
                h_rows.append(np.minimum(gi, gj))
                h_cols.append(np.maximum(gi, gj))
                grad_late += [late] * (len(grad_parts) - n_grad)
                h_late += [late] * (len(h_parts) - n_h)
                continue
            fmap = d.f_grad.map(n, "serial")
            _, gnz = fmap(Z, TH)
            val = d.f_val.map(n, "serial")(Z, TH)
            if s.kind in ("cost", "scalar", "robust"):
                total = ca.sum2(val)
                f_parts.append(total)
                term_vals[s.term].append(total)
                grad_parts.append(ca.vec(gnz))
                grad_targets.append(s.var_idx.ravel())
                hm = d.f_hess.map(n, "serial")
                hnz = hm(Z, TH, ca.repmat(LF, 1, n))
            else:
                g_parts.append(ca.vec(val))
                if len(d.jac_rows):
                    jnz_parts.append(ca.vec(gnz))
                    k = np.arange(n)[:, None]
                    j_rows.append((g_off + k * s.n_out + d.jac_rows[None, :]).ravel())
                    j_cols.append(s.var_idx[:, d.jac_cols].ravel())
                lam = ca.reshape(LG[g_off : g_off + n * s.n_out], s.n_out, n)
                hm = d.f_hess.map(n, "serial")
                hnz = hm(Z, TH, lam)
                lbg.append(np.tile(s.lbg, n))
                ubg.append(np.tile(s.ubg, n))
                g_off += n * s.n_out
            if len(d.hess_i):
                h_parts.append(ca.vec(hnz))
                gi = s.var_idx[:, d.hess_i].ravel()
                gj = s.var_idx[:, d.hess_j].ravel()
                h_rows.append(np.minimum(gi, gj))
                h_cols.append(np.maximum(gi, gj))
            grad_late += [late] * (len(grad_parts) - n_grad)
            h_late += [late] * (len(h_parts) - n_h)

        f = ca.sum1(ca.vertcat(*f_parts)) if f_parts else ca.MX(0)
        split = any(grad_late) or any(h_late)
        if not split:
            n_base = self.n_x
        if grad_parts and not split:
            S = _sum_matrix(self.n_x, np.concatenate(grad_targets))
            grad = ca.mtimes(S, ca.vertcat(*grad_parts))
        elif grad_parts:  # the other stages' sum (its matrix from the cache), then the late ones'
            grad = ca.MX(self.n_x, 1)
            for flag in (False, True):
                ks = [k for k, fl in enumerate(grad_late) if fl == flag]
                if not ks:
                    continue
                tg = np.concatenate([grad_targets[k] for k in ks])
                n_rows = self.n_x if flag else n_base
                S = _sum_matrix_uncached(n_rows, tg) if flag else _sum_matrix(n_rows, tg)
                part = ca.mtimes(S, ca.vertcat(*[grad_parts[k] for k in ks]))
                grad = grad + (part if n_rows == self.n_x else ca.vertcat(part, ca.MX(self.n_x - n_rows, 1)))
        else:
            grad = ca.MX(self.n_x, 1)
        g = ca.vertcat(*g_parts) if g_parts else ca.MX(0, 1)

        if jnz_parts:
            rows = np.concatenate(j_rows)
            cols = np.concatenate(j_cols)
            spJ, where = _ccs(self.n_g, n_base, rows, cols)
            if spJ.nnz() != len(rows):
                raise AssertionError("two constraint stages wrote the same Jacobian entry")
            perm = np.empty(len(where), dtype=np.int64)
            perm[where] = np.arange(len(where))
            jcat = ca.vertcat(*jnz_parts)
            J = ca.sparsity_cast(jcat[perm.tolist()], spJ)
            if n_base < self.n_x:
                J = ca.horzcat(J, ca.MX(self.n_g, self.n_x - n_base))
        else:
            J = ca.MX(self.n_g, self.n_x)

        if h_parts and not split:
            rows = np.concatenate(h_rows)
            cols = np.concatenate(h_cols)
            spH, where = _ccs(self.n_x, self.n_x, rows, cols)
            B = _sum_matrix(spH.nnz(), where)
            H = ca.sparsity_cast(ca.mtimes(B, ca.vertcat(*h_parts)), spH)
        elif h_parts:  # as the gradient: the other stages' block (cached patterns) plus the late ones'
            H = ca.MX(self.n_x, self.n_x)
            for flag in (False, True):
                ks = [k for k, fl in enumerate(h_late) if fl == flag]
                if not ks:
                    continue
                rows = np.concatenate([h_rows[k] for k in ks])
                cols = np.concatenate([h_cols[k] for k in ks])
                n_h = self.n_x if flag else n_base
                spH, where = _ccs_uncached(n_h, n_h, rows, cols) if flag else _ccs(n_h, n_h, rows, cols)
                B = _sum_matrix_uncached(spH.nnz(), where) if flag else _sum_matrix(spH.nnz(), where)
                part = ca.sparsity_cast(ca.mtimes(B, ca.vertcat(*[h_parts[k] for k in ks])), spH)
                if n_h < self.n_x:
                    part = ca.diagcat(part, ca.MX(self.n_x - n_h, self.n_x - n_h))
                H = H + part
        else:
            H = ca.MX(self.n_x, self.n_x)
        self.hess_sparsity = H.sparsity()
        self.jac_sparsity = J.sparsity()

        self.nlp = {"x": X, "p": P, "f": f, "g": g}
        self.f_fun = ca.Function("nlp_f", [X, P], [f], ["x", "p"], ["f"])
        self.g_fun = ca.Function("nlp_g", [X, P], [g], ["x", "p"], ["g"])
        self.fun_options = {
            "grad_f": ca.Function("nlp_grad_f", [X, P], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("nlp_jac_g", [X, P], [g, J], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function(
                "nlp_hess_l", [X, P, LF, LG], [H], ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]
            ),
        }
        self.term_cost = ca.Function(
            "term_cost",
            [X, P],
            [ca.vertcat(*[ca.sum1(ca.vertcat(*term_vals[t])) for t in terms])] if terms else [ca.MX(0, 1)],
        )
        self.lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self.ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        # constraint row ranges per stage name, for reporting violations per block
        self.g_ranges: dict[str, tuple[int, int]] = {}
        off = 0
        for d in cons:
            n = d.stage.n_inst * d.stage.n_out
            self.g_ranges[d.stage.name] = (off, off + n)
            off += n

    # -- linearisation of selected stage instances (the filter's marginalisation) ---------
    def _res_jac(self, d: _StageDerivs, m: int) -> ca.Function:
        F = d.f_rj if d.f_rj is not None else residual_jacobian_function(d.stage)
        key = (id(F), m)
        hit = _RJ_MAP.get(key)
        if hit is None or hit[0] is not F:
            hit = (F, F.map(m, "serial") if m > 1 else F)
            _RJ_MAP[key] = hit
        return hit[1]

    def use_functions(self, funs: dict[int, list[ca.Function]]) -> None:
        """Replace stage ``i``'s (value, gradient, Hessian[, residual Jacobian]) functions by
        drop-in equivalents — compiled ones (``gnssmocap.estimator.codegen``) — and
        re-assemble. Same inputs, outputs and sparsity, so the NLP is unchanged."""
        self._swap(funs)
        self._build()

    def _swap(self, funs: dict[int, list[ca.Function]]) -> None:
        import dataclasses

        for i, fs in funs.items():
            d = self.derivs[i]
            rj = fs[3] if len(fs) > 3 else d.f_rj
            self.derivs[i] = dataclasses.replace(d, f_val=fs[0], f_grad=fs[1], f_hess=fs[2], f_rj=rj)

    def linearize(self, x: np.ndarray, p: np.ndarray, select: dict[str, np.ndarray]):
        """Residuals/constraints and their Jacobians for the selected instances of stages.

        ``select``: stage name -> instance indices. Returns a list of
        ``(stage, var_idx (m, n_z), out (m, n_out), J (m, n_out, n_z))``.
        """
        out = []
        for d in self.derivs:
            s = d.stage
            inst = select.get(s.name)
            if inst is None or len(inst) == 0:
                continue
            inst = np.asarray(inst, dtype=np.int64)
            m = len(inst)
            vi = s.var_idx[inst]
            n_z = vi.shape[1]
            # the mapped function's inputs (n_z, m) and (n_th, m) column-major, i.e. x[vi] row by
            # row; its outputs (n_out, m) and (n_out, m n_z) column-major, into bound arrays
            th = p[s.par_idx[inst]].ravel() if s.par_idx.shape[1] else np.zeros(0)
            val, jac = buffered(self._res_jac(d, m))(x[vi].ravel(), th)
            val = val.reshape(m, s.n_out).copy()
            jac = jac.reshape(m, n_z, s.n_out).transpose(0, 2, 1).copy()
            out.append((s, vi, val, jac))
        return out

    def cost_by_term(self, x: np.ndarray, p: np.ndarray) -> dict[str, float]:
        vals = np.asarray(self.term_cost(x, p)).ravel()
        return {t: float(v) for t, v in zip(self.terms, vals)}
