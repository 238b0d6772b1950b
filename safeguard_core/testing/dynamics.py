"""Contract checks for a ``Dynamics`` plugin, reusable by plugin authors (a quadrotor, say).

``check_dynamics(dyn)`` samples states along the plugin's own segments (random parameters within its limits)
and checks, raising ``AssertionError`` with the case that failed:

- shapes of ``step``, ``jacobians``, ``remainder_bound``, ``segment`` and ``fail_safe``;
- the Jacobians against central differences of ``step``;
- soundness of ``remainder_bound``: no sampled point of a random box (corners included) has a larger
  linearization error than the bound;
- the optional claims reach relies on for speed: the bound does not change when ``dx`` changes outside
  ``remainder_dims``, nor when ``du`` changes if ``remainder_uses_du`` is False;
- every segment and fail-safe tail follows ``step`` to ``references.CONSISTENCY_TOL`` (the safeguard refuses a
  reference that does not: the analysis linearizes ``step``), and every tail ends at rest (the fail-safe from its
  last state holds still);
- the optional compiled ``remainder_kernel``: compiled for ``safeguard_core.analysis.kernels.REMAINDER_SIGNATURE`` and
  equal to ``remainder_bound`` (to 1e-12 relative) on every sampled case, both boxes, in blocks of 1 and of
  many candidates;
- the intra-step declaration, when the dynamics makes one (``intra_step`` and ``chord_deviation``, or
  ``max_speed``; what time-interval sets and sub-stepped rollouts rest on): ``intra_step`` starts at the state's
  position and ends at ``step``'s; followed on a fine grid of fractions (``fine`` points of ``[0, 1]``) from every
  sampled point of a random box of states (and of inputs, with ``chord_uses_du``; corners included), it never
  leaves the chord by more than ``chord_deviation`` of the box; the bound ignores ``dx`` outside
  ``chord_deviation_dims``; with ``max_speed`` the motion's speed on the grid stays below it.

Deterministic: every draw comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from ..contract.kinds import Dynamics, declares_intra_step

__all__ = ["check_dynamics", "check_intra_step"]


def _states(dyn: Dynamics, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` (state, input) pairs from the plugin's own segments and fail-safe tails."""
    x0 = np.zeros((count, dyn.n_x))
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(count, dyn.n_params))
    xs, us = dyn.segment(x0, params)
    assert xs.shape == (count, dyn.segment_steps + 1, dyn.n_x), f"segment: states have shape {xs.shape}"
    assert us.shape == (count, dyn.segment_steps, dyn.n_u), f"segment: inputs have shape {us.shape}"
    fx, fu = dyn.fail_safe(xs[:, -1])
    assert fx.shape == (count, dyn.fail_safe_steps + 1, dyn.n_x), f"fail_safe: states have shape {fx.shape}"
    assert fu.shape == (count, dyn.fail_safe_steps, dyn.n_u), f"fail_safe: inputs have shape {fu.shape}"
    k = rng.integers(0, dyn.segment_steps, size=count)
    return xs[np.arange(count), k], us[np.arange(count), k]


def check_dynamics(
    dynamics: Dynamics, examples: int = 30, seed: int = 0, points: int = 200, *, fail_safe_at_rest: bool = True
) -> None:
    """Run every check on ``examples`` sampled (state, input, box) cases; see the module docstring.
    ``fail_safe_at_rest=False`` skips the at-rest check, for models without a real fail-safe (test systems
    that only exercise the analysis; the safeguard refuses them)."""
    dyn = dynamics
    rng = np.random.default_rng(seed)
    n, nu = dyn.n_x, dyn.n_u
    X, U = _states(dyn, rng, examples)
    f = dyn.step(X, U)
    assert f.shape == (examples, n), f"step: expected shape {(examples, n)}, got {f.shape}"
    A, B = dyn.jacobians(X, U)
    assert A.shape == (examples, n, n) and B.shape == (examples, n, nu), f"jacobians: shapes {A.shape}, {B.shape}"
    h = 1e-6
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        fd = dyn.difference(dyn.step(X + e, U), dyn.step(X - e, U)) / (2 * h)
        np.testing.assert_allclose(A[..., i], fd, rtol=1e-5, atol=1e-7, err_msg=f"jacobians: column {i} of A")
    for j in range(nu):
        e = np.zeros(nu)
        e[j] = h
        fd = dyn.difference(dyn.step(X, U + e), dyn.step(X, U - e)) / (2 * h)
        np.testing.assert_allclose(B[..., j], fd, rtol=1e-5, atol=1e-7, err_msg=f"jacobians: column {j} of B")
    dims = getattr(dyn, "remainder_dims", None)
    uses_du = getattr(dyn, "remainder_uses_du", True)
    others = [i for i in range(n) if dims is not None and i not in dims]
    for case in range(examples):
        x, u, a, b = X[case], U[case], A[case], B[case]
        scale = 10.0 ** rng.uniform(-3, 0)
        dx = scale * rng.uniform(0.0, 1.0, n)
        du = scale * rng.uniform(0.0, 1.0, nu)
        bound = dyn.remainder_bound(x, u, dx, du)
        assert bound.shape == (n,), f"remainder_bound: expected shape ({n},), got {bound.shape}"
        assert np.all(np.isfinite(bound)) and np.all(bound >= 0), f"remainder_bound: got {bound}"
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=n + nu)))
        unit = np.concatenate([rng.uniform(-1.0, 1.0, (points, n + nu)), corners[: 4 * points]])
        ddx, ddu = unit[:, :n] * dx, unit[:, n:] * du
        lin = dyn.step(x, u) + ddx @ a.T + ddu @ b.T
        err = np.abs(dyn.difference(dyn.step(x + ddx, u + ddu), lin))
        worst = err.max(axis=0)
        tol = 1e-12 * (1.0 + np.abs(dyn.step(x, u)))
        assert np.all(worst <= bound + tol), (
            f"remainder_bound is not sound at x={x.tolist()}, u={u.tolist()}, dx={dx.tolist()}, du={du.tolist()}: "
            f"sampled error {worst.tolist()} exceeds bound {bound.tolist()}"
        )
        if others:
            dx2 = dx.copy()
            dx2[others] = rng.uniform(0.0, 10.0, len(others))
            np.testing.assert_array_equal(
                dyn.remainder_bound(x, u, dx2, du),
                bound,
                err_msg=f"remainder_dims={dims}: the bound changed when dx changed in dims {others}",
            )
        if not uses_du:
            np.testing.assert_array_equal(
                dyn.remainder_bound(x, u, dx, rng.uniform(0.0, 10.0, nu)),
                bound,
                err_msg="remainder_uses_du=False: the bound changed when du changed",
            )
    if fail_safe_at_rest:
        _check_fail_safe(dyn, rng, examples)
    kernel = getattr(dyn, "remainder_kernel", None)
    if kernel is not None:
        _check_remainder_kernel(dyn, kernel, X, U, rng)
    if declares_intra_step(dyn):
        check_intra_step(dyn, examples=examples, seed=seed, points=points)


