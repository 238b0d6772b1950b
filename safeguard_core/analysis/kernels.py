"""Compiled (numba) kernels of reach's fast loop: Eqn (13) on the raw parts ``(c, G, Σ)`` of a probabilistic
zonotope in ζ = [e; ε] coordinates, a block of ``BLOCK`` candidates at a time.

Why compiled: in numpy the loop is memory-bound. Every call streams the whole batch through memory, so a step
reads and writes each candidate's generators several times (measured: ~16 MB per step for 1000 candidates).
Here a block's state (a few KB per candidate) stays in cache for the whole horizon and each step touches it
once. Candidates are independent: the kernels release the GIL and the caller may split a batch over threads.
The state dimension ``n``, input dimension ``n_u`` and measurement dimension ``n_z`` reach the compiler as the
lengths of the tuple ``dims`` (one compiled specialization per system size), so the small matrix loops have
constant trip counts and are unrolled (measured 3x faster than the same loops with run-time bounds).

Per candidate and step ``k`` (``J = I − LC``, ``Σ̃ = m²Σ``):

- hull radii of ``e`` and ``ê = e + ε`` on the rows the remainder bound reads
  (``|c| + Σ_j |G_ij| + √Σ̃_ii``), ``du = |K|·rad_ê``;
- the linearization bounds ``(l^f, l^f̄)`` from the dynamics' compiled ``remainder_kernel``, or, when the
  dynamics has none, from the caller, who computes them from :func:`hull_radii` with the plugin's numpy
  ``remainder_bound`` (one call per step for the whole batch);
- ``Σ̃' = Φ Σ̃ Φᵀ + N`` with ``Φ = [[A − BK, −BK], [0, J A]]`` (block-triangular: the separation principle) and
  ``N = [[Q_f, −Q_f Jᵀ], [−J Q_f, J (Q_f + diag(l^f̄²)) Jᵀ + L R̃ Lᵀ]]``, ``Q_f = m²Q + diag(l^f²)``;
- ``G' = [Φ G | [0; L diag(b̄)]]`` and ``c' = Φ c``;
- the recorded position parts (``Σ`` scaled back by ``1/m²``) and the segment's end set.

Girard reductions happen inside the kernel when the set type reduces exactly by :func:`girard` (it says so with
``reduces_by_girard``), otherwise between kernel calls with the set type's own ``reduce``.
"""

from __future__ import annotations

import functools
import math
from typing import Literal, TypedDict

import numpy as np
from numba import njit, types

__all__ = ["REMAINDER_SIGNATURE", "advance", "first_class", "girard", "hull_radii", "size_tag"]

#: Signature of a dynamics' compiled remainder bound (``Dynamics.remainder_kernel``), for a block of ``b``
#: candidates: ``f(x (b, n), u (b, n_u), dx (b, 2, n), du (b, n_u), params (p,), out (b, 2, n))`` writes into
#: ``out[i, r]`` the bound of ``remainder_bound(x[i], u[i], dx[i, r], du[i])`` for both boxes ``r = 0, 1``.
REMAINDER_SIGNATURE = types.void(
    types.float64[:, ::1],
    types.float64[:, ::1],
    types.float64[:, :, ::1],
    types.float64[:, ::1],
    types.float64[::1],
    types.float64[:, :, ::1],
)


class _JitOptions(TypedDict, total=False):
    """The ``numba.njit`` keywords the kernels share (a TypedDict so that ``njit(**opts)`` type-checks)."""

    cache: bool
    fastmath: set[str]
    inline: Literal["never", "always"]


_OPTS: _JitOptions = {"cache": True, "fastmath": {"contract"}}
#: Candidates stepped in lockstep by :func:`advance`: the remainder kernel is called once per block and step
#: (an opaque call inside the per-candidate step measured ~200 ns of lost optimisation per call). Measured on
#: the rover bench batch, one thread, 31 alternating runs: 4, 6, 8 -> 24.3-24.4 ms, 16 -> 25.5, 32 -> 26.1
#: (the block's double-buffered state then outgrows the 48 KB L1 cache).
BLOCK = 8
_INLINE: _JitOptions = {**_OPTS, "inline": "always"}


