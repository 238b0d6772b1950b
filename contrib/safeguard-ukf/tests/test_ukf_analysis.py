"""The estimator contract of the ukf: ``gains`` is what ``step`` applies at the reference, it uses its ``P0``
argument, the error model bounds the sigma points it spreads, headings near ±π, one-line input errors, and the
packaging (the entry point registers ``ukf``)."""

from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest
import tomllib
from safeguard_core import InputError
from safeguard_core.contract.kinds import wrap_angle
from safeguard_core.contract.references import make_references
from safeguard_core.contract.registry import Session

from safeguard_ukf.ukf import UKF, merwe_weights, symmetric_sqrt

DIST = Path(__file__).resolve().parents[1]
P0_OTHER = np.array([[2e-4, 3e-5, 0.0, 1e-5], [3e-5, 1e-4, 0.0, 0.0], [0.0, 0.0, 4e-5, 0.0], [1e-5, 0.0, 0.0, 2e-5]])


@pytest.fixture(scope="module")
def refs(rover):
    rng = np.random.default_rng(9)
    x0 = np.stack(
        [rng.uniform(-6, -4, 5), rng.uniform(-1, 1, 5), rng.uniform(-0.3, 0.3, 5), rng.uniform(0, 0.4, 5)], -1
    )
    return make_references(rover.dynamics, x0, rng.uniform(-0.5, 0.5, (5, 2)))


# -- gains are what step applies at the reference --------------------------------------------------


@pytest.mark.parametrize("P0", ["scenario", "other"])
def test_gains_are_what_step_applies_at_the_reference(rover, refs, P0):
    """At every step: ``step(x̃_k, P_k, ũ_k, z)`` returns ``P[k+1]`` exactly, and its derivative in ``z`` (central
    differences: ``x̂`` is affine in ``z``) is ``L[k]``, for every candidate of the batch."""
    ukf = rover.ukf
    P0 = ukf.P0 if P0 == "scenario" else P0_OTHER
    L, P = ukf.gains(refs, P0)
    assert L.shape == (5, 25, 4, 3) and P.shape == (5, 26, 4, 4)
    np.testing.assert_array_equal(P[:, 0], np.broadcast_to(P0, (5, 4, 4)))
    rng = np.random.default_rng(0)
    h = 1e-3
    for k in range(refs.n_steps):
        z = rover.sensor.h(refs.x[:, k + 1]) + rng.normal(0, 0.05, (5, 3))
        x_new, P_new = ukf.step(refs.x[:, k], P[:, k], refs.u[:, k], z)
        np.testing.assert_array_equal(P_new, P[:, k + 1])
        for j in range(3):
            dz = np.zeros(3)
            dz[j] = h
            hi, _ = ukf.step(refs.x[:, k], P[:, k], refs.u[:, k], z + dz)
            lo, _ = ukf.step(refs.x[:, k], P[:, k], refs.u[:, k], z - dz)
            np.testing.assert_allclose((hi - lo) / (2 * h), L[:, k, :, j], rtol=0, atol=1e-9)
    # batched over candidates equals one candidate at a time
    for c in (0, 4):
        L1, P1 = ukf.gains(refs[c], P0)
        np.testing.assert_allclose(L1, L[c], rtol=0, atol=1e-14)
        np.testing.assert_allclose(P1, P[c], rtol=0, atol=1e-17)


def test_gains_use_their_P0_argument_never_the_attribute(rover, refs):
    """Later segments start from the carried covariance: ``P[0]`` is the argument and the gains follow it; a
    batch of per-candidate ``P0`` gives each candidate its own; the attribute stays what it was."""
    ukf = rover.ukf
    before = ukf.P0.copy()
    La, Pa = ukf.gains(refs, ukf.P0)
    Lb, Pb = ukf.gains(refs, P0_OTHER)
    np.testing.assert_array_equal(Pb[:, 0], np.broadcast_to(P0_OTHER, (5, 4, 4)))
    assert np.abs(La[:, 0] - Lb[:, 0]).max() > 1e-3  # a different start covariance, a different first gain
    np.testing.assert_array_equal(ukf.P0, before)
    per = np.stack([ukf.P0 if c % 2 else P0_OTHER for c in range(5)])
    Lc, Pc = ukf.gains(refs, per)
    np.testing.assert_array_equal(Lc[0::2], Lb[0::2])
    np.testing.assert_array_equal(Lc[1::2], La[1::2])
    np.testing.assert_array_equal(Pc[:, 0], per)


