"""Algorithm 1: safeguard a learning-based planner segment by segment.

Per segment: ask the planner for a distribution; check its mode (with its fail-safe tail) by reachability;
if unsafe, check batches of samples until the budget (a candidate count — reproducible — or wall-clock
seconds) is spent, and take the safe sample closest to the mode; if none is safe, execute the previously
verified fail-safe and stop. The next segment starts from the reach set and EKF covariance at the chosen
segment's end. Any fault (planner exception, NaN parameters, a checker error, a budget overrun) ends in
the verified fail-safe and is reported: an unchecked reference is never returned.

Every plugin's answer is untrusted input. The mode must be a finite ``(n_params,)`` vector and samples a
finite ``(n, n_params)`` array, both inside the dynamics' ``param_low/high``; references must start at the
reference state and be finite; the checker must answer a boolean array of the batch shape (``safety``); the
analysis state carried to the next segment (``ReachStart``: the set and the estimator covariance) must be
finite and a covariance. Anything else is a fault. Everything after the planner call — checking, choosing,
the end set of the chosen segment, the goal test — runs under the fault handler, and the executed plan only
grows by a segment once all of it succeeded.

``max_seconds`` bounds the time :meth:`Safeguard.plan_segment` takes to *answer*: with a budget, each segment
is planned in a worker thread that is abandoned (its late answer discarded, the fail-safe taken) when the
budget runs out, so a planner that hangs cannot block :meth:`Safeguard.plan`. It cannot *stop* that thread:
abandoned work runs on until it returns (it stops drawing samples at its next budget check), and code that
holds the GIL without releasing it (a C extension in a tight loop) blocks the whole process. For hard
real-time guarantees run the safeguard in its own process under a robot-side watchdog (docs/user-guide.md).
"""

from __future__ import annotations

import copy
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from ..analysis.certificate import Certificate, SetSpan, analysis_claim, fingerprint
from ..analysis.intervals import interval_sets, step_levels
from ..analysis.reach import ReachResult, ReachStart, chord_dims_of, initial_start, reach_with_stack
from ..analysis.risk import M_CAP, RISK_LEVEL, certified_levels, step_risk, with_rest_level
from ..analysis.safety import can_select, finite_sets, is_reach_safe, select
from ..contract.checks import check_covariance, readonly_copy
from ..contract.errors import InputError, PluginError, describe_exception
from ..contract.kinds import ProbabilisticSet, Reference
from ..contract.references import check_at_rest, check_consistent, check_world, make_references
from ..contract.world import Moving, MovingObstacle, bound_obstacles
from .sampling import RandomSampler

#: Candidates per reach call in :meth:`Safeguard.check`: large enough that the compiled kernels' threads have
#: full blocks, small enough that a batch of any size stays at about 100 MB of working memory (rover).
CHECK_CHUNK = 2048
#: Working memory one chunk of :meth:`Safeguard.check` may claim by ``reach_bytes``' estimate: long candidates
#: (``segment_steps = 5000``) are checked in smaller chunks instead of exhausting the machine.
CHECK_MEMORY = 2**30


def reach_bytes(n_steps: int, n_x: int, n_u: int, n_z: int, n_pos: int, n_generators: int) -> int:
    """Estimated peak bytes of one candidate's analysis (reach and the check) over ``n_steps`` steps: the recorded
    position sets (centre, ``n_generators`` generators, covariance per step) and the per-step loop matrices (Φ, the
    noise covariance, the gains, Jacobians and covariances), with a factor 2 for temporaries (the rover measured
    about 50 KB for 26 steps; this gives 100 KB)."""
    d = 2 * n_x
    per_step = n_pos * (n_generators + 1 + n_pos) + 2 * d * d + n_x * (3 * n_x + 2 * n_u + 2 * n_z) + d * n_z
    return 16 * (n_steps + 1) * per_step


#: How Algorithm 1 measures a candidate's distance to the planner's mode (``[safeguard] distance``).
DISTANCES = ("parameter", "trajectory")


@dataclass(frozen=True)
class SafeguardConfig:
    """Budget and selection rule. ``max_candidates`` counts checked samples (mode excluded)."""

    max_candidates: int = 200
    batch_size: int = 100
    max_seconds: float | None = None
    distance: str = "parameter"
    linearization: str | None = None  # None: the scenario's [scenario] linearization
    max_risk: float | None = None  # accept only candidates whose plan bound (risk.py, tail included) stays <= it
    continuous: bool | None = None  # None: the scenario's [safeguard] continuous (check time-interval sets)

    def __post_init__(self) -> None:
        if self.distance not in DISTANCES:
            raise InputError(f"distance: expected one of {', '.join(DISTANCES)}, got {self.distance!r}")
        for name, low in (("max_candidates", 0), ("batch_size", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise InputError(f"{name}: expected an integer >= {low}, got {v!r}")
        v = self.max_risk
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not 0 < v <= 1):
            raise InputError(f"max_risk: expected a collision-probability bound in (0, 1] or None, got {v!r}")
        if self.max_seconds is not None:
            v = self.max_seconds
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not 0 < v <= threading.TIMEOUT_MAX:
                raise InputError(
                    f"max_seconds: expected a number in (0, {threading.TIMEOUT_MAX:.3g}] or None, got {v!r}"
                )

    @classmethod
    def from_scenario(cls, scenario: Any, **overrides: Any) -> "SafeguardConfig":
        """The budget of the scenario's ``[safeguard]`` section; ``overrides`` that are not None win (command-line
        options such as ``--candidates``)."""
        sg = scenario.safeguard
        values = {key: sg[key] for key in ("max_candidates", "batch_size", "max_seconds", "distance")}
        values["max_risk"] = sg.get("max_risk")
        values["continuous"] = sg.get("continuous")
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)


@dataclass
class SegmentRecord:
    """What happened when planning one segment."""

    index: int
    choice: str  # "mode" | "sample" | "fail-safe" | "fault" (the planner alone: its planner faulted)
    params: list[float] | None
    candidates_checked: int
    planning_time_s: float
    fault: str | None = None
    note: str | None = None  # why nothing was verified safe, when a plugin can tell (Sensor.reference_notes)


