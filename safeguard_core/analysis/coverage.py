"""Soundness validation: per-step Monte Carlo coverage of the m-level state and position sets.

A reach set at level m claims ``P(x_k ∈ X_k^{mσ}) >= p = erf(m/√2)`` at every step. With ``N`` independent
rollouts the number of covered rollouts at a step is ``Binomial(N, q_k)``; we test ``H0: q_k >= p`` one-sided
at every step of both set families and reject when any p-value ``P(Bin(N, p) <= count)`` falls below
``alpha / tests`` (Bonferroni). The false-alarm rate of one validation is therefore at most ``alpha``
(less in practice: the steps are positively correlated). ``lower_bound`` is the one-sided Clopper–Pearson
lower confidence bound (level ``1 − alpha/tests``) of the worst step's coverage.

**Tightness** (:func:`tightness`, beside coverage): how much a sound set could shrink. For each step ``k`` and
each family (state, position), the *tightness scale* ``s_k`` is the smallest scale such that the set scaled by
``s_k`` about its centre, ``{c_k + s (x − c_k) : x ∈ X_k^m}``, still holds at least the nominal fraction
``p = erf(m/√2)`` of the rollouts' states at step ``k``: the ``⌈pN⌉``-th smallest, over the ``N`` rollouts, of
the gauge (Minkowski functional) ``g(y) = inf{s > 0 : y − c_k ∈ s (X_k^m − c_k)}``. ``s_k <= 1`` exactly when
the empirical coverage of step ``k`` is at least ``p`` (up to the set's ``contains`` tolerance); a set that holds
every rollout at half its size has ``s_k <= 0.5``; above 1 the set undercovers at that step. Two sound set types
with the same coverage are told apart by it: the smaller scale is the tighter set. It is a Monte Carlo estimate
from the same rollouts as the coverage.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import ceil, erf, erfc, sqrt
from typing import Any

import numpy as np
from scipy import stats

from ..contract.errors import InputError
from ..contract.kinds import ProbabilisticSet, every_ellipsoid, wrap_angle


@dataclass(frozen=True)
class CoverageReport:
    """Result of one coverage validation (JSON-ready via ``as_dict``)."""

    state_coverage: np.ndarray  # (T,)
    position_coverage: np.ndarray  # (T,)
    nominal: float
    rollouts: int
    alpha: float
    min_coverage: float
    worst: str  # "state" or "position"
    worst_step: int
    lower_bound: float
    min_p_value: float
    passed: bool

    def as_dict(self) -> dict[str, Any]:
        return {
            "min_coverage": self.min_coverage,
            "nominal": self.nominal,
            "lower_bound": self.lower_bound,
            "passed": self.passed,
            "rollouts": self.rollouts,
            "alpha": self.alpha,
            "min_p_value": self.min_p_value,
            "worst": {"set": self.worst, "step": self.worst_step},
            "min_state_coverage": float(self.state_coverage.min()),
            "min_position_coverage": float(self.position_coverage.min()),
            "state_coverage": self.state_coverage.round(6).tolist(),
            "position_coverage": self.position_coverage.round(6).tolist(),
        }


def tail_probability(m: float) -> float:
    """``1 − p = erfc(m/√2)``, computed directly (accurate where ``p`` itself rounds to 1)."""
    return erfc(m / sqrt(2.0))


def nominal_probability(m: float) -> float:
    """``p = erf(m/√2)``: the per-step probability an m-level set claims (``1 − erfc`` in the tail)."""
    x = m / sqrt(2.0)
    return erf(x) if x < 1.0 else 1.0 - erfc(x)


#: Rollouts whose containment is tested at once (bounds the memory of ``contains`` on long batches).
COVERAGE_CHUNK = 2000


def coverage_test(counts: np.ndarray, n: int, p: float, alpha: float) -> tuple[float, float, int, bool]:
    """One-sided binomial test of every count against ``p`` with Bonferroni over ``counts.size`` tests.

    Returns ``(min_p_value, lower_bound_of_worst, worst_index, passed)``.
    """
    counts = np.asarray(counts).ravel()
    tests = counts.size
    p_values = stats.binom.cdf(counts, n, p)
    worst = int(np.argmin(counts))
    level = alpha / tests
    c = int(counts[worst])
    lower = 0.0 if c == 0 else float(stats.beta.ppf(level, c, n - c + 1))
    return float(p_values.min()), lower, worst, bool(p_values.min() >= level)


def unwrap_onto(block: np.ndarray, centre: np.ndarray, angle_dims: tuple[int, ...]) -> np.ndarray:
    """Rollout states ``block (..., T, n)`` with their angle dimensions unwrapped onto the sets' centres
    ``centre (T, n)`` (``centre + wrap(x − centre)``): the coordinates coverage and tightness test (a copy when
    there are angle dimensions, else ``block`` itself)."""
    if not angle_dims:
        return block
    idx = list(angle_dims)
    diff = block[..., idx] - centre[..., idx]
    block = block.copy()
    block[..., idx] = centre[..., idx] + wrap_angle(diff)
    return block


def coverage(
    states: np.ndarray,
    state_sets: ProbabilisticSet,
    position_sets: ProbabilisticSet,
    position_dims: list[int],
    m: float,
    alpha: float = 1e-3,
    angle_dims: tuple[int, ...] = (),
) -> CoverageReport:
    """Coverage of rollouts ``states (N, T, n)`` by sets with time batch axis ``T`` (absolute coordinates).

    Angle dimensions of the rollouts are unwrapped onto the set's centre before the test.
    """
    states = np.asarray(states, dtype=float)
    n_roll = states.shape[0]
    count_state: int | np.ndarray = 0
    count_pos: int | np.ndarray = 0
    for lo in range(0, n_roll, COVERAGE_CHUNK):  # counts add up: the memory of `contains` stays bounded
        block = unwrap_onto(states[lo : lo + COVERAGE_CHUNK], state_sets.center, angle_dims)
        count_state = count_state + state_sets.contains(block, m).sum(axis=0)  # (T,): broadcast over time
        count_pos = count_pos + position_sets.contains(block[..., position_dims], m).sum(axis=0)
    count_state, count_pos = np.asarray(count_state), np.asarray(count_pos)
    cov_state = count_state / n_roll
    cov_pos = count_pos / n_roll
    p = nominal_probability(m)
    counts = np.concatenate([count_state, count_pos])
    min_p, lower, worst, passed = coverage_test(counts, n_roll, p, alpha)
    T = cov_state.shape[0]
    return CoverageReport(
        state_coverage=cov_state,
        position_coverage=cov_pos,
        nominal=p,
        rollouts=n_roll,
        alpha=alpha,
        min_coverage=float(counts.min() / n_roll),
        worst="state" if worst < T else "position",
        worst_step=worst % T,
        lower_bound=lower,
        min_p_value=min_p,
        passed=passed,
    )


# -- time-interval sets at the sub-steps ------------------------------------------------------------------------------


@dataclass(frozen=True)
class IntervalCoverageReport:
    """Coverage of rollouts' sub-step positions by the time-interval sets (:func:`interval_coverage`)."""

    coverage: np.ndarray  # (N, S−1): fraction of rollouts whose position at fraction j/S of interval k is inside
    nominal: float  # what an interval set claims: 1 − 2(1 − p) (both ends inside their level-m sets)
    step_nominal: float  # p = erf(m/√2), the per-step claim (reported beside)
    violations: int  # sub-step points outside their interval set although both ends are inside their step sets
    rollouts: int
    alpha: float
    min_coverage: float
    worst_interval: int
    worst_fraction: float
    lower_bound: float
    min_p_value: float
    power: float  # of the coverage test against a 1-point shortfall of one (interval, fraction)
    passed: bool

    def as_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "violations": self.violations,
            "min_coverage": self.min_coverage,
            "nominal": self.nominal,
            "step_nominal": self.step_nominal,
            "lower_bound": self.lower_bound,
            "min_p_value": self.min_p_value,
            "power_1pt": self.power,
            "rollouts": self.rollouts,
            "alpha": self.alpha,
            "worst": {"interval": self.worst_interval, "fraction": self.worst_fraction},
            "coverage": self.coverage.round(6).tolist(),
        }


