"""``safeguard validate``: Monte Carlo coverage of one scenario's m-level sets, or of the paper's 27 (Q, R, b) sweep."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from typing import Any

from ..scenarios.scenario import ANALYSIS_KINDS
from ..simulation.validate import validate_scenario

#: The sweep's factors of Q, R and the bias bound (every combination: 27 scenarios).
FACTORS = (1, 2, 3)


def validation_stacks(base: Any, sweep: bool) -> list[tuple[int, int, int, Any]]:
    """``(q, r, b, stack)`` of every scenario to validate (``sweep``: all 27 factor scenarios, else ``base``
    alone), each built (and so validated) before the first Monte Carlo run."""
    from ..contract.registry import Session

    factors = list(itertools.product(FACTORS, repeat=3)) if sweep else [(1, 1, 1)]
    session = Session()
    return [
        (q, r, b, (base.scaled_uncertainty(q, r, b, session) if sweep else base).build(session, ANALYSIS_KINDS))
        for (q, r, b) in factors
    ]


def iter_validations(
    stacks: list[tuple[int, int, int, Any]],
    models: list[str],
    rollouts: int,
    seed: int,
    alpha: float,
    linearization: str | None,
    continuous: bool = False,
) -> Iterator[dict[str, Any]]:
    """One validation per scenario and bias model, in order, each result with its factors ``q``, ``r``, ``b``
    (yielded one at a time, so that a caller can report progress)."""
    for q, r, b, stack in stacks:
        sc = stack.scenario
        for model in models:
            res = validate_scenario(
                stack, rollouts, model, seed, alpha, linearization or sc.linearization, continuous=continuous
            )
            res.update({"q": q, "r": r, "b": b})
            yield res


def validation_summary(
    results: list[dict[str, Any]], rollouts: int, alpha: float, set_type: str, runs: bool
) -> dict[str, Any]:
    """The verdict over ``results``: passed only if every validation passed, the worst coverage and bound, and the
    worst tightness scale per set family (``tightness_scale``: the largest over the validations and their steps);
    ``runs``: list every result (a sweep or several bias models), else the single result's keys are merged in."""
    passed = all(r["passed"] for r in results)
    summary = {
        "passed": passed,
        "min_coverage": min(r["min_coverage"] for r in results),
        "nominal": results[0]["nominal"],
        "lower_bound": min(r["lower_bound"] for r in results),
        "rollouts": rollouts,
        "alpha": alpha,
        "set_type": set_type,
        "tightness_scale": {
            family: max(r["tightness"][family]["tightness_scale"] for r in results) for family in ("state", "position")
        },
        "runs": results if runs else None,
    }
    if len(results) == 1:
        summary.update(results[0])
    return summary
