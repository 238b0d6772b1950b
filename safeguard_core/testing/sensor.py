"""Contract checks for a ``Sensor`` plugin, reusable by plugin authors (a range-bearing sensor, say).

``check_sensor(sensor, states)`` takes the states to test at (the sensor does not know the robot: pass states of
your own dynamics, e.g. along its segments) and checks, raising ``AssertionError`` with the case that failed:

- shapes and batching of ``h``, ``jacobian``, ``bias_bound``, ``remainder_bound`` and ``overbounded_R``: a batch
  ``(n,)``, one state, a 2-D batch ``(2, n/2)`` (each equal to the rows of the flat batch) and broadcasting of one
  state against many boxes and of many states against one box;
- ``R`` an ``(n_z, n_z)`` symmetric positive semi-definite matrix; ``overbounded_R`` symmetric PSD at every state;
- ``bias_bound`` finite and non-negative; ``difference(z, z)`` zero;
- the Jacobian against central differences of ``h`` taken with ``difference`` (so angle components wrap);
- soundness of ``remainder_bound``: at no sampled point of a random box (uniform points plus corners) is
  ``|difference(h(x+δ), h(x)) − C δ|`` larger than the bound (the wrapped innovation error the analysis adds;
  the oracle is that sampling, independent of the bound). Half the boxes are random in every coordinate, half
  extend along one random coordinate only (the directions along which a bound on second derivatives is tight).
  The bound may be ``inf`` (sound, if useless) but not NaN or negative.

Deterministic: every draw comes from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..contract.kinds import Sensor

__all__ = ["check_sensor"]

M = 3.0  # the confidence level overbounded_R is checked at


def _psd(name: str, S: np.ndarray) -> None:
    """Every matrix of ``S (..., k, k)`` finite, symmetric and positive semi-definite (to rounding)."""
    assert np.all(np.isfinite(S)), f"{name}: not finite"
    scale = max(1.0, float(np.max(np.abs(S)))) if S.size else 1.0
    asym = float(np.max(np.abs(S - np.swapaxes(S, -1, -2)))) if S.size else 0.0
    assert asym <= 1e-9 * scale, f"{name}: not symmetric (asymmetry {asym:.3g})"
    low = float(np.min(np.linalg.eigvalsh(S))) if S.size else 0.0
    assert low >= -1e-10 * scale, f"{name}: not positive semi-definite (eigenvalue {low:.3g})"


def _batching(name: str, fn, X: np.ndarray, flat: np.ndarray, tail: tuple[int, ...]) -> None:
    """``fn`` on one state and on a 2-D batch agrees with the flat batch's rows ``flat (n, *tail)``."""
    n = X.shape[0]
    one = np.asarray(fn(X[0]))
    assert one.shape == tail, f"{name}: one state gave shape {one.shape}, expected {tail}"
    np.testing.assert_allclose(one, flat[0], rtol=1e-12, atol=1e-15, err_msg=f"{name}: one state differs from row 0")
    half = n // 2
    if half:
        two = np.asarray(fn(X[: 2 * half].reshape(2, half, X.shape[-1])))
        assert two.shape == (2, half) + tail, f"{name}: a (2, {half}) batch gave shape {two.shape}"
        np.testing.assert_allclose(
            two.reshape((2 * half,) + tail),
            flat[: 2 * half],
            rtol=1e-12,
            atol=1e-15,
            err_msg=f"{name}: a 2-D batch differs from the flat batch",
        )