@dataclass
class Plan:
    """An executed plan: the concatenated reference (segments + final tail), the gain schedule that runs with it,
    its history and, when the safeguard planned it, its :class:`~safeguard_core.analysis.certificate.Certificate`.

    ``gains (N, n_u, n_x)``: each segment's part of its candidate's gains (the candidate = segment + its own tail,
    as Algorithm 1 verified it), then the final tail's part of the last candidate's. Rollouts, the robot and
    ``safeguard verify`` run exactly these; nobody asks the controller for the whole plan's gains."""

    reference: Reference
    segments: list[SegmentRecord]
    outcome: str  # "goal" | "fail-safe" | "max-segments" | "fault" (the planner alone only)
    gains: np.ndarray | None = None
    certificate: Certificate | None = None  # None: the planner alone (nothing was verified)

    @property
    def failsafe_used(self) -> bool:
        return self.outcome == "fail-safe"

    def summary(self) -> dict[str, Any]:
        times = [s.planning_time_s for s in self.segments]
        return {
            "outcome": self.outcome,
            "segments": len([s for s in self.segments if s.choice in ("mode", "sample")]),
            "failsafe_used": self.failsafe_used,
            "faults": [s.fault for s in self.segments if s.fault],
            "notes": [s.note for s in self.segments if s.note],
            "candidates_checked": int(sum(s.candidates_checked for s in self.segments)),
            "planning_time_per_segment_s": float(np.mean(times)) if times else 0.0,
            "choices": [s.choice for s in self.segments],
        }


class _Executed:
    """The executed plan as it grows: segment parts (states, inputs, gains, verified sets and levels), the last
    verified tail, and the step count. ``finish`` appends that tail (braking after the goal or the last segment, or
    the previous fail-safe when nothing new was verified). ``append`` cannot fail: it is called only with what was
    already checked (private read-only arrays no plugin holds)."""

    def __init__(self, x0: np.ndarray, n_u: int) -> None:
        n_x = x0.shape[-1]
        self.xs: list[np.ndarray] = [x0[None, :]]
        self.us: list[np.ndarray] = []
        self.Ks: list[np.ndarray] = []
        self.spans: list[SetSpan] = []
        self.levels: list[np.ndarray | None] = []
        self.chosen: list[tuple[Reference, np.ndarray]] = []  # each verified candidate and its gains, in order
        self.segment_of: list[np.ndarray] = []
        self.chords: list[np.ndarray] = []  # the executed intervals' chord deviations, per segment (continuous)
        self.tail_chord: np.ndarray | None = np.zeros(0)
        # Until a segment is verified the fail-safe is to stay at rest at the start: no extra steps.
        self.tail_x, self.tail_u = np.zeros((0, n_x)), np.zeros((0, n_u))
        self.tail_K = np.zeros((0, n_u, n_x))
        self.tail_span: SetSpan | None = None
        self.tail_levels: np.ndarray | None = np.zeros(0)
        self.steps = 0
        self.n_segments = 0

    def append(
        self,
        ref: Reference,
        K: np.ndarray | None = None,
        sets: ProbabilisticSet | None = None,
        levels: np.ndarray | None = None,
        chord: np.ndarray | None = None,
    ) -> None:
        """Add a checked segment; with ``K`` and ``sets`` (the verified candidate's gains and level-m position sets)
        their executed parts too, and its certified ``levels`` (one per step of the candidate) when planning
        computed them (under ``max_risk``; else ``Safeguard._certificate`` does, from ``chosen``)."""
        seg = ref.segment_end
        first = 0 if self.steps == 0 and not self.us else 1  # the first segment brings its step 0 too
        self.xs.append(ref.x[1 : seg + 1])
        self.us.append(ref.u[:seg])
        self.tail_x, self.tail_u = ref.x[seg + 1 :], ref.u[seg:]
        if K is not None:
            self.Ks.append(K[:seg])
            self.tail_K = K[seg:]
            self.chosen.append((ref, K))
        if sets is not None:
            local = np.arange(first, seg + 1)
            tail = np.arange(seg + 1, ref.n_steps + 1)
            self.spans.append(SetSpan(sets, local, self.steps))
            self.levels.append(None if levels is None else levels[local])
            self.segment_of.append(np.full(local.size, self.n_segments))
            self.tail_span = SetSpan(sets, tail, self.steps)
            self.tail_levels = None if levels is None else levels[tail]
            if chord is None:
                self.tail_chord = None
            else:  # intervals 0..seg−1 run in this segment (the first starts at the previous segment's end)
                self.chords.append(chord[:seg])
                self.tail_chord = chord[seg:]
        self.steps += seg
        self.n_segments += 1

    def finish(self, dt: float) -> tuple[Reference, np.ndarray]:
        """The executed reference and its gain schedule (read-only)."""
        x = np.concatenate(self.xs + [self.tail_x], axis=0)
        u = np.concatenate(self.us + [self.tail_u], axis=0)
        K = np.concatenate(self.Ks + [self.tail_K], axis=0)
        for a in (x, u, K):
            a.setflags(write=False)
        return Reference(x, u, dt, self.steps), K

    def executed_chord(self) -> np.ndarray | None:
        """The chord deviations of every executed interval ``(T,)`` (continuous mode; else None)."""
        if self.tail_chord is None or not self.chords:
            return None
        out = np.concatenate(self.chords + [self.tail_chord])
        out.setflags(write=False)
        return out

    def certified(
        self,
        levels_of: Callable[[list[tuple[Any, np.ndarray, int]]], np.ndarray],
        chain: Callable[[list[tuple[Reference, np.ndarray]]], list[Any]],
        recompute: bool = False,
    ) -> tuple[tuple[SetSpan, ...], np.ndarray, np.ndarray] | None:
        """``(spans, levels, segment_of_step)`` over every executed step, or None when no segment was verified.
        Levels planning did not compute (no ``max_risk``; or ``recompute``: continuous mode, where a segment boundary's
        level also depends on the next segment's first interval) come from ``levels_of([(wide, local, offset), ...])``
        on the risk analysis of each verified candidate, which ``chain(chosen)`` computes in order."""
        if not self.spans or self.tail_span is None:
            return None
        tail = self.tail_span
        spans = tuple(self.spans) + ((tail,) if tail.local.size else ())
        if self.tail_levels is not None and not recompute:  # computed while planning (max_risk): every segment's are
            parts = [lv for lv in self.levels if lv is not None] + [self.tail_levels]
        else:
            wide = chain(self.chosen)
            pieces = [(w, span.local, span.offset) for w, span in zip(wide, self.spans)]
            parts = [levels_of(pieces + [(wide[-1], tail.local, tail.offset)])]
        seg_of = np.concatenate(self.segment_of + [np.full(tail.local.size, self.n_segments - 1)])
        return spans, np.concatenate(parts), seg_of


def _distance(
    kind: str,
    cands: Reference,
    cand_params: np.ndarray,
    mode_ref: Reference,
    mode_params: np.ndarray,
    pos_dims: list[int],
) -> np.ndarray:
    if kind == "parameter":
        return np.linalg.norm(cand_params - mode_params, axis=-1)
    seg = mode_ref.segment_end
    d = cands.x[..., : seg + 1, pos_dims] - mode_ref.x[: seg + 1, pos_dims]
    return np.mean(np.linalg.norm(d, axis=-1), axis=-1)


