"""Compiled (numba) 2-D ``exact`` collision test: the numpy reference ``checkers._exact_2d`` in one pass.

One set (one time step of one candidate) at a time, a contiguous range of sets per call (``exact2d_range(lo, hi,
...)``; it releases the GIL, so :func:`safeguard_core.analysis.threads.for_each_range` runs shares in threads). Set
``k``
is step ``t = k mod T``; it is tested against every obstacle ``j`` in the shape ``slot[j, t]`` of the obstacle
table (vertices ``V[s, :nv[s]]`` counter-clockwise, ``nv = 1``: a disk centre of radius ``rho[s]``), and answered
"disjoint" only when it misses all of them (the first obstacle it may touch ends its loop). Per (set, obstacle),
with ``R = rho + f`` (``f`` the footprint), exactly the steps of the numpy version:

* interval hulls apart: disjoint; centre inside the obstacle (polygon; within ``R`` of a disk centre): collision;
* the set's support point towards the obstacle's nearest point (grown by ``f`` towards it for a polygon) strictly
  inside the obstacle (within ``R`` of a disk centre): collision;
* whitened exact test (``W = Q_ε^{-1/2}``, the formula of ``sets.whitening``; ``P = WO ⊕ Z(0, WG)`` built by
  merging the edge directions, stable-sorted by ``sets._angle_key``; the distance of ``Wc`` to ``P`` as
  ``sets.point_polygon_sqdist``): collision if ``dist² <= 1 + WHITENED_SLACK``;
* no whitened collision (any ``R``: for ``R = 0`` too, the whitened distance's round-off can exceed the slack when
  the whitened coordinates are large): disjoint only if the certified separating-direction search finds
  ``φ(l) > 1e-10·scale`` (``φ(l) = min_{o∈O} lᵀo − (lᵀc + |Gᵀl|₁ + √(lᵀQl) + R)``, exact support functions):
  start at the whitened test's separating direction, scan ``SCAN_DIRECTIONS``, refine the best by
  ``GOLDEN_STEPS`` golden-section steps. A NaN anywhere in the search answers "not disjoint".

The module docstring of :mod:`.checkers` states what this decides and why it is sound. The numpy functions stay
there as the oracle the tests compare this kernel with.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from .sets import WHITENED_SLACK

SCAN_DIRECTIONS = 64
GOLDEN_STEPS = 30
SEARCH_TOL = 1e-10

_OPTS = dict(cache=True, nogil=True)
_INLINE = dict(_OPTS, inline="always")
_GR = (math.sqrt(5) - 1) / 2


@njit(**_OPTS)
def _whiten2(Q, G, c, k, out):
    """``W = Q_ε^{-1/2}`` of ``Q[k]`` into ``out (4,)`` as ``(W00, W01, W11)`` + unused: ``sets.whitening``, d = 2."""
    gg = 0.0
    for i in range(G.shape[2]):
        gg += G[k, 0, i] * G[k, 0, i] + G[k, 1, i] * G[k, 1, i]
    eps0 = 1e-14 * gg + 1e-24 * (1.0 + (c[k, 0] * c[k, 0] + c[k, 1] * c[k, 1]))
    a, b, e = Q[k, 0, 0], 0.5 * (Q[k, 0, 1] + Q[k, 1, 0]), Q[k, 1, 1]
    mid = 0.5 * (a + e)
    rad = math.sqrt(0.25 * (a - e) ** 2 + b * b)
    l1 = mid + rad
    l2 = mid - rad
    th = 0.5 * math.atan2(2.0 * b, a - e)
    floor = 1e-13 * abs(l1) + eps0
    s1 = 1.0 / math.sqrt(max(l1, 0.0) + floor)
    s2 = 1.0 / math.sqrt(max(l2, 0.0) + floor)
    cs, sn = math.cos(th), math.sin(th)
    out[0] = s1 * cs * cs + s2 * sn * sn
    out[1] = (s1 - s2) * cs * sn
    out[2] = s1 * sn * sn + s2 * cs * cs


@njit(**_INLINE)
def _angle_key(x, y):
    n = math.hypot(x, y)  # sqrt(x² + y²) underflows for edges under ~1e-154 and mis-sorts the polygon
    cosv = x / n if n > 0 else 1.0
    if y > 0 or (y == 0 and x < 0):
        return -cosv
    return cosv - 2.0


@njit(**_OPTS)
def _stable_argsort(keys, M, idx, tmp):
    """Indices ``idx[:M]`` sorting ``keys[:M]``, ties in index order (bottom-up merge sort; scratch ``tmp``)."""
    for i in range(M):
        idx[i] = i
    width = 1
    while width < M:
        for lo in range(0, M, 2 * width):
            mid = min(lo + width, M)
            hi = min(lo + 2 * width, M)
            i, j, o = lo, mid, lo
            while i < mid and j < hi:
                if keys[idx[j]] < keys[idx[i]]:
                    tmp[o] = idx[j]
                    j += 1
                else:
                    tmp[o] = idx[i]
                    i += 1
                o += 1
            while i < mid:
                tmp[o] = idx[i]
                i += 1
                o += 1
            while j < hi:
                tmp[o] = idx[j]
                j += 1
                o += 1
        for i in range(M):
            idx[i] = tmp[i]
        width *= 2


@njit(**_INLINE)
def _sqdist(x0, x1, P, E, M, check_inside):
    """``sets.point_polygon_sqdist`` for one point and the polygon ``P[:M]`` (vertex ``j`` starts edge ``E[j]``):
    ``(d², closest_x, closest_y)``; ``d² = 0`` inside (``check_inside``; a flat polygon has no inside)."""
    inside = True
    area2 = 0.0
    perim = 0.0
    best = np.inf
    bx = P[0, 0]
    by = P[0, 1]
    for j in range(M):
        rx = x0 - P[j, 0]
        ry = x1 - P[j, 1]
        ex = E[j, 0]
        ey = E[j, 1]
        if not (ex * ry - ey * rx >= 0):
            inside = False
        ee = ex * ex + ey * ey
        area2 += P[j, 0] * ey - P[j, 1] * ex
        perim += math.sqrt(ee)
        t = (rx * ex + ry * ey) / (ee if ee > 0 else 1.0)
        t = min(max(t, 0.0), 1.0)
        dx = rx - t * ex
        dy = ry - t * ey
        d2 = dx * dx + dy * dy
        if d2 != d2:
            return np.nan, bx, by  # (never with finite input) read as a collision by the caller
        if d2 < best:
            best = d2
            bx = P[j, 0] + t * ex
            by = P[j, 1] + t * ey
    if check_inside and inside and area2 > 1e-12 * (perim * perim):
        return 0.0, bx, by
    return best, bx, by


@njit(**_INLINE)
def _phi(th, k, c, G, Q, R, V, s, nvs):
    lx = math.cos(th)
    ly = math.sin(th)
    mn = np.inf
    for j in range(nvs):
        v = lx * V[s, j, 0] + ly * V[s, j, 1]
        if v < mn or v != v:
            mn = v
    h = lx * c[k, 0] + ly * c[k, 1]
    for i in range(G.shape[2]):
        h += abs(lx * G[k, 0, i] + ly * G[k, 1, i])
    q = lx * (Q[k, 0, 0] * lx + Q[k, 0, 1] * ly) + ly * (Q[k, 1, 0] * lx + Q[k, 1, 1] * ly)
    return mn - (h + math.sqrt(max(q, 0.0) if q == q else q) + R * math.sqrt(lx * lx + ly * ly))


@njit(**_INLINE)
def _nanmax(a, b):
    """``np.maximum``: NaN if either is NaN."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@njit(**_OPTS)
