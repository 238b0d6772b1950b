"""The default implementations of the abstract interfaces (``safeguard_core.contract.kinds``), on a minimal set type
that implements only the abstract methods (delegating to the reference probabilistic zonotope), against
independent numpy oracles and the reference set's own overrides."""

from __future__ import annotations

import numpy as np
import pytest
from safeguard_reference.sets import ProbZonotope

from safeguard_core.contract.kinds import Estimator, ProbabilisticSet, SetType, Task


class Minimal(ProbabilisticSet):
    """Only the abstract methods (each delegating to a ``ProbZonotope``): every optional method is the default."""

    kind = "minimal"

    def __init__(self, z: ProbZonotope) -> None:
        self.z = z

    @classmethod
    def from_parts(cls, center, generators=None, covariance=None, **options):
        return cls(ProbZonotope.from_parts(center, generators, covariance, **options))

    @property
    def dim(self):
        return self.z.dim

    @property
    def center(self):
        return self.z.center

    def linear_map(self, M):
        return Minimal(self.z.linear_map(M))

    def minkowski_sum(self, other):
        return Minimal(self.z.minkowski_sum(other.z))

    def translate(self, v):
        return Minimal(self.z.translate(v))

    def reduce(self, order):
        return Minimal(self.z.reduce(order))

    def project(self, dims):
        return Minimal(self.z.project(dims))

    def support(self, direction, m):
        return self.z.support(direction, m)

    def contains(self, points, m):
        return self.z.contains(points, m)

    def confidence_parts(self, m):
        return self.z.confidence_parts(m)


def _random(rng, batch=(4,), d=3, g=5):
    A = rng.normal(size=batch + (d, d))
    return rng.normal(size=batch + (d,)), rng.normal(size=batch + (d, g)), A @ np.swapaxes(A, -1, -2) * 0.1


def test_default_n_generators_map_add_and_copy():
    rng = np.random.default_rng(0)
    c, G, S = _random(rng)
    s = Minimal.from_parts(c, G, S)
    assert s.n_generators == 5
    assert s.copy() is s  # immutable: the default returns the set itself
    M = rng.normal(size=(2, 3))
    G2 = rng.normal(size=(4, 2, 3))
    S2 = np.eye(2) * 0.05
    got = s.map_add(M, G2, S2)
    assert isinstance(got, Minimal)
    np.testing.assert_allclose(got.z.center, c @ M.T, rtol=1e-13)
    np.testing.assert_allclose(got.z.generators, np.concatenate([M @ G, G2], axis=-1), rtol=1e-13)
    np.testing.assert_allclose(got.z.covariance, M @ S @ M.T + S2, rtol=1e-13)
    only = s.map_add(M)  # nothing added: the linear map alone
    np.testing.assert_allclose(only.z.generators, M @ G, rtol=1e-13)
    np.testing.assert_allclose(only.z.covariance, M @ S @ M.T, rtol=1e-13)


def test_default_box_is_the_support_in_the_unit_directions():
    rng = np.random.default_rng(1)
    c, G, S = _random(rng)
    s = Minimal.from_parts(c, G, S)
    lo, hi = s.box(3.0)
    cc, GG, E = s.confidence_parts(3.0)
    rad = np.abs(GG).sum(-1) + np.sqrt(np.einsum("...ij,...ij->...i", E, E))  # |G_i|₁ + |Eᵀ e_i|
    np.testing.assert_allclose(hi, cc + rad, rtol=1e-12)
    np.testing.assert_allclose(lo, cc - rad, rtol=1e-12)


def test_default_stack_names_the_class_that_lacks_it():
    s = Minimal.from_parts(np.zeros(2))
    with pytest.raises(NotImplementedError, match="Minimal.stack"):
        Minimal.stack([s, s])


def test_default_confidence_enclosure_boxes_the_ellipsoid_on_its_axes():
    rng = np.random.default_rng(2)
    c, G, S = _random(rng)
    s = Minimal.from_parts(c, G, S)
    ce, Ge = s.confidence_enclosure(3.0)
    cc, GG, E = s.confidence_parts(3.0)
    np.testing.assert_array_equal(ce, cc)
    np.testing.assert_array_equal(Ge[..., :5], GG)
    # sound: the zonotope's support is at least the set's in every direction; tight on the ellipsoid's axes
    L = rng.normal(size=(200, 3))
    sup_z = np.abs(np.einsum("ld,bdg->blg", L, Ge)).sum(-1)
    sup_s = np.abs(np.einsum("ld,bdg->blg", L, GG)).sum(-1) + np.linalg.norm(np.einsum("ld,bde->ble", L, E), axis=-1)
    assert np.all(sup_z >= sup_s - 1e-12)
    w, V = np.linalg.eigh(E @ np.swapaxes(E, -1, -2))
    axes = Ge[..., 5:]
    np.testing.assert_allclose(np.linalg.norm(axes, axis=-2), np.sqrt(np.clip(w, 0, None)), rtol=1e-10)
    # a diagonal covariance: the axes are the coordinate axes, of length r·σ_i
    d = Minimal.from_parts(np.zeros(2), None, np.diag([4.0, 1.0]))
    _, Gd = d.confidence_enclosure(3.0)
    r = d.confidence_parts(3.0)[2][0, 0] / 2.0
    np.testing.assert_allclose(np.sort(np.abs(Gd).sum(0)), np.sort([2.0 * r, r]), rtol=1e-12)


def test_default_set_type_wrap_builds_the_set_class_from_parts():
    class MinimalType(SetType):
        set_class = Minimal

    rng = np.random.default_rng(3)
    c, G, S = _random(rng)
    s = MinimalType().wrap(c, G, S, m=2.0)
    want = ProbZonotope.from_parts(c, G, S, m=2.0)
    assert isinstance(s, Minimal)
    for name in ("center", "generators", "covariance"):
        np.testing.assert_array_equal(getattr(s.z, name), getattr(want, name))


def test_default_error_model_is_the_kalman_form_and_default_observation_bounds_are_unbounded():
    class Filter(Estimator):
        P0 = np.eye(2)

        def step(self, x_hat, P, u, z):
            return x_hat, P

        def gains(self, reference, P0):
            return np.zeros((0, 2, 1)), P0[None]

    class Problem(Task):
        observation_dim = 3

        def sample(self, rng, n):
            return []

        def observe(self, world, x_ref):
            return np.zeros(3)

        def evaluate_segment(self, worlds, x_start, xs):
            return np.zeros(0), np.zeros(0, dtype=int)

    assert Filter().error_model(None, np.zeros((0, 2, 1)), np.eye(2)[None]) is None
    lo, hi = Problem().observation_bounds()
    assert lo.shape == hi.shape == (3,) and np.all(lo == -np.inf) and np.all(hi == np.inf)