def checked_params(dynamics: Any, value: Any, shape: tuple[int, ...], who: str) -> np.ndarray:
    """A planner's parameters as a fresh float64 array of exactly ``shape``, finite and inside the dynamics'
    ``[param_low, param_high]``; anything else raises :class:`~safeguard_core.contract.errors.PluginError` (a planner
    fault)."""
    try:
        arr = np.array(value, dtype=float)  # a copy: a planner cannot change them after the check
    except (TypeError, ValueError):
        raise PluginError(f"{who}: expected numbers of shape {shape}, got {type(value).__name__}") from None
    if arr.shape != shape:
        raise PluginError(f"{who}: expected shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PluginError(
            f"{who}: expected finite numbers, got {np.round(arr, 6).tolist() if arr.size <= 8 else 'NaN or infinity'}"
        )
    low, high = np.asarray(dynamics.param_low, dtype=float), np.asarray(dynamics.param_high, dtype=float)
    tol = 1e-9 * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
    bad = (arr < low - tol) | (arr > high + tol)
    if np.any(bad):
        worst = arr[int(np.argmax(np.any(bad, axis=-1)))] if arr.ndim > 1 else arr  # the first bad row
        raise PluginError(
            f"{who}: expected values within the dynamics' limits [{low.tolist()}, {high.tolist()}], "
            f"got {np.round(worst, 6).tolist()}"
        )
    return arr


def _check_references(dynamics: Any, refs: Reference, x_ref: np.ndarray) -> None:
    """References built by the dynamics plugin must be finite and start at the reference state ``x_ref``
    (the deviation sets are relative to them); anything else raises
    :class:`~safeguard_core.contract.errors.PluginError`."""
    who = f"{type(dynamics).__name__}.segment/fail_safe"
    if not (np.all(np.isfinite(refs.x)) and np.all(np.isfinite(refs.u))):
        raise PluginError(f"{who}: expected finite references, got NaN or infinity")
    gap = np.abs(dynamics.difference(refs.x[..., 0, :], x_ref))
    if not np.all(gap <= 1e-9 * np.maximum(1.0, np.abs(x_ref))):
        raise PluginError(
            f"{who}: expected references starting at the reference state "
            f"{np.round(x_ref, 6).tolist()}, got a start off by {float(np.max(gap)):.3g}"
        )


def checked_goal(task: Any, world: Any, position: np.ndarray) -> bool:
    """The task's goal test for one position, which must answer a boolean (``bool(nan)`` would be True)."""
    ans = task.at_goal(world, readonly_copy(position))
    if isinstance(ans, (bool, np.bool_)) or (type(ans) is np.ndarray and ans.shape == () and ans.dtype == np.bool_):
        return bool(ans)
    raise PluginError(
        f"{type(task).__name__}.at_goal: expected a boolean for one position, got "
        f"{type(ans).__name__}{'' if not isinstance(ans, np.ndarray) else ' of shape ' + str(ans.shape)}"
    )


def _private(ref: Reference) -> Reference:
    """The chosen reference as private read-only arrays, taken when it was chosen: what is executed. No plugin ever
    receives these arrays (``_handout`` gives plugins copies), so none can change them afterwards."""
    return Reference(readonly_copy(ref.x), readonly_copy(ref.u), ref.dt, ref.segment_end)


_handout = _private  # a fresh read-only copy for the plugins: a plugin that writes into it changes only its copy


def _check_unchanged(handed: Reference, private: Reference) -> None:
    """A plugin that changed the copy of the reference it was handed (``setflags(write=True)`` and a write) is a
    fault: the analysis it took part in may have seen other states than the ones executed."""
    if not (np.array_equal(handed.x, private.x) and np.array_equal(handed.u, private.u)):
        raise PluginError(
            "a plugin changed the reference it was handed during the analysis of the chosen segment (the "
            "states or inputs differ from the ones checked); the plan's verified fail-safe is taken"
        )


@dataclass(frozen=True)
class RiskState:
    """The executed steps' terms of the plan bound so far, and the risk analysis' start (its reach at ``RISK_LEVEL``,
    chained segment by segment like the safety analysis, with the same gains): the certificate's levels come from it,
    and ``max_risk`` reads ``spent``."""

    spent: float
    start: ReachStart


@dataclass(frozen=True)
class _Step:
    """A verified segment and everything needed to continue from it (all computed under the fault handler);
    ``reference`` None: nothing verified safe within the budget."""

    reference: Reference | None
    params: np.ndarray | None
    choice: str
    checked: int
    start: ReachStart | None = None
    reached_goal: bool = False
    risk: RiskState | None = None  # the plan bound's state after this segment
    gains: np.ndarray | None = None  # the verified candidate's gains (N_c, n_u, n_x)
    sets: ProbabilisticSet | None = None  # its level-m position sets (N_c + 1,)
    levels: np.ndarray | None = None  # the level each of its steps is certified clear at (>= m), under max_risk
    chord: np.ndarray | None = None  # its chord deviations (N_c,), continuous mode


