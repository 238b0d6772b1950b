"""The estimator contract: ``safeguard_core.testing.check_estimator`` accepts the reference EKF and catches runtime
filters that do not do what the analysis assumes (0.3× and 3× the analysis gain, a stale ``P0``); an
``ErrorModel`` makes a non-Kalman-form filter analysable, and the Monte Carlo oracle agrees that it is needed."""

from __future__ import annotations

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import reach
from safeguard_core.contract.errors import PluginError
from safeguard_core.contract.kinds import ErrorModel, Estimator, Reference
from safeguard_core.contract.references import make_references
from safeguard_core.testing import check_estimator, check_reach_soundness, linear_stack, random_closed_loop

KINDS = ("dynamics", "sensor", "estimator", "controller", "set_type")


@pytest.fixture(scope="module")
def rover():
    st = load_scenario().build(Session(), kinds=KINDS)
    return {kind: getattr(st, kind) for kind in KINDS}


@pytest.fixture(scope="module")
def linear():
    return linear_stack(random_closed_loop(np.random.default_rng(3), n=3, n_u=2), segment_steps=8, fail_safe_steps=4)


class ScaledGain(Estimator):
    """A runtime filter that applies ``factor`` times the gain its ``gains`` reports (the analysis is the EKF's)."""

    def __init__(self, ekf, factor: float) -> None:
        self.ekf, self.factor, self.P0 = ekf, factor, ekf.P0

    def step(self, x_hat, P, u, z):
        x_ekf, P_new = self.ekf.step(x_hat, P, u, z)
        x_bar = self.ekf.dynamics.step(x_hat, u)
        return x_bar + self.factor * self.ekf.dynamics.difference(x_ekf, x_bar), P_new

    def gains(self, reference, P0):
        return self.ekf.gains(reference, P0)


class StaleP0(Estimator):
    """``gains`` reads the attribute instead of its argument (the paper's public code's bug); with ``patch_first``
    it even reports ``P[0]`` as the argument but computes every gain from the stale one."""

    def __init__(self, ekf, patch_first: bool = False) -> None:
        self.ekf, self.P0, self.patch_first = ekf, ekf.P0, patch_first

    def step(self, x_hat, P, u, z):
        return self.ekf.step(x_hat, P, u, z)

    def gains(self, reference, P0):
        L, P = self.ekf.gains(reference, self.P0)
        if self.patch_first:
            P = P.copy()
            P[..., 0, :, :] = P0
        return L, P


@pytest.fixture(scope="module")
def beacons():
    from safeguard_core.scenarios.files import resolve_scenario

    session = Session()
    st = resolve_scenario("rover-beacons", session=session).build(session, kinds=KINDS)
    return {kind: getattr(st, kind) for kind in KINDS}


@pytest.mark.parametrize("which", ["rover", "linear", "beacons"])
def test_the_reference_ekf_meets_the_contract(which, rover, linear, beacons):
    stack = {"rover": rover, "linear": linear, "beacons": beacons}[which]
    check_estimator(stack["estimator"], stack["dynamics"], stack["sensor"], candidates=3)


@pytest.mark.parametrize("factor", [0.3, 3.0])
def test_a_wrong_runtime_gain_is_caught_with_the_nonlinear_sensor_too(factor, beacons):
    with pytest.raises(AssertionError, match="the gain ∂x̂⁺/∂z at the reference differs"):
        check_estimator(ScaledGain(beacons["estimator"], factor), beacons["dynamics"], beacons["sensor"])


@pytest.mark.parametrize("factor", [0.3, 3.0])
def test_a_runtime_gain_other_than_the_analysis_gain_is_caught(factor, rover):
    broken = ScaledGain(rover["estimator"], factor)
    with pytest.raises(AssertionError, match="the gain ∂x̂⁺/∂z at the reference differs"):
        check_estimator(broken, rover["dynamics"], rover["sensor"])
    # the mutation is small enough that the check is the one that matters: the identity wrapper passes
    check_estimator(ScaledGain(rover["estimator"], 1.0), rover["dynamics"], rover["sensor"])


@pytest.mark.parametrize("patch_first", [False, True])
def test_a_stale_p0_is_caught(patch_first, rover):
    broken = StaleP0(rover["estimator"], patch_first)
    match = "P0 stale" if not patch_first else "differs from gains"
    with pytest.raises(AssertionError, match=match):
        check_estimator(broken, rover["dynamics"], rover["sensor"])