def check_sensor(
    sensor: Sensor,
    states: np.ndarray,
    examples: int = 30,
    seed: int = 0,
    points: int = 200,
    *,
    box_scale: tuple[float, float] = (1e-3, 1.0),
) -> None:
    """Run every check at ``states (n, n_x)``; ``examples`` random boxes, ``points`` uniform points each (see the
    module docstring). Box half-widths are ``s · U(0, 1)`` per coordinate with ``log10 s`` uniform in
    ``log10 box_scale``. The default stays below π, where a linear ``h`` of an angle (the ``pose`` sensor's
    zero bound) is exact; a sensor whose bound claims to handle the wrap-around (``beacons``) is checked with
    boxes up to 8 as well (its tests do: a wrong wrap condition passes the default scales)."""
    X = np.asarray(states, dtype=float)
    assert X.ndim == 2 and X.shape[0] >= 1, f"states: expected shape (n, n_x), got {X.shape}"
    assert np.all(np.isfinite(X)), "states: expected finite states"
    rng = np.random.default_rng(seed)
    count, n = X.shape
    nz = int(sensor.n_z)
    R = np.asarray(sensor.R, dtype=float)
    assert R.shape == (nz, nz), f"R: expected shape ({nz}, {nz}), got {R.shape}"
    _psd("R", R)

    hx = np.asarray(sensor.h(X))
    assert hx.shape == (count, nz), f"h: expected shape {(count, nz)}, got {hx.shape}"
    assert np.all(np.isfinite(hx)), "h: not finite at some states"
    C = np.asarray(sensor.jacobian(X))
    assert C.shape == (count, nz, n), f"jacobian: expected shape {(count, nz, n)}, got {C.shape}"
    assert np.all(np.isfinite(C)), "jacobian: not finite at some states"
    b = np.asarray(sensor.bias_bound(X))
    assert b.shape == (count, nz), f"bias_bound: expected shape {(count, nz)}, got {b.shape}"
    assert np.all(np.isfinite(b)) and np.all(b >= 0), f"bias_bound: expected finite non-negative bounds, got {b[0]} ..."
    Rh = np.asarray(sensor.overbounded_R(X, M))
    assert Rh.shape == (count, nz, nz), f"overbounded_R: expected shape {(count, nz, nz)}, got {Rh.shape}"
    _psd("overbounded_R", Rh)
    for name, fn, flat, tail in (
        ("h", sensor.h, hx, (nz,)),
        ("jacobian", sensor.jacobian, C, (nz, n)),
        ("bias_bound", sensor.bias_bound, b, (nz,)),
        ("overbounded_R", lambda x: sensor.overbounded_R(x, M), Rh, (nz, nz)),
    ):
        _batching(name, fn, X, flat, tail)
    zero = np.asarray(sensor.difference(hx, hx))
    assert zero.shape == hx.shape and np.all(zero == 0), "difference(z, z): expected zeros"

    step = 1e-6
    for i in range(n):
        e = np.zeros(n)
        e[i] = step
        fd = np.asarray(sensor.difference(sensor.h(X + e), sensor.h(X - e))) / (2 * step)
        np.testing.assert_allclose(C[..., i], fd, rtol=1e-5, atol=1e-7, err_msg=f"jacobian: column {i} of C")

    lo, hi = np.log10(box_scale[0]), np.log10(box_scale[1])
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))[: 4 * points]
    cases = rng.integers(0, count, size=examples)
    DX = np.empty((examples, n))
    bounds = np.empty((examples, nz))
    for case, j in enumerate(cases):
        x = X[j]
        dx = 10.0 ** rng.uniform(lo, hi) * rng.uniform(0.0, 1.0, n)
        if case % 2:  # a box along one coordinate only
            keep = rng.integers(0, n)
            dx[np.arange(n) != keep] = 0.0
        DX[case] = dx
        bound = np.asarray(sensor.remainder_bound(x, dx))
        assert bound.shape == (nz,), f"remainder_bound: expected shape ({nz},), got {bound.shape}"
        assert not np.any(np.isnan(bound)) and np.all(bound >= 0), f"remainder_bound: got {bound.tolist()}"
        bounds[case] = bound
        d = np.concatenate([rng.uniform(-1.0, 1.0, (points, n)), corners]) * dx
        err = np.abs(np.asarray(sensor.difference(sensor.h(x + d), hx[j])) - d @ C[j].T)
        worst = err.max(axis=0)
        tol = 1e-12 * (1.0 + np.abs(hx[j]) + np.abs(C[j]) @ dx)
        assert np.all(worst <= bound + tol), (
            f"remainder_bound is not sound at x={x.tolist()}, dx={dx.tolist()}: sampled error {worst.tolist()} "
            f"exceeds bound {bound.tolist()}"
        )
    batched = np.asarray(sensor.remainder_bound(X[cases], DX))
    assert batched.shape == (examples, nz), f"remainder_bound: a batch gave shape {batched.shape}"
    np.testing.assert_allclose(
        batched, bounds, rtol=1e-12, atol=1e-15, err_msg="remainder_bound: the batch differs from one case at a time"
    )
    for name, got in (
        ("one state, many boxes", sensor.remainder_bound(X[cases[0]], DX)),
        ("many states, one box", sensor.remainder_bound(X[cases], DX[0])),
    ):
        got = np.asarray(got)
        assert got.shape == (examples, nz), f"remainder_bound ({name}): shape {got.shape}, expected {(examples, nz)}"
    np.testing.assert_allclose(
        np.asarray(sensor.remainder_bound(X[cases[0]], DX))[0],
        bounds[0],
        rtol=1e-12,
        atol=1e-15,
        err_msg="remainder_bound: broadcasting one state differs",
    )
