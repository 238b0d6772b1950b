"""``safeguard verify``: an independent checker of a plan certificate, like a proof checker.

From plan.json alone and a named scenario it rebuilds the analysis (Eqn 13) from ``P0`` along the executed
reference, running the file's own gain schedule (:class:`~safeguard_core.analysis.certificate.ScheduledGains`), and
checks
every claim the certificate makes:

- ``world``, ``level``, ``linearization``, ``P0``, ``dt``: the plan was made in the scenario's ``[world]`` (or, with
  ``--world file``, in the world the file carries) with the scenario's level, linearization, start covariance and
  time step;
- ``fingerprint``: the scenario's components, parameters, versions, weights, level, linearization and the world
  hash to the certificate's fingerprint (and the fingerprint to its own data);
- ``start``: the reference starts at the world's start;
- ``dynamics``: ``x̃_{k+1} = f(x̃_k, ũ_k)`` with the dynamics' own ``step`` at every step;
- ``at rest``: the plan ends in a state the fail-safe holds still (the robot stops there);
- ``sets``: the rebuilt level-``m`` position sets equal the certificate's, part by part (centres, generators, bounded
  ellipsoids and the Gaussian ellipsoid of ``confidence_shapes``), so the file's gains are the ones the sets were
  computed with;
- ``clear``: every rebuilt level-``m`` set misses every obstacle (the collision checker, Eqn 14);
- ``rest``: the last set misses every place a moving obstacle may occupy after the plan (``Moving.forever``);
- ``levels``: each step's certified level ``m_k > m`` holds on the rebuilt risk analysis (reach at ``RISK_LEVEL``);
- ``intervals`` (a certificate with ``continuous: true``): the rebuilt chord deviations and time-interval sets equal
  the certificate's, every rebuilt level-``m`` interval set misses every obstacle, and each interval is clear at the
  larger level of its two steps on the rebuilt risk analysis (what the steps' levels claim between the steps);
- ``risk bound``: ``risk_bound = min(1, Σ erfc(m_k/√2))``, and the claim matches what the set type and
  linearization support (``null`` where they claim nothing).

Each failed claim is one line; the command exits 0 only if every claim holds. A file that is not a plan.json
(not JSON, a missing key, a field of the wrong type) is bad input: one line, exit 2.
"""

from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import erfc

from ..analysis.certificate import CERTIFICATE_FORMAT, ScheduledGains, analysis_claim, digest, fingerprint, world_data
from ..analysis.reach import reach_with_stack
from ..analysis.risk import M_CAP, RISK_LEVEL, level_cap
from ..analysis.safety import can_select, checked_answer, finite_sets, select
from ..contract.errors import InputError, SafeguardError, describe_exception
from ..contract.kinds import Reference
from ..contract.references import CONSISTENCY_TOL, check_at_rest, consistency_gap
from ..contract.world import World, bound_obstacles
from ..contract.world import world_from_table as _world

#: Largest plan.json read (a 20-segment rover plan is about 1 MB).
MAX_PLAN_BYTES = 512 * 2**20
#: Rebuilt sets must equal the certificate's to this, relative to the largest entry of the step's set.
SET_TOL = 1e-9


@dataclass(frozen=True)
class PlanFile:
    """The parts of a plan.json entry that ``verify`` checks."""

    world: World
    x: np.ndarray
    u: np.ndarray
    K: np.ndarray
    dt: float
    tail_start: int
    cert: dict[str, Any]


