"""``safeguard_reference.small_linalg`` (the Cholesky routines the compiled EKF and LQR kernels inline) in
Python against numpy: the factor of the leading block, the untouched rest, the failures, and the solve."""

from __future__ import annotations

import numpy as np
import pytest

from safeguard_reference.small_linalg import cholesky_lower, cholesky_solve


@pytest.mark.parametrize("m, size", [(1, 3), (3, 3), (4, 6)])
def test_cholesky_lower_of_the_leading_block_equals_numpy(m, size):
    rng = np.random.default_rng(m * 10 + size)
    F = rng.normal(size=(size, size))
    S = F @ F.T + 0.5 * np.eye(size)
    work = S.copy()
    assert cholesky_lower(work, m) is True
    L = np.linalg.cholesky(S[:m, :m])
    np.testing.assert_allclose(np.tril(work[:m, :m]), L, rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(np.triu(work[:m, :m], 1), np.triu(S[:m, :m], 1))  # strict upper left as it was
    np.testing.assert_array_equal(work[m:], S[m:])
    np.testing.assert_array_equal(work[:, m:], S[:, m:])


@pytest.mark.parametrize("bad", ["indefinite", "semidefinite", "nan", "inf"])
def test_cholesky_lower_reports_a_matrix_that_is_not_positive_definite(bad):
    S = np.array([[4.0, 2.0, 0.0], [2.0, 1.0 if bad == "semidefinite" else -3.0, 0.0], [0.0, 0.0, 1.0]])
    if bad == "nan":
        S = np.eye(3)
        S[1, 1] = np.nan
    elif bad == "inf":
        S = np.eye(3)
        S[2, 2] = np.inf
    assert cholesky_lower(S.copy(), 3) is False


@pytest.mark.parametrize("same", [False, True])
def test_cholesky_solve_equals_numpy_solve(same):
    rng = np.random.default_rng(3)
    F = rng.normal(size=(5, 5))
    S = F @ F.T + np.eye(5)
    b = rng.normal(size=4)
    work = S.copy()
    assert cholesky_lower(work, 4)
    x = b.copy() if same else np.full(4, np.nan)
    cholesky_solve(work, 4, b if not same else x, x)
    np.testing.assert_allclose(x, np.linalg.solve(S[:4, :4], b), rtol=1e-12)