def test_rover_gains_are_close_to_the_ekfs(rover, refs):
    """With the pose sensor (linear h) and the Dubins model (nearly linear over the sigma spread) the UKF's gains
    differ from the EKF's only in the prediction's second-order terms: a relative difference below 1e-3."""
    L, P = rover.ukf.gains(refs, rover.ukf.P0)
    Le, Pe = rover.ekf.gains(refs, rover.ekf.P0)
    assert np.abs(L - Le).max() < 1e-3 * np.abs(Le).max()
    assert np.abs(P - Pe).max() < 1e-3 * np.abs(Pe).max()


# -- weights, square roots and the error model --------------------------------------------------------


def test_merwe_weights_and_the_default_points():
    for n, a, b, k in [(4, 1.0, 2.0, 0.0), (4, 0.5, 2.0, 1.0), (10, 0.1, 2.0, 0.0), (3, 2.0, 0.0, -1.0)]:
        wm, wc, c = merwe_weights(n, a, b, k)
        assert wm.shape == wc.shape == (2 * n + 1,)
        assert abs(wm.sum() - 1.0) < 1e-12 and c == pytest.approx(a * a * (n + k))
    wm, wc, c = merwe_weights(4, 1.0, 2.0, 0.0)
    assert wm[0] == 0.0 and np.all(wm[1:] > 0) and c == 4.0 and wc[0] == 2.0


def test_symmetric_sqrt_handles_singular_covariances():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(50, 4, 3))
    P = M @ np.swapaxes(M, -1, -2)  # rank 3
    U = symmetric_sqrt(P)
    np.testing.assert_allclose(np.swapaxes(U, -1, -2) @ U, P, atol=1e-12)
    np.testing.assert_allclose(U, np.swapaxes(U, -1, -2), atol=1e-14)
    assert np.all(np.isfinite(symmetric_sqrt(np.diag([1e-4, 1e-4, 1e-5, 0.0]) - 1e-20 * np.eye(4))))