# ---------------------------------------------------------------------------------------------------
# A filter whose error dynamics are not (I − LC)A: a fixed-gain observer predicting with a wrong model
# ---------------------------------------------------------------------------------------------------
class MismatchedObserver(Estimator):
    """``x̂⁺ = x̄ + L (z − C x̄)``, ``x̄ = A_est x̂ + B u`` with a model ``A_est ≠ A`` and a constant gain ``L``;
    ``P`` is its own Joseph-form covariance. Declares its sensitivities and offset in an ``ErrorModel``."""

    def __init__(self, dynamics, sensor, A_est, L, P0, declare: bool = True) -> None:
        self.dyn, self.sen, self.A_est, self.L, self.P0 = dynamics, sensor, A_est, L, P0
        self.declare = declare
        self.J = np.eye(dynamics.n_x) - L @ sensor.C
        self.Rh = sensor.overbounded_R(np.zeros(dynamics.n_x), 3.0)

    def _cov(self, P):
        Pb = self.A_est @ P @ self.A_est.T + self.dyn.Q
        return self.J @ Pb @ self.J.T + self.L @ self.Rh @ self.L.T

    def step(self, x_hat, P, u, z):
        x_bar = x_hat @ self.A_est.T + u @ self.dyn.B.T
        x = x_bar + (z - x_bar @ self.sen.C.T) @ self.L.T
        return x, np.broadcast_to(self._cov(P), np.shape(P)).copy()

    def gains(self, reference: Reference, P0):
        N = reference.n_steps
        P = np.empty(reference.batch_shape + (N + 1,) + P0.shape[-2:])
        P[..., 0, :, :] = P0
        for k in range(N):
            P[..., k + 1, :, :] = self._cov(P[..., k, :, :])
        return np.broadcast_to(self.L, reference.batch_shape + (N,) + self.L.shape).copy(), P

    def error_model(self, reference, L, P):
        if not self.declare:
            return None
        xk, uk, xn = reference.x[..., :-1, :], reference.u, reference.x[..., 1:, :]
        N = reference.n_steps
        F = np.broadcast_to(self.J @ self.A_est, reference.batch_shape + (N,) + self.J.shape).copy()
        offset = (xk @ self.A_est.T + uk @ self.dyn.B.T - xn) @ self.J.T
        return ErrorModel(F=F, offset=np.ascontiguousarray(offset))


@pytest.fixture(scope="module")
def observer_case(linear):
    dyn, sen = linear["dynamics"], linear["sensor"]
    rng = np.random.default_rng(11)
    A_est = dyn.A + 0.1 * rng.normal(size=dyn.A.shape)
    L = 0.5 * sen.C.T  # a fixed gain: half of every measured coordinate
    P0 = np.asarray(linear["estimator"].P0)
    ref = make_references(dyn, np.array([3.0, -2.0, 2.5]), np.array([0.9, -0.7]))
    return dyn, sen, A_est, L, P0, ref


def test_an_error_model_makes_a_non_kalman_filter_pass_the_contract_and_its_absence_is_caught(observer_case):
    dyn, sen, A_est, L, P0, ref = observer_case
    check_estimator(MismatchedObserver(dyn, sen, A_est, L, P0), dyn, sen, reference=ref)
    with pytest.raises(AssertionError, match="∂x̂⁺/∂x̂ at the reference differs from the error model's F"):
        check_estimator(MismatchedObserver(dyn, sen, A_est, L, P0, declare=False), dyn, sen, reference=ref)


def test_a_declared_offset_that_is_wrong_is_caught(observer_case):
    dyn, sen, A_est, L, P0, ref = observer_case

    class WrongOffset(MismatchedObserver):
        def error_model(self, reference, L, P):
            em = super().error_model(reference, L, P)
            return ErrorModel(F=em.F, offset=0.5 * em.offset)

    with pytest.raises(AssertionError, match="misses x̃_\\(k\\+1\\) \\+ offset"):
        check_estimator(WrongOffset(dyn, sen, A_est, L, P0), dyn, sen, reference=ref)


