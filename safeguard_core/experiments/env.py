"""The planner's training and evaluation environments, for any robot: everything robot-specific is the task's.

Three layers, all numpy and batched over worlds:

* ``TaskBatch`` steps ``B`` worlds at once: one action (the dynamics' trajectory parameters) is one segment
  of the dynamics (``dynamics.segment``); the task scores it (``Task.evaluate_segment``: reward and whether
  the goal was reached, an obstacle hit or the world left) and observes the new reference state
  (``Task.observe_batch``). Worlds come from ``Task.sample(rng, n)``.
* ``TaskEnv`` is the gymnasium environment (one ``TaskBatch`` of size 1); gymnasium is imported only when it
  is used (it is in the ``train``/``test`` extras, not a runtime dependency).
* ``evaluate_planner`` runs a planner alone (the mode of every segment) on random worlds of the task.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..contract.errors import InputError
from ..contract.kinds import COLLISION, GOAL, OUT_OF_WORLD, OUTCOME_NAMES, RUNNING, TIMEOUT, Task

# F822: TaskEnv is defined lazily by the module __getattr__ below (it imports gymnasium)
__all__ = [
    "TaskBatch",
    "TaskEnv",  # noqa: F822
    "evaluate_planner",
    "evaluation_rng",
    "run_episodes",
    "build_task",
    "sample_worlds",
    "RUNNING",
    "GOAL",
    "COLLISION",
    "OUT_OF_WORLD",
    "TIMEOUT",
    "OUTCOME_NAMES",
]


def _scenario(scenario: Any) -> Any:
    if scenario is None or isinstance(scenario, str):
        from ..scenarios.files import load_scenario

        return load_scenario(scenario)
    return scenario


def build_task(scenario: Any = None) -> tuple[Any, Any]:
    """``(dynamics, task)`` of a scenario (the built-in one if None), built through a ``Session``."""
    from ..contract.registry import Session

    stack = _scenario(scenario).build(Session(), kinds=("dynamics", "task"))
    return stack.dynamics, stack.task


def sample_worlds(task: Task, dynamics: Any, rng: np.random.Generator, n: int) -> list[Any]:
    """``task.sample(rng, n)``, checked: exactly ``n`` worlds, each one the dynamics can start in (its state's
    shape, finite, at rest, inside the bounds, clear of the obstacles: ``scenario.check_world``). A task that
    samples anything else is one ``PluginError`` naming the first bad world, never a wrong experiment."""
    from ..contract.errors import PluginError
    from ..contract.references import check_world

    worlds = task.sample(rng, int(n))
    who = f"task {type(task).__name__}.sample"
    if not isinstance(worlds, (list, tuple)) or len(worlds) != int(n):
        got = f"{len(worlds)} worlds" if isinstance(worlds, (list, tuple)) else type(worlds).__name__
        raise PluginError(f"{who}: expected a list of {int(n)} worlds, got {got}")
    for i, w in enumerate(worlds):
        try:
            check_world(w, dynamics, f"world {i}", f"dynamics {type(dynamics).__name__}", PluginError)
        except AttributeError as exc:
            raise PluginError(f"{who}: world {i} is not a World ({exc})") from None
        except PluginError as exc:
            raise PluginError(f"{who}: {exc}") from None
    return list(worlds)


# -- batched environment -------------------------------------------------------------------------------------
class TaskBatch:
    """``B`` worlds of a task stepped together (the training and evaluation core).

    ``reset(rng, mask)`` redraws the masked worlds (``task.sample``); ``step(params (B, n_params))`` runs one
    segment each and returns ``(obs (B, observation_dim), reward (B,), terminated (B,), truncated (B,),
    outcome (B,))``. Worlds that ended stay ended until they are reset (stepping them again is the caller's
    mistake; they are stepped anyway but their outputs are meaningless). ``task`` and ``dynamics`` default to
    the scenario's (the built-in one if ``scenario`` is None); ``max_segments`` to ``[scenario] max_segments``.
    """

    def __init__(
        self,
        n: int,
        task: Task | None = None,
        dynamics: Any = None,
        scenario: Any = None,
        max_segments: int | None = None,
    ) -> None:
        self.scenario = _scenario(scenario)
        if task is None or dynamics is None:
            dyn, tsk = build_task(self.scenario)
            task = tsk if task is None else task
            dynamics = dyn if dynamics is None else dynamics
        self.task = task
        self.dynamics = dynamics
        self.n = int(n)
        self.max_segments = int(max_segments if max_segments is not None else self.scenario.max_segments)
        self.low = np.asarray(self.dynamics.param_low, float)
        self.high = np.asarray(self.dynamics.param_high, float)
        self.state = np.zeros((self.n, int(self.dynamics.n_x)))
        self.worlds: list[Any] = [None] * self.n
        self.segments = np.zeros(self.n, dtype=int)
        self.trajectory: list[np.ndarray] = []  # states of the last step, (B, T+1, n_x), for plotting

    def load(self, worlds: Sequence[Any], mask: np.ndarray | None = None) -> np.ndarray:
        """Put given worlds (``len(worlds) == mask.sum()``) into the masked slots; returns observations."""
        idx = np.arange(self.n) if mask is None else np.flatnonzero(mask)
        if len(worlds) != len(idx):
            raise InputError(f"TaskBatch.load: expected {len(idx)} worlds, got {len(worlds)}")
        n_x = self.state.shape[1]
        for i, w in zip(idx, worlds):
            start = np.asarray(w.start, dtype=float)
            if start.shape != (n_x,):
                raise InputError(
                    f"task worlds: expected a start state of shape ({n_x},) (the dynamics' state), got {start.shape}"
                )
            self.worlds[i] = w
            self.state[i] = start
        self.segments[idx] = 0
        return self.observe()

    def reset(self, rng: np.random.Generator, mask: np.ndarray | None = None) -> np.ndarray:
        k = self.n if mask is None else int(np.count_nonzero(mask))
        return self.load(sample_worlds(self.task, self.dynamics, rng, k), mask)

    def _task(self, method: str, *args: Any) -> Any:
        """Call a task method; anything it raises is one PluginError naming the task (a plugin's fault)."""
        from ..contract.errors import PluginError, SafeguardError

        try:
            return getattr(self.task, method)(*args)
        except SafeguardError:
            raise
        except Exception as exc:  # noqa: BLE001 - a plugin's bug, named as such
            raise PluginError(f"task {type(self.task).__name__}.{method}: {type(exc).__name__}: {exc}") from None

    def observe(self) -> np.ndarray:
        """Observations ``(B, observation_dim)``, checked: finite, of the task's declared size."""
        from ..contract.errors import PluginError

        obs = np.asarray(self._task("observe_batch", self.worlds, self.state), dtype=float)
        want = (self.n, int(self.task.observation_dim))
        if obs.shape != want or not np.all(np.isfinite(obs)):
            raise PluginError(
                f"task {type(self.task).__name__}.observe: expected finite observations of shape "
                f"{want}, got {'shape ' + str(obs.shape) if obs.shape != want else 'NaN or infinity'}"
            )
        return obs

    def step(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One segment per world; reward and outcome are the task's (``Task.evaluate_segment``), checked.
        Actions are clipped into the dynamics' limits (a training policy's Gaussian samples exceed them);
        non-finite actions are a PluginError."""
        from ..contract.errors import PluginError

        params = np.asarray(params, float).reshape(self.n, -1)
        if not np.all(np.isfinite(params)):
            raise PluginError("planner actions: expected finite trajectory parameters, got NaN or infinity")
        params = np.clip(params, self.low, self.high)
        xs, _ = self.dynamics.segment(self.state, params)
        reward, outcome = self._task("evaluate_segment", self.worlds, self.state, xs)
        reward, outcome = np.asarray(reward), np.asarray(outcome)
        who = f"task {type(self.task).__name__}.evaluate_segment"
        if reward.shape != (self.n,) or not np.issubdtype(reward.dtype, np.number) or not np.all(np.isfinite(reward)):
            raise PluginError(f"{who}: expected {self.n} finite rewards, got {reward.dtype} of shape {reward.shape}")
        codes = (RUNNING, GOAL, COLLISION, OUT_OF_WORLD)
        if (
            outcome.shape != (self.n,)
            or not np.issubdtype(outcome.dtype, np.integer)
            or not np.all(np.isin(outcome, codes))
        ):
            raise PluginError(
                f"{who}: expected {self.n} integer outcomes in {list(codes)} (RUNNING, GOAL, COLLISION, "
                f"OUT_OF_WORLD), got {outcome.dtype} of shape {outcome.shape}"
            )
        reward = reward.astype(float)
        self.trajectory = [xs]
        self.state = xs[:, -1].copy()
        self.segments += 1
        terminated = outcome != RUNNING
        truncated = ~terminated & (self.segments >= self.max_segments)
        outcome = np.where(truncated, TIMEOUT, outcome)
        return self.observe(), reward, terminated, truncated, outcome


def observation_space_bounds(task: Task) -> tuple[np.ndarray, np.ndarray]:
    """The task's ``(low, high)`` observation bounds as float64 arrays of length ``observation_dim``."""
    lo, hi = task.observation_bounds()
    n = int(task.observation_dim)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != (n,) or hi.shape != (n,):
        raise InputError(f"task observation_bounds: expected two arrays of shape ({n},), got {lo.shape} and {hi.shape}")
    return lo, hi


# -- gymnasium --------------------------------------------------------------------------------------------------
_GYM_CLASS: type | None = None


def _make_gym_class() -> type:
    import gymnasium as gym
    from gymnasium import spaces

    class TaskEnv(gym.Env):
        """gymnasium env of a task: action = the dynamics' trajectory parameters (one segment); observation
        the task's (clipped to its ``observation_bounds``).

        Terminates on goal, collision or leaving the world; truncates after ``max_segments``.
        ``info["outcome"]`` names how the episode ended.
        """

        metadata = {"render_modes": []}
        observation_space: spaces.Box

        def __init__(
            self, task: Task | None = None, dynamics: Any = None, scenario: Any = None, max_segments: int | None = None
        ) -> None:
            super().__init__()
            self.batch = TaskBatch(1, task=task, dynamics=dynamics, scenario=scenario, max_segments=max_segments)
            lo, hi = observation_space_bounds(self.batch.task)
            self.observation_space = spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)
            self.action_space = spaces.Box(
                self.batch.low.astype(np.float32), self.batch.high.astype(np.float32), dtype=np.float32
            )

        def _obs(self, obs: np.ndarray) -> np.ndarray:
            lo, hi = self.observation_space.low, self.observation_space.high
            return np.clip(obs[0], lo, hi).astype(np.float32)

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            obs = self.batch.reset(self.np_random)
            return self._obs(obs), {}

        def step(self, action):
            obs, r, term, trunc, outcome = self.batch.step(np.asarray(action, float).reshape(1, -1))
            info = {"outcome": OUTCOME_NAMES[int(outcome[0])], "segments": int(self.batch.segments[0])}
            return self._obs(obs), float(r[0]), bool(term[0]), bool(trunc[0]), info

    return TaskEnv