@pytest.mark.parametrize("alpha,kappa", [(1.0, 0.0), (0.5, 1.0)])
def test_error_model_bounds_every_sigma_offset(session, rover, refs, alpha, kappa):
    """``spread[k]`` bounds the offsets of the points about ``x̃_k`` (from ``(n+λ)P_k``) and ``measurement_spread[k]``
    those redrawn about the prediction (from ``(n+λ)P̄_k``), for the filter's own square root and for a Cholesky
    one; ``weight = Σ|w_i|``; the Kalman-form sensitivities and offset are left to the framework."""
    ukf = session.build(
        "estimator", "ukf", {"alpha": alpha, "kappa": kappa}, dynamics=rover.dynamics, sensor=rover.sensor, m=rover.m
    )
    L, P = ukf.gains(refs, P0_OTHER)
    em = ukf.error_model(refs, L, P)
    # the P̄ diagonals gains kept for this P equal a recomputation (a copy of P is not the array gains returned)
    again = ukf.error_model(refs, L, P.copy())
    np.testing.assert_allclose(em.measurement_spread, again.measurement_spread, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(em.spread, again.spread)
    assert em.F is None and em.B is None and em.offset is None
    assert em.spread.shape == em.measurement_spread.shape == (5, 25, 4)
    assert np.all(em.spread >= 0) and np.all(em.measurement_spread >= 0)
    assert em.weight == pytest.approx(np.abs(ukf.wm).sum()) and em.weight >= 1.0
    if alpha == 1.0 and kappa == 0.0:
        assert em.weight == pytest.approx(1.0)
    Pk = P[:, :-1]
    _, P_bar = ukf._predict(refs.x[:, :-1], Pk, refs.u)
    for cov, bound in ((Pk, em.spread), (P_bar, em.measurement_spread)):
        _, s = ukf._points(np.zeros(cov.shape[:-1]), cov)
        assert np.all(np.abs(s).max(axis=-2) <= bound * (1 + 1e-12) + 1e-300)
        chol = np.linalg.cholesky(ukf.c * cov + 1e-18 * np.eye(4))  # (n+λ)P = LLᵀ: the rows of Lᵀ... any root
        assert np.all(np.abs(chol).max(axis=-1) <= bound * (1 + 1e-6) + 1e-8)
    # the redrawn points spread wider than the propagated covariance alone (P̄ includes Q)
    assert np.any(em.measurement_spread > em.spread * 1.01)


# -- headings near ±π -----------------------------------------------------------------------------------


def test_headings_near_pi_do_not_break_the_means(session, rover):
    """A rover model whose ``step`` wraps the heading to [−π, π) (so propagated sigma points land on both sides
    of ±π) gives the same estimate (heading mod 2π) and covariance as the unwrapped model, and measurements
    reported as −π + ε of a heading π − ε are small innovations."""
    Dubins = session.get("dynamics", "dubins").factory

    class WrappingDubins(Dubins):
        def step(self, x, u):
            out = np.array(super().step(x, u))
            out[..., 2] = wrap_angle(out[..., 2])
            return out

    wrapped = WrappingDubins()
    ukf_w = UKF(dynamics=wrapped, sensor=rover.sensor, m=rover.m)
    ukf = rover.ukf
    x = np.array([[1.0, 0.5, np.pi - 0.01, 0.4], [-2.0, 1.0, -np.pi + 0.004, 0.3]])
    P = np.array([np.diag([1e-3, 1e-3, 2e-3, 1e-4])] * 2)
    u = np.array([[0.05, 0.1], [-0.02, 0.0]])
    chi, _ = ukf_w._points(x, P)
    Y = wrapped.step(chi, u[:, None, :])[..., 2]
    assert np.all(Y.min(axis=-1) < -3.0) and np.all(Y.max(axis=-1) > 3.0)  # the points straddle ±π
    z = np.array([[1.05, 0.52, -np.pi + 0.003], [-2.1, 1.02, np.pi - 0.002]])  # measured headings wrapped
    xw, Pw = ukf_w.step(x, P, u, z)
    xp, Pp = ukf.step(x, P, u, z)
    np.testing.assert_allclose(wrap_angle(xw[:, 2] - xp[:, 2]), 0.0, atol=1e-12)
    np.testing.assert_allclose(xw[:, [0, 1, 3]], xp[:, [0, 1, 3]], atol=1e-12)
    np.testing.assert_allclose(Pw, Pp, atol=1e-15)
    # the estimate is near the measured pose, not thrown to the other side of the circle
    assert np.all(np.abs(wrap_angle(xp[:, 2] - z[:, 2])) < 0.02)
    assert np.all(np.abs(xp[:, :2] - z[:, :2]) < 0.2)
    # heading variance of the wrapped model as small as the plain one's (a naive mean would give ~π²)
    assert np.all(Pw[:, 2, 2] < 2e-3)


# -- input errors -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "params,key",
    [
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": -1.0}, "alpha"),
        ({"alpha": float("nan")}, "alpha"),
        ({"alpha": "big"}, "alpha"),
        ({"alpha": True}, "alpha"),
        ({"alpha": 1e-200}, "alpha, kappa"),
        ({"beta": float("inf")}, "beta"),
        ({"beta": "two"}, "beta"),
        ({"kappa": -4.0}, "kappa"),
        ({"kappa": -10.0}, "kappa"),
        ({"kappa": [0.0]}, "kappa"),
        ({"P0": [1e-4, 1e-4, 1e-5]}, "P0"),
        ({"P0": [1e-4, -1e-4, 1e-5, 0.0]}, "P0"),
        ({"P0": [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 1e-4], [0, 0, 0]]}, "P0"),
        ({"m": 0.0}, "m"),
    ],
)
def test_bad_parameters_are_one_line_input_errors(session, rover, params, key):
    with pytest.raises(InputError) as info:
        params = dict(params)
        m = params.pop("m", 3.0)  # a dependency (the scenario's confidence level), not a parameter
        session.build("estimator", "ukf", params, dynamics=rover.dynamics, sensor=rover.sensor, m=m)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"[estimator] ukf: {key}:"), msg


def test_gains_reject_a_bad_P0_in_one_line_every_time(rover, refs):
    ukf = rover.ukf
    bad_psd = np.diag([1e-4, 1e-4, -1e-3, 0.0])
    for bad, word in [
        (np.eye(3) * 1e-4, "shape"),
        (np.ones(4), "shape"),
        (bad_psd, "semi-definite"),
        (np.broadcast_to(P0_OTHER, (3, 4, 4)), "broadcast"),
    ]:
        for _ in range(2):  # a cached validation must not let it through the second time
            with pytest.raises(InputError, match=word) as info:
                ukf.gains(refs, bad)
            assert "\n" not in str(info.value) and str(info.value).startswith("P0:")


