"""A certified collision-probability bound for a whole plan, beyond the per-step guarantee of Eqn (14).

A level-``m`` set claims ``P(x_k ∈ X_k^{mσ}) >= erf(m/√2)`` at its step. If the set at level ``m*_k`` misses every
obstacle, a collision at step ``k`` needs ``x_k ∉ X_k^{m*σ}``, so ``P(collision at k) <= erfc(m*_k/√2)``; by the
union bound over the steps of the executed reference (segments and the final fail-safe tail),

    P(any collision) <= min(1, Σ_k erfc(m*_k / √2)).

``m*_k`` is the largest level at which the collision checker *certified* the step's set disjoint, found by
bisection on ``[M_FLOOR, M_CAP]`` (``m*_k = M_CAP`` when already the widest set misses everything; ``0`` when
not even the level-``M_FLOOR`` set does, a vacuous term of 1). A set type may cap the levels it vouches for
(``ProbabilisticSet.max_level``: a bounded zonotope covers its entering Gaussians at its construction level only,
and its set does not grow beyond it); the bisection then ends there instead of at ``M_CAP``. Only answers the
checker gave are used: a level is recorded only where the checker said "disjoint" at it, so the bound is as sound
as the checker and the set type's coverage claim, whatever the checker does between probes (monotone or not). The
checker is called with one scalar level per call, as its interface asks, on the subset of sets that probe that level:
the sets are bisected in lockstep on one dyadic grid, so early rounds share few distinct levels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np
from scipy.special import erfc

from ..contract.checks import is_number
from ..contract.errors import InputError, PluginError, describe_exception
from ..contract.kinds import M_MAX, CollisionChecker, ProbabilisticSet, Reference
from ..contract.world import Obstacle
from .safety import can_select, checked_answer, finite_sets, interval_disjoint, last_step, rest_obstacles, select

#: The widest level probed: erfc(8/√2) ≈ 1.2e-15 per step, the term of a step whose widest set misses everything.
M_CAP = M_MAX
#: The narrowest level probed (checkers accept m > 0 only); a step not disjoint at it contributes 1.
M_FLOOR = 1e-3
#: The level of the risk analysis' reach (its linearization-error boxes, and bounded types' enclosures of the
#: Gaussians): the widest level probed, so that every level the bisection certifies is backed by the analysis. The
#: safety check's reach at ``m`` bounds the linearization error over the level-``m`` box only, which says nothing
#: about the set at a larger level (the error grows quadratically, the allowance linearly).
RISK_LEVEL = M_CAP
#: The level at which relevelled sets (``ProbabilisticSet.relevel``) are checked.
M_REF = 3.0
#: Bisection stops when the bracket ``[certified, refuted]`` is at most this wide in m: rounding m* down by
#: 1/512 overstates a step's term by at most 0.7 % at m* = 3 (1 % at 5).
M_TOL = 1.0 / 512


def step_risk(levels: np.ndarray) -> np.ndarray:
    """``erfc(m*/√2)``: the probability bound of one step whose level-``m*`` set misses every obstacle."""
    return erfc(np.asarray(levels, dtype=float) / math.sqrt(2.0))


def risk_bound(levels: np.ndarray, axis: int = -1) -> np.ndarray:
    """The union bound ``min(1, Σ_k erfc(m*_k/√2))`` over ``axis`` (the steps)."""
    return np.minimum(1.0, np.sum(step_risk(levels), axis=axis))


def certified_levels(
    sets: ProbabilisticSet,
    checker: CollisionChecker,
    obstacles: Sequence[Obstacle],
    *,
    footprint: float = 0.0,
    time_offset: int = 0,
    lower: float | None = None,
    tol: float = M_TOL,
    intervals: bool = False,
) -> np.ndarray:
    """``m*`` per set, ``float (..., T)`` for sets of batch shape ``(..., T)`` (time last): the largest probed level
    at which ``checker`` certified the step's set (grown by ``footprint``) disjoint from every obstacle, to within
    ``tol``; the cap if disjoint there, 0 if not even at ``M_FLOOR`` or the set is not finite. The cap is
    ``M_CAP``, or the sets' ``max_level`` when lower (the level their coverage claim holds to).

    ``lower``: a level at which every set is already certified disjoint (the safeguard's ``m`` for a checked
    candidate). The bisection runs on the same grid as without it (the dyadic points of ``[M_FLOOR, cap]``), but
    rounds probing at most ``lower`` take the known answer instead of asking (the level sets are nested), so the
    result equals the one without ``lower`` for a checker monotone in ``m``: the terms Algorithm 1 sums under
    ``max_risk`` and the bound recomputed afterwards agree. The checker's answers are untrusted: anything but a
    boolean array of the probed batch shape is a :class:`~safeguard_core.contract.errors.PluginError`.

    ``intervals``: the sets are time-interval sets ``[k, k+1]`` (index ``k``), checked against moving obstacles at
    both ends (:func:`~safeguard_core.analysis.safety.interval_disjoint`)."""
    c = np.asarray(sets.center)
    batch = c.shape[:-1]
    if not batch:
        raise InputError(
            f"certified_levels: expected sets of batch shape (..., T) (time last), got a single set "
            f"(centre of shape {c.shape})"
        )
    T = batch[-1]
    flat_n = int(np.prod(batch, dtype=np.int64))
    out = np.zeros(flat_n)
    finite = np.asarray(finite_sets(sets, M_CAP), dtype=bool).reshape(flat_n)
    cap = level_cap(sets)
    if not obstacles:
        out[finite] = cap
        return out.reshape(batch)
    step = np.broadcast_to(np.arange(time_offset, time_offset + T), batch).reshape(flat_n)
    can_index = can_select(sets)
    who = f"collision checker {type(checker).__name__}.disjoint"

    def answer(subsets: ProbabilisticSet, m: float, ti: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        if intervals:
            return interval_disjoint(checker, subsets, obstacles, m, ti, footprint, who, shape)
        return checked_answer(checker.disjoint(subsets, obstacles, m, time_indices=ti, footprint=footprint), shape, who)

    def ask(subsets: ProbabilisticSet, m: float, idx: np.ndarray) -> np.ndarray:
        """The checker's answer at level ``m`` for the flat set indices ``idx``, whose sets are ``subsets``."""
        if can_index:  # a flat batch (n,): its "time" axis carries each set's own step
            return answer(subsets, m, step[idx], (idx.size,))
        return answer(sets, m, np.arange(time_offset, time_offset + T), batch).reshape(flat_n)[idx]

    def disjoint_at(levels: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Whether the sets ``idx`` are certified disjoint, each at its own level ``levels``."""
        sub = select(sets, np.unravel_index(idx, batch)) if can_index else sets
        relevelled = relevel(sub, levels) if can_index else None
        if relevelled is not None:  # one call: every set at its own level, as level-M_REF sets
            return ask(relevelled, M_REF, idx)
        free = np.empty(idx.size, dtype=bool)
        for level in np.unique(levels):
            pick = np.flatnonzero(levels == level)
            free[pick] = ask(select(sub, pick) if can_index else sets, float(level), idx[pick])
        return free

    todo = np.flatnonzero(finite)
    if todo.size:
        wide = disjoint_at(np.full(todo.size, cap), todo)
        out[todo[wide]] = cap
        todo = todo[~wide]
    if cap <= M_FLOOR:  # nothing between the floor and the cap to bisect: disjoint at the cap or 0
        todo = todo[:0]
    known = -np.inf if lower is None else min(float(lower), cap)  # certified for every set already
    if todo.size and not known >= M_FLOOR:  # (a known level below the floor, m < M_FLOOR, says nothing about it)
        todo = todo[disjoint_at(np.full(todo.size, M_FLOOR), todo)]  # the rest stay at 0: not even the narrowest
    lo = np.full(todo.size, M_FLOOR)
    hi = np.full(todo.size, cap)
    while todo.size and float(np.max(hi - lo)) > tol:
        mid = 0.5 * (lo + hi)  # shared dyadic points of [M_FLOOR, cap]: few distinct levels in early rounds
        free = mid <= known
        unknown = np.flatnonzero(~free)
        if unknown.size:
            free[unknown] = disjoint_at(mid[unknown], todo[unknown])
        lo = np.where(free, mid, lo)
        hi = np.where(free, hi, mid)
    out[todo] = lo
    return out.reshape(batch)


def level_cap(sets: ProbabilisticSet) -> float:
    """The widest level to probe: ``M_CAP``, or the sets' optional ``max_level`` when lower (checked: a number
    > 0; anything else is a :class:`~safeguard_core.contract.errors.PluginError`)."""
    value = getattr(sets, "max_level", None)
    if value is None:
        return M_CAP
    if not is_number(value) or not float(value) > 0.0:
        raise PluginError(f"set type {type(sets).__name__}.max_level: expected a level > 0 or None, got {value!r}")
    return min(M_CAP, float(value))


def relevel(sets: ProbabilisticSet, levels: np.ndarray) -> ProbabilisticSet | None:
    """``sets.relevel(levels, M_REF)`` when the set type offers it, checked: a set of the same batch shape and
    centres (anything else is a :class:`~safeguard_core.contract.errors.PluginError`); None when it does not."""
    method = getattr(sets, "relevel", None)
    if not callable(method):
        return None
    out = method(levels, M_REF)
    if out is None:
        return None
    want = np.shape(sets.center)
    out_center: Any = getattr(out, "center", None)  # a plugin's answer, checked here
    got = np.shape(out_center)
    if not isinstance(out, ProbabilisticSet) or got != want or not np.array_equal(out.center, sets.center):
        raise PluginError(
            f"set type {type(sets).__name__}.relevel: expected sets with the same centres of shape "
            f"{want}, got {type(out).__name__}" + (f" with centres of shape {got}" if got else "")
        )
    return out


@dataclass(frozen=True)
class PlanRisk:
    """The certified levels of a plan's steps and its collision-probability bound, with what it rests on: ``claim``
    (:data:`safeguard_core.analysis.certificate.CLAIMS`; ``bound`` is None where the sets claim nothing) and a note
    why."""

    levels: np.ndarray  # m*_k per step of the executed reference, (N+1,)
    bound: float | None  # min(1, Σ_k erfc(m*_k/√2)); None: the sets claim nothing
    error: str | None = None  # why no level could be certified (a plugin fault): the bound is then 1
    claim: str = "approximation"
    note: str | None = None

    def summary(self) -> dict[str, Any]:
        lv = self.levels
        out: dict[str, float | int | str | None] = {
            "risk_bound": None if self.bound is None else float(self.bound),
            "risk_claim": self.claim,
            "min_level": float(np.min(lv)) if lv.size else M_CAP,
            "worst_step": int(np.argmin(lv)) if lv.size else 0,
        }
        if self.claim != "sound" and self.note:
            out["risk_note"] = self.note
        if self.error is not None:
            out["risk_error"] = self.error
        return out


def with_rest_level(
    levels: np.ndarray,
    sets: ProbabilisticSet,
    checker: CollisionChecker,
    obstacles: Sequence[Obstacle],
    *,
    footprint: float = 0.0,
    time_offset: int = 0,
    lower: float | None = None,
) -> np.ndarray:
    """``levels (..., T)`` with the last step's level lowered to the one at which its set (the rest state after the
    plan) is certified clear of every place a moving obstacle may occupy from then on (``Moving.forever``): a
    collision while the robot stays at rest needs the rest position outside that set. Unchanged without such
    obstacles."""
    T = int(np.shape(sets.center)[-2])
    k = time_offset + T - 1
    pieces = rest_obstacles(obstacles, k)
    if not pieces:
        return levels
    out = np.array(levels, dtype=float)
    if can_select(sets):
        rest = certified_levels(last_step(sets), checker, pieces, footprint=footprint, time_offset=k, lower=lower)[
            ..., 0
        ]
    else:  # no selection: every step's set against the pieces, the last one's level taken
        rest = certified_levels(sets, checker, pieces, footprint=footprint, time_offset=time_offset, lower=lower)[
            ..., -1
        ]
    out[..., -1] = np.minimum(out[..., -1], rest)
    return out


def plan_risk(
    stack: Any,
    reference: Reference,
    world: Any,
    *,
    linearization: str | None = None,
    P0: np.ndarray | None = None,
    gains: np.ndarray | None = None,
    continuous: bool = False,
) -> PlanRisk:
    """The bound of a plan that was *not* verified (the planner alone's, for comparison): reach along the whole
    ``reference`` (segments and tail, from the world's start) from ``P0`` (default the estimator's) at ``RISK_LEVEL``
    with the plan's gain schedule ``gains`` (default: the controller's for the whole reference), then
    :func:`certified_levels` on every step's position set. A safeguarded plan's bound is its certificate's
    (:class:`safeguard_core.analysis.certificate.Certificate`), never this second analysis.

    A plugin fault on the way (reach, the set type, the checker) certifies nothing: every level is 0, the bound
    the vacuous 1, and ``error`` says why (a report must not die after the plan was executed). ``continuous``: the
    time-interval sets are bisected and each step takes the smaller level of its intervals, as the safeguard does."""
    from .certificate import ScheduledGains, analysis_claim
    from .reach import reach_with_stack

    sc = stack.scenario
    lin = linearization or sc.linearization
    claim, note = analysis_claim(stack.set_type, lin)
    try:
        P0 = np.asarray(stack.estimator.P0 if P0 is None else P0, dtype=float)
        controller = None if gains is None or reference.n_steps == 0 else ScheduledGains(gains)
        res = reach_with_stack(
            stack, reference, RISK_LEVEL, controller=controller, P0=P0, linearization=lin, chord=continuous
        )
        from ..contract.world import bound_obstacles

        world = replace(world, obstacles=bound_obstacles(world.obstacles, float(stack.dynamics.dt)))
        if continuous and reference.n_steps >= 1:
            from .intervals import interval_sets, step_levels

            assert res.chord is not None  # asked for
            lv = certified_levels(
                interval_sets(res.position, res.chord),
                stack.collision_checker,
                tuple(world.obstacles),
                footprint=float(world.footprint),
                intervals=True,
            )
            levels = step_levels(lv)
        else:
            levels = certified_levels(
                res.position, stack.collision_checker, tuple(world.obstacles), footprint=float(world.footprint)
            )
        levels = with_rest_level(
            levels, res.position, stack.collision_checker, tuple(world.obstacles), footprint=float(world.footprint)
        )
    except Exception as exc:  # noqa: BLE001 - any plugin's fault: nothing certified
        return PlanRisk(np.zeros(reference.n_steps + 1), 1.0, describe_exception(exc), claim, note)
    bound = None if claim == "none" else float(risk_bound(levels))
    return PlanRisk(levels, bound, None, claim, note)
