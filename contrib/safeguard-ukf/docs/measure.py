"""Measurements quoted in docs/README.md: agreement with filterpy, analysis-gain timing, UKF vs EKF on the rover.

    OPENBLAS_NUM_THREADS=1 python contrib/safeguard-ukf/docs/measure.py

(after ``python3 dev.py setup``; from a source tree put the repository root, ``plugins`` and this distribution's
``src`` on PYTHONPATH). A script, not a test: speed is measured, never asserted (DESIGN §7).
"""

from __future__ import annotations

import time

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from safeguard_core.contract.kinds import wrap_angle
from safeguard_core.contract.references import make_references
from safeguard_core.contract.registry import Session
from safeguard_core.scenarios.files import load_scenario

import safeguard_ukf.ukf as ukf_module


def session() -> Session:
    s = Session()
    if "ukf" not in s.components["estimator"]:
        s.register_plugin(ukf_module)
    return s


def _sqrt(M):
    w, V = np.linalg.eigh(M)
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def filterpy_agreement(ukf, robots: int = 50, steps: int = 35, seed: int = 0) -> float:
    """Largest |x̂ − x̂_filterpy| and |P − P_filterpy| over a batched run of ``robots`` rovers and one filterpy
    filter per robot (noisy data, headings wrapped)."""
    dyn, sen = ukf.dynamics, ukf.sensor
    rng = np.random.default_rng(seed)
    x = np.stack(
        [
            rng.uniform(-5, 5, robots),
            rng.uniform(-3, 3, robots),
            rng.uniform(-np.pi, np.pi, robots),
            rng.uniform(0, 0.5, robots),
        ],
        -1,
    )
    M = rng.normal(size=(robots, 4, 4)) * 0.02
    P = M @ np.swapaxes(M, -1, -2)
    P[::2, 3, :] = P[::2, :, 3] = 0.0
    fps = []
    for i in range(robots):
        pts = MerweScaledSigmaPoints(4, ukf.alpha, ukf.beta, ukf.kappa, sqrt_method=_sqrt)
        fp = UnscentedKalmanFilter(
            4,
            3,
            dyn.dt,
            hx=sen.h,
            fx=lambda s, dt, u: dyn.step(s, u),
            points=pts,
            x_mean_fn=lambda S, W: S[0] + W @ dyn.difference(S, S[0]),
            z_mean_fn=lambda S, W: S[0] + W @ sen.difference(S, S[0]),
            residual_x=dyn.difference,
            residual_z=sen.difference,
        )
        fp.x, fp.P, fp.Q = x[i].copy(), P[i].copy(), dyn.Q.copy()
        fps.append(fp)
    xt = x.copy()
    worst = 0.0
    for _ in range(steps):
        u = np.stack([rng.uniform(-0.5, 0.5, robots), rng.uniform(-0.25, 0.25, robots)], -1)
        xt = dyn.step(xt, u) + rng.multivariate_normal(np.zeros(4), dyn.Q, robots)
        z = sen.h(xt) + rng.normal(0, 0.1, (robots, 3)) * [1, 1, 0.3]
        z[:, 2] = wrap_angle(z[:, 2])
        x, P = ukf.step(x, P, u, z)
        for i, fp in enumerate(fps):
            fp.predict(u=u[i])
            fp.update(z[i], R=sen.overbounded_R(fp.x, ukf.m))
            worst = max(worst, np.abs(x[i] - fp.x).max(), np.abs(P[i] - fp.P).max())
    return float(worst)


def main() -> None:
    s = session()
    scenario = load_scenario()
    ekf_stack = scenario.build(s, ("dynamics", "sensor", "estimator"))
    ukf = scenario.with_component("estimator", "ukf").build(s, ("dynamics", "sensor", "estimator")).estimator
    print(f"filterpy agreement (50 rovers x 35 steps, max abs diff of x and P): {filterpy_agreement(ukf):.2e}")

    # gains: 1000 candidates x 35 steps (segment 25 + fail-safe 10)
    long = scenario.with_params("dynamics", segment_steps=25)
    stack = long.with_component("estimator", "ukf").build(s, ("dynamics", "sensor", "estimator"))
    ekf35 = long.build(s, ("dynamics", "sensor", "estimator")).estimator
    rng = np.random.default_rng(1)
    x0 = np.stack(
        [rng.uniform(-7, -5, 1000), rng.uniform(-1, 1, 1000), rng.uniform(-0.3, 0.3, 1000), rng.uniform(0, 0.5, 1000)],
        -1,
    )
    refs = make_references(stack.dynamics, x0, rng.uniform(-0.5, 0.5, (1000, 2)))
    assert refs.n_steps == 35
    est = stack.estimator
    for name, fn in [
        ("ukf.gains", lambda: est.gains(refs, est.P0)),
        ("ukf.gains + error_model", lambda: est.error_model(refs, *est.gains(refs, est.P0))),
        ("ekf.gains (compiled)", lambda: ekf35.gains(refs, ekf35.P0)),
    ]:
        fn()
        times = []
        for _ in range(5):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        print(
            f"{name}, 1000 candidates x 35 steps: best {min(times) * 1e3:.0f} ms, median "
            f"{np.median(times) * 1e3:.0f} ms"
        )

    # UKF vs EKF gains on the rover with the pose sensor
    L, P = est.gains(refs, est.P0)
    Le, Pe = ekf35.gains(refs, ekf35.P0)
    print(
        f"rover, 1000 references: max |L_ukf − L_ekf| = {np.abs(L - Le).max():.2e} (max |L| {np.abs(Le).max():.3f}),"
        f" max |P_ukf − P_ekf| = {np.abs(P - Pe).max():.2e} (max |P| {np.abs(Pe).max():.2e})"
    )
    ref = make_references(ekf_stack.dynamics, np.array([-5.0, 0.0, 0.0, 0.0]), np.array([0.2, 0.5]))
    L, P = ukf.gains(ref, ukf.P0)
    Le, Pe = ekf_stack.estimator.gains(ref, ekf_stack.estimator.P0)
    print(
        f"rover, DESIGN §6 reference: max |L_ukf − L_ekf| = {np.abs(L - Le).max():.2e}, "
        f"max |P_ukf − P_ekf| = {np.abs(P - Pe).max():.2e}"
    )
    em = ukf.error_model(ref, L, P)
    print(
        f"error model on that reference: spread max per state {em.spread.max(axis=0).round(4).tolist()}, "
        f"measurement_spread {em.measurement_spread.max(axis=0).round(4).tolist()}, weight {em.weight}"
    )


if __name__ == "__main__":
    main()
