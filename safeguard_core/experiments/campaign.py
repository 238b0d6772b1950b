"""The paper's Fig. 4 campaign: every (Q, R, b̄) factor scenario × the same random environments × both planners.

``run_campaign`` sweeps ``len(factors)**3`` uncertainty scenarios (``Scenario.scaled_uncertainty(q, r, b)``
for every ``q, r, b`` in ``factors``, in ``itertools.product`` order — that order defines the scenario
index). The environments (worlds) are drawn once from ``default_rng(seed)`` by the scenario's task
(``Task.sample``) and are the same for every scenario. One *work unit* is one (scenario, environment) pair:
``run_episode`` with the generator ``default_rng(SeedSequence([seed, scenario_index, env_index]))``, so each unit's
result depends only on the campaign parameters and its indices, never on the worker count, backend or completion order
(the timing fields are wall-clock measurements and naturally differ between runs).

Finished units are appended (flushed and fsync'd, one JSON object per line) to ``journal.jsonl`` in the
output directory, after a header line holding the campaign parameters: the scenario fingerprint (its data,
the SHA-256 of every file a component parameter names, and the versions of safeguard-core and of the
plugins' distributions), factors, envs, rollouts, seed, candidates and bias model. Rerunning with the same
output directory and parameters skips the finished units; different parameters are refused, and so is a
``journal.jsonl`` that is not a campaign journal (nothing in it is changed). Only after the header has
matched is a torn last line (the process was killed mid-write) cut off, as it was not a finished unit. Every
record is validated on reading (indices in range, both planners' fields present with the right types).

A campaign holds an exclusive ``flock`` on ``journal.lock`` in the output directory while it runs; a second
campaign into the same directory fails at once. The operating system releases the lock when the process
ends, however it ends, so a lock file left by a dead process never blocks.

Outputs: ``campaign.json``, ``campaign.csv`` (one row per scenario × planner) and ``fig4a.png``, each written
to a temporary file and renamed into place (``safeguard_core.output.atomic``), so that a full disk leaves the previous
files intact. JSON is strict: no ``NaN``/``Infinity`` tokens.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import hashlib
import io
import itertools
import json
import math
import os
import stat
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TypeGuard

import numpy as np

from ..contract.checks import MEMORY_LIMIT, check_rollouts
from ..contract.errors import InputError, SafeguardError
from ..contract.plain import to_plain
from ..contract.resources import is_package_file, package_file
from ..output.atomic import Outputs, check_output_dir, make_output_dir, output_error, remove_created, write_atomic
from .env import sample_worlds
from .episode import PLANNERS

JOURNAL = "journal.jsonl"
LOCK = "journal.lock"
# 2: the header gained "files" (SHA-256 of the files component parameters name) and "software" (versions),
#    and the scenario fingerprint covers both.
# 3: each planner's record gained "risk_bound" (the plan's certified collision-probability bound), and each unit's
#    rollouts got child streams of their own (``run_episode``), which changes every rollout figure.
# 4: rollouts run the plan's verified gain schedule (``Plan.gains``; with a finite-horizon LQR the whole plan's
#    gains ran before), the safeguarded "risk_bound" is the plan certificate's (levels max(m, m*_k)), and it is null
#    where the sets claim nothing (``certificate.analysis_claim``).
JOURNAL_VERSION = 4
BACKENDS = ("local", "ray")
OUTPUTS = ("campaign.json", "campaign.csv", "fig4a.png")
PLANNER_FIELDS = (
    "safe_fraction",
    "goal_fraction",
    "failsafe_fraction",
    "path_length",
    "planning_time_per_segment_s",
    "candidates_per_segment",
    "risk_bound",
)
# wall-clock: differ between otherwise equal runs
TIMING_FIELDS = ("planning_time_per_segment_s", "unit_s", "unit_cpu_s")
CSV_COLUMNS = (
    ("scenario", "q", "r", "b", "planner") + PLANNER_FIELDS + ("collisions", "rollouts", "envs", "unsafe_envs")
)

# Bounds of the options, checked before anything is written. They are far beyond any useful campaign and
# stop the ones that would otherwise overflow or exhaust memory/time with a traceback instead of one line.
# Factors scale covariances and bias bounds: ×1000 turns the reference σ_R = 0.1 m into 3 m (σ ∝ √factor)
# and b̄ = 0.1 m into 100 m on a 16 m × 10 m world — already meaningless — while ×1e300 overflows the
# reach sets' arithmetic to inf/NaN.
MAX_FACTOR = 1e3
MAX_FACTORS = 100  # 100³ = 10⁶ scenarios, the unit limit below
# A unit costs ≈ 0.37 CPU-s (docs/campaign.md): 10⁶ units ≈ 4 CPU-days; the to-do list, the futures and
# the journal (≈ 1 kB per unit) grow with the unit count.
MAX_UNITS = 1_000_000
MAX_ENVS = 100_000
# One rollout batch holds states, estimates, inputs, measurements and biases per step and rollout: measured
# ≈ 135 B per step and rollout (17.6 kB per rollout for the reference plan's 130 steps), ≈ 40 kB for a
# 20-segment plan; both planners' batches are kept, so 10⁵ rollouts need ≈ 8 GB per worker.
MAX_ROLLOUTS = 100_000
# Each checked candidate costs a reachability analysis and a collision check (≈ 1 ms); 10⁵ per segment is
# minutes per segment.
MAX_CANDIDATES = 100_000
# Every local worker is a spawned interpreter holding numpy, numba and torch (≈ 300 MB resident):
# 256 of them already need ≈ 75 GB.
MAX_WORKERS = 256


# -- parameters -----------------------------------------------------------------------------------------------
def parse_factors(text: Any) -> tuple[float, ...]:
    """``"1,2,3"`` (or a sequence of numbers) -> ``(1.0, 2.0, 3.0)``: in (0, 1000], distinct, 1 to 100 of them."""
    items = [s.strip() for s in text.split(",")] if isinstance(text, str) else list(text)
    if not items or any(isinstance(s, str) and not s for s in items):
        raise InputError(f"--factors: expected a comma-separated list of positive numbers such as 1,2,3, got {text!r}")
    if len(items) > MAX_FACTORS:
        raise InputError(
            f"--factors: expected at most {MAX_FACTORS} factors ({MAX_FACTORS}³ scenarios), got {len(items)}"
        )
    out = []
    for s in items:
        try:
            f = float(s)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"--factors: expected positive numbers, got {s!r} in {text!r}") from None
        if not (math.isfinite(f) and f > 0):
            raise InputError(f"--factors: expected positive finite numbers, got {s!r} in {text!r}")
        if f > MAX_FACTOR:
            raise InputError(
                f"--factors: expected factors in (0, {MAX_FACTOR:g}], got {s!r} in {text!r} (a larger "
                "scaling of Q, R and the bias bound has no physical meaning and overflows reach)"
            )
        out.append(f)
    if len(set(out)) != len(out):
        raise InputError(f"--factors: expected distinct factors, got {text!r}")
    return tuple(out)


def _check_int(name: str, v: Any, lo: int, hi: int | None, why: str = "") -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        bound = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise InputError(f"--{name}: expected {bound}{why}, got {v!r}")
    return int(v)


def budget_candidates(scenario: Any, candidates: Any) -> int:
    """The sampled candidates per segment: ``candidates`` (``--candidates``) when given, else the scenario's
    ``[safeguard] max_candidates``; either must be in ``[0, MAX_CANDIDATES]``, and the error names where it came
    from."""
    if candidates is not None:
        return _check_int("candidates", candidates, 0, MAX_CANDIDATES)
    v = scenario.safeguard["max_candidates"]
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= MAX_CANDIDATES:
        raise InputError(
            f"{scenario.source}: [safeguard] max_candidates: expected an integer in [0, {MAX_CANDIDATES}], got {v!r}"
        )
    return int(v)


def scenario_grid(factors: Sequence[float]) -> list[tuple[float, float, float]]:
    """The ``(q, r, b)`` factor triples; the list index is the scenario index."""
    return [(q, r, b) for q, r, b in itertools.product(factors, repeat=3)]


def unit_rng(seed: int, scenario_index: int, env_index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scenario_index), int(env_index)]))


_MAX_PATH_CHARS = 4096  # longer strings are not file names (and would make stat() fail)


def _named_files(value: Any, where: str) -> Iterator[tuple[str, Path]]:
    """Every string inside a (nested) component parameter that names an existing regular file."""
    if isinstance(value, str) and is_package_file(value):
        try:
            p = package_file(value)
        except InputError:
            return  # the component reports it when it is built
        if p.is_file():
            yield where, p
    elif isinstance(value, (str, os.PathLike)):
        text = os.fspath(value)
        if isinstance(text, str) and 0 < len(text) <= _MAX_PATH_CHARS and "\0" not in text:
            p = Path(text).expanduser()
            try:
                if p.is_file():
                    yield where, p
            except (OSError, ValueError):
                pass
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from _named_files(v, f"{where}.{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _named_files(v, f"{where}[{i}]")


def file_digests(scenario: Any) -> dict[str, str]:
    """``{"planner.weights": sha256, ...}``: the contents of every file a component parameter names.

    Generic on purpose: any string parameter of any component that names an existing file (relative to the
    working directory, as the plugins open it) is hashed — a weights file, a map, a lookup table — so that
    changing such a file in place changes the fingerprint and a resume does not reuse old results.
    """
    out: dict[str, str] = {}
    for kind in sorted(scenario.components):
        params = {k: v for k, v in scenario.components[kind].items() if k != "plugin"}
        for where, path in _named_files(params, kind):
            h = hashlib.sha256()
            try:
                with open(path, "rb") as fh:
                    for block in iter(lambda: fh.read(1 << 20), b""):
                        h.update(block)
            except OSError as exc:
                raise InputError(
                    f"[{kind}] {where.split('.', 1)[-1]}: cannot read {path} ({exc.strerror or exc})"
                ) from None
            out[where] = h.hexdigest()
    return out


def _short_hash(data: Any) -> str:
    """16 hex digits of the SHA-256 of plain data in canonical JSON (the campaign's fingerprints)."""
    text = json.dumps(to_plain(data), sort_keys=True, default=repr, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def baseline_fingerprint(scenario: Any) -> str:
    """A hash of what makes two campaigns' rows comparable side by side (``campaign-table``): the robot
    (dynamics), the environments (task, world, seed handled by ``SAME_KEYS``) and the planner alone's baseline
    (planner, with the contents of the files its parameters name). Campaigns that differ only in the safeguard's
    components (sampler, estimator, set type, ...) share it."""
    w = scenario.world
    kinds = ("dynamics", "task", "planner")
    data = {
        "components": {k: scenario.components.get(k) for k in kinds},
        "files": {k: v for k, v in file_digests(scenario).items() if k.split(".", 1)[0] in kinds},
        "world": {"start": w.start, "bounds": w.bounds, "goal": [w.goal.center, w.goal.half_sizes]},
        "max_segments": scenario.max_segments,
    }
    return _short_hash(data)


def software_versions(scenario: Any, session: Any = None) -> dict[str, str]:
    """Versions of safeguard-core and of the distributions providing the scenario's plugins."""
    from ..contract.registry import distribution_version as version

    out = {"safeguard-core": version("safeguard-core")}
    if session is not None:
        for kind in sorted(scenario.components):
            dist = session.get(kind, scenario.plugin(kind)).distribution
            if dist not in out:
                out[dist] = version(dist) if not dist.startswith("(") else dist  # "(in-process)"
    return out


def scenario_fingerprint(scenario: Any, session: Any = None) -> str:
    """A hash of everything in a scenario that can change results: components (with the *contents* of the
    files their parameters name), world, ranges, options, and the software versions (of the plugins'
    distributions too when ``session`` is given)."""
    w = scenario.world
    data = {
        "m": scenario.m,
        "max_segments": scenario.max_segments,
        "linearization": scenario.linearization,
        "simulation": scenario.simulation,
        "components": scenario.components,
        "safeguard": getattr(scenario, "safeguard", None),
        "world": {"bounds": w.bounds, "goal": [w.goal.center, w.goal.half_sizes], "footprint": w.footprint},
        "files": file_digests(scenario),
        "software": software_versions(scenario, session),
    }
    return _short_hash(data)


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
        from ..contract.registry import Session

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
        cache[si] = spec["scenario"].scaled_uncertainty(q, r, b, _session()).build(_session())
    return cache[si]


def _work_unit(spec: dict[str, Any], si: int, ei: int) -> dict[str, Any]:
    """Run environment ``ei`` of scenario ``si``; returns the per-planner metrics (plain JSON data).

    The stack of each scenario is built once per worker process and reused: building it is cheap, but
    its LQR gain table (≈ 0.2 s, a pure function of the controller parameters) would otherwise be rebuilt
    for every unit. The stack's only state is such deterministic caches, so a unit's result does not
    depend on which units the worker ran before (the Ray-vs-local test checks this).
    """
    from ..planning.safeguard import SafeguardConfig
    from .episode import run_episode

    t0, c0 = time.perf_counter(), time.process_time()
    stack = _stack(spec, si)
    world = spec["worlds"][ei]
    n = int(spec["rollouts"])
    res = run_episode(
        stack,
        world,
        unit_rng(spec["seed"], si, ei),
        n,
        bias_model=spec["bias_model"],
        config=SafeguardConfig.from_scenario(stack.scenario, max_candidates=int(spec["candidates"])),
    )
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
            "risk_bound": None if m["risk_bound"] is None else float(m["risk_bound"]),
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
# Fields of one planner's result in a unit record: (check, what is expected). Extra fields are allowed (the
# format may grow); these are the ones aggregation reads.
def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _reduce_or_none(reduce: Callable[[list[float]], Any], values: Sequence[Any]) -> float | None:
    """``reduce`` (``np.mean``, ``np.max``) of the values that are not None (risk bounds: null where nothing is
    claimed); None when all are."""
    have = [float(v) for v in values if v is not None]
    return float(reduce(have)) if have else None


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


_RECORD_FIELDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "safe_fraction": (lambda v: _is_real(v) and 0.0 <= v <= 1.0, "a number in [0, 1]"),
    "goal_fraction": (lambda v: _is_real(v) and 0.0 <= v <= 1.0, "a number in [0, 1]"),
    "collisions": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "failsafe": (lambda v: isinstance(v, bool), "true or false"),
    "outcome": (lambda v: isinstance(v, str), "a string"),
    "segments": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "path_length": (lambda v: _is_real(v) and v >= 0, "a finite number >= 0"),
    "planning_time_per_segment_s": (lambda v: _is_real(v) and v >= 0, "a finite number >= 0"),
    "candidates_per_segment": (lambda v: _is_real(v) and v >= 0, "a finite number >= 0"),
    "risk_bound": (lambda v: v is None or (_is_real(v) and 0.0 <= v <= 1.0), "a number in [0, 1] or null"),
    "faults": (lambda v: isinstance(v, list) and all(isinstance(f, str) for f in v), "a list of strings"),
}


def check_record(rec: Any, n_scenarios: int, n_envs: int, rollouts: int) -> str | None:
    """What is wrong with a unit record (``None``: nothing). A record is ``{"scenario", "env", "direct",
    "safeguarded", ...}`` with indices in range and each planner's fields of the right type."""
    if not isinstance(rec, dict):
        return f"expected a JSON object, got {type(rec).__name__}"
    for key, n in (("scenario", n_scenarios), ("env", n_envs)):
        v = rec.get(key)
        if not (_is_int(v) and 0 <= v < n):
            return f"{key!r}: expected an index in [0, {n - 1}], got {v!r}"
    for name in PLANNERS:
        p = rec.get(name)
        if not isinstance(p, dict):
            return f"{name!r}: expected an object with the planner's results, got {p!r}"
        for key, (ok, what) in _RECORD_FIELDS.items():
            if key not in p:
                return f"{name}.{key}: missing"
            if not ok(p[key]):
                return f"{name}.{key}: expected {what}, got {p[key]!r}"
        if p["collisions"] > rollouts:
            return f"{name}.collisions: expected at most {rollouts} (the rollouts), got {p['collisions']!r}"
    for key in ("unit_s", "unit_cpu_s"):
        if key in rec and not _is_real(rec[key]):
            return f"{key!r}: expected a finite number, got {rec[key]!r}"
    return None


def _read_journal(
    path: Path, header: dict[str, Any], n_scenarios: int | None = None, n_envs: int | None = None
) -> dict[tuple[int, int], dict[str, Any]]:
    """Finished units of an existing journal with the same header (a new journal if there is none).

    Nothing is written to a file that has not proved to be this campaign's journal: the header is read
    and compared first, every record is validated, and only then is a torn last line cut off.
    """
    n_scenarios = len(header["factors"]) ** 3 if n_scenarios is None else n_scenarios
    n_envs = int(header["envs"]) if n_envs is None else n_envs
    if not (path.exists() or path.is_symlink()):
        _create_journal(path, header)
        return {}
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise output_error(path, exc, "read") from None
    not_ours = f"--out: {path} is not a campaign journal; use a new --out directory"
    end = raw.find(b"\n")
    if end < 0:  # no complete header line: someone else's file (ours is created whole, see _create_journal)
        raise InputError(not_ours + (" (it is empty)" if not raw else ""))
    try:
        first = json.loads(raw[:end].decode("utf-8"))["header"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        first = None
    if not isinstance(first, dict):
        raise InputError(not_ours)
    if first.get("version") != header["version"]:
        raise InputError(
            f"--out {path.parent} holds a campaign journal of format version {first.get('version')!r}; "
            f"this safeguard-core writes version {header['version']} and cannot resume it: use a new "
            "--out directory"
        )
    if first != header:
        keys = list(header) + [k for k in first if k not in header]
        diff = [f"{k}: {first.get(k)!r} there, {header.get(k)!r} now" for k in keys if first.get(k) != header.get(k)]
        raise InputError(
            f"--out {path.parent} holds a campaign with different parameters ({'; '.join(diff)}); "
            "use a new --out directory or the matching options to resume it"
        )
    good = raw.rfind(b"\n") + 1  # everything after the last newline is a torn write
    done: dict[tuple[int, int], dict[str, Any]] = {}
    for k, line in enumerate(raw[end + 1 : good].split(b"\n")[:-1], start=2):
        try:
            rec = json.loads(line.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            raise InputError(f"--out: {path} line {k} is corrupt (not JSON); use a new --out directory") from None
        problem = check_record(rec, n_scenarios, n_envs, int(header["rollouts"]))
        if problem:
            raise InputError(
                f"--out: {path} line {k} is not a valid unit record ({problem}); use a new --out directory"
            )
        done[(rec["scenario"], rec["env"])] = rec
    if good < len(raw):
        try:
            with open(path, "r+b") as fh:
                fh.truncate(good)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise output_error(path, exc, "truncate the torn last line of") from None
    return done


def _header_only(path: Path) -> bool:
    """The journal exists and holds just its header line (no finished unit)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(1 << 16).count(b"\n") == 1 and fh.read(1) == b""
    except OSError:
        return False


def _create_journal(path: Path, header: dict[str, Any]) -> None:
    """A new journal holding the header line, created whole (temporary file + rename): a kill can never
    leave a journal with a torn header, which would look like someone else's file."""
    write_atomic(path, _line({"header": header}))


def _line(record: dict[str, Any]) -> str:
    return json.dumps(to_plain(record), allow_nan=False) + "\n"


def _append(fh: Any, record: dict[str, Any]) -> None:
    fh.write(_line(record))
    fh.flush()
    os.fsync(fh.fileno())


@contextlib.contextmanager
def _campaign_lock(out_dir: Path, who: str = "campaign") -> Iterator[None]:
    """Hold an exclusive, non-blocking ``flock`` on ``out_dir/journal.lock`` (holding our pid) meanwhile: a campaign
    and ``safeguard run`` (``who``) into the same ``--out`` exclude each other. A lock file that is a symbolic link
    is refused, not followed (it could point anywhere).

    ``flock`` belongs to the open file and the kernel drops it when the process ends, however it ends: a
    lock file left by a dead process does not block (its stale pid is simply overwritten). The file is
    never deleted — deleting it would let a third campaign lock a new file while the second still holds
    the old one. Without ``fcntl`` (Windows) there is no lock.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - POSIX only
        yield
        return
    path = out_dir / LOCK
    if path.is_symlink():
        raise InputError(f"--out: {path} is a symbolic link; refusing to follow it (remove it or use another --out)")
    try:
        # not O_TRUNC: the holder's pid stays readable; O_NOFOLLOW: no symlink swapped in after the check above
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError(f"--out: {path} is a symbolic link; refusing to follow it") from None
        raise output_error(path, exc, "create the lock file") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
            raise InputError(
                f"--out {out_dir} is in use by another {'campaign' if who == 'campaign' else 'run or campaign'} "
                f"(pid {pid}); wait for it to "
                "finish or use another --out directory"
            ) from None
        except OSError as exc:
            raise output_error(path, exc, "lock") from None
        old = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        if old and not old.isdigit():
            raise InputError(f"--out: {path} is not a campaign lock file; use a new --out directory")
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as exc:
            raise output_error(path, exc) from None
        yield
    finally:
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def output_lock(out_dir: Path, who: str = "run") -> Iterator[None]:
    """The campaign's ``--out`` lock for another command (``safeguard run``): held meanwhile; a lock file this call
    created is removed before the lock is released (a finished run leaves only its outputs)."""
    path = out_dir / LOCK
    fresh = not (path.exists() or path.is_symlink())
    with _campaign_lock(out_dir, who):
        try:
            yield
        finally:
            if fresh:
                with contextlib.suppress(OSError):
                    path.unlink()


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
        yield _result(lambda: _work_unit(spec, si, ei), si, ei)  # an error is one line, as from a pool worker


def _run_pool(spec: dict[str, Any], todo: list[tuple[int, int]], workers: int) -> Iterator[dict[str, Any]]:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: fresh interpreters (no forked torch/OpenBLAS thread state); the variable must be set before
    # the children import numpy, hence in the environment they inherit.
    with _env_var("OPENBLAS_NUM_THREADS", "1"):
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(spec,),
        )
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
        raise SafeguardError(
            "--backend ray: ray is not installed; install safeguard-core[ray] "
            "(pip install 'safeguard-core[ray]') or use --backend local"
        ) from None
    if not ray.is_initialized():
        ray.init(
            num_cpus=workers,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "SAFEGUARD_THREADS": "1"}},
        )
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
def aggregate(
    units: dict[tuple[int, int], dict[str, Any]], grid: list[tuple[float, float, float]], n_envs: int, rollouts: int
) -> list[dict[str, Any]]:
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
                # mean over the plans that have one (null where the sets claim nothing)
                "risk_bound": _reduce_or_none(np.mean, [p["risk_bound"] for p in per]),
                "max_risk_bound": _reduce_or_none(np.max, [p["risk_bound"] for p in per]),
                "collisions": int(sum(p["collisions"] for p in per)),
                "rollouts": n_envs * rollouts,
                "unsafe_envs": [ei for ei, p in enumerate(per) if p["collisions"]],
                "outcomes": dict(sorted(outcomes.items())),
                "faults": int(sum(len(p["faults"]) for p in per)),
            }
        scenarios.append(entry)
    return scenarios


def csv_text(scenarios: list[dict[str, Any]], n_envs: int) -> str:
    """``campaign.csv``: one row per scenario × planner."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(CSV_COLUMNS)
    for s in scenarios:
        for name in PLANNERS:
            p = s[name]
            w.writerow(
                [s["index"], f"{s['q']:g}", f"{s['r']:g}", f"{s['b']:g}", name]
                + [repr(p[k]) for k in PLANNER_FIELDS]
                + [p["collisions"], p["rollouts"], n_envs, len(p["unsafe_envs"])]
            )
    return buf.getvalue()


def fig4a_png(scenarios: list[dict[str, Any]], n_envs: int, rollouts: int) -> bytes:
    """Fig. 4(a) as PNG bytes: safe fraction per scenario for both planners, ordered by total uncertainty."""
    from ..output.plotting import new_figure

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
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# -- the campaign -----------------------------------------------------------------------------------------------------
def run_campaign(
    scenario: Any = None,
    factors: Sequence[float] | str = (1.0, 2.0, 3.0),
    envs: int = 50,
    rollouts: int = 100,
    seed: int | None = None,
    workers: int | None = None,
    backend: str = "local",
    out: str | os.PathLike[str] = "campaign",
    candidates: int | None = None,
    progress: bool = True,
    bias_model: str | None = None,
    session: Any = None,
    check_only: bool = False,
) -> dict[str, Any] | None:
    """Run (or resume) the Fig. 4 campaign and write ``campaign.json``, ``campaign.csv``, ``fig4a.png`` to ``out``.

    ``check_only``: every check below, an existing journal in ``out`` included (it must be this campaign's to be
    resumed), and return None without any work or file (``compare`` checks every variant before the first).

    ``scenario``: a ``Scenario``, a TOML path, or None for the built-in one. ``seed`` defaults to the
    scenario's seed, ``workers`` to ``os.cpu_count()`` (``workers == 1`` with the local backend runs in this
    process), ``bias_model`` to ``[simulation] bias_model``, ``session`` to a fresh ``Session`` (pass one to use
    in-process plugins; pool workers always discover their own). Returns the ``campaign.json`` data.

    Every parameter (and ``out``) is checked before anything is created. If ``fig4a.png`` cannot be drawn,
    ``campaign.json`` says so (``plot_error``) and the other outputs are still written.
    """
    from ..scenarios.files import load_scenario
    from ..scenarios.scenario import BIAS_MODELS

    t0 = time.perf_counter()
    sc = load_scenario(scenario) if scenario is None or isinstance(scenario, (str, os.PathLike)) else scenario
    factors = parse_factors(factors)
    n_envs = _check_int("envs", envs, 1, MAX_ENVS)
    rollouts = _check_int("rollouts", rollouts, 1, MAX_ROLLOUTS, " (each rollout batch is held in memory)")
    candidates = budget_candidates(sc, candidates)  # None: the scenario's [safeguard] max_candidates
    if backend not in BACKENDS:
        raise InputError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if workers is None:
        workers = min(os.cpu_count() or 1, MAX_WORKERS)
    workers = _check_int("workers", workers, 1, MAX_WORKERS, " (each worker is a process of its own)")
    if seed is not None:
        _check_int("seed", seed, 0, None)
    seed = int(sc.seed if seed is None else seed)
    bias = bias_model or sc.simulation["bias_model"]
    if bias not in BIAS_MODELS:
        raise InputError(f"bias_model: expected one of {', '.join(BIAS_MODELS)}, got {bias!r}")
    total = len(factors) ** 3 * n_envs
    if total > MAX_UNITS:
        raise InputError(
            f"--factors/--envs: expected at most {MAX_UNITS} units (scenarios × environments), got "
            f"{len(factors)}³ × {n_envs} = {total}"
        )
    grid = scenario_grid(factors)

    out_dir = Path(out)
    check_output_dir(out, OUTPUTS + (JOURNAL, LOCK))
    from ..contract.registry import Session

    # A fresh session per campaign unless one is given (it sees the plugins installed now; a cached one from an
    # earlier call in this process would not), shared with the in-process units (pool workers make their own).
    session = _WORKER["session"] = Session() if session is None else session
    _WORKER.pop("stacks", None)
    header = {
        "version": JOURNAL_VERSION,
        "scenario": sc.name,
        "scenario_fingerprint": scenario_fingerprint(sc, session),
        "files": file_digests(sc),
        "software": software_versions(sc, session),
        "factors": list(factors),
        "envs": n_envs,
        "rollouts": rollouts,
        "seed": seed,
        "candidates": candidates,
        "bias_model": bias,
    }
    # every component validates its parameters (a missing weights file...) before --out is touched
    built = sc.build(session)
    # each worker holds one environment's rollout batch of the longest episode (estimated before any is allocated)
    steps = sc.max_segments * int(built.dynamics.segment_steps) + int(built.dynamics.fail_safe_steps)
    check_rollouts("--rollouts", rollouts, steps, built.dynamics, built.sensor, MEMORY_LIMIT / workers)
    # and the sweep can scale what the factors ask for (it fails alike for every factor other than 1)
    other = next((f for f in factors if f != 1), 1.0)
    sc.scaled_uncertainty(other, other, other, session)
    journal, lock = out_dir / JOURNAL, out_dir / LOCK
    fresh_journal, fresh_lock = not journal.exists(), not lock.exists()
    if check_only:
        if journal.exists():
            _read_journal(journal, header, len(grid), n_envs)  # one line if it is not this campaign's
        return None
    created = make_output_dir(out_dir)
    try:
        with _campaign_lock(out_dir):
            try:
                return _locked_campaign(
                    sc,
                    out_dir,
                    header,
                    grid,
                    factors,
                    n_envs,
                    rollouts,
                    seed,
                    candidates,
                    bias,
                    backend,
                    workers,
                    progress,
                    t0,
                    built.task,
                    built.dynamics,
                )
            except BaseException:
                # Nothing half-written: a campaign that fails before its first finished unit leaves no journal
                # (it held only our header) and no lock file it created; a journal with units stays (resume).
                if fresh_journal and _header_only(journal):
                    with contextlib.suppress(OSError):
                        journal.unlink()
                if fresh_lock and not journal.exists():
                    with contextlib.suppress(OSError):
                        lock.unlink()
                raise
    finally:
        remove_created(created)  # the directories this call created, if they are empty again


def _locked_campaign(
    sc: Any,
    out_dir: Path,
    header: dict[str, Any],
    grid: list[tuple[float, float, float]],
    factors: tuple[float, ...],
    n_envs: int,
    rollouts: int,
    seed: int,
    candidates: int,
    bias: str,
    backend: str,
    workers: int,
    progress: bool,
    t0: float,
    task: Any,
    dynamics: Any,
) -> dict[str, Any]:
    journal = out_dir / JOURNAL
    if not journal.exists():
        # Without a journal nothing proves that outputs already in --out are ours: do not overwrite them.
        foreign = [name for name in OUTPUTS if (out_dir / name).exists()]
        if foreign:
            raise InputError(
                f"--out {out_dir} holds {', '.join(foreign)} but no {JOURNAL}: not this campaign's "
                "outputs; use a new --out directory (or remove those files)"
            )
    done = _read_journal(journal, header, len(grid), n_envs)
    resumed = len(done)
    todo = [(si, ei) for si in range(len(grid)) for ei in range(n_envs) if (si, ei) not in done]

    # the task's worlds (checked), the same for every scenario
    worlds = sample_worlds(task, dynamics, np.random.default_rng(seed), n_envs)
    spec = {
        "scenario": sc,
        "grid": grid,
        "worlds": list(worlds),
        "rollouts": rollouts,
        "seed": seed,
        "candidates": candidates,
        "bias_model": bias,
        "token": hashlib.sha256(json.dumps(header, sort_keys=True, allow_nan=False).encode()).hexdigest(),
    }
    total = len(grid) * n_envs
    computed = 0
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
        try:
            fh = open(journal, "a", encoding="utf-8")
        except OSError as exc:
            raise output_error(journal, exc) from None
        with fh:
            for rec in results:
                problem = check_record(rec, len(grid), n_envs, rollouts)
                if problem:  # what is written must read back: refuse it now, not on resume
                    raise SafeguardError(
                        f"campaign unit (scenario {rec.get('scenario')}, env {rec.get('env')}) "
                        f"returned an invalid record ({problem})"
                    )
                try:
                    _append(fh, rec)
                except OSError as exc:
                    raise output_error(journal, exc) from None
                done[(rec["scenario"], rec["env"])] = rec
                computed += 1
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    scenarios = aggregate(done, grid, n_envs, rollouts)
    data: dict[str, Any] = {
        "scenario": sc.name,
        "scenario_fingerprint": header["scenario_fingerprint"],
        "baseline_fingerprint": baseline_fingerprint(sc),
        "factors": list(factors),
        "envs": n_envs,
        "rollouts": rollouts,
        "seed": seed,
        "candidates": candidates,
        "bias_model": bias,
        "m": sc.m,
        "linearization": sc.linearization,
        "safeguard": to_plain(sc.safeguard),  # the sampler and budget planned with (--candidates: "candidates")
        "backend": backend,
        "workers": workers,
        "units": total,
        "resumed_units": resumed,
        "computed_units": computed,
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
    # The figure is drawn in memory first: a plotting error must not cost the data. Then the three files are
    # staged and renamed together, so that a failure (a full disk) leaves the previous set as it was.
    try:
        png: bytes | None = fig4a_png(scenarios, n_envs, rollouts)
    except Exception as exc:
        png = None
        data["files"].remove("fig4a.png")
        data["plot_error"] = f"fig4a.png not drawn: {type(exc).__name__}: {exc}"
    with Outputs(out_dir) as outputs:
        outputs.add("campaign.csv", csv_text(scenarios, n_envs))
        if png is not None:
            outputs.add("fig4a.png", png)
        data["elapsed_s"] = time.perf_counter() - t0
        outputs.add("campaign.json", json.dumps(to_plain(data), indent=2, allow_nan=False))
        outputs.commit()
    if png is None:  # a stale figure of an earlier run would contradict the new campaign.json
        with contextlib.suppress(FileNotFoundError):
            (out_dir / "fig4a.png").unlink()
    return data


# -- several campaigns side by side ----------------------------------------------------------------------------------
#: What must agree between campaigns shown side by side: the same environments, seeds and rollouts.
SAME_KEYS = ("envs", "rollouts", "seed", "factors", "bias_model", "m", "baseline_fingerprint")
#: Largest campaign.json ``campaign-table`` reads (a 27-scenario campaign's is about 60 KB).
MAX_CAMPAIGN_JSON_BYTES = 64 * 2**20
TABLE_FIGURES = (
    ("goal_fraction", "goal", "{:.2%}"),
    ("failsafe_fraction", "fail-safe", "{:.0%}"),
    ("safe_fraction", "safe", "{:.2%}"),
    ("path_length", "path [m]", "{:.2f}"),
    ("candidates_per_segment", "cand./seg.", "{:.1f}"),
    ("planning_time_per_segment_s", "ms/seg.", "{:.0f}"),
    ("risk_bound", "risk bound", "{:.2g}"),
)


def read_campaign(directory: str | Path) -> dict[str, Any]:
    """``DIR/campaign.json``, checked to be a finished campaign's (one
    :class:`~safeguard_core.contract.errors.InputError` line otherwise)."""
    path = Path(directory) / "campaign.json"
    try:
        st = path.stat()
    except OSError as exc:
        raise InputError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: expected a regular file (a finished campaign's campaign.json), got another kind")
    if st.st_size > MAX_CAMPAIGN_JSON_BYTES:
        raise InputError(
            f"{path}: expected a campaign.json of at most {MAX_CAMPAIGN_JSON_BYTES // 2**20} MiB, "
            f"got {st.st_size} bytes"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise InputError(f"{path}: not a JSON file ({exc})") from None
    need = SAME_KEYS + ("scenarios", "safeguard")
    if (
        not isinstance(data, dict)
        or any(k not in data for k in need)
        or not isinstance(data["scenarios"], list)
        or not isinstance(data["safeguard"], dict)
    ):
        raise InputError(f"{path}: expected a campaign.json with {', '.join(need)}, got another file")
    if not data["scenarios"]:
        raise InputError(f"{path}: expected a finished campaign's scenarios, got none")
    for s in data["scenarios"]:
        where = f"{path}: scenario {s.get('index') if isinstance(s, dict) else s!r}"
        if isinstance(s, dict) and not all(_is_real(s.get(k)) for k in ("q", "r", "b", "total")):
            raise InputError(f"{where}: expected numbers q, r, b and total")
        for name in PLANNERS:
            p = s.get(name) if isinstance(s, dict) else None
            if not isinstance(p, dict) or any(
                k not in p or (not _is_real(p[k]) and not (k == "risk_bound" and p[k] is None))
                for k, _, _ in TABLE_FIGURES
            ):
                raise InputError(
                    f"{where}: expected {name} figures {', '.join(k for k, _, _ in TABLE_FIGURES)} (a "
                    "campaign of an older format? rerun it)"
                )
        counts = s["safeguarded"]
        if not all(
            isinstance(counts.get(k), int) and not isinstance(counts.get(k), bool) and counts[k] >= 0
            for k in ("collisions", "rollouts")
        ):
            raise InputError(f"{where}: expected safeguarded counts collisions and rollouts (integers >= 0)")
    return data


def campaigns_markdown(labels: Sequence[str], campaigns: Sequence[dict[str, Any]]) -> str:
    """Campaigns of the same environments and seeds side by side: one row per scenario (ordered by total
    uncertainty), the planner alone's goal fraction once, then each campaign's safeguarded figures; a totals row.
    Campaigns whose parameters differ are refused (their rows would not be paired)."""
    first = campaigns[0]

    def factors(c: dict[str, Any]) -> list[tuple[float, float, float]]:
        return sorted((s["q"], s["r"], s["b"]) for s in c["scenarios"])

    for label, c in zip(labels[1:], campaigns[1:]):
        for k in SAME_KEYS:
            if c[k] != first[k]:
                what = (
                    "the same robot, task, world and planner (another scenario?)"
                    if k == "baseline_fingerprint"
                    else "the same environments, seeds and rollouts"
                )
                raise InputError(
                    f"campaign {label!r}: {k} is {c[k]!r}, but {first[k]!r} in {labels[0]!r}: side by side needs {what}"
                )
        if factors(c) != factors(first):  # the rows are paired in order: the same scenarios, each once
            raise InputError(
                f"campaign {label!r}: scenarios (Q, R, b̄) {factors(c)}, but {factors(first)} in "
                f"{labels[0]!r}: side by side needs the same scenarios"
            )
    head = ["Q", "R", "b̄", "goal, planner alone"] + [
        f"{fig} ({label})" for label in labels for _, fig, _ in TABLE_FIGURES
    ]
    out = "| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n"
    rows = [sorted(c["scenarios"], key=lambda s: (s["total"], s["q"], s["r"], s["b"])) for c in campaigns]

    def cell(fmt: str, key: str, value: float | None) -> str:
        if value is None:  # a risk bound where the sets claim nothing
            return "n/a"
        return fmt.format(1e3 * value if key == "planning_time_per_segment_s" else value)

    for per in zip(*rows):
        s0 = per[0]
        vals = [f"{s0['q']:g}", f"{s0['r']:g}", f"{s0['b']:g}", f"{s0['direct']['goal_fraction']:.2%}"]
        for s in per:
            vals += [cell(fmt, k, s["safeguarded"][k]) for k, _, fmt in TABLE_FIGURES]
        out += "| " + " | ".join(vals) + " |\n"
    means = ["all", "", "", f"{np.mean([s['direct']['goal_fraction'] for s in rows[0]]):.2%}"]
    for campaign_rows in rows:
        means += [
            cell(fmt, k, _reduce_or_none(np.mean, [s["safeguarded"][k] for s in campaign_rows]))
            for k, _, fmt in TABLE_FIGURES
        ]
    out += "| " + " | ".join(means) + " |\n"
    notes = []
    for label, c in zip(labels, campaigns):
        coll = sum(s["safeguarded"]["collisions"] for s in c["scenarios"])
        below = [
            f"({s['q']:g}, {s['r']:g}, {s['b']:g})"
            for s in c["scenarios"]
            if s["safeguarded"]["goal_fraction"] < s["direct"]["goal_fraction"]
        ]
        notes.append(
            f"- `{label}` (sampler `{c['safeguard'].get('sampler')}`): {coll} safeguarded collisions in "
            f"{sum(s['safeguarded']['rollouts'] for s in c['scenarios'])} rollouts; safeguarded goal fraction "
            f"below the planner alone's in {len(below)} of {len(c['scenarios'])} scenarios"
            + (f": {', '.join(below)}" if below else "")
        )
    return out + "\n" + "\n".join(notes) + "\n"
