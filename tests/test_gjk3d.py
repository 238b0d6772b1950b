"""``safeguard_reference.gjk3d`` run as Python (every kernel's ``.py_func``, traced by coverage) answers as the
compiled kernel, and against a box as the independent bounded-least-squares oracle of ``tests/test_checkers.py``
(away from touching); its whitening equals ``sets.whitening``."""

from __future__ import annotations

import numpy as np
import pytest
from safeguard_reference import gjk3d
from safeguard_reference.sets import whitening

from safeguard_core.contract.world import Box, Disk
from tests.pure_python import pure_python
from tests.test_checkers import PZ, REFERENCE, _whitened_box_distance


def _sets(rng, n, g, scale=1.0):
    c = rng.uniform(-1.5, 1.5, size=(n, 3)) * scale
    G = rng.normal(size=(n, 3, g)) * 0.1
    A = rng.normal(size=(n, 3, 3)) * 0.1
    S = A @ np.swapaxes(A, -1, -2) + 1e-4 * np.eye(3)
    return c, G, S


@pytest.mark.parametrize("g", [0, 4])
def test_gjk3d_python_body_against_a_box_answers_as_compiled_and_least_squares(monkeypatch, g):
    rng = np.random.default_rng(40 + g)
    n = 30
    c, G, S = _sets(rng, n, g)
    o, h = np.array([0.1, -0.2, 0.05]), np.array([0.5, 0.3, 0.4])
    sets = PZ.wrap(c[:, None], G[:, None], S[:, None])
    compiled = REFERENCE.disjoint(sets, [Box(o, h)], 3.0)[:, 0]
    names = pure_python(monkeypatch, gjk3d)
    assert {"exact3d_range", "whiten3"} <= set(names)
    python = REFERENCE.disjoint(sets, [Box(o, h)], 3.0)[:, 0]
    dist = np.array([_whitened_box_distance(c[i], G[i], S[i], o, h) for i in range(n)])
    far = np.abs(dist - 1.0) > 1e-3
    assert 0.2 < python.mean() < 0.9 and far.sum() >= n - 2
    np.testing.assert_array_equal(python, compiled)
    np.testing.assert_array_equal(python[far], dist[far] > 1.0)


def test_gjk3d_python_body_against_a_ball_with_footprint_answers_as_compiled(monkeypatch):
    rng = np.random.default_rng(50)
    c, G, S = _sets(rng, 30, 3)
    sets = PZ.wrap(c[:, None], G[:, None], S[:, None])
    ball = Disk([0.2, 0.1, -0.1], 0.6)
    compiled = REFERENCE.disjoint(sets, [ball], 3.0, footprint=0.05)
    pure_python(monkeypatch, gjk3d)
    python = REFERENCE.disjoint(sets, [ball], 3.0, footprint=0.05)
    assert 0.2 < python.mean() < 0.9
    np.testing.assert_array_equal(python, compiled)
    # a point set (no generators, no covariance) is disjoint exactly when its centre is farther than 0.65
    point = PZ.wrap(c[:, None])
    far = np.abs(np.linalg.norm(c - ball.center, axis=-1) - 0.65) > 1e-9
    got = REFERENCE.disjoint(point, [ball], 3.0, footprint=0.05)[:, 0]
    np.testing.assert_array_equal(got[far], (np.linalg.norm(c - ball.center, axis=-1) > 0.65)[far])


def test_whiten3_python_body_equals_compiled_and_the_sets_whitening():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(20, 3, 3))
    G = rng.normal(size=(20, 3, 5)) * 0.1
    c = rng.normal(size=(20, 3))
    Q = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(3)
    python = gjk3d.whiten3.py_func(Q, G, c)
    np.testing.assert_allclose(python, gjk3d.whiten3(Q, G, c), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(python, whitening(Q, G, c), rtol=1e-9, atol=1e-12)
