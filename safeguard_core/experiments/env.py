"""Random navigation environments of the reference scenario (DESIGN §6) and the planner's training env.

Three layers, all numpy and batched over environments:

* ``sample_environments(rng, n, scenario)`` draws ``n`` random environments (start state, two box
  obstacles, the fixed goal box and world bounds) from the scenario's ``[environments]`` ranges with an
  explicit ``numpy.random.Generator``.
* ``RoverBatch`` steps ``B`` environments at once: one action ``(k_ω, k_v)`` is one 3 s segment of the
  ``dubins`` dynamics plugin (``dynamics.segment``), checked densely for goal / collision / leaving the
  world. The reward is documented in ``docs/planner.md`` and in ``RoverBatch.step``.
* ``RoverNavEnv`` is the gymnasium environment (one ``RoverBatch`` of size 1); gymnasium is imported only
  when it is used (it is in the ``train``/``test`` extras, not a runtime dependency).

Observation (12 floats, ``make_observation``): the reference state ``(x, y, θ, v)`` with θ wrapped to
``[−π, π)``, then both obstacles as ``(cx, cy, half_x, half_y)``, ordered by their centre ``x``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..errors import InputError
from ..interfaces import wrap_angle
from ..obstacles import Box

OBS_DIM = 12
N_OBSTACLES = 2
SUBSTEPS = 4  # collision samples per dynamics step (linear interpolation between states)

# Reward (see docs/planner.md).
PROGRESS_WEIGHT = 1.0
GOAL_BONUS = 10.0
COLLISION_PENALTY = 10.0
OUT_OF_WORLD_PENALTY = 10.0
TIME_PENALTY = 0.05

# Outcome codes per environment.
RUNNING, GOAL, COLLISION, OUT_OF_WORLD, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = {RUNNING: "running", GOAL: "goal", COLLISION: "collision", OUT_OF_WORLD: "out_of_world", TIMEOUT: "timeout"}


# -- environments ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Environments:
    """``n`` environments: ``start (n, 4)``, ``obstacles (n, 2, 4)`` rows ``(cx, cy, half_x, half_y)``
    (row 0 the upper obstacle, row 1 the lower one), goal box ``goal (4,)`` and ``bounds (2, 2)``."""

    start: np.ndarray
    obstacles: np.ndarray
    goal: np.ndarray
    bounds: np.ndarray

    def __len__(self) -> int:
        return self.start.shape[0]

    def boxes(self, i: int) -> tuple[Box, ...]:
        """The obstacles of environment ``i`` as ``Box`` objects (what planners and checkers take)."""
        return tuple(Box(o[:2], o[2:]) for o in self.obstacles[i])

    def goal_box(self) -> Box:
        return Box(self.goal[:2], self.goal[2:])


def _scenario(scenario: Any) -> Any:
    if scenario is None or isinstance(scenario, str):
        from ..scenario import load_scenario

        return load_scenario(scenario)
    return scenario


def sample_environments(rng: np.random.Generator, n: int, scenario: Any = None) -> Environments:
    """Draw ``n`` random environments from the scenario's ``[environments]`` ranges (default scenario if None).

    Start ``x, y, θ`` uniform in their ranges with ``v = 0``; two boxes with independent uniform half sizes,
    centre ``x`` uniform in ``obstacle_x`` (pairs closer than ``min_x_gap`` horizontally are redrawn),
    centre ``y`` of the first in ``upper_obstacle_y`` and of the second in ``lower_obstacle_y``.
    """
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"sample_environments: expected a numpy.random.Generator, got {type(rng).__name__}")
    if int(n) < 0:
        raise InputError(f"sample_environments: expected n >= 0, got {n}")
    n = int(n)
    sc = _scenario(scenario)
    r = sc.environments
    world = sc.world

    def uni(key: str, size: Any) -> np.ndarray:
        lo, hi = r[key]
        return rng.uniform(lo, hi, size)

    start = np.zeros((n, 4))
    start[:, 0] = uni("start_x", n)
    start[:, 1] = uni("start_y", n)
    start[:, 2] = uni("start_theta", n)
    xs = uni("obstacle_x", (n, 2))
    gap = float(r["min_x_gap"])
    lo, hi = r["obstacle_x"]
    if gap > hi - lo:
        raise InputError(f"[environments] min_x_gap: expected at most the obstacle_x width {hi - lo}, got {gap}")
    bad = np.abs(xs[:, 0] - xs[:, 1]) < gap
    while np.any(bad):  # rejection sampling, vectorised; acceptance ≈ ((w − gap)/w)² per draw
        xs[bad] = uni("obstacle_x", (int(bad.sum()), 2))
        bad = np.abs(xs[:, 0] - xs[:, 1]) < gap
    obstacles = np.empty((n, 2, 4))
    obstacles[:, :, 0] = xs
    obstacles[:, 0, 1] = uni("upper_obstacle_y", n)
    obstacles[:, 1, 1] = uni("lower_obstacle_y", n)
    obstacles[:, :, 2:] = uni("obstacle_half_size", (n, 2, 2))
    _check_worlds(start, obstacles, world)
    goal = np.concatenate([world.goal.center, world.goal.half_sizes])
    return Environments(start, obstacles, goal, np.asarray(world.bounds, float))


def _check_worlds(start: np.ndarray, obstacles: np.ndarray, world: Any) -> None:
    """Ranges that draw a start outside the bounds or inside an obstacle make no valid environment (every
    rollout would "collide" from its first state): one line naming the first such environment."""
    b = np.asarray(world.bounds, float)
    p = start[:, :2]
    outside = np.any((p < b[:2, 0]) | (p > b[:2, 1]), axis=-1)
    gap = np.clip(np.abs(p[:, None, :] - obstacles[:, :, :2]) - obstacles[:, :, 2:], 0.0, None)
    inside = np.any(np.sum(gap * gap, axis=-1) <= float(world.footprint) ** 2, axis=-1)
    for bad, what in ((outside, f"outside [world] bounds {b.tolist()}"), (inside, "inside one of its obstacles")):
        if np.any(bad):
            i = int(np.argmax(bad))
            raise InputError(f"[environments]: environment {i} starts at {np.round(p[i], 3).tolist()}, {what}; "
                             "make the start and obstacle ranges exclusive")


# -- observations -----------------------------------------------------------------------------------------
def obstacle_rows(obstacles: Sequence[Any]) -> np.ndarray:
    """Obstacle objects -> ``(2, 4)`` rows ``(cx, cy, half_x, half_y)``. Boxes are taken as they are; other
    convex obstacles by their axis-aligned bounding box (conservative). Exactly two are expected."""
    if len(obstacles) != N_OBSTACLES:
        raise InputError(f"planner observation: expected {N_OBSTACLES} obstacles (the planner's training setup), got {len(obstacles)}")
    rows = []
    for i, ob in enumerate(obstacles):
        ob = ob.at(0) if hasattr(ob, "at") else ob
        if isinstance(ob, Box):
            c, h = ob.center, ob.half_sizes
        elif hasattr(ob, "vertices") and np.ndim(ob.vertices) == 2:
            v = np.asarray(ob.vertices, float)
            c, h = (v.max(0) + v.min(0)) / 2, (v.max(0) - v.min(0)) / 2
        elif hasattr(ob, "radius"):
            c, h = np.asarray(ob.center, float), np.full(len(ob.center), float(ob.radius))
        else:
            raise InputError(f"planner observation: obstacle {i}: expected a Box, Polygon or Disk, got {type(ob).__name__}")
        if len(c) != 2:
            raise InputError(f"planner observation: obstacle {i}: expected a 2-D obstacle, got {len(c)}-D")
        rows.append(np.concatenate([c, h]))
    return np.array(rows, dtype=float)


def make_observation(x_ref: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """``x_ref (..., 4)`` and obstacle rows ``(..., 2, 4)`` -> observation ``(..., 12)`` (float64).

    θ is wrapped to ``[−π, π)``; obstacles are sorted by centre ``x`` so the order callers pass them in
    does not matter.
    """
    x = np.asarray(x_ref, float)
    ob = np.asarray(obstacles, float)
    if x.shape[-1:] != (4,) or ob.shape[-2:] != (N_OBSTACLES, 4):
        raise InputError(f"planner observation: expected x_ref (..., 4) and obstacles (..., 2, 4), got {x.shape} and {ob.shape}")
    x = x.copy()
    x[..., 2] = wrap_angle(x[..., 2])
    order = np.argsort(ob[..., 0], axis=-1, kind="stable")
    ob = np.take_along_axis(ob, order[..., None], axis=-2)
    shape = np.broadcast_shapes(x.shape[:-1], ob.shape[:-2])
    x = np.broadcast_to(x, shape + (4,))
    ob = np.broadcast_to(ob, shape + (N_OBSTACLES, 4))
    return np.concatenate([x, ob.reshape(shape + (8,))], axis=-1)


# -- segment outcome ----------------------------------------------------------------------------------------
def dense_positions(xs: np.ndarray, substeps: int = SUBSTEPS) -> np.ndarray:
    """States ``(B, T+1, n_x)`` -> positions ``(B, T*substeps+1, 2)`` linearly interpolated between steps."""
    p = xs[..., :2]
    t = np.arange(substeps) / substeps
    seg = p[..., :-1, None, :] + t[:, None] * (p[..., 1:, None, :] - p[..., :-1, None, :])
    seg = seg.reshape(p.shape[:-2] + (-1, 2))
    return np.concatenate([seg, p[..., -1:, :]], axis=-2)


def _inside(p: np.ndarray, box: np.ndarray) -> np.ndarray:
    """``p (B, T, 2)`` in boxes ``box (B, 4)`` (or ``(4,)``) -> ``bool (B, T)``."""
    box = np.asarray(box)
    c, h = box[..., None, :2], box[..., None, 2:]
    return np.all(np.abs(p - c) <= h, axis=-1)


def first_event(p: np.ndarray, obstacles: np.ndarray, goal: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Earliest event along dense positions ``p (B, T, 2)``: returns ``(outcome (B,), index (B,))``.

    A collision (point inside an obstacle, boundary included) or leaving the world wins over reaching the
    goal at the same sample; ``RUNNING`` with index ``T−1`` when nothing happens.
    """
    B, T = p.shape[:2]
    hit = np.zeros((B, T), bool)
    for j in range(obstacles.shape[1]):
        hit |= _inside(p, obstacles[:, j])
    out = np.any((p < bounds[:, 0]) | (p > bounds[:, 1]), axis=-1)
    goal_hit = _inside(p, goal)
    never = T

    def first(mask: np.ndarray) -> np.ndarray:
        return np.where(mask.any(1), mask.argmax(1), never)

    k_hit, k_out, k_goal = first(hit), first(out), first(goal_hit)
    outcome = np.full(B, RUNNING)
    index = np.full(B, T - 1)
    k_bad = np.minimum(k_hit, k_out)
    is_goal = k_goal < k_bad
    is_bad = (k_bad < never) & ~is_goal
    outcome[is_goal] = GOAL
    index[is_goal] = k_goal[is_goal]
    coll = is_bad & (k_hit <= k_out)
    outcome[coll] = COLLISION
    outcome[is_bad & ~coll] = OUT_OF_WORLD
    index[is_bad] = k_bad[is_bad]
    return outcome, index