def _core(k, c, G, Q, V, s, nvs, R, w, E, P, keys, idx, tmp):
    """The whitened exact test and, for ``R > 0``, the certified search (``checkers._exact_2d_core``): disjoint?"""
    g = G.shape[2]
    _whiten2(Q, G, c, k, w)
    w00, w01, w11 = w[0], w[1], w[2]
    x0 = w00 * c[k, 0] + w01 * c[k, 1]
    x1 = w01 * c[k, 0] + w11 * c[k, 1]
    # P = W O ⊕ Z(0, W G): edges, then vertices from the top-left one (sets.minkowski_polygon_2d)
    v0x = 0.0
    v0y = 0.0
    M = 0
    if nvs >= 2:
        i0 = 0
        ytop = -np.inf
        for j in range(nvs):
            yj = w01 * V[s, j, 0] + w11 * V[s, j, 1]
            if yj > ytop:
                ytop = yj
        xbest = np.inf
        for j in range(nvs):
            yj = w01 * V[s, j, 0] + w11 * V[s, j, 1]
            if yj == ytop:
                xj = w00 * V[s, j, 0] + w01 * V[s, j, 1]
                if xj < xbest:
                    xbest = xj
                    i0 = j
        for j in range(nvs):
            a = (i0 + j) % nvs
            b = (i0 + j + 1) % nvs
            ax = w00 * V[s, a, 0] + w01 * V[s, a, 1]
            ay = w01 * V[s, a, 0] + w11 * V[s, a, 1]
            bx = w00 * V[s, b, 0] + w01 * V[s, b, 1]
            by = w01 * V[s, b, 0] + w11 * V[s, b, 1]
            E[M, 0] = bx - ax
            E[M, 1] = by - ay
            M += 1
        v0x = w00 * V[s, i0, 0] + w01 * V[s, i0, 1]
        v0y = w01 * V[s, i0, 0] + w11 * V[s, i0, 1]
    else:
        v0x = w00 * V[s, 0, 0] + w01 * V[s, 0, 1]
        v0y = w01 * V[s, 0, 0] + w11 * V[s, 0, 1]
    gsx = 0.0
    gsy = 0.0
    for i in range(g):
        gx = w00 * G[k, 0, i] + w01 * G[k, 1, i]
        gy = w01 * G[k, 0, i] + w11 * G[k, 1, i]
        if gy < 0 or (gy == 0 and gx > 0):
            gx = -gx
            gy = -gy
        gsx += gx
        gsy += gy
        E[M + i, 0] = -2.0 * gx
        E[M + i, 1] = -2.0 * gy
        E[M + g + i, 0] = 2.0 * gx
        E[M + g + i, 1] = 2.0 * gy
    v0x += gsx
    v0y += gsy
    M += 2 * g
    if M == 0:
        P[0, 0] = v0x
        P[0, 1] = v0y
        E[0, 0] = 0.0
        E[0, 1] = 0.0
        M = 1
    else:
        for j in range(M):
            keys[j] = _angle_key(E[j, 0], E[j, 1])
        _stable_argsort(keys, M, idx, tmp)
        for j in range(M):  # sorted edges into P, then back into E (P: scratch)
            P[j, 0] = E[idx[j], 0]
            P[j, 1] = E[idx[j], 1]
        ax = 0.0
        ay = 0.0
        for j in range(M):
            ex = P[j, 0]
            ey = P[j, 1]
            E[j, 0] = ex
            E[j, 1] = ey
            ax += ex
            ay += ey
            P[j, 0] = (ax - ex) + v0x
            P[j, 1] = (ay - ey) + v0y
    d2, cx, cy = _sqdist(x0, x1, P, E, M, True)
    if not d2 > 1.0 + WHITENED_SLACK:  # (a NaN too)
        return False
    # "disjoint" needs a certificate in the original coordinates, R = 0 too: the whitened distance's round-off
    # grows with the whitened coordinates (to 1e7 and beyond for a nearly singular Q) and can exceed the slack.
    # separating direction of the R = 0 test, back from whitened coordinates: l = W u
    ux = x0 - cx
    uy = x1 - cy
    th0 = math.atan2(w01 * ux + w11 * uy, w00 * ux + w01 * uy)
    scale = 1.0 + (abs(c[k, 0]) + abs(c[k, 1]))
    gs = 0.0
    for i in range(g):
        gs += abs(G[k, 0, i]) + abs(G[k, 1, i])
    tr = Q[k, 0, 0] + Q[k, 1, 1]
    vmax = 0.0
    for j in range(nvs):
        vmax = max(vmax, abs(V[s, j, 0]), abs(V[s, j, 1]))
    scale = scale + gs + (math.sqrt(tr) if tr >= 0 else np.nan) + R + vmax
    tol = SEARCH_TOL * scale
    if _phi(th0, k, c, G, Q, R, V, s, nvs) > tol:  # the search's first direction (the usual case): certified
        return True
    step = 2 * np.pi / SCAN_DIRECTIONS
    best = -np.inf
    tb = th0
    for i in range(SCAN_DIRECTIONS):
        th = th0 + step * i
        v = _phi(th, k, c, G, Q, R, V, s, nvs)
        if v != v:
            return False
        if v > best:
            best = v
            tb = th
    lo = tb - step
    hi = tb + step
    a = hi - _GR * (hi - lo)
    b = lo + _GR * (hi - lo)
    fa = _phi(a, k, c, G, Q, R, V, s, nvs)
    fb = _phi(b, k, c, G, Q, R, V, s, nvs)
    for _ in range(GOLDEN_STEPS):
        best = _nanmax(best, _nanmax(fa, fb))
        if fa > fb:  # keep [lo, b]
            hi = b
            na = hi - _GR * (hi - lo)
            nb = a
            fnew = _phi(na, k, c, G, Q, R, V, s, nvs)
            fb = fa
            fa = fnew
        else:
            lo = a
            na = b
            nb = lo + _GR * (hi - lo)
            fnew = _phi(nb, k, c, G, Q, R, V, s, nvs)
            fa = fb
            fb = fnew
        a = na
        b = nb
    best = _nanmax(best, _nanmax(fa, fb))
    return best > tol