class Safeguard:
    """Algorithm 1 over a built scenario ``stack`` (dynamics, sensor, estimator, controller, set_type,
    collision_checker, task, planner). The planner's observation is the task's (``task.observe(world, x_ref)``),
    the goal test ``task.at_goal``."""

    def __init__(
        self,
        stack: Any,
        config: SafeguardConfig | None = None,
        *,
        world: Any = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.stack = stack
        self.scenario = stack.scenario
        self.config = config or SafeguardConfig.from_scenario(stack.scenario)
        # the scenario's sampler when the stack was built with it; else the paper's draw from the distribution
        self.sampler = stack.parts.get("sampler") or RandomSampler()
        world = self.scenario.world if world is None else world
        dt = float(stack.dynamics.dt)
        if any(isinstance(o, MovingObstacle) for o in world.obstacles):  # a task's world: bound here
            world = replace(world, obstacles=bound_obstacles(world.obstacles, dt))
        for i, o in enumerate(world.obstacles):
            if isinstance(o, Moving) and not callable(getattr(o, "forever", None)):
                raise InputError(
                    f"world obstacles[{i}]: a Moving obstacle must declare how its motion continues (forever=...: "
                    "every place it may occupy from a time index on), so that a fail-safe's rest state can be "
                    "checked for all future time; got none"
                )
        self.world = world
        self.obstacles = tuple(self.world.obstacles)
        self.clock = clock
        self.linearization = self.config.linearization or self.scenario.linearization
        cont = self.config.continuous
        #: Whether Eqn (14) checks time-interval sets (every position between steps), not the steps alone.
        self.continuous = bool(self.scenario.safeguard.get("continuous", True) if cont is None else cont)
        if self.continuous:
            chord_dims_of(stack.dynamics)  # a dynamics that declares no intra-step motion: one line, here
        self._fingerprint: tuple[str, dict[str, Any]] | None = None
        self._last_mode_x: np.ndarray | None = None  # the mode of a segment nothing was verified for
        if self.config.max_risk is not None:
            steps = int(stack.dynamics.segment_steps) + int(stack.dynamics.fail_safe_steps) + 1
            floor = steps * float(step_risk(np.asarray(M_CAP)))
            if self.config.max_risk < floor:
                raise InputError(
                    f"max_risk: expected at least {floor:.3g} (the bound's floor: the {steps} steps of one candidate "
                    f"at the widest level probed, m = {M_CAP:g}, each add erfc(m/sqrt 2)), got {self.config.max_risk:g}"
                )
        n_x = int(stack.dynamics.n_x)
        P0 = np.asarray(stack.estimator.P0, dtype=float)
        if P0.shape != (n_x, n_x):
            raise PluginError(
                f"estimator {type(stack.estimator).__name__}: P0: expected shape ({n_x}, {n_x}), got shape {P0.shape}"
            )
        try:
            self.P0 = readonly_copy(check_covariance("P0", P0))  # validated once, a private copy
        except InputError as exc:
            raise PluginError(f"estimator {type(stack.estimator).__name__}: {exc}") from None
        self._check_start(np.asarray(self.world.start, dtype=float))

    def _check_start(self, x0: np.ndarray) -> None:
        """Before the first verified segment the fail-safe is to stay at the start: it must be a state the robot
        can stay in (finite, at rest, inside the bounds, clear of every obstacle; ``scenario.check_world``)."""
        check_world(replace(self.world, start=x0), self.stack.dynamics, "world", "the dynamics", InputError)

    def warm_up(self) -> None:
        """Analyse one candidate from the world's start, untimed, so that reach's compiled kernels are loaded
        (compiled, on a fresh install: seconds) before the first timed segment, and the collision checker's, if it
        has an optional ``warm_up(dim)`` (its answers are not read). :meth:`plan` calls it; a robot calls it at
        start-up, before its first :meth:`plan_segment`."""
        dyn = self.stack.dynamics
        ref = make_references(
            dyn,
            np.asarray(self.world.start, dtype=float)[None],
            0.5 * (np.asarray(dyn.param_low) + np.asarray(dyn.param_high))[None],
        )
        self._end_of(ref, initial_start(self.stack.set_type, self.P0, self.scenario.m, dyn.n_x))
        warm = getattr(self.stack.collision_checker, "warm_up", None)
        if callable(warm):
            warm(len(dyn.position_dims))

    # -- one candidate batch -----------------------------------------------------------------------
    def check(self, refs: Reference, start: ReachStart, time_offset: int, risk: RiskState | None = None) -> np.ndarray:
        """Eqn (14) for a batch of references from ``start``: ``bool (batch)``. A batch of more than ``CHECK_CHUNK``
        candidates (a multi-dimensional one flattened first) is checked in chunks of that many, so memory stays
        bounded for any batch (the analysis holds about 50 KB per rover candidate: 100,000 at once peaked at 5.3 GB).

        With ``max_risk`` a safe candidate also needs its plan bound, ``risk.spent`` (the executed steps' terms) plus
        its own steps' terms (segment and tail, from the risk analysis at ``risk.start``;
        :mod:`safeguard_core.analysis.risk`),
        to stay at most ``max_risk``."""
        batch = refs.batch_shape
        n = int(np.prod(batch, dtype=np.int64))
        chunk = self.check_chunk(refs.n_steps)
        if n <= chunk:
            return self._check(refs, start, time_offset, risk)
        if len(batch) > 1:  # a multi-dimensional batch: checked flat, answered in its shape
            flat = Reference(
                refs.x.reshape((n,) + refs.x.shape[-2:]),
                refs.u.reshape((n,) + refs.u.shape[-2:]),
                refs.dt,
                refs.segment_end,
            )
            return self.check(flat, start, time_offset, risk).reshape(batch)
        return np.concatenate([self._check(refs[i : i + chunk], start, time_offset, risk) for i in range(0, n, chunk)])

    def check_chunk(self, n_steps: int) -> int:
        """Candidates per reach call for references of ``n_steps`` steps: ``CHECK_CHUNK``, fewer when
        :func:`reach_bytes` says that many would claim more than ``CHECK_MEMORY``; at least one."""
        s = self.stack
        dyn = s.dynamics
        g = int(float(getattr(s.set_type, "order", 20.0)) * 2 * int(dyn.n_x))
        each = reach_bytes(n_steps, int(dyn.n_x), int(dyn.n_u), int(s.sensor.n_z), len(dyn.position_dims), g)
        return max(1, min(CHECK_CHUNK, CHECK_MEMORY // each))

    def _risk_terms(self, refs: Reference, risk: RiskState, time_offset: int) -> tuple[np.ndarray, Any]:
        """The plan-bound terms ``(..., T)`` of ``refs``' steps (``erfc(max(m, m*_k)/√2)`` for candidates already safe
        at ``m``; ``m*_k`` by the risk analysis: reach at ``RISK_LEVEL`` from ``risk.start``, then bisection), step 0
        zeroed after the first segment (it is the previous segment's end, counted there); and that reach's result."""
        res = self._analyse(refs, risk.start, RISK_LEVEL)
        terms = step_risk(self._levels(res.position, time_offset, float(self.scenario.m), res.chord))
        if time_offset and not self.continuous:
            # the previous segment's end, counted there (continuous: counted again, at this segment's first interval)
            terms[..., 0] = 0.0
        return terms, res

    def _within_risk(self, refs: Reference, safe: np.ndarray, time_offset: int, risk: RiskState) -> np.ndarray:
        """``safe`` narrowed to the candidates whose plan bound ``risk.spent + Σ_k terms`` is <= ``max_risk``."""
        out = np.array(safe, dtype=bool)
        if not np.any(out):
            return out
        terms, _ = self._risk_terms(refs[out] if out.ndim else refs, risk, time_offset)
        bound = risk.spent + np.sum(terms, axis=-1)
        # a relative 1e-12 below the budget: plan_risk sums the same terms in another order, and a plan accepted
        # exactly at max_risk must not be reported one rounding step above it
        max_risk = self.config.max_risk
        assert max_risk is not None  # a RiskState exists only under max_risk
        out[out] = bound <= max_risk * (1.0 - 1e-12)
        return out

    def _check(self, refs: Reference, start: ReachStart, time_offset: int, risk: RiskState | None = None) -> np.ndarray:
        s = self.stack
        res = self._analyse(refs, start, float(self.scenario.m))
        want = refs.batch_shape + (refs.n_steps + 1,)
        got = np.shape(res.position.center)
        if got[:-1] != want or got[-1:] != (len(s.dynamics.position_dims),):
            # e.g. a set type that drops the candidate axis: one answer would then stand for every candidate
            raise PluginError(
                f"set type {type(s.set_type).__name__}: expected position sets of batch shape {want} "
                f"in {len(s.dynamics.position_dims)}-D, got centres of shape {got}"
            )
        safe = is_reach_safe(
            res,
            s.collision_checker,
            self.obstacles,
            self.scenario.m,
            footprint=self.world.footprint,
            time_offset=time_offset,
        )
        if self.config.max_risk is None or risk is None:
            return safe
        return self._within_risk(refs, safe, time_offset, risk)

    def _end_of(self, ref: Reference, start: ReachStart) -> ReachStart:
        """The analysis state at ``ref``'s segment end, checked: a finite set and a valid covariance."""
        return self._checked_end(self._analyse(ref, start, float(self.scenario.m)).end)

    def _candidates(
        self, x_ref: np.ndarray, params: np.ndarray, start: ReachStart, time_offset: int, risk: RiskState | None = None
    ) -> tuple[Reference, np.ndarray]:
        """References for ``params (..., n_params)`` (checked) and whether each is safe."""
        dyn = self.stack.dynamics
        refs = make_references(dyn, np.broadcast_to(x_ref, params.shape[:-1] + x_ref.shape), params)
        _check_references(dyn, refs, x_ref)
        return refs, self.check(refs, start, time_offset, risk)

    def plan_segment(
        self,
        x_ref: np.ndarray,
        start: ReachStart,
        time_offset: int,
        rng: np.random.Generator,
        risk: RiskState | None = None,
    ) -> tuple[Reference | None, np.ndarray | None, str, int]:
        """Mode first, then sample batches. Returns ``(reference, params, choice, checked)``; reference is
        None when nothing verified safe. Raises on faults (the caller turns them into the fail-safe).
        ``risk``: the executed plan's bound so far and its risk analysis' state (used with ``max_risk``)."""
        s, cfg = self.stack, self.config
        dyn = s.dynamics
        t0 = self.clock()
        deadline = None if cfg.max_seconds is None else t0 + cfg.max_seconds
        dist = s.planner.propose(s.task.observe(self.world, readonly_copy(x_ref)))
        n_p = int(dyn.n_params)
        mode = checked_params(dyn, dist.mode(), (n_p,), "planner mode")
        mode_ref, ok = self._candidates(x_ref, mode, start, time_offset, risk)
        safe = bool(ok)
        if deadline is not None and self.clock() > deadline:
            raise TimeoutError(f"budget overrun: checking the mode took longer than {cfg.max_seconds} s")
        if safe:
            return mode_ref, mode, "mode", 1
        checked = 1
        best: tuple[float, Reference, np.ndarray] | None = None
        drawn = 0
        sampler_name = type(self.sampler).__name__
        stream = self.sampler.begin(dist, readonly_copy(mode), rng) if cfg.max_candidates else None
        while drawn < cfg.max_candidates:
            if deadline is not None and self.clock() >= deadline:
                break
            n = min(cfg.batch_size, cfg.max_candidates - drawn)
            assert stream is not None  # begun: max_candidates > 0
            params = checked_params(dyn, stream.propose(n), (n, n_p), f"sampler {sampler_name} samples")
            drawn += n
            refs, ok = self._candidates(x_ref, params, start, time_offset, risk)
            if deadline is not None and self.clock() > deadline:
                break  # this batch arrived too late: its results are discarded
            checked += n
            d = np.full(n, np.inf)
            if np.any(ok):
                d = np.where(ok, _distance(cfg.distance, refs, params, mode_ref, mode, list(dyn.position_dims)), np.inf)
                # among the safe candidates only: a safe one's distance may itself be inf (overflow), and argmin
                # over an all-inf row would pick index 0 whether or not it is safe
                idx = np.flatnonzero(ok)
                i = int(idx[np.argmin(d[idx])])
                if best is None or d[i] < best[0]:
                    best = (float(d[i]), refs[i], params[i])
            safe_copy = np.array(ok, dtype=bool)
            safe_copy.setflags(write=False)
            stream.update(readonly_copy(params), safe_copy, readonly_copy(d))
        if best is None:
            self._last_mode_x = readonly_copy(mode_ref.x)
            return None, None, "fail-safe", checked
        return best[1], best[2], "sample", checked

    def _notes(self, x: np.ndarray) -> str | None:
        """The sensor's notes (``Sensor.reference_notes``) on states ``x`` — the plan executed so far and the
        mode that could not be verified — joined; None when it has none or its answer is not a list of strings (a
        note is advice, never a fault)."""
        method = getattr(self.stack.sensor, "reference_notes", None)
        if not callable(method):
            return None
        try:
            notes = method(readonly_copy(x))
        except Exception:  # noqa: BLE001 - advice only
            return None
        if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes) or not notes:
            return None
        return "; ".join(n.replace("\n", " ") for n in notes)[:2000]

    def _step(
        self,
        x_ref: np.ndarray,
        start: ReachStart,
        time_offset: int,
        rng: np.random.Generator,
        risk: RiskState | None = None,
    ) -> _Step:
        """One segment under the fault handler's scope: plan it, then verify the chosen candidate once more on the
        safeguard's private copy (:meth:`verify_chosen`) and everything needed to continue from it."""
        ref, params, choice, checked = self.plan_segment(x_ref, start, time_offset, rng, risk)
        if ref is None:
            return _Step(None, None, "fail-safe", checked)
        ref = _private(ref)
        seg = ref.segment_end
        if ref.batch_shape != () or not 0 < seg <= ref.n_steps:
            raise PluginError(
                f"planned segment: expected one reference with 0 < segment_end <= {ref.n_steps}, "
                f"got batch shape {ref.batch_shape}, segment_end {seg}"
            )
        if risk is None:
            risk = RiskState(0.0, initial_start(self.stack.set_type, self.P0, RISK_LEVEL, int(self.stack.dynamics.n_x)))
        end, K, sets, levels, after, chord = self.verify_chosen(ref, start, time_offset, risk)
        goal = checked_goal(self.stack.task, self.world, ref.x[seg, list(self.stack.dynamics.position_dims)])
        return _Step(ref, params, choice, checked, end, goal, after, K, sets, levels, chord)

    def verify_chosen(
        self, ref: Reference, start: ReachStart, time_offset: int, risk: RiskState
    ) -> tuple[ReachStart, np.ndarray, ProbabilisticSet, np.ndarray | None, RiskState, np.ndarray | None]:
        """Defence in depth for the chosen candidate ``ref`` (the safeguard's private copy): it must satisfy the
        dynamics' own ``step`` (``check_consistent``) and end at rest; then it is analysed once more, with plugins
        handed copies of it, and its level-``m`` sets must be safe again (Eqn 14) — these sets, the gains that
        analysis used and the end set are what the certificate keeps and the robot runs. The risk analysis (at
        ``RISK_LEVEL``, chained from ``risk.start``) must use the same gains bit for bit; its sets give each step's
        certified level ``max(m, m*_k)``. Under ``max_risk``, whose budget needs them now, it runs here; otherwise the
        levels only report, and the chain runs once the plan is done (``_certificate``), off the robot's planning
        path. A plugin that changed its copy of the reference, a controller that answers other gains for the same
        reference, a set that is not safe again: :class:`~safeguard_core.contract.errors.PluginError` (a fault).

        Returns ``(end, K, sets, levels or None, risk after the segment, chord deviations or None)``."""
        s, m = self.stack, float(self.scenario.m)
        dyn = s.dynamics
        who = type(dyn).__name__
        check_consistent(dyn, ref, f"{who}.segment/fail_safe: the chosen reference")
        check_at_rest(dyn, ref.x[-1], f"{who}.fail_safe: tail end")
        handed = _handout(ref)
        res = self._analyse(handed, start, m)
        K = self._checked_gains(res, ref)
        safe = is_reach_safe(
            res, s.collision_checker, self.obstacles, m, footprint=self.world.footprint, time_offset=time_offset
        )
        if not bool(np.all(safe)):
            raise PluginError(
                "the chosen candidate is not safe when analysed again on the safeguard's own copy (a plugin answers "
                "differently for the same reference)"
            )
        end = self._checked_end(res.end)
        _check_unchanged(handed, ref)
        chord = None if res.chord is None else readonly_copy(res.chord)
        if self.config.max_risk is None:  # the levels only report: the risk chain runs once the plan is done
            return end, K, res.position, None, risk, chord
        risk_ref = _handout(ref)
        risk_res = self._analyse(risk_ref, risk.start, RISK_LEVEL)
        if risk_res.K is None or not np.array_equal(np.asarray(risk_res.K), K):
            raise PluginError(
                f"controller {type(s.controller).__name__}.gains: answered different gains for the same reference "
                "(the risk analysis and the safety analysis must run the gains the robot runs)"
            )
        _check_unchanged(risk_ref, ref)
        levels = self._levels(risk_res.position, time_offset, m, risk_res.chord)
        terms = step_risk(levels)
        if time_offset and not self.continuous:
            terms[0] = 0.0  # the previous segment's end, counted there (continuous: again, see _risk_terms)
        after = RiskState(risk.spent + float(np.sum(terms[: ref.segment_end + 1])), risk_res.end)
        return end, K, res.position, readonly_copy(levels), after, chord

    def _analyse(self, ref: Reference, start: ReachStart, level: float) -> ReachResult:
        """Eqn (13) along ``ref`` from ``start`` at ``level`` with the stack's components and this safeguard's
        linearization mode: every reach Algorithm 1 runs goes through here."""
        return reach_with_stack(
            self.stack, ref, level, start=start, linearization=self.linearization, chord=self.continuous
        )

    def _checked_gains(self, res: ReachResult, ref: Reference) -> np.ndarray:
        dyn = self.stack.dynamics
        want = ref.batch_shape + (ref.n_steps, int(dyn.n_u), int(dyn.n_x))
        K = res.K
        if K is None or np.shape(K) != want:
            raise PluginError(f"reach: expected the gains it ran of shape {want}, got {None if K is None else K.shape}")
        return readonly_copy(K)

    def _levels(
        self, positions: ProbabilisticSet, time_offset: int, m: float, chord: np.ndarray | None = None
    ) -> np.ndarray:
        """Each step's certified level: ``max(m, m*_k)`` with ``m*_k`` from the risk analysis' sets (the step's level-m
        set of the safety analysis is certified clear already; either claim bounds the step's probability). With
        ``chord`` (continuous mode) the time-interval sets are bisected and each step takes the smaller level of its
        two intervals (:func:`~safeguard_core.analysis.intervals.step_levels`), from the risk analysis alone: an
        interval couples its two steps, so one analysis must vouch for both (no ``max`` with the safety analysis'
        ``m``, which vouches for its own sets; a step may then be certified below ``m``)."""
        if chord is not None and np.shape(positions.center)[-2] >= 2:
            lv = certified_levels(
                interval_sets(positions, chord),
                self.stack.collision_checker,
                self.obstacles,
                footprint=float(self.world.footprint),
                time_offset=time_offset,
                intervals=True,
            )
            return with_rest_level(
                step_levels(lv),
                positions,
                self.stack.collision_checker,
                self.obstacles,
                footprint=float(self.world.footprint),
                time_offset=time_offset,
            )
        levels = certified_levels(
            positions,
            self.stack.collision_checker,
            self.obstacles,
            footprint=float(self.world.footprint),
            time_offset=time_offset,
            lower=m,
        )
        levels = with_rest_level(
            levels,
            positions,
            self.stack.collision_checker,
            self.obstacles,
            footprint=float(self.world.footprint),
            time_offset=time_offset,
            lower=m,
        )
        return np.maximum(levels, m)

    def _checked_end(self, end: ReachStart) -> ReachStart:
        if not np.all(finite_sets(end.joint, self.scenario.m)):
            raise PluginError("reach: the set at the segment end is not finite")
        try:
            check_covariance("estimator covariance at the segment end", np.asarray(end.P, dtype=float))
        except InputError as exc:
            raise PluginError(f"estimator {type(self.stack.estimator).__name__}: {exc}") from None
        return end

    def _step_within_budget(
        self,
        x_ref: np.ndarray,
        start: ReachStart,
        time_offset: int,
        rng: np.random.Generator,
        risk: RiskState | None = None,
    ) -> _Step:
        """``_step``; with ``max_seconds`` in a worker thread that is abandoned when the budget is spent (a
        hanging planner, checker or estimator ends in the fail-safe instead of blocking ``plan``). The budget
        covers the whole segment: candidates, the chosen segment's end set and the goal test."""
        budget = self.config.max_seconds
        if budget is None:
            return self._step(x_ref, start, time_offset, rng, risk)
        box: dict[str, Any] = {}
        done = threading.Event()
        # The worker draws from a copy of the generator, whose state is handed back only when the worker answers in
        # time: an abandoned worker runs on, and must not advance the caller's generator (run_episode simulates
        # the rollouts with it) at a moment that depends on thread timing. Without a timeout: the same draws.
        worker_rng = copy.deepcopy(rng)

        def work() -> None:
            try:
                box["result"] = self._step(x_ref, start, time_offset, worker_rng, risk)
            except BaseException as exc:  # noqa: BLE001 - handed to the planning thread
                box["error"] = exc
            finally:
                done.set()

        threading.Thread(target=work, name="safeguard-segment", daemon=True).start()
        if not done.wait(budget):
            raise TimeoutError(
                f"budget overrun: planning the segment did not return within {budget} s (the worker was abandoned)"
            )
        rng.bit_generator.state = worker_rng.bit_generator.state  # answered in time (a result or a fault)
        if "error" in box:
            err = box["error"]
            if isinstance(err, KeyboardInterrupt):  # Ctrl-C reaches the main thread only: a plugin raised this one
                raise PluginError(f"the segment worker raised {describe_exception(err)} (a plugin's, not Ctrl-C)")
            raise err
        return box["result"]

    # -- the whole run ------------------------------------------------------------------------------
    def plan(self, rng: np.random.Generator, x0: np.ndarray | None = None) -> Plan:
        """Plan segment by segment from ``x0`` (default: the world's start) until goal or fail-safe.

        Never raises for a fault of a plugin: the fault is recorded and the last verified fail-safe taken.
        ``x0`` must be at rest (until a segment is verified, the fail-safe is to stay there): InputError."""
        s, sc = self.stack, self.scenario
        dyn = s.dynamics
        x_ref = np.array(self.world.start if x0 is None else x0, dtype=float)
        if x0 is not None:
            self._check_start(x_ref)
        start = initial_start(s.set_type, self.P0, sc.m, dyn.n_x)
        executed = _Executed(x_ref, dyn.n_u)
        records: list[SegmentRecord] = []
        outcome = "max-segments"
        risk = RiskState(0.0, initial_start(s.set_type, self.P0, RISK_LEVEL, dyn.n_x))  # nothing spent, from P0
        try:
            self.warm_up()
        except BaseException as exc:  # noqa: BLE001 - a broken stack faults in the first (timed, reported) segment
            if isinstance(exc, KeyboardInterrupt):
                raise
        for n in range(sc.max_segments):
            t0 = self.clock()
            self._last_mode_x = None
            try:
                step, fault = self._step_within_budget(x_ref, start, executed.steps, rng, risk), None
            except BaseException as exc:  # noqa: BLE001 - every fault must end in the verified fail-safe
                if isinstance(exc, KeyboardInterrupt):
                    raise
                step, fault = _Step(None, None, "fail-safe", 0), describe_exception(exc)
            if step.reference is None or step.start is None or step.params is None:
                note = None
                if fault is None and self._last_mode_x is not None:  # nothing verified: can a plugin tell why?
                    note = self._notes(np.concatenate(executed.xs + [self._last_mode_x], axis=0))
                records.append(SegmentRecord(n, "fail-safe", None, step.checked, self.clock() - t0, fault, note))
                outcome = "fail-safe"
                break
            records.append(SegmentRecord(n, step.choice, step.params.tolist(), step.checked, self.clock() - t0))
            executed.append(step.reference, step.gains, step.sets, step.levels, step.chord)
            assert step.risk is not None  # verify_chosen always continues the risk chain
            risk = step.risk
            start, x_ref = step.start, step.reference.x[step.reference.segment_end]
            if step.reached_goal:
                outcome = "goal"
                break
        reference, gains = executed.finish(float(dyn.dt))
        return Plan(reference, records, outcome, gains, self._certificate(executed, reference))

    def fingerprint(self) -> tuple[str, dict[str, Any]]:
        """The scenario fingerprint of this safeguard's plans
        (:func:`safeguard_core.analysis.certificate.fingerprint`)."""
        if self._fingerprint is None:
            self._fingerprint = fingerprint(self.stack, self.world, self.linearization)
        return self._fingerprint

    def _risk_chain(
        self, chosen: list[tuple[Reference, np.ndarray]]
    ) -> list[tuple[ProbabilisticSet, np.ndarray | None] | None]:
        """The risk analysis (reach at ``RISK_LEVEL``) of each verified candidate in order, chained like the safety
        analysis and with its gains (checked bit for bit): the sets the levels are bisected on. From a fault on (a
        plugin that answers differently now), None: those steps keep the level ``m`` their safety check certified."""
        s = self.stack
        start = initial_start(s.set_type, self.P0, RISK_LEVEL, int(s.dynamics.n_x))
        out: list[tuple[ProbabilisticSet, np.ndarray | None] | None] = []
        for ref, K in chosen:
            try:
                handed = _handout(ref)
                res = self._analyse(handed, start, RISK_LEVEL)
                if res.K is None or not np.array_equal(np.asarray(res.K), K):
                    raise PluginError("the controller answered other gains than the verified ones")
                _check_unchanged(handed, ref)
            except Exception:  # noqa: BLE001 - a plugin's fault after planning: the level-m certification stands
                return out + [None] * (len(chosen) - len(out))
            out.append((res.position, res.chord))
            start = res.end
        return out

    def _plan_levels(
        self, pieces: list[tuple[tuple[ProbabilisticSet, np.ndarray | None] | None, np.ndarray, int]]
    ) -> np.ndarray:
        """The certified levels of every executed step, from ``((risk sets, chord deviations) of a candidate, its
        executed steps, its offset)`` in order. The executed steps' sets are gathered into one batch (``__getitem__``
        and ``stack``), so the bisection asks the checker a dozen times for the whole plan rather than per segment; a
        set type without them is bisected piece by piece. Continuous mode: the executed intervals' chord deviations
        are gathered too (a candidate's executed steps ``local`` end the intervals ``local − 1``) and the plan's
        interval sets bisected; without gathering every step keeps ``m`` (each executed interval was checked clear
        at ``m`` in its candidate)."""
        m = float(self.scenario.m)
        try:
            steps = [
                select(w[0], int(k)) for w, local, _ in pieces if w is not None and can_select(w[0]) for k in local
            ]
            if len(steps) != sum(local.size for _, local, _ in pieces):
                raise NotImplementedError("a piece without risk sets or selection")
            gathered = type(steps[0]).stack(steps)
            chord = None
            if self.continuous:
                parts = []
                for w, local, _ in pieces:
                    assert w is not None and w[1] is not None  # every piece has risk sets (checked above), chord mode
                    parts.append(np.asarray(w[1])[local[local > 0] - 1])
                chord = np.concatenate(parts)
        except Exception:  # noqa: BLE001 - no gathering: per piece (the same levels, more checker calls)
            if self.continuous:
                return np.full(sum(local.size for _, local, _ in pieces), m)  # the safety analysis' own claim, for all
            return np.concatenate(
                [self._span_levels(None if w is None else w[0], local, off) for w, local, off in pieces]
            )
        try:
            return self._levels(gathered, 0, m, chord)  # the pieces' steps are the plan's 0..T
        except Exception:  # noqa: BLE001 - a plugin's fault after planning: the level-m certification stands
            return np.full(len(steps), m)

    def _span_levels(self, wide: ProbabilisticSet | None, local: np.ndarray, offset: int) -> np.ndarray:
        """The certified levels of a verified candidate's executed steps ``local`` (consecutive) from its risk
        analysis' sets ``wide``: ``max(m, m*_k)``; ``m`` alone if the bisection faults (the level-m check stands)."""
        m = float(self.scenario.m)
        if not local.size:
            return np.zeros(0)
        if wide is None:
            return np.full(local.size, m)
        try:
            sub = select(wide, local) if can_select(wide) else wide
            lv = self._levels(sub, offset + int(local[0]) if can_select(wide) else offset, m)
            return lv if can_select(wide) else lv[local]
        except Exception:  # noqa: BLE001 - a plugin's fault after planning: the level-m certification stands
            return np.full(local.size, m)

    def _certificate(self, executed: _Executed, reference: Reference) -> Certificate:
        """The certificate of an executed plan from what ``verify_chosen`` kept per segment. Before any verified
        segment the robot stays at rest at the start: step 0's set is ``ξ_0``'s (no plugin is asked for it) and its
        level comes from the start set itself (0 if the checker faults: nothing certified)."""
        s, m = self.stack, float(self.scenario.m)
        got = executed.certified(self._plan_levels, self._risk_chain, recompute=self.continuous)
        if got is None:
            x0 = reference.x[:1]
            ref0 = Reference(x0, reference.u[:0], reference.dt, 0)
            n_x = int(s.dynamics.n_x)
            sets0 = self._analyse(ref0, initial_start(s.set_type, self.P0, m, n_x), m).position
            try:
                wide = self._analyse(ref0, initial_start(s.set_type, self.P0, RISK_LEVEL, n_x), RISK_LEVEL).position
                foot = float(self.world.footprint)
                levels = certified_levels(wide, s.collision_checker, self.obstacles, footprint=foot)
                # staying at the start: clear of every place a moving obstacle may still reach, at which level
                levels = with_rest_level(levels, wide, s.collision_checker, self.obstacles, footprint=foot)
            except Exception:  # noqa: BLE001 - a plugin's fault: nothing certified for the start
                levels = np.zeros(1)
            spans: tuple[SetSpan, ...] = (SetSpan(sets0, np.arange(1), 0),)
            seg_of = np.full(1, -1)
        else:
            spans, levels, seg_of = got
        claim, reason = analysis_claim(s.set_type, self.linearization)
        fp, data = self.fingerprint()
        return Certificate(
            m=m,
            linearization=self.linearization,
            claim=claim,
            claim_reason=reason,
            P0=self.P0,
            spans=spans,
            levels=readonly_copy(levels),
            segment_of_step=seg_of,
            tail_start=reference.segment_end,
            fingerprint=fp,
            fingerprint_data=data,
            continuous=self.continuous,
            chord=executed.executed_chord() if self.continuous and got is not None else None,
        )


def plan_direct(stack: Any, world: Any = None) -> Plan:
    """The planner alone: the mode of every segment, planned from the reference state, until the goal or
    ``max_segments``; then brake. No safety check (the baseline of Fig. 4). A planner fault (an exception,
    a mode that is not a finite ``(n_params,)`` vector inside the dynamics' limits) ends the plan there, with
    outcome ``"fault"``: the segments before it and the last one's braking tail are what was executed."""
    sc, dyn, planner, task = stack.scenario, stack.dynamics, stack.planner, stack.task
    controller = getattr(stack, "controller", None)  # a stack built without one (training) has no gain schedule
    world = sc.world if world is None else world
    x_ref = np.array(world.start, dtype=float)
    pos = list(dyn.position_dims)
    executed = _Executed(x_ref, dyn.n_u)
    records: list[SegmentRecord] = []
    outcome = "max-segments"
    for n in range(sc.max_segments):
        t0 = time.perf_counter()
        try:
            mode = checked_params(
                dyn,
                planner.propose(task.observe(world, readonly_copy(x_ref))).mode(),
                (int(dyn.n_params),),
                "planner mode",
            )
            ref = make_references(dyn, x_ref, mode)
            _check_references(dyn, ref, x_ref)
            goal = checked_goal(task, world, ref.x[ref.segment_end, pos])
            elapsed = time.perf_counter() - t0  # the planner's time; the gains are the controller's (untimed)
            K = None if controller is None else controller_gains(controller, ref, dyn)
        except BaseException as exc:  # noqa: BLE001 - the baseline records its fault and stops
            if isinstance(exc, KeyboardInterrupt):
                raise
            records.append(SegmentRecord(n, "fault", None, 0, time.perf_counter() - t0, describe_exception(exc)))
            outcome = "fault"
            break
        records.append(SegmentRecord(n, "mode", mode.tolist(), 0, elapsed))
        executed.append(ref, K)
        x_ref = ref.x[ref.segment_end]
        if goal:
            outcome = "goal"
            break
    reference, gains = executed.finish(float(dyn.dt))
    return Plan(reference, records, outcome, gains if controller is not None else None)


def controller_gains(controller: Any, ref: Reference, dynamics: Any) -> np.ndarray:
    """``controller.gains(ref)`` for one reference, checked (a finite float array of shape ``(N, n_u, n_x)``) and
    copied read-only; anything else is a :class:`~safeguard_core.contract.errors.PluginError`."""
    want = (ref.n_steps, int(dynamics.n_u), int(dynamics.n_x))
    K = controller.gains(_handout(ref))
    if type(K) is not np.ndarray or K.shape != want:
        raise PluginError(
            f"{type(controller).__name__}.gains: expected gains of shape {want}, got "
            f"{'shape ' + str(K.shape) if type(K) is np.ndarray else type(K).__name__}"
        )
    if not np.all(np.isfinite(K)):
        raise PluginError(f"{type(controller).__name__}.gains: expected finite gains, got NaN or infinity")
    return readonly_copy(K)
