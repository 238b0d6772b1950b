"""The paper's Fig. 4 campaign: every (Q, R, b̄) factor scenario × the same random environments × both planners.

``run_campaign`` sweeps ``len(factors)**3`` uncertainty scenarios (``Scenario.scaled_uncertainty(q, r, b)``
for every ``q, r, b`` in ``factors``, in ``itertools.product`` order — that order defines the scenario
index). The environments are drawn once from ``default_rng(seed)`` with ``sample_environments`` and are the
same for every scenario. One *work unit* is one (scenario, environment) pair: ``run_episode`` with the
generator ``default_rng(SeedSequence([seed, scenario_index, env_index]))``, so each unit's result depends
only on the campaign parameters and its indices, never on the worker count, backend or completion order
(the timing fields are wall-clock measurements and naturally differ between runs).

Finished units are appended (flushed and fsync'd, one JSON object per line) to ``journal.jsonl`` in the
output directory, after a header line holding the campaign parameters. Rerunning with the same output
directory and parameters skips the finished units; different parameters are refused. A torn last line
(the process was killed mid-write) is discarded, as it was not a finished unit.

Outputs: ``campaign.json``, ``campaign.csv`` (one row per scenario × planner) and ``fig4a.png``.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..errors import InputError, SafeguardError
from ..plain import to_plain
from .episode import PLANNERS

JOURNAL = "journal.jsonl"
JOURNAL_VERSION = 1
BACKENDS = ("local", "ray")
PLANNER_FIELDS = ("safe_fraction", "goal_fraction", "failsafe_fraction", "path_length",
                  "planning_time_per_segment_s", "candidates_per_segment")
TIMING_FIELDS = ("planning_time_per_segment_s", "unit_s", "unit_cpu_s")  # wall-clock: differ between otherwise equal runs
CSV_COLUMNS = ("scenario", "q", "r", "b", "planner") + PLANNER_FIELDS + ("collisions", "rollouts", "envs",
                                                                          "unsafe_envs")


# -- parameters -----------------------------------------------------------------------------------------------
def parse_factors(text: Any) -> tuple[float, ...]:
    """``"1,2,3"`` (or a sequence of numbers) -> ``(1.0, 2.0, 3.0)``: positive finite, distinct, at least one."""
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    if not items or any(isinstance(s, str) and not s for s in items):
        raise InputError(f"--factors: expected a comma-separated list of positive numbers such as 1,2,3, got {text!r}")
    out = []
    for s in items:
        try:
            f = float(s)
        except (TypeError, ValueError):
            raise InputError(f"--factors: expected positive numbers, got {s!r} in {text!r}") from None
        if not (math.isfinite(f) and f > 0):
            raise InputError(f"--factors: expected positive finite numbers, got {s!r} in {text!r}")
        out.append(f)
    if len(set(out)) != len(out):
        raise InputError(f"--factors: expected distinct factors, got {text!r}")
    return tuple(out)


def scenario_grid(factors: Sequence[float]) -> list[tuple[float, float, float]]:
    """The ``(q, r, b)`` factor triples; the list index is the scenario index."""
    return list(itertools.product(factors, repeat=3))


def unit_rng(seed: int, scenario_index: int, env_index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scenario_index), int(env_index)]))


def scenario_fingerprint(scenario: Any) -> str:
    """A hash of everything in a scenario that can change results (components, world, ranges, options)."""
    w = scenario.world
    data = {
        "m": scenario.m, "max_segments": scenario.max_segments, "linearization": scenario.linearization,
        "environments": scenario.environments, "simulation": scenario.simulation,
        "components": scenario.components,
        "world": {"bounds": w.bounds, "goal": [w.goal.center, w.goal.half_sizes], "footprint": w.footprint},
    }
    text = json.dumps(to_plain(data), sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# -- one work unit -------------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}  # per process: Session and the unit spec (set by _init_worker or lazily)


def _limit_threads() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except Exception:  # pragma: no cover - torch is a dependency, but a failing import must not kill the unit
        pass


def _session() -> Any:
    if "session" not in _WORKER:
        from ..registry import Session

        _limit_threads()
        _WORKER["session"] = Session()
    return _WORKER["session"]


def _stack(spec: dict[str, Any], si: int) -> Any:
    cache = _WORKER.setdefault("stacks", {})
    token = spec["token"]
    if cache.get("token") != token:
        cache.clear()
        cache["token"] = token
    if si not in cache:
        q, r, b = spec["grid"][si]
        cache[si] = spec["scenario"].scaled_uncertainty(q, r, b).build(_session())
    return cache[si]


def _work_unit(spec: dict[str, Any], si: int, ei: int) -> dict[str, Any]:
    """Run environment ``ei`` of scenario ``si``; returns the per-planner metrics (plain JSON data).

    The stack of each scenario is built once per worker process and reused: building it is cheap, but
    its LQR gain table (≈ 0.2 s, a pure function of the controller parameters) would otherwise be rebuilt
    for every unit. The stack's only state is such deterministic caches, so a unit's result does not
    depend on which units the worker ran before (the Ray-vs-local test checks this).
    """
    from ..safeguard import SafeguardConfig
    from .episode import run_episode, world_from_environments

    t0, c0 = time.perf_counter(), time.process_time()
    stack = _stack(spec, si)
    sc = stack.scenario
    world = world_from_environments(spec["envs"], ei, sc.world)
    n = int(spec["rollouts"])
    res = run_episode(stack, world, unit_rng(spec["seed"], si, ei), n, bias_model=spec["bias_model"],
                      config=SafeguardConfig(max_candidates=int(spec["candidates"])))
    out: dict[str, Any] = {"scenario": si, "env": ei}
    for name in PLANNERS:
        m = res.metrics[name]
        collided = np.asarray(res.rollouts[name].collided, bool)
        out[name] = {
            "safe_fraction": float(m["safe_fraction"]),
            "goal_fraction": float(m["goal_fraction"]),
            "collisions": int(collided.sum()),
            "failsafe": bool(m["failsafe"]),
            "outcome": str(m["outcome"]),
            "segments": int(m["segments"]),
            "path_length": float(m["path_length"]),
            "planning_time_per_segment_s": float(m["planning_time_per_segment_s"]),
            "candidates_per_segment": float(m["candidates_per_segment"]),
            "faults": [str(f) for f in m["faults"]],
        }
    out["unit_s"] = time.perf_counter() - t0
    out["unit_cpu_s"] = time.process_time() - c0
    return out


def _init_worker(spec: dict[str, Any]) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ["SAFEGUARD_THREADS"] = "1"  # one process per core already: no kernel threads on top
    _WORKER["spec"] = spec
    _session()
    _exit_with_parent()


def _exit_with_parent(poll_s: float = 1.0) -> None:
    """A pool worker whose campaign process was killed (SIGKILL: no shutdown) would otherwise live on,
    blocked on its call queue; a daemon thread ends it once it has been re-parented."""
    import threading

    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="campaign-parent-watch", daemon=True).start()


def _pool_unit(si: int, ei: int) -> dict[str, Any]:
    return _work_unit(_WORKER["spec"], si, ei)


def _ray_unit(spec: dict[str, Any], si: int, ei: int) -> dict[str, Any]:
    return _work_unit(spec, si, ei)


# -- journal --------------------------------------------------------------------------------------------------------
def _read_journal(path: Path, header: dict[str, Any]) -> dict[tuple[int, int], dict[str, Any]]:
    """Finished units of an existing journal with the same header; a torn last line is cut off."""
    if not path.exists() or path.stat().st_size == 0:
        with open(path, "w", encoding="utf-8") as fh:
            _append(fh, {"header": header})
        return {}
    raw = path.read_bytes()
    good = raw.rfind(b"\n") + 1  # everything after the last newline is a torn write
    if good < len(raw):
        with open(path, "r+b") as fh:
            fh.truncate(good)
            fh.flush()
            os.fsync(fh.fileno())
    lines = raw[:good].decode("utf-8", errors="replace").splitlines()
    try:
        first = json.loads(lines[0])["header"] if lines else None
    except (ValueError, KeyError, TypeError):
        first = None
    if first is None:
        raise InputError(f"--out: {path} is not a campaign journal; use a new --out directory")
    if first != header:
        diff = [f"{k}: {first.get(k)!r} there, {header.get(k)!r} now" for k in header if first.get(k) != header.get(k)]
        raise InputError(f"--out {path.parent} holds a campaign with different parameters ({'; '.join(diff)}); "
                         "use a new --out directory or the matching options to resume it")
    done: dict[tuple[int, int], dict[str, Any]] = {}
    for k, line in enumerate(lines[1:], start=2):
        try:
            rec = json.loads(line)
            done[(int(rec["scenario"]), int(rec["env"]))] = rec
        except (ValueError, KeyError, TypeError):
            raise InputError(f"--out: {path} line {k} is corrupt; use a new --out directory") from None
    return done


def _append(fh: Any, record: dict[str, Any]) -> None:
    fh.write(json.dumps(record, default=to_plain) + "\n")
    fh.flush()
    os.fsync(fh.fileno())


# -- backends -------------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _env_var(name: str, value: str) -> Iterator[None]:
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def _run_inline(spec: dict[str, Any], todo: list[tuple[int, int]]) -> Iterator[dict[str, Any]]:
    _limit_threads()
    for si, ei in todo:
        yield _work_unit(spec, si, ei)


def _run_pool(spec: dict[str, Any], todo: list[tuple[int, int]], workers: int) -> Iterator[dict[str, Any]]:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: fresh interpreters (no forked torch/OpenBLAS thread state); the variable must be set before
    # the children import numpy, hence in the environment they inherit.
    with _env_var("OPENBLAS_NUM_THREADS", "1"):
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=(spec,))
        try:
            pending = {pool.submit(_pool_unit, si, ei): (si, ei) for si, ei in todo}
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    si, ei = pending.pop(fut)
                    yield _result(fut.result, si, ei)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _run_ray(spec: dict[str, Any], todo: list[tuple[int, int]], workers: int) -> Iterator[dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise SafeguardError("--backend ray: ray is not installed; install safeguard-core[ray] "
                             "(pip install 'safeguard-core[ray]') or use --backend local") from None
    if not ray.is_initialized():
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                                           "SAFEGUARD_THREADS": "1"}})
    task = ray.remote(num_cpus=1)(_ray_unit)
    spec_ref = ray.put(spec)
    pending = {task.remote(spec_ref, si, ei): (si, ei) for si, ei in todo}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                si, ei = pending.pop(ref)
                yield _result(lambda: ray.get(ref), si, ei)
    finally:
        for ref in pending:
            ray.cancel(ref)


def _result(get: Callable[[], dict[str, Any]], si: int, ei: int) -> dict[str, Any]:
    try:
        return get()
    except SafeguardError as exc:
        raise type(exc)(f"campaign unit (scenario {si}, env {ei}): {exc}") from None
    except Exception as exc:
        raise SafeguardError(f"campaign unit (scenario {si}, env {ei}) failed: {type(exc).__name__}: {exc}") from exc


# -- aggregation and outputs ------------------------------------------------------------------------------------------
def aggregate(units: dict[tuple[int, int], dict[str, Any]], grid: list[tuple[float, float, float]], n_envs: int,
              rollouts: int) -> list[dict[str, Any]]:
    """Per scenario and planner: the Fig. 4 figures over all environments (equal rollouts per environment,
    so the mean of the per-environment fractions is the fraction of all rollouts)."""
    scenarios = []
    for si, (q, r, b) in enumerate(grid):
        rows = [units[(si, ei)] for ei in range(n_envs)]
        entry: dict[str, Any] = {"index": si, "q": q, "r": r, "b": b, "total": q + r + b}
        for name in PLANNERS:
            per = [row[name] for row in rows]
            outcomes: dict[str, int] = {}
            for p in per:
                outcomes[p["outcome"]] = outcomes.get(p["outcome"], 0) + 1
            entry[name] = {
                "safe_fraction": float(np.mean([p["safe_fraction"] for p in per])),
                "goal_fraction": float(np.mean([p["goal_fraction"] for p in per])),
                "failsafe_fraction": float(np.mean([p["failsafe"] for p in per])) if name == "safeguarded" else 0.0,
                "path_length": float(np.mean([p["path_length"] for p in per])),
                "planning_time_per_segment_s": float(np.mean([p["planning_time_per_segment_s"] for p in per])),
                "candidates_per_segment": float(np.mean([p["candidates_per_segment"] for p in per])),
                "collisions": int(sum(p["collisions"] for p in per)),
                "rollouts": n_envs * rollouts,
                "unsafe_envs": [ei for ei, p in enumerate(per) if p["collisions"]],
                "outcomes": dict(sorted(outcomes.items())),
                "faults": int(sum(len(p["faults"]) for p in per)),
            }
        scenarios.append(entry)
    return scenarios


def write_csv(path: Path, scenarios: list[dict[str, Any]], n_envs: int) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for s in scenarios:
            for name in PLANNERS:
                p = s[name]
                w.writerow([s["index"], f"{s['q']:g}", f"{s['r']:g}", f"{s['b']:g}", name]
                           + [repr(p[k]) for k in PLANNER_FIELDS]
                           + [p["collisions"], p["rollouts"], n_envs, len(p["unsafe_envs"])])


def plot_fig4a(path: Path, scenarios: list[dict[str, Any]], n_envs: int, rollouts: int) -> None:
    """Fig. 4(a): safe fraction per scenario for both planners, scenarios ordered by total uncertainty."""
    from ..plotting import new_figure

    order = sorted(scenarios, key=lambda s: (s["total"], s["q"], s["r"], s["b"]))
    fig, (ax,) = new_figure(1, size=(max(8.0, 0.45 * len(order) + 2), 5.0))
    x = np.arange(len(order))
    w = 0.4
    styles = {"direct": ("planner alone", "tab:red"), "safeguarded": ("safeguarded", "tab:blue")}
    lo = 1.0
    for k, name in enumerate(PLANNERS):
        vals = np.array([100 * s[name]["safe_fraction"] for s in order])
        lo = min(lo, vals.min() / 100)
        label, color = styles[name]
        ax.bar(x + (k - 0.5) * w, vals, w, label=label, color=color, alpha=0.85)
    ax.set_xticks(x)
    ax.set_xticklabels([f"{s['q']:g},{s['r']:g},{s['b']:g}" for s in order], rotation=90, fontsize=8)
    ax.set_xlabel("uncertainty scenario (Q, R, b̄ factors), ordered by total uncertainty")
    ax.set_ylabel("safe rollouts [%]")
    span = max(1.0, 100 * (1 - lo))
    ax.set_ylim(max(0.0, 100 - 1.15 * span), 100 + 0.3 * span)  # zoomed: the axis does not start at 0
    ax.set_yticks([t for t in ax.get_yticks() if ax.get_ylim()[0] <= t <= 100])
    ax.set_xlim(-0.6, len(order) - 0.4)
    ax.axhline(100, color="k", lw=0.6)
    ax.legend(loc="upper right", ncol=2, fontsize=9)
    ax.set_title(f"Fig. 4(a): {n_envs} environments × {rollouts} rollouts per scenario")
    fig.tight_layout()
    fig.savefig(str(path))


# -- the campaign -----------------------------------------------------------------------------------------------------
def run_campaign(scenario: Any = None, factors: Sequence[float] | str = (1.0, 2.0, 3.0), envs: int = 50,
                 rollouts: int = 100, seed: int | None = None, workers: int | None = None, backend: str = "local",
                 out: str | os.PathLike[str] = "campaign", candidates: int = 200, progress: bool = True,
                 bias_model: str | None = None) -> dict[str, Any]:
    """Run (or resume) the Fig. 4 campaign and write ``campaign.json``, ``campaign.csv``, ``fig4a.png`` to ``out``.

    ``scenario``: a ``Scenario``, a TOML path, or None for the built-in one. ``seed`` defaults to the
    scenario's seed, ``workers`` to ``os.cpu_count()`` (``workers == 1`` with the local backend runs in this
    process), ``bias_model`` to ``[simulation] bias_model``. Returns the ``campaign.json`` data.
    """
    from ..scenario import BIAS_MODELS, load_scenario
    from .env import sample_environments

    t0 = time.perf_counter()
    sc = load_scenario(scenario) if scenario is None or isinstance(scenario, (str, os.PathLike)) else scenario
    factors = parse_factors(factors)
    for name, v, lo in (("envs", envs, 1), ("rollouts", rollouts, 1), ("candidates", candidates, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise InputError(f"--{name}: expected an integer >= {lo}, got {v!r}")
    if backend not in BACKENDS:
        raise InputError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    workers = int(workers if workers is not None else (os.cpu_count() or 1))
    if workers < 1:
        raise InputError(f"--workers: expected at least 1, got {workers}")
    seed = int(sc.seed if seed is None else seed)
    bias = bias_model or sc.simulation["bias_model"]
    if bias not in BIAS_MODELS:
        raise InputError(f"bias_model: expected one of {', '.join(BIAS_MODELS)}, got {bias!r}")
    grid = scenario_grid(factors)
    n_envs, rollouts, candidates = int(envs), int(rollouts), int(candidates)

    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out: expected a writable directory, got {str(out)!r} ({exc.strerror})") from None
    header = {
        "version": JOURNAL_VERSION, "scenario": sc.name, "scenario_fingerprint": scenario_fingerprint(sc),
        "factors": list(factors), "envs": n_envs, "rollouts": rollouts, "seed": seed, "candidates": candidates,
        "bias_model": bias,
    }
    journal = out_dir / JOURNAL
    done = _read_journal(journal, header)
    resumed = len(done)
    todo = [(si, ei) for si in range(len(grid)) for ei in range(n_envs) if (si, ei) not in done]

    environments = sample_environments(np.random.default_rng(seed), n_envs, sc)
    spec = {"scenario": sc, "grid": grid, "envs": environments, "rollouts": rollouts, "seed": seed,
            "candidates": candidates, "bias_model": bias,
            "token": hashlib.sha256(json.dumps(header, sort_keys=True).encode()).hexdigest()}
    total = len(grid) * n_envs
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=resumed, desc="campaign", unit="env", file=sys.stderr, dynamic_ncols=True)
    try:
        if not todo:
            results: Iterator[dict[str, Any]] = iter(())
        elif backend == "ray":
            results = _run_ray(spec, todo, workers)
        elif workers == 1 or len(todo) == 1:
            results = _run_inline(spec, todo)
        else:
            results = _run_pool(spec, todo, min(workers, len(todo)))
        with open(journal, "a", encoding="utf-8") as fh:
            for rec in results:
                _append(fh, rec)
                done[(rec["scenario"], rec["env"])] = rec
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    scenarios = aggregate(done, grid, n_envs, rollouts)
    data: dict[str, Any] = {
        "scenario": sc.name, "factors": list(factors), "envs": n_envs, "rollouts": rollouts, "seed": seed,
        "candidates": candidates, "bias_model": bias, "m": sc.m, "linearization": sc.linearization,
        "backend": backend, "workers": workers, "units": total, "resumed_units": resumed,
        "computed_units": total - resumed,
        "unit_time_s": float(sum(u.get("unit_s", 0.0) for u in done.values())),
        "unit_cpu_s": float(sum(u.get("unit_cpu_s", 0.0) for u in done.values())),
        "direct_collisions": int(sum(s["direct"]["collisions"] for s in scenarios)),
        "safeguarded_collisions": int(sum(s["safeguarded"]["collisions"] for s in scenarios)),
        "direct_unsafe_envs": int(sum(len(s["direct"]["unsafe_envs"]) for s in scenarios)),
        "safeguarded_unsafe_envs": int(sum(len(s["safeguarded"]["unsafe_envs"]) for s in scenarios)),
        "total_rollouts_per_planner": total * rollouts,
        "scenarios": scenarios,
        "files": ["campaign.json", "campaign.csv", "fig4a.png", JOURNAL],
    }
    write_csv(out_dir / "campaign.csv", scenarios, n_envs)
    plot_fig4a(out_dir / "fig4a.png", scenarios, n_envs, rollouts)
    data["elapsed_s"] = time.perf_counter() - t0
    (out_dir / "campaign.json").write_text(json.dumps(data, indent=2, default=to_plain), encoding="utf-8")
    return data