class _FirstClass(types.WrapperAddressProtocol):
    """A compiled remainder bound as a first-class function argument of :func:`advance`: numba then receives the
    function's address (measured ~9 µs per kernel call, against ~45 µs for a dispatcher argument)."""

    def __init__(self, fn) -> None:
        cres = None
        if hasattr(fn, "get_compile_result"):
            cres = fn.get_compile_result(REMAINDER_SIGNATURE)
        if cres is None:
            from ..contract.errors import InputError

            raise InputError(
                "remainder_kernel: expected a numba function compiled for the signature "
                f"safeguard_core.analysis.kernels.REMAINDER_SIGNATURE ({REMAINDER_SIGNATURE}), got {fn!r}"
            )
        self.fn = fn
        self.addr = cres.library.get_pointer_to_function(cres.fndesc.llvm_cfunc_wrapper_name)

    def __wrapper_address__(self) -> int:
        return self.addr

    def signature(self):
        return REMAINDER_SIGNATURE


@functools.lru_cache(maxsize=32)
def first_class(fn) -> _FirstClass:
    """``fn`` (an ``@njit(REMAINDER_SIGNATURE)`` function) wrapped for :func:`advance`; cached per function."""
    return _FirstClass(fn)


def size_tag(n: int, n_u: int, n_z: int) -> tuple:
    """The ``dims`` argument of the kernels: tuples whose lengths are the compile-time sizes."""
    return ((0,) * n, (0,) * n_u, (0,) * n_z)


@njit(**_INLINE)
def _radii(dims, rd, c, c_nonzero, G, g, S, K, uses_du, dx, du):
    """Interval-hull radii of ``e`` (``dx[0]``) and ``ê`` (``dx[1]``) on the rows ``rd`` (zero elsewhere: the remainder
    bound does not read them), and ``du = |K| dx[1]`` (the caller passes every row in ``rd`` when it is used)."""
    n, n_u = len(dims[0]), len(dims[1])
    for i in range(n):
        dx[0, i] = 0.0
        dx[1, i] = 0.0
    for r in rd:
        s0 = math.sqrt(max(S[r, r], 0.0))
        s1 = math.sqrt(max(S[r, r] + 2.0 * S[r, n + r] + S[n + r, n + r], 0.0))
        if c_nonzero:
            s0 += abs(c[r])
            s1 += abs(c[r] + c[n + r])
        ge, gh = G[r], G[n + r]
        for j in range(g):
            a = ge[j]
            s0 += abs(a)
            s1 += abs(a + gh[j])
        dx[0, r] = s0
        dx[1, r] = s1
    for i in range(n_u):
        s = 0.0
        if uses_du:
            for j in range(n):
                s += abs(K[i, j]) * dx[1, j]
        du[i] = s


@njit(**_OPTS)
def hull_radii(dims, k, rd, c, c_nonzero, G, g, S, K, uses_du, dx_out, du_out):
    """``_radii`` of every candidate of the state ``(c (B, 2n), G (B, 2n, ·), Σ̃ (B, 2n, 2n))`` at step ``k``
    (``K`` ``(B, N, n_u, n)``) into ``dx_out (B, 2, n)``, ``du_out (B, n_u)``."""
    for b in range(S.shape[0]):
        _radii(dims, rd, c[b], c_nonzero, G[b], g, S[b], K[b, k], uses_du, dx_out[b], du_out[b])


@njit(**_INLINE)
def _record(k, seg, ps, c, c_nonzero, G, g, S, inv_m2, Gpos, Spos, cpos, G_end, S_end, c_end):
    """Write state ``k`` of one candidate: its position parts, and the end set when ``k`` ends the segment."""
    p = ps.shape[0]
    gu = Gpos.shape[2]
    for r in range(p):
        src = G[ps[r]]
        dst = Gpos[k, r]
        for j in range(g):
            dst[j] = src[j]
        for j in range(g, gu):
            dst[j] = 0.0
        for s in range(p):
            Spos[k, r, s] = S[ps[r], ps[s]] * inv_m2
        if c_nonzero:
            cpos[k, r] = c[ps[r]]
    if k == seg:
        d = S.shape[0]
        for i in range(d):
            for j in range(g):
                G_end[i, j] = G[i, j]
            for j in range(d):
                S_end[i, j] = S[i, j] * inv_m2
            c_end[i] = c[i] if c_nonzero else 0.0


