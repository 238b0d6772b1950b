"""Training of the reference PPO planner (the ``train`` extra: stable-baselines3 + gymnasium, imported lazily).

``train(steps, seed, out)`` runs stable-baselines3 PPO on ``BatchedTaskVecEnv`` — all worlds of the scenario's
task are one numpy ``TaskBatch`` stepped together — and returns (and optionally saves) a plain torch state dict of the
policy: the MLP trunk, the action-mean head and ``log_std``. Keys (what the ``ppo`` planner plugin loads):

    pi.0.weight (64, n_obs)  pi.0.bias (64,)   pi.2.*  (64, 64)  pi.4.* (64, 64)  pi.6.* (32, 64)
    mean.weight (2, 32)   mean.bias (2,)    log_std (2,)

with LeakyReLU (slope 0.01) after every ``pi`` layer (``n_obs`` is the task's ``observation_dim``, 12 for the
reference ``rover-boxes`` task; 2 actions are the reference dynamics' parameters). Inference needs torch only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..contract.errors import InputError, SafeguardError
from ..contract.kinds import COLLISION, GOAL, OUTCOME_NAMES
from .env import TaskBatch, observation_space_bounds

NET_ARCH = [64, 64, 64, 32]
DEFAULT_STEPS = 3_000_000
DEFAULT_ENVS = 32

# PPO hyper-parameters (the ones the shipped weights were trained with; docs/planner.md).
PPO_KWARGS: dict[str, Any] = dict(
    n_steps=128,  # per environment -> 4096 transitions per update with 32 envs
    batch_size=512,
    n_epochs=10,
    learning_rate=3e-4,
    gamma=0.99,
    gae_lambda=0.95,
    clip_range=0.2,
    ent_coef=0.0,
    vf_coef=0.5,
    max_grad_norm=0.5,
)
LOG_STD_INIT = -1.0


class TrainingError(SafeguardError):
    """The training extra is missing or training failed."""


def _require_training_extra() -> None:
    missing = []
    for mod in ("stable_baselines3", "gymnasium"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise TrainingError(
            f"training needs {' and '.join(missing)}: install the extra with  pip install 'safeguard-core[train]'"
        )


def make_vec_env(n_envs: int, seed: int, dynamics: Any = None, scenario: Any = None, task: Any = None) -> Any:
    """An sb3 ``VecEnv`` over one batched numpy ``TaskBatch`` of ``n_envs`` worlds of the task."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnv

    class BatchedTaskVecEnv(VecEnv):
        """All environments stepped as one numpy batch; auto-reset like sb3's ``DummyVecEnv``."""

        def __init__(self) -> None:
            self.batch = TaskBatch(n_envs, task=task, dynamics=dynamics, scenario=scenario)
            lo, hi = observation_space_bounds(self.batch.task)
            obs_space = gym.spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)
            act_space = gym.spaces.Box(
                self.batch.low.astype(np.float32), self.batch.high.astype(np.float32), dtype=np.float32
            )
            self.render_mode = None
            super().__init__(n_envs, obs_space, act_space)
            self.rng = np.random.default_rng(seed)
            self._actions: np.ndarray | None = None

        def reset(self) -> np.ndarray:
            if self._seeds[0] is not None:
                self.rng = np.random.default_rng(self._seeds[0])
                self._reset_seeds()
            return self.batch.reset(self.rng).astype(np.float32)

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = np.asarray(actions, float)

        def step_wait(self):
            assert self._actions is not None  # step_async comes first (the VecEnv protocol)
            obs, reward, term, trunc, outcome = self.batch.step(self._actions)
            done = term | trunc
            infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
            if np.any(done):
                obs = obs.copy()
                for i in np.flatnonzero(done):
                    infos[i] = {
                        "terminal_observation": obs[i].astype(np.float32),
                        "TimeLimit.truncated": bool(trunc[i]),
                        "outcome": OUTCOME_NAMES[int(outcome[i])],
                    }
                obs = self.batch.reset(self.rng, done)
            return obs.astype(np.float32), reward.astype(np.float32), done, infos

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            return [getattr(self, attr_name)] * len(list(self._get_indices(indices)))

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            setattr(self, attr_name, value)

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
            return [getattr(self, method_name)(*args, **kwargs)] * len(list(self._get_indices(indices)))

        def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
            return [False] * len(list(self._get_indices(indices)))

    return BatchedTaskVecEnv()


