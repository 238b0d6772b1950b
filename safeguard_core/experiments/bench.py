"""The benchmarks ``safeguard bench check`` and ``safeguard bench sets`` run: the safety check's cost per
candidate, the collision checkers' throughput and the cost of order reduction, each returned as a JSON dict.

``bench_check``: the cost of Algorithm 1's safety check, the unit of its sampling budget. One check is what
``Safeguard`` does per candidate: build the reference (segment + fail-safe tail), run the recursive reach from the
segment's start set, and collision-check every step's position set. Candidates start at the scenario's start with
parameters uniform in the dynamics' limits (seed 0), against the scenario's obstacles. Figures are medians of
repeats after a warm-up, measured in one run; the batched and the single checks are sampled round-robin (each
round: one batched call, then five single ones), so that a slow phase of a shared machine hits both alike, and
there are 101 rounds by default, about 4 s: the shared 2-core machine has slow phases of about a second, and a
bench shorter than a few of them sits in one (7 rounds left the median of a batch anywhere between 47 and 128 µs
per candidate; 21 rounds gave 32 to 73 in eight runs; 101 rounds gave 30.5 to 31.4 in five):

- ``check_us_per_candidate``: a batch of ``--batch`` candidates in one call, per candidate, in the scenario's mode
  (``[safeguard] continuous``);
- ``point_check_us_per_candidate`` and ``continuous_check_us_per_candidate``: the same batch checked at the time
  steps only and with time-interval sets (sampled in the same rounds), and their ratio ``continuous_over_point``;
- ``single_check_ms``: one candidate per call;
- ``candidates_per_segment_budget``: how many batched checks fit in one segment's duration
  (``segment_steps · dt``; the rover: 3 s), the budget a wall-clock ``max_seconds`` buys;
- with ``--memory N``: the peak of traced allocations (``tracemalloc``; numpy's buffers) of one call checking
  ``N`` candidates, total and per candidate (the check works in chunks of ``safeguard.CHECK_CHUNK`` candidates,
  fewer for long candidates: ``Safeguard.check_chunk``, reported as ``chunk``).

``bench_sets``: the throughput of the collision checkers and the cost of order reduction. Figures are medians
over repeats, measured in one run (``time.perf_counter``). The scene mirrors the reference scenario: 1000
candidates × 26 steps of 2-D position sets (30 generators + covariance) against the scenario's two boxes. The 3-D
figure (``exact3d_*``) checks 500 candidates × 26 steps of 3-D sets (60 generators + a full covariance) against two
boxes: 30 % of the sets anywhere in a 8 m cube (mostly far), the rest around a box face, edge or corner
(straddling or just missing it, like the 2-D ``near`` scene).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .timing import median_time


#: Single checks per round of ``bench_check`` (each round: one batched check, then these).
SINGLE_PER_ROUND = 5


def bench_check(repeats: int = 101, batch: int = 1000, memory: int = 0, scenario: Any = None) -> dict[str, Any]:
    """The figures of ``safeguard bench check`` (the module docstring) as a dict."""
    from ..analysis.reach import initial_start
    from ..analysis.threads import thread_count
    from ..contract.registry import Session
    from ..planning.safeguard import Safeguard
    from ..scenarios.files import resolve_scenario

    from ..planning.safeguard import SafeguardConfig

    sc = resolve_scenario(scenario)
    stack = sc.build(Session())
    guard = Safeguard(stack)
    guard.warm_up()
    modes = {flag: Safeguard(stack, SafeguardConfig.from_scenario(sc, continuous=flag)) for flag in (False, True)}
    dyn = stack.dynamics
    start = initial_start(stack.set_type, guard.P0, sc.m, dyn.n_x)
    x0 = np.asarray(sc.world.start, dtype=float)
    rng = np.random.default_rng(0)
    params = rng.uniform(dyn.param_low, dyn.param_high, size=(batch, dyn.n_params))
    one = params[:1]
    _, safe = guard._candidates(x0, params, start, 0)  # warm-up
    guard._candidates(x0, one, start, 0)
    for g in modes.values():
        g._candidates(x0, params, start, 0)
    t_batch: list[float] = []
    t_single: list[float] = []
    t_mode: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        t0 = time.perf_counter()
        guard._candidates(x0, params, start, 0)
        t_batch.append(time.perf_counter() - t0)
        for flag, g in modes.items():
            t0 = time.perf_counter()
            g._candidates(x0, params, start, 0)
            t_mode[flag].append(time.perf_counter() - t0)
        for _ in range(SINGLE_PER_ROUND):
            t0 = time.perf_counter()
            guard._candidates(x0, one, start, 0)
            t_single.append(time.perf_counter() - t0)
    batched, single = float(np.median(t_batch)), float(np.median(t_single))
    per = batched / batch
    point, cont = (float(np.median(t_mode[f])) / batch for f in (False, True))
    segment_s = float(dyn.segment_steps) * float(dyn.dt)
    out: dict[str, Any] = {
        "scenario": sc.name,
        "check_us_per_candidate": per * 1e6,
        "continuous": guard.continuous,
        "point_check_us_per_candidate": point * 1e6,
        "continuous_check_us_per_candidate": cont * 1e6,
        "continuous_over_point": cont / point,
        "single_check_ms": single * 1e3,
        "candidates_per_segment_budget": int(math.floor(segment_s / per)),
        "segment_duration_s": segment_s,
        "batch": batch,
        "safe_fraction": float(np.mean(safe)),
        "steps_per_candidate": int(dyn.segment_steps) + int(dyn.fail_safe_steps),
        "chunk": guard.check_chunk(int(dyn.segment_steps) + int(dyn.fail_safe_steps)),  # candidates per reach call
        "repeats": repeats,
        "threads": thread_count(),
    }
    if memory:
        import tracemalloc

        many = np.random.default_rng(1).uniform(dyn.param_low, dyn.param_high, size=(memory, dyn.n_params))
        tracemalloc.start()
        try:
            t0 = time.perf_counter()
            guard._candidates(x0, many, start, 0)
            elapsed = time.perf_counter() - t0
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        out.update(
            {
                "memory_candidates": memory,
                "memory_peak_mb": peak / 2**20,
                "memory_kb_per_candidate": peak / memory / 1024,
                "memory_check_us_per_candidate": elapsed / memory * 1e6,
            }
        )
    return out


def _scene(rng: np.random.Generator, n: int, T: int, g: int, near: bool):
    """Rover-like position sets along random arcs (``near``: every set straddles an obstacle edge)."""
    if near:
        c = np.empty((n, T, 2))
        side = rng.integers(0, 4, size=(n, T))
        t = rng.uniform(-0.8, 0.8, size=(n, T))
        off = 0.8 + rng.uniform(0.0, 0.3, size=(n, T))
        base = np.where(rng.random((n, T)) < 0.5, 0, 1)
        centres = np.array([[-1.5, 0.5], [1.5, -0.9]])[base]
        ux = np.select([side == 0, side == 1, side == 2], [off, -off, t], t)
        uy = np.select([side == 0, side == 1, side == 2], [t, t, off], -off)
        c[..., 0] = centres[..., 0] + ux
        c[..., 1] = centres[..., 1] + uy
    else:
        x0 = np.stack([rng.uniform(-7, -5, n), rng.uniform(-1, 1, n)], -1)
        th0 = rng.uniform(-0.6, 0.6, n)
        om = rng.uniform(-0.5, 0.5, n)
        k = np.arange(T)
        th = th0[:, None] + om[:, None] * 0.2 * k
        c = x0[:, None, :] + np.cumsum(np.stack([np.cos(th), np.sin(th)], -1) * 0.5 * 0.2 * 3, axis=1)
    G = rng.normal(size=(n, T, 2, g)) * 0.01
    A = rng.normal(size=(n, T, 2, 2)) * 0.03
    S = A @ np.swapaxes(A, -1, -2) + 1e-4 * np.eye(2)
    return c, G, S


def _scene_3d(rng: np.random.Generator, n: int, T: int, g: int, boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3-D sets around ``boxes`` (half sizes 0.8): set extents ~0.6; centres 0.8–1.7 from a box centre along one
    axis and up to 1.2 along the others (faces, edges, corners), 30 % anywhere in ``[-4, 4]³``."""
    side = rng.integers(0, 3, size=(n, T))
    u = rng.uniform(-1.2, 1.2, size=(n, T, 3))
    off = rng.choice([-1.0, 1.0], size=(n, T)) * (0.8 + rng.uniform(0.0, 0.9, size=(n, T)))
    np.put_along_axis(u, side[..., None], off[..., None], axis=-1)
    centres = np.stack([b.center for b in boxes])[rng.integers(0, len(boxes), size=(n, T))]
    c = centres + u
    far = rng.random((n, T)) < 0.3
    c[far] = rng.uniform(-4.0, 4.0, size=(int(far.sum()), 3))
    G = rng.normal(size=(n, T, 3, g)) * 0.01
    A = rng.normal(size=(n, T, 3, 3)) * 0.03
    S = A @ np.swapaxes(A, -1, -2) + 1e-4 * np.eye(3)
    return c, G, S


