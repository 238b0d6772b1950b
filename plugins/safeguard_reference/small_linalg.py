"""Small dense linear algebra for the compiled EKF and LQR gain kernels (one copy of each routine).

Plain Python on array views; the kernels make them callable from compiled code with
``numba.extending.register_jitable`` (:func:`jitted`), so they compile inline into each kernel. Note: numba's
disk cache keys a kernel on its own file, so after editing this file clear ``__pycache__/*.nbi`` (or touch
``ekf.py`` and ``lqr.py``).
"""

from __future__ import annotations

import functools

import numpy as np


def cholesky_lower(S, m):
    """Cholesky ``S = L Lᵀ`` of the leading ``m × m`` block in place (``L`` in the lower triangle; the strict upper
    triangle is left as it was). Returns False if ``S`` is not positive definite (or not finite)."""
    for j in range(m):
        s = S[j, j]
        for l in range(j):
            s -= S[j, l] * S[j, l]
        if not s > 0.0 or not s < np.inf:
            return False
        dj = np.sqrt(s)
        S[j, j] = dj
        for i in range(j + 1, m):
            s = S[i, j]
            for l in range(j):
                s -= S[i, l] * S[j, l]
            S[i, j] = s / dj
    return True


def cholesky_solve(S, m, b, x):
    """``x = (L Lᵀ)⁻¹ b`` for the factor of :func:`cholesky_lower` (``b``, ``x`` vectors of length ``m``; they may
    be the same array): a forward then a backward substitution."""
    for i in range(m):
        s = b[i]
        for l in range(i):
            s -= S[i, l] * x[l]
        x[i] = s / S[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for l in range(i + 1, m):
            s -= S[l, i] * x[l]
        x[i] = s / S[i, i]


@functools.lru_cache(maxsize=1)
def jitted() -> None:
    """Register both routines with numba (once), so that compiled kernels may call them."""
    from numba.extending import register_jitable

    register_jitable(inline="always")(cholesky_lower)
    register_jitable(inline="always")(cholesky_solve)
