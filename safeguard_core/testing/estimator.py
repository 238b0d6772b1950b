"""Contract check for an ``Estimator`` plugin: does the runtime filter do what the analysis assumes?

Eqn (13) never runs the filter: it uses the gains ``L_k`` and covariances ``P_k`` that ``gains`` returns along a
reference, and the error dynamics of the Kalman form (or the plugin's ``ErrorModel``). Nothing in reach can
notice a runtime ``step`` that applies another gain, so the Monte Carlo soundness tests would only catch it
statistically, if at all. ``check_estimator`` compares the two directly, at every step of a batch of
references, by finite differences of ``step`` at the reference (``x̂ = x̃_k``, ``P = P_k``, ``u = ũ_k``,
``z₀ = h(x̃_{k+1})``), raising ``AssertionError`` naming the step and the numbers:

- ``P0``: a finite symmetric PSD ``(n_x, n_x)`` attribute; ``gains`` returns ``P[0]`` equal to its *argument*
  (a different covariance than the attribute; a filter that reads ``self.P0`` there is *stale*);
- the gain: ``∂x̂⁺/∂z`` (central differences, one standard deviation of ``R``: the Kalman form is affine in ``z``)
  equals ``L_k``, and the response to a larger measurement change is affine with that gain;
- the covariance recursion: ``step``'s ``P`` equals ``P_{k+1}`` and does not depend on ``z``, and every ``P`` that
  ``gains`` and ``step`` return is symmetric positive semi-definite (it is the next segment's ``P0``);
- the error dynamics: ``∂x̂⁺/∂x̂`` and ``∂x̂⁺/∂u`` equal the ``ErrorModel``'s ``F`` and ``B`` (Kalman form:
  ``(I − LC) A`` and ``(I − LC) B``), and a filter that declares its own ``F`` or ``B`` is affine beyond them;
- the prediction at the reference: ``x̂⁺(z₀) − x̃_{k+1}`` equals the model's ``offset`` (0) within the
  filter-side remainder bound at ``ê = 0`` (0 for a filter evaluated at its estimate; the sigma-point spread's
  bound for a UKF), so a mean shift the analysis does not know of is caught;
- batching: one call on every case at once equals calls on single cases; ``gains`` and ``error_model`` on one
  reference (batch ``()``) and with an extra leading batch axis equal the batch's entries.

Tolerances are relative to the scale of each quantity; ``spread_rtol`` is the allowance for filters with a
spread (their sigma-point-averaged Jacobians differ from the reference Jacobians by O(spread²/ρ²), ρ the scale
on which ``f`` or ``h`` bends; near a singularity of ``h`` — a state millimetres from a range-bearing beacon —
pass a larger one: the reach analysis bounds that difference through the spread-widened remainder, this check
only guards against a wrong ``F``). Deterministic:
references come from ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..contract.checks import check_covariance
from ..contract.errors import InputError
from ..contract.kinds import Dynamics, ErrorModel, Estimator, Reference, Sensor
from ..contract.references import make_references

__all__ = ["check_estimator"]


def _references(dyn: Dynamics, x0: Any, rng: np.random.Generator, count: int) -> Reference:
    x0 = np.zeros(dyn.n_x) if x0 is None else np.asarray(x0, dtype=float)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(count, dyn.n_params))
    return make_references(dyn, np.broadcast_to(x0, (count, dyn.n_x)), params)


def _close(what: str, got: np.ndarray, want: np.ndarray, rtol: float, where: str, atol: float = 0.0) -> None:
    """``|got − want| <= rtol · max|want| + atol`` per matrix (the scale of the quantity), with the worst case named."""
    scale = (
        np.max(np.abs(want), axis=tuple(range(want.ndim - 2, want.ndim)), keepdims=True)
        if want.ndim >= 2
        else np.max(np.abs(want))
    )
    err = np.abs(got - want)
    bad = err > rtol * (scale + 1e-300) + atol
    if bad.any():
        idx = np.unravel_index(np.argmax(np.where(bad, err, -1.0)), err.shape)
        raise AssertionError(
            f"{what}: {where} at index {tuple(int(i) for i in idx)}: got {got[idx]:.6g}, expected "
            f"{want[idx]:.6g} (|error| {err[idx]:.3g} > {rtol:g} of the scale "
            f"{np.broadcast_to(scale, err.shape)[idx]:.3g})"
        )


def _covariances(what: str, P: np.ndarray) -> None:
    """Every matrix of ``P (..., n, n)`` symmetric PSD: the covariance ``reach`` carries to the next segment is passed
    to ``gains`` there (and checked by the safeguard), so an asymmetric one faults every later segment."""
    try:
        check_covariance(what, P)
    except InputError as exc:
        raise AssertionError(f"{exc} (not a valid covariance: the next segment's P0)") from None


def check_estimator(
    estimator: Estimator,
    dynamics: Dynamics,
    sensor: Sensor,
    reference: Reference | None = None,
    *,
    x0: Any = None,
    candidates: int = 2,
    seed: int = 0,
    rtol: float = 1e-6,
    spread_rtol: float = 0.05,
) -> None:
    """Run every check along ``reference`` (default: ``candidates`` segments plus tails from ``x0`` with random
    parameters); see the module docstring. Raises ``AssertionError`` on the first violation."""
    est, dyn, sen = estimator, dynamics, sensor
    n, n_u, n_z = int(dyn.n_x), int(dyn.n_u), int(sen.n_z)
    rng = np.random.default_rng(seed)
    name = type(est).__name__

    # -- P0 ----------------------------------------------------------------------------------------
    P0: Any = getattr(est, "P0", None)  # the plugin's attribute, checked here
    assert isinstance(P0, np.ndarray) and P0.shape == (n, n), (
        f"{name}.P0: expected an array of shape ({n}, {n}), got {type(P0).__name__} {np.shape(P0)}"
    )
    try:
        check_covariance(f"{name}.P0", np.asarray(P0, dtype=float))
    except InputError as exc:
        raise AssertionError(str(exc)) from None
    ref = _references(dyn, x0, rng, candidates) if reference is None else reference
    batch, N = ref.batch_shape, ref.n_steps
    assert N >= 1, "check_estimator: the reference needs at least one step"
    # A covariance other than the attribute: later segments pass the one carried from the previous segment.
    M = rng.normal(size=(n, n)) * np.sqrt(np.diag(P0).max() + 1e-8) * 0.3
    P_arg = 1.7 * P0 + M @ M.T
    P_arg = 0.5 * (P_arg + P_arg.T)
    L, P = est.gains(ref, P_arg)
    L, P = np.asarray(L, dtype=float), np.asarray(P, dtype=float)
    assert L.shape[-3:] == (N, n, n_z) and P.shape[-3:] == (N + 1, n, n), (
        f"{name}.gains: expected L (..., {N}, {n}, {n_z}) and P (..., {N + 1}, {n}, {n}), got {L.shape} and {P.shape}"
    )
    L = np.broadcast_to(L, batch + L.shape[-3:])
    P = np.broadcast_to(P, batch + P.shape[-3:])
    _covariances(f"{name}.gains: P", P)
    gap = float(np.max(np.abs(P[..., 0, :, :] - P_arg)))
    assert gap <= 1e-12 * float(np.max(np.abs(P_arg))), (
        f"{name}.gains: P[0] differs from the P0 argument by {gap:.3g} (is P0 stale — read from the attribute instead "
        f"of the argument?)"
    )

    # -- the cases: every step of every candidate, with perturbations of z, x̂ and u -----------------
    xk, uk, xn = ref.x[..., :-1, :], ref.u, ref.x[..., 1:, :]  # (..., N, ·)
    Pk = P[..., :-1, :, :]
    z0 = sen.h(xn)
    hz = np.sqrt(np.diag(np.asarray(sen.R, dtype=float))) + 1e-6 * (1.0 + np.abs(z0))  # (..., N, n_z): affine steps
    hx = 1e-6 * (1.0 + np.abs(xk))
    hu = 1e-6 * (1.0 + np.abs(uk))
    eye_z, eye_x, eye_u = np.eye(n_z), np.eye(n), np.eye(n_u)
    # variant layout along a new axis: 0 = z0; then ±z_j; ±x_i; ±u_l; 3 affine draws of z
    deltas_z = np.concatenate([eye_z, -eye_z])  # (2 n_z, n_z)
    draws = rng.uniform(-2.0, 2.0, size=(3, n_z))
    V = 1 + 2 * n_z + 2 * n + 2 * n_u + 3
    X = np.broadcast_to(xk[..., None, :], batch + (N, V, n)).copy()
    U = np.broadcast_to(uk[..., None, :], batch + (N, V, n_u)).copy()
    Z = np.broadcast_to(z0[..., None, :], batch + (N, V, n_z)).copy()
    s = 1
    Z[..., s : s + 2 * n_z, :] += deltas_z * hz[..., None, :]
    s += 2 * n_z
    X[..., s : s + 2 * n, :] += np.concatenate([eye_x, -eye_x]) * hx[..., None, :]
    s += 2 * n
    U[..., s : s + 2 * n_u, :] += np.concatenate([eye_u, -eye_u]) * hu[..., None, :]
    s += 2 * n_u
    Z[..., s : s + 3, :] += draws * hz[..., None, :]
    PV = np.broadcast_to(Pk[..., None, :, :], batch + (N, V, n, n))
    xo, Po = est.step(X, PV, U, Z)
    xo, Po = np.asarray(xo, dtype=float), np.asarray(Po, dtype=float)
    assert xo.shape == batch + (N, V, n) and Po.shape == batch + (N, V, n, n), (
        f"{name}.step: on a batch of shape {batch + (N, V)} expected x̂ (..., {n}) and P (..., {n}, {n}), "
        f"got {xo.shape} and {Po.shape}"
    )
    assert np.isfinite(xo).all() and np.isfinite(Po).all(), f"{name}.step: non-finite output at the reference"
    _covariances(f"{name}.step: P", Po)

    def diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return dyn.difference(a, b)

    x_base = xo[..., 0, :]
    # gain ∂x̂⁺/∂z by central differences (steps of one standard deviation: affine in z)
    s = 1
    Lfd = diff(xo[..., s : s + n_z, :], xo[..., s + n_z : s + 2 * n_z, :]) / (2 * hz[..., :, None])  # (..., N, n_z, n)
    Lfd = np.swapaxes(Lfd, -1, -2)
    _close(f"{name}.step", Lfd, L, max(rtol, 1e-7), "the gain ∂x̂⁺/∂z at the reference differs from gains()'s L")
    s += 2 * n_z

    def sensitivity(lo: int, count: int, h: np.ndarray) -> np.ndarray:
        """Central, forward and backward differences ``(3, ..., n_x, count)``: a measurement bias bound that is
        piecewise constant in the state (a bias region) makes the filter's gain jump where the reference touches a
        region's edge, and only the one-sided difference on the reference's own side then shows its gain."""
        plus, minus = xo[..., lo : lo + count, :], xo[..., lo + count : lo + 2 * count, :]
        hh = h[..., :, None]
        out = [
            diff(plus, minus) / (2 * hh),
            diff(plus, x_base[..., None, :]) / hh,
            diff(x_base[..., None, :], minus) / hh,
        ]
        return np.swapaxes(np.stack(out), -1, -2)

    Ffd = sensitivity(s, n, hx)
    s += 2 * n
    Bfd = sensitivity(s, n_u, hu)
    s += 2 * n_u
    # affine in z: x̂⁺(z₀ + Δ) = x̂⁺(z₀) + L Δ
    want = np.einsum("...ij,...vj->...vi", L, draws * hz[..., None, :])
    _close(
        f"{name}.step",
        diff(xo[..., s : s + 3, :], x_base[..., None, :]),
        want,
        max(rtol, 1e-7),
        "the response to a measurement change is not the gain times the innovation (Kalman form)",
        atol=1e-12 * (1.0 + float(np.max(np.abs(ref.x)))),
    )
    # covariance recursion, independent of z
    _close(
        f"{name}.step",
        Po[..., 0, :, :],
        P[..., 1:, :, :],
        max(rtol, 1e-9),
        "the covariance after the step at the reference differs from gains()'s P[k+1]",
    )
    _close(
        f"{name}.step",
        Po[..., 1 : 1 + 2 * n_z, :, :],
        np.broadcast_to(Po[..., :1, :, :], Po[..., 1 : 1 + 2 * n_z, :, :].shape),
        max(rtol, 1e-9),
        "the covariance depends on the measurement z",
    )

    # -- error dynamics ----------------------------------------------------------------------------
    from ..analysis.reach import has_error_model  # noqa: PLC0415 (reach imports the kit's interfaces only)

    model = est.error_model(ref, L, P) if has_error_model(est) else None
    assert model is None or type(model) is ErrorModel, f"{name}.error_model: expected an ErrorModel or None"
    A, Bf = dyn.jacobians(xk, uk)
    C = sen.jacobian(xn)
    J = np.eye(n) - L @ C
    F_want = J @ A if model is None or model.F is None else np.broadcast_to(model.F, batch + (N, n, n))
    B_want = J @ Bf if model is None or model.B is None else np.broadcast_to(model.B, batch + (N, n, n_u))
    spread = None if model is None or model.spread is None else np.broadcast_to(model.spread, batch + (N, n))
    tol = spread_rtol if spread is not None else max(rtol, 1e-5)

    def best(fd: np.ndarray, want: np.ndarray) -> np.ndarray:
        """Per column (perturbed coordinate), the difference scheme closest to ``want``."""
        err = np.max(np.abs(fd - want), axis=-2)  # (3, ..., count)
        pick = np.argmin(err, axis=0)
        return np.take_along_axis(fd, pick[None, ..., None, :], axis=0)[0]

    _close(
        f"{name}.step",
        best(Ffd, F_want),
        F_want,
        tol,
        "∂x̂⁺/∂x̂ at the reference differs from the error model's F "
        f"({'declared' if model is not None and model.F is not None else 'Kalman form (I − LC) A'})",
        atol=1e-9,
    )
    _close(
        f"{name}.step",
        best(Bfd, B_want),
        B_want,
        tol,
        "∂x̂⁺/∂u at the reference differs from the error model's B "
        f"({'declared' if model is not None and model.B is not None else 'Kalman form (I − LC) B'})",
        atol=1e-9,
    )

    # prediction at the reference: x̂⁺(z₀) − x̃_{k+1} = offset within the filter-side remainder bound at ê = 0
    offset = (
        np.zeros(batch + (N, n))
        if model is None or model.offset is None
        else np.broadcast_to(model.offset, batch + (N, n))
    )
    allowed = np.zeros(batch + (N, n))
    if model is not None and spread is not None:  # (a spread comes from the model)
        w = float(model.weight)
        rf = dyn.remainder_bound(xk, uk, spread, np.zeros(uk.shape))
        if model.measurement_spread is None:
            box = (np.abs(A) @ spread[..., None])[..., 0] + rf
        else:
            box = w * rf + np.broadcast_to(model.measurement_spread, batch + (N, n))
        rh = sen.remainder_bound(xn, box)
        allowed = w * ((np.abs(J) @ rf[..., None])[..., 0] + (np.abs(L) @ rh[..., None])[..., 0])
    miss = np.abs(diff(x_base, xn) - offset)
    limit = allowed * (1 + 1e-9) + 1e-9 * (1.0 + np.abs(xn))
    if (miss > limit).any():
        idx = np.unravel_index(np.argmax(miss - limit), miss.shape)
        raise AssertionError(
            f"{name}.step: at the reference (x̂ = x̃_k, z = h(x̃_(k+1))) the estimate misses x̃_(k+1) + offset by "
            f"{miss[idx]:.3g} at index {tuple(int(i) for i in idx)}, more than the filter-side remainder bound "
            f"{allowed[idx]:.3g} the error model allows (an undeclared offset or spread)"
        )

    # a filter with its own F or B: affine in x̂ beyond them (reach bounds no other filter-side error)
    if model is not None and (model.F is not None or model.B is not None):
        dx = (
            3.0
            * np.sqrt(np.clip(np.diagonal(Pk, axis1=-2, axis2=-1), 0.0, None))
            * rng.choice([-1.0, 1.0], size=batch + (N, n))
        )
        xa, _ = est.step(xk + dx, Pk, uk, z0)
        _close(
            f"{name}.step",
            diff(np.asarray(xa, float), x_base),
            np.einsum("...ij,...j->...i", F_want, dx),
            1e-6,
            "with its own F, the filter is not affine in x̂ beyond it",
            atol=1e-12 * (1.0 + float(np.max(np.abs(ref.x)))),
        )

    # -- batching ----------------------------------------------------------------------------------
    # gains and error_model on one reference (what reach/validate/compare analyse) and with one more batch axis
    # equal the entries of the batch above (a plugin with axes hard-coded for a 1-D batch fails one or the other)
    fields = ("F", "B", "offset", "spread", "measurement_spread")
    for what, sub, pick in (
        ("one reference", ref[(0,) * len(batch)], (0,) * len(batch)),
        (f"a batch of shape {(1,) + batch}", ref[None], (slice(None),) * len(batch)),
    ):
        try:
            L1, P1 = est.gains(sub, P_arg)
            m1 = (
                est.error_model(sub, np.asarray(L1, dtype=float), np.asarray(P1, dtype=float))
                if has_error_model(est)
                else None
            )
        except Exception as exc:  # noqa: BLE001 - reported as the contract violation it is
            raise AssertionError(f"{name}.gains/error_model on {what} raised {type(exc).__name__}: {exc}") from None
        got = [("gains: L", L1, L[pick]), ("gains: P", P1, P[pick])]
        if (model is None) != (m1 is None):
            raise AssertionError(f"{name}.error_model on {what}: returned {m1!r} where the batch got {model!r}")
        if model is not None:
            assert type(m1) is ErrorModel, f"{name}.error_model on {what}: expected an ErrorModel"
            for f in fields:
                a, b = getattr(m1, f), getattr(model, f)
                if (a is None) != (b is None):
                    raise AssertionError(
                        f"{name}.error_model on {what}: {f} is {'None' if a is None else 'set'} "
                        f"where the batch's is {'None' if b is None else 'set'}"
                    )
                if a is not None:
                    b = np.broadcast_to(b, batch + np.shape(b)[np.ndim(b) - (3 if f in ("F", "B") else 2) :])
                    got.append((f"error_model: {f}", a, b[pick]))
            assert m1.weight == model.weight, f"{name}.error_model on {what}: weight {m1.weight} != {model.weight}"
        for label, a, b in got:
            a = np.asarray(a, dtype=float)
            want = b if pick and pick[0] == 0 else b[None]
            tail = want.shape[len(want.shape) - (np.ndim(b) - len(batch)) :]
            if a.shape[len(a.shape) - len(tail) :] != tail:
                raise AssertionError(
                    f"{name}.{label.replace(': ', ' ', 1)} on {what}: shape {a.shape}, expected "
                    f"(..., {', '.join(map(str, tail))})"
                )
            a = np.broadcast_to(a, want.shape)
            _close(
                f"{name}.{label.split(':')[0]}",
                a,
                want,
                1e-12,
                f"on {what}, {label.split(': ')[1]} differs from the same reference in the batch",
                atol=1e-300,
            )

    flat = int(np.prod(batch + (N, V)))
    for i in rng.choice(flat, size=min(4, flat), replace=False):
        ix = np.unravel_index(int(i), batch + (N, V))
        x1, P1 = est.step(X[ix], PV[ix], U[ix], Z[ix])
        _close(
            f"{name}.step",
            np.asarray(x1, float)[None, None],
            xo[ix][None, None],
            1e-12,
            f"one case alone differs from the same case in a batch (case {tuple(int(j) for j in ix)})",
            atol=1e-14,
        )
        _close(
            f"{name}.step",
            np.asarray(P1, float),
            Po[ix],
            1e-12,
            f"one case alone differs from the same case in a batch (case {tuple(int(j) for j in ix)}), covariance",
            atol=1e-18,
        )