def bench_sets(repeats: int = 5, seed: int = 0) -> dict[str, Any]:
    """Run the set/checker benchmark and return its figures (``repeats >= 1``: a median of nothing is NaN)."""
    from ..contract.checks import as_int
    from ..contract.registry import Session
    from ..contract.world import Box

    repeats = as_int("repeats", repeats, low=1)
    # the reference components, found by their registered names like any plugin's (the core imports none)
    session = Session()
    exact = session.build("collision_checker", "exact", {})
    fcl = session.build("collision_checker", "fcl", {})
    wrap = session.build("set_type", "probzonotope", {}).wrap

    rng = np.random.default_rng(seed)
    boxes = [Box(np.array([-1.5, 0.5]), np.array([0.8, 0.8])), Box(np.array([1.5, -0.9]), np.array([0.8, 0.8]))]
    n, T, g = 1000, 26, 30
    out: dict[str, Any] = {
        "seed": seed,
        "repeats": repeats,
        "candidates": n,
        "steps": T,
        "obstacles": 2,
        "generators": g,
    }
    for label, near in (("", False), ("_near", True)):
        c, G, S = _scene(rng, n, T, g, near)
        sets = wrap(c, G, S)
        dt = median_time(lambda: exact.disjoint(sets, boxes, 3.0), repeats)
        out[f"exact_checks_per_s{label}"] = n * T * len(boxes) / dt
        out[f"exact_batch_s{label}"] = dt
        out[f"exact_disjoint_fraction{label}"] = float(np.mean(exact.disjoint(sets, boxes, 3.0)))
        if near and hasattr(exact, "geometry_only"):  # the exact geometry alone, certificates bypassed
            cf, Gf, Qf = c.reshape(-1, 2), G.reshape(-1, 2, g), 3.4394**2 * S.reshape(-1, 2, 2)
            dt = median_time(lambda: exact.geometry_only(cf, Gf, Qf, boxes[0]), repeats)
            out["exact_core_checks_per_s"] = n * T / dt
    # 3-D exact checker (compiled whitened GJK): 500 candidates x 26 steps, 60 generators + full covariance, 2 boxes
    half3 = np.array([0.8, 0.8, 0.8])
    boxes3 = [Box(np.array([-1.5, 0.5, 0.0]), half3), Box(np.array([1.5, -0.9, 0.3]), half3)]
    n3, g3 = 500, 60
    sets3 = wrap(*_scene_3d(rng, n3, T, g3, boxes3))
    dt = median_time(lambda: exact.disjoint(sets3, boxes3, 3.0), repeats)
    out["exact3d_generators"] = g3
    out["exact3d_pairs"] = n3 * T * len(boxes3)
    out["exact3d_checks_per_s"] = n3 * T * len(boxes3) / dt
    out["exact3d_batch_s"] = dt
    out["exact3d_disjoint_fraction"] = float(np.mean(exact.disjoint(sets3, boxes3, 3.0)))
    # fcl on a slice of the realistic scene (one fcl call per set x obstacle)
    c, G, S = _scene(rng, 20, T, g, False)
    few = wrap(c, G, S)
    dt = median_time(lambda: fcl.disjoint(few, boxes, 3.0), max(1, repeats // 2))
    out["fcl_checks_per_s"] = 20 * T * len(boxes) / dt
    out["fcl_vs_exact_agree"] = float(np.mean(fcl.disjoint(few, boxes, 3.0) == exact.disjoint(few, boxes, 3.0)))
    # order reduction of the reach hot loop: 8-D joint deviation, 80 + 8 generators -> order 10 (80)
    d, gg, nb = 8, 88, 1000
    Gb = rng.normal(size=(nb, d, gg)) * rng.uniform(0.01, 1.0, size=(nb, 1, gg))
    zb = wrap(np.zeros((nb, d)), Gb, None)
    z1 = wrap(np.zeros(d), Gb[0], None)
    for method in ("girard", "pca"):
        out[f"{method}_reduce_us_batched_per_set"] = 1e6 * median_time(lambda: zb.reduce(10, method), repeats) / nb
        out[f"{method}_reduce_us_single"] = 1e6 * median_time(lambda: z1.reduce(10, method), repeats * 20)
    # tightness: mean support over random directions, pca relative to girard (< 1: pca tighter)
    L = rng.normal(size=(64, 1, d))
    hg = zb.reduce(10, "girard").support(L, 3.0)
    hp = zb.reduce(10, "pca").support(L, 3.0)
    h0 = zb.support(L, 3.0)
    out["girard_support_inflation"] = float(np.mean(hg / h0))
    out["pca_support_inflation"] = float(np.mean(hp / h0))
    out["girard_reduce_us"] = out["girard_reduce_us_batched_per_set"]
    # fused map_add + reduce step of the hot loop (1000 candidates, 8-D)
    M = np.eye(d) * 0.99 + rng.normal(size=(nb, d, d)) * 0.01
    Gn = rng.normal(size=(nb, d, 8)) * 0.01
    Sn = np.eye(d) * 1e-4
    state = {"z": wrap(np.zeros((nb, d)), Gb[..., :80], np.eye(d) * 1e-3)}

    def step() -> None:
        state["z"] = state["z"].map_add(M, Gn, Sn).reduce(10)

    out["map_add_reduce_us_per_step_batch1000"] = 1e6 * median_time(step, repeats * 4)
    return out