def test_monte_carlo_agrees_the_error_model_is_needed_and_sufficient(observer_case, linear):
    """Oracle: Monte Carlo coverage of the true closed loop (``check_reach_soundness``; false-alarm rate at most
    alpha = 1e-3 per bias model, rollouts sized to power 0.9 against a one-point shortfall at any step). With the
    declared ErrorModel the sets are sound; without it reach centres the estimate on the reference, the observer's
    model error shifts it away, and the coverage collapses."""
    dyn, sen, A_est, L, P0, ref = observer_case
    ctl, sets = linear["controller"], linear["set_type"]
    good = MismatchedObserver(dyn, sen, A_est, L, P0)
    reports = check_reach_soundness(ref, dyn, sen, good, ctl, sets, 3.0, P0, bias_models=("constant", "corners"))
    assert all(r.passed for r in reports)
    bad = MismatchedObserver(dyn, sen, A_est, L, P0, declare=False)
    with pytest.raises(AssertionError, match="not sound"):
        check_reach_soundness(ref, dyn, sen, bad, ctl, sets, 3.0, P0, bias_models=("constant",))


def test_the_error_model_is_untrusted_input(observer_case, linear):
    dyn, sen, A_est, L, P0, ref = observer_case

    class Bad(MismatchedObserver):
        def __init__(self, *a, answer, **k):
            super().__init__(*a, **k)
            self.answer = answer

        def error_model(self, reference, L, P):
            return self.answer

    N = ref.n_steps
    cases = [
        ("not an ErrorModel", {"F": 1}),
        ("shape", ErrorModel(F=np.zeros((N, 2, 2)))),
        ("finite", ErrorModel(offset=np.full((N, 3), np.nan))),
        ("non-negative", ErrorModel(spread=-np.ones((N, 3)))),
        ("weight", ErrorModel(spread=np.zeros((N, 3)), weight=0.5)),
    ]
    for what, answer in cases:
        est = Bad(dyn, sen, A_est, L, P0, answer=answer)
        with pytest.raises(PluginError, match="error_model: expected") as info:
            reach(ref, dyn, sen, est, linear["controller"], linear["set_type"], 3.0, P0=P0)
        assert "\n" not in str(info.value), what


def test_reach_propagates_a_declared_error_model_exactly_on_a_linear_system(observer_case, linear):
    """Independent oracle: the mean and covariance of the stacked linear system ``[x; x̂]`` in absolute coordinates
    (``x⁺ = A x + B u + w``, ``x̂⁺ = (I − LC)(A_est x̂ + B u) + L (C x⁺ + v)``, ``u = ũ − K (x̂ − x̃)``), recursed directly
    with no error coordinates, against reach's joint set (its centre and Σ; linear plant, so no remainders)."""
    dyn, sen, A_est, L, P0, ref = observer_case
    ctl = linear["controller"]
    est = MismatchedObserver(dyn, sen, A_est, L, P0)
    res = reach(ref, dyn, sen, est, ctl, linear["set_type"], 3.0, P0=P0, keep=("joint",), linearization="off")
    n, A, B, C, K = dyn.n_x, dyn.A, dyn.B, sen.C, ctl.K
    J = np.eye(n) - L @ C
    mean = np.concatenate([ref.x[0], ref.x[0]])
    cov = np.zeros((2 * n, 2 * n))
    cov[:n, :n] = P0
    Nw = np.vstack([np.eye(n), L @ C])
    Nv = np.vstack([np.zeros((n, L.shape[1])), L])
    R = np.asarray(sen.R)
    for k in range(ref.n_steps):
        xt, ut = ref.x[k], ref.u[k]
        M = np.block([[A, -B @ K], [L @ C @ A, J @ (A_est - B @ K) - L @ C @ B @ K]])
        const = np.concatenate([B @ (ut + K @ xt), J @ B @ (ut + K @ xt) + L @ C @ B @ (ut + K @ xt)])
        mean = M @ mean + const
        cov = M @ cov @ M.T + Nw @ dyn.Q @ Nw.T + Nv @ R @ Nv.T
        got_c = np.asarray(res.joint.center[k + 1])
        got_S = np.asarray(res.joint.covariance[k + 1])
        np.testing.assert_allclose(
            got_c,
            mean - np.concatenate([ref.x[k + 1], ref.x[k + 1]]),
            rtol=1e-9,
            atol=1e-11,
            err_msg=f"centre at step {k + 1}",
        )
        np.testing.assert_allclose(got_S, cov, rtol=1e-9, atol=1e-13, err_msg=f"covariance at step {k + 1}")


