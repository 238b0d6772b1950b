"""``safeguard_core.testing.check_dynamics`` passes on the shipped dynamics and catches broken ones."""

from __future__ import annotations

import numpy as np
import pytest

from safeguard_core.testing import LinearDynamics, check_dynamics
from safeguard_reference.dynamics import Dubins


def test_dubins_passes():
    check_dynamics(Dubins(), examples=40)


@pytest.mark.parametrize("compiled", [False, True])
def test_mildly_nonlinear_linear_system_passes(compiled):
    rng = np.random.default_rng(0)
    A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    dyn = LinearDynamics(A, B, 1e-3 * np.eye(3), nonlinearity=0.2, compiled_remainder=compiled)
    assert (getattr(dyn, "remainder_kernel", None) is not None) == compiled
    check_dynamics(dyn, examples=20, fail_safe_at_rest=False)  # no real fail-safe: analysis only


class _ClaimsTooFewDims(Dubins):
    remainder_dims = (3,)  # wrong: the bound also reads the heading interval


class _HalfBound(Dubins):
    def remainder_bound(self, x, u, dx, du):
        return 0.5 * super().remainder_bound(x, u, dx, du)


class _ClaimsNoInput(LinearDynamics):
    remainder_uses_du = False

    def remainder_bound(self, x, u, dx, du):  # (depends on du, against its claim)
        return super().remainder_bound(x, u, dx, du) + np.abs(np.asarray(du)).sum(axis=-1, keepdims=True)


class _KernelWithWrongParams(Dubins):
    @property
    def remainder_kernel(self):
        fn, params = super().remainder_kernel
        return fn, 2.0 * params  # the compiled bound for another dt


class _KernelNotCompiled(Dubins):
    @property
    def remainder_kernel(self):
        return (lambda x, u, dx, du, params, out: None), np.array([self.dt])


class _WrongJacobian(Dubins):
    def jacobians(self, x, u):
        A, B = super().jacobians(x, u)
        return A, 2.0 * B


@pytest.mark.parametrize(
    "broken, message",
    [
        (_ClaimsTooFewDims(), "remainder_dims"),
        (_HalfBound(), "not sound"),
        (_WrongJacobian(), "column"),
        (_KernelWithWrongParams(), "remainder_kernel: differs"),
        (_KernelNotCompiled(), "remainder_kernel: expected a numba function"),
    ],
)
def test_broken_dynamics_are_caught(broken, message):
    with pytest.raises(AssertionError, match=message):
        check_dynamics(broken, examples=40)


def test_claim_about_inputs_is_checked():
    rng = np.random.default_rng(1)
    broken = _ClaimsNoInput(np.eye(2), rng.normal(size=(2, 2)), 1e-3 * np.eye(2), nonlinearity=0.1)
    with pytest.raises(AssertionError, match="remainder_uses_du"):
        check_dynamics(broken, examples=10)


def test_check_dynamics_catches_a_fail_safe_that_does_not_stop():
    """Half the braking deceleration: the rover's tail ends still moving, which the safeguard refuses."""

    class WeakBrakes(Dubins):
        def fail_safe(self, x_end):
            xs, us = super().fail_safe(x_end)
            us = us * 0.5
            x = [xs[..., 0, :]]
            for k in range(us.shape[-2]):
                x.append(self.step(x[-1], us[..., k, :]))
            return np.stack(x, axis=-2), us

    with pytest.raises(AssertionError, match="expected a state at rest"):
        check_dynamics(WeakBrakes(), examples=10)