def read_plan_file(path: str | os.PathLike[str], plan: str = "safeguarded") -> PlanFile:
    """Read and shape-check one plan of a plan.json; a one-line :class:`~safeguard_core.contract.errors.InputError`
    otherwise."""
    p = Path(path)
    try:
        st = p.stat()  # through a symlink: what it points to must be a regular file
    except OSError:
        raise InputError(f"{p}: expected a plan.json file, but no such file exists") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{p}: expected a plan.json file, got {'a directory' if p.is_dir() else 'not a regular file'}")
    if st.st_size > MAX_PLAN_BYTES:
        raise InputError(f"{p}: expected a plan.json of at most {MAX_PLAN_BYTES // 2**20} MiB, got {st.st_size} bytes")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"{p}: not a plan.json (not valid JSON: {str(exc).splitlines()[0]})") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read it ({exc.strerror or exc})") from None
    where = f"{p}"
    if not isinstance(data, dict) or not isinstance(data.get("plans"), dict):
        raise InputError(f"{where}: not a plan.json (expected an object with 'plans', as `safeguard run` writes)")
    plans = data["plans"]
    if plan not in plans:
        raise InputError(f"{where}: no plan {plan!r}; the file has {', '.join(map(repr, plans)) or 'none'}")
    entry = plans[plan]
    if not isinstance(entry, dict):
        raise InputError(f"{where}: plans.{plan}: expected an object, got {type(entry).__name__}")
    cert = entry.get("certificate")
    if not isinstance(cert, dict):
        raise InputError(
            f"{where}: plans.{plan} has no certificate"
            + (" (the planner alone is not verified)" if plan == "direct" else " (written by an older version?)")
        )
    fmt = cert.get("format")
    if type(fmt) is not int or fmt != CERTIFICATE_FORMAT:
        older = type(fmt) is int and 0 < fmt < CERTIFICATE_FORMAT
        raise InputError(
            f"{where}: plans.{plan}.certificate: expected format {CERTIFICATE_FORMAT}, got {cert.get('format')!r}"
            + (" (written by an older version: re-plan with `safeguard run`)" if older else "")
        )
    if not isinstance(data.get("world"), dict):
        raise InputError(f"{where}: expected a 'world' object (start, bounds, goal, obstacles), got none")
    try:
        world = _world(_world_table(data["world"]))
    except SafeguardError as exc:
        raise InputError(f"{where}: world: {exc}") from None

    def array(name: str, value: Any, ndim: int) -> np.ndarray:
        a = numbers(value)
        if a is None:
            raise InputError(f"{where}: plans.{plan}.{name}: expected a {ndim}-D array of numbers")
        if a.ndim != ndim and not (a.size == 0 and ndim > 1):
            raise InputError(f"{where}: plans.{plan}.{name}: expected a {ndim}-D array, got shape {a.shape}")
        return a

    x = array("x_ref", entry.get("x_ref"), 2)
    u = array("u_ref", entry.get("u_ref"), 2)
    K = array("K", entry.get("K"), 3)
    dt, tail = entry.get("dt"), entry.get("tail_start")
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not dt > 0:
        raise InputError(f"{where}: plans.{plan}.dt: expected a time step > 0, got {dt!r}")
    if not isinstance(tail, int) or isinstance(tail, bool):
        raise InputError(f"{where}: plans.{plan}.tail_start: expected an integer, got {tail!r}")
    return PlanFile(world, x, u, K, float(dt), tail, cert)


def numbers(value: Any) -> np.ndarray | None:
    """``value`` as a float array when it is a (nested, rectangular) list of JSON numbers — not strings, not
    booleans — else None."""
    try:
        a = np.asarray(value)
    except (TypeError, ValueError):
        return None
    if a.dtype.kind not in "iuf" and not (a.size == 0 and a.dtype.kind in "f"):
        return None
    return np.array(a, dtype=float)


def _world_table(w: dict[str, Any]) -> dict[str, Any]:
    """plan.json's world as a scenario ``[world]`` table (the scenario's own parser checks it, obstacles included:
    a type ``verify`` cannot re-check is bad input there)."""
    return {k: w[k] for k in ("bounds", "start", "goal", "footprint", "obstacles") if k in w}


