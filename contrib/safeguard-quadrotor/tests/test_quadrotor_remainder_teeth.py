"""The quadrotor's remainder bound at tilted attitudes, one angle's interval at a time, against brute force.

The suite's random boxes are wide in every angle at once, where the bound has slack to spare; a box wide in a
single angle at a tilted attitude is where it is tight (within about 1 % of the true error), so a bound that
reads ``|cos|`` or ``|sin|`` at the point instead of over the interval (at 20° pitch: true error 0.00466
against such a bound of 0.00461) is caught here. The interval maxima themselves are checked against a dense
grid, on intervals that contain multiples of π/2 and on intervals that just miss them.
"""

import math
from fractions import Fraction

import numpy as np
import pytest

import safeguard_quadrotor.dynamics as qd
from safeguard_quadrotor.dynamics import GRAVITY, Quadrotor

ROLL, PITCH, YAW, THRUST = 6, 7, 8, 9
GRID = 4001  # points along the wide angle (endpoints, i.e. the box's corners, included)


def _sampled_error(dyn: Quadrotor, x: np.ndarray, u: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Componentwise max of ``|f(x+δ, u) − f(x, u) − A δ|`` over a grid of the box ``|δ| <= dx``: every corner,
    and ``GRID`` points along each dimension of nonzero width (here: one)."""
    A, _ = dyn.jacobians(x, u)
    axes = [np.linspace(-w, w, GRID) if w > 0 else np.zeros(1) for w in dx]
    d = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dx.size)
    return np.abs(dyn.step(x + d, u) - dyn.step(x, u) - d @ A.T).max(axis=0)


@pytest.mark.parametrize("wide", [ROLL, PITCH, YAW], ids=["roll", "pitch", "yaw"])
@pytest.mark.parametrize(
    "roll_deg, pitch_deg",
    [(0.0, 20.0), (20.0, 0.0), (10.0, 10.0), (15.0, -25.0), (-30.0, 12.0), (25.0, 30.0)],
)
def test_remainder_sound_with_one_wide_angle_at_a_tilt(wide, roll_deg, pitch_deg):
    """At roll/pitch of 10–30° (yaw and thrust varied), a box wide in one angle only (0.05, 0.2 or 0.5 rad;
    zero in every other state): ``remainder_bound`` is at least the linearisation error of the plugin's own
    ``step``/``jacobians`` at every grid point (1e-12 slack), and exactly zero outside the position and velocity
    rows. Tight enough that interval maxima of ``|cos|``/``|sin|`` taken at the point fail it."""
    dyn = Quadrotor()
    u = np.array([GRAVITY, 0.05, -0.1, 0.3])  # f is affine in u: any input will do
    for yaw, thrust in [(0.3, GRAVITY), (2.0, 14.0), (-1.2, 6.0), (-2.9, 20.0)]:
        x = dyn.hover([0.4, -0.3, 1.5], yaw=yaw)
        x[ROLL], x[PITCH], x[THRUST] = math.radians(roll_deg), math.radians(pitch_deg), thrust
        x[3:6] = [0.5, -0.2, 0.1]
        for width in (0.05, 0.2, 0.5):
            dx = np.zeros(10)
            dx[wide] = width
            bound = dyn.remainder_bound(x, u, dx, np.zeros(4))
            err = _sampled_error(dyn, x, u, dx)
            short = err - bound
            assert np.all(short <= 1e-12), (
                f"remainder_bound is not sound at roll {roll_deg}°, pitch {pitch_deg}°, yaw {yaw}, T {thrust}, "
                f"state {wide} ± {width}: sampled error {err[:6]} > bound {bound[:6]} (by {short.max():.3g})"
            )
            assert np.all(bound[6:] == 0.0)


def _grid_max_abs_cos_sin(a: float, d: float, n: int = 200_001) -> tuple[float, float]:
    """Max of ``|cos|``, ``|sin|`` over ``n`` points of ``[a − d, a + d]``; the float ends ``a ∓ d`` are rounded,
    so each is moved inward to the nearest float inside the exact interval (at ``|a| = 40`` a rounded end lies
    up to 7e-15 outside it, and the grid would claim more than the interval holds)."""
    lo, hi = Fraction(a) - Fraction(d), Fraction(a) + Fraction(d)
    t = np.linspace(a - d, a + d, n)
    while Fraction(float(t[0])) < lo:
        t[0] = np.nextafter(t[0], np.inf)
    while Fraction(float(t[-1])) > hi:
        t[-1] = np.nextafter(t[-1], -np.inf)
    t = np.clip(t, t[0], t[-1])
    return float(np.abs(np.cos(t)).max()), float(np.abs(np.sin(t)).max())


def _intervals() -> list[tuple[float, float]]:
    """Random intervals, intervals around multiples of π/2 (containing one, centred on one, just missing one),
    degenerate ones (d = 0) and wide ones (d > π/2: both maxima are 1)."""
    rng = np.random.default_rng(20240611)
    out = [(float(a), float(d)) for a, d in zip(rng.uniform(-7.0, 7.0, 60), rng.uniform(0.0, 1.2, 60))]
    out += [(float(a), float(d)) for a, d in zip(rng.uniform(-40.0, 40.0, 12), rng.uniform(0.0, 0.3, 12))]
    for k in range(-5, 6):
        m = k * math.pi / 2
        for off, d in [(0.0, 0.0), (0.0, 0.1), (0.05, 0.1), (-0.3, 0.31), (0.2, 0.19), (-0.4, 0.39), (0.7, 0.05)]:
            out.append((m + off, d))
    out += [(0.35, 0.0), (-1.0, 0.0), (0.35, 2.0), (1.0, math.pi), (math.radians(20.0), 0.3)]
    return out


def test_interval_cos_sin_maxima_against_a_dense_grid():
    """``_max_abs_cos_sin(a, d)`` is ``(max |cos t|, max |sin t|)`` over ``t ∈ [a − d, a + d]``: at least the
    maximum over 200,001 grid points of the interval (ends included) and within 1e-6 of it, on random intervals
    and on intervals containing (or just missing) multiples of π/2; evaluated on arrays, as reach calls it."""
    cases = _intervals()
    a = np.array([c[0] for c in cases])
    d = np.array([c[1] for c in cases])
    C, S = qd._max_abs_cos_sin(a, d)
    assert C.shape == S.shape == a.shape
    for i, (ai, di) in enumerate(cases):
        gc, gs = _grid_max_abs_cos_sin(ai, di)
        assert gc <= C[i] <= gc + 1e-6, f"max |cos| over [{ai} ± {di}]: helper {C[i]!r}, grid {gc!r}"
        assert gs <= S[i] <= gs + 1e-6, f"max |sin| over [{ai} ± {di}]: helper {S[i]!r}, grid {gs!r}"