def test_components_need_their_dependencies(rover):
    with pytest.raises(InputError, match="needs the dynamics and sensor"):
        UKF(dynamics=rover.dynamics, sensor=None)


# -- packaging ------------------------------------------------------------------------------------------


def test_the_entry_point_module_registers_the_ukf():
    """What ``pyproject.toml`` declares is what an installed copy registers: each entry point's module, alone in
    a session without autoload, provides the ``ukf`` estimator, and the default parameters are readable."""
    project = tomllib.loads((DIST / "pyproject.toml").read_text())["project"]
    assert project["name"] == "safeguard-ukf"
    eps = project["entry-points"]["safeguard"]
    assert eps == {"ukf": "safeguard_ukf.ukf"}
    s = Session(autoload=False, plugins=[importlib.import_module(eps["ukf"])])
    comp = s.get("estimator", "ukf")
    assert comp.factory is UKF
    assert {k: comp.defaults()[k] for k in ("alpha", "beta", "kappa")} == {"alpha": 1.0, "beta": 2.0, "kappa": 0.0}
    assert (DIST / "README.md").is_file() and (DIST / "docs" / "README.md").is_file()


def test_the_kit_estimator_contract_holds_for_the_ukf(session, rover):
    """``safeguard_core.testing.check_estimator``: the runtime step at the reference applies the analysis gain and
    covariance, its sensitivities are the Kalman form's (within the sigma-point allowance) and its prediction stays
    within the declared spread's bound."""
    from safeguard_core.testing import check_estimator

    ukf = session.build("estimator", "ukf", {}, dynamics=rover.dynamics, sensor=rover.sensor, m=rover.m)
    check_estimator(ukf, rover.dynamics, rover.sensor, candidates=3)


def test_the_kit_estimator_contract_holds_for_the_ukf_with_range_bearing_beacons(session):
    """The same contract with the nonlinear ``beacons`` sensor of ``rover-beacons`` (where the prediction offset at
    the reference is not zero and must stay within the declared spread's bound)."""
    from safeguard_core.scenarios.files import resolve_scenario
    from safeguard_core.testing import check_estimator

    sc = resolve_scenario("rover-beacons", ["estimator.plugin=ukf"], session=session)
    st = sc.build(session, kinds=("dynamics", "sensor", "estimator"))
    check_estimator(st.estimator, st.dynamics, st.sensor, candidates=3)


def test_a_ukf_that_hides_its_spread_is_caught_by_the_kit(session):
    """Without the ErrorModel the analysis would treat the UKF as evaluating f and h at its estimate: its
    sigma-point-averaged sensitivities and its mean at the reference are then held to the Kalman form's exact values,
    which they miss (by about 1e-5 relative and its prediction offset)."""
    from safeguard_core.scenarios.files import resolve_scenario
    from safeguard_core.testing import check_estimator

    sc = resolve_scenario("rover-beacons", ["estimator.plugin=ukf"], session=session)
    st = sc.build(session, kinds=("dynamics", "sensor", "estimator"))
    hidden = type("HiddenSpread", (type(st.estimator),), {"error_model": lambda self, reference, L, P: None})
    ukf = hidden(P0=st.estimator.P0, dynamics=st.dynamics, sensor=st.sensor, m=sc.m)
    with pytest.raises(
        AssertionError, match=r"HiddenSpread.step: (∂x̂⁺/∂x̂ at the reference differs|.*misses x̃_\(k\+1\))"
    ):
        check_estimator(ukf, st.dynamics, st.sensor, candidates=3)


def test_bench_reach_runs_with_the_ukf_and_skips_only_the_baseline(capsys):
    """``safeguard bench reach`` with a filter whose ErrorModel has a spread: the recursive timings are measured, the
    non-recursive baseline (which models filters evaluated at their estimate) is null with its reason."""
    import json

    from safeguard_core.cli import run

    assert run(["bench", "reach", "--set", "estimator.plugin=ukf", "--json", "--repeats", "1", "--batch", "8"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["single_ms"] > 0 and data["batched_us_per_candidate"] > 0
    assert all(r["recursive_ms"] > 0 and r["nonrecursive_ms"] is None for r in data["table1"])
    assert data["nonrecursive_ratio_last_first"] is None and "UKF.error_model" in data["nonrecursive_skipped"]
