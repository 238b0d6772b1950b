"""A third-party plugin that misbehaves on purpose (tests/test_faults.py): a planner and a collision checker
whose answers turn into a chosen fault from a chosen segment on, and the task ``faulty-state`` its scenarios use
(the observation is the reference state; one fixed world). Installed as its own distribution, so
``safeguard run`` meets the faults exactly as it would meet a buggy plugin of a user."""

import numpy as np

from safeguard_core import Session, hookimpl
from safeguard_core.contract.kinds import RUNNING, CollisionChecker, Planner, Task, TrajectoryDistribution


class _Dist(TrajectoryDistribution):
    def __init__(self, low, high, mode, samples):
        super().__init__(low, high)
        self._mode, self._samples = mode, samples

    def mode(self):
        return self._mode

    def sample(self, rng, n):
        return self._samples(rng, n)


class FaultyPlanner(Planner):
    """Straight ahead (k_omega = 0, k_v = 0.5); ``fault`` once the reference state's x exceeds ``after_x``
    (a condition on the state, not on a call count, so the planner alone and the safeguard meet it alike)."""

    def __init__(self, fault: str = "raise", after_x: float = -5.0, *, dynamics):
        self.fault, self.after_x = fault, float(after_x)
        self.low, self.high = np.asarray(dynamics.param_low), np.asarray(dynamics.param_high)

    def propose(self, observation):
        bad = observation[0] > self.after_x
        if bad and self.fault == "raise":
            raise RuntimeError("policy exploded")
        mode = {"nan": [np.nan, 0.5], "kv": [0.0, 5.0], "shape": [[[0.0, 0.5]]]}.get(self.fault) if bad else None
        return _Dist(
            self.low,
            self.high,
            np.array([0.0, 0.5]) if mode is None else np.array(mode),
            lambda rng, n: rng.uniform(self.low, self.high, (n, self.low.size)),
        )


class FaultyChecker(CollisionChecker):
    """The exact checker, except that its answers for sample batches (not for single references) are NaN."""

    def __init__(self):
        self.inner = Session().build("collision_checker", "exact", {})

    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        free = self.inner.disjoint(sets, obstacles, m, time_indices=time_indices, footprint=footprint)
        return free if free.ndim == 1 else np.full(free.shape, np.nan)


class StateTask(Task):
    """Observation = the reference state (any world); ``sample`` repeats the scenario's world."""

    def __init__(self, *, world, dynamics):
        self.world, self.observation_dim = world, int(dynamics.n_x)

    def sample(self, rng, n):
        return [self.world] * int(n)

    def observe(self, world, x_ref):
        return np.array(x_ref, float)

    def evaluate_segment(self, worlds, x_start, xs):
        return np.zeros(len(worlds)), np.full(len(worlds), RUNNING)


@hookimpl
def safeguard_register_tasks(register):
    register("faulty-state", StateTask)


@hookimpl
def safeguard_register_planners(register):
    register("faulty", FaultyPlanner)


@hookimpl
def safeguard_register_collision_checkers(register):
    register("nan-for-batches", FaultyChecker)