def export_state_dict(model: Any) -> dict[str, Any]:
    """The sb3 policy's actor as the plain state dict the ``ppo`` plugin loads (see module doc)."""
    sd = model.policy.state_dict()
    out: dict[str, Any] = {}
    for key, value in sd.items():
        if key.startswith("mlp_extractor.policy_net."):
            out["pi." + key[len("mlp_extractor.policy_net.") :]] = value.detach().clone().cpu()
        elif key.startswith("action_net."):
            out["mean." + key[len("action_net.") :]] = value.detach().clone().cpu()
        elif key == "log_std":
            out["log_std"] = value.detach().clone().cpu()
    return out


@dataclass
class TrainResult:
    state_dict: dict[str, Any]
    seconds: float
    steps: int
    seed: int
    episodes: int = 0
    recent_goal_rate: float = float("nan")
    recent_collision_rate: float = float("nan")
    recent_mean_reward: float = float("nan")
    out: str | None = None
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    model: Any = field(default=None, repr=False)  # the sb3 PPO model (for tests and further training)


def train(
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    out: str | Path | None = None,
    *,
    n_envs: int = DEFAULT_ENVS,
    progress: bool = True,
    scenario: Any = None,
    dynamics: Any = None,
    task: Any = None,
    threads: int = 1,
) -> TrainResult:
    """Train the planner with PPO for ``steps`` transitions (segments); save the state dict to ``out``."""
    if int(steps) < 1:
        raise InputError(f"train: expected steps >= 1, got {steps}")
    if int(n_envs) < 1:
        raise InputError(f"train: expected n_envs >= 1, got {n_envs}")
    _require_training_extra()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor

    torch.set_num_threads(max(1, int(threads)))
    if out is not None:
        out = Path(out)
        if out.parent and not out.parent.exists():
            raise InputError(f"train --out: expected an existing directory for {out}, but {out.parent} does not exist")

    env = VecMonitor(make_vec_env(int(n_envs), seed, dynamics=dynamics, scenario=scenario, task=task))
    env.seed(seed)
    kwargs = dict(PPO_KWARGS)
    kwargs["n_steps"] = max(8, min(kwargs["n_steps"], int(steps) // int(n_envs) or 8))
    kwargs["batch_size"] = min(kwargs["batch_size"], kwargs["n_steps"] * int(n_envs))
    model = PPO(
        "MlpPolicy",
        env,
        seed=seed,
        device="cpu",
        verbose=0,
        policy_kwargs=dict(
            net_arch=dict(pi=NET_ARCH, vf=NET_ARCH), activation_fn=torch.nn.LeakyReLU, log_std_init=LOG_STD_INIT
        ),
        **kwargs,
    )

    recent: list[tuple[str, float]] = []

    class Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar = None
            self.episodes = 0

        def _on_training_start(self) -> None:
            if progress:
                from tqdm.auto import tqdm

                self.bar = tqdm(total=int(steps), unit="seg", desc="train ppo", dynamic_ncols=True)

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "outcome" in info:
                    self.episodes += 1
                    ret = info.get("episode", {}).get("r", float("nan"))
                    recent.append((info["outcome"], float(ret)))
            del recent[:-1000]
            if self.bar is not None:
                self.bar.update(self.training_env.num_envs)
                if self.n_calls % 50 == 0 and recent:
                    goals = np.mean([o == "goal" for o, _ in recent])
                    coll = np.mean([o == "collision" for o, _ in recent])
                    self.bar.set_postfix(
                        goal=f"{goals:.2f}",
                        coll=f"{coll:.2f}",
                        ret=f"{np.nanmean([r for _, r in recent]):.2f}",
                        refresh=False,
                    )
            return True

        def _on_training_end(self) -> None:
            if self.bar is not None:
                self.bar.close()

    cb = Progress()
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(steps), callback=cb)
    seconds = time.perf_counter() - t0
    sd = export_state_dict(model)
    if out is not None:  # complete or absent: a full disk must not leave a truncated weights file
        from ..output.atomic import write_atomic

        write_atomic(out, lambda fh: torch.save(sd, fh))
    res = TrainResult(
        sd,
        seconds,
        int(model.num_timesteps),
        int(seed),
        cb.episodes,
        out=str(out) if out else None,
        hyperparameters={**kwargs, "n_envs": int(n_envs), "log_std_init": LOG_STD_INIT, "net_arch": NET_ARCH},
        model=model,
    )
    if recent:
        res.recent_goal_rate = float(np.mean([o == OUTCOME_NAMES[GOAL] for o, _ in recent]))
        res.recent_collision_rate = float(np.mean([o == OUTCOME_NAMES[COLLISION] for o, _ in recent]))
        res.recent_mean_reward = float(np.nanmean([r for _, r in recent]))
    return res
