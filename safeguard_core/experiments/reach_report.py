"""``safeguard reach``'s report: one candidate's position sets (segment + braking tail) as JSON data and a table."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..contract.references import param_names, position_names, state_names
from ..scenarios.scenario import ANALYSIS_KINDS
from ..simulation.validate import check_finite_result


def analysis_stack(scenario: Any = None) -> Any:
    """The scenario (a name, file or ``Scenario``; default the rover) built with the analysis' components only."""
    from ..contract.registry import Session
    from ..scenarios.files import load_scenario

    return load_scenario(scenario).build(Session(), ANALYSIS_KINDS)


#: Which keys of a ``reach --json`` step are bounded (worst-case; they do not grow with ``m``) and which Gaussian.
REACH_PARTS = {"bounded": ["generators", "ellipsoids"], "gaussian": ["covariance"]}


def reach_json(stack: Any, params: np.ndarray, linearization: str = "gaussian") -> dict[str, Any]:
    """Position sets of one candidate (segment + braking tail) from the scenario's start, as JSON data: per step the
    parts of ``confidence_shapes`` at the scenario's level ``m`` — the bounded ``generators`` (nonzero columns) and
    ``ellipsoids`` (factors ``F`` of ``{F u : |u| <= 1}``, nonzero ones), and the Gaussian part as its
    ``covariance`` ``Σ`` (``E Eᵀ / radius²``; the level-``m`` Gaussian ellipsoid is ``{y : yᵀΣ⁻¹y <= radius²}``)."""
    from ..analysis.reach import reach_with_stack
    from ..contract.references import make_references

    sc = stack.scenario
    ref = make_references(stack.dynamics, sc.world.start, params)
    res = reach_with_stack(stack, ref, linearization=linearization)
    c, G, F, E = (np.asarray(a, dtype=float) for a in res.position.confidence_shapes(sc.m))
    b = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], F.shape[:-3], E.shape[:-2])
    c, G, F, E = (np.broadcast_to(a, b + a.shape[-n:]) for a, n in ((c, 1), (G, 2), (F, 3), (E, 2)))
    from scipy import stats

    from ..analysis.coverage import tail_probability

    r = float(np.sqrt(stats.chi2.isf(tail_probability(sc.m), c.shape[-1])))  # accurate where erf rounds to 1
    cov = E @ np.swapaxes(E, -1, -2) / (r * r)
    check_finite_result("reach", c, G, F, cov, np.array(r))
    steps = []
    for k in range(c.shape[0]):
        g = G[k]
        g = g[:, np.any(g != 0, axis=0)]
        steps.append(
            {
                "k": k,
                "reference": ref.x[k].tolist(),
                "center": c[k].tolist(),
                "generators": g.tolist(),
                "ellipsoids": [f.tolist() for f in F[k] if np.any(f != 0)],
                "covariance": cov[k].tolist(),
                "radius": r,
            }
        )
    dyn = stack.dynamics
    return {
        "params": np.asarray(params).tolist(),
        "param_names": param_names(dyn),
        "state_names": state_names(dyn),
        "position_dims": [int(i) for i in dyn.position_dims],
        "position_names": position_names(dyn),
        "m": sc.m,
        "segment_end": ref.segment_end,
        "dt": ref.dt,
        "linearization": linearization,
        "parts": {key: list(names) for key, names in REACH_PARTS.items()},
        "steps": steps,
    }


def reach_text(data: dict[str, Any]) -> list[str]:
    """``reach``'s table: per step the reference's position coordinates, the number of generators, the number of
    bounded ellipsoids (column ``ells``, only when some step has one) and the standard deviations of the position
    set's Gaussian part (one column per position coordinate, named by ``state_names``)."""
    names, dims = data["position_names"], data["position_dims"]
    ells = any(s.get("ellipsoids") for s in data["steps"])
    lines = [
        f"{'k':>3} "
        + " ".join(f"{n + '_ref':>8}" for n in names)
        + f" {'gens':>5} "
        + (f"{'ells':>5} " if ells else "")
        + " ".join(f"{'sd_' + n:>8}" for n in names)
    ]
    for s in data["steps"]:
        sd = np.sqrt(np.diagonal(np.asarray(s["covariance"])))
        gens = len(s["generators"][0]) if s["generators"] else 0
        lines.append(
            f"{s['k']:>3} "
            + " ".join(f"{s['reference'][i]:8.3f}" for i in dims)
            + f" {gens:>5} "
            + (f"{len(s['ellipsoids']):>5} " if ells else "")
            + " ".join(f"{v:8.4f}" for v in sd)
        )
    return lines