@njit(**_INLINE)
def _girard(G, g, keep, out, metric):
    """Girard's reduction of one candidate's ``G[:, :g]`` into ``out[:, :keep + d]``: the ``keep`` generators with
    the largest ``|g|₁ − |g|∞`` (stable order), then the box ``diag(Σ|g_i|)·(1 + 1e-12)`` of the rest."""
    d = G.shape[0]
    for j in range(g):
        s = 0.0
        mx = 0.0
        for i in range(d):  # the order of np.sum(np.abs(G), axis=-2) − np.max(..., axis=-2)
            a = abs(G[i, j])
            s += a
            mx = max(mx, a)
        metric[j] = s - mx
    idx = np.argsort(metric[:g], kind="mergesort")  # stable, like np.argsort(kind="stable")
    for i in range(d):
        for t in range(keep):
            out[i, t] = G[i, idx[g - keep + t]]
        box = 0.0
        for t in range(g - keep):
            box += abs(G[i, idx[t]])
        for t in range(d):
            out[i, keep + t] = 0.0
        out[i, keep + i] = box * (1.0 + 1e-12)


@njit(**_OPTS)
def girard(G, keep, out):
    """Girard's reduction (``_girard``) of every ``G (B, d, g)`` into ``out (B, d, keep + d)``."""
    metric = np.empty(G.shape[2])
    for b in range(G.shape[0]):
        _girard(G[b], G.shape[2], keep, out[b], metric)


@njit(**_INLINE)
def _step_matrices(dims, Ak, Bk, Kk, Lk, Ck, Acl, BK, J, M):
    """``BK``, ``Acl = A − BK``, ``J = I − LC``, ``M = J A`` of one candidate and step."""
    n, n_u, n_z = len(dims[0]), len(dims[1]), len(dims[2])
    for i in range(n):
        for j in range(n):
            s = 0.0
            for l in range(n_z):
                s += Lk[i, l] * Ck[l, j]
            J[i, j] = (1.0 if i == j else 0.0) - s
            t = 0.0
            for l in range(n_u):
                t += Bk[i, l] * Kk[l, j]
            BK[i, j] = t
            Acl[i, j] = Ak[i, j] - t
    for i in range(n):
        for j in range(n):
            s = 0.0
            for l in range(n):
                s += J[i, l] * Ak[l, j]
            M[i, j] = s


@njit(**_INLINE)
def _covariance(dims, Sc, Acl, BK, J, M, Lk, Qt, Rt, lf, U, V, Qf, T, LR, Sn):
    """``Σ̃' = Φ Σ̃ Φᵀ + N`` (see the module docstring) into ``Sn``."""
    n, n_z = len(dims[0]), len(dims[2])
    # U = [Acl, −BK] Σ̃ (top rows of ΦΣ̃), V = M Σ̃_εε (its bottom-right block)
    for i in range(n):
        for j in range(2 * n):
            s = 0.0
            for l in range(n):
                s += Acl[i, l] * Sc[l, j] - BK[i, l] * Sc[n + l, j]
            U[i, j] = s
        for j in range(n):
            s = 0.0
            for l in range(n):
                s += M[i, l] * Sc[n + l, n + j]
            V[i, j] = s
    # noise: Q_f = Q̃ + diag(l^f²), T = J (Q_f + diag(l^f̄²)), LR = L R̃
    for i in range(n):
        for j in range(n):
            Qf[i, j] = Qt[i, j]
        Qf[i, i] += lf[0, i] * lf[0, i]
    for i in range(n):
        for j in range(n):
            s = J[i, j] * (lf[1, j] * lf[1, j])
            for l in range(n):
                s += J[i, l] * Qf[l, j]
            T[i, j] = s
        for j in range(n_z):
            s = 0.0
            for l in range(n_z):
                s += Lk[i, l] * Rt[l, j]
            LR[i, j] = s
    for i in range(n):
        for j in range(i, n):
            s11 = Qf[i, j]
            s22 = 0.0
            for l in range(n):
                s11 += U[i, l] * Acl[j, l] - U[i, n + l] * BK[j, l]
                s22 += V[i, l] * M[j, l] + T[i, l] * J[j, l]
            for l in range(n_z):
                s22 += LR[i, l] * Lk[j, l]
            Sn[i, j] = s11
            Sn[j, i] = s11
            Sn[n + i, n + j] = s22
            Sn[n + j, n + i] = s22
        for j in range(n):
            s12 = 0.0
            for l in range(n):
                s12 += U[i, n + l] * M[j, l] - Qf[i, l] * J[j, l]
            Sn[i, n + j] = s12
            Sn[n + j, i] = s12


