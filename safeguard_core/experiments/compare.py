"""Side-by-side comparison of scenario variants (``safeguard compare``): one scenario, several ``--set`` variants
(two estimators, two set types, ...), the same references, seeds and environments for each.

Per variant:

- **sets**: the position sets along the scenario's reference (``[simulation] reference_params``): per step the
  half-width of the level-``m`` set along each position axis (``(h(e_i) + h(−e_i)) / 2`` from the support
  function), its mean and maximum over the steps, and the largest axis at the segment's end; and the estimator
  gains along that reference against the first variant's (largest and median relative difference over the steps);
- **coverage**: Monte Carlo coverage of the state and position sets under each bias model (``validate``:
  false-alarm rate at most ``alpha`` per model, Bonferroni over steps), and beside it their **tightness**: per
  family the smallest scale of each step's set about its centre that still holds the nominal fraction of the same
  rollouts (worst step, mean over the steps, every step; a Monte Carlo estimate:
  :func:`safeguard_core.analysis.coverage.tightness`) — two sound variants with the same coverage differ in it;
- **campaign**: a small Fig. 4 campaign at the scenario's own uncertainty (factor 1): safeguarded goal, fail-safe
  and safe fractions, collisions, planning time and candidates per segment, and the planner alone's goal and
  safe fractions.

Writes ``compare.json`` and ``compare.md`` (the table for the docs) to ``--out`` (and each variant's campaign
in ``--out/campaign-<i>``). Nothing robot-specific: any scenario, any variant keys.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..contract.errors import InputError
from ..contract.plain import to_plain

__all__ = ["parse_variant", "run_compare", "compare_markdown", "set_widths"]

MAX_VARIANTS = 8


def parse_variant(text: str) -> tuple[str, ...]:
    """``"SECTION.KEY=VALUE;SECTION.KEY=VALUE"`` -> the ``--set`` overrides of one variant."""
    parts = tuple(p.strip() for p in str(text).split(";") if p.strip())
    if not parts:
        raise InputError(f"--variant: expected SECTION.KEY=VALUE[;SECTION.KEY=VALUE...], got {text!r}")
    for p in parts:
        if "=" not in p or "." not in p.split("=", 1)[0]:
            raise InputError(f"--variant: expected SECTION.KEY=VALUE, got {p!r} in {text!r}")
    return parts


def set_widths(position: Any, m: float) -> np.ndarray:
    """Half-widths ``(..., T, d)`` of level-``m`` position sets along each axis, from the support function."""
    d = int(position.dim)
    eye = np.eye(d)
    return np.stack([(position.support(eye[i], m) + position.support(-eye[i], m)) / 2 for i in range(d)], axis=-1)


def _sets(stack: Any) -> dict[str, Any]:
    from ..analysis.reach import reach_with_stack
    from ..contract.references import check_candidate, make_references

    sc = stack.scenario
    p = check_candidate(stack, sc.simulation["reference_params"], "[simulation] reference_params")
    ref = make_references(stack.dynamics, sc.world.start, p)
    t0 = time.perf_counter()
    res = reach_with_stack(stack, ref)
    elapsed = time.perf_counter() - t0
    L, _ = stack.estimator.gains(ref, stack.estimator.P0)
    w = set_widths(res.position, sc.m)  # (T, d)
    if not np.isfinite(w).all():
        raise InputError(f"{sc.name}: the reach sets diverged to NaN or infinity along the reference")
    per_step = w.max(axis=-1)
    return {
        "mean_half_width": float(per_step.mean()),
        "max_half_width": float(per_step.max()),
        "end_half_width": float(per_step[ref.segment_end]),
        "half_width_per_step": per_step.round(6).tolist(),
        "reach_ms": 1e3 * elapsed,
        "steps": int(ref.n_steps),
        "_gains": np.asarray(L, dtype=float),
    }


def _gain_differences(rows: list[dict[str, Any]]) -> None:
    """Per variant: the largest and the median (over steps) relative difference of its estimator gains along the
    reference to the first variant's (``max_k |L_k − L⁰_k| / max |L⁰_k|``); None when their shapes differ."""
    first = rows[0]["sets"]["_gains"]
    for row in rows:
        L = row["sets"].pop("_gains")
        if L.shape != first.shape:
            row["sets"]["gain_difference_to_first"] = None
            continue
        scale = np.maximum(np.abs(first).max(axis=(-1, -2)), 1e-300)
        rel = np.abs(L - first).max(axis=(-1, -2)) / scale
        row["sets"]["gain_difference_to_first"] = {"max": float(rel.max()), "median": float(np.median(rel))}


