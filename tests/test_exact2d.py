"""``safeguard_reference.exact2d`` run as Python (every kernel's ``.py_func``, traced by coverage) answers as the
compiled kernel and as the numpy implementation of the 2-D exact test (``checkers._exact_2d``, the oracle of
``tests/test_checkers.py``). Sets are placed at random, not at touching distance: the answers must agree exactly."""

from __future__ import annotations

import numpy as np
import pytest
from safeguard_reference import exact2d

from safeguard_core.contract.world import Box, Disk, Moving, Polygon
from tests.pure_python import pure_python
from tests.test_checkers import PZ, REFERENCE, _numpy_exact_2d


def _obstacle(kind, rng):
    if kind == "box":
        return Box(rng.normal(size=2) * 0.3, rng.uniform(0.2, 0.8, size=2))
    if kind == "polygon":
        ang = np.sort(rng.uniform(0, 2 * np.pi, size=5))
        return Polygon(rng.normal(size=2) * 0.3 + rng.uniform(0.4, 1.0) * np.stack([np.cos(ang), np.sin(ang)], -1))
    return Disk(rng.normal(size=2) * 0.3, float(rng.uniform(0.0, 0.6)))


def _sets(rng, cov, n=24, T=3, g=3):
    c = rng.uniform(-1.6, 1.6, size=(n, T, 2))
    G = rng.normal(size=(n, T, 2, g)) * 0.15
    A = rng.normal(size=(n, T, 2, 2)) * 0.08
    S = A @ np.swapaxes(A, -1, -2)
    if cov == "singular":
        u = rng.normal(size=(n, T, 2, 1))
        S = 0.005 * u @ np.swapaxes(u, -1, -2)
    elif cov == "zero":
        S = np.zeros_like(S)
    return PZ.wrap(c, G, S)


@pytest.mark.parametrize("kind", ["box", "polygon", "disk"])
@pytest.mark.parametrize("cov, footprint", [("full", 0.0), ("singular", 0.05), ("zero", 0.0)])
def test_exact2d_python_body_answers_as_compiled_and_numpy(monkeypatch, kind, cov, footprint):
    rng = np.random.default_rng(["box", "polygon", "disk"].index(kind) * 10 + ["full", "singular", "zero"].index(cov))
    obs = _obstacle(kind, rng)
    sets = _sets(rng, cov)
    compiled = REFERENCE.disjoint(sets, [obs], 3.0, footprint=footprint)
    want = _numpy_exact_2d(sets, [obs], 3.0, footprint)
    names = pure_python(monkeypatch, exact2d)
    assert {"exact2d_range", "covariance_stats_2d", "_core", "_full", "_phi"} <= set(names)
    python = REFERENCE.disjoint(sets, [obs], 3.0, footprint=footprint)
    assert 0.1 < python.mean() < 0.95  # both answers occur
    np.testing.assert_array_equal(python, compiled)
    np.testing.assert_array_equal(python, want)


def test_exact2d_python_body_with_a_moving_obstacle_table(monkeypatch):
    """Several obstacles of several shapes per time step (the kernel's obstacle table), with time indices."""
    rng = np.random.default_rng(5)
    mv = Moving(lambda k: Box([0.1 * k, 0.0], [0.3, 0.2]) if k % 2 == 0 else Disk([0.1 * k, 0.3], 0.25))
    obstacles = [mv, Polygon([[1, 1], [2, 1], [1.5, 2]]), Disk([-1.0, -1.0], 0.4)]
    sets = PZ.wrap(rng.uniform(-2, 2.5, size=(12, 4, 2)), rng.normal(size=(12, 4, 2, 3)) * 0.1, np.eye(2) * 0.003)
    ti = np.arange(4) + 3
    compiled = REFERENCE.disjoint(sets, obstacles, 3.0, time_indices=ti, footprint=0.1)
    pure_python(monkeypatch, exact2d)
    python = REFERENCE.disjoint(sets, obstacles, 3.0, time_indices=ti, footprint=0.1)
    assert 0.2 < python.mean() < 0.95
    np.testing.assert_array_equal(python, compiled)


def test_exact2d_geometry_only_python_body_is_the_numpy_core(monkeypatch):
    """Every cheap certificate bypassed (``certificates=False``): the whitened test alone, ``_exact_2d_core``."""
    from safeguard_reference.checkers import _ccw_box, _exact_2d_core

    rng = np.random.default_rng(3)
    n, g = 60, 6
    box = Box([0.2, -0.1], [0.7, 0.4])
    c = rng.normal(size=(n, 2)) * 1.5
    G = rng.normal(size=(n, 2, g)) * 0.1
    A = rng.normal(size=(n, 2, 2)) * 0.2
    Q = A @ np.swapaxes(A, -1, -2)
    want = _exact_2d_core(c, G, Q, np.broadcast_to(_ccw_box(box.center, box.half_sizes), (n, 4, 2)), np.zeros(n))
    compiled = REFERENCE.geometry_only(c, G, Q, box)
    pure_python(monkeypatch, exact2d)
    python = REFERENCE.geometry_only(c, G, Q, box)
    assert 0.2 < python.mean() < 0.8
    np.testing.assert_array_equal(python, compiled)
    np.testing.assert_array_equal(python, want)


def test_covariance_stats_2d_python_body_equals_compiled_and_numpy():
    rng = np.random.default_rng(9)
    A = rng.normal(size=(40, 2, 2))
    Q = A @ np.swapaxes(A, -1, -2) + rng.normal(size=(40, 2, 2)) * 1e-3  # slightly asymmetric, some indefinite
    want = (
        np.max(np.abs(Q)),
        np.max(np.abs(Q - np.swapaxes(Q, -1, -2))),
        np.min(np.linalg.eigvalsh(0.5 * (Q + np.swapaxes(Q, -1, -2)))),
    )
    python = exact2d.covariance_stats_2d.py_func(Q)
    np.testing.assert_allclose(python, exact2d.covariance_stats_2d(Q), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(python, want, rtol=1e-12, atol=1e-14)
