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
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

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
    fault_count: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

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


def _concat(parts_x: list[np.ndarray], parts_u: list[np.ndarray], dt: float, segment_end: int) -> Reference:
    x = np.concatenate([parts_x[0]] + [p[1:] for p in parts_x[1:]], axis=0)
    u = np.concatenate(parts_u, axis=0) if parts_u else np.zeros((0, 0))
    return Reference(x, u, dt, segment_end)


def _distance(kind: str, cands: Reference, cand_params: np.ndarray, mode_ref: Reference, mode_params: np.ndarray,
              pos_dims: list[int]) -> np.ndarray:
    if kind == "parameter":
        return np.linalg.norm(cand_params - mode_params, axis=-1)
    seg = mode_ref.segment_end
    d = cands.x[..., : seg + 1, pos_dims] - mode_ref.x[: seg + 1, pos_dims]
    return np.mean(np.linalg.norm(d, axis=-1), axis=-1)


def at_goal(goal: Any, position: np.ndarray) -> bool:
    return bool(np.all(np.abs(position - goal.center) <= goal.half_sizes))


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
        P0 = np.asarray(stack.estimator.P0 if hasattr(stack.estimator, "P0") else self.scenario.params("estimator")["P0"])
        self.P0 = P0 if P0.ndim == 2 else np.diag(P0)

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
        xs: list[np.ndarray] = [x_ref[None, :]]
        us: list[np.ndarray] = []
        tail_x = x_ref[None, :]  # verified fail-safe so far: stay at the start (the rover starts at rest)
        tail_u = np.zeros((0, dyn.n_u))
        records: list[SegmentRecord] = []
        pos_dims = list(dyn.position_dims)
        steps = 0
        outcome = "max-segments"
        for n in range(sc.max_segments):
            t0 = self.clock()
            fault = None
            try:
                ref, params, choice, checked = self.plan_segment(x_ref, start, steps, rng)
            except Exception as exc:  # noqa: BLE001 - every fault must end in the verified fail-safe
                ref, params, choice, checked = None, None, "fail-safe", 0
                fault = f"{type(exc).__name__}: {exc}"
            records.append(SegmentRecord(n, choice, None if params is None else params.tolist(), checked,
                                         self.clock() - t0, fault))
            if ref is None:
                outcome = "fail-safe"
                break
            seg = ref.segment_end
            xs.append(ref.x[: seg + 1])
            us.append(ref.u[:seg])
            tail_x, tail_u = ref.x[seg:], ref.u[seg:]
            start = self._end_of(ref, start)
            steps += seg
            x_ref = ref.x[seg]
            if at_goal(self.world.goal, x_ref[pos_dims]):
                outcome = "goal"
                break
        # Execute the last verified tail: braking after the goal / last segment, or the previous fail-safe.
        xs.append(tail_x)
        us.append(tail_u)
        reference = _concat(xs, us, float(dyn.dt), steps)
        return Plan(reference, records, outcome, sum(r.fault is not None for r in records))


def plan_direct(stack: Any, world: Any = None) -> Plan:
    """The planner alone: the mode of every segment, planned from the reference state, until the goal or
    ``max_segments``; then brake. No safety check (the baseline of Fig. 4)."""
    sc, dyn, planner = stack.scenario, stack.dynamics, stack.planner
    world = sc.world if world is None else world
    x_ref = np.asarray(world.start, dtype=float)
    xs, us, records = [x_ref[None, :]], [], []
    steps, outcome = 0, "max-segments"
    tail_x, tail_u = x_ref[None, :], np.zeros((0, dyn.n_u))
    for n in range(sc.max_segments):
        t0 = time.perf_counter()
        mode = np.asarray(planner.propose(planner.observe(x_ref, world.obstacles)).mode(), dtype=float)
        ref = make_references(dyn, x_ref, mode)
        records.append(SegmentRecord(n, "mode", mode.tolist(), 0, time.perf_counter() - t0))
        seg = ref.segment_end
        xs.append(ref.x[: seg + 1])
        us.append(ref.u[:seg])
        tail_x, tail_u = ref.x[seg:], ref.u[seg:]
        steps += seg
        x_ref = ref.x[seg]
        if at_goal(world.goal, x_ref[list(dyn.position_dims)]):
            outcome = "goal"
            break
    xs.append(tail_x)
    us.append(tail_u)
    return Plan(_concat(xs, us, float(dyn.dt), steps), records, outcome)
