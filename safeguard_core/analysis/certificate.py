"""The plan certificate: what Algorithm 1 verified, carried as one object to every consumer (DESIGN §9).

A :class:`Certificate` holds, for every executed step ``k`` of a safeguarded plan, the level-``m`` position set the
safeguard checked (the chosen candidates' own sets, never a second analysis), the level ``m_k`` at which the step
is certified clear, the segment it belongs to, and for the whole plan the start covariance ``P0``, the level ``m``,
the linearization mode, what the sets claim (:func:`analysis_claim`) and the scenario fingerprint
(:func:`fingerprint`). The gain schedule that runs is ``Plan.gains``
(:class:`safeguard_core.planning.safeguard.Plan`): each
segment's part of its verified candidate's gains, then the final tail's. ``simulate``, ``run.png``, ``risk_bound``,
``min_level``, ``plan.json`` and ``safeguard verify`` (:mod:`safeguard_core.planning.verify`) all read these; nothing
downstream recomputes gains or sets for the executed plan.

The claim (:data:`CLAIMS`) says what the sets rest on:

- ``"sound"``: bounded linearization errors (``linearization = "zonotope"``) in a set type that declares itself
  sound for bounded quantities (``sound_for_bounded = True``): sound by construction, given the plugins' own
  bounds (remainder, bias). The risk bound is *certified*.
- ``"approximation"``: the paper's ``"gaussian"`` linearization, which enters the Lagrange remainder (a hard bound) as
  a Gaussian with σ = bound / m. Checked by Monte Carlo (``safeguard validate``), not sound by construction; the
  risk bound is reported as an approximation, not as certified.
- ``"none"``: linearization errors ignored (``"off"``), or a set type that declares itself unsound for bounded
  quantities (``sound_for_bounded = False``, e.g. ``gaussian``). No risk bound (``null``, with the reason).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import erfc

from ..contract.errors import PluginError
from ..contract.kinds import ConfidenceShapes, Controller, ProbabilisticSet, Reference

#: What a plan's sets claim, strongest first (see the module docstring).
CLAIMS = ("sound", "approximation", "none")
#: Version of the certificate's JSON layout in plan.json. 2: ``position_sets`` holds the exact parts of
#: ``confidence_shapes`` (``bounded_ellipsoids`` beside ``generators``, ``ellipsoid`` the Gaussian part alone); 1 held
#: ``confidence_parts``, whose ``ellipsoid`` folds any bounded ellipsoid into an outer one.
#: 3: ``continuous`` and, when true, ``intervals`` (the chord deviations and the time-interval sets checked between
#: the steps).
CERTIFICATE_FORMAT = 3
#: Which parts of ``position_sets`` are bounded (worst-case; they do not grow with the level) and which Gaussian.
POSITION_SET_PARTS = {"bounded": ["generators", "bounded_ellipsoids"], "gaussian": ["ellipsoid"]}


def analysis_claim(set_type: Any, linearization: str) -> tuple[str, str]:
    """``(claim, reason)`` of the sets a set type and a linearization mode produce (one of :data:`CLAIMS`)."""
    cls = getattr(set_type, "set_class", type(set_type))
    name = getattr(cls, "kind", "") or cls.__name__
    sound_bounded = getattr(cls, "sound_for_bounded", None)
    if sound_bounded is False:
        return "none", (
            f"set type '{name}' declares sound_for_bounded = False: its sets do not bound worst-case quantities "
            "(the sensor bias, linearization errors)"
        )
    if linearization == "off":
        return "none", 'linearization errors are ignored (linearization = "off")'
    if sound_bounded is not True:
        return "none", f"set type '{name}' does not declare sound_for_bounded: its soundness is unknown"
    if linearization == "gaussian":
        return "approximation", (
            "the Lagrange remainder, a hard bound, enters as a Gaussian with sigma = bound / m (the paper's "
            "approximation): checked by Monte Carlo (safeguard validate), not sound by construction"
        )
    return "sound", (
        f"linearization errors bounded as zonotopes in set type '{name}' (sound_for_bounded = True): sound by "
        "construction, given the plugins' remainder and bias bounds"
    )


def _canonical(data: Any) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def digest(data: Any) -> str:
    """``sha256:<hex>`` of plain JSON data in canonical form (sorted keys, no spaces)."""
    return "sha256:" + hashlib.sha256(_canonical(data)).hexdigest()


def array_digest(arrays: dict[str, np.ndarray]) -> str:
    """``sha256:<hex>`` of named arrays by content (name, dtype, shape and bytes; sorted by name): how a component
    fingerprints its weights (``content_fingerprint``)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()


