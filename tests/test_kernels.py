"""``safeguard_core.analysis.kernels`` run as Python (``.py_func``, traced by coverage) equals the compiled kernels
and the
numpy oracles: a direct numpy form of ``girard`` and ``hull_radii``, and for ``advance`` reach's generic loop
(the ``ProbabilisticSet`` interface only, ``tests/test_reach_fastpaths.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from safeguard_core.analysis import kernels
from safeguard_core.analysis.reach import initial_start, reach
from safeguard_core.contract.references import make_references
from tests.pure_python import pure_python
from tests.test_reach_fastpaths import M, OwnReduceType, assert_same, hidden, parts


class Counted:
    """A callable counting its calls (proves the Python body, not the compiled kernel, ran)."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args):
        self.calls += 1
        return self.fn(*args)


def _girard_oracle(G: np.ndarray, keep: int) -> np.ndarray:
    """Girard in numpy: the ``keep`` columns with the largest ``|g|₁ − |g|∞`` (stable order), then the box of the
    rest, ``diag(Σ|g_i|)·(1 + 1e-12)``."""
    A = np.abs(G)
    idx = np.argsort(A.sum(-2) - A.max(-2), axis=-1, kind="stable")
    kept = np.take_along_axis(G, idx[:, None, -keep:] if keep else idx[:, None, :0], axis=-1)
    rest = np.take_along_axis(A, idx[:, None, : G.shape[-1] - keep], axis=-1).sum(-1)
    box = rest[..., :, None] * (1.0 + 1e-12) * np.eye(G.shape[-2])
    return np.concatenate([kept, box], axis=-1)


@pytest.mark.parametrize("seed, d, g, keep", [(0, 2, 5, 0), (1, 4, 9, 3), (2, 8, 20, 8), (3, 3, 4, 4)])
def test_girard_python_body_equals_compiled_and_numpy(monkeypatch, seed, d, g, keep):
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(3, d, g)) * rng.uniform(0.1, 2.0, size=(3, 1, g))
    G[0, :, 1] = G[0, :, 0]  # a tie in the metric: the stable order decides
    want = _girard_oracle(G, keep)
    compiled = np.full((3, d, keep + d), np.nan)
    kernels.girard(G, keep, compiled)
    names = pure_python(monkeypatch, kernels)
    assert {"girard", "_girard", "advance", "hull_radii"} <= set(names)
    python = np.full((3, d, keep + d), np.nan)
    kernels.girard(G, keep, python)
    np.testing.assert_array_equal(python, compiled)
    np.testing.assert_allclose(python, want, rtol=1e-15, atol=0)


def _hull_oracle(c, G, S, K, k, rd, c_nonzero, uses_du):
    """Interval-hull radii of ``e`` and ``ê = e + ε`` (rows ``rd``, zero elsewhere) and ``du = |K_k| r_ê``."""
    n = c.shape[-1] // 2
    cc = c if c_nonzero else np.zeros_like(c)
    s = np.diagonal(S, axis1=-2, axis2=-1)
    se = np.sqrt(np.maximum(s[:, :n], 0))
    sh = np.sqrt(np.maximum(s[:, :n] + 2 * S[:, np.arange(n), n + np.arange(n)] + s[:, n:], 0))
    r0 = se + np.abs(cc[:, :n]) + np.abs(G[:, :n]).sum(-1)
    r1 = sh + np.abs(cc[:, :n] + cc[:, n:]) + np.abs(G[:, :n] + G[:, n:]).sum(-1)
    mask = np.zeros(n, dtype=bool)
    mask[rd] = True
    dx = np.stack([np.where(mask, r0, 0.0), np.where(mask, r1, 0.0)], axis=1)
    du = np.einsum("bij,bj->bi", np.abs(K[:, k]), dx[:, 1]) if uses_du else np.zeros(K.shape[:1] + K.shape[2:3])
    return dx, du