def run_compare(
    scenario: Any,
    variants: Sequence[str],
    out: str,
    *,
    rollouts: int = 2000,
    alpha: float = 1e-3,
    seed: int = 0,
    envs: int = 10,
    campaign_rollouts: int = 20,
    workers: int | None = None,
    candidates: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Compare ``variants`` of ``scenario`` (see the module docstring); returns the ``compare.json`` data."""
    from ..contract.checks import check_rollouts
    from ..contract.references import check_candidate
    from ..contract.registry import Session
    from ..output.atomic import Outputs, check_output_dir, make_output_dir, remove_created
    from ..scenarios.files import resolve_scenario
    from ..scenarios.scenario import ANALYSIS_KINDS
    from ..simulation.simulate import BIAS_MODELS
    from ..simulation.validate import validate_scenario
    from .campaign import (
        JOURNAL,
        LOCK,
        MAX_CANDIDATES,
        MAX_ENVS,
        MAX_ROLLOUTS,
        MAX_WORKERS,
        OUTPUTS,
        _check_int,
        budget_candidates,
        run_campaign,
    )

    if not 1 <= len(variants) <= MAX_VARIANTS:
        raise InputError(f"--variant: expected 1 to {MAX_VARIANTS} variants, got {len(variants)}")
    parsed = [parse_variant(v) for v in variants]
    # The campaign's own checks, under compare's option names, before any variant's work.
    _check_int("envs", envs, 1, MAX_ENVS)
    _check_int("campaign-rollouts", campaign_rollouts, 1, MAX_ROLLOUTS, " (each rollout batch is held in memory)")
    if candidates is not None:
        _check_int("candidates", candidates, 0, MAX_CANDIDATES)
    if workers is not None:
        _check_int("workers", workers, 1, MAX_WORKERS, " (each worker is a process of its own)")
    check_output_dir(out, ("compare.json", "compare.md"))
    for i in range(len(variants)):
        check_output_dir(Path(out) / f"campaign-{i}", OUTPUTS + (JOURNAL, LOCK))
    session = Session()
    scenarios = [resolve_scenario(scenario, sets, session=session) for sets in parsed]
    stacks = [sc.build(session, ANALYSIS_KINDS) for sc in scenarios]  # every variant is valid before any work
    for sc, stack in zip(scenarios, stacks):
        sc.build(session)
        budget_candidates(sc, candidates)  # a variant's [safeguard] max_candidates, before the first variant's work
        dyn = stack.dynamics
        check_rollouts("--rollouts", rollouts, int(dyn.segment_steps) + int(dyn.fail_safe_steps), dyn, stack.sensor)
        check_candidate(stack, sc.simulation["reference_params"], "[simulation] reference_params")

    def variant_campaign(i: int, sc: Any, **options: Any) -> dict[str, Any] | None:
        """Variant ``i``'s one-scenario campaign into ``OUT/campaign-i``."""
        return run_campaign(
            sc,
            factors=(1.0,),
            envs=envs,
            rollouts=campaign_rollouts,
            seed=seed,
            workers=workers,
            out=str(Path(out) / f"campaign-{i}"),
            candidates=candidates,
            session=session,
            **options,
        )

    for i, sc in enumerate(scenarios):  # every variant's campaign (its journal, if resumed) before any work
        variant_campaign(i, sc, progress=False, check_only=True)
    models = [b for b in BIAS_MODELS if b != "none"]
    created = make_output_dir(out)
    rows = []
    try:
        for i, (label, sc, stack) in enumerate(zip(variants, scenarios, stacks)):
            row: dict[str, Any] = {
                "variant": label,
                "overrides": list(parsed[i]),
                "scenario": sc.name,
                "sets": _sets(stack),
                "coverage": {},
            }
            for model in models:
                rep = validate_scenario(stack, rollouts, model, seed, alpha, sc.linearization)
                row["coverage"][model] = {
                    k: rep[k] for k in ("min_coverage", "nominal", "lower_bound", "passed", "rollouts", "alpha")
                }
                row["coverage"][model]["tightness"] = rep["tightness"]
            camp = variant_campaign(i, sc, progress=progress)
            assert camp is not None  # not check_only
            entry = camp["scenarios"][0]
            sg, direct = entry["safeguarded"], entry["direct"]
            row["campaign"] = {
                "envs": envs,
                "rollouts_per_env": campaign_rollouts,
                "safeguarded": {
                    k: sg[k]
                    for k in (
                        "goal_fraction",
                        "failsafe_fraction",
                        "safe_fraction",
                        "collisions",
                        "planning_time_per_segment_s",
                        "candidates_per_segment",
                        "path_length",
                        "risk_bound",
                    )
                },
                "direct": {k: direct[k] for k in ("goal_fraction", "safe_fraction", "collisions", "risk_bound")},
            }
            rows.append(row)
    except BaseException:
        remove_created(created)
        raise
    _gain_differences(rows)
    data = {"scenario": scenarios[0].name, "rollouts": rollouts, "alpha": alpha, "seed": seed, "variants": rows}
    with Outputs(out) as outputs:
        outputs.add("compare.json", json.dumps(to_plain(data), indent=2, allow_nan=False) + "\n")
        outputs.add("compare.md", compare_markdown(data))
        outputs.commit()
    return data


def compare_markdown(data: dict[str, Any]) -> str:
    """The comparison as a Markdown table, one column per variant."""
    rows = data["variants"]
    head = "| | " + " | ".join(f"`{r['variant']}`" for r in rows) + " |\n|---|" + "---|" * len(rows) + "\n"

    def line(name: str, values: list[str]) -> str:
        return f"| {name} | " + " | ".join(values) + " |\n"

    out = head
    out += line("position half-width, mean over steps (m)", [f"{r['sets']['mean_half_width']:.4f}" for r in rows])
    out += line("position half-width, max over steps (m)", [f"{r['sets']['max_half_width']:.4f}" for r in rows])

    def gain(r: dict[str, Any]) -> str:
        g = r["sets"].get("gain_difference_to_first")
        return "—" if g is None else f"{g['max']:.2g} (median {g['median']:.2g})"

    out += line(f"estimator gain vs `{rows[0]['variant']}`, max relative difference", [gain(r) for r in rows])
    for model in rows[0]["coverage"]:
        out += line(
            f"min coverage, bias `{model}`",
            [
                f"{r['coverage'][model]['min_coverage']:.4f} ({'pass' if r['coverage'][model]['passed'] else 'FAIL'})"
                for r in rows
            ],
        )
        out += line(
            f"tightness scale, bias `{model}`: position / state, worst step (mean)",
            [_tightness(r["coverage"][model]["tightness"]) for r in rows],
        )
    out += line("safeguarded goal fraction", [f"{r['campaign']['safeguarded']['goal_fraction']:.3f}" for r in rows])
    out += line(
        "safeguarded fail-safe fraction", [f"{r['campaign']['safeguarded']['failsafe_fraction']:.3f}" for r in rows]
    )
    out += line("safeguarded collisions", [f"{r['campaign']['safeguarded']['collisions']}" for r in rows])
    out += line(
        "planning time per segment (ms)",
        [f"{1e3 * r['campaign']['safeguarded']['planning_time_per_segment_s']:.1f}" for r in rows],
    )
    out += line(
        "candidates per segment", [f"{r['campaign']['safeguarded']['candidates_per_segment']:.1f}" for r in rows]
    )
    out += line(
        "risk bound per plan, mean: safeguarded / planner alone",
        [
            f"{_bound(r['campaign']['safeguarded']['risk_bound'])} / {_bound(r['campaign']['direct']['risk_bound'])}"
            for r in rows
        ],
    )
    out += line(
        "planner alone: goal / safe fraction",
        [
            f"{r['campaign']['direct']['goal_fraction']:.3f} / {r['campaign']['direct']['safe_fraction']:.3f}"
            for r in rows
        ],
    )
    nominal = rows[0]["coverage"][next(iter(rows[0]["coverage"]))]["nominal"]
    env = rows[0]["campaign"]
    out += (
        f"\nCoverage: {data['rollouts']} rollouts per bias model along the scenario's reference, nominal "
        f"{nominal:.4f}, false-alarm rate ≤ {data['alpha']:g} per model. Tightness: per step the smallest scale of "
        "the set about its centre that still holds the nominal fraction of the same rollouts (below 1: the set could "
        "shrink; above 1: it undercovers at that step), a Monte Carlo estimate. Campaign: "
        f"{env['envs']} environments × "
        f"{env['rollouts_per_env']} rollouts at the scenario's uncertainty, seed {data['seed']}.\n"
    )
    return out


def _tightness(t: dict[str, Any]) -> str:
    """One variant's tightness figure for the table: the worst step's scale of the position and the state sets,
    each with its mean over the steps."""

    def num(v: float | None, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)  # None: infinite in compare.json

    return " / ".join(
        f"{num(t[f]['tightness_scale'], '.4g')} ({num(t[f]['mean_scale'], '.3g')})" for f in ("position", "state")
    )


def _bound(value: float | None) -> str:
    """A risk bound for the table: ``n/a`` where the sets claim nothing."""
    return "n/a" if value is None else f"{value:.3g}"