def interval_coverage(
    sub_positions: np.ndarray,
    step_positions: np.ndarray,
    intervals: ProbabilisticSet,
    position_sets: ProbabilisticSet,
    m: float,
    alpha: float = 1e-3,
) -> IntervalCoverageReport:
    """Two tests of the time-interval sets ``(N,)`` on rollouts' positions at the sub-steps ``sub_positions
    (n, N, S−1, d)`` (``Rollouts.sub_positions``) and at the steps ``step_positions (n, N+1, d)``:

    - *implication* (no statistics): a sub-step point whose interval's two end positions lie in their level-``m``
      step sets must lie in the interval set — the claim the enclosure and the chord-deviation bound make; one
      violation fails (it is a bug, not bad luck; up to the level-``m`` state box the chord bound rests on);
    - *coverage*: per (interval, fraction) a one-sided binomial test of ``H0: q >= 1 − 2(1 − p)`` (Bonferroni over
      the ``N·(S−1)`` tests; false-alarm rate at most ``alpha``), the probability the union bound guarantees."""
    from . import stats

    sub = np.asarray(sub_positions, dtype=float)
    pts = np.asarray(step_positions, dtype=float)
    n, N, S1, _ = sub.shape
    inside_steps = np.zeros((n, N + 1), dtype=bool)
    inside_sub = np.zeros((n, N, S1), dtype=bool)
    for lo in range(0, n, COVERAGE_CHUNK):
        hi = min(n, lo + COVERAGE_CHUNK)
        inside_steps[lo:hi] = position_sets.contains(pts[lo:hi], m)
        for j in range(S1):
            inside_sub[lo:hi, :, j] = intervals.contains(sub[lo:hi, :, j], m)
    both = inside_steps[:, :-1] & inside_steps[:, 1:]
    violations = int(np.count_nonzero(both[:, :, None] & ~inside_sub))
    counts = inside_sub.sum(axis=0)  # (N, S−1)
    p = nominal_probability(m)
    nominal = max(0.0, 1.0 - 2.0 * tail_probability(m))
    min_p, lower, worst, passed = coverage_test(counts, n, nominal, alpha)
    power = stats.power(n, nominal, alpha, 0.01, counts.size) if nominal > 0.01 else 0.0
    return IntervalCoverageReport(
        coverage=counts / n,
        nominal=nominal,
        step_nominal=p,
        violations=violations,
        rollouts=n,
        alpha=alpha,
        min_coverage=float(counts.min() / n),
        worst_interval=int(worst // S1),
        worst_fraction=float((worst % S1 + 1) / (S1 + 1)),
        lower_bound=lower,
        min_p_value=min_p,
        power=float(power),
        passed=bool(passed and violations == 0),
    )


# -- tightness: how much a sound set could shrink -------------------------------------------------------------------

#: Relative width of the bracket at which the bisection of a tightness scale stops.
TIGHTNESS_RTOL = 1e-12
#: Most bisection rounds per family (a scale that has not converged by then — one that is 0 or beyond ``1e300`` —
#: is reported as its bracket's upper end, or infinity).
TIGHTNESS_MAX_ROUNDS = 400
#: Relative margin by which the cheap gauge bounds (support function, decompositions) are widened before they
#: decide a point without ``contains`` (covers their rounding).
_BOUND_MARGIN = 1e-9
#: Weights of the Gaussian part in the least-norm decompositions that give the gauge's upper bounds.
_DECOMPOSITION_WEIGHTS = (0.1, 0.3, 1.0, 3.0, 10.0)
#: Beyond this a scale counts as infinite (a point outside the set's affine hull, or a diverged set).
_HUGE_SCALE = 1e300


def nominal_rank(p: float, n: int) -> int:
    """``⌈p·n⌉`` clipped to ``[1, n]``: how many of ``n`` rollouts a set must hold for an empirical coverage of at
    least ``p`` (the rank of the tightness scale among the rollouts' gauges)."""
    return int(min(n, max(1, ceil(p * n))))


def _ratio(v: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The gauge's lower bound ``v / h`` from one direction (``v = ⟨l, y − c⟩``, ``h`` the support of ``X − c`` in
    ``l``): 0 where ``v <= 0`` or the support is not finite, infinity where ``v > 0`` and ``h <= 0``."""
    v, h = np.broadcast_arrays(v, h)
    out = np.zeros(v.shape)
    pos = (v > 0) & ~np.isnan(h)
    fin = pos & (h > 0) & np.isfinite(h)
    out[fin] = v[fin] / h[fin]
    out[pos & (h <= 0)] = np.inf
    return out


def _gauge_bounds(z: np.ndarray, centred: ProbabilisticSet, m: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``L <= g(z) <= U`` (each ``(n, T)``) of the gauge of centred points ``z (n, T, d)`` with respect to
    the level-``m`` sets ``centred`` (batch ``(T,)``, centre 0), from the set's own interface.

    Lower: ``g(z) >= ⟨l, z⟩ / h(l)`` for every direction ``l`` (``h`` the support function; the set is inside the
    half-space ``⟨l, x⟩ <= h(l)``), in the axis directions, along ``z`` and along ``S⁺z`` with ``S = AAᵀ`` of
    ``confidence_shapes`` ``A = [G F_1 … F_k E]`` (the direction that is exact for an ellipsoid). Upper: every
    decomposition ``z = Gβ + Σ_j F_j u_j + Eu`` shows ``z ∈ max(|β|∞, |u_j|₂, |u|₂) · (X − c)``; the least-norm ones
    of ``[G, wF_1, …, wF_k, wE]`` for a few weights ``w``. The parts are the set's own, labelled (a folded outer
    ellipsoid would give upper bounds below the true gauge). ``contains`` decides every point the bounds leave
    open."""
    d = z.shape[-1]
    lower = np.zeros(z.shape[:-1])
    eye = np.eye(d)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for i in range(d):
            for sign in (1.0, -1.0):
                h = np.asarray(centred.support(sign * eye[i], m), dtype=float)  # (T,)
                lower = np.fmax(lower, _ratio(sign * z[..., i], h))
        lower = np.fmax(lower, _ratio(np.einsum("...i,...i->...", z, z), centred.support(z, m)))
        c0, G, F, E1 = (np.asarray(a, dtype=float) for a in centred.confidence_shapes(m))
        # every ellipsoid (bounded ones, then the Gaussian one) as a block of d columns of E
        every = every_ellipsoid(F, E1)
        n_ell = every.shape[-3]
        E = np.swapaxes(every, -3, -2).reshape(every.shape[:-3] + (d, n_ell * d))
        upper = np.full(z.shape[:-1], np.inf)
        scale = np.abs(G).sum(axis=-1).max(axis=-1) + np.abs(E).sum(axis=-1).max(axis=-1)  # (T,)
        usable = np.isfinite(scale) & (np.abs(c0).max(axis=-1) <= 1e-12 * scale)  # centred as the interface says
        if usable.any():
            G = np.where(usable[:, None, None], G, 0.0)
            E = np.where(usable[:, None, None], E, 0.0)
            A = np.concatenate([G, E], axis=-1)
            S = A @ np.swapaxes(A, -1, -2)
            ell = (np.linalg.pinv(S, hermitian=True) @ z[..., None])[..., 0]
            lower = np.fmax(lower, _ratio(np.einsum("...i,...i->...", ell, z), centred.support(ell, m)))
            g = G.shape[-1]
            size = np.abs(z).max(axis=-1)
            for w in _DECOMPOSITION_WEIGHTS:
                Aw = np.concatenate([G, w * E], axis=-1)
                coef = (np.linalg.pinv(Aw) @ z[..., None])[..., 0]  # least-norm [β; u/w]
                residual = np.abs(z - (Aw @ coef[..., None])[..., 0]).max(axis=-1)
                blocks = coef[..., g:].reshape(coef.shape[:-1] + (n_ell, d))  # one block per ellipsoid
                bound = np.fmax(
                    np.abs(coef[..., :g]).max(axis=-1, initial=0.0), w * np.linalg.norm(blocks, axis=-1).max(axis=-1)
                )
                exact = usable & (residual <= 1e-12 * size) & np.isfinite(bound)
                upper = np.where(exact, np.fmin(upper, bound), upper)
    lower = np.nan_to_num(lower, nan=0.0, posinf=np.inf) * (1 - _BOUND_MARGIN)
    upper = upper * (1 + _BOUND_MARGIN)
    return np.fmin(lower, upper), upper


def _contains_scaled(
    z: np.ndarray, sets: ProbabilisticSet, m: float, scale: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """Whether ``c_k + s_k (x − c_k)`` reaches each masked centred point ``z (N, T, d)``, i.e. whether
    ``c_k + z / s_k ∈ X_k^m`` (the same statement as ``z ∈ s_k (X_k^m − c_k)``): ``bool (N, T)``, False off the
    mask. The masked points of each step are packed to the front, so that one ``contains`` call (per chunk of
    ``COVERAGE_CHUNK``) tests every step; the padding is the centre."""
    rows, steps = np.nonzero(mask)
    order = np.argsort(steps, kind="stable")  # by step, each step's rollouts in order
    rows, steps = rows[order], steps[order]
    T = mask.shape[1]
    place = np.arange(rows.size) - np.searchsorted(steps, np.arange(T))[steps]  # the row of each in its step's column
    c = np.asarray(sets.center, dtype=float)
    out = np.zeros(mask.shape, dtype=bool)
    for lo in range(0, int(place.max(initial=-1)) + 1, COVERAGE_CHUNK):
        sel = (place >= lo) & (place < lo + COVERAGE_CHUNK)
        r, k, j = rows[sel], steps[sel], place[sel] - lo
        points = np.repeat(c[None], int(j.max()) + 1, axis=0)
        with np.errstate(over="ignore", invalid="ignore"):
            points[j, k] = c[k] + z[r, k] / scale[k, None]
        out[r, k] = np.asarray(sets.contains(points, m), dtype=bool)[j, k]
    return out


def scale_quantile(points: np.ndarray, sets: ProbabilisticSet, m: float, p: float | None = None) -> np.ndarray:
    """Per step, the smallest scale ``s_k`` such that ``{c_k + s (x − c_k) : x ∈ X_k^m}`` holds at least the
    fraction ``p`` (default ``erf(m/√2)``) of ``points (N, T, d)`` at step ``k``: ``(T,)``.

    ``sets`` has batch shape ``(T,)`` and centres ``c_k``; the points are in absolute coordinates (angles already
    unwrapped onto the centres). ``s_k`` is the ``⌈pN⌉``-th smallest gauge ``g(y) = inf{s > 0 : y − c_k ∈ s (X_k^m
    − c_k)}`` of the ``N`` points: 0 when that many points sit on the centre, infinity when that many lie off the
    set's affine hull (a degenerate set). The gauge of a convex set containing its centre is computed through the
    set's interface alone, without a solver: bounds from ``support`` and ``confidence_shapes`` decide most points,
    and a bisection on each step's scale (geometric, to a relative ``TIGHTNESS_RTOL``) asks ``contains`` about
    the points the bounds leave open at each candidate scale, all steps in one call per round. The result holds
    to that precision on top of ``contains``'s own tolerance."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 3 or pts.shape[-1] != int(sets.dim):
        raise InputError(f"scale_quantile: expected points of shape (N, T, {int(sets.dim)}), got shape {pts.shape}")
    n = pts.shape[0]
    rank = nominal_rank(nominal_probability(m) if p is None else float(p), n)
    c = np.asarray(sets.center, dtype=float)
    z = pts - c
    centred = sets.translate(-c)
    lower, upper = np.empty(z.shape[:-1]), np.empty(z.shape[:-1])
    for lo in range(0, n, COVERAGE_CHUNK):
        lower[lo : lo + COVERAGE_CHUNK], upper[lo : lo + COVERAGE_CHUNK] = _gauge_bounds(
            z[lo : lo + COVERAGE_CHUNK], centred, m
        )
    # The rank-th smallest gauge lies between the rank-th smallest lower and upper bounds.
    lo_s = np.partition(lower, rank - 1, axis=0)[rank - 1]
    hi_s = np.partition(upper, rank - 1, axis=0)[rank - 1]
    growth = np.ones(lo_s.shape)  # without an upper end yet: the scale tried grows by 2, 4, 16, 256, ... per round
    for round_ in range(TIGHTNESS_MAX_ROUNDS):
        active = (hi_s > 0) & (hi_s > lo_s * (1 + TIGHTNESS_RTOL)) & (lo_s <= _HUGE_SCALE)
        if not active.any():
            break
        unbounded = np.isinf(hi_s)
        safe_lo = np.where(lo_s > 0, lo_s, 1.0)
        with np.errstate(over="ignore", invalid="ignore"):
            s = np.where(
                unbounded,
                np.where(lo_s > 0, np.minimum(lo_s * 2.0**growth, 2 * _HUGE_SCALE), 1.0),
                np.where(lo_s > 0, lo_s * np.sqrt(hi_s / safe_lo), hi_s / 2),  # geometric (relative) bisection
            )
        if round_ < 2:
            # First the bracket's own ends: a point decided there stays decided (inside at the lower end, outside
            # at the upper), so the bisection does not test it again in every round that moves the other end.
            end = lo_s if round_ == 0 else hi_s
            s = np.where((end > 0) & np.isfinite(end), end, s)
        growth = np.where(unbounded & (lo_s > 0), np.minimum(2 * growth, 1024.0), growth)
        s = np.where(active, s, 1.0)
        open_ = active[None, :] & (lower <= s) & (upper > s)
        if open_.any():
            inside = _contains_scaled(z, sets, m, s, open_)
            upper = np.where(open_ & inside, s, upper)
            lower = np.where(open_ & ~inside, s, lower)
        enough = (upper <= s).sum(axis=0) >= rank
        hi_s = np.where(active & enough, s, hi_s)
        lo_s = np.where(active & ~enough, s, lo_s)
    return np.where(lo_s > _HUGE_SCALE, np.inf, hi_s)


@dataclass(frozen=True)
class TightnessReport:
    """Per-step tightness scales of the state and position sets (JSON-ready via ``as_dict``; see the module
    docstring for the definition)."""

    state_scale: np.ndarray  # (T,)
    position_scale: np.ndarray  # (T,)
    nominal: float
    rollouts: int
    rank: int  # ⌈p·rollouts⌉

    @staticmethod
    def family(scale: np.ndarray) -> dict[str, Any]:
        """One family's figures: the worst (largest) scale over the steps, its step, the mean, every step's."""
        worst = int(np.argmax(np.where(np.isnan(scale), np.inf, scale)))
        return {
            "tightness_scale": float(scale[worst]),
            "worst_step": worst,
            "mean_scale": float(np.mean(scale)),
            "per_step": [float(f"{v:.7g}") for v in scale],
        }

    def as_dict(self) -> dict[str, Any]:
        return {
            "basis": (
                f"Monte Carlo estimate from {self.rollouts} rollouts: per step, the smallest scale of the set about "
                f"its centre that still holds {self.rank} of them (the nominal fraction {self.nominal:.6f})"
            ),
            "rollouts": self.rollouts,
            "rank": self.rank,
            "nominal": self.nominal,
            "state": self.family(self.state_scale),
            "position": self.family(self.position_scale),
        }


def tightness(
    states: np.ndarray,
    state_sets: ProbabilisticSet,
    position_sets: ProbabilisticSet,
    position_dims: list[int],
    m: float,
    angle_dims: tuple[int, ...] = (),
) -> TightnessReport:
    """Tightness scales of the state and position sets against rollouts ``states (N, T, n)`` (the arguments of
    :func:`coverage`; angle dimensions unwrapped onto the state sets' centres the same way)."""
    states = unwrap_onto(np.asarray(states, dtype=float), state_sets.center, angle_dims)
    p = nominal_probability(m)
    return TightnessReport(
        state_scale=scale_quantile(states, state_sets, m, p),
        position_scale=scale_quantile(states[..., position_dims], position_sets, m, p),
        nominal=p,
        rollouts=int(states.shape[0]),
        rank=nominal_rank(p, int(states.shape[0])),
    )