class DeclaredSpread(Estimator):
    """The EKF, declaring a sigma-point spread of ``scale · √diag(P_k)`` with mean weight sum ``weight``."""

    def __init__(self, ekf, scale: float, weight: float = 1.0) -> None:
        self.ekf, self.scale, self.weight, self.P0 = ekf, scale, weight, ekf.P0

    def step(self, x_hat, P, u, z):
        return self.ekf.step(x_hat, P, u, z)

    def gains(self, reference, P0):
        return self.ekf.gains(reference, P0)

    def error_model(self, reference, L, P):
        sd = np.sqrt(np.diagonal(P[..., :-1, :, :], axis1=-2, axis2=-1))
        return ErrorModel(spread=np.ascontiguousarray(self.scale * sd), weight=self.weight)


def test_a_zero_spread_changes_nothing_and_a_spread_only_widens(rover):
    """A zero spread with weight 1 is the EKF's own analysis (through reach's generic loop instead of its compiled
    one: equal to rounding); a spread widens the filter-side remainder boxes, and a weight above 1 scales the
    bound, so the position sets only grow."""
    dyn, sen, ekf = rover["dynamics"], rover["sensor"], rover["estimator"]
    ref = make_references(dyn, np.array([-6.0, 0.0, 0.2, 0.3]), np.array([[0.3, 0.4], [-0.2, 0.1]]))
    args = (dyn, sen)
    rest = (rover["controller"], rover["set_type"], 3.0)

    def widths(est):
        pos = reach(ref, *args, est, *rest, P0=ekf.P0).position
        return np.stack([pos.support(np.array(d, float), 3.0) for d in ([1, 0], [-1, 0], [0, 1], [0, -1])])

    base = widths(ekf)
    np.testing.assert_allclose(widths(DeclaredSpread(ekf, 0.0)), base, rtol=1e-9, atol=1e-12)
    wide = widths(DeclaredSpread(ekf, 2.0))
    wider = widths(DeclaredSpread(ekf, 2.0, weight=3.0))
    assert np.all(wide >= base - 1e-12) and np.any(wide > base + 1e-9)
    assert np.all(wider >= wide - 1e-12) and np.any(wider > wide + 1e-9)


def test_plugin_arrays_with_batch_dims_beyond_the_references_are_plugin_errors(rover):
    """Batch dims that broadcast *with* the reference's but not *to* it (a leading 1 for one reference, 3 rows for
    a batch of 1) are a PluginError of one line, not a numpy ValueError from inside reach."""
    dyn, sen, ekf = rover["dynamics"], rover["sensor"], rover["estimator"]
    rest = (rover["controller"], rover["set_type"], 3.0)
    one = make_references(dyn, np.array([-6.0, 0.0, 0.2, 0.3]), np.array([0.3, 0.4]))
    N, n = one.n_steps, dyn.n_x

    class Answer(Estimator):
        def __init__(self, model=None, lead=None):
            self.model, self.lead, self.P0 = model, lead, ekf.P0

        def step(self, x_hat, P, u, z):
            return ekf.step(x_hat, P, u, z)

        def gains(self, reference, P0):
            L, P = ekf.gains(reference, P0)
            if self.lead is not None:
                L, P = (np.ascontiguousarray(np.broadcast_to(a, self.lead + a.shape)) for a in (L, P))
            return L, P

        def error_model(self, reference, L, P):
            return self.model

    cases = [
        (one, Answer(ErrorModel(F=np.zeros((1, N, n, n)))), "error_model: expected F"),
        (one, Answer(ErrorModel(offset=np.zeros((1, N, n)))), "error_model: expected offset"),
        (one, Answer(ErrorModel(spread=np.zeros((1, N, n)))), "error_model: expected spread"),
        (one[None], Answer(ErrorModel(F=np.zeros((3, N, n, n)))), "error_model: expected F"),
        (one, Answer(lead=(1,)), "gains: expected K|gains: expected L"),
    ]
    for ref, est, match in cases:
        with pytest.raises(PluginError, match=match) as info:
            reach(ref, dyn, sen, est, *rest, P0=ekf.P0)
        assert "\n" not in str(info.value)
    # batch dims that do broadcast to the reference's still work: one model for a batch of identical references
    two = one[None][[0, 0]]
    F = (np.eye(n) - ekf.gains(one, ekf.P0)[0] @ sen.jacobian(one.x[1:])) @ dyn.jacobians(one.x[:-1], one.u)[0]
    pos = reach(two, dyn, sen, Answer(ErrorModel(F=np.ascontiguousarray(F))), *rest, P0=ekf.P0).position
    ref_pos = reach(one, dyn, sen, ekf, *rest, P0=ekf.P0).position
    np.testing.assert_allclose(
        pos.support(np.array([1.0, 0.0]), 3.0)[1], ref_pos.support(np.array([1.0, 0.0]), 3.0), rtol=1e-9
    )