def _diff(a: Any, b: Any, path: str = "") -> list[str]:
    """Paths where two plain-data trees differ (for the fingerprint message)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))
        return out
    return [] if a == b else [path or "(all)"]


def verify_plan(stack: Any, plan: PlanFile, world: str = "scenario") -> list[str]:
    """Every failed claim of ``plan`` against the built scenario ``stack``, one line each (empty: all hold).

    ``world``: ``"scenario"`` (default) — the plan must have been made in the scenario's ``[world]`` (what
    ``safeguard run`` does), so that the obstacles checked are the user's, not the file's; ``"file"`` — re-check it
    in the world the file carries (a plan made in a world the task sampled), which the fingerprint binds but nothing
    else vouches for. A check that cannot even run on the file's data is a failed claim too, never a crash."""
    try:
        return _verify(stack, plan, world)
    except (SafeguardError, ArithmeticError, ValueError, TypeError, AttributeError, IndexError, KeyError) as exc:
        return [f"certificate: cannot be checked ({describe_exception(exc)})"]


def _verify_intervals(
    cert: dict[str, Any],
    res_m: Any,
    analysis: Any,
    levels: np.ndarray,
    m: float,
    T: int,
    obstacles: tuple[Any, ...],
    foot: float,
    checker: Any,
    who: str,
) -> list[str]:
    """The ``intervals`` claims of a continuous certificate (module docstring)."""
    from ..analysis.intervals import interval_sets
    from ..analysis.safety import interval_disjoint

    iv = cert.get("intervals")
    stored = {k: numbers(iv.get(k)) for k in ("chord_deviation", "center", "ellipsoid")} if isinstance(iv, dict) else {}
    if any(v is None for v in stored.values()) or not stored:
        return ["intervals: a continuous certificate needs intervals (chord_deviation, center, ellipsoid) as numbers"]
    chord0, c0, E0 = stored["chord_deviation"], stored["center"], stored["ellipsoid"]
    assert chord0 is not None and c0 is not None and E0 is not None  # checked above
    chord = np.asarray(res_m.chord, dtype=float)
    if chord0.shape != (T,) or not np.all(np.abs(chord - chord0) <= SET_TOL * np.maximum(1.0, np.abs(chord0))):
        return [
            f"intervals: the rebuilt chord deviations differ from the certificate's ({T} intervals expected, got "
            f"{chord0.shape[0] if chord0.ndim == 1 else chord0.shape})"
        ]
    inter = interval_sets(res_m.position, chord)
    c, _, _, E = (np.asarray(a, dtype=float) for a in inter.confidence_shapes(m))
    c, E = np.broadcast_to(c, (T,) + c.shape[-1:]), np.broadcast_to(E, (T,) + E.shape[-2:])
    if c0.shape != c.shape or E0.shape != E.shape:
        return [f"intervals: expected interval sets for the plan's {T} intervals, got centres of shape {c0.shape}"]
    scale = np.maximum(1.0, np.max(np.abs(c0), axis=-1))
    err = np.maximum(np.max(np.abs(c - c0), axis=-1), np.max(np.abs(E - E0), axis=(-2, -1))) / scale
    fails = []
    off = np.flatnonzero(~(err <= SET_TOL))
    if off.size:
        fails.append(
            f"intervals: the rebuilt level-{m:g} interval sets differ from the certificate's at {off.size} "
            f"interval(s), first at {int(off[0])} (relative {float(err[off[0]]):.3g})"
        )
    if not obstacles:
        return fails
    ti = np.arange(T)
    clear = interval_disjoint(checker, inter, obstacles, m, ti, foot, who, (T,))
    if not np.all(clear):
        fails.append(
            f"clear: the rebuilt level-{m:g} interval sets touch an obstacle at {int(np.sum(~clear))} interval(s), "
            f"first between steps {int(np.flatnonzero(~clear)[0])} and {int(np.flatnonzero(~clear)[0]) + 1}"
        )
    need = np.maximum(levels[:-1], levels[1:])  # an interval vouches for both its steps' levels
    high = need > 0.0  # every level: in continuous mode the risk analysis alone vouches for them
    if np.any(high):
        wide = analysis(RISK_LEVEL)
        wide_int = interval_sets(wide.position, np.asarray(wide.chord, dtype=float))
        bad = []
        for level in np.unique(need[high]):
            idx = np.flatnonzero(need == level)
            ans = interval_disjoint(
                checker, select(wide_int, idx), obstacles, float(level), idx, foot, who, (idx.size,)
            )
            bad += idx[~ans].tolist()
        if bad:
            fails.append(
                f"levels: {len(bad)} interval(s) are not clear at the larger level of their two steps on the rebuilt "
                f"risk analysis, first between steps {min(bad)} and {min(bad) + 1}"
            )
    return fails