@njit(**_INLINE)
def _map_generators(dims, Gc, g, Acl, BK, M, bk, q, Gn):
    """``Gn = [Φ G | [0; L diag(b̄)]]`` as row updates over the columns (contiguous, vectorized)."""
    n = len(dims[0])
    for i in range(n):
        re, rh = Gn[i], Gn[n + i]
        for j in range(g):
            re[j] = 0.0
            rh[j] = 0.0
        for l in range(n):
            a, p2, mm = Acl[i, l], BK[i, l], M[i, l]
            ge, gh = Gc[l], Gc[n + l]
            for j in range(g):
                re[j] += a * ge[j] - p2 * gh[j]
                rh[j] += mm * gh[j]
        for j in range(q):
            re[g + j] = 0.0
            rh[g + j] = bk[i, j]


@njit(nogil=True, **_OPTS)
def advance(
    dims,
    b_lo,
    b_hi,
    k0,
    k1,
    last,
    seg,
    g0,
    A,
    Bm,
    K,
    L,
    C,
    bias,
    Qt,
    Rt,
    rd,
    lin,
    uses_du,
    x_ref,
    u_ref,
    remainder,
    rem_params,
    lin_in,
    reduce_at,
    keep,
    c,
    c_nonzero,
    G,
    S,
    ps,
    inv_m2,
    Gpos,
    Spos,
    cpos,
    G_end,
    S_end,
    c_end,
):
    """Steps ``k0 … k1−1`` of candidates ``b_lo … b_hi−1``, in place on the state ``(c (B, 2n), G (B, 2n, cap),
    Σ̃ (B, 2n, 2n))`` (``G`` holds ``g0`` columns at ``k0``). Records states ``k0 … k1−1`` (and ``k1`` when
    ``last``) into ``Gpos (B, N+1, p, g_used)``, ``Spos``, ``cpos``, and the end set at step ``seg``.

    Per-step inputs are candidate-major ``(B, N, ·, ·)``: ``A``, ``Bm``, ``K`` (the gain, ``δu = −Kê``), ``L``,
    ``C`` (``(1, 1, ·, ·)`` when constant), ``bias`` (ê rows of the bias generators). ``lin``: add the
    linearization errors; with ``remainder`` None they come from ``lin_in (B, 2, n)`` (one step per call).
    ``reduce_at[k]``: Girard-reduce (``_girard``) to ``keep + 2n`` generators after step ``k``.
    Releases the GIL: disjoint candidate ranges may run in parallel threads."""
    n, n_u, n_z = len(dims[0]), len(dims[1]), len(dims[2])
    d = 2 * n
    q = bias.shape[3]
    cap = G.shape[2]
    const_C = C.shape[0] == 1 and C.shape[1] == 1  # (1, 1, n_z, n): the same C at every step
    # block state, double-buffered ([parity, candidate]); every candidate of a block steps in lockstep
    Gw, Sw, cw = np.empty((2, BLOCK, d, cap)), np.empty((2, BLOCK, d, d)), np.zeros((2, BLOCK, d))
    xb, ub = np.empty((BLOCK, n)), np.empty((BLOCK, n_u))
    dxb, dub, lfb = np.empty((BLOCK, 2, n)), np.empty((BLOCK, n_u)), np.zeros((BLOCK, 2, n))
    # per-candidate step scratch, reused
    Acl, BK, J, M = np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n))
    U, V = np.empty((n, d)), np.empty((n, n))
    Qf, T, LR = np.empty((n, n)), np.empty((n, n)), np.empty((n, n_z))
    metric = np.empty(cap)
    for b0 in range(b_lo, b_hi, BLOCK):
        nb = min(BLOCK, b_hi - b0)
        for i in range(nb):
            Gw[0, i, :, :g0] = G[b0 + i, :, :g0]
            Sw[0, i] = S[b0 + i]
            cw[0, i] = c[b0 + i]
        cur, scur = 0, 0  # parities of the generator and of the covariance/centre buffers
        g = g0
        for k in range(k0, k1):
            for i in range(nb):
                b = b0 + i
                _record(
                    k,
                    seg,
                    ps,
                    cw[scur, i],
                    c_nonzero,
                    Gw[cur, i],
                    g,
                    Sw[scur, i],
                    inv_m2,
                    Gpos[b],
                    Spos[b],
                    cpos[b],
                    G_end[b],
                    S_end[b],
                    c_end[b],
                )
            if lin:
                if remainder is None:
                    for i in range(nb):
                        lfb[i] = lin_in[b0 + i]
                else:  # one call for the block: the candidates' bounds are independent
                    for i in range(nb):
                        b = b0 + i
                        _radii(
                            dims,
                            rd,
                            cw[scur, i],
                            c_nonzero,
                            Gw[cur, i],
                            g,
                            Sw[scur, i],
                            K[b, k],
                            uses_du,
                            dxb[i],
                            dub[i],
                        )
                        xb[i] = x_ref[b, k]
                        ub[i] = u_ref[b, k]
                    remainder(xb[:nb], ub[:nb], dxb[:nb], dub[:nb], rem_params, lfb[:nb])
            for i in range(nb):
                b = b0 + i
                Ak, Bk, Kk, Lk = A[b, k], Bm[b, k], K[b, k], L[b, k]
                Ck = C[0, 0] if const_C else C[b, k]
                _step_matrices(dims, Ak, Bk, Kk, Lk, Ck, Acl, BK, J, M)
                _covariance(dims, Sw[scur, i], Acl, BK, J, M, Lk, Qt, Rt, lfb[i], U, V, Qf, T, LR, Sw[1 - scur, i])
                _map_generators(dims, Gw[cur, i], g, Acl, BK, M, bias[b, k], q, Gw[1 - cur, i])
                if c_nonzero:
                    cc, cn = cw[scur, i], cw[1 - scur, i]
                    for r in range(n):
                        s = 0.0
                        t = 0.0
                        for l in range(n):
                            s += Acl[r, l] * cc[l] - BK[r, l] * cc[n + l]
                            t += M[r, l] * cc[n + l]
                        cn[r] = s
                        cn[n + r] = t
            g += q
            cur, scur = 1 - cur, 1 - scur
            if reduce_at[k]:
                for i in range(nb):
                    _girard(Gw[cur, i], g, keep, Gw[1 - cur, i], metric)
                g = keep + d
                cur = 1 - cur
        for i in range(nb):
            b = b0 + i
            if last:
                _record(
                    k1,
                    seg,
                    ps,
                    cw[scur, i],
                    c_nonzero,
                    Gw[cur, i],
                    g,
                    Sw[scur, i],
                    inv_m2,
                    Gpos[b],
                    Spos[b],
                    cpos[b],
                    G_end[b],
                    S_end[b],
                    c_end[b],
                )
            G[b, :, :g] = Gw[cur, i, :, :g]
            S[b] = Sw[scur, i]
            c[b] = cw[scur, i]