def __getattr__(name: str) -> Any:  # lazy gymnasium: ``from safeguard_core.experiments.env import TaskEnv``
    global _GYM_CLASS
    if name == "TaskEnv":
        if _GYM_CLASS is None:
            _GYM_CLASS = _make_gym_class()
        return _GYM_CLASS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- evaluation ---------------------------------------------------------------------------------------------------
EVAL_STREAM = 2  # evaluation worlds come from default_rng([EVAL_STREAM, seed]), not training's stream


def evaluation_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([EVAL_STREAM, int(seed)])


def run_episodes(
    act: Any, worlds: Sequence[Any], *, task: Task | None = None, dynamics: Any = None, scenario: Any = None
) -> dict[str, np.ndarray]:
    """Run ``act(observations (B, observation_dim)) -> params (B, n_params)`` in every world until each ends.

    Returns arrays over worlds: ``outcome`` (codes), ``segments`` and ``returns`` (undiscounted sum of the
    training reward).
    """
    n = len(worlds)
    batch = TaskBatch(n, task=task, dynamics=dynamics, scenario=scenario)
    batch.load(worlds)
    outcome = np.full(n, RUNNING)
    segments = np.zeros(n, dtype=int)
    returns = np.zeros(n)
    for _ in range(batch.max_segments):
        active = outcome == RUNNING
        if not active.any():
            break
        params = np.asarray(act(batch.observe()), float)
        _, reward, _, _, out = batch.step(params)
        segments[active] += 1
        returns[active] += reward[active]
        outcome[active] = out[active]
    outcome[outcome == RUNNING] = TIMEOUT
    return {"outcome": outcome, "segments": segments, "returns": returns}


