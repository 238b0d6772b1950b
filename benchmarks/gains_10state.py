"""Benchmark (not a test): the analysis gains and reach for a 10-state system with time-varying Jacobians.

A quadrotor-shaped model stands in for the contrib quadrotor (issue #14) until it lands: state
``[px, py, pz, vx, vy, vz, roll, pitch, yaw, T]`` (``T`` mass-normalized collective thrust), input
``[T_cmd, roll_cmd, pitch_cmd, yaw_cmd]``, ``dt = 0.1``, ``v+ = v + dt (T R(roll, pitch, yaw) e3 − g e3)``, attitude
and thrust follow their commands in one step (deadbeat first-order lag). Segments of 30 steps hold constant
commands (the four trajectory parameters: thrust offset, roll, pitch, yaw), the 15-step fail-safe tail brakes
through attitude commands and ends with the hover command, so every candidate's last reference point is the
same hover attitude (``--yaw-spread`` gives each candidate its own final yaw instead: distinct terminal
Jacobians). The sensor measures position and attitude (``n_z = 6``).

    PYTHONPATH=.:plugins:contrib/safeguard-quadrotor/src OPENBLAS_NUM_THREADS=1 \
        python benchmarks/gains_10state.py [--model quadrotor|like] [--batch 1000] [--repeats 9]

``--model quadrotor`` (default) uses the registered scenario ``quadrotor`` (the contrib quadrotor's dynamics,
``gnss-imu`` sensor, EKF ``P0``, LQR weights and set order; both horizons are timed); ``--model like`` the model
here with a linear position + attitude sensor. Prints medians (ms): LQR gains pointwise (per-point DARE; timed on
a subset and scaled, it takes seconds) and finite-horizon (a cold batch pays its terminal DAREs, a warm one finds them
remembered), EKF gains (compiled and the numpy form), and reach (single candidate and the batch).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time

import numpy as np

from safeguard_core.contract.checks import as_covariance
from safeguard_core.contract.kinds import Dynamics
from safeguard_core.contract.references import make_references
from safeguard_core.testing.systems import LinearSensor

G = 9.81


@functools.lru_cache(maxsize=1)
def _compiled_remainder():
    """:meth:`QuadrotorLike.remainder_bound` as a ``remainder_kernel`` (``params = [dt]``)."""
    from numba import njit

    from safeguard_core.analysis.kernels import REMAINDER_SIGNATURE

    @njit(REMAINDER_SIGNATURE, cache=True)
    def remainder(x, u, dx, du, params, out):  # noqa: ARG001
        for b in range(x.shape[0]):
            for r in range(2):
                da = dx[b, r, 6] + dx[b, r, 7] + dx[b, r, 8]
                Tb = abs(x[b, 9]) + dx[b, r, 9]
                v = 0.5 * params[0] * (3.0 * Tb * da * da + 4.0 * dx[b, r, 9] * da)
                for i in range(10):
                    out[b, r, i] = v if 3 <= i < 6 else 0.0

    return remainder


class QuadrotorLike(Dynamics):
    """The quadrotor-shaped benchmark model (see the module docstring)."""

    n_x, n_u, n_params = 10, 4, 4
    position_dims = (0, 1, 2)
    angle_dims = (6, 7, 8)
    remainder_dims = (6, 7, 8, 9)
    remainder_uses_du = False

    def __init__(
        self,
        dt: float = 0.1,
        segment_steps: int = 30,
        fail_safe_steps: int = 15,
        yaw_spread: bool = False,
        compiled: bool = True,
    ):
        self.dt = float(dt)
        self.compiled = compiled
        self.segment_steps, self.fail_safe_steps = segment_steps, fail_safe_steps
        self.Q = as_covariance("Q", [1e-6] * 3 + [1e-5] * 3 + [1e-6] * 3 + [1e-4], 10)
        self.param_low = np.array([-1.0, -0.3, -0.3, -0.5])
        self.param_high = np.array([1.0, 0.3, 0.3, 0.5])
        self.yaw_spread = yaw_spread

    @staticmethod
    def _thrust_dir(x):
        r, p, y = x[..., 6], x[..., 7], x[..., 8]
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        a = np.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], -1)
        da = np.stack(
            [  # da[..., i, j] = d a_i / d angle_j
                np.stack([-cy * sp * sr + sy * cr, cy * cp * cr, -sy * sp * cr + cy * sr], -1),
                np.stack([-sy * sp * sr - cy * cr, sy * cp * cr, cy * sp * cr + sy * sr], -1),
                np.stack([-cp * sr, -sp * cr, np.zeros_like(r)], -1),
            ],
            -2,
        )
        return a, da

    def step(self, x, u):
        x, u = np.asarray(x, float), np.asarray(u, float)
        a, _ = self._thrust_dir(x)
        out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (10,)))
        out[..., :3] = x[..., :3] + self.dt * x[..., 3:6]
        out[..., 3:6] = x[..., 3:6] + self.dt * (x[..., 9:10] * a - np.array([0.0, 0.0, G]))
        out[..., 6:9] = u[..., 1:4]
        out[..., 9] = u[..., 0]
        return out

    def jacobians(self, x, u):
        x = np.asarray(x, float)
        shape = np.broadcast_shapes(x.shape[:-1], np.shape(u)[:-1])
        a, da = self._thrust_dir(x)
        A = np.zeros(shape + (10, 10))
        A[..., range(6), range(6)] = 1.0
        A[..., range(3), range(3, 6)] = self.dt
        A[..., 3:6, 6:9] = self.dt * x[..., 9, None, None] * da
        A[..., 3:6, 9] = self.dt * a
        B = np.zeros(shape + (10, 4))
        B[..., 9, 0] = 1.0
        B[..., 6, 1] = B[..., 7, 2] = B[..., 8, 3] = 1.0
        return A, B

    @property
    def remainder_kernel(self):
        return (_compiled_remainder(), np.array([self.dt])) if self.compiled else None

    def remainder_bound(self, x, u, dx, du):  # crude (|second derivatives of T·a| <= T̄·3 and 2): for timing only
        x, dx = np.asarray(x, float), np.asarray(dx, float)
        da = dx[..., 6] + dx[..., 7] + dx[..., 8]
        Tb = np.abs(x[..., 9]) + dx[..., 9]
        r = 0.5 * self.dt * (3.0 * Tb * da * da + 4.0 * dx[..., 9] * da)
        out = np.zeros(np.broadcast_shapes(x.shape, dx.shape))
        out[..., 3:6] = r[..., None]
        return out

    def _roll(self, x0, cmd_fn, steps):
        xs, us = [x0], []
        for k in range(steps):
            u = cmd_fn(xs[-1], k)
            us.append(u)
            xs.append(self.step(xs[-1], u))
        return np.stack(xs, -2), np.stack(us, -2)

    def segment(self, x0, params):
        x0, params = np.asarray(x0, float), np.asarray(params, float)
        shape = np.broadcast_shapes(x0.shape[:-1], params.shape[:-1])
        x0, params = np.broadcast_to(x0, shape + (10,)), np.broadcast_to(params, shape + (4,))

        def cmd(x, k):
            u = np.empty(shape + (4,))
            u[..., 0] = G / (np.cos(params[..., 1]) * np.cos(params[..., 2])) + params[..., 0]
            u[..., 1:] = params[..., 1:]
            return u

        return self._roll(x0, cmd, self.segment_steps)

    def fail_safe(self, x_end):
        x_end = np.asarray(x_end, float)
        steps = self.fail_safe_steps
        yaw_end = x_end[..., 8] if self.yaw_spread else np.zeros(x_end.shape[:-1])

        def cmd(x, k):
            u = np.empty(x.shape[:-1] + (4,))
            if k == steps - 1:  # the hover command: the last state is the same hover attitude
                u[..., 0], u[..., 1], u[..., 2], u[..., 3] = G, 0.0, 0.0, yaw_end
                return u
            acc = np.clip(-x[..., 3:6] / 0.5, -3.0, 3.0)  # brake (body-frame tilt from the world acceleration)
            acc[..., 2] += G
            u[..., 0] = np.linalg.norm(acc, axis=-1)
            cy, sy = np.cos(x[..., 8]), np.sin(x[..., 8])
            ax, ay = cy * acc[..., 0] + sy * acc[..., 1], -sy * acc[..., 0] + cy * acc[..., 1]
            u[..., 1] = np.arcsin(np.clip(-ay / u[..., 0], -0.5, 0.5))
            u[..., 2] = np.arctan2(ax, acc[..., 2])
            u[..., 3] = x[..., 8] + (yaw_end - x[..., 8]) / (steps - 1 - k)
            return u

        return self._roll(x_end, cmd, steps)


def build(batch: int, model: str = "quadrotor", yaw_spread: bool = False, seed: int = 0, compiled: bool = True):
    """The components and references: ``model = "quadrotor"`` (the registered scenario ``quadrotor``'s dynamics,
    sensor, EKF ``P0``, LQR weights and set type) or ``"like"`` (the model above)."""
    from safeguard_reference.ekf import EKF
    from safeguard_reference.lqr import LQR
    from safeguard_reference.sets import ProbZonotopeType

    if model == "quadrotor":  # the registered scenario 'quadrotor' (contrib/safeguard-quadrotor installed)
        from safeguard_core import Session
        from safeguard_core.scenarios.files import resolve_scenario

        session = Session()
        scenario = resolve_scenario("quadrotor", session=session)
        stack = scenario.build(session, kinds=("dynamics", "sensor", "estimator", "controller", "set_type"))
        dyn, sen, set_type = stack.dynamics, stack.sensor, stack.set_type
        P0, Q, R = stack.estimator.P0, stack.controller.Q, stack.controller.R
        x0 = np.asarray(scenario.world.start, dtype=float)
    else:
        dyn = QuadrotorLike(yaw_spread=yaw_spread, compiled=compiled)
        C = np.zeros((6, 10))
        C[0:3, 0:3] = np.eye(3)  # position
        C[3:6, 6:9] = np.eye(3)  # attitude
        sen = LinearSensor(C, [1e-2] * 3 + [1e-5] * 3, [0.05] * 3 + [0.002] * 3)
        P0 = [1e-4] * 3 + [1e-4] * 3 + [1e-6] * 3 + [1e-4]
        Q, R = [1.0] * 3 + [0.5] * 3 + [0.2] * 3 + [0.1], [1.0, 2.0, 2.0, 2.0]
        set_type = ProbZonotopeType()
        x0 = np.zeros(10)
        x0[9] = G
    ekf = EKF(P0=P0, dynamics=dyn, sensor=sen)
    lqr_point = LQR(Q=Q, R=R, dynamics=dyn)
    lqr_finite = LQR(Q=Q, R=R, dynamics=dyn, horizon="finite")
    rng = np.random.default_rng(seed)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
    many = make_references(dyn, np.broadcast_to(x0, (batch, 10)), params)
    one = make_references(dyn, x0, params[0])
    return dyn, sen, ekf, lqr_point, lqr_finite, set_type, one, many


def timed(fn, repeats: int) -> tuple[float, float]:
    """Median wall-clock and median process-CPU milliseconds of ``repeats`` calls after one warm-up call (CPU time
    sums the kernels' threads; it is far less sensitive than wall time to other load on a shared machine)."""
    fn()
    wall, cpu = [], []
    for _ in range(max(1, repeats)):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=["quadrotor", "like"], default="quadrotor")
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--pointwise-subset", type=int, default=25, help="candidates the per-point DARE is timed on")
    ap.add_argument("--yaw-spread", action="store_true", help="(like) a distinct final yaw per candidate")
    args = ap.parse_args()
    from safeguard_core.analysis.reach import reach
    from safeguard_core.analysis.threads import thread_count

    dyn, sen, ekf, lqr_point, lqr_finite, st, one, many = build(args.batch, args.model, args.yaw_spread)
    sub = many[: args.pointwise_subset]
    r = args.repeats
    A_end, B_end = dyn.jacobians(many.x[:, -1], many.u[:, -1])
    from safeguard_reference.lqr import terminal_pair

    raw = np.concatenate([A_end.reshape(args.batch, -1), B_end.reshape(args.batch, -1)], 1)
    out = {
        "model": args.model,
        "batch": args.batch,
        "steps": int(many.n_steps),
        "threads": thread_count(),
        "distinct_terminal_pairs": int(len(np.unique(raw, axis=0))),
        "distinct_terminal_pairs_rounded": int(len(np.unique(terminal_pair(A_end, B_end), axis=0))),
    }

    def cold():  # a fresh controller's first batch: every distinct terminal pair costs its DARE
        lqr_finite._dare_cache.clear()
        return lqr_finite.gains(many)

    scale = args.batch / len(sub.x)
    w, c = timed(lambda: lqr_point.gains(sub), max(1, r // 3))
    rows = {"lqr_pointwise_batch (scaled from the subset)": (w * scale, c * scale)}
    rows["lqr_pointwise_one"] = timed(lambda: lqr_point.gains(one), r)
    rows["lqr_finite_batch_cold"] = timed(cold, r)
    rows["lqr_finite_batch_warm"] = timed(lambda: lqr_finite.gains(many), r)
    rows["lqr_finite_one_warm"] = timed(lambda: lqr_finite.gains(one), r * 5)
    rows["jacobians_batch (one evaluation along the references)"] = timed(
        lambda: dyn.jacobians(many.x[..., :-1, :], many.u), r
    )
    rows["ekf_batch"] = timed(lambda: ekf.gains(many, ekf.P0), r)
    rows["ekf_numpy_batch (gains_generic)"] = timed(lambda: ekf.gains_generic(many, ekf.P0), max(1, r // 3))
    rows["ekf_one"] = timed(lambda: ekf.gains(one, ekf.P0), r * 5)
    args_f = (dyn, sen, ekf, lqr_finite, st, 3.0)
    args_p = (dyn, sen, ekf, lqr_point, st, 3.0)
    rows["reach_pointwise_one"] = timed(lambda: reach(one, *args_p, P0=ekf.P0), r * 3)
    rows["reach_finite_one"] = timed(lambda: reach(one, *args_f, P0=ekf.P0), r * 5)
    rows["reach_finite_batch"] = timed(lambda: reach(many, *args_f, P0=ekf.P0), r)
    out["ms_wall_median"] = {k: round(a, 3) for k, (a, _) in rows.items()}
    out["ms_cpu_median"] = {k: round(b, 3) for k, (_, b) in rows.items()}
    out["reach_finite_ms_per_candidate_wall"] = rows["reach_finite_batch"][0] / args.batch
    out["load_average_1min"] = os.getloadavg()[0]
    c, G, S = reach(one, *args_f, P0=ekf.P0).position.parts()
    out["position_3sigma_radius_end_m"] = float(np.max(np.abs(G[-1]).sum(-1) + 3 * np.sqrt(np.diag(S[-1]))))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