@pytest.mark.parametrize(
    "seed, rows, c_nonzero, uses_du", [(0, "all", True, True), (1, "some", False, False), (2, "some", True, False)]
)
def test_hull_radii_python_body_equals_compiled_and_numpy(monkeypatch, seed, rows, c_nonzero, uses_du):
    rng = np.random.default_rng(seed)
    B, n, n_u, g, N = 5, 4, 2, 7, 3
    c = rng.normal(size=(B, 2 * n))
    G = np.zeros((B, 2 * n, g + 3))  # capacity beyond the g generators in use: never read
    G[:, :, :g] = rng.normal(size=(B, 2 * n, g))
    G[:, :, g:] = np.nan
    F = rng.normal(size=(B, 2 * n, 2 * n))
    S = F @ np.swapaxes(F, -1, -2)
    K = rng.normal(size=(B, N, n_u, n))
    rd = np.arange(n, dtype=np.intp) if rows == "all" else np.array([1, 3], dtype=np.intp)
    dims = kernels.size_tag(n, n_u, 3)
    want = _hull_oracle(c, G[:, :, :g], S, K, 2, rd, c_nonzero, uses_du)

    def run():
        dx, du = np.full((B, 2, n), np.nan), np.full((B, n_u), np.nan)
        kernels.hull_radii(dims, 2, rd, c, c_nonzero, G, g, S, K, uses_du, dx, du)
        return dx, du

    compiled = run()
    pure_python(monkeypatch, kernels)
    python = run()
    for a, b, w in zip(python, compiled, want):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=0)
        np.testing.assert_allclose(a, w, rtol=1e-13, atol=0)


def test_size_tag_lengths_are_the_dimensions():
    assert [len(t) for t in kernels.size_tag(4, 2, 3)] == [4, 2, 3]


@pytest.fixture(scope="module")
def rover():
    from safeguard_core import Session, load_scenario
    from safeguard_core.scenarios.scenario import ANALYSIS_KINDS

    return load_scenario().build(Session(), ANALYSIS_KINDS)


def _python_kernels(monkeypatch) -> Counted:
    """reach's kernels as Python, the dynamics' compiled remainder bound too (its ``py_func``); the spy on
    ``advance``."""
    pure_python(monkeypatch, kernels)
    monkeypatch.setattr(kernels, "first_class", lambda fn: fn.py_func)
    spy = Counted(kernels.advance)
    monkeypatch.setattr(kernels, "advance", spy)
    return spy


def _same(a, b, rtol=1e-12):
    for x, y in ((a.position, b.position), (a.end.joint, b.end.joint)):
        for name in ("center", "generators", "covariance"):
            u, v = np.asarray(getattr(x, name)), np.asarray(getattr(y, name))
            assert u.shape == v.shape, name
            np.testing.assert_allclose(u, v, rtol=rtol, atol=rtol * max(1.0, float(np.max(np.abs(v)))))


@pytest.mark.parametrize(
    "case", ["remainder kernel", "numpy remainder", "reduce in kernel", "own reduce", "centre", "linearization off"]
)
def test_advance_python_body_equals_compiled_and_the_generic_loop(rover, monkeypatch, case):
    """reach's compiled loop run as Python (every kernel's ``py_func``) gives the compiled loop's sets and the
    generic loop's: with the dynamics' remainder kernel inside the loop, with the numpy remainder between one-step
    calls (``hull_radii``), with Girard reductions inside the kernel, with the set type's own reduce between
    calls, from a start with a non-zero centre, and without linearization errors."""
    dyn = rover.dynamics
    rng = np.random.default_rng(21)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(3, dyn.n_params))
    ref = make_references(dyn, np.broadcast_to(np.array([-5.0, 0.5, 0.2, 0.1]), (3, 4)), params)
    kw = dict(P0=rover.estimator.P0)
    set_type = rover.set_type
    if case in ("reduce in kernel", "own reduce", "numpy remainder"):
        kw["order"] = 2.5
    if case == "own reduce":
        set_type = OwnReduceType(order=rover.set_type.order, method=rover.set_type.method)
    if case == "numpy remainder":
        monkeypatch.setattr(type(dyn), "remainder_kernel", None)
    if case == "linearization off":
        kw["linearization"] = "off"
    if case == "centre":
        d = 2 * dyn.n_x
        start = initial_start(rover.set_type, rover.estimator.P0, M, dyn.n_x)
        joint = rover.set_type.wrap(
            rng.normal(scale=0.01, size=d), rng.normal(scale=0.01, size=(d, 5)), start.joint.covariance, m=M
        )
        from safeguard_core.analysis.reach import ReachStart

        kw["start"] = ReachStart(joint, start.P)
    compiled = reach(ref, *parts(rover, set_type), M, **kw)
    generic_kw = dict(kw)
    if "start" in kw:
        from tests.test_reach_fastpaths import _hide

        generic_kw["start"] = _hide(kw["start"])
    generic = reach(ref, *parts(rover, hidden(rover.set_type)), M, **generic_kw)
    spy = _python_kernels(monkeypatch)
    python = reach(ref, *parts(rover, set_type), M, **kw)
    assert spy.calls > 0
    _same(python, compiled)
    assert_same(python.position, generic.position, case)
    assert_same(python.end.joint, generic.end.joint, case + " end")