def evaluate_planner(
    planner: Any,
    n_envs: int = 500,
    seed: int = 0,
    *,
    task: Task | None = None,
    dynamics: Any = None,
    scenario: Any = None,
    worlds: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """Run the planner alone (the mode of every segment, no uncertainty) on ``n_envs`` random worlds of the
    task (drawn from ``evaluation_rng(seed)`` unless ``worlds`` is given).

    Returns ``{"envs", "seed", "goal_rate", "collision_rate", "out_of_world_rate", "timeout_rate",
    "mean_segments", "mean_segments_to_goal", "mean_return", "outcomes"}`` (``outcomes`` per world).
    Planners with ``propose_batch`` run batched over all worlds; others one observation at a time
    through ``propose``. ``task``/``dynamics`` default to the planner's (injected) ones, then the scenario's.
    """
    if isinstance(n_envs, bool) or int(n_envs) < 1:
        raise InputError(f"evaluate_planner: expected at least 1 environment, got {n_envs}")
    sc = _scenario(scenario)
    dyn = dynamics if dynamics is not None else getattr(planner, "dynamics", None)
    tsk = task if task is not None else getattr(planner, "task", None)
    if tsk is None or dyn is None:
        d, t = build_task(sc)
        dyn, tsk = (d if dyn is None else dyn), (t if tsk is None else tsk)
    if worlds is None:
        worlds = sample_worlds(tsk, dyn, evaluation_rng(seed), int(n_envs))
    from ..planning.safeguard import checked_params

    def modes(obs: np.ndarray) -> np.ndarray:
        if hasattr(planner, "propose_batch"):
            return planner.propose_batch(obs).mode()
        return np.stack([planner.propose(o).mode() for o in obs])  # generic Planner, one observation at a time

    def act(obs: np.ndarray) -> np.ndarray:
        # the planner alone executes its mode as it is: finite and inside the dynamics' limits, as plan_direct
        # requires (a clip here would evaluate another planner than the one deployed)
        return checked_params(dyn, modes(obs), (obs.shape[0], int(dyn.n_params)), "planner mode")

    res = run_episodes(act, worlds, task=tsk, dynamics=dyn, scenario=sc)
    outcome, segments = res["outcome"], res["segments"]
    goal = outcome == GOAL
    return {
        "envs": len(worlds),
        "seed": int(seed),
        "goal_rate": float(goal.mean()),
        "collision_rate": float((outcome == COLLISION).mean()),
        "out_of_world_rate": float((outcome == OUT_OF_WORLD).mean()),
        "timeout_rate": float((outcome == TIMEOUT).mean()),
        "mean_segments": float(segments.mean()),
        "mean_segments_to_goal": float(segments[goal].mean()) if goal.any() else None,
        "mean_return": float(res["returns"].mean()),
        "outcomes": [OUTCOME_NAMES[int(o)] for o in outcome],
    }