def goal_distance(p: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Euclidean distance from positions ``(..., 2)`` to the goal box (0 inside)."""
    gap = np.clip(np.abs(p - goal[:2]) - goal[2:], 0.0, None)
    return np.sqrt(np.sum(gap * gap, axis=-1))


def default_dynamics(scenario: Any = None) -> Any:
    """The scenario's dynamics plugin (``dubins`` in the reference scenario), built through a ``Session``."""
    from ..registry import Session

    return _scenario(scenario).build(Session(), kinds=("dynamics",)).dynamics


# -- batched environment -------------------------------------------------------------------------------------
class RoverBatch:
    """``B`` navigation environments stepped together (the training and evaluation core).

    ``reset(rng, mask)`` redraws the masked environments; ``step(params (B, 2))`` runs one segment each and
    returns ``(obs (B, 12), reward (B,), terminated (B,), truncated (B,), outcome (B,))``. Environments
    that ended stay ended until they are reset (stepping them again is the caller's mistake; they are
    stepped anyway but their outputs are meaningless).
    """

    def __init__(self, n: int, dynamics: Any = None, scenario: Any = None, max_segments: int | None = None) -> None:
        self.scenario = _scenario(scenario)
        self.dynamics = dynamics if dynamics is not None else default_dynamics(self.scenario)
        self.n = int(n)
        self.max_segments = int(max_segments if max_segments is not None else self.scenario.max_segments)
        self.low = np.asarray(self.dynamics.param_low, float)
        self.high = np.asarray(self.dynamics.param_high, float)
        self.state = np.zeros((self.n, 4))
        self.obstacles = np.zeros((self.n, N_OBSTACLES, 4))
        self.goal = np.zeros(4)
        self.bounds = np.zeros((2, 2))
        self.segments = np.zeros(self.n, dtype=int)
        self.trajectory: list[np.ndarray] = []  # states of the last step, (B, T+1, 4), for plotting

    def load(self, envs: Environments, mask: np.ndarray | None = None) -> np.ndarray:
        """Put given environments (``len(envs) == mask.sum()``) into the masked slots; returns observations."""
        idx = np.arange(self.n) if mask is None else np.flatnonzero(mask)
        if len(envs) != len(idx):
            raise InputError(f"RoverBatch.load: expected {len(idx)} environments, got {len(envs)}")
        self.state[idx] = envs.start
        self.obstacles[idx] = envs.obstacles
        self.goal = envs.goal
        self.bounds = envs.bounds
        self.segments[idx] = 0
        return self.observe()

    def reset(self, rng: np.random.Generator, mask: np.ndarray | None = None) -> np.ndarray:
        k = self.n if mask is None else int(np.count_nonzero(mask))
        return self.load(sample_environments(rng, k, self.scenario), mask)

    def observe(self) -> np.ndarray:
        return make_observation(self.state, self.obstacles)

    def step(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One segment per environment. Reward per segment:

        ``PROGRESS_WEIGHT·(d_before − d_after) − TIME_PENALTY`` with ``d`` the distance to the goal box,
        plus ``GOAL_BONUS`` on reaching it, minus ``COLLISION_PENALTY`` / ``OUT_OF_WORLD_PENALTY``. On an
        event the position used for ``d_after`` is the one where it happened.
        """
        params = np.clip(np.asarray(params, float).reshape(self.n, -1), self.low, self.high)
        xs, _ = self.dynamics.segment(self.state, params)
        p = dense_positions(xs)
        outcome, index = first_event(p, self.obstacles, self.goal, self.bounds)
        d0 = goal_distance(self.state[:, :2], self.goal)
        p_end = p[np.arange(self.n), index]
        d1 = goal_distance(p_end, self.goal)
        reward = PROGRESS_WEIGHT * (d0 - d1) - TIME_PENALTY
        reward = reward + GOAL_BONUS * (outcome == GOAL)
        reward = reward - COLLISION_PENALTY * (outcome == COLLISION) - OUT_OF_WORLD_PENALTY * (outcome == OUT_OF_WORLD)
        self.trajectory = [xs]
        self.state = xs[:, -1].copy()
        self.segments += 1
        terminated = outcome != RUNNING
        truncated = ~terminated & (self.segments >= self.max_segments)
        outcome = np.where(truncated, TIMEOUT, outcome)
        return self.observe(), reward, terminated, truncated, outcome


def observation_bounds(scenario: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Loose ``(low, high)`` of the observation space (the world box, θ ∈ [−π, π], |v| <= 1, half sizes)."""
    sc = _scenario(scenario)
    b = np.asarray(sc.world.bounds, float)
    span = float(np.max(b[:, 1] - b[:, 0]))
    lo = np.array([b[0, 0] - 2, b[1, 0] - 2, -np.pi, -1.0] + [b[0, 0], b[1, 0], 0.0, 0.0] * 2)
    hi = np.array([b[0, 1] + 2, b[1, 1] + 2, np.pi, 1.0] + [b[0, 1], b[1, 1], span, span] * 2)
    return lo, hi


# -- gymnasium --------------------------------------------------------------------------------------------------
_GYM_CLASS: type | None = None


def _make_gym_class() -> type:
    import gymnasium as gym
    from gymnasium import spaces

    class RoverNavEnv(gym.Env):
        """gymnasium env: action ``(k_ω, k_v)`` = one 3 s segment; observation 12 floats (see module doc).

        Terminates on goal, collision or leaving the world; truncates after ``max_segments`` (20).
        ``info["outcome"]`` names how the episode ended.
        """

        metadata = {"render_modes": []}

        def __init__(self, dynamics: Any = None, scenario: Any = None, max_segments: int | None = None) -> None:
            super().__init__()
            self.batch = RoverBatch(1, dynamics=dynamics, scenario=scenario, max_segments=max_segments)
            lo, hi = observation_bounds(self.batch.scenario)
            self.observation_space = spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)
            self.action_space = spaces.Box(self.batch.low.astype(np.float32), self.batch.high.astype(np.float32), dtype=np.float32)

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

    return RoverNavEnv


def __getattr__(name: str) -> Any:  # lazy gymnasium: ``from safeguard_core.experiments.env import RoverNavEnv``
    global _GYM_CLASS
    if name == "RoverNavEnv":
        if _GYM_CLASS is None:
            _GYM_CLASS = _make_gym_class()
        return _GYM_CLASS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- evaluation ---------------------------------------------------------------------------------------------------
EVAL_STREAM = 2  # evaluation environments come from default_rng([EVAL_STREAM, seed]), not training's stream


def evaluation_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng([EVAL_STREAM, int(seed)])


def run_episodes(act: Any, envs: Environments, *, dynamics: Any = None, scenario: Any = None) -> dict[str, np.ndarray]:
    """Run ``act(observations (B, 12)) -> params (B, 2)`` on every environment until each ends.

    Returns arrays over environments: ``outcome`` (codes), ``segments`` and ``returns`` (undiscounted sum
    of the training reward).
    """
    sc = _scenario(scenario)
    n = len(envs)
    batch = RoverBatch(n, dynamics=dynamics, scenario=sc)
    batch.load(envs)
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


def evaluate_planner(planner: Any, n_envs: int = 500, seed: int = 0, *, dynamics: Any = None, scenario: Any = None,
                     envs: Environments | None = None) -> dict[str, Any]:
    """Run the planner alone (the mode of every segment, no uncertainty) on ``n_envs`` random environments
    (drawn from ``evaluation_rng(seed)`` unless ``envs`` is given).

    Returns ``{"envs", "seed", "goal_rate", "collision_rate", "out_of_world_rate", "timeout_rate",
    "mean_segments", "mean_segments_to_goal", "mean_return", "outcomes"}`` (``outcomes`` per environment).
    Planners with ``propose_batch`` run batched over all environments; others one observation at a time
    through ``observe``/``propose``.
    """
    if isinstance(n_envs, bool) or int(n_envs) < 1:
        raise InputError(f"evaluate_planner: expected at least 1 environment, got {n_envs}")
    sc = _scenario(scenario)
    if envs is None:
        envs = sample_environments(evaluation_rng(seed), int(n_envs), sc)
    dyn = dynamics if dynamics is not None else getattr(planner, "dynamics", None)
    if hasattr(planner, "propose_batch"):
        def act(obs: np.ndarray) -> np.ndarray:
            return planner.propose_batch(obs).mode()
    else:
        def act(obs: np.ndarray) -> np.ndarray:  # generic Planner, one observation (this env's layout) at a time
            return np.stack([planner.propose(o).mode() for o in obs])
    res = run_episodes(act, envs, dynamics=dyn, scenario=sc)
    outcome, segments = res["outcome"], res["segments"]
    goal = outcome == GOAL
    return {
        "envs": len(envs),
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