def world_data(world: Any) -> dict[str, Any]:
    """A world as plain data (what plan.json stores and the fingerprint binds): bounds, start, goal, footprint and
    the obstacles (``box``, ``disk``, ``polygon``; another type is written with its class name and cannot be
    re-checked by ``safeguard verify``)."""

    def obstacle(o: Any) -> dict[str, Any]:
        if callable(getattr(o, "to_dict", None)):  # a moving obstacle: its scenario table
            return dict(o.to_dict())
        if hasattr(o, "half_sizes") and hasattr(o, "center"):
            return {"type": "box", "center": np.asarray(o.center).tolist(), "half_sizes": o.half_sizes.tolist()}
        if hasattr(o, "radius") and hasattr(o, "center"):
            return {"type": "disk", "center": np.asarray(o.center).tolist(), "radius": float(o.radius)}
        if hasattr(o, "vertices"):
            return {"type": "polygon", "vertices": np.asarray(o.vertices).tolist()}
        return {"type": type(o).__name__}

    return {
        "bounds": np.asarray(world.bounds, dtype=float).tolist(),
        "start": np.asarray(world.start, dtype=float).tolist(),
        "goal": {"center": world.goal.center.tolist(), "half_sizes": world.goal.half_sizes.tolist()},
        "footprint": float(world.footprint),
        "obstacles": [obstacle(o) for o in world.obstacles],
    }


def fingerprint(stack: Any, world: Any, linearization: str | None = None) -> tuple[str, dict[str, Any]]:
    """``(fingerprint, data)``: what a plan's verification depends on, hashed (:func:`digest`) — every component's
    plugin, parameters (defaults filled in), distribution and version, and content (an optional
    ``content_fingerprint()`` of the built component, e.g. the planner's weights by hash), the level ``m``, the
    linearization mode and the world. ``data`` is the plain data hashed (for messages)."""
    sc = stack.scenario
    prov = dict(getattr(stack, "provenance", {}) or {})
    components: dict[str, Any] = {}
    for kind, part in stack.parts.items():
        entry = dict(prov.get(kind, {"plugin": type(part).__name__}))
        content = getattr(part, "content_fingerprint", None)
        if callable(content):
            value = content()
            if not isinstance(value, str):
                raise PluginError(
                    f"{kind} {type(part).__name__}.content_fingerprint: expected a string, got {type(value).__name__}"
                )
            entry["content"] = value
        components[kind] = entry
    data = {
        "components": components,
        "m": float(sc.m),
        "linearization": linearization or sc.linearization,
        "world": world_data(world),
    }
    return digest(data), data


class ScheduledGains(Controller):
    """A controller that answers a fixed gain schedule ``K (N, n_u, n_x)`` for the one reference it belongs to: how
    ``safeguard verify`` and the robot run the verified gains instead of asking the controller plugin again."""

    def __init__(self, K: np.ndarray) -> None:
        K = np.array(K, dtype=float)
        if K.ndim != 3 or not np.all(np.isfinite(K)):
            raise PluginError(f"gain schedule: expected finite gains of shape (N, n_u, n_x), got shape {K.shape}")
        K.setflags(write=False)
        self.K = K

    def gains(self, reference: Reference) -> np.ndarray:
        N = reference.n_steps
        if reference.batch_shape != () or N != self.K.shape[0]:
            raise PluginError(
                f"gain schedule: it holds gains for one reference of {self.K.shape[0]} steps, asked for batch shape "
                f"{reference.batch_shape} with {N} steps"
            )
        return np.array(self.K)


def _pad(a: np.ndarray, n: int, axis: int) -> np.ndarray:
    """``a`` zero-padded along ``axis`` to length ``n`` (zero generators, zero ellipsoids)."""
    shape = list(a.shape)
    shape[axis] = n - shape[axis]
    return np.concatenate([a, np.zeros(shape)], axis=axis)


@dataclass(frozen=True)
class SetSpan:
    """The executed steps of one verified candidate: its level-``m`` position sets ``sets`` (batch ``(T_c+1,)``), the
    candidate's step indices that were executed (``local``), and the plan's step index of its step 0 (``offset``)."""

    sets: ProbabilisticSet
    local: np.ndarray
    offset: int