@njit(**_INLINE)
def _apart(k, c, Q, V, s, nvs, R, hgx, hgy):
    """Interval hulls of set ``k`` (``hgx, hgy``: its generators' part) and obstacle shape ``s`` apart?"""
    hx = (hgx + math.sqrt(max(Q[k, 0, 0], 0.0))) + R
    hy = (hgy + math.sqrt(max(Q[k, 1, 1], 0.0))) + R
    lo0 = hi0 = V[s, 0, 0]
    lo1 = hi1 = V[s, 0, 1]
    for j in range(1, nvs):
        lo0 = min(lo0, V[s, j, 0])
        hi0 = max(hi0, V[s, j, 0])
        lo1 = min(lo1, V[s, j, 1])
        hi1 = max(hi1, V[s, j, 1])
    return c[k, 0] - hx > hi0 or c[k, 0] + hx < lo0 or c[k, 1] - hy > hi1 or c[k, 1] + hy < lo1


@njit(**_OPTS)
def _obstacle(k, c, G, Q, V, s, nvs, rho, footprint, hgx, hgy, w, E, P, keys, idx, tmp):
    """Set ``k`` against obstacle shape ``s``: disjoint? (``checkers._exact_2d`` for one pair)."""
    g = G.shape[2]
    R = rho + footprint
    c0 = c[k, 0]
    c1 = c[k, 1]
    if _apart(k, c, Q, V, s, nvs, R, hgx, hgy):
        return True
    # centre inside: collision
    if nvs >= 3:
        inside = True
        for j in range(nvs):
            jn = (j + 1) % nvs
            ex = V[s, jn, 0] - V[s, j, 0]
            ey = V[s, jn, 1] - V[s, j, 1]
            if not (ex * (c1 - V[s, j, 1]) - ey * (c0 - V[s, j, 0]) >= 0):
                inside = False
                break
        if inside:
            return False
        for j in range(nvs):  # the obstacle's edges (scratch for the nearest point)
            jn = (j + 1) % nvs
            E[j, 0] = V[s, jn, 0] - V[s, j, 0]
            E[j, 1] = V[s, jn, 1] - V[s, j, 1]
        _, nx, ny = _sqdist(c0, c1, V[s], E, nvs, False)
    else:
        dx = c0 - V[s, 0, 0]
        dy = c1 - V[s, 0, 1]
        if dx * dx + dy * dy <= R * R:
            return False
        nx = V[s, 0, 0]
        ny = V[s, 0, 1]
    # the set's support point towards the nearest point of the obstacle, inside it: collision
    lx = nx - c0
    ly = ny - c1
    nl = math.sqrt(lx * lx + ly * ly)
    if nl > 0:
        lx /= nl
        ly /= nl
    qx = Q[k, 0, 0] * lx + Q[k, 0, 1] * ly
    qy = Q[k, 1, 0] * lx + Q[k, 1, 1] * ly
    ql = qx * lx + qy * ly
    q = math.sqrt(max(ql, 0.0)) if ql == ql else ql
    xs0 = 0.0
    xs1 = 0.0
    for i in range(g):
        a = G[k, 0, i]
        b = G[k, 1, i]
        d = lx * a + ly * b
        if d > 0:
            xs0 += a
            xs1 += b
        elif d < 0:
            xs0 -= a
            xs1 -= b
    den = q if q > 0 else 1.0
    xs0 = c0 + xs0 + qx / den
    xs1 = c1 + xs1 + qy / den
    if nvs >= 3:
        xs0 = xs0 + footprint * lx
        xs1 = xs1 + footprint * ly
        hit = True
        for j in range(nvs):
            if not (E[j, 0] * (xs1 - V[s, j, 1]) - E[j, 1] * (xs0 - V[s, j, 0]) > 0):
                hit = False
                break
    else:
        dx = xs0 - nx
        dy = xs1 - ny
        hit = dx * dx + dy * dy < R * R
    if hit:
        return False
    return _core(k, c, G, Q, V, s, nvs, R, w, E, P, keys, idx, tmp)