class AsymmetricCovariance(Estimator):
    """The EKF, reading only the symmetric part of its ``P`` and reporting covariances with an antisymmetric error
    (gains, step and error dynamics all agree with each other; the next segment's ``gains`` then refuses the carried
    covariance, and the safeguard faults on every segment after the first)."""

    def __init__(self, ekf, size: float = 1e-3) -> None:
        self.ekf, self.P0 = ekf, ekf.P0
        self.S = np.zeros(ekf.P0.shape)
        self.S[0, 1], self.S[1, 0] = size, -size

    @staticmethod
    def _sym(P):
        return 0.5 * (P + np.swapaxes(P, -1, -2))

    def step(self, x_hat, P, u, z):
        x, P_new = self.ekf.step(x_hat, self._sym(np.asarray(P, dtype=float)), u, z)
        return x, P_new + self.S

    def gains(self, reference, P0):
        L, P = self.ekf.gains(reference, self._sym(np.asarray(P0, dtype=float)))
        P = P.copy()
        P[..., 1:, :, :] += self.S
        P[..., 0, :, :] = P0
        return L, P


def test_a_covariance_that_is_not_symmetric_is_caught(rover):
    with pytest.raises(AssertionError, match="gains: P: expected a symmetric matrix.*not a valid covariance"):
        check_estimator(AsymmetricCovariance(rover["estimator"]), rover["dynamics"], rover["sensor"])
    check_estimator(AsymmetricCovariance(rover["estimator"], 0.0), rover["dynamics"], rover["sensor"])


def test_the_plugin_guide_describes_the_error_model_the_code_has():
    """docs/plugins.md: the estimator table is one table (a blank line split off its ``error_model`` row), that row
    names every ``ErrorModel`` field, and docs/rover.md no longer describes the reach fix as pending."""
    import dataclasses
    from pathlib import Path

    docs = Path(__file__).resolve().parent.parent / "docs"
    guide = (docs / "plugins.md").read_text(encoding="utf-8")
    table = guide.split("### estimator (`Estimator`)", 1)[1].split("\n\n", 2)[1]
    row = next((line for line in table.splitlines() if line.startswith("| `error_model(")), None)
    assert row is not None, "the error_model row is not part of the estimator table"
    for field in dataclasses.fields(ErrorModel):
        assert f"`{field.name}" in row, field.name
    assert "Pending fix in `reach`" not in (docs / "rover.md").read_text(encoding="utf-8")


class OneDimensionalBatchOnly(DeclaredSpread):
    """``error_model`` with the axes hard-coded for a 1-D batch of references: right for ``(B,)``, an AxisError for
    one reference (``safeguard reach``/``validate``/``compare`` analyse one) and a wrong shape for ``(B1, B2)``."""

    def error_model(self, reference, L, P):
        sd = np.sqrt(np.clip(np.diagonal(P[:, :-1], axis1=2, axis2=3), 0.0, None))
        return ErrorModel(spread=np.ascontiguousarray(self.scale * sd), weight=self.weight)


def test_gains_and_error_model_are_checked_on_one_reference_and_a_2d_batch(rover):
    with pytest.raises(AssertionError, match=r"error_model on one reference|error_model on a batch of shape"):
        check_estimator(OneDimensionalBatchOnly(rover["estimator"], 0.5), rover["dynamics"], rover["sensor"])
    check_estimator(DeclaredSpread(rover["estimator"], 0.5), rover["dynamics"], rover["sensor"])