@dataclass(frozen=True)
class Certificate:
    """What Algorithm 1 verified for one executed plan (see the module docstring)."""

    m: float
    linearization: str
    claim: str
    claim_reason: str
    P0: np.ndarray
    spans: tuple[SetSpan, ...]
    levels: np.ndarray  # (T+1,): the level each step's set is certified clear at (>= m)
    segment_of_step: np.ndarray  # (T+1,): the planned segment each step belongs to (tail: the last one's)
    tail_start: int
    fingerprint: str
    fingerprint_data: dict[str, Any] = field(repr=False)
    #: Whether Algorithm 1 checked time-interval sets (``[safeguard] continuous``); then ``chord (T,)`` holds each
    #: executed interval's chord deviation, from which the interval sets are rebuilt exactly (``interval_sets``).
    continuous: bool = False
    chord: np.ndarray | None = None

    def executed_sets(self) -> ProbabilisticSet:
        """The verified position sets of every executed step as one batch ``(T+1,)`` (``__getitem__`` and ``stack``)."""
        from .safety import select

        steps = [select(span.sets, int(k)) for span in self.spans for k in span.local]
        return type(steps[0]).stack(steps)

    def interval_sets(self) -> ProbabilisticSet | None:
        """The time-interval sets ``(T,)`` checked between the executed steps (continuous mode; else None): the
        enclosures of consecutive verified step sets grown by ``chord``
        (:func:`safeguard_core.analysis.intervals.interval_sets`)."""
        if not self.continuous or self.chord is None or self.chord.size == 0:
            return None
        from .intervals import interval_sets

        return interval_sets(self.executed_sets(), self.chord)

    def position_parts(self) -> ConfidenceShapes:
        """The verified level-``m`` position sets of every step, exactly as the set type describes them
        (``confidence_shapes``): ``(c (T+1, p), G (T+1, p, g), F (T+1, k, p, p), E (T+1, p, p))``, the set
        ``{c + G β + Σ_j F_j u_j + E u : |β|∞ <= 1, |u_j|₂ <= 1, |u|₂ <= 1}`` with the bounded parts ``G`` and
        ``F`` and the Gaussian part ``E``; generator and bounded-ellipsoid counts zero-padded to the largest."""
        parts = []
        for span in self.spans:
            c, G, F, E = (np.asarray(a, dtype=float) for a in span.sets.confidence_shapes(self.m))
            b = np.broadcast_shapes(c.shape[:-1], G.shape[:-2], F.shape[:-3], E.shape[:-2])
            # a part may broadcast over the batch (a shared ellipsoid): every step gets its own copy
            c, G, F, E = (np.broadcast_to(a, b + a.shape[-n:]) for a, n in ((c, 1), (G, 2), (F, 3), (E, 2)))
            parts.append((c[span.local], G[span.local], F[span.local], E[span.local]))
        g = max((p[1].shape[-1] for p in parts), default=0)
        k = max((p[2].shape[-3] for p in parts), default=0)
        c = np.concatenate([p[0] for p in parts], axis=0)
        E = np.concatenate([p[3] for p in parts], axis=0)
        G = np.concatenate([_pad(p[1], g, -1) for p in parts], axis=0)
        F = np.concatenate([_pad(p[2], k, -3) for p in parts], axis=0)
        return ConfidenceShapes(c, G, F, E)

    @property
    def risk_bound(self) -> float | None:
        """``min(1, Σ_k erfc(m_k/√2))`` over the executed steps, or None when the sets claim nothing (``"none"``)."""
        if self.claim == "none":
            return None
        return float(min(1.0, float(np.sum(erfc(self.levels / math.sqrt(2.0))))))

    def summary(self) -> dict[str, Any]:
        lv = self.levels
        out: dict[str, Any] = {
            "risk_bound": self.risk_bound,
            "risk_claim": self.claim,
            "min_level": float(np.min(lv)),
            "worst_step": int(np.argmin(lv)),
            "fingerprint": self.fingerprint,
        }
        if self.claim != "sound":
            out["risk_note"] = self.claim_reason
        return out


def _intervals_json(cert: Certificate) -> dict[str, Any] | None:
    """The time-interval sets of a continuous certificate, as ``position_sets`` stores the step sets (None when it
    checked the steps only)."""
    sets = cert.interval_sets()
    if sets is None or cert.chord is None:
        return None
    c, G, F, E = (np.asarray(a, dtype=float) for a in sets.confidence_shapes(cert.m))
    return {
        "level": cert.m,
        "form": "interval k holds every position between steps k and k+1; its parts as position_sets'",
        "chord_deviation": np.asarray(cert.chord).tolist(),
        "center": c.tolist(),
        "generators": G.tolist(),
        "bounded_ellipsoids": F.tolist(),
        "ellipsoid": E.tolist(),
    }


def certificate_json(cert: Certificate) -> dict[str, Any]:
    """The certificate as plan.json stores it (full float precision: ``safeguard verify`` rebuilds and compares)."""
    c, G, F, E = cert.position_parts()
    return {
        "format": CERTIFICATE_FORMAT,
        "fingerprint": cert.fingerprint,
        "fingerprint_data": cert.fingerprint_data,
        "m": cert.m,
        "linearization": cert.linearization,
        "claim": cert.claim,
        "claim_reason": cert.claim_reason,
        "risk_bound": cert.risk_bound,
        "P0": np.asarray(cert.P0).tolist(),
        "levels": np.asarray(cert.levels).tolist(),
        "segment_of_step": np.asarray(cert.segment_of_step).tolist(),
        "continuous": cert.continuous,
        "intervals": _intervals_json(cert),
        "position_sets": {
            "level": cert.m,
            "form": (
                "c + G beta + sum_j F_j u_j + E u, |beta|_inf <= 1, |u_j|_2 <= 1, |u|_2 <= 1 (confidence_shapes at "
                "level m): bounded (worst-case) parts G (generators) and F_j (bounded_ellipsoids), Gaussian part "
                "E = r Sigma^(1/2) (ellipsoid)"
            ),
            "parts": {key: list(names) for key, names in POSITION_SET_PARTS.items()},
            "center": c.tolist(),
            "generators": G.tolist(),
            "bounded_ellipsoids": F.tolist(),
            "ellipsoid": E.tolist(),
        },
    }
