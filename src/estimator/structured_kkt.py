"""The KKT system of an instant-ordered NLP as a block-tridiagonal Cholesky with a bordered block.

The Gauss-Newton backend's ``gn_step = "structured"`` (``gnssmocap.estimator.gauss_newton``)
solves, at every iteration,

    [ H + delta I   J^T ] [ dx ]   [ r_x ]
    [ J             0   ] [ y  ] = [ r_g ]

by exploiting what the layout (``gnssmocap.estimator.layout``) makes of it: the variables are
ordered by instant (N blocks of ``nb``, the instant's states and per-instant extras), the
constant unknowns (accelerometer biases, segment lengths, mounts) come last (``nc``); every
constraint row touches one instant, plus possibly the constants; the cost couples instant k
with k + 1 (the dynamics), except for a few entries between instants further apart (the
stance-height pairs: one foot's height at consecutive foot-flats).

Per instant, the constraint rows are eliminated as the KKT blocks' quasi-definite form does it
(Vanderbei 1995): with ``[H + delta I, J^T; J, -eps I]`` the multipliers are
``y = (J dx - r_g) / eps`` and the primal system is

    P dx = r_x + J^T r_g / eps,        P = H + delta I + J^T J / eps,

which is positive definite exactly when ``H + delta I`` is on the constraints' null space (for
small eps, Finsler's lemma): so its Cholesky factorization *is* the inertia test of IPOPT's
inertia correction, without a copy of the factor. Because each constraint row touches one
instant, ``J^T J`` keeps P block-tridiagonal with a border. Iterative refinement against the
unregularised KKT matrix removes ``eps`` (as the LDL^T of the ``sqp`` step does).

The far entries (instants more than one apart) are moved into the border: each far entry
``h`` at (i, j) is ``|h| (e_i e_i^T + e_j e_j^T) - |h| w w^T`` with ``w = e_i - sign(h) e_j``, so

    P = A - W D W^T,   A block-tridiagonal (the far entries' |h| on its diagonal),
    D = diag(|h|),

and P is the Schur complement of the positive ``D^{-1}`` in

    [ A     B      W      ]
    [ B^T   P_cc   0      ]      (B: instants x constants, P_cc: constants x constants)
    [ W^T   0      D^{-1} ]

which is therefore positive definite exactly when P is. It is factorised as a block-tridiagonal
Cholesky of A (a loop over the N blocks, one LAPACK ``dpotrf`` and ``dtrsm`` each), the
border's columns carried along (a far entry's column only from its first instant on), and the
dense Cholesky of the border's Schur complement. Any Cholesky failure means "not positive
definite": the caller raises delta.

Nothing here knows which variable is which: the blocks follow from the layout's (N, nb) when
the NLP carries it (``AssembledNLP.instant_blocks``) or from the sparsity alone, and the
structure is verified against the sparsity either way (``StructureError`` when it does not
hold: the caller then uses another step).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sps
from scipy.linalg import blas, lapack

#: the constraint block's regularisation eps (removed by refinement): small enough that the
#: refinement contracts fast (J H^-1 J^T is ~1e-8 at millimetre sigmas), large enough that
#: J^T J / eps (~1e11) leaves the Cholesky of P digits to resolve the null space's curvature
EPS_C = 1e-11
#: the static regularisation of P's diagonal (as the LDL^T's: removed by refinement)
REG_X = 1e-8
#: far entries smaller than this relative to their diagonals are left out of the factorization
#: (refinement against the exact matrix accounts for them)
FAR_DROP = 1e-14


class StructureError(ValueError):
    """The NLP does not have the instant-block structure this factorization needs."""


def infer_blocks(n: int, rows: np.ndarray, cols: np.ndarray) -> tuple[int, int]:
    """``(N, nb)`` from the coupling pattern alone (``rows``, ``cols``: the symmetric pairs of
    the Hessian and of variables sharing a constraint row): the trailing constants are the
    variables coupled to the first half of the horizon from its second half, and nb the
    smallest divisor of the remaining count under which no pair is more than one block apart
    (all but a few: the far entries; at most one per 100 variables)."""
    lo = np.arange(n)
    np.minimum.at(lo, rows, cols)
    np.minimum.at(lo, cols, rows)
    far = lo < np.arange(n) - n // 2
    n_t = n
    while n_t > 0 and far[n_t - 1]:
        n_t -= 1
    if n_t < 2:
        raise StructureError("no instant blocks found in the sparsity")
    keep = (rows < n_t) & (cols < n_t)
    r, c = rows[keep], cols[keep]
    for nb in range(1, n_t // 2 + 1):
        if n_t % nb:
            continue
        if np.count_nonzero(np.abs(r // nb - c // nb) > 1) <= n_t // 100:
            return n_t // nb, nb
    raise StructureError("the sparsity is not block-banded in time")


class StructuredKKT:
    """The block-tridiagonal-with-border factorization of the KKT matrix (module docstring).

    ``rH, cH``: the Hessian's upper-triangle pattern (rH <= cH), in the order of its nonzeros;
    ``rJ, cJ``: the constraint Jacobian's pattern, in the order of its nonzeros; ``blocks``:
    ``(N, nb)`` or None (inferred). ``factor(h_nz, j_nz, delta)`` returns True when
    ``H + delta I`` is positive definite on the constraints' null space (then ``solve`` works).
    """

    def __init__(self, n: int, m: int, rH, cH, rJ, cJ, blocks=None):
        rH, cH, rJ, cJ = (np.asarray(a, dtype=np.int64) for a in (rH, cH, rJ, cJ))
        self.n, self.m = n, m
        if blocks is None:
            # variables sharing a constraint row are coupled through J^T J
            a, b = self._jtj_pairs(rJ, cJ)
            blocks = infer_blocks(n, np.concatenate([rH, cJ[a]]), np.concatenate([cH, cJ[b]]))
        N, nb = (int(v) for v in blocks)
        n_t = N * nb
        nc = n - n_t
        if N < 1 or nb < 1 or nc < 0:
            raise StructureError(f"blocks {blocks} do not fit {n} variables")
        self.N, self.nb, self.nc, self.n_t = N, nb, nc, n_t
        idx = np.arange(n)
        blk = np.where(idx < n_t, idx // nb, -1)
        loc = np.where(idx < n_t, idx % nb, idx - n_t)
        # constraint rows: one instant each (plus constants)
        bj = blk[cJ]
        inst = bj >= 0
        rmin = np.full(m, np.iinfo(np.int64).max)
        rmax = np.full(m, -1)
        np.minimum.at(rmin, rJ[inst], bj[inst])
        np.maximum.at(rmax, rJ[inst], bj[inst])
        if np.any((rmax >= 0) & (rmin != rmax)):
            bad = int(np.nonzero((rmax >= 0) & (rmin != rmax))[0][0])
            raise StructureError(f"constraint row {bad} touches more than one instant")
        # sizes of the dense parts in one flat buffer: diagonal blocks, superdiagonal blocks
        # (instant k, instant k+1), border (instant k x constants), constants' block
        o_D, o_F = 0, N * nb * nb
        o_B = o_F + max(N - 1, 0) * nb * nb
        o_G = o_B + N * nb * nc
        self._size = o_G + nc * nc
        self._o = (o_D, o_F, o_B, o_G)

        def pos_inst(k, i, j):  # (i, j) of the diagonal block k
            return o_D + (k * nb + i) * nb + j

        # -- Hessian entries -> buffer slots (a symmetric entry in a dense block twice)
        bi, bc = blk[rH], blk[cH]
        li, lc = loc[rH], loc[cH]
        src, dst = [], []
        e = np.arange(len(rH))
        m_G = bi < 0  # rH <= cH and constants last: then both are constants
        src += [e[m_G], e[m_G & (rH != cH)]]
        dst += [o_G + li[m_G] * nc + lc[m_G], o_G + lc[m_G & (rH != cH)] * nc + li[m_G & (rH != cH)]]
        m_B = (bi >= 0) & (bc < 0)
        src.append(e[m_B])
        dst.append(o_B + (bi[m_B] * nb + li[m_B]) * nc + lc[m_B])
        d = bc - bi
        m_D = (bi >= 0) & (bc >= 0) & (d == 0)
        off = m_D & (rH != cH)
        src += [e[m_D], e[off]]
        dst += [pos_inst(bi[m_D], li[m_D], lc[m_D]), pos_inst(bi[off], lc[off], li[off])]
        m_F = (bi >= 0) & (bc >= 0) & (d == 1)
        src.append(e[m_F])
        dst.append(o_F + (bi[m_F] * nb + li[m_F]) * nb + lc[m_F])
        self._h_src = np.concatenate(src)
        self._h_dst = np.concatenate(dst)
        m_far = (bi >= 0) & (bc >= 0) & (d > 1)
        self._far = np.nonzero(m_far)[0]  # Hessian nonzeros between instants > 1 apart
        order = np.argsort(bi[self._far], kind="stable")  # by first instant: a prefix is active
        self._far = self._far[order]
        self._far_i, self._far_j = rH[self._far], cH[self._far]
        self._far_bi, self._far_bj = bi[self._far], bc[self._far]
        dg_i = np.nonzero(rH == cH)[0]
        self._hdiag = np.zeros(n, dtype=np.int64) - 1
        self._hdiag[rH[dg_i]] = dg_i
        # -- J^T J -> buffer slots (ordered pairs of one row's nonzeros)
        a, b = self._jtj_pairs(rJ, cJ)
        ca_, cb_ = cJ[a], cJ[b]
        ba_, bb_ = blk[ca_], blk[cb_]
        la, lb = loc[ca_], loc[cb_]
        keep_D = (ba_ >= 0) & (bb_ >= 0)
        keep_B = (ba_ >= 0) & (bb_ < 0)
        keep_G = (ba_ < 0) & (bb_ < 0)
        self._jj_a = np.concatenate([a[keep_D], a[keep_B], a[keep_G]])
        self._jj_b = np.concatenate([b[keep_D], b[keep_B], b[keep_G]])
        self._jj_dst = np.concatenate([
            pos_inst(ba_[keep_D], la[keep_D], lb[keep_D]),
            o_B + (ba_[keep_B] * nb + la[keep_B]) * nc + lb[keep_B],
            o_G + la[keep_G] * nc + lb[keep_G],
        ])
        self._diag_dst = np.concatenate([pos_inst(np.arange(n_t) // nb, np.arange(n_t) % nb, np.arange(n_t) % nb),
                                         o_G + np.arange(nc) * (nc + 1)])
        self._blk, self._loc = blk, loc
        # the factor's positions in LAPACK's lower band storage (kd = 2 nb - 1, column-major):
        # the triangular solves are then one ``dtbsv`` each instead of a loop over blocks
        self.kd = kd = max(2 * nb - 1, 0)
        tr, tc = np.tril_indices(nb)
        self._tril = (tr, tc)
        kk = np.arange(N, dtype=np.int64)[:, None] * nb
        pos_d = (tr - tc)[None, :] + (kd + 1) * (kk + tc[None, :])
        rr, cc = np.divmod(np.arange(nb * nb), nb)
        pos_o = (nb + rr - cc)[None, :] + (kd + 1) * (kk[: max(N - 1, 0)] + cc[None, :])
        self._band_pos = np.concatenate([pos_d.ravel(), pos_o.ravel()]).astype(np.int64)
        self._band = np.zeros((kd + 1) * n_t)
        # the same positions as strided views of the flat band (no index arrays): L[i, j] is at
        # i + kd j, so block k's diagonal block is the (nb, nb) view with strides (1, kd) from
        # k nb (kd + 1) and its subdiagonal block the same from k nb (kd + 1) + nb. A diagonal
        # view's upper triangle aliases positions outside the band's nonzeros (the rows of block
        # k + 2, and row nb - 1 of the subdiagonal block, which its own write restores after):
        # the factor's upper triangle is zero (``clean``), so writing the diagonal block first
        # and the subdiagonal one after leaves exactly the band (``factor``)
        it = self._band.itemsize
        self._band_d = np.lib.stride_tricks.as_strided(self._band, (N, nb, nb), (nb * (kd + 1) * it, it, kd * it),
                                                       writeable=True) if n_t else None
        self._band_o = (np.lib.stride_tricks.as_strided(self._band[nb:], (N - 1, nb, nb), (nb * (kd + 1) * it, it, kd * it),
                                                        writeable=True) if N > 1 else None)
        self._all_dst = np.concatenate([self._h_dst, self._jj_dst])
        self._Jrow, self._Jcol = rJ, cJ
        self._rH, self._cH = rH, cH
        self.n_far = len(self._far)
        self.ok = False

    @staticmethod
    def _jtj_pairs(rJ: np.ndarray, cJ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every ordered pair (a, b) of nonzeros of J (indices into its nonzeros) in one row."""
        srt = np.argsort(rJ, kind="stable")
        rs = rJ[srt]
        if len(rs) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        m = int(rs[-1]) + 1
        cnt = np.bincount(rs, minlength=m)
        start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        rep = cnt[rs]
        A = np.repeat(np.arange(len(srt)), rep)
        first = np.concatenate([[0], np.cumsum(rep)[:-1]])
        t = np.arange(len(A)) - np.repeat(first, rep)
        B = start[rs[A]] + t
        return srt[A], srt[B]

    # -- factorization ----------------------------------------------------------------------
    def factor(self, h_nz: np.ndarray, j_nz: np.ndarray, delta: float) -> bool:
        """Assemble P = H + (delta + REG_X) I + J^T J / EPS_C in blocks and factorise it;
        False when it is not positive definite (a Cholesky pivot <= 0 or not finite)."""
        N, nb, nc = self.N, self.nb, self.nc
        o_D, o_F, o_B, o_G = self._o
        w = np.concatenate([h_nz[self._h_src], j_nz[self._jj_a] * j_nz[self._jj_b] * (1.0 / EPS_C)])
        buf = np.bincount(self._all_dst, weights=w, minlength=self._size)
        buf[self._diag_dst] += delta + REG_X
        # far entries: |h| onto the two diagonals, -|h| w w^T into the border
        hf = h_nz[self._far]
        di, dj = self._hdiag[self._far_i], self._hdiag[self._far_j]
        scale = np.sqrt(np.abs(np.where(di >= 0, h_nz[np.maximum(di, 0)], 1.0) * np.where(dj >= 0, h_nz[np.maximum(dj, 0)], 1.0)))
        use = np.abs(hf) > FAR_DROP * scale
        fi, fj, fbi, fbj, hf = self._far_i[use], self._far_j[use], self._far_bi[use], self._far_bj[use], hf[use]
        ah = np.abs(hf)
        np.add.at(buf, self._diag_dst[fi], ah)
        np.add.at(buf, self._diag_dst[fj], ah)
        if not np.all(np.isfinite(buf)):
            return self._fail()
        D = buf[o_D:o_F].reshape(N, nb, nb)
        F = buf[o_F:o_B].reshape(max(N - 1, 0), nb, nb)
        Bc = buf[o_B:o_G].reshape(N, nb, nc)
        G = buf[o_G:].reshape(nc, nc)
        K = len(hf)
        nbd = nc + K
        # border columns per instant: the constants' block, and the far columns (+1 at i,
        # -sign(h) at j), active from their first instant (sorted so: a prefix)
        act = np.searchsorted(fbi, np.arange(N), side="right")  # far columns active at block k
        ent_k = np.concatenate([fbi, fbj])
        ent_r = np.concatenate([self._loc[fi], self._loc[fj]])
        ent_c = nc + np.concatenate([np.arange(K), np.arange(K)])
        ent_v = np.concatenate([np.ones(K), -np.sign(hf)])
        by_k = np.argsort(ent_k, kind="stable")
        ent_k, ent_r, ent_c, ent_v = ent_k[by_k], ent_r[by_k], ent_c[by_k], ent_v[by_k]
        ent_lo = np.searchsorted(ent_k, np.arange(N), side="left")
        ent_hi = np.searchsorted(ent_k, np.arange(N), side="right")
        band_d, band_o = self._band_d, self._band_o
        Y = np.zeros((self.n_t, nbd), order="F")  # L^{-1} [B, W]: a far column from its first instant on
        dpotrf, dtrsm, dsyrk = lapack.dpotrf, blas.dtrsm, blas.dsyrk
        prev = None
        y_prev = None
        for k in range(N):
            Ak = D[k]
            if prev is not None:
                Ak = Ak - prev @ prev.T
            L, info = dpotrf(Ak, lower=1, clean=1, overwrite_a=0)
            if info != 0:
                return self._fail()
            band_d[k] = L  # the upper triangle zero (clean = 1): see the views in __init__
            if k:
                band_o[k - 1] = prev  # after block k - 1's diagonal write, which aliased its row nb - 1
            wk = nc + int(act[k])
            T = np.zeros((nb, wk))
            T[:, :nc] = Bc[k]
            lo_, hi_ = ent_lo[k], ent_hi[k]
            if hi_ > lo_:
                T[ent_r[lo_:hi_], ent_c[lo_:hi_]] += ent_v[lo_:hi_]
            if y_prev is not None and prev is not None:
                T[:, : y_prev.shape[1]] -= prev @ y_prev
            if wk:
                Yk = dtrsm(1.0, L, T, side=0, lower=1, trans_a=0)
                Y[k * nb : (k + 1) * nb, :wk] = Yk
            else:
                Yk = T
            y_prev = Yk
            if k < N - 1:
                prev = dtrsm(1.0, L, F[k].T, side=1, lower=1, trans_a=1)  # F_k^T L_k^-T
        Gaug = np.zeros((nbd, nbd))
        Gaug[:nc, :nc] = G
        if K:
            Gaug[nc:, nc:] = np.diag(1.0 / ah)
        # the border's Schur complement G - Y^T Y (its lower triangle: one dsyrk)
        Sc = Gaug - dsyrk(1.0, Y, trans=1, lower=1) if nbd and self.n_t else Gaug
        if nbd:
            LS, info = dpotrf(Sc, lower=1, clean=1)
            if info != 0 or not np.all(np.isfinite(LS)):
                return self._fail()
        else:
            LS = np.zeros((0, 0))
        self._Y, self._LS = Y, LS
        self._K = K
        self.ok = True
        return True

    def _fail(self) -> bool:
        self.ok = False
        return False

    def solve_primal(self, b: np.ndarray) -> np.ndarray:
        """P^{-1} b for the factorised P (the far entries exactly, through the border):
        ``z = L^{-1} b_x``, ``u = S^{-1} (b_u - Y^T z)``, ``x = L^{-T} (z - Y u)``."""
        n_t, kd = self.n_t, self.kd
        band = self._band.reshape((kd + 1, n_t), order="F")
        Y, LS = self._Y, self._LS
        z = blas.dtbsv(kd, band, np.ascontiguousarray(b[:n_t]), lower=1) if n_t else np.zeros(0)
        bu = np.concatenate([b[n_t:], np.zeros(self._K)])
        u = lapack.dpotrs(LS, bu - Y.T @ z, lower=1)[0] if len(bu) else bu
        x = blas.dtbsv(kd, band, z - Y @ u if len(bu) else z, lower=1, trans=1) if n_t else np.zeros(0)
        return np.concatenate([x, u[: self.nc]])

    def solve_kkt(self, r: np.ndarray, j_nz: np.ndarray, Jm: sps.csc_matrix | None = None) -> np.ndarray:
        """The regularised KKT system ``[H + (delta + REG_X) I, J^T; J, -EPS_C I]`` solved from
        P's factor: ``dx = P^{-1} (r_x + J^T r_g / eps)``, ``y = (J dx - r_g) / eps``."""
        n = self.n
        if Jm is None:
            Jm = sps.csc_matrix((j_nz, (self._Jrow, self._Jcol)), shape=(self.m, n))
        rx, rg = r[:n], r[n:]
        dx = self.solve_primal(rx + Jm.T @ (rg / EPS_C))
        y = (Jm @ dx - rg) / EPS_C
        return np.concatenate([dx, y])
