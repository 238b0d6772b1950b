"""Algorithm 1: safeguard a learning-based planner segment by segment.

Per segment: ask the planner for a distribution; check its mode (with its fail-safe tail) by reachability;
if unsafe, check batches of samples until the budget (a candidate count — reproducible — or wall-clock
seconds) is spent, and take the safe sample closest to the mode; if none is safe, execute the previously
verified fail-safe and stop. The next segment starts from the reach set and EKF covariance at the chosen
segment's end. Any fault (planner exception, NaN parameters, a checker error, a budget overrun) ends in
the verified fail-safe and is reported: an unchecked reference is never returned.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .errors import InputError
from .interfaces import Reference
from .reach import ReachStart, initial_start, reach
from .references import make_references
from .safety import is_reach_safe

DISTANCES = ("parameter", "trajectory")


@dataclass(frozen=True)
class SafeguardConfig:
    """Budget and selection rule. ``max_candidates`` counts checked samples (mode excluded)."""

    max_candidates: int = 200
    batch_size: int = 100
    max_seconds: float | None = None
    distance: str = "parameter"
    linearization: str | None = None  # None: the scenario's [scenario] linearization

    def __post_init__(self) -> None:
        if self.distance not in DISTANCES:
            raise InputError(f"distance: expected one of {', '.join(DISTANCES)}, got {self.distance!r}")
        if self.max_candidates < 0 or self.batch_size < 1:
            raise InputError(
                f"budget: expected max_candidates >= 0 and batch_size >= 1, got {self.max_candidates}, {self.batch_size}"
            )
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise InputError(f"max_seconds: expected a positive number or None, got {self.max_seconds}")


@dataclass
class SegmentRecord:
    """What happened when planning one segment."""

    index: int
    choice: str  # "mode" | "sample" | "fail-safe"
    params: list[float] | None
    candidates_checked: int
    planning_time_s: float
    fault: str | None = None


@dataclass
class Plan:
    """An executed plan: the concatenated verified reference (segments + final tail) and its history."""

    reference: Reference
    segments: list[SegmentRecord]
    outcome: str  # "goal" | "fail-safe" | "max-segments"

    @property
    def fault_count(self) -> int:
        return sum(s.fault is not None for s in self.segments)

    @property
    def failsafe_used(self) -> bool:
        return self.outcome == "fail-safe"

    def summary(self) -> dict[str, Any]:
        times = [s.planning_time_s for s in self.segments]
        return {
            "outcome": self.outcome,
            "segments": len([s for s in self.segments if s.choice != "fail-safe"]),
            "failsafe_used": self.failsafe_used,
            "faults": [s.fault for s in self.segments if s.fault],
            "candidates_checked": int(sum(s.candidates_checked for s in self.segments)),
            "planning_time_per_segment_s": float(np.mean(times)) if times else 0.0,
            "choices": [s.choice for s in self.segments],
        }


class _Executed:
    """The executed reference as it grows: segment parts, the last verified tail, and whether the last
    segment ends in the goal. ``finish`` appends that tail (braking after the goal or the last segment, or
    the previous fail-safe when nothing new was verified)."""

    def __init__(self, x0: np.ndarray, n_u: int, goal: Any, position_dims: list[int]) -> None:
        self.xs, self.us = [x0[None, :]], []
        # Until a segment is verified the fail-safe is to stay at rest at the start: no extra steps.
        self.tail_x, self.tail_u = np.zeros((0, x0.shape[-1])), np.zeros((0, n_u))
        self.goal, self.pos_dims, self.steps = goal, position_dims, 0

    def append(self, ref: Reference) -> bool:
        """Add a verified segment; returns whether its end lies in the goal."""
        seg = ref.segment_end
        self.xs.append(ref.x[1 : seg + 1])
        self.us.append(ref.u[:seg])
        self.tail_x, self.tail_u = ref.x[seg + 1 :], ref.u[seg:]
        self.steps += seg
        return at_goal(self.goal, ref.x[seg, self.pos_dims])

    def finish(self, dt: float) -> Reference:
        x = np.concatenate(self.xs + [self.tail_x], axis=0)
        u = np.concatenate(self.us + [self.tail_u], axis=0)
        return Reference(x, u, dt, self.steps)


def _distance(kind: str, cands: Reference, cand_params: np.ndarray, mode_ref: Reference, mode_params: np.ndarray,
              pos_dims: list[int]) -> np.ndarray:
    if kind == "parameter":
        return np.linalg.norm(cand_params - mode_params, axis=-1)
    seg = mode_ref.segment_end
    d = cands.x[..., : seg + 1, pos_dims] - mode_ref.x[: seg + 1, pos_dims]
    return np.mean(np.linalg.norm(d, axis=-1), axis=-1)


def at_goal(goal: Any, position: np.ndarray) -> bool:
    """Whether ``position`` lies in the goal region (any obstacle-like region with ``contains``)."""
    return bool(goal.contains(position))


class Safeguard:
    """Algorithm 1 over a built scenario ``stack`` (dynamics, sensor, estimator, controller, set_type,
    collision_checker, planner)."""

    def __init__(self, stack: Any, config: SafeguardConfig | None = None, *, world: Any = None,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.stack = stack
        self.scenario = stack.scenario
        self.config = config or SafeguardConfig()
        self.world = self.scenario.world if world is None else world
        self.obstacles = tuple(self.world.obstacles)
        self.clock = clock
        self.linearization = self.config.linearization or self.scenario.linearization
        self.P0 = np.asarray(stack.estimator.P0, dtype=float)  # the estimator's validated initial covariance

    def warm_up(self) -> None:
        """Analyse one candidate from the world's start, untimed, so that reach's compiled kernels are loaded
        (compiled, on a fresh install: seconds) before the first timed segment. :meth:`plan` calls it; a robot
        calls it at start-up, before its first :meth:`plan_segment`. The collision checker is not called."""
        dyn = self.stack.dynamics
        ref = make_references(dyn, np.asarray(self.world.start, dtype=float)[None],
                              0.5 * (np.asarray(dyn.param_low) + np.asarray(dyn.param_high))[None])
        self._end_of(ref, initial_start(self.stack.set_type, self.P0, self.scenario.m, dyn.n_x))

    # -- one candidate batch -----------------------------------------------------------------------
    def check(self, refs: Reference, start: ReachStart, time_offset: int) -> np.ndarray:
        """Eqn (14) for a batch of references from ``start``: ``bool (batch)``."""
        s = self.stack
        res = reach(refs, s.dynamics, s.sensor, s.estimator, s.controller, s.set_type, self.scenario.m,
                    start=start, linearization=self.linearization)
        return is_reach_safe(res, s.collision_checker, self.obstacles, self.scenario.m,
                             footprint=self.world.footprint, time_offset=time_offset)

    def _end_of(self, ref: Reference, start: ReachStart) -> ReachStart:
        s = self.stack
        return reach(ref, s.dynamics, s.sensor, s.estimator, s.controller, s.set_type, self.scenario.m,
                     start=start, linearization=self.linearization).end

    def plan_segment(self, x_ref: np.ndarray, start: ReachStart, time_offset: int, rng: np.random.Generator
                     ) -> tuple[Reference | None, np.ndarray | None, str, int]:
        """Mode first, then sample batches. Returns ``(reference, params, choice, checked)``; reference is
        None when nothing verified safe. Raises on faults (the caller turns them into the fail-safe)."""
        s, cfg = self.stack, self.config
        t0 = self.clock()
        deadline = None if cfg.max_seconds is None else t0 + cfg.max_seconds
        dist = s.planner.propose(s.planner.observe(x_ref, self.obstacles))
        mode = np.asarray(dist.mode(), dtype=float)
        if not np.all(np.isfinite(mode)):
            raise InputError(f"planner returned non-finite mode parameters {mode.tolist()}")
        mode_ref = make_references(s.dynamics, x_ref, mode)
        safe = bool(self.check(mode_ref, start, time_offset))
        if deadline is not None and self.clock() > deadline:
            raise TimeoutError(f"budget overrun: checking the mode took longer than {cfg.max_seconds} s")
        if safe:
            return mode_ref, mode, "mode", 1
        checked = 1
        best: tuple[float, Reference, np.ndarray] | None = None
        drawn = 0
        while drawn < cfg.max_candidates:
            if deadline is not None and self.clock() >= deadline:
                break
            n = min(cfg.batch_size, cfg.max_candidates - drawn)
            params = np.asarray(dist.sample(rng, n), dtype=float)
            drawn += n
            if params.shape != (n, s.dynamics.n_params) or not np.all(np.isfinite(params)):
                raise InputError(f"planner samples: expected finite ({n}, {s.dynamics.n_params}), got {params.shape}")
            if np.any(params < dist.low - 1e-12) or np.any(params > dist.high + 1e-12):
                raise InputError("planner samples: outside the parameter limits")
            refs = make_references(s.dynamics, np.broadcast_to(x_ref, (n, x_ref.shape[-1])), params)
            ok = self.check(refs, start, time_offset)
            if deadline is not None and self.clock() > deadline:
                break  # this batch arrived too late: its results are discarded
            checked += n
            if np.any(ok):
                d = _distance(cfg.distance, refs, params, mode_ref, mode, list(s.dynamics.position_dims))
                d = np.where(ok, d, np.inf)
                i = int(np.argmin(d))
                if best is None or d[i] < best[0]:
                    best = (float(d[i]), refs[i], params[i])
        if best is None:
            return None, None, "fail-safe", checked
        return best[1], best[2], "sample", checked

    # -- the whole run ------------------------------------------------------------------------------
    def plan(self, rng: np.random.Generator, x0: np.ndarray | None = None) -> Plan:
        """Plan segment by segment from ``x0`` (default: the world's start) until goal or fail-safe."""
        s, sc = self.stack, self.scenario
        dyn = s.dynamics
        x_ref = np.asarray(self.world.start if x0 is None else x0, dtype=float)
        start = initial_start(s.set_type, self.P0, sc.m, dyn.n_x)
        executed = _Executed(x_ref, dyn.n_u, self.world.goal, list(dyn.position_dims))
        records: list[SegmentRecord] = []
        outcome = "max-segments"
        try:
            self.warm_up()
        except Exception:  # noqa: BLE001 - a broken stack faults in the first (timed, reported) segment instead
            pass
        for n in range(sc.max_segments):
            t0 = self.clock()
            fault = None
            try:
                ref, params, choice, checked = self.plan_segment(x_ref, start, executed.steps, rng)
            except Exception as exc:  # noqa: BLE001 - every fault must end in the verified fail-safe
                ref, params, choice, checked = None, None, "fail-safe", 0
                fault = f"{type(exc).__name__}: {exc}"
            records.append(SegmentRecord(n, choice, None if params is None else params.tolist(), checked,
                                         self.clock() - t0, fault))
            if ref is None:
                outcome = "fail-safe"
                break
            start = self._end_of(ref, start)
            x_ref = ref.x[ref.segment_end]
            if executed.append(ref):
                outcome = "goal"
                break
        return Plan(executed.finish(float(dyn.dt)), records, outcome)


def plan_direct(stack: Any, world: Any = None) -> Plan:
    """The planner alone: the mode of every segment, planned from the reference state, until the goal or
    ``max_segments``; then brake. No safety check (the baseline of Fig. 4)."""
    sc, dyn, planner = stack.scenario, stack.dynamics, stack.planner
    world = sc.world if world is None else world
    x_ref = np.asarray(world.start, dtype=float)
    executed = _Executed(x_ref, dyn.n_u, world.goal, list(dyn.position_dims))
    records: list[SegmentRecord] = []
    outcome = "max-segments"
    for n in range(sc.max_segments):
        t0 = time.perf_counter()
        mode = np.asarray(planner.propose(planner.observe(x_ref, world.obstacles)).mode(), dtype=float)
        ref = make_references(dyn, x_ref, mode)
        records.append(SegmentRecord(n, "mode", mode.tolist(), 0, time.perf_counter() - t0))
        x_ref = ref.x[ref.segment_end]
        if executed.append(ref):
            outcome = "goal"
            break
    return Plan(executed.finish(float(dyn.dt)), records, outcome)