def check_intra_step(dynamics: Dynamics, examples: int = 30, seed: int = 0, points: int = 200, fine: int = 257) -> None:
    """The intra-step declaration's checks (the module docstring), on ``examples`` sampled (state, input, box) cases
    with ``points`` states per box, each followed at ``fine`` fractions of the step."""
    dyn = dynamics
    if not declares_intra_step(dyn):
        raise AssertionError(
            f"{type(dyn).__name__} declares no intra-step motion (intra_step and chord_deviation, or max_speed)"
        )
    rng = np.random.default_rng(seed + 1)
    n, pos = dyn.n_x, list(dyn.position_dims)
    X, U = _states(dyn, rng, examples)
    s = np.linspace(0.0, 1.0, fine)
    P = np.asarray(dyn.intra_step(X, U, s), dtype=float)
    assert P.shape == (examples, fine, len(pos)), (
        f"intra_step: expected shape {(examples, fine, len(pos))}, got {P.shape}"
    )
    scale = 1.0 + np.abs(X[:, pos])
    np.testing.assert_allclose(
        P[:, 0], X[:, pos], atol=1e-12, rtol=1e-12, err_msg="intra_step: at s = 0 it is not the state's position"
    )
    np.testing.assert_allclose(
        P[:, -1],
        dyn.step(X, U)[:, pos],
        atol=1e-12 * float(scale.max()),
        rtol=1e-12,
        err_msg="intra_step: at s = 1 it is not step(x, u)'s position",
    )
    cd = getattr(dyn, "chord_deviation_dims", None)
    uses_du = bool(getattr(dyn, "chord_uses_du", False))
    others = [i for i in range(n) if cd is not None and i not in cd]
    vmax = getattr(dyn, "max_speed", None)
    nu = dyn.n_u
    for case in range(examples):
        x, u = X[case], U[case]
        scale = 10.0 ** rng.uniform(-3, 0)
        dx = scale * rng.uniform(0.0, 1.0, n)
        du = scale * rng.uniform(0.0, 1.0, nu) if uses_du else np.zeros(nu)
        bound = np.asarray(dyn.chord_deviation(x, u, dx, du), dtype=np.float64)
        assert bound.shape == () and bool(np.isfinite(bound)) and float(bound) >= 0, f"chord_deviation: got {bound!r}"
        dims = list(range(n)) if cd is None else [int(i) for i in cd]
        free = dims + [n + j for j in range(nu)] if uses_du else dims  # the box coordinates the bound covers
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=len(free)))) if len(free) <= 12 else None
        unit = rng.uniform(-1.0, 1.0, (points, n + nu))
        if corners is not None:
            extra = np.zeros((min(len(corners), 4 * points), n + nu))
            extra[:, free] = corners[: 4 * points]
            unit = np.concatenate([unit, extra])
        xs, us = x + unit[:, :n] * dx, u + unit[:, n:] * du
        Ps = np.asarray(dyn.intra_step(xs, us, s), dtype=float)
        chord = Ps[:, :1] + s[:, None] * (Ps[:, -1:] - Ps[:, :1])
        worst = float(np.max(np.linalg.norm(Ps - chord, axis=-1)))
        tol = 1e-12 * float(1.0 + np.max(np.abs(Ps)))
        assert worst <= float(bound) + tol, (
            f"chord_deviation is not sound at x={x.tolist()}, u={u.tolist()}, dx={dx.tolist()}: the intra-step "
            f"motion leaves the chord by {worst:.6g}, the bound is {float(bound):.6g}"
        )
        if others:
            dx2 = dx.copy()
            dx2[others] = rng.uniform(0.0, 10.0, len(others))
            np.testing.assert_array_equal(
                dyn.chord_deviation(x, u, dx2, du),
                bound,
                err_msg=f"chord_deviation_dims={cd}: the bound changed when dx changed in dims {others}",
            )
        if vmax is not None:
            speed = np.linalg.norm(np.diff(Ps, axis=1), axis=-1) / (np.diff(s) * float(dyn.dt))
            assert float(speed.max()) <= float(vmax) * (1.0 + 1e-9), (
                f"max_speed = {vmax}: the intra-step motion from x={x.tolist()} moves at {float(speed.max()):.6g}"
            )


