"""Compiled (numba) 3-D ``exact`` collision test: whitened GJK with a certified separating direction.

One (set, obstacle) pair at a time, a contiguous range of pairs per call (``exact3d_range(lo, hi, ...)``; it
releases the GIL, so :func:`safeguard_core.analysis.threads.for_each_range` runs shares in threads). For pair ``k``:

* the set is ``S = c + Gβ ⊕ Ell(Q) ⊕ D_f`` (``|β|∞ <= 1``, ``Ell(Q) = {y : yᵀQ⁻¹y <= 1}``, ``D_f`` the footprint
  ball), the obstacle a box ``o + diag(h) β'`` or a ball ``o ⊕ D_ρ`` (``h = 0``); ``R = f (+ ρ)``;
* ``S`` meets the obstacle iff ``0 ∈ P ⊕ Ell(Q)`` with ``P = (c − o) ⊕ Z(0, G) ⊕ Z(0, diag h) ⊕ D_R``;
* **certificate** ("disjoint" is answered only with one): a direction ``l`` with
  ``ψ(l) = lᵀ(c − o) − |Gᵀl|₁ − Σ_j h_j|l_j| − R|l| − √(lᵀQl + e|l|²) > CERT_TOL · scale · |l|`` — the exact
  support functions of ``P`` and ``Ell(Q)`` in the original coordinates with the caller's ``Q`` (``e`` covers
  the round-off of ``lᵀQl``, the tolerance all other round-off; ``scale = 1 + |c|₁ + |o|₁ + |G|₁ + √tr Q + R
  + Σh``);
* cheap certificate first: the three axis directions (interval hulls apart);
* otherwise whiten with ``W = Q_ε^{-1/2}`` (Jacobi eigen-decomposition of ``Q``; eigenvalues raised by
  ``1e-13 λ_max + ε₀``, ``ε₀ = 1e-14 |G|²_F + 1e-24 (1 + |c|²)``: the formula of ``sets.whitening``) so the
  ellipsoid is the unit ball: collision iff ``dist(0, A) <= 1`` for ``A = W P``;
* GJK on ``A`` (support mapping ``W (c − o − Σ g_i sgn(g_iᵀl) − h ∘ sgn(l) − R l/|l|)`` at ``l = W v``,
  ``O(g)``; the simplex starts at the whitened centre offset, its closest point by trying every sub-simplex):
  each iterate ``v`` is an upper bound ``|v| >= dist`` and its direction ``l = W v`` is tried as a certificate
  (``ψ(l) >= vᵀw − |v|`` for the support point ``w``: a certificate as soon as the whitened lower bound
  ``vᵀw/|v|`` exceeds 1). "Not disjoint" when ``|v|² <= 1 + WHITENED_SLACK`` (a point of ``A`` in the unit ball);
  undecided when the iterate stops improving (``|v|² − vᵀw <= GAP_REL |v|²`` or ``|v|`` not decreasing) or after
  ``MAX_ITER`` iterations;
* undecided pairs: GJK in the original coordinates on ``P ⊕ Ell(Q)`` against the origin (support point of the
  ellipsoid ``Ql/√(lᵀQl)``), every iterate's direction tried as a certificate; none: "not disjoint". Whitening
  a nearly singular ``Q`` stretches ``A`` by up to ~1e7, and the round-off of a closest point on such slivers,
  multiplied by ``W`` in ``l = W v``, can cost the whitened run its direction (seen on rank-2 covariances); the
  original coordinates have no such amplification.

Exactness: against a box without footprint (``R = 0``) ``A`` is a polytope and GJK reaches its closest point in
finitely many steps, so the answer is exact up to the whitening's ``Q_ε ⪰ Q`` (ellipsoid grown by <= 3e-7 of its
largest semi-axis), the slack and the certificate tolerance. With ``R > 0`` (footprint, ball obstacle) ``A`` has
a curved part and GJK converges without terminating; pairs still undecided after ``MAX_ITER`` iterations (in both
runs) are answered "not disjoint" (sound; none beyond 1e-6 of touching in the conformance kit's gauge oracle).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from .sets import WHITENED_SLACK

MAX_ITER = 128
GAP_REL = 1e-12
CERT_TOL = 1e-10
Q_ROUNDOFF = 1e-15  # e = Q_ROUNDOFF · Σ|Q_ij|: bound on the round-off of lᵀQl / |l|²

_OPTS = dict(cache=True, nogil=True, fastmath={"contract"})
_INLINE = dict(_OPTS, inline="always")


@njit(**_INLINE)
def _whiten(Q, k, eps0, A, V, W):
    """``W = Q_ε^{-1/2}`` of ``Q[k]`` into ``W`` (cyclic Jacobi on the symmetric part; scratch ``A``, ``V``)."""
    for i in range(3):
        for j in range(3):
            A[i, j] = 0.5 * (Q[k, i, j] + Q[k, j, i])
            V[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(32):
        off = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
        dia = A[0, 0] * A[0, 0] + A[1, 1] * A[1, 1] + A[2, 2] * A[2, 2]
        if off <= 1e-36 * dia or off == 0.0:
            break
        for pq in range(3):
            p = 0 if pq < 2 else 1
            q = 1 if pq == 0 else 2
            apq = A[p, q]
            if apq == 0.0:
                continue
            theta = (A[q, q] - A[p, p]) / (2.0 * apq)
            if abs(theta) > 1e150:
                t = 0.5 / theta
            else:
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
            cs = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * cs
            A[p, p] -= t * apq
            A[q, q] += t * apq
            A[p, q] = 0.0
            A[q, p] = 0.0
            r = 3 - p - q
            arp, arq = A[r, p], A[r, q]
            A[r, p] = A[p, r] = cs * arp - sn * arq
            A[r, q] = A[q, r] = sn * arp + cs * arq
            for i in range(3):
                vp, vq = V[i, p], V[i, q]
                V[i, p] = cs * vp - sn * vq
                V[i, q] = sn * vp + cs * vq
    wmax = max(abs(A[0, 0]), abs(A[1, 1]), abs(A[2, 2]))
    floor = 1e-13 * wmax + eps0
    s0 = 1.0 / math.sqrt(max(A[0, 0], 0.0) + floor)
    s1 = 1.0 / math.sqrt(max(A[1, 1], 0.0) + floor)
    s2 = 1.0 / math.sqrt(max(A[2, 2], 0.0) + floor)
    for i in range(3):
        for j in range(i, 3):
            w = V[i, 0] * s0 * V[j, 0] + V[i, 1] * s1 * V[j, 1] + V[i, 2] * s2 * V[j, 2]
            W[i, j] = w
            W[j, i] = w


@njit(**_OPTS)
def whiten3(Q, G, c):
    """``W (n, 3, 3)`` for ``Q (n, 3, 3)``, ``G (n, 3, g)``, ``c (n, 3)`` (the kernel's whitening, for tests)."""
    n = Q.shape[0]
    out = np.empty((n, 3, 3))
    A = np.empty((3, 3))
    V = np.empty((3, 3))
    for k in range(n):
        gg = 0.0
        for j in range(3):
            for i in range(G.shape[2]):
                gg += G[k, j, i] * G[k, j, i]
        eps0 = 1e-14 * gg + 1e-24 * (1.0 + c[k, 0] * c[k, 0] + c[k, 1] * c[k, 1] + c[k, 2] * c[k, 2])
        _whiten(Q, k, eps0, A, V, out[k])
    return out


@njit(**_INLINE)
def _closest(Y, n, T):
    """Closest point to the origin of ``conv(Y[:n])`` (``n <= 4``): tries every sub-simplex (projection onto its
    affine hull, kept when all barycentric weights are positive; the least norm wins). Keeps the winning
    sub-simplex in ``Y[:m]`` (scratch ``T``) and returns ``(m, vx, vy, vz)``."""
    best = np.inf
    bmask = 1
    bx = by = bz = 0.0
    for mask in range(1, 1 << n):
        cnt = 0
        i0 = i1 = i2 = i3 = -1
        for i in range(n):
            if mask & (1 << i):
                if cnt == 0:
                    i0 = i
                elif cnt == 1:
                    i1 = i
                elif cnt == 2:
                    i2 = i
                else:
                    i3 = i
                cnt += 1
        x0, y0, z0 = Y[i0, 0], Y[i0, 1], Y[i0, 2]
        if cnt == 1:
            px, py, pz = x0, y0, z0
        elif cnt == 2:
            dx, dy, dz = Y[i1, 0] - x0, Y[i1, 1] - y0, Y[i1, 2] - z0
            dd = dx * dx + dy * dy + dz * dz
            if not dd > 0.0:
                continue
            t = -(x0 * dx + y0 * dy + z0 * dz) / dd
            if not (t > 0.0 and t < 1.0):
                continue
            px, py, pz = x0 + t * dx, y0 + t * dy, z0 + t * dz
        elif cnt == 3:
            # projection onto the triangle's plane by cross products (a Gram determinant would cancel on the
            # slivers that whitening of a nearly flat Q produces)
            ax, ay, az = Y[i1, 0] - x0, Y[i1, 1] - y0, Y[i1, 2] - z0
            cx, cy, cz = Y[i2, 0] - x0, Y[i2, 1] - y0, Y[i2, 2] - z0
            nx, ny, nz = ay * cz - az * cy, az * cx - ax * cz, ax * cy - ay * cx
            nn = nx * nx + ny * ny + nz * nz
            if not nn > 1e-24 * (ax * ax + ay * ay + az * az) * (cx * cx + cy * cy + cz * cz):
                continue
            # q = −y0: μ1 = nᵀ(q × c)/|n|², μ2 = nᵀ(a × q)/|n|²
            mu1 = (nx * (-y0 * cz + z0 * cy) + ny * (-z0 * cx + x0 * cz) + nz * (-x0 * cy + y0 * cx)) / nn
            mu2 = (nx * (-ay * z0 + az * y0) + ny * (-az * x0 + ax * z0) + nz * (-ax * y0 + ay * x0)) / nn
            if not (mu1 > 0.0 and mu2 > 0.0 and mu1 + mu2 < 1.0):
                continue
            px, py, pz = x0 + mu1 * ax + mu2 * cx, y0 + mu1 * ay + mu2 * cy, z0 + mu1 * az + mu2 * cz
        else:
            # origin inside the tetrahedron: barycentric weights by signed volumes
            ax, ay, az = Y[i1, 0] - x0, Y[i1, 1] - y0, Y[i1, 2] - z0
            bx_, by_, bz_ = Y[i2, 0] - x0, Y[i2, 1] - y0, Y[i2, 2] - z0
            cx, cy, cz = Y[i3, 0] - x0, Y[i3, 1] - y0, Y[i3, 2] - z0
            vol = ax * (by_ * cz - bz_ * cy) - ay * (bx_ * cz - bz_ * cx) + az * (bx_ * cy - by_ * cx)
            if vol == 0.0:
                continue
            qx, qy, qz = -x0, -y0, -z0
            l1 = (qx * (by_ * cz - bz_ * cy) - qy * (bx_ * cz - bz_ * cx) + qz * (bx_ * cy - by_ * cx)) / vol
            l2 = (ax * (qy * cz - qz * cy) - ay * (qx * cz - qz * cx) + az * (qx * cy - qy * cx)) / vol
            l3 = (ax * (by_ * qz - bz_ * qy) - ay * (bx_ * qz - bz_ * qx) + az * (bx_ * qy - by_ * qx)) / vol
            if not (l1 > 0.0 and l2 > 0.0 and l3 > 0.0 and l1 + l2 + l3 < 1.0):
                continue
            px = py = pz = 0.0
        nn = px * px + py * py + pz * pz
        if nn < best:
            best = nn
            bmask = mask
            bx, by, bz = px, py, pz
    m = 0
    for i in range(n):
        if bmask & (1 << i):
            T[m, 0], T[m, 1], T[m, 2] = Y[i, 0], Y[i, 1], Y[i, 2]
            m += 1
    for i in range(m):
        Y[i, 0], Y[i, 1], Y[i, 2] = T[i, 0], T[i, 1], T[i, 2]
    return m, bx, by, bz


@njit(**_INLINE)
def _support(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, lx, ly, lz, with_ellipsoid):
    """The point ``p`` of ``P`` (``⊕ Ell(Q)`` if ``with_ellipsoid``) minimising ``lᵀp``, ``min_{p∈P} lᵀp`` (without
    the ellipsoid) and ``lᵀQl``: ``(px, py, pz, mn, ql)``."""
    s = 0.0
    px, py, pz = x0, x1, x2
    for i in range(G.shape[2]):
        a, b, e = G[k, 0, i], G[k, 1, i], G[k, 2, i]
        d = lx * a + ly * b + lz * e
        if d > 0.0:
            px -= a
            py -= b
            pz -= e
            s += d
        elif d < 0.0:
            px += a
            py += b
            pz += e
            s -= d
    s += h0 * abs(lx) + h1 * abs(ly) + h2 * abs(lz)
    px -= h0 if lx > 0.0 else (-h0 if lx < 0.0 else 0.0)
    py -= h1 if ly > 0.0 else (-h1 if ly < 0.0 else 0.0)
    pz -= h2 if lz > 0.0 else (-h2 if lz < 0.0 else 0.0)
    ln = math.sqrt(lx * lx + ly * ly + lz * lz)
    if Rk > 0.0 and ln > 0.0:
        s += Rk * ln
        px -= Rk * lx / ln
        py -= Rk * ly / ln
        pz -= Rk * lz / ln
    qx = Q[k, 0, 0] * lx + Q[k, 0, 1] * ly + Q[k, 0, 2] * lz
    qy = Q[k, 1, 0] * lx + Q[k, 1, 1] * ly + Q[k, 1, 2] * lz
    qz = Q[k, 2, 0] * lx + Q[k, 2, 1] * ly + Q[k, 2, 2] * lz
    ql = lx * qx + ly * qy + lz * qz
    if with_ellipsoid and ql > 0.0:
        sq = math.sqrt(ql)
        px -= qx / sq
        py -= qy / sq
        pz -= qz / sq
    return px, py, pz, lx * x0 + ly * x1 + lz * x2 - s, ql


@njit(**_INLINE)
def _whitened_gjk(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, tol, qerr, W, Y, T):
    """GJK on ``A = W P`` against the unit ball: 1 certified disjoint, 0 collision (a point of ``A`` within the
    unit ball), −1 undecided (converged or stalled without a certificate, or ``MAX_ITER``)."""
    vx = W[0, 0] * x0 + W[0, 1] * x1 + W[0, 2] * x2
    vy = W[1, 0] * x0 + W[1, 1] * x1 + W[1, 2] * x2
    vz = W[2, 0] * x0 + W[2, 1] * x1 + W[2, 2] * x2
    vv = vx * vx + vy * vy + vz * vz
    if vv <= 1.0 + WHITENED_SLACK:
        return 0
    Y[0, 0], Y[0, 1], Y[0, 2] = vx, vy, vz  # the centre offset is a point of A: |v| decreases from here on
    n = 1
    for _it in range(MAX_ITER):
        lx = W[0, 0] * vx + W[0, 1] * vy + W[0, 2] * vz
        ly = W[1, 0] * vx + W[1, 1] * vy + W[1, 2] * vz
        lz = W[2, 0] * vx + W[2, 1] * vy + W[2, 2] * vz
        px, py, pz, mn, ql = _support(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, lx, ly, lz, False)
        ln2 = lx * lx + ly * ly + lz * lz
        if mn - math.sqrt(max(ql, 0.0) + qerr * ln2) > tol * math.sqrt(ln2):
            return 1
        wx = W[0, 0] * px + W[0, 1] * py + W[0, 2] * pz
        wy = W[1, 0] * px + W[1, 1] * py + W[1, 2] * pz
        wz = W[2, 0] * px + W[2, 1] * py + W[2, 2] * pz
        if vv - (vx * wx + vy * wy + vz * wz) <= GAP_REL * vv:
            return -1  # converged without a certificate: touching, or a direction lost to round-off
        Y[n, 0], Y[n, 1], Y[n, 2] = wx, wy, wz
        n, vx, vy, vz = _closest(Y, n + 1, T)
        prev = vv
        vv = vx * vx + vy * vy + vz * vz
        if vv <= 1.0 + WHITENED_SLACK:
            return 0
        if not vv < prev:
            return -1  # no progress (round-off limit)
    return -1


@njit(**_INLINE)
def _euclidean_gjk(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, tol, qerr, Y, T):
    """GJK in the original coordinates on ``C = P ⊕ Ell(Q)`` against the origin (no whitening, so no round-off
    amplified by a nearly singular ``Q``): True only with a certificate."""
    vx, vy, vz = x0, x1, x2
    vv = vx * vx + vy * vy + vz * vz
    Y[0, 0], Y[0, 1], Y[0, 2] = vx, vy, vz
    n = 1
    for _it in range(MAX_ITER):
        if not vv > 0.0:
            return False
        px, py, pz, mn, ql = _support(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, vx, vy, vz, True)
        if mn - math.sqrt(max(ql, 0.0) + qerr * vv) > tol * math.sqrt(vv):
            return True
        if vv - (vx * px + vy * py + vz * pz) <= GAP_REL * vv:
            return False  # converged: the origin is within the tolerances of C
        Y[n, 0], Y[n, 1], Y[n, 2] = px, py, pz
        n, vx, vy, vz = _closest(Y, n + 1, T)
        prev = vv
        vv = vx * vx + vy * vy + vz * vz
        if not vv < prev:
            return False
    return False


@njit(**_INLINE)
def _pair(k, c, o, G, Q, h, R, A, V, W, Y, T):
    """Disjoint (True, certified) or not (False) for pair ``k``."""
    g = G.shape[2]
    x0, x1, x2 = c[k, 0] - o[k, 0], c[k, 1] - o[k, 1], c[k, 2] - o[k, 2]
    h0, h1, h2 = h[k, 0], h[k, 1], h[k, 2]
    Rk = R[k]
    r0 = r1 = r2 = 0.0
    gg = 0.0
    for i in range(g):
        a, b, e = G[k, 0, i], G[k, 1, i], G[k, 2, i]
        r0 += abs(a)
        r1 += abs(b)
        r2 += abs(e)
        gg += a * a + b * b + e * e
    qs = 0.0
    for i in range(3):
        for j in range(3):
            qs += abs(Q[k, i, j])
    qerr = Q_ROUNDOFF * qs
    scale = (
        1.0
        + abs(c[k, 0])
        + abs(c[k, 1])
        + abs(c[k, 2])
        + abs(o[k, 0])
        + abs(o[k, 1])
        + abs(o[k, 2])
        + r0
        + r1
        + r2
        + math.sqrt(max(Q[k, 0, 0] + Q[k, 1, 1] + Q[k, 2, 2], 0.0))
        + Rk
        + h0
        + h1
        + h2
    )
    tol = CERT_TOL * scale
    # cheap certificate: interval hulls apart (ψ on the axis directions)
    if abs(x0) - r0 - h0 - Rk - math.sqrt(max(Q[k, 0, 0], 0.0) + qerr) > tol:
        return True
    if abs(x1) - r1 - h1 - Rk - math.sqrt(max(Q[k, 1, 1], 0.0) + qerr) > tol:
        return True
    if abs(x2) - r2 - h2 - Rk - math.sqrt(max(Q[k, 2, 2], 0.0) + qerr) > tol:
        return True
    eps0 = 1e-14 * gg + 1e-24 * (1.0 + c[k, 0] * c[k, 0] + c[k, 1] * c[k, 1] + c[k, 2] * c[k, 2])
    _whiten(Q, k, eps0, A, V, W)
    res = _whitened_gjk(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, tol, qerr, W, Y, T)
    if res >= 0:
        return res == 1
    return _euclidean_gjk(k, G, Q, x0, x1, x2, h0, h1, h2, Rk, tol, qerr, Y, T)


def _ro(ndim: int):
    return types.Array(types.float64, ndim, "C", readonly=True)


#: ``exact3d_range(lo, hi, c, o, G, Q, h, R, out)``: one compiled specialization; the inputs are C-contiguous
#: float64 arrays, writable or not (read-only views of the caller's data need no copy), ``out`` a bool array.
EXACT3D_SIGNATURE = types.void(
    types.int64, types.int64, _ro(2), _ro(2), _ro(3), _ro(3), _ro(2), _ro(1), types.boolean[::1]
)


@njit(EXACT3D_SIGNATURE, **_OPTS)
def exact3d_range(lo, hi, c, o, G, Q, h, R, out):
    """``out[k]`` = pair ``k`` certified disjoint, for ``k`` in ``lo … hi−1``. ``c, o, h (n, 3)``, ``G (n, 3, g)``,
    ``Q (n, 3, 3)``, ``R (n,)``, ``out (n,)`` bool; all C-contiguous float64."""
    A = np.empty((3, 3))
    V = np.empty((3, 3))
    W = np.empty((3, 3))
    Y = np.empty((4, 3))
    T = np.empty((4, 3))
    for k in range(lo, hi):
        out[k] = _pair(k, c, o, G, Q, h, R, A, V, W, Y, T)