def _verify(stack: Any, plan: PlanFile, world: str) -> list[str]:
    fails: list[str] = []
    dyn = stack.dynamics
    sc = stack.scenario
    cert = plan.cert
    n_x, n_u = int(dyn.n_x), int(dyn.n_u)
    x, u, K = plan.x, plan.u, plan.K
    if u.size == 0 and x.shape[:1] == (1,):  # a plan that failed safe at once: JSON [] has lost the shapes
        u, K = u.reshape(0, n_u), K.reshape(0, n_u, n_x)
    T = u.shape[0] if u.ndim == 2 else -1

    lin = cert.get("linearization")
    if world == "scenario":
        mine, theirs = world_data(sc.world), world_data(plan.world)
        if mine != theirs:
            where = _diff(theirs, mine)
            fails.append(
                f"world: the plan's world is not the scenario's [world] (differs in: {', '.join(where[:6])}); "
                "verify --world file re-checks it in the file's own world"
            )
    # the analysis the certificate claims must be the scenario's own: level, linearization, P0, time step
    if cert.get("m") != sc.m:
        fails.append(f"level: the certificate's m is {cert.get('m')!r}, the scenario's m is {sc.m:g}")
    if lin != sc.linearization:
        fails.append(
            f"linearization: the certificate's is {lin!r}, the scenario's is {sc.linearization!r} "
            f"(--set scenario.linearization={lin} if the plan was made so)"
        )
    P0_file = numbers(cert.get("P0"))
    if P0_file is None or not np.array_equal(P0_file, np.asarray(stack.estimator.P0, dtype=float)):
        fails.append("P0: the certificate's start covariance is not the scenario estimator's P0")
    if plan.dt != float(dyn.dt):
        fails.append(f"dt: the plan's time step is {plan.dt!r}, the dynamics' is {float(dyn.dt)!r}")
    fp, data = fingerprint(stack, plan.world, lin if isinstance(lin, str) else None)
    try:
        own = digest(cert.get("fingerprint_data"))
    except (TypeError, ValueError):  # NaN or another non-JSON value in it
        own = None
    if cert.get("fingerprint") != own:
        fails.append("fingerprint: the certificate's fingerprint is not the hash of its own fingerprint_data (edited)")
    if cert.get("fingerprint") != fp:
        where = _diff(cert.get("fingerprint_data"), data)
        fails.append(
            f"fingerprint: the plan was not made with this scenario (differs in: {', '.join(where[:6]) or 'the hash'}"
            + (", ..." if len(where) > 6 else "")
            + ")"
        )
    if any(f.split(":", 1)[0] in ("level", "linearization", "P0", "dt") for f in fails):
        return fails  # the analysis the file claims is not the scenario's: nothing below would check the user's
    # the shapes every other claim needs
    if x.shape != (T + 1, n_x) or u.shape != (T, n_u) or K.shape != (T, n_u, n_x):
        fails.append(
            f"shapes: expected x_ref (N+1, {n_x}), u_ref (N, {n_u}) and K (N, {n_u}, {n_x}), got {x.shape}, "
            f"{u.shape} and {K.shape}"
        )
        return fails
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u)) and np.all(np.isfinite(K))):
        fails.append("numbers: expected finite states, inputs and gains, got NaN or infinity")
        return fails
    start = np.asarray(plan.world.start, dtype=float)
    if not np.array_equal(x[0], start):
        fails.append(f"start: the reference starts at {x[0].tolist()}, the world's start is {start.tolist()}")
    gap = consistency_gap(dyn, x, u)
    bad = np.flatnonzero(~(gap <= CONSISTENCY_TOL))
    if bad.size:
        fails.append(
            f"dynamics: x[k+1] = f(x[k], u[k]) fails at {bad.size} step(s), first at step {int(bad[0])} "
            f"(gap {float(gap[bad[0]]):.3g}, tolerance {CONSISTENCY_TOL:g})"
        )
    try:
        check_at_rest(dyn, x[-1], "end")
    except SafeguardError as exc:
        fails.append(f"at rest: the plan does not end at rest ({exc})")
    if not 0 <= plan.tail_start <= T:
        fails.append(f"tail: tail_start {plan.tail_start} is not a step of the plan (0..{T})")

    m = cert.get("m")
    if not isinstance(m, (int, float)) or isinstance(m, bool) or not 0 < float(m) <= 8:
        fails.append(f"level: expected the certificate's m in (0, 8], got {m!r}")
        return fails
    m = float(m)
    if lin not in ("gaussian", "zonotope", "off"):
        fails.append(f"linearization: expected gaussian, zonotope or off, got {lin!r}")
        return fails
    claim, _ = analysis_claim(stack.set_type, lin)
    if cert.get("claim") != claim:
        fails.append(
            f"claim: the certificate claims {cert.get('claim')!r}; the set type and linearization support {claim!r}"
        )
    sets = cert.get("position_sets")
    if isinstance(sets, dict) and "bounded_ellipsoids" not in sets:
        fails.append(
            "certificate: position_sets has no bounded_ellipsoids (a certificate of format 1, from before bounded "
            "ellipsoids?): re-plan with `safeguard run`"
        )
        return fails
    names = ("center", "generators", "bounded_ellipsoids", "ellipsoid")
    arrays = [numbers(cert.get("P0")), numbers(cert.get("levels"))]
    arrays += [numbers(sets.get(k)) for k in names] if isinstance(sets, dict) else []
    if len(arrays) != 6 or any(a is None for a in arrays):
        fails.append(
            "certificate: P0, levels and position_sets (center, generators, bounded_ellipsoids, ellipsoid) must be "
            "arrays of numbers"
        )
        return fails
    P0, levels, c0, G0, F0, E0 = (a for a in arrays if a is not None)
    p = len(dyn.position_dims)
    if G0.size == 0 and G0.ndim < 3 and T >= 0:  # no generators at all: JSON [[], ...] loses the last axis
        G0 = np.zeros((T + 1, p, 0)) if G0.shape[:2] in ((T + 1, p), (T + 1,)) else G0
    if F0.size == 0 and F0.ndim < 4 and T >= 0:  # no bounded ellipsoids: JSON [[], ...] loses the last axes
        F0 = np.zeros((T + 1, 0, p, p)) if F0.shape in ((T + 1, 0), (T + 1,)) else F0
    shapes_ok = levels.shape == (T + 1,) and c0.shape == (T + 1, p) and E0.shape == (T + 1, p, p)
    if not shapes_ok or G0.ndim != 3 or G0.shape[:2] != (T + 1, p):
        fails.append(
            f"certificate: expected levels and position sets for the plan's {T + 1} steps, got levels of shape "
            f"{levels.shape} and centres of shape {c0.shape}"
        )
        return fails
    if F0.ndim != 4 or F0.shape[:1] + F0.shape[2:] != (T + 1, p, p):
        fails.append(
            f"certificate: expected bounded ellipsoids of shape ({T + 1}, k, {p}, {p}) for the plan's {T + 1} steps, "
            f"got shape {F0.shape}"
        )
        return fails
    if P0.shape != (n_x, n_x) or not np.all(np.isfinite(P0)):
        fails.append(f"certificate: expected a finite P0 of shape ({n_x}, {n_x}), got shape {P0.shape}")
        return fails
    if not all(np.all(np.isfinite(a)) for a in (c0, G0, F0, E0)):
        fails.append("sets: the certificate's position sets are not finite")
        return fails
    if not np.all((levels >= 0) & (levels <= M_CAP)):  # NaN fails too
        fails.append(f"levels: expected levels in [0, {M_CAP:g}], got values outside (or NaN)")
        return fails

    ref = Reference(x, u, plan.dt, plan.tail_start if 0 <= plan.tail_start <= T else T)
    schedule = ScheduledGains(K) if T else None
    obstacles = bound_obstacles(plan.world.obstacles, float(dyn.dt))
    foot = float(plan.world.footprint)
    steps = np.arange(T + 1)

    cont = cert.get("continuous")
    if not isinstance(cont, bool):
        fails.append(f"continuous: expected true or false, got {cont!r}")
        return fails
    want_cont = bool(sc.safeguard.get("continuous", True))
    if cont != want_cont:
        fails.append(
            f"continuous: the certificate's is {str(cont).lower()}, the scenario's [safeguard] continuous is "
            f"{str(want_cont).lower()} (--set safeguard.continuous={str(cont).lower()} if the plan was made so)"
        )
        return fails

    def analysis(level: float) -> Any:
        return reach_with_stack(stack, ref, level, controller=schedule, P0=P0, linearization=lin, chord=cont)

    try:
        res_m = analysis(m)
        pos = res_m.position
        c, G, F, E = (np.asarray(a, dtype=float) for a in pos.confidence_shapes(m))
    except SafeguardError as exc:
        fails.append(f"sets: the analysis cannot be rebuilt ({exc})")
        return fails
    b = (T + 1,)
    c, G, F, E = (np.broadcast_to(a, b + a.shape[-n:]) for a, n in ((c, 1), (G, 2), (F, 3), (E, 2)))
    g, k = max(G.shape[-1], G0.shape[-1]), max(F.shape[-3], F0.shape[-3])
    Gp, G0p = (np.concatenate([a, np.zeros(a.shape[:-1] + (g - a.shape[-1],))], -1) for a in (G, G0))
    Fp, F0p = (np.concatenate([a, np.zeros(a.shape[:-3] + (k - a.shape[-3],) + a.shape[-2:])], -3) for a in (F, F0))
    scale = np.maximum(1.0, np.max(np.abs(np.concatenate([c0, E0.reshape(T + 1, -1)], axis=-1)), axis=-1))
    zero = np.zeros(T + 1)
    err = np.maximum.reduce(
        [
            np.max(np.abs(c - c0), axis=-1),
            np.max(np.abs(E - E0), axis=(-2, -1)),
            np.max(np.abs(Gp - G0p), axis=(-2, -1)) if g else zero,
            np.max(np.abs(Fp - F0p), axis=(-3, -2, -1)) if k else zero,
        ]
    ) / np.maximum.reduce(
        [
            scale,
            np.max(np.abs(G0p), axis=(-2, -1)) if g else scale,
            np.max(np.abs(F0p), axis=(-3, -2, -1)) if k else scale,
        ]
    )
    off = np.flatnonzero(~(err <= SET_TOL))
    if off.size:
        fails.append(
            f"sets: the rebuilt level-{m:g} position sets differ from the certificate's at {off.size} step(s), first "
            f"at step {int(off[0])} (relative {float(err[off[0]]):.3g}): the gains, P0 or reference are not the ones "
            "the sets were computed with"
        )
    checker = stack.collision_checker
    who = f"collision checker {type(checker).__name__}.disjoint"
    verified = T > 0 or plan.tail_start > 0
    finite = np.asarray(finite_sets(pos, m), dtype=bool)
    if verified and not np.all(finite):
        fails.append(f"clear: the rebuilt level-{m:g} sets are not finite at {int(np.sum(~finite))} step(s)")
    elif obstacles and verified:
        clear = checked_answer(checker.disjoint(pos, obstacles, m, time_indices=steps, footprint=foot), (T + 1,), who)
        if not np.all(clear):
            first = int(np.flatnonzero(~clear)[0])
            fails.append(
                f"clear: the rebuilt level-{m:g} sets touch an obstacle at {int(np.sum(~clear))} step(s), first at "
                f"step {first}"
            )
    if verified and obstacles and np.all(finite):
        from ..analysis.safety import rest_clear

        rest = rest_clear(pos, checker, obstacles, m, foot, 0)
        if rest is not None and not bool(np.all(rest)):
            fails.append(
                f"rest: the plan's rest state (its last level-{m:g} set) is not clear of every place the moving "
                "obstacles may occupy after the plan ends"
            )
    if cont and T >= 1 and verified:
        fails += _verify_intervals(cert, res_m, analysis, levels, m, T, obstacles, foot, checker, who)
    if verified and not cont and np.any(levels < m):
        fails.append(f"levels: every step of a verified plan is certified at m = {m:g} at least, got {levels.min():g}")
    high = levels > (m if verified else 0.0)
    if np.any(high) and obstacles:
        wide = analysis(RISK_LEVEL).position
        cap = level_cap(wide)
        if np.any(levels[high] > cap):
            fails.append(f"levels: a level above the sets' cap {cap:g}: {levels.max():g}")
        wide_finite = np.asarray(finite_sets(wide, RISK_LEVEL), dtype=bool)
        bad_steps = np.flatnonzero(high & ~wide_finite).tolist()  # a level above m needs a finite wide set
        for level in np.unique(levels[high & wide_finite]):
            idx = np.flatnonzero((levels == level) & wide_finite)
            if can_select(wide):  # only the steps that claim this level (the others may rightly not be finite)
                ans = checker.disjoint(select(wide, idx), obstacles, float(level), time_indices=idx, footprint=foot)
                ok = checked_answer(ans, (idx.size,), who)
            else:
                ans = checker.disjoint(wide, obstacles, float(level), time_indices=steps, footprint=foot)
                ok = checked_answer(ans, (T + 1,), who)[idx]
            bad_steps += idx[~ok].tolist()
        from ..analysis.safety import rest_obstacles

        pieces = rest_obstacles(obstacles, T)
        if pieces and high[-1] and wide_finite[-1] and can_select(wide):  # the rest state after the plan, too
            ans = checker.disjoint(
                select(wide, np.array([T])), pieces, float(levels[-1]), time_indices=np.array([T]), footprint=foot
            )
            if not bool(checked_answer(ans, (1,), who)[0]):
                bad_steps.append(T)
        if bad_steps:
            fails.append(
                f"levels: the certified level of {len(bad_steps)} step(s) does not hold on the rebuilt risk analysis, "
                f"first at step {min(bad_steps)} (m = {levels[min(bad_steps)]:g})"
            )
    bound = cert.get("risk_bound")
    want = None if claim == "none" else float(min(1.0, float(np.sum(erfc(levels / math.sqrt(2.0))))))
    if want is None:
        if bound is not None:
            fails.append(f"risk bound: the sets claim nothing ({claim}), but the certificate states {bound!r}")
    elif isinstance(bound, bool) or not isinstance(bound, (int, float)) or not abs(bound - want) <= 1e-12 * want:
        fails.append(f"risk bound: the levels give {want:.6g}, the certificate states {bound!r}")
    return fails