def _ro(ndim: int, dtype=types.float64):
    return types.Array(dtype, ndim, "C", readonly=True)


@njit(**_INLINE)
def _hull_gens(k, G):
    hgx = 0.0
    hgy = 0.0
    for i in range(G.shape[2]):
        hgx += abs(G[k, 0, i])
        hgy += abs(G[k, 1, i])
    return hgx, hgy


@njit(**_OPTS)
def _full(k, t, c, G, Q, slot, V, nv, rho, footprint, certificates, w, E, P, keys, idx, tmp):
    """Set ``k`` against every obstacle, every step of the test (the cold path of :func:`exact2d_range`)."""
    hgx, hgy = _hull_gens(k, G)
    for j in range(slot.shape[0]):
        s = slot[j, t]
        if certificates:
            if not _obstacle(k, c, G, Q, V, s, nv[s], rho[s], footprint, hgx, hgy, w, E, P, keys, idx, tmp):
                return False
        elif not _core(k, c, G, Q, V, s, nv[s], rho[s] + footprint, w, E, P, keys, idx, tmp):
            return False
    return True


def _ro(ndim: int, dtype=types.float64):
    return types.Array(dtype, ndim, "C", readonly=True)


#: ``exact2d_range(lo, hi, T, c, G, Q, slot, V, nv, rho, footprint, certificates, out, status)``: one compiled
#: specialization; C-contiguous inputs, writable or not, ``out`` a bool array.
EXACT2D_SIGNATURE = types.void(
    types.int64,
    types.int64,
    types.int64,
    _ro(2),
    _ro(3),
    _ro(3),
    _ro(2, types.int64),
    _ro(3),
    _ro(1, types.int64),
    _ro(1),
    types.float64,
    types.boolean,
    types.boolean[::1],
    types.int64[::1],
)