def _check_fail_safe(dyn: Dynamics, rng: np.random.Generator, count: int) -> None:
    """Random segments and the tails from their ends follow ``step`` (as the safeguard demands), and end at rest."""
    from ..contract.errors import SafeguardError
    from ..contract.references import CONSISTENCY_TOL, check_at_rest, consistency_gap, make_references

    x0 = _states(dyn, rng, 1)[0][0]
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(count, dyn.n_params))
    ref = make_references(dyn, np.broadcast_to(x0, (count, dyn.n_x)), params)
    seg = ref.segment_end
    gap = consistency_gap(dyn, ref.x, ref.u)  # (count, N), relative
    bad = np.argwhere(~(gap <= CONSISTENCY_TOL))
    if bad.size:
        i, k = (int(v) for v in bad[0])
        raise AssertionError(
            f"segment/fail_safe: the reference does not follow step(x, u): x[k+1] differs from f(x[k], u[k]) by "
            f"{float(gap[i, k]):.3g} (relative) at step {k} ({'segment' if k < seg else 'tail'}) for segment "
            f"parameters {params[i].tolist()}; the safeguard refuses such references"
        )
    np.testing.assert_allclose(
        dyn.difference(dyn.step(ref.x[:, seg:-1], ref.u[:, seg:]), ref.x[:, seg + 1 :]),
        0.0,
        atol=1e-9,
        err_msg="fail_safe: its states do not follow step(x, u)",
    )
    for i in range(count):
        try:
            check_at_rest(dyn, ref.x[i, -1], "fail_safe: tail end")
        except SafeguardError as exc:
            raise AssertionError(f"{exc} (segment parameters {params[i].tolist()})") from None


def _check_remainder_kernel(
    dyn: Dynamics, kernel: tuple[Any, np.ndarray], X: np.ndarray, U: np.ndarray, rng: np.random.Generator
) -> None:
    """The compiled bound equals ``remainder_bound`` on the sampled states, two random boxes each."""
    from ..analysis.kernels import BLOCK
    from ..contract.errors import InputError

    fn, params = kernel
    try:
        from ..analysis.kernels import first_class

        first_class(fn)
    except InputError as exc:
        raise AssertionError(str(exc)) from None
    count, n, nu = X.shape[0], dyn.n_x, dyn.n_u
    scale = 10.0 ** rng.uniform(-3, 0, (count, 2, 1))
    dx = scale * rng.uniform(0.0, 1.0, (count, 2, n))
    du = 10.0 ** rng.uniform(-3, 0, (count, 1)) * rng.uniform(0.0, 1.0, (count, nu))
    want = np.stack([dyn.remainder_bound(X, U, dx[:, r], du) for r in range(2)], axis=1)
    params = np.require(np.atleast_1d(np.asarray(params, dtype=float)), float, ["C", "W"])
    got = np.full((count, 2, n), np.nan)
    for lo in range(0, count, BLOCK):  # blocks as reach passes them, and single candidates
        hi = min(count, lo + BLOCK)
        fn(
            np.ascontiguousarray(X[lo:hi]),
            np.ascontiguousarray(U[lo:hi]),
            np.ascontiguousarray(dx[lo:hi]),
            np.ascontiguousarray(du[lo:hi]),
            params,
            got[lo:hi],
        )
    one = np.full((1, 2, n), np.nan)
    fn(
        np.ascontiguousarray(X[-1:]),
        np.ascontiguousarray(U[-1:]),
        np.ascontiguousarray(dx[-1:]),
        np.ascontiguousarray(du[-1:]),
        params,
        one,
    )
    np.testing.assert_allclose(
        got, want, rtol=1e-12, atol=1e-15, err_msg="remainder_kernel: differs from remainder_bound (block calls)"
    )
    np.testing.assert_allclose(
        one[0],
        want[-1],
        rtol=1e-12,
        atol=1e-15,
        err_msg="remainder_kernel: differs from remainder_bound (one candidate)",
    )