@njit(EXACT2D_SIGNATURE, **_OPTS)
def exact2d_range(lo, hi, T, c, G, Q, slot, V, nv, rho, footprint, certificates, out, status):
    """``out[k]`` = set ``k`` (step ``k mod T``) misses every obstacle ``slot[:, k mod T]``, for ``k`` in
    ``lo … hi−1``. ``c (n, 2)``, ``G (n, 2, g)``, ``Q (n, 2, 2)``; the obstacle table ``V (S, kmax, 2)``,
    ``nv (S,)``, ``rho (S,)``. ``certificates=False``: the whitened exact test alone (``geometry_only``).
    ``status[0]`` is set to 1 when a set's hull sum ``Σ|G_ij|`` is not finite (NaN or infinity in its generators,
    or an overflow): the caller then tests the generators (the answers are meaningless for such a set).
    Two passes: the interval-hull test of every set against every obstacle (a tight loop: most sets end there),
    then the rest of the test (``_full``) for the sets some obstacle's hull overlaps."""
    M = V.shape[1] + 2 * G.shape[2] + 1
    w = np.empty(4)
    E = np.empty((M, 2))
    P = np.empty((M, 2))
    keys = np.empty(M)
    idx = np.empty(M, dtype=np.int64)
    tmp = np.empty(M, dtype=np.int64)
    J = slot.shape[0]
    pending = np.empty(max(hi - lo, 0), dtype=np.int64)
    npend = 0
    for k in range(lo, hi):
        if certificates:
            t = k % T
            hgx, hgy = _hull_gens(k, G)
            if not math.isfinite(hgx + hgy):
                status[0] = 1
            apart = True
            for j in range(J):
                s = slot[j, t]
                if not _apart(k, c, Q, V, s, nv[s], rho[s] + footprint, hgx, hgy):
                    apart = False
                    break
            if apart:
                out[k] = True
                continue
        pending[npend] = k
        npend += 1
    for i in range(npend):
        k = pending[i]
        out[k] = _full(k, k % T, c, G, Q, slot, V, nv, rho, footprint, certificates, w, E, P, keys, idx, tmp)


@njit(types.UniTuple(types.float64, 3)(_ro(3)), **_OPTS)
def covariance_stats_2d(Q):
    """``(max|Q_ij|, max|Q − Qᵀ|, min λ_min(½(Q + Qᵀ)))`` over ``Q (n, 2, 2)`` (finite, ``n >= 1``) in one pass: the
    figures of the checkers' symmetry and PSD tests (``sets.min_eigenvalue``'s closed form)."""
    mx = 0.0
    asym = 0.0
    low = np.inf
    for k in range(Q.shape[0]):
        q00, q01, q10, q11 = Q[k, 0, 0], Q[k, 0, 1], Q[k, 1, 0], Q[k, 1, 1]
        mx = max(mx, abs(q00), abs(q01), abs(q10), abs(q11))
        asym = max(asym, abs(q01 - q10))
        a, b, e = 0.5 * (q00 + q00), 0.5 * (q01 + q10), 0.5 * (q11 + q11)
        low = min(low, 0.5 * (a + e) - math.sqrt(0.25 * (a - e) ** 2 + b * b))
    return mx, asym, low
